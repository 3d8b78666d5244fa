"""Frames seen by a calibrated perspective camera: 2D decomposition, 3D lift, 3D joints.

:func:`run_sequence_camera` is the ``artseg fit --camera perspective`` path (DESIGN.md §5).
The planar 2D pipeline (:func:`torch_artseg.pipeline.run_sequence`) assumes that the motion
plane is parallel to the image plane; when the camera is tilted away from the hinge axes
the image motion of a rigid link is no longer rigid (its image length changes with its
direction, foreshortening) and the 2D joints are off by several pixels. This runner

1. **segments** the sequence with the 2D active decomposition (which parts exist, which
   contour points and pixels belong to each part in each frame: the part count and the
   assignment survive a moderate tilt); it reads the per-frame results through
   ``run_sequence(on_frame=...)``, its own 2D outputs are discarded;
2. **estimates the motion plane** (:func:`estimate_motion_plane`) from the foreshortening
   of the links over the sequence, unless a plane is given;
3. **lifts** every part in every frame to a 3D superquadric tube on that plane with
   :func:`~torch_artseg.fitting.projected.fit_part_projected` through the camera
   (3-dof pose on the plane; warm-started from the part's previous frame; the shape is
   free during the part's first frames, then held at their median: the links are rigid);
4. **solves each joint in 3D** over all frames where both its parts were fitted, with
   :func:`~torch_artseg.segmentation.joints.solve_joint_robust` (d = 3) and the 2D
   tracker's noise model: a middle link (both its ends are joints) is located along its
   axis only by its joints, so its axial noise is large, and a prior holds the joint near
   both links' centrelines and on the plane (a capsule chain's hinges lie on the links'
   axes); the joint is projected to the image. Under a tilted view the 2D decomposition
   may miss a joint (its test of rigid image motion fails under foreshortening): two
   never-split parts whose labels touch in most frames get a candidate joint, kept when
   the joint carried by each part agrees in 3D (``CameraOptions.max_joint_discrepancy``
   half-widths) and reported from the first frame of contact;
5. writes the results contract of DESIGN.md §6 (see :func:`run_sequence_camera`).

What the image determines (monocular, known K)
----------------------------------------------
* **Plane orientation** (2 dof): observable from foreshortening when links rotate in
  the plane. The hinge centres lie on the links' axes, so the image of a hinge is the
  intersection of its two links' image axes (a projective invariant), and the centre of
  a free end's cap lies on its link's axis one half-width in from the tip; a rigid link
  keeps its length between these points *in the plane*. The links are those never split,
  measured in every frame from a few frames after they appear (not only from the frame a
  joint was established). The estimate is the plane normal whose back-projection keeps each
  link's length most nearly constant (a robust, Geman-McClure, sum over frames of the
  log-length deviations from each link's median, minimised by a grid then pattern search
  over tilt and tilt direction). Under near-orthographic viewing a tilt ``+alpha`` and its
  mirror ``-alpha`` give nearly the same lengths (exactly the same under orthographic
  projection); the links' image widths separate them: a link of radius ``r`` at depth ``Z``
  is ``f r / Z`` wide, so the same robust sum over each link's ``log(half-width x depth)``
  deviations (its radius, constant) is added to the cost, which sees the plane's depth
  gradient across the image (the mirror plane would give nearly the same image joints). **Model selection**: the tilted plane is used only when its cost
  is below ``CameraOptions.tilt_evidence`` (0.3) times the fronto-parallel plane's; else
  the fronto-parallel plane is kept (``plane_source = "fronto_parallel"``, the 2D path's
  assumption), as it is without links that rotate in the plane (no joint, or too little
  motion). A wrong large tilt costs the lift more than the fronto-parallel plane does.
* **Plane offset / scale**: not observable: scaling the scene about the camera centre
  leaves the images unchanged. Convention: the plane passes through the point at
  camera depth ``reference_depth`` on the viewing ray through the centroid of the first
  frame's contour. The default ``reference_depth = sqrt(fx fy)`` makes one world unit
  about one pixel at the object. All 3D outputs (``parts.csv`` positions and sizes,
  ``joints.csv`` ``z``) are in these units; image coordinates are scale-free.

Conventions: pixels ``(x, y)`` = (column, row), origin at the centre of the top-left
pixel; world = the camera's world frame (the camera frame when the camera has no
extrinsics: ``+z`` forward, ``+y`` down); angles in radians; quaternions wxyz. This module
never prints and never seeds a global random generator.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import torch
from torch import Tensor

from .fitting.fit import fit_part
from .fitting.projected import MotionPlane, fit_part_projected, init_projected
from .geometry.projection import PerspectiveCamera
from .io import InputError, ResultsWriter, Segmenter, draw_overlay
from .models.part import PartParams, Shape, cat_params, contour_u_even, part_points
from .pipeline import _as_source, _record_failure, run_sequence
from .pipeline3d import PART_COLUMNS_3D, _joint_rows, _part_rows
from .segmentation.joints import link_point_noise, solve_joint_robust
from .segmentation.tracker import FrameState, TrackerOptions
from .segmentation.tracker3d import FrameState3D

__all__ = [
    "CameraOptions",
    "CameraRunSummary",
    "PlaneEstimate",
    "estimate_motion_plane",
    "run_sequence_camera",
]

logger = logging.getLogger(__name__)

#: Fewest frames with well-conditioned link end points to estimate the plane's orientation.
MIN_PLANE_FRAMES = 4
#: A 3D fit whose contour rms exceeds this (px) is dropped and the part re-initialised.
_LOST_RMS = 6.0


@dataclass(frozen=True)
class CameraOptions:
    """Options of :func:`run_sequence_camera`.

    Attributes:
        tracker: options of the 2D decomposition (:class:`TrackerOptions`, default options).
        plane: a known :class:`~torch_artseg.fitting.projected.MotionPlane` (world frame of
            the camera) or None (default): estimate it (:func:`estimate_motion_plane`).
        reference_depth: camera depth of the plane on the ray through the first frame's
            contour centroid (world units, > 0); None (default): ``sqrt(fx fy)``, so a
            world unit is about a pixel at the object. Sets the unobservable scale only.
        min_joint_angle: smallest angle between two links' image axes for their
            intersection to be used for the plane (radians, default 15 degrees).
        max_tilt: largest tilt of the plane normal from the optical axis searched
            (radians, default 75 degrees).
        tilt_evidence: the estimated tilted plane is used only when its robust cost is
            below this fraction of the fronto-parallel plane's, in (0, 1] (default 0.3);
            otherwise the fronto-parallel plane (see :func:`estimate_motion_plane`).
        max_joint_discrepancy: a joint that the 2D decomposition did not establish between
            two parts whose labels touch is added when, in 3D, the joint carried by each part
            stays within this many half-widths (of the thinner part) of the other's over
            the frames (median; default 0.3).
        shape_frames: frames a part's 3D shape is fitted after it appears; then it is held
            at the median of those fits (rigid links). Default 4.
        fit_iterations: Euler steps of each per-frame 3D fit (warm-started; default 40).
        grid: ``(nu, nv)`` surface samples for the projected occluding contour
            (default ``(12, 64)``).
        min_points: fewest contour points a part needs in a frame to be fitted (default 12).
    """

    tracker: TrackerOptions = field(default_factory=TrackerOptions)
    plane: MotionPlane | None = None
    reference_depth: float | None = None
    min_joint_angle: float = math.radians(15.0)
    max_tilt: float = math.radians(75.0)
    tilt_evidence: float = 0.3
    max_joint_discrepancy: float = 0.3
    shape_frames: int = 4
    fit_iterations: int = 40
    grid: tuple[int, int] = (12, 64)
    min_points: int = 12

    def __post_init__(self) -> None:
        if not isinstance(self.tracker, TrackerOptions):
            raise TypeError(f"tracker: expected a TrackerOptions, got {type(self.tracker).__name__}")
        if self.plane is not None and not isinstance(self.plane, MotionPlane):
            raise TypeError(f"plane: expected a MotionPlane or None, got {type(self.plane).__name__}")
        if self.reference_depth is not None and not (
                isinstance(self.reference_depth, (int, float)) and math.isfinite(self.reference_depth)
                and self.reference_depth > 0):
            raise ValueError(f"reference_depth: expected None or a finite value > 0, got {self.reference_depth!r}")
        if not (0.0 < self.min_joint_angle < math.pi / 2):
            raise ValueError(f"min_joint_angle: expected a value in (0, pi/2), got {self.min_joint_angle!r}")
        if not (0.0 < self.max_tilt < math.pi / 2):
            raise ValueError(f"max_tilt: expected a value in (0, pi/2), got {self.max_tilt!r}")
        if not (self.max_joint_discrepancy > 0 and math.isfinite(self.max_joint_discrepancy)):
            raise ValueError("max_joint_discrepancy: expected a finite value > 0, "
                             f"got {self.max_joint_discrepancy!r}")
        if not (0.0 < self.tilt_evidence <= 1.0):
            raise ValueError(f"tilt_evidence: expected a value in (0, 1], got {self.tilt_evidence!r}")
        for name in ("shape_frames", "fit_iterations", "min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {v!r}")
        g = tuple(self.grid)
        if len(g) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in g) or g[0] < 3 or g[1] < 4:
            raise ValueError(f"grid: expected two ints (nu >= 3, nv >= 4), got {self.grid!r}")


class PlaneEstimate(NamedTuple):
    """Result of :func:`estimate_motion_plane`.

    Attributes:
        plane: the :class:`MotionPlane` (world frame of the camera; unit normal pointing
            towards the camera).
        tilt: angle between the plane normal and the optical axis, radians.
        source: ``"estimated"``, ``"fronto_parallel"`` (not enough foreshortening data,
            or a tilt that does not explain it clearly: the plane parallel to the image) or
            ``"given"``.
        cost: final robust cost (dimensionless; NaN when not estimated).
        samples: number of (link, frame) lengths used.
    """

    plane: MotionPlane
    tilt: float
    source: str
    cost: float
    samples: int


class CameraRunSummary(NamedTuple):
    """What :func:`run_sequence_camera` returns.

    Attributes:
        summary: the content of ``summary.json``.
        out_dir: the results folder.
        seconds: wall-clock duration of the run.
        frames_per_second: frames per second of the run.
        plane: the :class:`PlaneEstimate` used for the 3D lift.
    """

    summary: dict
    out_dir: Path
    seconds: float
    frames_per_second: float
    plane: PlaneEstimate


class _Frame(NamedTuple):
    """What the 2D pass keeps of one frame."""

    t: int
    ids: list  # live part ids, batch order of params / weights
    params: PartParams  # 2D, detached
    contour: np.ndarray  # (N, 2)
    weights: np.ndarray  # (B, N)
    labels: np.ndarray  # (H, W) uint8
    joints: list  # established (joint id, part a, part b)


class _PartRef(NamedTuple):
    id: int


class _JointRef(NamedTuple):
    id: int
    a: int
    b: int


# ----------------------------------------------------------------------------- camera helpers


def _check_camera(camera: Any) -> PerspectiveCamera:
    if not isinstance(camera, PerspectiveCamera):
        raise TypeError("camera: expected a PerspectiveCamera (pinhole K); for an orthographic view along the "
                        f"hinge axes use torch_artseg.pipeline.run_sequence, got {type(camera).__name__}")
    if camera.K.dim() != 2:
        raise ValueError(f"camera: expected an unbatched camera (K of shape (3, 3)), got {tuple(camera.K.shape)}")
    return camera


def _rays_cam(K: Tensor, pixels: Tensor) -> Tensor:
    """Camera-frame ray directions ``(..., 3)`` (z = 1) through ``pixels (..., 2)``."""
    fx, fy, s, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    yn = (pixels[..., 1] - cy) / fy
    xn = (pixels[..., 0] - cx - s * yn) / fx
    return torch.stack([xn, yn, torch.ones_like(xn)], -1)


def _to_world_plane(camera: PerspectiveCamera, n_cam: Tensor, p_cam: Tensor) -> MotionPlane:
    R, t = camera.rotation, camera.translation
    n, p = n_cam, p_cam
    if t is not None:
        p = p - t
    if R is not None:
        n, p = R.transpose(-1, -2) @ n, R.transpose(-1, -2) @ p
    return MotionPlane(n, p)


def _normal(tilt: Tensor, azimuth: Tensor) -> Tensor:
    """Camera-frame unit normals ``(..., 3)`` pointing towards the camera (``z < 0``)."""
    return torch.stack([torch.sin(tilt) * torch.cos(azimuth), torch.sin(tilt) * torch.sin(azimuth),
                        -torch.cos(tilt)], -1)


# ----------------------------------------------------------------------------- plane estimation


def _straight_axes(frames: list[_Frame], min_points: int) -> dict[tuple[int, int], tuple[Tensor, Tensor, Tensor, Tensor]]:
    """Per (frame, part): a straight 2D fit of the part's contour points in the image:
    ``(centre (2,), unit axis (2,), half-length, half-width)`` px. Warm-started from the
    part's previous frame (else the 2D tracker's model, straightened)."""
    out: dict[tuple[int, int], tuple[Tensor, Tensor, Tensor, Tensor]] = {}
    prev: dict[int, PartParams] = {}
    for fr in frames:
        data, inits, ids = [], [], []
        for i, pid in enumerate(fr.ids):
            sel = fr.weights[i] > 0.5
            if int(sel.sum()) < min_points:
                continue
            pts = torch.from_numpy(np.ascontiguousarray(fr.contour[sel], dtype=np.float64))
            init = prev.get(pid)
            if init is None:
                p = fr.params.select(slice(i, i + 1)).detach()
                init = p._replace(deformation=p.deformation._replace(b0=torch.zeros_like(p.deformation.b0)))
            data.append(pts)
            inits.append(init)
            ids.append(pid)
        if not ids:
            continue
        n = max(len(d) for d in data)
        x = torch.zeros(len(ids), n, 2, dtype=torch.float64)
        m = torch.zeros(len(ids), n, dtype=torch.bool)
        for k, d in enumerate(data):
            x[k, :len(d)] = d
            m[k, :len(d)] = True
        init = cat_params(inits)
        res = fit_part(x, mask=m, init=init, fit_bending=False, max_iter=30, robust="cauchy", robust_scale=1.0)
        p = res.params
        R = p.rotation_matrix()
        for k, pid in enumerate(ids):
            prev[pid] = p.select(slice(k, k + 1))
            out[(fr.t, pid)] = (p.pose.translation[k], R[k, :, 1], p.half_length()[k],
                                p.half_width()[k])
    return out


def _link_segments(frames: list[_Frame], axes: dict, min_angle: float, *, settle: int = 3
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """Image end points of the links' rigid segments: ``(p (M, 2), q (M, 2), link index (M,))``.

    The hinges are the joints the 2D decomposition established (at any frame) between parts
    that never split (those alive at the last frame: a part that split was several links);
    each is used in every frame where both its parts were fitted, ``settle`` frames after the
    younger one appeared (a new part settles), not only from the frame the joint was
    established (the links are rigid all along). A hinge's image
    is the intersection of its two links' image axes (a projective invariant; kept where
    they meet at ``min_angle`` or more); a link with one hinge runs from it to its free
    end's cap centre (one half-width in from the fitted tip), a link with two hinges between
    them.
    """
    final = set(frames[-1].ids) if frames else set()
    pairs = sorted({j for fr in frames for j in fr.joints if j[1] in final and j[2] in final})
    first: dict[int, int] = {}
    for fr in frames:
        for pid in fr.ids:
            first.setdefault(pid, fr.t)
    ps, qs, ks = [], [], []
    index: dict[int, int] = {}
    for fr in frames:
        live = [(a, b) for _, a, b in pairs if (fr.t, a) in axes and (fr.t, b) in axes
                and fr.t - max(first[a], first[b]) >= settle]
        hinge: dict[int, list[Tensor]] = {}
        degree: dict[int, int] = {}
        for a, b in live:
            degree[a] = degree.get(a, 0) + 1
            degree[b] = degree.get(b, 0) + 1
            ca, ua, _, _ = axes[(fr.t, a)]
            cb, ub, _, _ = axes[(fr.t, b)]
            cross = float(ua[0] * ub[1] - ua[1] * ub[0])
            if abs(cross) < math.sin(min_angle):
                continue
            A = torch.stack([ua, -ub], 1)
            s = torch.linalg.solve(A, cb - ca)
            x = ca + s[0] * ua
            hinge.setdefault(a, []).append(x)
            hinge.setdefault(b, []).append(x)
        for pid, xs in hinge.items():
            if degree.get(pid) == 2 and len(xs) == 2:
                p, q = xs
            elif degree.get(pid) == 1 and len(xs) == 1:
                c, u, hl, hw = axes[(fr.t, pid)]
                p = xs[0]
                sign = 1.0 if float((c - p) @ u) >= 0 else -1.0
                q = c + sign * (hl - hw) * u
                if float((q - p) @ (sign * u)) <= hw:
                    continue
            else:
                continue
            ps.append(p)
            qs.append(q)
            ks.append(index.setdefault(pid, len(index)))
    if not ps:
        e = torch.zeros(0, 2, dtype=torch.float64)
        return e, e.clone(), torch.zeros(0, dtype=torch.long)
    return torch.stack(ps), torch.stack(qs), torch.tensor(ks)


def _link_widths(frames: list[_Frame], axes: dict, *, settle: int = 3) -> tuple[Tensor, Tensor, Tensor]:
    """The links' image half-widths: ``(centre pixel (W, 2), half-width (W,) px, link index (W,))``
    for every frame of every never-split part (alive at the last frame), ``settle`` frames
    after it appeared. A link of radius ``r`` at camera depth ``Z`` is ``f r / Z`` wide: the
    change of width with the position in the image tells the plane's depth gradient, and
    so which of a tilt ``+alpha`` and its mirror ``-alpha`` is seen."""
    final = sorted(set(frames[-1].ids)) if frames else []
    first: dict[int, int] = {}
    for fr in frames:
        for pid in fr.ids:
            first.setdefault(pid, fr.t)
    cs, hs, ks = [], [], []
    for fr in frames:
        for pid in fr.ids:
            if pid in final and (fr.t, pid) in axes and fr.t - first[pid] >= settle:
                c, _, _, hw = axes[(fr.t, pid)]
                cs.append(c)
                hs.append(hw)
                ks.append(final.index(pid))
    if not cs:
        return torch.zeros(0, 2, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), \
            torch.zeros(0, dtype=torch.long)
    return torch.stack(cs), torch.stack(hs).clamp_min(1e-6), torch.tensor(ks)


def _per_link_dev(v: Tensor, link: Tensor) -> Tensor:
    """``v (C, M)`` minus its median over each link's samples (``link (M,)``)."""
    dev = torch.zeros_like(v)
    for k in torch.unique(link):
        sel = link == k
        dev[:, sel] = v[:, sel] - v[:, sel].median(dim=1, keepdim=True).values
    return dev


def _log_length_dev(normals: Tensor, dp: Tensor, dq: Tensor, link: Tensor) -> Tensor:
    """Deviations ``(C, M)`` of each segment's log-length from its link's median, the
    segments back-projected onto the planes ``n.X = 1`` of the candidate camera-frame
    normals ``(C, 3)`` (the plane's offset only scales all lengths)."""
    Xp = dp[None] / (dp[None] @ normals[..., None])  # (C, M, 3)
    Xq = dq[None] / (dq[None] @ normals[..., None])
    logl = torch.log((Xp - Xq).norm(dim=-1).clamp_min(1e-12))  # (C, M)
    return _per_link_dev(logl, link)


def _plane_cost(normals: Tensor, dp: Tensor, dp_q: Tensor, link: Tensor, scale: float,
                widths: tuple[Tensor, Tensor, Tensor] | None = None) -> Tensor:
    """Robust cost ``(C,)`` of candidate normals ``(C, 3)``: the Geman-McClure sum
    ``sum r^2 / (1 + r^2)``, ``r = dev / scale``, of the log-length deviations
    (:func:`_log_length_dev`): about the chi-square ``sum r^2`` for the inliers, at most 1 for
    an outlier (a hinge misplaced by a bad intersection or a part that is still settling).
    ``widths``: ``(centre rays (W, 3), half-widths (W,), link (W,))``: adds the same sum over
    the deviations of each link's ``log(half-width x depth)`` (its radius, constant)."""
    r2 = (_log_length_dev(normals, dp, dp_q, link) / scale).square()
    cost = (r2 / (1.0 + r2)).sum(-1)
    if widths is not None and widths[0].shape[0] > 0:
        dc, hw, wl = widths
        depth = 1.0 / (dc[None] @ normals[..., None])[..., 0].abs().clamp_min(1e-12)  # (C, W), plane n.X = 1
        r2 = (_per_link_dev(torch.log(hw[None] * depth), wl) / scale).square()
        cost = cost + (r2 / (1.0 + r2)).sum(-1)
    return cost


def _search_plane(dp: Tensor, dq: Tensor, link: Tensor, scale: float, max_tilt: float,
                  widths: tuple[Tensor, Tensor, Tensor] | None = None) -> tuple[Tensor, float]:
    """Grid over ``(tilt, azimuth)``, then a pattern search from the 4 best grid points and
    their mirrors (azimuth + pi): ``((tilt, azimuth) (2,), cost)``."""
    dt = dp.dtype
    tilts = torch.linspace(0.0, max_tilt, 16, dtype=dt)
    az = torch.linspace(-math.pi, math.pi, 25, dtype=dt)[:-1]
    tt, aa = torch.meshgrid(tilts, az, indexing="ij")
    cand = torch.stack([tt.reshape(-1), aa.reshape(-1)], -1)
    cost = _plane_cost(_normal(cand[:, 0], cand[:, 1]), dp, dq, link, scale, widths)
    starts = cand[torch.argsort(cost)[:4]]
    # and their mirror tilts (the near-orthographic ambiguity: +alpha and -alpha about the
    # same axis look alike, so the grid's best points may all lie in the wrong basin)
    starts = torch.cat([starts, torch.stack([starts[:, 0], starts[:, 1] + math.pi], -1)])
    offs0 = torch.tensor([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1], [-1, 1]], dtype=dt)
    best, best_cost = starts[0], float("inf")
    for x in starts:
        step = torch.tensor([max_tilt / 15, 2 * math.pi / 24], dtype=dt)
        c0 = float(_plane_cost(_normal(x[0:1], x[1:2]), dp, dq, link, scale, widths)[0])
        for _ in range(60):
            trial = x + offs0 * step
            trial[:, 0] = trial[:, 0].clamp(0.0, max_tilt)
            ct = _plane_cost(_normal(trial[:, 0], trial[:, 1]), dp, dq, link, scale, widths)
            i = int(ct.argmin())
            if float(ct[i]) < c0:
                x, c0 = trial[i], float(ct[i])
            else:
                step = step / 2
                if float(step.max()) < 1e-4:
                    break
        if c0 < best_cost:
            best, best_cost = x, c0
    return best, best_cost


def estimate_motion_plane(camera: PerspectiveCamera, frames: list[_Frame], *, reference_pixel: Tensor,
                          reference_depth: float, min_joint_angle: float = math.radians(15.0),
                          max_tilt: float = math.radians(75.0), min_points: int = 12,
                          tilt_evidence: float = 0.3, scale: float = 0.02) -> PlaneEstimate:
    """Estimate the plane of an articulated motion with parallel hinge axes from its frames.

    See the module docstring for the principle (foreshortening of rigid links) and for what
    is observable. Internal frames come from the 2D pass of :func:`run_sequence_camera`.

    Model selection (a relative criterion): the best tilted plane replaces the
    fronto-parallel one (the 2D path's assumption, ``source = "fronto_parallel"``) only when
    its robust cost is below ``tilt_evidence`` times the fronto-parallel plane's: a tilt
    that explains only part of the length changes is more often fitted to the measurement
    errors (hinges misplaced by the links' image axes, links still settling after a split,
    correlated from frame to frame) than seen, and a wrong large tilt costs the 3D lift
    more than the fronto-parallel plane does.

    Args:
        camera: the unbatched :class:`PerspectiveCamera` (float64 K).
        frames: the 2D pass's per-frame records.
        reference_pixel: ``(2,)`` pixel whose viewing ray fixes the plane's offset.
        reference_depth: camera depth of the plane along that ray (world units, > 0).
        min_joint_angle, max_tilt, min_points, tilt_evidence: see :class:`CameraOptions`.
        scale: scale of the log-length deviations in the robust cost (default 0.02: 2 %).

    Returns:
        :class:`PlaneEstimate` (``cost``: the robust cost of the chosen plane).
    """
    if not (0.0 < tilt_evidence <= 1.0):
        raise ValueError(f"tilt_evidence: expected a value in (0, 1], got {tilt_evidence!r}")
    if not (scale > 0.0 and math.isfinite(scale)):
        raise ValueError(f"scale: expected a finite value > 0, got {scale!r}")
    K = camera.K.detach().to(torch.float64).cpu()
    axes = _straight_axes(frames, min_points)
    p, q, link = _link_segments(frames, axes, min_joint_angle)
    d_ref = _rays_cam(K, reference_pixel.to(torch.float64).cpu())
    p_cam = reference_depth * d_ref
    n_links = int(torch.unique(link).numel()) if link.numel() else 0
    frames_used = len(p) / max(1, n_links)
    fronto = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    if len(p) == 0 or frames_used < MIN_PLANE_FRAMES:
        plane = _to_world_plane(camera, fronto.to(camera.K), p_cam.to(camera.K))
        return PlaneEstimate(plane, 0.0, "fronto_parallel", float("nan"), int(len(p)))
    dp, dq = _rays_cam(K, p), _rays_cam(K, q)
    wc, wh, wl = _link_widths(frames, axes)
    widths = (_rays_cam(K, wc), wh, wl)
    best, best_cost = _search_plane(dp, dq, link, scale, max_tilt, widths)
    cost0 = float(_plane_cost(fronto[None], dp, dq, link, scale, widths)[0])
    logger.debug("motion plane: best tilt %.1f deg (direction %.1f deg) from %d link lengths, robust cost "
                 "%.4g against %.4g for the fronto-parallel plane (ratio %.3g; tilt_evidence %.3g)",
                 math.degrees(float(best[0])), math.degrees(float(best[1])), len(p), best_cost, cost0,
                 best_cost / max(cost0, 1e-300), tilt_evidence)
    if best_cost >= tilt_evidence * cost0:
        plane = _to_world_plane(camera, fronto.to(camera.K), p_cam.to(camera.K))
        return PlaneEstimate(plane, 0.0, "fronto_parallel", cost0, int(len(p)))
    n = _normal(best[0:1], best[1:2])[0]
    plane = _to_world_plane(camera, n.to(camera.K), p_cam.to(camera.K))
    return PlaneEstimate(plane, float(best[0]), "estimated", best_cost, int(len(p)))


def _given_plane(camera: PerspectiveCamera, plane: MotionPlane) -> PlaneEstimate:
    n = plane.normal.to(camera.K) / plane.normal.norm()
    d = -camera.rotation[2] if camera.rotation is not None else torch.tensor([0.0, 0.0, -1.0]).to(camera.K)
    if float(n @ d) < 0:
        n = -n
    tilt = math.acos(max(-1.0, min(1.0, float(n @ d))))
    return PlaneEstimate(MotionPlane(n, plane.point.to(camera.K)), tilt, "given", float("nan"), 0)


# ----------------------------------------------------------------------------- 3D lift


def _long(p: PartParams, factor: float = 3.0) -> PartParams:
    """A straight, flat-sided model ``factor`` times longer: a middle link shows only its sides."""
    a2 = p.shape.a2 * factor
    eps = p.shape.eps.clone()
    eps[..., -1] = 0.3
    return p._replace(shape=p.shape._replace(a2=a2, eps=eps),
                      deformation=p.deformation._replace(b0=torch.zeros_like(a2), b1=-a2 / 3, b2=a2 / 3))


def _median_shape(history: list[PartParams]) -> Shape:
    sh = [h.shape for h in history]

    def med(name: str) -> Tensor:
        return torch.stack([getattr(s, name) for s in sh]).median(0).values

    return Shape(med("a0"), med("a1"), med("a2"), med("a3"), med("eps"))


def _on_plane(camera: PerspectiveCamera, plane: MotionPlane, pixels: Tensor) -> Tensor:
    """Pixels ``(N, 2)`` back-projected onto the plane, world ``(N, 3)``."""
    d_cam = _rays_cam(camera.K, pixels)
    R = camera.rotation
    d = d_cam @ R if R is not None else d_cam  # world directions (rows: R^T d)
    o = camera.center.expand_as(d)
    n = plane.normal / plane.normal.norm()
    lam = ((plane.point - o) @ n) / (d @ n)
    return o + lam[:, None] * d


class _Lift(NamedTuple):
    params: dict  # (t, pid) -> PartParams (1 item, 3D)
    rms: dict  # (t, pid) -> float px


def _lift(frames: list[_Frame], camera: PerspectiveCamera, plane: MotionPlane, o: CameraOptions,
          middle: set[int], dtype: torch.dtype, device) -> _Lift:
    """Per frame, fit every part with data in 3D on the plane (warm-started)."""
    cam = PerspectiveCamera(camera.K.to(dtype=dtype, device=device),
                            None if camera.rotation is None else camera.rotation.to(dtype=dtype, device=device),
                            None if camera.translation is None else camera.translation.to(dtype=dtype, device=device))
    pl = MotionPlane(plane.normal.to(dtype=dtype, device=device), plane.point.to(dtype=dtype, device=device))
    prev: dict[int, PartParams] = {}
    history: dict[int, list[PartParams]] = {}
    held: dict[int, Shape] = {}
    out_p: dict = {}
    out_r: dict = {}
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=dtype, device=device))
    for fr in frames:
        groups: dict[bool, list] = {True: [], False: []}
        for i, pid in enumerate(fr.ids):
            sel = fr.weights[i] > 0.5
            if int(sel.sum()) < o.min_points:
                continue
            pts = torch.as_tensor(np.ascontiguousarray(fr.contour[sel]), dtype=dtype, device=device)
            init = prev.get(pid)
            if init is None:
                # from the 2D decomposition's model of the part: the moments of its whole
                # outline (a middle link's own data, two short sides, may not show its axis)
                p2 = fr.params.select(slice(i, i + 1))
                outline = part_points(p2, contour_u_even(p2.shape, 64)).detach().to(dtype=dtype, device=device)
                init = init_projected(outline, cam, plane=pl)
                if pid in middle:
                    init = _long(init)
            if pid in held:
                init = init._replace(shape=held[pid])
            groups[pid in held].append((pid, pts, init))
        for is_held, items in groups.items():
            if not items:
                continue
            n = max(len(x[1]) for x in items)
            x = torch.zeros(len(items), n, 2, dtype=dtype, device=device)
            m = torch.zeros(len(items), n, dtype=torch.bool, device=device)
            for k, (_, pts, _) in enumerate(items):
                x[k, :len(pts)] = pts
                m[k, :len(pts)] = True
            init = cat_params([it[2] for it in items])
            res = fit_part_projected(x, cam, mask=m, init=init, plane=pl, fit_bending=False,
                                     fit_shape=not is_held, max_iter=o.fit_iterations, grid=tuple(o.grid),
                                     robust="cauchy", robust_scale=1.5)
            for k, (pid, pts, _) in enumerate(items):
                p = res.params.select(slice(k, k + 1))
                if pid in middle:
                    # a middle link's position along its axis is not seen (its ends are
                    # hidden at the joints): put the centre at the mean of its side data
                    # back-projected onto the plane
                    R = p.rotation_matrix()[0]
                    y = R[:, 1]
                    X = _on_plane(cam, pl, pts)
                    c = p.pose.translation[0]
                    c = c + ((X - c) @ y).mean() * y
                    p = p._replace(pose=p.pose._replace(translation=c[None]))
                last = prev.get(pid)
                if last is not None:
                    # the superquadric's half-turn symmetry about z: keep y as in the last frame
                    Rl, Rn = last.rotation_matrix()[0], p.rotation_matrix()[0]
                    if float(Rl[:, 1] @ Rn[:, 1]) < 0:
                        from .geometry.rotations import matrix_to_quaternion

                        q = matrix_to_quaternion((Rn @ flip)[None])
                        p = p._replace(pose=p.pose._replace(rotation=q))
                if float(res.rms[k]) > _LOST_RMS:
                    # lost (e.g. a part that settles badly after a split): no 3D pose this
                    # frame; the next frame starts again from the 2D model
                    prev.pop(pid, None)
                    continue
                prev[pid] = p
                out_p[(fr.t, pid)] = p
                out_r[(fr.t, pid)] = float(res.rms[k])
                if pid not in held:
                    history.setdefault(pid, []).append(p)
                    if len(history[pid]) >= o.shape_frames:
                        held[pid] = _median_shape(history[pid])
    return _Lift(out_p, out_r)


def _solve_joints(frames: list[_Frame], lift: _Lift, middle: set[int], *, joint_noise: float = 0.1,
                  axial_noise: float = 1.0, axis_prior: float = 0.15
                  ) -> dict[tuple[int, int, int], tuple[Tensor, Tensor]]:
    """Per (joint id, part a, part b): the joint ``(p_a (3,), p_b (3,))`` in the parts' model
    frames, solved over every frame where both parts were fitted (the 2D tracker's robust
    MAP estimate, :func:`~torch_artseg.segmentation.joints.solve_joint_robust`, here with d = 3).

    Noise model (as the 2D tracker's ``_joint_noise``, in half-widths ``hw`` of the thinner
    part): each part's position is uncertain by ``joint_noise`` across its axis; a part in
    ``middle`` (both its ends are joints, its position along its axis comes from them only)
    by ``axial_noise`` along it. The prior holds the joint within ``axis_prior`` half-widths of
    each part's centreline (model ``x``) and on the motion plane (model ``z`` = 0: the hinge
    motion leaves the direction along the hinge axis free); along each axis it is weak.
    """
    pairs = {(jid, a, b) for fr in frames for jid, a, b in fr.joints}
    out = {}
    for jid, a, b in sorted(pairs):
        ts = [fr.t for fr in frames if (fr.t, a) in lift.params and (fr.t, b) in lift.params]
        if len(ts) < 3:
            continue
        pa = cat_params([lift.params[(t, a)] for t in ts])
        pb = cat_params([lift.params[(t, b)] for t in ts])
        hwa, hwb = pa.half_width().median(), pb.half_width().median()
        hw = torch.minimum(hwa, hwb)
        Ra, Rb = pa.rotation_matrix(), pb.rotation_matrix()
        noise = (link_point_noise(Ra, joint_noise * hw, (axial_noise if a in middle else joint_noise) * hw)
                 + link_point_noise(Rb, joint_noise * hw, (axial_noise if b in middle else joint_noise) * hw))
        diag = torch.full((6,), 1e-6 * len(ts), dtype=hw.dtype, device=hw.device) / (joint_noise * hw) ** 2
        for i, h in ((0, hwa), (3, hwb)):
            diag[i] = 1.0 / (axis_prior * h) ** 2  # near the centreline
            diag[i + 2] = 1.0 / (axis_prior * h) ** 2  # on the motion plane
        sol = solve_joint_robust(Ra, pa.pose.translation, Rb, pb.pose.translation, noise=noise,
                                 prior_precision=torch.diag(diag)).estimate
        out[(jid, a, b)] = (sol.p0, sol.p1)
    return out


def _adjacent_pairs(frames: list[_Frame], *, min_contact: float = 1.0, min_fraction: float = 0.5,
                    min_frames: int = 6) -> list[tuple[int, int, int]]:
    """Candidate joints the 2D decomposition did not establish: ``(first frame, part a, part b)``.

    Under a tilted view a rigid link's image motion is not rigid (foreshortening), so the 2D
    tracker's test of a joint between two parts can fail where the 3D motion is a hinge.
    Candidates are pairs of parts that never split (alive at the last frame), not yet
    connected through established joints (the chain stays a tree), whose label regions
    touch (4-neighbour pixel contacts, at least ``min_contact`` times the smaller part's
    image half-width) in at least ``min_fraction`` of the frames where both exist and in
    at least ``min_frames`` frames. The caller keeps those whose 3D motion fits a joint.
    """
    if not frames:
        return []
    final = set(frames[-1].ids)
    parent = {pid: pid for pid in final}

    def root(x: int) -> int:
        while parent[x] != x:
            x = parent[x]
        return x

    for fr in frames:
        for _, a, b in fr.joints:
            if a in final and b in final:
                parent[root(a)] = root(b)
    contact: dict[tuple[int, int], list[tuple[int, bool]]] = {}  # pair -> (frame, touching)
    for fr in frames:
        live = [pid for pid in fr.ids if pid in final]
        if len(live) < 2:
            continue
        lab = fr.labels
        hw = {}
        for i, pid in enumerate(fr.ids):
            if pid in final:
                hw[pid] = float(fr.params.half_width()[i])
        pairs_px: dict[tuple[int, int], int] = {}
        for u, v in ((lab[:, :-1], lab[:, 1:]), (lab[:-1, :], lab[1:, :])):
            sel = (u != v) & (u > 0) & (v > 0)
            if not sel.any():
                continue
            lo, hi = np.minimum(u[sel], v[sel]).astype(np.int64), np.maximum(u[sel], v[sel]).astype(np.int64)
            keys, counts = np.unique(lo * 65536 + hi, return_counts=True)
            for k, c in zip(keys.tolist(), counts.tolist()):
                pairs_px[(k // 65536, k % 65536)] = pairs_px.get((k // 65536, k % 65536), 0) + int(c)
        for ia, a in enumerate(live):
            for b in live[ia + 1:]:
                key = (min(a, b), max(a, b))
                n = pairs_px.get(key, 0)
                contact.setdefault(key, []).append((fr.t, n >= min_contact * min(hw[a], hw[b])))
    out = []
    for (a, b), ts in sorted(contact.items()):
        hits = [t for t, touching in ts if touching]
        if root(a) == root(b) or len(hits) < min_frames or len(hits) < min_fraction * len(ts):
            continue
        parent[root(a)] = root(b)
        out.append((hits[0], a, b))
    return out


def _joint_discrepancy(frames: list[_Frame], lift: _Lift, key: tuple[int, int, int],
                       sol: tuple[Tensor, Tensor]) -> float:
    """Median over frames of the distance between the joint carried by each of its two
    parts, in units of the thinner part's half-width (about ``joint_noise`` for a joint)."""
    _, a, b = key
    d, hw = [], []
    for fr in frames:
        if (fr.t, a) in lift.params and (fr.t, b) in lift.params:
            pa, pb = lift.params[(fr.t, a)], lift.params[(fr.t, b)]
            xa = pa.pose.translation[0] + pa.rotation_matrix()[0] @ sol[0]
            xb = pb.pose.translation[0] + pb.rotation_matrix()[0] @ sol[1]
            d.append(float((xa - xb).norm()))
            hw.append(min(float(pa.half_width()[0]), float(pb.half_width()[0])))
    if not d:
        return float("inf")
    return float(np.median(d) / np.median(hw))


class _Stage(NamedTuple):
    """What the 3D stage of :func:`run_sequence_camera` gives."""

    records: list  # the 2D records, with the joints added in 3D
    plane: PlaneEstimate
    lift: _Lift
    joints3d: dict  # (joint id, part a, part b) -> (p_a (3,), p_b (3,))
    added: list  # summary entries of the joints added in 3D


def _camera_stage(records: list[_Frame], joints_2d: list[dict], camera: PerspectiveCamera, o: CameraOptions,
                  dtype: torch.dtype, device) -> _Stage:
    """The plane, the 3D lift and the 3D joints from the 2D pass's records (``joints_2d``:
    the 2D summary's joint entries)."""
    # joints the 2D decomposition missed (foreshortening): candidates from the labels'
    # contacts, kept below if their 3D motion fits a joint
    next_id = 1 + max([int(j["id"]) for j in joints_2d] + [0])
    extra: dict[tuple[int, int, int], int] = {}
    for t0, a, b in _adjacent_pairs(records):
        extra[(next_id, a, b)] = t0
        next_id += 1
    if extra:
        records = [fr._replace(joints=fr.joints + [k for k, t0 in extra.items() if fr.t >= t0
                                                    and k[1] in fr.ids and k[2] in fr.ids])
                   for fr in records]

    # plane
    if o.plane is not None:
        est = _given_plane(camera, o.plane)
    else:
        K = camera.K
        ref = torch.from_numpy(records[0].contour.mean(0)).to(K)
        depth = o.reference_depth if o.reference_depth is not None else float(torch.sqrt(K[0, 0] * K[1, 1]))
        est = estimate_motion_plane(camera, records, reference_pixel=ref, reference_depth=depth,
                                    min_joint_angle=o.min_joint_angle, max_tilt=o.max_tilt, min_points=o.min_points,
                                    tilt_evidence=o.tilt_evidence)
    if est.source == "fronto_parallel":
        logger.warning("the motion plane's tilt is not clearly observable in this sequence (too few frames "
                       "of rotating links, or a tilt that explains little of their length changes); using the "
                       "plane parallel to the image")
    deg: dict[int, set] = {}
    for fr in records:
        for jid, a, b in fr.joints:
            deg.setdefault(a, set()).add(jid)
            deg.setdefault(b, set()).add(jid)
    middle = {pid for pid, js in deg.items() if len(js) >= 2}
    lift = _lift(records, camera, est.plane, o, middle, dtype, device)
    joints3d = _solve_joints(records, lift, middle)
    rejected = {k for k in extra if k not in joints3d or _joint_discrepancy(records, lift, k, joints3d[k])
                > o.max_joint_discrepancy}
    if rejected:
        records = [fr._replace(joints=[j for j in fr.joints if j not in rejected]) for fr in records]
        for k in rejected:
            joints3d.pop(k, None)
    added = [{"id": k[0], "parts": [k[1], k[2]], "established_frame": t0}
             for k, t0 in extra.items() if k not in rejected]
    if added:
        logger.info("added %d joint(s) that the 2D decomposition missed: %s", len(added), added)
    return _Stage(records, est, lift, joints3d, added)


# ----------------------------------------------------------------------------- runner


def run_sequence_camera(
    frames: Any,
    out_dir: str | os.PathLike,
    *,
    camera: PerspectiveCamera,
    masks: Any = None,
    options: CameraOptions | None = None,
    spacing: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    segmenter: Segmenter | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> CameraRunSummary:
    """Active part decomposition of frames seen by a calibrated perspective camera.

    Two passes (see the module docstring): the 2D decomposition of every frame, then the
    motion plane, the 3D lift of the parts and the 3D joints, after which the results
    folder is written frame by frame (offline: each joint is solved over the whole
    sequence, and reported from the frame the 2D decomposition established it).

    Args:
        frames: as :func:`torch_artseg.pipeline.run_sequence` (a frame source, a ``uint8``
            array ``(T, H, W, 3)`` RGB, ...). It is iterated twice (the second time for
            the overlays), so a one-shot iterator is not accepted.
        out_dir: the results folder (created; earlier results in it are replaced).
        camera: :class:`~torch_artseg.geometry.projection.PerspectiveCamera` with the
            intrinsics ``K (3, 3)`` (pixels, OpenCV's convention) and optional extrinsics;
            unbatched.
        masks: optional silhouettes, one per frame (as in ``run_sequence``); default None:
            the library's :class:`~torch_artseg.io.Segmenter` separates the object.
        options: :class:`CameraOptions` (default: ``CameraOptions()``).
        spacing, progress, segmenter: as in ``run_sequence`` (``progress`` is called
            during the 2D pass, then once more per frame while the results are written,
            with ``n_frames`` doubled: ``callback(i, 2 T)``).
        dtype, device: of the computation (default float64 on the CPU).

    Returns:
        :class:`CameraRunSummary`.

    Results folder (DESIGN.md §6, with the 3D changes):

    - ``summary.json``: the contract's keys (parts, splits and joints of the 2D
      decomposition, followed by the joints added in 3D between touching parts, with new
      ids), per established joint its last ``position`` ``[x, y, z]`` (pixels
      and camera depth), and ``camera``: ``{"model": "perspective", "K": 3x3,
      "plane": {"normal", "point", "tilt_deg", "source"}, "reference_depth"}``.
    - ``joints.csv``: ``frame,joint,part_a,part_b,x,y,z``: ``x, y`` the image of the 3D
      joint (pixels), ``z`` its camera-frame depth (world units of the reference-depth
      convention); the 3D point is ``z K^-1 (x, y, 1)`` in the camera frame.
    - ``parts.csv``: the 3D columns of :data:`torch_artseg.pipeline3d.PART_COLUMNS_3D`
      (world frame of the camera; rms in pixels), one row per frame per fitted part.
    - ``labels/NNNN.png``: the 2D decomposition's part labels; ``overlay/NNNN.png``: the
      frame with each 3D part's section in the motion plane and the joints drawn.

    Raises:
        InputError: a frame or mask cannot be used (as in ``run_sequence``); the summary
            then records the error.
        TypeError, ValueError: invalid arguments (e.g. a camera that is not perspective).
    """
    camera = _check_camera(camera)
    o = options if options is not None else CameraOptions()
    if not isinstance(o, CameraOptions):
        raise TypeError(f"options: expected a CameraOptions or None, got {type(o).__name__}")
    source = _as_source(frames)
    if not hasattr(source, "__iter__") or iter(source) is source:
        raise TypeError("frames: expected a re-iterable frame source (it is read twice)")
    n_frames = len(source)
    start = time.perf_counter()
    out_dir = Path(out_dir)
    records: list[_Frame] = []

    def keep(t: int, state: FrameState, pts: np.ndarray, labels: np.ndarray) -> None:
        records.append(_Frame(t, [int(p.id) for p in state.parts], state.params.detach(),
                              np.array(pts, dtype=np.float64), state.weights.detach().cpu().numpy().copy(),
                              labels.copy(), [(int(j.id), int(j.a), int(j.b)) for j, _ in state.joints]))

    prog2 = None if progress is None else (lambda i, n: progress(i, 2 * n))
    with tempfile.TemporaryDirectory(prefix="artseg-2d-") as tmp:
        try:
            res2 = run_sequence(source, tmp, masks=masks, options=o.tracker, spacing=spacing, progress=prog2,
                                on_frame=keep, segmenter=segmenter, dtype=dtype, device=device)
        except InputError as exc:
            writer = ResultsWriter(out_dir, image_size=tuple(int(s) for s in source.image_size), joint_dim=3,
                                   part_columns=PART_COLUMNS_3D)
            s = dict(json.loads((Path(tmp) / "summary.json").read_text(encoding="utf-8")))
            s["error"] = str(exc)
            s["camera"] = {"model": "perspective"}
            writer.write_summary(s)
            raise
    s2 = res2.summary
    image_size = tuple(int(v) for v in s2["image_size"])

    K = camera.K
    stage = _camera_stage(records, s2["joints"], camera, o, dtype, device)
    records, est, lift, joints3d = stage.records, stage.plane, stage.lift, stage.joints3d
    if stage.added:
        s2 = dict(s2, joints=list(s2["joints"]) + stage.added)

    # outputs
    cam = PerspectiveCamera(K.to(dtype=dtype, device=device),
                            None if camera.rotation is None else camera.rotation.to(dtype=dtype, device=device),
                            None if camera.translation is None else camera.translation.to(dtype=dtype, device=device))
    writer = ResultsWriter(out_dir, image_size=image_size, joint_dim=3, part_columns=PART_COLUMNS_3D)
    cam_info = {
        "model": "perspective",
        "K": [[float(v) for v in row] for row in K.detach().cpu().tolist()],
        "plane": {"normal": [float(v) for v in est.plane.normal.detach().cpu().tolist()],
                  "point": [float(v) for v in est.plane.point.detach().cpu().tolist()],
                  "tilt_deg": math.degrees(est.tilt), "source": est.source},
        "reference_depth": None if o.reference_depth is None and o.plane is not None else (
            o.reference_depth if o.reference_depth is not None else float(torch.sqrt(K[0, 0] * K[1, 1]))),
    }
    last_pos: dict[int, list] = {}
    n_done = 0

    def summary(error: str | None = None) -> dict:
        s = dict(s2)
        s["frames"] = n_done
        s["joints"] = [dict(j, position=last_pos[int(j["id"])]) if int(j["id"]) in last_pos
                       else {k: v for k, v in j.items() if k != "position"} for j in s2["joints"]]
        secs = time.perf_counter() - start
        s["timing"] = {"seconds": float(secs), "frames_per_second": float(n_done / secs if secs > 0 else 0.0)}
        s["complete"] = error is None and n_done == n_frames
        s["camera"] = cam_info
        if error is not None:
            s["error"] = error
        else:
            s.pop("error", None)
        return s

    try:
        it = iter(source)
        for fr in records:
            _, frame = next(it)
            t = fr.t
            ids = [pid for pid in fr.ids if (t, pid) in lift.params]
            params = cat_params([lift.params[(t, pid)] for pid in ids]) if ids else None
            rms = torch.tensor([lift.rms[(t, pid)] for pid in ids], dtype=dtype)
            joints = []
            for jid, a, b in fr.joints:
                sol = joints3d.get((jid, a, b))
                if sol is None:
                    continue
                xs = []
                for pid, p_loc in ((a, sol[0]), (b, sol[1])):
                    if (t, pid) in lift.params:
                        pp = lift.params[(t, pid)]
                        xs.append(pp.pose.translation[0] + pp.rotation_matrix()[0] @ p_loc)
                if not xs:
                    continue
                X = torch.stack(xs).mean(0)
                px = cam.project(X[None, None])[0, 0]
                depth = cam.to_camera(X[None, None])[0, 0, 2]
                pos = torch.stack([px[0], px[1], depth])
                joints.append((_JointRef(jid, a, b), pos))
                last_pos[jid] = [float(v) for v in pos]
            outlines = []
            if params is not None:
                v = torch.linspace(-math.pi, math.pi, 97, dtype=dtype, device=device)[:-1]
                uv = torch.stack([torch.zeros_like(v), v], -1)
                with torch.no_grad():
                    sec = cam.project(part_points(params, uv)).cpu().numpy()
                outlines = [(pid, s) for pid, s in zip(ids, sec) if np.all(np.isfinite(s))]
            overlay = draw_overlay(np.asarray(frame), parts=outlines,
                                   joints=[(float(x[0]), float(x[1])) for _, x in joints])
            writer.write_frame(t, labels=fr.labels, overlay=overlay)
            if params is not None:
                st = FrameState3D(t, [_PartRef(pid) for pid in ids], params, joints, torch.zeros(0), rms, None)
                writer.add_part_rows(_part_rows(t, st))
            writer.add_joint_rows(_joint_rows(t, FrameState3D(t, [], None, joints, torch.zeros(0), rms, None)))
            n_done = t + 1
            writer.write_summary(summary())
            if progress is not None:
                progress(n_frames + t, 2 * n_frames)
    except BaseException as exc:
        _record_failure(writer, summary, exc, logger)
        raise
    final = summary()
    writer.write_summary(final)
    secs = float(final["timing"]["seconds"])
    return CameraRunSummary(final, out_dir, secs, float(final["timing"]["frames_per_second"]), est)
