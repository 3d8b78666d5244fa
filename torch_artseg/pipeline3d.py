"""End-to-end runner for 3D point-cloud sequences: clouds in, the results folder out.

:func:`run_point_cloud_sequence` takes a sequence of point clouds (a folder opened with
:func:`torch_artseg.io.pointclouds.open_point_clouds`, a
:class:`~torch_artseg.data.synthetic3d.PointCloudSequence`, a ``(T, N, 3)`` array or a
list of ``(N_t, 3)`` arrays) and, frame after frame, feeds it to
:class:`~torch_artseg.segmentation.tracker3d.ArticulatedTracker3D` (fit, monitor, split,
joints) and writes the results contract of DESIGN.md section 6 with the 3D changes:

- ``summary.json``: as in 2D, with ``"image_size": null``; per established joint its last
  ``position`` ``[x, y, z]``; ``input_frames``, ``complete``, ``points`` (the last frame's
  point count), ``one_sided`` (whether the clouds were taken for one-sided scans,
  :class:`~torch_artseg.segmentation.tracker3d.Tracker3DOptions`) and ``input`` when known;
- ``joints.csv``: ``frame,joint,part_a,part_b,x,y,z``;
- ``parts.csv``: ``frame,part,`` then :data:`PART_COLUMNS_3D`;
- ``labels/NNNN.npy``: uint8 ``(N,)``, the part id of every input point (0: none);
- ``overlay/NNNN.png``: an orthographic view of the points coloured by part, with the
  parts' outlines (their model x-y sections) and the joints; the view is fixed by the
  first frame's principal axes.

Everything is written atomically per file and the summary is rewritten after each frame,
so a crash or a bad frame mid-sequence leaves a consistent folder describing the finished
frames. :func:`compare_point_cloud_to_ground_truth` scores a run on a synthetic sequence.
Coordinates are those of the clouds; angles are radians. This module never prints.
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Sequence

import numpy as np
import torch

from .io import InputError, ResultsWriter, draw_overlay, part_color
from .models.part import PartModel
from .pipeline import _frame_label, _next_frame, _record_failure, summary_dict
from .segmentation.tracker3d import ArticulatedTracker3D, FrameState3D, Tracker3DOptions

__all__ = [
    "PART_COLUMNS_3D",
    "MIN_POINTS",
    "PointCloudRunSummary",
    "run_point_cloud_sequence",
    "PointCloudJointMatch",
    "PointCloudComparison",
    "compare_point_cloud_to_ground_truth",
]

logger = logging.getLogger(__name__)

#: Columns of the 3D ``parts.csv``: frame, part id, centre ``x, y, z``, rotation quaternion
#: ``qw, qx, qy, qz`` (wxyz, model -> world; the model's major axis is its ``y``), shape
#: (``a0`` scale, ``a1, a2, a3`` semi-axes in units of ``a0``, ``a2`` along the major axis,
#: squareness ``eps1, eps2``, ``taper``), piecewise bending (``b0`` curvature, zone
#: ``[b1, b2]``), ``bend_angle = b0 (b2 - b1)`` (radians), the point-to-plane rms error of
#: fit and the number of (subsampled) points the part was fitted to.
PART_COLUMNS_3D: tuple[str, ...] = (
    "frame", "part", "x", "y", "z", "qw", "qx", "qy", "qz", "a0", "a1", "a2", "a3", "eps1", "eps2",
    "taper", "b0", "b1", "b2", "bend_angle", "rms",
)

#: The tracker needs at least this many points per frame.
MIN_POINTS = 32

_OVERLAY_SIZE = (480, 360)


class PointCloudRunSummary(NamedTuple):
    """What :func:`run_point_cloud_sequence` returns: ``summary`` (the content of
    ``summary.json``), ``out_dir``, ``seconds`` and ``frames_per_second``."""

    summary: dict
    out_dir: Path
    seconds: float
    frames_per_second: float


class _ListClouds:
    def __init__(self, clouds: Sequence[Any], names: Sequence[str] | None = None) -> None:
        self._clouds = clouds
        self.names = list(names) if names is not None else [f"#{i}" for i in range(len(clouds))]

    def __len__(self) -> int:
        return len(self._clouds)

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        for i in range(len(self._clouds)):
            yield i, self._clouds[i]


def _as_source(clouds: Any):
    pts = getattr(clouds, "points", None)
    if isinstance(pts, np.ndarray) and pts.ndim == 3:  # a PointCloudSequence
        return _ListClouds(pts)
    if isinstance(clouds, np.ndarray):
        if clouds.ndim != 3 or clouds.shape[2] != 3:
            raise ValueError(f"clouds: expected an array (T, N, 3), got shape {clouds.shape}")
        return _ListClouds(clouds)
    if hasattr(clouds, "__iter__") and hasattr(clouds, "__len__"):
        if hasattr(clouds, "files"):  # a PointCloudSource: lazy
            return clouds
        return _ListClouds(list(clouds))
    raise TypeError("clouds: expected a PointCloudSource (open_point_clouds), a PointCloudSequence, an array "
                    f"(T, N, 3) or a sequence of (N, 3) arrays, got {type(clouds).__name__}")


def _check_frame(arr: Any, label: str) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise InputError(f"frame {label}: expected real coordinates, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"frame {label}: expected points of shape (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"frame {label}: the points hold NaN or infinite coordinates")
    if a.shape[0] < MIN_POINTS:
        raise InputError(f"frame {label} holds {a.shape[0]} points; at least {MIN_POINTS} are needed")
    return np.ascontiguousarray(a, dtype=np.float64)


# ----------------------------------------------------------------------------- rows


def _part_rows(frame: int, state: FrameState3D) -> list[dict]:
    p = state.params
    bend = p.bending_angle().detach()
    rows = []
    for i, part in enumerate(state.parts):
        c = p.pose.translation[i].detach()
        q = p.pose.rotation[i].detach()
        e = p.shape.eps[i].detach()
        rows.append({
            "frame": frame, "part": int(part.id),
            "x": float(c[0]), "y": float(c[1]), "z": float(c[2]),
            "qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3]),
            "a0": float(p.shape.a0[i]), "a1": float(p.shape.a1[i]), "a2": float(p.shape.a2[i]),
            "a3": float(p.shape.a3[i]), "eps1": float(e[0]), "eps2": float(e[1]),
            "taper": float(p.deformation.taper[i]), "b0": float(p.deformation.b0[i]),
            "b1": float(p.deformation.b1[i]), "b2": float(p.deformation.b2[i]),
            "bend_angle": float(bend[i]), "rms": float(state.rms[i]),
        })
    return rows


def _joint_rows(frame: int, state: FrameState3D) -> list[dict]:
    rows = []
    for joint, x in state.joints:
        x = x.detach().reshape(-1)
        rows.append({"frame": frame, "joint": int(joint.id), "part_a": int(joint.a), "part_b": int(joint.b),
                     "x": float(x[0]), "y": float(x[1]), "z": float(x[2])})
    return rows


# ----------------------------------------------------------------------------- overlay


class _View(NamedTuple):
    centre: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows: image x, image y (down), depth
    scale: float  # px per unit
    size: tuple[int, int]


def _make_view(points: np.ndarray, size: tuple[int, int]) -> _View:
    c = points.mean(0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    ax = vt.copy()
    if np.linalg.det(ax) < 0:
        ax[2] = -ax[2]
    proj = (points - c) @ ax[:2].T
    ext = np.abs(proj).max(0).clip(1e-9)
    w, h = size
    # room for the object to move and bend: its first extent fills 55 % of the image
    scale = float(min(0.55 * w / (2 * ext[0]), 0.55 * h / (2 * ext[1])))
    return _View(c, ax, scale, size)


def _project(view: _View, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = (np.asarray(pts, np.float64) - view.centre) @ view.axes.T
    w, h = view.size
    xy = np.stack([w / 2 + view.scale * q[:, 0], h / 2 - view.scale * q[:, 1]], -1)
    return xy, q[:, 2]


def _overlay(view: _View, points: np.ndarray, labels: np.ndarray, state: FrameState3D) -> np.ndarray:
    w, h = view.size
    img = np.full((h, w, 3), 24, np.uint8)
    xy, depth = _project(view, points)
    order = np.argsort(depth)  # far first, near points drawn over them
    xi = np.rint(xy[order, 0]).astype(int)
    yi = np.rint(xy[order, 1]).astype(int)
    lut = np.array([(150, 150, 150)] + [part_color(i) for i in range(1, 256)], np.uint8)
    col = lut[labels[order]]
    for dx in (0, 1):
        for dy in (0, 1):
            x, y = xi + dx, yi + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            img[y[ok], x[ok]] = col[ok]
    outlines = []
    if state.parts:
        p = state.params
        t = p.pose.translation
        v = torch.arange(96, dtype=t.dtype, device=t.device) * (2 * math.pi / 96) - math.pi
        uv = torch.stack([torch.zeros_like(v), v], -1)  # the model's x-y section (latitude 0)
        with torch.no_grad():
            sec = PartModel.from_params(p, n_nodes=None)(uv).cpu().numpy()
        for part, s in zip(state.parts, sec):
            if np.all(np.isfinite(s)):
                outlines.append((int(part.id), _project(view, s)[0]))
    joints = [tuple(_project(view, x.detach().cpu().numpy().reshape(1, 3))[0][0]) for _, x in state.joints]
    return draw_overlay(img, parts=outlines, joints=joints, thickness=1)


# ----------------------------------------------------------------------------- runner


def run_point_cloud_sequence(
    clouds: Any,
    out_dir: str | os.PathLike,
    *,
    options: Tracker3DOptions = Tracker3DOptions(),
    progress: Callable[[int, int], None] | None = None,
    overlay: bool = True,
    overlay_size: tuple[int, int] = _OVERLAY_SIZE,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> PointCloudRunSummary:
    """Run active part decomposition on a point-cloud sequence and write the results folder.

    Args:
        clouds: a :class:`~torch_artseg.io.pointclouds.PointCloudSource`, a
            :class:`~torch_artseg.data.synthetic3d.PointCloudSequence`, an array
            ``(T, N, 3)`` or a sequence of ``(N_t, 3)`` arrays (any units; N may vary).
        out_dir: the results folder (created; earlier results in it are replaced).
        options: :class:`~torch_artseg.segmentation.tracker3d.Tracker3DOptions`.
        progress: optional ``callback(frame_index, n_frames)`` after each finished frame.
        overlay: write ``overlay/NNNN.png`` (default True).
        overlay_size: ``(W, H)`` of the overlays in pixels (default 480 x 360).
        dtype, device: of the tracker's computation (default float64 on the CPU).

    Returns:
        :class:`PointCloudRunSummary`; ``summary`` is what ``summary.json`` holds (see
        the module docstring).

    Raises:
        InputError: a frame cannot be read, is not ``(N, 3)`` finite numbers or holds
            fewer than :data:`MIN_POINTS` points (the message names the frame); the
            finished frames' outputs are kept and the summary describes them
            (``complete`` false, ``error`` the message).
        ValueError, TypeError: invalid arguments.
        RuntimeError: the tracker failed on a valid frame (the original error is chained).
    """
    source = _as_source(clouds)
    if not isinstance(options, Tracker3DOptions):
        raise TypeError(f"options: expected a Tracker3DOptions, got {type(options).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable(frame_index, n_frames), got {type(progress).__name__}")
    if (not isinstance(overlay_size, (tuple, list)) or len(overlay_size) != 2
            or not all(isinstance(s, int) and s >= 16 for s in overlay_size)):
        raise ValueError(f"overlay_size: expected (W, H) ints >= 16, got {overlay_size!r}")
    n_frames = len(source)
    if n_frames < 1:
        raise InputError("the input holds no point clouds")
    names = getattr(source, "names", None)
    path = getattr(source, "path", None)
    input_path = str(path) if path is not None else None
    writer = ResultsWriter(out_dir, image_size=None, joint_dim=3, part_columns=PART_COLUMNS_3D,
                           labels_format="npy")
    tracker = ArticulatedTracker3D(options=options, dtype=dtype, device=device)
    start = time.perf_counter()
    state: FrameState3D | None = None
    n_done = 0
    n_points: int | None = None
    view: _View | None = None

    def summary(error: str | None = None) -> dict:
        extra = {"data": "point_cloud"}
        if n_points is not None:
            extra["points"] = int(n_points)
        if tracker.one_sided is not None:
            extra["one_sided"] = bool(tracker.one_sided)
        return summary_dict(n_done=n_done, image_size=None, tracker=tracker, state=state,
                            seconds=time.perf_counter() - start, n_input=n_frames, input_path=input_path,
                            error=error, dims=3, extra=extra)

    writer.write_summary(summary())
    it = iter(source)
    try:
        for t in range(n_frames):
            label = _frame_label(t, names)
            cloud = _next_frame(it, t, n_frames)
            pts = _check_frame(cloud, label)
            n_points = int(pts.shape[0])
            try:
                state = tracker.step(torch.from_numpy(pts))
                labels = state.labels.detach().cpu().numpy()
                if labels.size and int(labels.max()) > 255:
                    raise RuntimeError(f"part id {int(labels.max())} does not fit the uint8 labels")
                labels = labels.astype(np.uint8)
                img = None
                if overlay:
                    if view is None:
                        view = _make_view(pts, (int(overlay_size[0]), int(overlay_size[1])))
                    img = _overlay(view, pts, labels, state)
            except (ValueError, TypeError) as exc:
                raise RuntimeError(f"fitting frame {label} failed: {type(exc).__name__}: {exc}") from exc
            writer.write_frame(t, labels=labels, overlay=img)
            writer.add_part_rows(_part_rows(t, state))
            writer.add_joint_rows(_joint_rows(t, state))
            n_done = t + 1
            writer.write_summary(summary())
            logger.debug("frame %d: %d parts, %d joints, split=%s", t, len(state.parts), len(state.joints),
                         state.split)
            if progress is not None:
                progress(t, n_frames)
    except InputError as exc:
        writer.write_summary(summary(error=str(exc)))
        raise
    except BaseException as exc:
        _record_failure(writer, summary, exc, logger)
        raise
    final = summary()
    writer.write_summary(final)
    return PointCloudRunSummary(final, Path(out_dir), float(final["timing"]["seconds"]),
                                float(final["timing"]["frames_per_second"]))


# ----------------------------------------------------------------------------- ground truth


class PointCloudJointMatch(NamedTuple):
    """A found joint matched to a true joint of a synthetic sequence.

    joint: id of the found joint; true_joint: index of the matched true joint (0 = between
    links 1 and 2) or None (more found joints than true ones); frames: frames reported;
    median_error / last_error: distance to the true joint, median over those frames and
    at the last one (units of the clouds; NaN if unmatched).
    """

    joint: int
    true_joint: int | None
    frames: int
    median_error: float
    last_error: float


class PointCloudComparison(NamedTuple):
    """:func:`compare_point_cloud_to_ground_truth`'s result.

    true_parts / found_parts: links of the sequence and parts alive at the end;
    true_joints; joints: one :class:`PointCloudJointMatch` per found joint; size: the
    object's size (see :class:`~torch_artseg.data.synthetic3d.PointCloudSequence`);
    label_accuracy: fraction of points labelled with the part matched to their true link
    (best one-to-one matching per frame), over the frames from the last split on (all
    frames without a split); label_accuracy_last: at the last frame; split_frames: the
    frames of the splits.
    """

    true_parts: int
    found_parts: int
    true_joints: int
    joints: list
    size: float
    label_accuracy: float
    label_accuracy_last: float
    split_frames: list


def _read_table(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"'{path}' does not exist; expected the results folder of a run")
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _accuracy(found: np.ndarray, true: np.ndarray) -> float:
    """Best one-to-one matching of found ids to true ids (exhaustive over permutations)."""
    f_ids = [int(i) for i in np.unique(found) if i != 0]
    t_ids = [int(i) for i in np.unique(true) if i != 0]
    if not f_ids or not t_ids:
        return 0.0
    conf = np.array([[np.sum((found == a) & (true == b)) for b in t_ids] for a in f_ids], np.float64)
    best = 0.0
    if len(f_ids) <= len(t_ids):
        for perm in itertools.permutations(range(len(t_ids)), len(f_ids)):
            best = max(best, sum(conf[i, perm[i]] for i in range(len(f_ids))))
    else:
        for perm in itertools.permutations(range(len(f_ids)), len(t_ids)):
            best = max(best, sum(conf[perm[k], k] for k in range(len(t_ids))))
    return float(best / len(true))


def compare_point_cloud_to_ground_truth(seq: Any, out_dir: str | os.PathLike) -> PointCloudComparison:
    """Score a results folder against a synthetic point-cloud sequence's ground truth.

    Each found joint (rows of ``joints.csv``) is matched to the true joint
    (``seq.joints (T, K-1, 3)``) of smallest median distance over the frames it was
    reported, greedily and one to one. Labels come from ``labels/NNNN.npy`` against
    ``seq.labels``.

    Args:
        seq: the :class:`~torch_artseg.data.synthetic3d.PointCloudSequence` of the run.
        out_dir: the results folder.

    Returns:
        :class:`PointCloudComparison`.
    """
    out_dir = Path(out_dir)
    summary_path = out_dir / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"'{summary_path}' does not exist; expected the results folder of a run")
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    true_xyz = np.asarray(seq.joints, np.float64)
    T = true_xyz.shape[0]
    n_true = true_xyz.shape[1]
    tracks: dict[int, list[tuple[int, np.ndarray]]] = {}
    for r in _read_table(out_dir / "joints.csv"):
        f = int(r["frame"])
        if 0 <= f < T:
            tracks.setdefault(int(r["joint"]), []).append(
                (f, np.array([float(r["x"]), float(r["y"]), float(r["z"])])))
    errors: dict[tuple[int, int], tuple[float, float]] = {}
    cost = []
    for jid, tr in tracks.items():
        fr = np.array([t[0] for t in tr])
        xyz = np.stack([t[1] for t in tr])
        for k in range(n_true):
            d = np.linalg.norm(xyz - true_xyz[fr, k], axis=1)
            errors[(jid, k)] = (float(np.median(d)), float(d[-1]))
            cost.append((float(np.median(d)), jid, k))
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
        med, last = errors[(jid, k)] if k is not None else (float("nan"), float("nan"))
        joints.append(PointCloudJointMatch(jid, k, len(tracks[jid]), med, last))
    frames = int(summary.get("frames", 0))
    splits = [int(s["frame"]) for s in summary.get("splits", [])]
    first = max(splits) if splits else 0
    accs = []
    for t in range(min(frames, T)):
        path = out_dir / "labels" / f"{t:04d}.npy"
        if not path.is_file():
            continue
        found = np.load(path, allow_pickle=False)
        if found.shape != seq.labels[t].shape:
            continue
        accs.append((t, _accuracy(found, seq.labels[t])))
    after = [a for t, a in accs if t >= first]
    return PointCloudComparison(
        true_parts=int(seq.n_links), found_parts=len(summary.get("parts", [])), true_joints=n_true,
        joints=joints, size=float(seq.size),
        label_accuracy=float(np.mean(after)) if after else float("nan"),
        label_accuracy_last=float(accs[-1][1]) if accs else float("nan"), split_frames=splits)
