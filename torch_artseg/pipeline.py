"""End-to-end runner: frames in, the results folder of DESIGN.md section 6 out.

:func:`run_sequence` takes a sequence of RGB frames (a folder or a video opened with
:func:`torch_artseg.io.open_frames`, or a ``(T, H, W, 3)`` uint8 array) and, frame after
frame,

1. separates the object from the background (:class:`torch_artseg.io.Segmenter`, one
   instance for the whole sequence so that its background model carries over), or
   takes the user's silhouette mask;
2. extracts the ordered sub-pixel outer contour
   (:func:`torch_artseg.io.extract_contour`, using the segmenter's continuous score);
3. feeds it to :class:`~torch_artseg.segmentation.tracker.ArticulatedTracker`
   (fit, monitor, split, joints);
4. labels the silhouette's pixels with the nearest part (:func:`~torch_artseg.segmentation.labels.label_pixels`;
   a capsule's inside that the silhouette misses too; where an occluder is cut out, near
   the cut only pixels near a part's capsule); where the shading
   shows that one of two joined parts is drawn over the other, the whole overlap of their
   capsules goes to the front one (:class:`~torch_artseg.segmentation.overlap.OverlapOrder`,
   which learns from every frame, in occluded ones away from the occluder);
   writes ``labels/NNNN.png`` and ``overlay/NNNN.png``, appends the frame's rows to
   ``parts.csv`` and ``joints.csv`` and rewrites ``summary.json`` (all atomically, via
   :class:`torch_artseg.io.ResultsWriter`).

Because the summary is rewritten after every frame, a crash or a bad frame mid-sequence
leaves a consistent results folder describing the frames finished so far.

:func:`plot_run` draws the parts' parameters and the joints over time from a results
folder; :func:`compare_to_ground_truth` scores a run on a synthetic sequence.

Coordinates are pixels ``(x = column, y = row)``, origin at the centre of the top-left
pixel; angles are radians (the plot shows degrees). This module never prints.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np
import torch

from .io import (
    InputError,
    ResultsWriter,
    Segmenter,
    atomic_write_bytes,
    draw_overlay,
    extract_contour,
    points_away_from,
    points_inside_image,
    resample_contour,
    write_png,
)
from .io.appearance import OcclusionDetector
from .io.silhouette import components as silhouette_components
from .io.silhouette import components_touching, within_distance
from .io.results import SUMMARY_VERSION
from .models.part import PartModel, contour_u_even, part_points
from .segmentation.labels import capsules, label_pixels
from .segmentation.overlap import OverlapOrder
from .segmentation.tracker import ArticulatedTracker, FrameState, TrackerOptions

__all__ = [
    "PART_COLUMNS",
    "RunSummary",
    "run_sequence",
    "process_reader_available",
    "auto_spacing",
    "plot_run",
    "write_synthetic_frames",
    "JointMatch",
    "GroundTruthComparison",
    "compare_to_ground_truth",
]

logger = logging.getLogger(__name__)

#: Columns of ``parts.csv``: frame index, part id, pose (centre ``x, y`` in px and
#: orientation ``angle`` in radians: the model's major axis is its ``y`` axis rotated
#: by ``angle``), shape (``a0`` scale, ``a1``/``a2`` minor/major semi-axes in units of
#: ``a0``, ``eps`` squareness, ``taper``), piecewise bending (``b0`` curvature, bending
#: zone ``[b1, b2]`` along the major axis), ``bend_angle = b0 (b2 - b1)`` (radians) and
#: the fuzzy-weighted rms distance of the data to the part (px).
PART_COLUMNS: tuple[str, ...] = (
    "frame", "part", "x", "y", "angle", "a0", "a1", "a2", "eps", "taper",
    "b0", "b1", "b2", "bend_angle", "rms",
)

#: Number of points of each part's outline polygon (labels and overlays).
OUTLINE_POINTS = 128
#: Automatic contour spacing: ``perimeter / SPACING_DIVISOR`` px clipped to
#: ``SPACING_RANGE`` (about 300 points per contour, never denser than 1 px).
SPACING_DIVISOR = 300.0
SPACING_RANGE = (1.0, 3.0)
#: An occluder in front of the object joins its silhouette. Each frame the silhouette is
#: tested for pixels of a colour foreign to the object's learnt colour model
#: (:class:`torch_artseg.io.appearance.OcclusionDetector`, thresholds relative to the
#: model's spread and to the object's area, with hysteresis); while the test is on, the
#: foreign pixels are cut out of the silhouette and the tracker is told the frame is
#: occluded (no split, no joint evidence).
#: A foreign blob that lies within the last frame's part outlines grown by this many of
#: each part's half-widths (its motion since) and whose colour is the object's own lit by a
#: highlight is no occluder (:meth:`torch_artseg.io.appearance.ColourModel.foreign`'s
#: ``expected``): a link turning its side to the light.
EXPECTED_MARGIN = 0.5

#: Pieces of the object that an occluder cuts off the largest are data too if their area is
#: at least this fraction of the largest piece's.
PIECE_FRACTION = 0.05

#: The tracker needs at least this many contour points.
MIN_CONTOUR_POINTS = 16


class RunSummary(NamedTuple):
    """What :func:`run_sequence` returns.

    Attributes:
        summary: the content of ``summary.json`` (a dict, see DESIGN.md section 6).
        out_dir: the results folder.
        seconds: wall-clock duration of the run.
        frames_per_second: frames processed per second of the run.
    """

    summary: dict
    out_dir: Path
    seconds: float
    frames_per_second: float


# ----------------------------------------------------------------------------- inputs


class _ArrayFrames:
    """Adapter: a ``(T, H, W, 3)`` uint8 array as a frame source."""

    def __init__(self, frames: np.ndarray) -> None:
        self._frames = frames
        h, w = frames.shape[1:3]
        self.image_size = (int(w), int(h))
        self.names = [f"#{i}" for i in range(len(frames))]

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(len(self._frames)):
            yield i, self._frames[i]


def _as_source(frames: Any):
    if isinstance(frames, np.ndarray):
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
            raise ValueError(
                f"frames: expected a uint8 array (T, H, W, 3) or a FrameSource, got "
                f"{frames.dtype} array of shape {frames.shape}"
            )
        return _ArrayFrames(frames)
    for attr in ("__iter__", "__len__", "image_size"):
        if not hasattr(frames, attr):
            raise TypeError(
                "frames: expected a FrameSource (torch_artseg.io.open_frames), a uint8 array "
                f"(T, H, W, 3) or an iterable of (index, frame) with len() and image_size; "
                f"{type(frames).__name__} has no {attr!r}"
            )
    return frames


def _next_frame(it: Any, t: int, n_frames: int) -> Any:
    """The next ``(index, frame)`` item's frame of a source iterator, as frame ``t`` of
    ``n_frames``; a source that ends early or cannot read it gives an :class:`InputError`
    naming the frame."""
    try:
        _, frame = next(it)
    except StopIteration:
        raise InputError(f"frame {t}: the input ended after {t} frames but reported {n_frames}") from None
    except InputError as exc:
        raise InputError(f"frame {t}: {exc}") from None
    return frame


def _frame_label(index: int, names: Sequence[str] | None) -> str:
    if names is not None and index < len(names) and not str(names[index]).startswith("#"):
        return f"{index} ({names[index]})"
    return str(index)


def auto_spacing(perimeter: float) -> float:
    """Contour point spacing (px) used when ``run_sequence(spacing=None)``.

    ``perimeter / 300`` clipped to ``[1, 3]`` px: about 300 contour points for objects
    of perimeter 300-900 px, 1 px spacing for smaller ones, 3 px for larger ones (so the
    tracker's cost stays bounded while the contour resolves the object's shape).

    Args:
        perimeter: contour length in px (> 0).

    Returns:
        The spacing in px.
    """
    if not (math.isfinite(perimeter) and perimeter > 0):
        raise ValueError(f"perimeter: expected a finite length > 0, got {perimeter}")
    lo, hi = SPACING_RANGE
    return float(min(max(perimeter / SPACING_DIVISOR, lo), hi))


def _record_failure(writer: ResultsWriter, summary: Callable[..., dict], exc: BaseException,
                   log: logging.Logger) -> None:
    """Write a run's failure into its ``summary.json`` (``summary(error=...)``, the
    exception's type and message) without ever masking ``exc``: an error while writing is
    logged on ``log`` instead. Shared by the 2D, 3D and camera runners."""
    try:
        writer.write_summary(summary(error=f"{type(exc).__name__}: {exc}"))
    except Exception:  # never mask the original error
        log.exception("could not write the summary after an error")


def _perimeter(points: np.ndarray) -> float:
    d = np.diff(np.concatenate([points, points[:1]], axis=0), axis=0)
    return float(np.linalg.norm(d, axis=1).sum())


# ----------------------------------------------------------------------------- per frame


def _outlines(state: FrameState, n: int) -> list[tuple[int, np.ndarray]]:
    """``(part_id, (n, 2) float64 outline)`` of every live part with a finite outline."""
    if not state.parts:
        return []
    params = state.params
    u = contour_u_even(params.shape, n)
    with torch.no_grad():
        if params.local is None:  # no FEM displacements: no validation, NaNs are dropped below
            pts = part_points(params, u)
        else:
            pts = PartModel.from_params(params)(u)
        pts = pts.detach().cpu().numpy()
    out = []
    for part, o in zip(state.parts, pts):
        o = o.astype(np.float64)
        if np.all(np.isfinite(o)):
            out.append((int(part.id), o))
        else:
            logger.warning("frame %d: part %d has a non-finite outline; not drawn", state.frame, part.id)
    return out


def _frame_labels(frame: np.ndarray, visible: np.ndarray, caps: Sequence[Any],
                 pairs: Sequence[tuple[int, int, np.ndarray]], *, fill: bool = True,
                 fill_near: bool | None = None, cut: np.ndarray | None = None,
                 order: OverlapOrder | None = None, rim: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One frame's part labels (step 4 of :func:`run_sequence`).

    Args:
        frame: ``(H, W, 3)`` the image (for the overlap order's shading profiles).
        visible: ``bool (H, W)`` the object's visible silhouette.
        caps: the parts' capsules (:func:`~torch_artseg.segmentation.labels.capsules`).
        pairs: ``(part_a, part_b, joint (2,))`` of each established joint.
        fill: also label a capsule's inside that the silhouette misses where the
            silhouette surrounds it: within the silhouette's closing by half the thinnest
            part's half-width (a notch or a hole that a link's shading cut out of it;
            default True). Beyond the silhouette's outline a capsule's inside is labelled
            by nobody: there it is where the fit is off, not evidence of the object.
        fill_near: whether the returned nearest-capsule labels include a capsule's whole
            inside that the silhouette misses (default: as ``fill``).
        cut: ``bool (H, W)`` or None (default): the pixels near an occluder cut out of the
            silhouette. None: all of the silhouette is the object, and a pixel that no
            capsule reaches (a bend the model follows only roughly) still belongs to its
            nearest part unless it lies in a separate patch that no part reaches
            (background taken for object). Given: that rule and a capsule's inside
            apply only away from ``cut`` (near it only pixels near a capsule are
            labelled), and the overlap order learns away from it.
        order: an :class:`~torch_artseg.segmentation.overlap.OverlapOrder` that learns
            from this frame and relabels the joints whose front part it knows; None: the
            nearest rule everywhere.
        rim: ``bool (H, W)`` or None (default): a dark rim next to the silhouette that is the
            object's but not in its outline (:attr:`~torch_artseg.io.Segmentation.rim`):
            labelled with the nearest part within the usual margin, away from ``cut``.

    Returns:
        ``(near, labels)``, ``uint8 (H, W)`` each: the nearest-capsule labels of the
        silhouette (the rim left out; a capsule's inside with ``fill_near``), from which
        the pipeline's occluder test learns the object's colours, and the final labels.
    """
    fill_near = fill if fill_near is None else fill_near
    near = label_pixels(visible, caps, fill=fill or fill_near)
    keep = visible  # a capsule's inside that the silhouette misses is all outside it
    if fill and caps:
        # only where the silhouette surrounds it: within its closing by half the thinnest
        # part's half-width (a notch or hole that a link's shading cut), not beyond its outline
        r = 0.5 * min(float(c.half_width) for c in caps)
        keep = visible | ~within_distance(~within_distance(visible, r), r)
    seen = np.where(keep, near, 0)
    if not fill_near:
        near = np.where(visible, near, 0)
    if rim is not None:
        rim = rim & (seen == 0) if cut is None else rim & (seen == 0) & ~cut
        if rim.any():
            seen = np.where(rim, label_pixels(rim, caps), seen)
            visible = visible | (rim & (seen > 0))
    if cut is not None:
        near = np.where(cut & ~visible, 0, near)
        seen = np.where(cut & ~visible, 0, seen)
    labels = seen
    rest = visible & (seen == 0)
    if cut is not None:
        rest &= ~cut
    if rest.any():
        rest &= components_touching(visible, seen > 0)
    if rest.any():
        labels = np.where(rest, label_pixels(rest, caps, margin=math.inf), seen)
    if order is not None and pairs:
        order.update(frame, labels, caps, pairs, exclude=cut)
        labels = order.apply(labels, visible, caps, pairs)
    return near, labels


def _f(t: torch.Tensor | None, i: int) -> float:
    """Item ``i`` of a ``(B,)`` parameter (first entry of ``(B, k)``); NaN if absent."""
    if t is None:
        return float("nan")
    return float(t.detach()[i].reshape(-1)[0])


def _part_rows(frame: int, state: FrameState) -> list[dict]:
    p = state.params
    bend = p.bending_angle().detach()
    rows = []
    for i, part in enumerate(state.parts):
        rms = float(state.rms[i]) if i < len(state.rms) else float(part.rms_history[-1])
        c = p.pose.translation[i].detach()
        rows.append({
            "frame": frame, "part": int(part.id),
            "x": float(c[0]), "y": float(c[1]), "angle": _f(p.pose.rotation, i),
            "a0": _f(p.shape.a0, i), "a1": _f(p.shape.a1, i), "a2": _f(p.shape.a2, i),
            "eps": _f(p.shape.eps, i), "taper": _f(p.deformation.taper, i),
            "b0": _f(p.deformation.b0, i), "b1": _f(p.deformation.b1, i), "b2": _f(p.deformation.b2, i),
            "bend_angle": float(bend[i]), "rms": rms,
        })
    return rows


def _joint_rows(frame: int, state: FrameState) -> list[dict]:
    rows = []
    for joint, x in state.joints:
        x = x.detach().reshape(-1)
        rows.append({"frame": frame, "joint": int(joint.id), "part_a": int(joint.a),
                     "part_b": int(joint.b), "x": float(x[0]), "y": float(x[1])})
    return rows


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def summary_dict(*, n_done: int, image_size: Sequence[int] | None, tracker: Any, state: Any,
                 seconds: float, n_input: int, input_path: str | None, error: str | None,
                 dims: int = 2, extra: dict | None = None) -> dict:
    """The ``summary.json`` of DESIGN.md §6 for a run of ``tracker`` (2D or 3D) after
    ``n_done`` of ``n_input`` frames; joint positions keep ``dims`` coordinates, ``extra``
    keys follow ``complete``."""
    positions = {}
    if state is not None:
        for joint, x in state.joints:
            positions[int(joint.id)] = [_finite_or_none(float(v)) for v in x.detach().reshape(-1)[:dims]]
    parts = [{"id": int(p.id), "parent": None if p.parent is None else int(p.parent),
              "created_frame": int(p.created_frame)} for p in tracker.parts] if n_done else []
    splits = [{"frame": int(s.frame), "part": int(s.part), "into": [int(s.into[0]), int(s.into[1])]}
              for s in tracker.splits]
    joints = []
    for j in tracker.joints:
        if j.established_frame is None:
            continue
        entry = {"id": int(j.id), "parts": [int(j.a), int(j.b)], "established_frame": int(j.established_frame)}
        if int(j.id) in positions:
            entry["position"] = positions[int(j.id)]
        joints.append(entry)
    fps = n_done / seconds if seconds > 0 else 0.0
    out = {
        "version": SUMMARY_VERSION,
        "frames": int(n_done),
        "image_size": None if image_size is None else [int(image_size[0]), int(image_size[1])],
        "parts": parts,
        "splits": splits,
        "joints": joints,
        "timing": {"seconds": float(seconds), "frames_per_second": float(fps)},
        "input_frames": int(n_input),
        "complete": error is None and n_done == n_input,
    }
    out.update(extra or {})
    if input_path is not None:
        out["input"] = input_path
    if error is not None:
        out["error"] = error
    return out


# ----------------------------------------------------------------------------- runner


def run_sequence(
    frames: Any,
    out_dir: str | os.PathLike,
    *,
    masks: Any = None,
    options: TrackerOptions = TrackerOptions(),
    spacing: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    on_frame: Callable[[int, FrameState, np.ndarray, np.ndarray], None] | None = None,
    segmenter: Segmenter | None = None,
    outline_points: int = OUTLINE_POINTS,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    reader: str = "auto",
    overlap: OverlapOrder | bool = True,
    image_border: str = "cut",
    fill_labels: bool = True,
) -> RunSummary:
    """Run active part decomposition on a sequence and write the results folder.

    Args:
        frames: a :class:`torch_artseg.io.FrameSource` (:func:`~torch_artseg.io.open_frames`),
            a ``uint8`` array ``(T, H, W, 3)`` RGB, or any iterable of ``(index, frame)``
            (frames ``uint8 (H, W, 3)`` RGB) with ``len()`` and ``image_size`` ``(W, H)``
            (``names``, one per frame, is used in messages when present).
        out_dir: the results folder ``DIR`` (created; earlier results in it are replaced).
        masks: optional silhouettes, one per frame: a :class:`~torch_artseg.io.MaskSource`
            (:func:`~torch_artseg.io.open_masks`) or a sequence of ``bool (H, W)`` arrays
            (nonzero = object). Default None: the object is separated from the background
            by a :class:`~torch_artseg.io.Segmenter`.
        options: :class:`~torch_artseg.segmentation.tracker.TrackerOptions` (default
            options).
        spacing: distance between contour points in px (> 0). Default None: relative to
            the object's size, ``perimeter / 300`` clipped to ``[1, 3]`` px
            (:func:`auto_spacing`), chosen per frame.
        progress: optional ``callback(frame_index, n_frames)`` called after each finished
            frame (``frame_index`` from 0, ``n_frames = len(frames)``).
        on_frame: optional ``callback(frame_index, state, contour, labels)`` called after
            each frame's tracker step, before its outputs are written: ``state`` the
            tracker's :class:`~torch_artseg.segmentation.tracker.FrameState` (its
            ``weights (B, N)`` assign the contour points to ``state.parts``), ``contour``
            the ``(N, 2)`` float64 contour points (px) given to the tracker, ``labels``
            the frame's ``uint8 (H, W)`` part-id image. For callers that build on the
            segmentation (e.g. :mod:`torch_artseg.pipeline_camera`); default None.
        segmenter: the :class:`~torch_artseg.io.Segmenter` to use (default: a new one with
            default options); ignored when ``masks`` is given.
        outline_points: points per part outline for labels and overlays (default 128).
        dtype, device: of the tracker's computation (default float64 on the CPU).
        reader: where the frames are read and separated from the background, ahead of
            the tracker: ``"process"``, a forked child process (Linux; its Python work
            then never holds the tracker's GIL: about 10 % faster on two cores),
            ``"thread"``, a thread of this process, or ``"auto"`` (default): a process
            where :func:`process_reader_available`, else a thread. Both give the same
            results. In a process, the frames' iterator and ``segmenter`` are used in the
            child (a copy): the ``segmenter`` object given here is not updated, and a
            custom one should not run torch there (a forked child's torch thread pool can
            hang): use ``"thread"`` for such a one.
        overlap: how the pixels where two joined parts' capsules overlap are labelled:
            True (default) learns from the frames which part is drawn in front at each
            joint (:class:`~torch_artseg.segmentation.overlap.OverlapOrder` with default
            options) and keeps the nearest part's label until the shading shows it; False
            always labels the nearest part; an ``OverlapOrder`` is used (and updated) as
            given.
        image_border: where the object runs out of the image its outline follows the
            image border (the points within a pixel of the outermost pixel centres,
            :func:`~torch_artseg.io.points_inside_image`). ``"cut"`` (default): those
            points exert no force on the parts whose length is held (the tracker's
            ``step(border=...)``): a link that leaves the picture keeps its known length
            instead of being pushed back to where the picture ends; and the outline's
            corners next to them are not taken for kinks. ``"keep"``: they are the
            object's outline for every part. Frames whose silhouette does not touch
            the border are the same either way.
        fill_labels: also label the pixels inside a part's capsule that the silhouette
            misses where the silhouette surrounds them (its closing by half the thinnest
            part's half-width: a streak or hole that a link's shading cut; away from an
            occluder's cut; never with ``masks``). Default True. False: the labels are the
            silhouette's pixels and the dark rim the segmenter found
            (:attr:`~torch_artseg.io.Segmentation.rim`) only. Until session 35 a capsule's
            whole inside was filled, beyond the silhouette's outline too: that labelled
            background wherever a capsule fits its data only roughly (an elastic rod bent
            beyond its model's bending: 15 % of its area, a part across two links: 47 %).

    Returns:
        :class:`RunSummary`; ``summary`` is what ``DIR/summary.json`` holds: the keys of
        the contract (DESIGN.md section 6) plus ``input_frames``, ``complete``,
        ``contour_spacing`` (the last frame's), ``input`` (when known) and, per
        established joint, ``position`` ``[x, y]`` at the last frame.

    Raises:
        InputError: a frame cannot be read or has the wrong size, no object is found in
            it (or its mask is empty), or the object is too small to fit. The message
            names the frame. All outputs of the earlier frames are kept and
            ``summary.json`` describes them (``frames`` = number of finished frames,
            ``complete`` false, ``error`` the message).
        ValueError, TypeError: invalid arguments.

        RuntimeError: the tracker failed on a valid frame (an internal error; the original
            exception is chained).

    Any other exception (or an interrupt) also leaves the finished frames' outputs and
    an up-to-date summary before it propagates.
    """
    source = _as_source(frames)
    if spacing is not None and not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing: expected None or a number of pixels > 0, got {spacing!r}")
    if not isinstance(options, TrackerOptions):
        raise TypeError(f"options: expected a TrackerOptions, got {type(options).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable(frame_index, n_frames), got {type(progress).__name__}")
    if on_frame is not None and not callable(on_frame):
        raise TypeError(f"on_frame: expected a callable(frame_index, state, contour, labels), "
                        f"got {type(on_frame).__name__}")
    if not isinstance(fill_labels, bool):
        raise TypeError(f"fill_labels: expected a bool, got {type(fill_labels).__name__}")
    if image_border not in ("cut", "keep"):
        raise ValueError(f"image_border: expected 'cut' or 'keep', got {image_border!r}")
    if reader not in ("auto", "process", "thread"):
        raise ValueError(f"reader: expected 'auto', 'process' or 'thread', got {reader!r}")
    use_process = reader != "thread" and process_reader_available()
    if reader == "process" and not use_process:
        raise ValueError("reader='process' needs the 'fork' start method (Linux) and a process that may "
                         "have children (not a daemonic one); use 'thread' or 'auto'")
    if not isinstance(outline_points, int) or outline_points < 8:
        raise ValueError(f"outline_points: expected an int >= 8, got {outline_points!r}")
    if isinstance(overlap, OverlapOrder):
        order = overlap
    elif isinstance(overlap, bool):
        order = OverlapOrder() if overlap else None
    else:
        raise TypeError(f"overlap: expected a bool or an OverlapOrder, got {type(overlap).__name__}")
    n_frames = len(source)
    if n_frames < 1:
        raise InputError("the input holds no frames")
    image_size = tuple(int(s) for s in source.image_size)
    w, h = image_size
    names = getattr(source, "names", None)
    names = list(names) if names is not None else None
    input_path = str(source.path) if getattr(source, "path", None) is not None else None
    if masks is not None and len(masks) != n_frames:
        raise InputError(f"{len(masks)} masks for {n_frames} frames; expected one mask per frame")

    writer = ResultsWriter(out_dir, image_size=image_size, part_columns=PART_COLUMNS)
    seg = segmenter if segmenter is not None else Segmenter()
    tracker = ArticulatedTracker(options=options, dtype=dtype, device=device)
    occlusion, merged = OcclusionDetector(), False
    start = time.perf_counter()
    state: FrameState | None = None
    caps: list = []  # the last frame's part capsules
    n_done = 0
    used_spacing: float | None = spacing

    def summary(error: str | None = None) -> dict:
        return summary_dict(n_done=n_done, image_size=image_size, tracker=tracker, state=state,
                            seconds=time.perf_counter() - start, n_input=n_frames, input_path=input_path,
                            error=error,
                            extra=None if used_spacing is None else {"contour_spacing": float(used_spacing)})

    writer.write_summary(summary())
    output = _BackgroundWriter()
    it = iter(source)

    def load(t: int):
        """Read frame ``t`` and separate the object (step 1): ``(frame, mask, score,
        background)``; runs on the reader thread, frame after frame in order."""
        label = _frame_label(t, names)
        frame = np.asarray(_next_frame(it, t, n_frames))
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise InputError(f"frame {label}: expected a uint8 RGB image (H, W, 3), got {frame.dtype} {frame.shape}")
        if frame.shape[:2] != (h, w):
            raise InputError(
                f"frame {label} has size {frame.shape[1]}x{frame.shape[0]} (WxH) but the "
                f"sequence's frames are {w}x{h}; all frames must have the same size"
            )
        if masks is not None:
            try:
                mask = np.asarray(masks[t]) != 0
            except InputError as exc:
                raise InputError(f"frame {t}: {exc}") from None
            if mask.shape != (h, w):
                raise InputError(f"mask of frame {label} has shape {mask.shape}; expected ({h}, {w})")
            if not mask.any():
                raise InputError(f"no object in frame {label}: its mask is empty")
            return frame, mask, None, None, None, None
        s = seg.segment(frame, name=label)
        try:  # the outline of the silhouette as it is, used unless the occluder test cuts it
            outline = _outline(s.mask, s.score, spacing)
        except ValueError:  # an outline that cannot be drawn is reported on the main thread
            outline = None
        return frame, s.mask, s.score, s.background, outline, s.rim

    # reading and separating the next frames overlaps with the tracker's work on this one
    reader = (_ProcessPrefetch if use_process else _Prefetch)(load, n_frames)
    try:
        for t in range(n_frames):
            label = _frame_label(t, names)
            try:
                frame, mask, score, background, outline, rim = reader.get(t)
                raw = mask
                # 1. silhouette
                if masks is not None:
                    visible = mask
                else:
                    # an occluder in front of the object joins the silhouette: while pixels
                    # of a colour foreign to the object's (learnt so far) are found in it, cut
                    # them out, fit the largest remaining piece and label all visible pieces
                    # the parts' outlines in the last frame: a foreign blob inside them whose
                    # colour is the object's lit by a highlight is the object's own
                    expected = None if not caps else label_pixels(mask, caps, margin=EXPECTED_MARGIN) > 0
                    occ = occlusion.step(frame, mask, background=background, expected=expected)
                    mask, visible, merged = occ.mask, occ.visible, occ.occluded
                # 2. contour (drawn by the reader already when the silhouette is unchanged)
                if outline is None or not (mask is raw or np.array_equal(mask, raw)):
                    outline = _outline(mask, score, spacing)
                pts, used_spacing = outline
                if merged and occ.foreign.any():
                    # an occluder may cut the object in pieces: every visible piece's outline
                    # is data; along the cut the outline follows the occluder's edge, not
                    # the object's: those points are left out (the parts behind coast)
                    pieces = [pts] + [extract_contour(p, score=score, spacing=float(used_spacing))
                                      for p in silhouette_components(visible & ~mask,
                                                                     min_fraction=PIECE_FRACTION)
                                      if p.sum() >= PIECE_FRACTION * mask.sum()]
                    cut = [q[points_away_from(q, occ.foreign)] for q in pieces]
                    if sum(len(q) for q in cut) >= MIN_CONTOUR_POINTS:
                        pts = np.concatenate(cut, 0)
                if len(pts) < MIN_CONTOUR_POINTS:
                    raise InputError(
                        f"the object in frame {label} is too small: its outline has {len(pts)} "
                        f"points at {used_spacing:g} px spacing (at least {MIN_CONTOUR_POINTS} needed)"
                    )
                border = ~points_inside_image(pts, image_size) if image_border == "cut" else None
            except InputError:
                raise
            except ValueError as exc:  # e.g. an empty mask reported by extract_contour
                raise InputError(f"frame {label}: {exc}") from None
            # 3. tracker, 4. outputs. The inputs are valid here: a ValueError or TypeError
            # is an internal failure, not the user's, and is reported as such.
            try:
                state = tracker.step(torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float64)),
                                     occluded=merged, border=None if border is None else torch.from_numpy(border))
                outlines = _outlines(state, outline_points)
                caps = capsules(state.params, [p.id for p in state.parts], state.joints)
                joints_xy = [tuple(float(v) for v in x.detach().reshape(-1)[:2]) for _, x in state.joints]
                pairs = [(j.a, j.b, np.array(xy)) for (j, _), xy in zip(state.joints, joints_xy)]
                cut = None
                if merged and caps:
                    # the occluder cut out of the silhouette, its edge and its shadow
                    wmax = max(float(c.vertex_widths().max()) for c in caps)
                    cut = within_distance((raw & ~visible) | occ.foreign, wmax)
                # (the occluder test learns the object's colours from the capsules' inside too,
                # filled or not: as it has since session 2)
                near, labels = _frame_labels(frame, visible, caps, pairs, fill=fill_labels and masks is None,
                                             fill_near=masks is None, cut=cut, order=order, rim=rim)
                overlay = draw_overlay(frame, parts=outlines, joints=joints_xy)
            except (ValueError, TypeError) as exc:
                raise RuntimeError(f"fitting frame {label} failed: {type(exc).__name__}: {exc}") from exc
            if masks is None and not merged:
                occlusion.learn(frame, near > 0)
            if on_frame is not None:
                on_frame(t, state, pts, labels)
            n_done = t + 1
            output.submit(_write_outputs, writer, t, labels, overlay, _part_rows(t, state),
                          _joint_rows(t, state), summary())
            logger.debug("frame %d: %d parts, %d joints, split=%s", t, len(state.parts),
                         len(state.joints), state.split)
            if progress is not None:
                progress(t, n_frames)
        output.drain()
    except InputError as exc:
        output.drain(quiet=True)  # every finished frame's outputs are on disk first
        writer.write_summary(summary(error=str(exc)))
        raise
    except BaseException as exc:
        output.drain(quiet=True)
        _record_failure(writer, summary, exc, logger)
        raise
    finally:
        reader.close()
        output.close()
    final = summary()
    writer.write_summary(final)
    seconds = float(final["timing"]["seconds"])
    return RunSummary(final, Path(out_dir), seconds, float(final["timing"]["frames_per_second"]))


# ----------------------------------------------------------------------------- helpers


def _outline(mask: np.ndarray, score: np.ndarray | None, spacing: float | None) -> tuple[np.ndarray, float]:
    """The silhouette's contour ``(N, 2)`` and its spacing in px: ``spacing``, or with
    None :func:`auto_spacing` of its perimeter."""
    if spacing is None:
        pts = extract_contour(mask, score=score, spacing=1.0)
        used = auto_spacing(_perimeter(pts))
        if used != 1.0:
            pts = resample_contour(pts, used)
        return pts, used
    return extract_contour(mask, score=score, spacing=float(spacing)), float(spacing)


def _write_outputs(writer: ResultsWriter, t: int, labels: np.ndarray, overlay: np.ndarray,
                   part_rows: list, joint_rows: list, summary: dict) -> None:
    """One frame's outputs, in the order a reader may rely on: images, tables, summary."""
    writer.write_frame(t, labels=labels, overlay=overlay)
    writer.add_part_rows(part_rows)
    writer.add_joint_rows(joint_rows)
    writer.write_summary(summary)


class _Prefetch:
    """Runs ``load(t)`` for ``t = 0 .. n - 1`` in order on one background thread, up to
    ``depth`` frames ahead of :meth:`get`; an error of ``load(t)`` is raised by ``get(t)``."""

    def __init__(self, load: Callable[[int], Any], n: int, depth: int = 2) -> None:
        self._pool, self._task = self._start(load)
        self._n = n
        self._futures = {t: self._submit(t) for t in range(min(depth, n))}
        self._next = len(self._futures)

    def _start(self, load: Callable[[int], Any]) -> tuple[Any, Callable[[int], Any]]:
        """The executor (one worker) and the task it runs for each frame index."""
        from concurrent.futures import ThreadPoolExecutor

        return ThreadPoolExecutor(max_workers=1, thread_name_prefix="artseg-reader"), load

    def _submit(self, t: int) -> Any:
        return self._pool.submit(self._task, t)

    def get(self, t: int) -> Any:
        fut = self._futures.pop(t)
        try:
            return fut.result()
        finally:
            if self._next < self._n:
                self._futures[self._next] = self._submit(self._next)
                self._next += 1

    def close(self) -> None:
        for fut in self._futures.values():
            fut.cancel()
        self._pool.shutdown(wait=True)


#: The reader process's ``load`` function (set in that process by :func:`_start_reader`).
_READER_LOAD: Callable[[int], Any] | None = None


def _start_reader(load: Callable[[int], Any]) -> None:
    """Initialiser of the reader process: keep ``load``; an interrupt is the main process's
    to handle (it closes the reader)."""
    global _READER_LOAD
    import signal

    _READER_LOAD = load
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _load_in_reader(t: int) -> Any:
    return _READER_LOAD(t)


def process_reader_available() -> bool:
    """Whether :func:`run_sequence` can separate frames in a reader process
    (``reader="process"``): on Linux, which offers the ``fork`` start method (macOS has
    it too, but forking a process with threads is not safe there), and not inside a
    daemonic process (e.g. a ``multiprocessing.Pool`` worker), which may not have children."""
    import multiprocessing
    import sys

    return (sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


class _ProcessPrefetch(_Prefetch):
    """:class:`_Prefetch` with ``load`` run in a forked child process, frame after frame in
    order (one worker, which keeps the state ``load`` carries, e.g. a Segmenter's
    background model). Its Python work then never holds the tracker's GIL. ``load``'s
    results and errors must pickle (NumPy arrays, :class:`InputError`); the process
    starts from a copy of this one, so ``load`` needs no pickling."""

    def _start(self, load: Callable[[int], Any]) -> tuple[Any, Callable[[int], Any]]:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_start_reader, initargs=(load,))
        return pool, _load_in_reader

    def _submit(self, t: int) -> Any:
        import warnings

        # the first submit forks; Python >= 3.12 warns that a multi-threaded process forks
        # (the torch and OpenCV thread pools): the child runs only the frame reading and
        # the Segmenter
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*fork.*", category=DeprecationWarning)
            return super()._submit(t)


class _BackgroundWriter:
    """Writes each frame's outputs on one background thread, in submission order, while
    the next frame is processed (PNG encoding and file writes release the GIL). At most
    ``depth`` frames wait; an error of a write is raised at the next submit or drain."""

    def __init__(self, depth: int = 3) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="artseg-writer")
        self._pending: list = []
        self._depth = depth

    def submit(self, fn, *args) -> None:
        while self._pending and (self._pending[0].done() or len(self._pending) >= self._depth):
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(fn, *args))

    def drain(self, *, quiet: bool = False) -> None:
        """Wait for every submitted write; re-raise the first error unless ``quiet``."""
        first = None
        while self._pending:
            try:
                self._pending.pop(0).result()
            except Exception as exc:  # keep waiting for the others
                if first is None:
                    first = exc
                else:
                    logger.exception("a background write failed")
        if first is not None:
            if not quiet:
                raise first
            logger.error("a background write failed: %s", first)

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def write_synthetic_frames(seq: Any, folder: str | os.PathLike) -> list[Path]:
    """Write a sequence's frames as ``folder/NNNN.png`` (4-digit index from 0).

    Args:
        seq: a :class:`torch_artseg.data.synthetic.SyntheticSequence` (its ``frames``
            are used) or a ``uint8`` array ``(T, H, W, 3)`` RGB.
        folder: created if needed.

    Returns:
        The written paths, in frame order (PNG: lossless, so
        :func:`~torch_artseg.io.open_frames` reads the same pixels back).
    """
    frames = np.asarray(getattr(seq, "frames", seq))
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[3] != 3:
        raise ValueError(
            f"seq: expected a SyntheticSequence or uint8 frames (T, H, W, 3), got "
            f"{frames.dtype} {frames.shape}"
        )
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [write_png(folder / ResultsWriter.frame_name(i), f) for i, f in enumerate(frames)]


def _read_table(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"'{path}' does not exist; expected the results folder of 'artseg fit'")
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _num(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def plot_run(out_dir: str | os.PathLike, *, filename: str = "parameters.png") -> Path:
    """Plot the parts' parameters and the joints over time from a results folder.

    Four panels sharing the frame axis: each part's orientation angle (unwrapped) and
    bending angle (degrees), its rms error of fit (px), and each established joint's
    ``x`` (solid) and ``y`` (dashed) position (px). Part colours are those of the
    overlays (:func:`torch_artseg.io.part_color`).

    Args:
        out_dir: a results folder written by :func:`run_sequence` (reads ``parts.csv``
            and ``joints.csv``).
        filename: name of the image written in ``out_dir`` (default ``parameters.png``).

    Returns:
        The path of the PNG (written atomically).

    Raises:
        ImportError: matplotlib is not installed (install the ``plot`` extra).
        FileNotFoundError: ``parts.csv`` or ``joints.csv`` is missing.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        raise ImportError(
            "plotting needs matplotlib, which is not installed; install the 'plot' extra: "
            "pip install 'torch_artseg[plot]'"
        ) from None
    from .io import part_color

    out_dir = Path(out_dir)
    parts = _read_table(out_dir / "parts.csv")
    joints = _read_table(out_dir / "joints.csv")

    by_part: dict[int, dict[str, list[float]]] = {}
    for r in parts:
        d = by_part.setdefault(int(r["part"]), {"frame": [], "angle": [], "bend_angle": [], "rms": []})
        for k in d:
            d[k].append(_num(r[k]))
    by_joint: dict[int, dict[str, Any]] = {}
    for r in joints:
        d = by_joint.setdefault(int(r["joint"]), {"frame": [], "x": [], "y": [],
                                                   "parts": (r["part_a"], r["part_b"])})
        for k in ("frame", "x", "y"):
            d[k].append(_num(r[k]))

    fig = Figure(figsize=(9.0, 10.0), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    for pid in sorted(by_part):
        d = by_part[pid]
        col = tuple(c / 255.0 for c in part_color(pid))
        fr = np.asarray(d["frame"])
        ang = np.asarray(d["angle"])
        ok = np.isfinite(ang)
        if ok.any():
            ang = ang.copy()
            ang[ok] = np.unwrap(ang[ok])
        kw = dict(color=col, label=f"part {pid}", marker="." if len(fr) < 30 else None)
        axes[0].plot(fr, np.degrees(ang), **kw)
        axes[1].plot(fr, np.degrees(np.asarray(d["bend_angle"])), **kw)
        axes[2].plot(fr, d["rms"], **kw)
    for k, jid in enumerate(sorted(by_joint)):
        d = by_joint[jid]
        col = f"C{k % 10}"
        a, b = d["parts"]
        axes[3].plot(d["frame"], d["x"], color=col, label=f"joint {jid} ({a}-{b}) x")
        axes[3].plot(d["frame"], d["y"], color=col, linestyle="--", label=f"joint {jid} y")
    if not by_joint:
        axes[3].text(0.5, 0.5, "no established joint", transform=axes[3].transAxes,
                     ha="center", va="center", color="0.4")
    axes[0].set_ylabel("orientation (deg)")
    axes[1].set_ylabel("bending angle (deg)")
    axes[2].set_ylabel("rms error (px)")
    axes[3].set_ylabel("joint position (px)")
    axes[3].set_xlabel("frame")
    axes[3].xaxis.set_major_locator(MaxNLocator(integer=True))
    axes[0].set_title(f"artseg: parts and joints over time ({out_dir.name})")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(out_dir / filename, buf.getvalue())


# ----------------------------------------------------------------------------- ground truth


class JointMatch(NamedTuple):
    """A found joint matched to a true joint of a synthetic sequence.

    Attributes:
        joint: id of the found (established) joint.
        true_joint: index of the matched true joint (0 = between links 1 and 2), or None
            when there are more found joints than true ones.
        frames: number of frames the found joint was reported.
        mean_error: mean distance (px) to the true joint over those frames (NaN if
            unmatched).
        last_error: distance (px) at the last of those frames (NaN if unmatched).
    """

    joint: int
    true_joint: int | None
    frames: int
    mean_error: float
    last_error: float


class GroundTruthComparison(NamedTuple):
    """:func:`compare_to_ground_truth`'s result: ``true_parts`` (links of the sequence),
    ``found_parts`` (parts alive at the end of the run), ``true_joints`` and ``joints``
    (one :class:`JointMatch` per established joint)."""

    true_parts: int
    found_parts: int
    true_joints: int
    joints: list


def compare_to_ground_truth(seq: Any, out_dir: str | os.PathLike) -> GroundTruthComparison:
    """Compare a results folder with a synthetic sequence's ground truth.

    Each established joint of ``joints.csv`` is matched to the true joint
    (``seq.joints (T, K-1, 2)``) of smallest mean distance over the frames it was
    reported, greedily and one to one (the closest pair first).

    Args:
        seq: the :class:`~torch_artseg.data.synthetic.SyntheticSequence` the run was made on.
        out_dir: the results folder (reads ``summary.json`` and ``joints.csv``).

    Returns:
        :class:`GroundTruthComparison`.
    """
    import json

    out_dir = Path(out_dir)
    summary_path = out_dir / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"'{summary_path}' does not exist; expected the results folder of a run")
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    true_xy = np.asarray(seq.joints, dtype=np.float64)  # (T, K-1, 2)
    T = true_xy.shape[0]
    n_true = true_xy.shape[1] if true_xy.ndim == 3 else 0
    rows = _read_table(out_dir / "joints.csv")
    tracks: dict[int, list[tuple[int, float, float]]] = {}
    for r in rows:
        f = int(r["frame"])
        if 0 <= f < T:
            tracks.setdefault(int(r["joint"]), []).append((f, _num(r["x"]), _num(r["y"])))
    cost: list[tuple[float, int, int]] = []
    errors: dict[tuple[int, int], tuple[float, float]] = {}
    for jid, tr in tracks.items():
        fr = np.array([t[0] for t in tr])
        xy = np.array([[t[1], t[2]] for t in tr])
        for k in range(n_true):
            d = np.linalg.norm(xy - true_xy[fr, k], axis=1)
            mean = float(np.nanmean(d)) if np.isfinite(d).any() else float("inf")
            errors[(jid, k)] = (mean, float(d[-1]))
            cost.append((mean, jid, k))
    cost.sort()
    matched: dict[int, int] = {}
    used: set[int] = set()
    for _, jid, k in cost:
        if jid not in matched and k not in used:
            matched[jid] = k
            used.add(k)
    joints = []
    for jid in sorted(tracks):
        k = matched.get(jid)
        mean, last = errors[(jid, k)] if k is not None else (float("nan"), float("nan"))
        joints.append(JointMatch(jid, k, len(tracks[jid]), mean, last))
    return GroundTruthComparison(int(getattr(seq, "n_links", n_true + 1)), len(summary.get("parts", [])),
                                 n_true, joints)
