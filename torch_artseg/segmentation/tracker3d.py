"""Active part decomposition of a 3D articulated object from point clouds (seed §3, DESIGN.md §3).

The 3D counterpart of :mod:`torch_artseg.segmentation.tracker`, one frame at a time:

1. every live part is predicted by a damped constant-velocity extrapolation of its
   pose (translation and rotation); a part whose data's centreline bends out of the
   model's bending plane is first turned about its axis to face the bend (at zero
   curvature the fit cannot find that plane: by symmetry its gradient vanishes) and its
   bending is re-initialised from the data when they turn much more than the model;
2. all parts are fitted together (:func:`~torch_artseg.fitting.fit.fit_model`,
   superquadrics with tapering and the seed's piecewise bending, a few warm-started
   Euler steps per frame) to a subsample of the frame's points. Each datum belongs to
   the part whose surface it is nearest (a tube around the part's bent axis, cut at the
   part's joints), except the *orphan* data around a joint, shared by the joint's two
   parts with the fuzzy weights of :func:`~torch_artseg.fitting.fuzzy.fuzzy_weights`.
   Established joints are held by point-to-point constraints; the bending zone is kept
   long (an elastic part bends over a length), parts born of a split are rigid links
   (their shape held, their bending held at zero until a kink develops inside them);
3. each part is monitored with the three split criteria: (1) its error of fit is above
   its baseline (permissive by default: the long bending zone leaves a kink a small
   misfit next to the noise); (2) its bending angle ``b0 (b2 - b1)`` and the angle's
   rate of change are above thresholds; (3) the data's centreline has a *kink* (see
   below), which is what tells an articulated part from an elastic one;
4. a part that meets all three is replaced by two parts initialised from its data on
   either side of the kink (its fixed and relocation zones): each new axis runs through
   the kink point along the centreline's direction on its side, from the data's far end
   to an overlap past the kink; each new part is monitored in turn, so a chain of ``K``
   links appears one split at a time;
5. the joint of the two new parts is located from their motions (seed eq. 8, stacked
   over the frames since the split, in the rigid frames of the parts' end zones,
   :func:`solve_axis_joint`: a small ridge towards the kink point and a prior that the
   joint lies on both parts' axes, which also pins the position along a hinge axis that
   the motion leaves undetermined), declared *established* once the relative rotation
   exceeds a threshold and the estimate is consistent, then refined frame by frame by a
   Kalman filter (:func:`axis_joint_update`, the recursive form of the same least squares,
   priors included); when one of its parts is split in turn, the joint is re-estimated
   from the frames that follow.

The kink criterion
------------------
The data of a part are sliced along its fitted (bent) axis (slices of half a half-width)
and a circle fitted to each slice, in the plane perpendicular to the axis, gives a point
of the data's centreline (:func:`centreline_profile`; a surface cloud's centroid would
wander with the uneven spread of the points around the tube). At every candidate slice
the centreline's direction is estimated on either side (a line through the centres of a
window beyond a small gap) and their angle is the *short-span turning*; the same with
windows further away (a long gap) gives the *long-span turning* (:func:`turning_profile`).
A kink (a first-derivative discontinuity) turns the centreline entirely at one point, so
both spans measure the same angle; a smooth bend (an elastic rod) turns it in proportion
to the distance between the windows, so the short span sees only the fraction
``span_ratio`` (distance between the short windows over that between the long ones) of
the long-span turning. The profiles are averaged over the last few frames and smoothed
along the axis (noise does not persist, a kink does), and the criterion
(:func:`kink_analysis`) holds when the short-span turning exceeds ``min_angle`` and
``(1 + span_ratio) / 2`` times the long-span turning (halfway between the smooth and the
articulated case) by a margin. All lengths are in units of the part's half-width, never
absolute.

Conventions: points ``(N, 3)`` in the units of the input; rotations are unit quaternions
wxyz (model -> world, ``x = c + R p``), the major (bending) axis is the model ``y`` axis;
angles in radians. Reading and writing files is done by :mod:`torch_artseg.pipeline3d`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle
from torch import Tensor

from .._checks import check_finite, check_floating, check_shape
from ..fitting.correspondence import closest_points
from ..fitting.fit import FitOptions, fit_model, init_from_moments
from ..fitting.fuzzy import fuzzy_weights
from ..geometry.deformations import _sinc_versinc, piecewise_bend
from ..geometry.rotations import matrix_to_quaternion
from ..models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape, cat_params
from ..tracking.ekf import GaussianState, ekf_update
from .joints import JointSolution, crossing_update, solve_joint
from .tracker import SplitEvent, reattach_joint_end

__all__ = [
    "KinkOptions",
    "CentrelineProfile",
    "KinkAnalysis",
    "TurningProfile",
    "turning_profile",
    "Criteria3DReport",
    "Tracker3DOptions",
    "Part3D",
    "Joint3D",
    "FrameState3D",
    "ArticulatedTracker3D",
    "axis_joint_update",
    "axis_points",
    "axis_coordinates",
    "centreline_profile",
    "section_coverage",
    "CylinderFit",
    "fit_cylinder",
    "kink_analysis",
    "zone_frame",
    "solve_axis_joint",
]


# ----------------------------------------------------------------------------- geometry


def _half_width(p: PartParams) -> Tensor:
    """``(B,)`` half-width ``a0 (a1 + a3) / 2`` of 3D parts."""
    return p.shape.a0 * 0.5 * (p.shape.a1 + p.shape.a3)


def axis_points(params: PartParams, y: Tensor) -> Tensor:
    """World points of the parts' bent major axes.

    Args:
        params: ``B`` 3D parts.
        y: ``(M,)`` shared or ``(B, M)`` undeformed model-frame ``y`` coordinates.

    Returns:
        ``(B, M, 3)`` world points ``c + R T(0, y, 0)`` (tapering leaves the axis).
    """
    B = params.pose.translation.shape[0]
    yy = y.expand(B, y.shape[-1]) if y.dim() == 1 else y
    zero = torch.zeros_like(yy)
    q = torch.stack([zero, yy, zero], -1)
    g = params.deformation
    q = piecewise_bend(q, g.b0, g.b1, g.b2)
    R = params.rotation_matrix()
    return params.pose.translation.unsqueeze(1) + q @ R.transpose(-1, -2)


def _polyline_project(points: Tensor, poly: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Project ``points (N, 3)`` on the polyline ``poly (M, 3)`` with vertex coordinates
    ``y (M,)``: the interpolated coordinate ``(N,)`` and the distance ``(N,)``."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    ab2 = ab.square().sum(-1).clamp_min(torch.finfo(poly.dtype).tiny)
    t = (((points.unsqueeze(1) - a) * ab).sum(-1) / ab2).clamp(0.0, 1.0)  # (N, M-1)
    d2 = (points.unsqueeze(1) - (a + t.unsqueeze(-1) * ab)).square().sum(-1)
    k = d2.argmin(-1)
    tk = t.gather(1, k.unsqueeze(1)).squeeze(1)
    yy = y[k] + tk * (y[k + 1] - y[k])
    return yy, d2.gather(1, k.unsqueeze(1)).squeeze(1).sqrt()


def axis_coordinates(points: Tensor, params: PartParams, *, n: int = 48) -> tuple[Tensor, Tensor]:
    """Each datum's coordinate along one part's bent axis and its distance to the axis.

    Args:
        points: ``(N, 3)``; params: one 3D part (B = 1); n: axis samples (>= 2).

    Returns:
        ``(y (N,), distance (N,))``: the undeformed model ``y`` of the nearest point of the
        axis segment ``[-L, L]`` (``L = a0 a2``) and the distance to it (input units).
    """
    L = params.half_length()[0]
    ys = torch.linspace(-1.0, 1.0, n, dtype=points.dtype, device=points.device) * L
    poly = axis_points(params, ys)[0]
    return _polyline_project(points, poly, ys)


def zone_frame(params: PartParams, side: int = 0) -> tuple[Tensor, Tensor]:
    """World frame ``(R (B, 3, 3), c (B, 3))`` of 3D parts or of one of their end zones.

    ``side = 0``: the model frame. ``side = -1`` / ``+1``: the rigid frame of the fixed
    (``y <= b1``) / relocation (``y >= b2``) zone, which moves rigidly whatever the
    bending (eq. 2): a joint at that end of a part is carried by that frame. The zone maps
    ``p -> M (p - (0, b, 0)) + t`` with ``M`` the rotation by ``-th`` about the model z
    axis in the x-y plane, ``th = b0 (b - y0)``, ``t = ((1 - cos th)/b0, y0 + sin th / b0, 0)``.
    """
    R, c = params.rotation_matrix(), params.pose.translation
    if side == 0:
        return R, c
    g = params.deformation
    b = g.b1 if side < 0 else g.b2
    y0 = 0.5 * (g.b1 + g.b2)
    sarm = b - y0
    th = g.b0 * sarm
    co, si = torch.cos(th), torch.sin(th)
    zero, one = torch.zeros_like(co), torch.ones_like(co)
    M = torch.stack([torch.stack([co, si, zero], -1), torch.stack([-si, co, zero], -1),
                     torch.stack([zero, zero, one], -1)], -2)
    sc, vs = _sinc_versinc(th)
    t = torch.stack([sarm * vs, y0 + sarm * sc, zero], -1)
    off = t - M[..., :, 1] * b.unsqueeze(-1)
    return R @ M, c + (R @ off.unsqueeze(-1)).squeeze(-1)


@torch.no_grad()
def _grid_samples(model: PartModel, n: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """Model samples on the ``(nu, nv)`` grid ``(B, M, 3)``, unit normals from the grid's
    finite differences ``(B, M, 3)`` and ``(B, M)`` bool where the normal is well defined
    (cheaper than the exact normals of :meth:`PartModel.sample`; for point-to-plane errors)."""
    from ..models.part import _grid_uv

    nu, nv = n
    x = model(_grid_uv(n, model.translation.dtype, model.translation.device))
    B = x.shape[0]
    g = x.reshape(B, nu, nv, 3)
    tv = torch.roll(g, -1, 2) - torch.roll(g, 1, 2)
    tu = torch.cat([g[:, 1:2] - g[:, :1], g[:, 2:] - g[:, :-2], g[:, -1:] - g[:, -2:-1]], 1)
    nrm = torch.linalg.cross(tv, tu)
    size = nrm.norm(dim=-1, keepdim=True)
    scale = (tu.norm(dim=-1, keepdim=True) * tv.norm(dim=-1, keepdim=True)).clamp_min(1e-30)
    ok = (size / scale).squeeze(-1) > 1e-3
    nrm = nrm / size.clamp_min(1e-30)
    return x, nrm.reshape(B, -1, 3), ok.reshape(B, -1)


def _rotation_angle(R: Tensor) -> Tensor:
    """Angle ``(...)`` of rotation matrices ``(..., 3, 3)`` in ``[0, pi]``."""
    tr = R.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.acos(((tr - 1.0) * 0.5).clamp(-1.0, 1.0))


# ----------------------------------------------------------------------------- kink criterion


@dataclass(frozen=True)
class KinkOptions:
    """Kink criterion settings (lengths in half-widths of the part, angles in radians).

    bin_width: slice width along the axis; min_bin_points: data a slice needs for a
    centre; gap / window: the short-span directions are fitted to the slice centres in
    ``[gap, gap + window]`` on either side of a candidate (near the data's ends the
    window shrinks, down to ``min_window``); long_gap: the same for the long span
    (clipped to the data); tip_margin: slices within this distance of the data's ends
    are dropped (the caps bias their centres); joint_margin: data this close to a known
    joint of the part are ignored (its corner is not a new kink); joint_clearance: a kink
    this close to a known joint of the part is that joint's corner, not a new one, and
    does not split the part (its data may reach past the joint, beyond the hole that
    ``joint_margin`` cuts, and the turning is measured over ``gap + min_window`` on either
    side); min_angle: least
    short-span turning of a kink; short_smooth / long_smooth: the short- and long-span
    turning profiles are averaged over this distance on either side of each slice (a
    kink's short turning is flat over ``2 gap``, its long turning over ``2 long_gap``, so
    this only removes noise); margin: by how much the short-span turning must exceed the
    threshold; max_span_ratio: candidates whose short-to-long window
    distance ratio is above this cannot tell a kink from a smooth bend and are skipped.
    """

    bin_width: float = 0.5
    min_bin_points: int = 5
    gap: float = 1.0
    window: float = 2.5
    min_window: float = 1.5
    long_gap: float = 3.0
    tip_margin: float = 1.0
    joint_margin: float = 1.0
    joint_clearance: float = 2.5
    min_angle: float = math.radians(12.0)
    max_span_ratio: float = 0.75
    short_smooth: float = 0.5
    long_smooth: float = 1.5
    margin: float = math.radians(1.5)


class CentrelineProfile(NamedTuple):
    """Slice centroids of a part's data: ``y (M,)`` slice centres along the axis
    (model units), ``centroids (M, 3)`` world, ``counts (M,)`` data per slice; slices
    with too few data are left out."""

    y: Tensor
    centroids: Tensor
    counts: Tensor


class TurningProfile(NamedTuple):
    """Turning of a centreline at its testable slices (:func:`turning_profile`):
    ``y (M,)`` slice positions (model units), ``u (M,)`` the same over the half-length,
    ``short``, ``long (M,)`` short- and long-span turning (radians), ``ratio (M,)``
    span ratios (float64, CPU)."""

    y: Tensor
    u: Tensor
    short: Tensor
    long: Tensor
    ratio: Tensor


class KinkAnalysis(NamedTuple):
    """Outcome of :func:`kink_analysis` at its best candidate.

    turning: short-span turning (radians, averaged over ``frames``); turning_long:
    long-span turning; span_ratio: short over long window distance; kink: whether the
    criterion holds; y: model-frame axis coordinate of the kink (nan when no candidate);
    point: ``(3,)`` world kink point in this frame (the closest approach of the two
    short-span lines; nan if none); frames: frames averaged there; profile: this frame's
    :class:`TurningProfile`; directions: the unit directions ``(3,)`` of the centreline
    before and after the kink (the short-span lines, oriented along increasing ``y``), or
    None.
    """

    turning: float
    turning_long: float
    span_ratio: float
    kink: bool
    y: float
    point: Tensor
    frames: int = 0
    profile: TurningProfile | None = None
    directions: tuple | None = None


def _circle_centres(q: Tensor, idx: Tensor, nb: int, ok: Tensor) -> tuple[Tensor, Tensor]:
    """Algebraic (Kasa) circle fits ``x^2 + y^2 + D x + E y + F = 0`` of the 2D points
    ``q (N, 2)`` of every slice ``idx (N,)``: centres ``(nb, 2)`` and radii ``(nb,)``
    (nan where ``ok`` is False or the fit is singular)."""
    A = torch.stack([q[:, 0], q[:, 1], torch.ones_like(q[:, 0])], -1)  # (N, 3)
    b = -(q.square().sum(-1))
    AtA = torch.zeros(nb, 3, 3, dtype=q.dtype, device=q.device).index_add_(
        0, idx, A.unsqueeze(-1) * A.unsqueeze(-2))
    Atb = torch.zeros(nb, 3, dtype=q.dtype, device=q.device).index_add_(0, idx, A * b.unsqueeze(-1))
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    AtA = torch.where(ok.view(-1, 1, 1), AtA, eye)
    sol = torch.linalg.solve(AtA + 1e-12 * eye, Atb.unsqueeze(-1)).squeeze(-1)
    centre = -0.5 * sol[:, :2]
    r2 = centre.square().sum(-1) - sol[:, 2]
    nan = torch.full_like(r2, float("nan"))
    radius = torch.where(ok & (r2 > 0), r2.clamp_min(0.0).sqrt(), nan)
    return centre, radius


class _Slices(NamedTuple):
    idx: Tensor  # (N,) slice of each datum
    nb: int
    ok: Tensor  # (nb,) slices with enough data, away from the data's ends
    centres_y: Tensor  # (nb,)
    counts: Tensor  # (nb,)
    q: Tensor  # (N, 2) each datum in its slice's plane
    along: Tensor  # (N,) its offset along the axis there
    frame: tuple  # axis point, tangent, e1, e2 (nb, 3) each


def _slices(points: Tensor, params: PartParams, options: KinkOptions) -> _Slices:
    """The data sliced along one part's bent axis, each datum in its slice's plane."""
    hw = float(_half_width(params)[0])
    hl = float(params.half_length()[0])
    bw = options.bin_width * hw
    if not bw > 0:
        raise ValueError(f"params: expected a half-width > 0, got {hw}")
    dt, dev = points.dtype, points.device
    y, _ = axis_coordinates(points, params)
    nb = max(1, int(math.ceil(2 * hl / bw)))
    idx = ((y + hl) / bw).floor().clamp(0, nb - 1).long()
    counts = torch.zeros(nb, dtype=dt, device=dev).index_add_(0, idx, torch.ones_like(y))
    centres_y = -hl + (torch.arange(nb, dtype=dt, device=dev) + 0.5) * bw
    ok = counts >= options.min_bin_points
    lo, hi = float(y.min()) + options.tip_margin * hw, float(y.max()) - options.tip_margin * hw
    ok = ok & (centres_y >= lo) & (centres_y <= hi)
    # the axis point and a frame (tangent, two normals) at each slice centre
    h = 0.25 * bw
    ax = axis_points(params, torch.cat([centres_y, centres_y - h, centres_y + h]))[0].reshape(3, nb, 3)
    a0, tan = ax[0], ax[2] - ax[1]
    tan = tan / tan.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    ref = params.rotation_matrix()[0][:, 2].expand(nb, 3)  # the model z axis (bending leaves it)
    e1 = torch.linalg.cross(tan, ref)
    e1 = e1 / e1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    e2 = torch.linalg.cross(tan, e1)
    rel = points - a0[idx]
    q = torch.stack([(rel * e1[idx]).sum(-1), (rel * e2[idx]).sum(-1)], -1)
    along = (rel * tan[idx]).sum(-1)
    return _Slices(idx, nb, ok, centres_y, counts, q, along, (a0, tan, e1, e2))


def _shared_radius_centres(sl: _Slices, cq: Tensor, radius: Tensor, good: Tensor, *,
                           iterations: int = 4) -> Tensor:
    """Geometric circle centres ``(nb, 2)`` of the good slices with one radius shared by
    all of them (alternately: Gauss-Newton steps of each centre at that radius, the
    radius as the median of the slices' mean distances), starting from ``cq``."""
    q, idx, nb = sl.q, sl.idx, sl.nb
    dt, dev = q.dtype, q.device
    r = radius[good].median()
    c = torch.where(good.unsqueeze(-1), cq, torch.zeros_like(cq))
    use = good[idx].to(dt)
    eye = torch.eye(2, dtype=dt, device=dev)
    cnt = torch.zeros(nb, dtype=dt, device=dev).index_add_(0, idx, torch.ones_like(use)).clamp_min(1.0)
    for _ in range(iterations):
        v = q - c[idx]
        d = v.norm(dim=-1).clamp_min(torch.finfo(dt).tiny)
        n = v / d.unsqueeze(-1)
        A = torch.zeros(nb, 2, 2, dtype=dt, device=dev).index_add_(
            0, idx, n.unsqueeze(-1) * n.unsqueeze(-2) * use.view(-1, 1, 1))
        g = torch.zeros(nb, 2, dtype=dt, device=dev).index_add_(0, idx, n * ((d - r) * use).unsqueeze(-1))
        A = torch.where(good.view(-1, 1, 1), A, eye)
        step = torch.linalg.solve(A + 1e-9 * eye, g.unsqueeze(-1)).squeeze(-1)
        c = c + torch.where(good.unsqueeze(-1), step, torch.zeros_like(step))
        dist = (q - c[idx]).norm(dim=-1)
        r = (torch.zeros(nb, dtype=dt, device=dev).index_add_(0, idx, dist) / cnt)[good].median()
    return torch.where(good.unsqueeze(-1), c, cq)


def section_coverage(points: Tensor, params: PartParams, *, options: KinkOptions = KinkOptions(),
                     bins: int = 12) -> float:
    """How much of the tube around a part's axis its data cover: the median, over the
    axis slices of :func:`centreline_profile`, of the fraction of ``bins`` equal angular
    sectors about the slice's circle centre that hold data.

    About 1 for a whole-surface cloud (a multi-view reconstruction, a mesh's vertices) and
    about 1/2 for a one-sided scan (a depth camera's view of a tube: the half facing it).

    Args:
        points: ``(N, 3)`` the part's data; params: the part (B = 1).
        options: :class:`KinkOptions` (the slicing); bins: angular sectors (>= 4).

    Returns:
        The coverage in ``[0, 1]``; nan when no slice has enough data.
    """
    check_shape(points, ("N", 3), "points")
    check_floating(points, "points")
    if bins < 4:
        raise ValueError(f"bins: expected >= 4, got {bins}")
    if points.shape[0] == 0:
        return float("nan")
    sl = _slices(points, params, options)
    cq, radius = _circle_centres(sl.q, sl.idx, sl.nb, sl.ok)
    good = sl.ok & torch.isfinite(radius)
    if not bool(good.any()):
        return float("nan")
    v = sl.q - cq[sl.idx]
    sector = ((torch.atan2(v[:, 1], v[:, 0]) + math.pi) / (2 * math.pi) * bins).long().clamp(0, bins - 1)
    hit = torch.zeros(sl.nb, bins, dtype=torch.bool, device=points.device)
    hit[sl.idx, sector] = True
    return float(hit[good].to(points.dtype).mean(-1).median())


def centreline_profile(points: Tensor, params: PartParams, *, options: KinkOptions = KinkOptions(),
                       shared_radius: bool = False) -> CentrelineProfile:
    """The data's centreline along a part's axis: one centre per slice.

    The data are sliced by their coordinate along the part's bent axis
    (:func:`axis_coordinates`, slices of ``bin_width`` half-widths). In each slice the
    data, expressed in the plane perpendicular to the axis there, get an algebraic circle
    fit whose centre is the slice's centre (a surface point cloud's centroid would
    wander with the uneven spread of the points around the tube); slices whose fit fails
    or gives a radius outside ``[0.3, 3]`` half-widths fall back to the centroid.

    With ``shared_radius`` the centres are then refined by geometric circle fits with
    one radius common to all slices (:func:`section_coverage` tells when: a one-sided
    scan). An algebraic fit to a half circle is pulled towards the seen side and, with
    three unknowns per slice, noisy: on a one-sided scan with 1 % noise a straight tube's
    centreline turns by about 10 degrees from slice to slice with it and by 6 with the
    shared radius (3-4 on a whole surface).

    Args:
        points: ``(N, 3)`` the part's data; params: the part (B = 1).
        options: :class:`KinkOptions` (bin width, least data per slice, tip margin).
        shared_radius: refine the centres with one radius for all slices (default False).

    Returns:
        :class:`CentrelineProfile` ordered by ``y``.
    """
    check_shape(points, ("N", 3), "points")
    check_floating(points, "points")
    hw = float(_half_width(params)[0])
    if not options.bin_width * hw > 0:
        raise ValueError(f"params: expected a half-width > 0, got {hw}")
    dt, dev = points.dtype, points.device
    if points.shape[0] == 0:
        e = torch.zeros(0, dtype=dt, device=dev)
        return CentrelineProfile(e, e.reshape(0, 3), e)
    sl = _slices(points, params, options)
    idx, nb, ok, centres_y, counts, q, along = sl.idx, sl.nb, sl.ok, sl.centres_y, sl.counts, sl.q, sl.along
    a0, tan, e1, e2 = sl.frame
    mean_along = torch.zeros(nb, dtype=dt, device=dev).index_add_(0, idx, along) / counts.clamp_min(1.0)
    cq, radius = _circle_centres(q, idx, nb, ok)
    good = torch.isfinite(radius) & (radius >= 0.3 * hw) & (radius <= 3.0 * hw)
    if shared_radius and int(good.sum()) >= 3:
        cq = _shared_radius_centres(sl, cq, radius, good)
    centroid = torch.zeros(nb, 3, dtype=dt, device=dev).index_add_(0, idx, points) / counts.clamp_min(1.0).unsqueeze(-1)
    fitted = a0 + cq[:, :1] * e1 + cq[:, 1:] * e2 + mean_along.unsqueeze(-1) * tan
    cen = torch.where(good.unsqueeze(-1), fitted, centroid)
    return CentrelineProfile(centres_y[ok], cen[ok], counts[ok])


class CylinderFit(NamedTuple):
    """A straight circular cylinder fitted to surface points (:func:`fit_cylinder`):
    ``point (3,)`` on its axis, unit ``direction (3,)``, ``radius`` and the robustly
    weighted ``rms`` of the radial residuals (0-dim), in the units of the input;
    ``converged``: whether the fit succeeded (else the starting axis and radius)."""

    point: Tensor
    direction: Tensor
    radius: Tensor
    rms: Tensor
    converged: bool


def fit_cylinder(points: Tensor, point: Tensor, direction: Tensor, radius: float | Tensor, *,
                 iterations: int = 10, scale: float = 2.0, fit_radius: bool = True) -> CylinderFit:
    """Robust Gauss-Newton fit of a straight circular cylinder to surface points.

    Minimises ``sum rho(|(x - p) x u| - r)`` (``rho``: Huber, threshold ``scale`` times
    the residuals' median absolute deviation) over the axis, a point ``p`` moved
    perpendicular to ``u`` and the direction ``u`` (4 degrees of freedom), and the
    radius ``r``. The residual is geometric, so that the half of a tube that a depth
    camera sees gives the same axis and radius as the whole tube, whereas distances to a
    given axis or an algebraic circle fit are pulled towards the seen side.

    Args:
        points: ``(N, 3)``; point, direction: ``(3,)`` the starting axis; radius: the
            starting radius (> 0).
        iterations: most Gauss-Newton steps (each a 5x5 solve; default 10).
        scale: the Huber threshold in robust standard deviations (default 2).
        fit_radius: also fit the radius (default True; False holds it).

    Returns:
        :class:`CylinderFit`, ``converged`` False (and the starting axis and radius) when
        there are fewer than 6 points, the system is singular or the radius leaves
        ``(0, inf)``.
    """
    check_shape(points, ("N", 3), "points")
    check_floating(points, "points")
    check_shape(point, (3,), "point")
    check_shape(direction, (3,), "direction")
    dt, dev = points.dtype, points.device
    tiny = torch.finfo(dt).tiny
    p0 = point.to(dtype=dt, device=dev)
    u0 = direction.to(dtype=dt, device=dev)
    u0 = u0 / u0.norm().clamp_min(tiny)
    r0 = torch.as_tensor(radius, dtype=dt, device=dev).reshape(())
    nan = torch.full((), float("nan"), dtype=dt, device=dev)
    if points.shape[0] < 6 or not bool(r0 > 0) or not bool(torch.isfinite(points).all()):
        return CylinderFit(p0, u0, r0, nan, False)
    p, u, r = p0, u0, r0
    eye = torch.eye(5, dtype=dt, device=dev)
    free_r = 1.0 if fit_radius else 0.0
    w = torch.ones(points.shape[0], dtype=dt, device=dev)
    for _ in range(iterations):
        # an orthonormal pair perpendicular to u
        ref = torch.zeros(3, dtype=dt, device=dev)
        ref[int(u.abs().argmin())] = 1.0
        e1 = torch.linalg.cross(u, ref)
        e1 = e1 / e1.norm()
        e2 = torch.linalg.cross(u, e1)
        v = points - p
        along = v @ u
        perp = v - along.unsqueeze(-1) * u
        d = perp.norm(dim=-1).clamp_min(tiny)
        n = perp / d.unsqueeze(-1)
        res = d - r
        mad = (res - res.median()).abs().median()
        c = (scale * 1.4826 * mad).clamp_min(torch.finfo(dt).eps * r)
        w = torch.where(res.abs() <= c, torch.ones_like(res), c / res.abs())
        n1, n2 = n @ e1, n @ e2
        J = torch.stack([-n1, -n2, -along * n1, -along * n2, torch.full_like(d, -free_r)], -1)  # (N, 5)
        A = J.T @ (w.unsqueeze(-1) * J)
        if not fit_radius:
            A = A + eye[4:5].T @ eye[4:5]
        step = torch.linalg.lstsq(A + 1e-12 * A.diagonal().mean() * eye, -(J.T @ (w * res)).unsqueeze(-1)).solution[:, 0]
        if not bool(torch.isfinite(step).all()):
            return CylinderFit(p0, u0, r0, nan, False)
        p = p + step[0] * e1 + step[1] * e2
        u = u + step[2] * e1 + step[3] * e2
        u = u / u.norm()
        r = r + step[4]
        if not bool(r > 0):
            return CylinderFit(p0, u0, r0, nan, False)
        if float(step.abs().max()) < 1e-10 * float(r):
            break
    v = points - p
    res = (v - (v @ u).unsqueeze(-1) * u).norm(dim=-1) - r
    rms = ((w * res.square()).sum() / w.sum().clamp_min(tiny)).sqrt()
    return CylinderFit(p, u, r, rms, True)


def _direction(profile: CentrelineProfile, lo: float, hi: float) -> tuple[Tensor, Tensor] | None:
    sel = (profile.y >= lo) & (profile.y <= hi)
    if int(sel.sum()) < 3:
        return None
    c = profile.centroids[sel]
    mean = c.mean(0)
    _, _, vh = torch.linalg.svd(c - mean, full_matrices=False)
    d = vh[0]
    if float((c[-1] - c[0]) @ d) < 0:
        d = -d
    return d, mean


def _angle(a: Tensor, b: Tensor) -> float:
    return float(torch.atan2(torch.linalg.cross(a, b).norm(), (a * b).sum()))


def _closest_approach(p0: Tensor, d0: Tensor, p1: Tensor, d1: Tensor) -> Tensor:
    """Midpoint of the closest approach of two lines ``p + s d`` (unit ``d``)."""
    w = p0 - p1
    b = float(d0 @ d1)
    den = 1.0 - b * b
    if den < 1e-9:
        return 0.5 * (p0 + p1)
    dd, e = float(d0 @ w), float(d1 @ w)
    s = (b * e - dd) / den
    u = (e - b * dd) / den
    return 0.5 * (p0 + s * d0 + p1 + u * d1)


def turning_profile(profile: CentrelineProfile, *, half_width: float, half_length: float,
                    options: KinkOptions = KinkOptions()) -> TurningProfile:
    """Short- and long-span turning of a centreline at every testable slice.

    Args:
        profile: :func:`centreline_profile` of the part's data.
        half_width, half_length: of the part (input units).
        options: :class:`KinkOptions`.

    Returns:
        :class:`TurningProfile` (empty when no slice is testable).
    """
    o = options
    hw = half_width
    g, w, G = o.gap * hw, o.window * hw, o.long_gap * hw
    rows = []
    if profile.y.numel() >= 6:
        ymin, ymax = float(profile.y[0]), float(profile.y[-1])
        wmin = o.min_window * hw
        for yc in profile.y.tolist():
            wb, wf = min(w, yc - g - ymin), min(w, ymax - g - yc)
            if wb < wmin - 1e-9 or wf < wmin - 1e-9:
                continue
            back, fwd = _direction(profile, yc - g - wb, yc - g), _direction(profile, yc + g, yc + g + wf)
            if back is None or fwd is None:
                continue
            gb, gf = min(G, yc - ymin - wb), min(G, ymax - wf - yc)
            ratio = (2 * g + 0.5 * (wb + wf)) / (gb + gf + 0.5 * (wb + wf))
            if ratio > o.max_span_ratio:
                continue
            back_l = _direction(profile, yc - gb - wb, yc - gb)
            fwd_l = _direction(profile, yc + gf, yc + gf + wf)
            if back_l is None or fwd_l is None:
                continue
            rows.append((yc, _angle(back[0], fwd[0]), _angle(back_l[0], fwd_l[0]), ratio))
    t = torch.tensor(rows, dtype=torch.float64).reshape(-1, 4)
    return TurningProfile(t[:, 0], t[:, 0] / max(half_length, 1e-12), t[:, 1], t[:, 2], t[:, 3])


def _interp(x: Tensor, xp: Tensor, fp: Tensor) -> Tensor:
    """Linear interpolation of ``fp(xp)`` (``xp`` increasing) at ``x``; nan outside."""
    if xp.numel() == 0:
        return torch.full_like(x, float("nan"))
    if xp.numel() == 1:
        return torch.where((x - xp[0]).abs() < 1e-9, fp[0].expand_as(x), torch.full_like(x, float("nan")))
    i = torch.searchsorted(xp, x).clamp(1, xp.numel() - 1)
    x0, x1 = xp[i - 1], xp[i]
    f = fp[i - 1] + (fp[i] - fp[i - 1]) * (x - x0) / (x1 - x0).clamp_min(1e-12)
    return torch.where((x < xp[0] - 1e-9) | (x > xp[-1] + 1e-9), torch.full_like(x, float("nan")), f)


def _smooth(y: Tensor, v: Tensor, half: float) -> Tensor:
    """Running mean of ``v`` over ``|y' - y| <= half`` (``y`` sorted)."""
    if half <= 0 or v.numel() < 2:
        return v
    near = (y.unsqueeze(0) - y.unsqueeze(1)).abs() <= half + 1e-12
    return (near.to(v.dtype) @ v) / near.sum(-1).to(v.dtype)


def kink_analysis(profile: CentrelineProfile, *, half_width: float, half_length: float,
                  options: KinkOptions = KinkOptions(), history: Sequence[TurningProfile] = ()) -> KinkAnalysis:
    """The kink criterion on a centreline profile (see the module docstring).

    The turning profiles of the current frame and of ``history`` (earlier frames of the
    same part, matched by the normalised axis coordinate ``y / half_length``) are
    averaged, which divides the noise of the measured angles by the square root of the
    number of frames; a kink persists from frame to frame while noise does not.

    Args:
        profile: :func:`centreline_profile` of the part's data.
        half_width, half_length: of the part (input units).
        options: :class:`KinkOptions`.
        history: earlier :class:`TurningProfile` of the part (any number).

    Returns:
        :class:`KinkAnalysis` at the testable slice of largest (averaged) short-span
        turning; ``kink`` False and ``y`` nan when no slice is testable. Its
        ``profile`` is this frame's :class:`TurningProfile` (to keep as history).
    """
    o = options
    nan = float("nan")
    tp = turning_profile(profile, half_width=half_width, half_length=half_length, options=o)
    dt, dev = profile.centroids.dtype, profile.centroids.device
    if tp.y.numel() == 0:
        return KinkAnalysis(0.0, 0.0, 1.0, False, nan, torch.full((3,), nan, dtype=dt, device=dev), 0, tp)
    short, long, ratio, n = tp.short.clone(), tp.long.clone(), tp.ratio.clone(), torch.ones_like(tp.short)
    for h in history:
        hs, hl, hr = (_interp(tp.u, h.u, f) for f in (h.short, h.long, h.ratio))
        ok = torch.isfinite(hs) & torch.isfinite(hl) & torch.isfinite(hr)
        short = short + torch.where(ok, hs, torch.zeros_like(hs))
        long = long + torch.where(ok, hl, torch.zeros_like(hl))
        ratio = ratio + torch.where(ok, hr, torch.zeros_like(hr))
        n = n + ok.to(n.dtype)
    short, long, ratio = short / n, long / n, ratio / n
    short = _smooth(tp.y, short, o.short_smooth * half_width)
    long = _smooth(tp.y, long, o.long_smooth * half_width)
    k = int(short.argmax())
    ts, tl, r, yc = float(short[k]), float(long[k]), float(ratio[k]), float(tp.y[k])
    kink = ts >= o.min_angle and ts >= 0.5 * (1.0 + r) * tl + o.margin
    g, w = o.gap * half_width, o.window * half_width
    ymin, ymax = float(profile.y[0]), float(profile.y[-1])
    back = _direction(profile, yc - g - min(w, yc - g - ymin), yc - g)
    fwd = _direction(profile, yc + g, yc + g + min(w, ymax - g - yc))
    if back is None or fwd is None:  # pragma: no cover - the slice was testable
        point = torch.full((3,), nan, dtype=dt, device=dev)
        dirs = None
    else:
        point = _closest_approach(back[1], back[0], fwd[1], fwd[0])
        dirs = (back[0], fwd[0])
    return KinkAnalysis(ts, tl, r, bool(kink), yc, point, int(n[k]), tp, dirs)


# ----------------------------------------------------------------------------- joints


def solve_axis_joint(R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor, *, prior: tuple[Tensor, Tensor],
                     ridge: float = 1e-3, axis_weight: float = 0.1) -> JointSolution:
    """Seed eq. 8 in least squares with a prior that the joint lies on both parts' axes.

    Minimises ``mean_t |R0 p0 - R1 p1 - (c1 - c0)|^2 + sum_i lam_i (x_i - q_i)^2`` over
    ``x = (p0, p1)`` with ``lam = ridge`` for the components along the parts' major axes
    (model ``y``) and ``ridge + axis_weight`` for the others, ``q`` the ``prior``.
    Elongated parts of a chain meet on their axes; a part's fitted frame may slide a
    little along its axis as the data near the joint change with the joint angle (the
    other part hides its end), which the unconstrained estimate reads as an offset of the
    joint from the axes. The prior keeps the joint near the axes, where the motion then
    places it along them (for a hinge, the point where the axes cross). With
    ``axis_weight = 0`` this is :func:`~torch_artseg.segmentation.joints.solve_joint`.

    Args:
        R0, R1: ``(T, 3, 3)`` rotations (model frame -> world) of the two parts' frames.
        c0, c1: ``(T, 3)`` their origins (world).
        prior: ``(q0, q1)``, each ``(3,)``, in each part's frame (e.g. the kink point on
            each axis, ``(0, y, 0)``).
        ridge, axis_weight: the prior weights (>= 0), relative to the mean data term.

    Returns:
        :class:`~torch_artseg.segmentation.joints.JointSolution`.
    """
    if not (ridge >= 0 and axis_weight >= 0):
        raise ValueError(f"ridge, axis_weight: expected values >= 0, got {ridge}, {axis_weight}")
    if axis_weight == 0:
        return solve_joint(R0, c0, R1, c1, ridge=ridge, prior=prior)
    check_shape(R0, ("T", 3, 3), "R0")
    T = R0.shape[0]
    A = torch.cat([R0, -R1], -1).reshape(T * 3, 6) / math.sqrt(T)
    b = (c1 - c0).reshape(T * 3) / math.sqrt(T)
    lam = _axis_prior_weights(ridge, axis_weight, dtype=A.dtype, device=A.device)
    q = torch.cat([prior[0], prior[1]])
    x = torch.linalg.solve(A.T @ A + torch.diag(lam), A.T @ b + lam * q)
    p0, p1 = x[:3], x[3:]
    x0 = c0 + R0 @ p0
    x1 = c1 + R1 @ p1
    gap = (x0 - x1).square().sum(-1).mean().sqrt()
    with torch.no_grad():
        sv = torch.linalg.svdvals(A)
        cond = sv[-1] / sv[0].clamp_min(torch.finfo(A.dtype).tiny)
    return JointSolution(p0, p1, 0.5 * (x0 + x1), gap, cond)


def _axis_prior_weights(ridge: float, axis_weight: float, **kw) -> Tensor:
    """``(6,)`` prior weights of :func:`solve_axis_joint` per coordinate of ``(p0, p1)``:
    ``ridge`` along the parts' major axes (model ``y``), ``ridge + axis_weight`` across."""
    lam = torch.full((6,), ridge + axis_weight, **kw)
    lam[1] = lam[4] = ridge
    return lam


def axis_joint_update(state: GaussianState, R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor, *,
                      prior: tuple[Tensor, Tensor], noise: float, ridge: float = 1e-3, axis_weight: float = 0.1,
                      process_noise: float = 0.0) -> GaussianState:
    """One Kalman update of a joint ``x = (p0, p1)`` with one frame: the recursive form of
    :func:`solve_axis_joint`.

    The measurement is seed eq. 8 in this frame, ``R0 p0 - R1 p1 = c1 - c0`` (variance
    ``noise**2`` per coordinate), together with the priors of :func:`solve_axis_joint` as a
    pseudo-measurement ``x = q`` of variance ``noise**2 / lam_i`` (``lam`` = ``ridge`` along
    the parts' axes, ``ridge + axis_weight`` across): with ``process_noise = 0``, updating
    a state that holds the batch solution of frames ``1..T`` (its covariance ``noise**2 (A^T
    A + T diag(lam))^-1``) with frames ``T+1..T'`` gives the batch solution of frames
    ``1..T'``. Without the pseudo-measurement the estimate would drift, along the hinge
    axis that eq. 8 leaves undetermined, wherever the parts' frames carry a bias (e.g. the
    data of a one-sided scan pull them towards the camera).

    Args:
        state: ``GaussianState(x (6,), P (6, 6))``.
        R0, R1: ``(3, 3)`` rotations (model frame -> world) of the two parts' frames.
        c0, c1: ``(3,)`` their origins (world).
        prior: ``(q0, q1)``, each ``(3,)``, in each part's frame.
        noise: measurement standard deviation (world units, > 0).
        ridge, axis_weight: the prior weights (>= 0) of :func:`solve_axis_joint`.
        process_noise: standard deviation (per coordinate, per frame) of a random walk of
            ``x`` added to ``P`` before the update (default 0).

    Returns:
        The updated :class:`~torch_artseg.tracking.ekf.GaussianState`.
    """
    if not noise > 0:
        raise ValueError(f"noise: expected > 0, got {noise}")
    if not (ridge >= 0 and axis_weight >= 0 and process_noise >= 0):
        raise ValueError(f"ridge, axis_weight, process_noise: expected values >= 0, got {ridge}, {axis_weight}, "
                         f"{process_noise}")
    check_shape(R0, (3, 3), "R0")
    check_shape(R1, (3, 3), "R1")
    check_shape(c0, (3,), "c0")
    check_shape(c1, (3,), "c1")
    kw = dict(dtype=c0.dtype, device=c0.device)
    lam = _axis_prior_weights(ridge, axis_weight, **kw)
    has = lam > 0
    eye = torch.eye(6, **kw)
    H = torch.cat([torch.cat([R0, -R1], -1), eye[has]], 0)
    z = torch.cat([c1 - c0, torch.cat([prior[0], prior[1]])[has]])
    var = torch.cat([torch.full((3,), noise ** 2, **kw), noise ** 2 / lam[has]])
    P = state.P + eye * process_noise ** 2 if process_noise > 0 else state.P
    return ekf_update(GaussianState(state.x, P), z, None, torch.diag(var), H=H).state


# ----------------------------------------------------------------------------- state


class Criteria3DReport(NamedTuple):
    """The three split criteria of one part at one frame.

    error, bending, kink: whether each holds; split: all three; rms, baseline: error of
    fit (point-to-plane rms) now and its baseline; theta: bending angle (radians); rate:
    mean ``|d theta|`` per frame; kink_analysis: the :class:`KinkAnalysis`.
    """

    error: bool
    bending: bool
    kink: bool
    split: bool
    rms: float
    baseline: float
    theta: float
    rate: float
    kink_analysis: KinkAnalysis


@dataclass(frozen=True)
class Tracker3DOptions:
    """Options of :class:`ArticulatedTracker3D` (sizes relative to a part's half-width,
    angles in radians; defaults in the signature).

    Data and fitting. max_points: data subsample per frame for fitting (the monitor sees
    every point). n_samples: ``(nu, nv)`` model samples per part for correspondences.
    first_iterations / iterations: Euler steps on the first frame / per round on later
    frames; rounds: assignment-and-fit rounds per frame. robust_scale: Cauchy scale of
    the data forces. velocity_damping: of the pose extrapolation. fuzzifier: of the
    orphans' weights. overlap: how far a new part extends past the kink; orphans lie
    within ``1 + overlap`` half-widths of a joint. shape_frames: a new part's shape
    adapts during this many frames, then is held (default 0: held from its creation,
    its size measured from its data at the split). bending_stiffness: energy of the bend
    per unit of data weight (default 0: a part follows its data's bend). min_zone /
    zone_stiffness: the bending zone ``[b1, b2]`` is kept at least ``min_zone``
    half-lengths long (energy ``zone_stiffness / 2`` per unit of data weight times the
    squared shortfall): a part bends like an elastic body, over a length.
    one_sided / one_sided_coverage: whether the clouds are one-sided scans (the side of
    the object facing a depth camera) rather than whole surfaces; None (default): decided
    on the first frame, one-sided when the data cover less than ``one_sided_coverage`` of
    the tube around the first part's axis (:func:`section_coverage`: about 1 for a whole
    surface, 1/2 for a scan). All the data of a one-sided scan lie on the seen side, so
    that every datum a model does not explain (its neighbour's near a joint, its own
    beyond a cap that does not match) pulls it towards that side: a rigid link's pose is
    then re-centred after each fit on a cylinder fitted to its tube
    (:func:`fit_cylinder`, holding its radius, caps and the data within two half-widths
    of its joints left out), and the data's centreline is measured with one radius for
    all slices (:func:`centreline_profile`).
    align_offset / align_angle / reinit_bend: before each fit, a part whose data's
    centreline leaves its straight axis by more than ``align_offset`` half-widths (rms)
    is turned about its axis to face the bend when the bend's plane is more than
    ``align_angle`` away from the model's (at zero curvature the fit cannot find the
    plane: by symmetry its gradient vanishes), and its bending is re-initialised at the
    data's bend when the data turn more than ``reinit_bend`` beyond the model; a straight
    centreline holds the part straight. rigid_turning: a part born of a split is held
    straight (a rigid link) until its own centreline turns by at least this much (a kink
    developing inside it: then it bends, and may split in turn). outlier_distance:
    points farther than this from every part get label 0. seed: of the subsampling.

    Split criteria. min_age: frames a part is tracked before it may split;
    baseline_frames: the median rms of a part's first frames is its baseline error (a
    new part keeps its parent's baseline when that is lower). error_ratio /
    error_margin: criterion 1 holds when ``rms > error_ratio * baseline + error_margin *
    half_width`` (point-to-plane rms); with the long bending zone a kink leaves a misfit
    that bending cannot remove, but a small one next to 1 % noise, so criterion 1 is
    permissive by default (the error above its baseline). bend_angle / bend_rate /
    rate_window: criterion 2 holds when ``|theta| >= bend_angle`` and its mean change per
    frame over ``rate_window`` frames is ``>= bend_rate``. kink: :class:`KinkOptions`
    (criterion 3); kink_frames: the turning profiles of this many recent frames are
    averaged and all are needed (a kink persists, noise does not). max_parts: upper
    bound on live parts.

    Joints. joint_settle: a part's first frames (its pose converging from its
    initialisation) are not used for its joints. joint_min_rotation: relative rotation
    of a joint's parts needed to establish it, over at least ``joint_min_frames`` frames
    (all frames since the split, else the last ``joint_window``); joint_max_residual:
    bound on the estimate's residual (with the axis prior: of the gap across the parts'
    axes). joint_ridge: ridge towards the kink point; joint_axis_prior: extra weight
    pulling the joint towards the parts' axes (:func:`solve_axis_joint`; 0: the plain
    :func:`~torch_artseg.segmentation.joints.solve_joint` estimate). joint_noise: the
    Kalman filter's measurement noise. joint_crossing / joint_crossing_min_sin /
    joint_slide_noise: an established joint's coordinates along both parts' axes are
    also measured where the axes come closest
    (:func:`~torch_artseg.segmentation.joints.axes_crossing`; each axis uncertain by
    joint_crossing half-widths across itself, None: not measured), in frames whose axes
    make an angle of sine at least joint_crossing_min_sin, after a random walk of
    joint_slide_noise half-widths along the axes (a part's frame slides along its axis;
    as in :class:`~torch_artseg.segmentation.tracker.TrackerOptions`). joint_stiffness:
    point-to-point constraint stiffness per unit of data weight.
    """

    max_points: int = 1500
    n_samples: tuple[int, int] = (10, 48)
    first_iterations: int = 60
    iterations: int = 8
    rounds: int = 1
    min_age: int = 3
    baseline_frames: int = 3
    error_ratio: float = 1.0
    error_margin: float = 0.0
    bend_angle: float = math.radians(8.0)
    bend_rate: float = math.radians(0.2)
    rate_window: int = 3
    kink: KinkOptions = KinkOptions()
    max_parts: int = 6
    fuzzifier: float = 2.0
    overlap: float = 1.0
    shape_frames: int = 0
    joint_min_rotation: float = math.radians(20.0)
    joint_settle: int = 2
    joint_max_residual: float = 0.2
    joint_min_frames: int = 5
    joint_window: int = 10
    joint_ridge: float = 1e-3
    joint_axis_prior: float = 0.1
    joint_noise: float = 0.1
    joint_stiffness: float = 0.02
    joint_crossing: float | None = 0.1
    joint_crossing_min_sin: float = 0.25
    joint_slide_noise: float = 0.05
    bending_stiffness: float = 0.0
    min_zone: float = 0.5
    zone_stiffness: float = 10.0
    robust_scale: float = 1.0
    velocity_damping: float = 0.7
    outlier_distance: float = 3.0
    kink_frames: int = 3
    align_offset: float = 0.1
    align_angle: float = math.radians(10.0)
    reinit_bend: float = math.radians(10.0)
    rigid_turning: float = math.radians(8.0)
    one_sided: bool | None = None
    one_sided_coverage: float = 0.8
    seed: int = 0


@dataclass
class Part3D:
    """A live part: id, lineage, parameters (one item) and monitoring history."""

    id: int
    parent: int | None
    created_frame: int
    params: PartParams
    prev: PartParams | None = None
    baseline_rms: float | None = None
    inherited_rms: float | None = None  # the parent's baseline
    rms_history: list = field(default_factory=list)
    theta_history: list = field(default_factory=list)
    report: Criteria3DReport | None = None
    turning_history: list = field(default_factory=list)  # recent TurningProfile

    @property
    def age(self) -> int:
        return len(self.rms_history)


@dataclass
class Joint3D:
    """A joint of parts ``a`` and ``b``: ``p_a``, ``p_b (3,)`` in the frames of the parts'
    end zones ``side_a`` / ``side_b`` (+1 relocation, -1 fixed)."""

    id: int
    a: int
    b: int
    created_frame: int
    p_a: Tensor
    p_b: Tensor
    side_a: int = 1
    side_b: int = -1
    established_frame: int | None = None
    state: GaussianState | None = None
    frames: list = field(default_factory=list)  # (R_a, c_a, R_b, c_b) per frame since creation
    residual: float = float("nan")
    prior: tuple | None = None  # (p_a, p_b) from the split: the ridge target
    window_start: int | None = None  # re-estimate from frames[window_start:] (a part was split)

    @property
    def established(self) -> bool:
        return self.established_frame is not None


class FrameState3D(NamedTuple):
    """What the tracker knows after a frame.

    parts: live :class:`Part3D` (creation order); params: their :class:`PartParams`
    stacked (B = number of parts); joints: established joints as ``(joint, x (3,))``
    world positions; labels: ``(N,)`` int64 part id of every input point (0: farther
    than ``outlier_distance`` from every part); rms: ``(B,)`` point-to-plane rms error
    of fit; split: the :class:`~torch_artseg.segmentation.tracker.SplitEvent` of this
    frame or None.
    """

    frame: int
    parts: list
    params: PartParams
    joints: list
    labels: Tensor
    rms: Tensor
    split: SplitEvent | None


# ----------------------------------------------------------------------------- tracker


def _extrapolate(cur: PartParams, prev: PartParams | None, damping: float) -> PartParams:
    """Damped constant-velocity prediction of a 3D pose (shape and bending are kept)."""
    if prev is None or damping == 0:
        return cur
    dc = cur.pose.translation - prev.pose.translation
    R, Rp = cur.rotation_matrix(), prev.rotation_matrix()
    aa = rotation_matrix_to_axis_angle(R @ Rp.transpose(-1, -2))
    Rn = axis_angle_to_rotation_matrix(damping * aa) @ R
    return cur._replace(pose=Pose(cur.pose.translation + damping * dc, matrix_to_quaternion(Rn)))


class ArticulatedTracker3D:
    """Active part decomposition of an articulated object from 3D point clouds.

    Args:
        options: :class:`Tracker3DOptions`.
        dtype, device: of the computation (default float64 on the CPU).

    Call :meth:`step` once per frame with that frame's points; read :attr:`parts`,
    :attr:`joints`, :attr:`splits`.
    """

    def __init__(self, *, options: Tracker3DOptions = Tracker3DOptions(), dtype: torch.dtype = torch.float64,
                 device=None) -> None:
        if not isinstance(options, Tracker3DOptions):
            raise TypeError(f"options: expected a Tracker3DOptions, got {type(options).__name__}")
        if options.max_points < 32:
            raise ValueError(f"options.max_points: expected >= 32, got {options.max_points}")
        if options.one_sided not in (None, True, False):
            raise TypeError(f"options.one_sided: expected None, True or False, got {options.one_sided!r}")
        if not 0.0 < options.one_sided_coverage <= 1.0:
            raise ValueError(f"options.one_sided_coverage: expected a value in (0, 1], got {options.one_sided_coverage}")
        self.options = options
        #: whether the clouds are one-sided scans (``options.one_sided``, or decided on the
        #: first frame when that is None; None before it)
        self.one_sided: bool | None = options.one_sided
        self.dtype, self.device = dtype, device
        self.parts: list[Part3D] = []
        self.joints: list[Joint3D] = []
        self.splits: list[SplitEvent] = []
        self._next_part = 1
        self._next_joint = 1
        self.frame = -1
        self._gen = torch.Generator(device="cpu").manual_seed(int(options.seed))

    # ------------------------------------------------------------------ lookup
    def part(self, pid: int) -> Part3D:
        """The live part of id ``pid`` (KeyError if none)."""
        for p in self.parts:
            if p.id == pid:
                return p
        raise KeyError(pid)

    def _joint_point(self, j: Joint3D, pid: int, params: PartParams | None = None) -> Tensor:
        """World position ``(3,)`` of joint ``j`` as carried by part ``pid``."""
        side = j.side_a if pid == j.a else j.side_b
        p = self.part(pid).params if params is None else params
        R, c = zone_frame(p, side)
        return c[0] + R[0] @ (j.p_a if pid == j.a else j.p_b)

    def joint_position(self, j: Joint3D) -> Tensor:
        """World position ``(3,)`` of a joint: the midpoint of its point on each part."""
        return 0.5 * (self._joint_point(j, j.a) + self._joint_point(j, j.b))

    # ------------------------------------------------------------------ data weights
    def _segments(self, params: PartParams, ids: list[int]) -> tuple[Tensor, Tensor, list]:
        """Each part's axis range ``[lo, hi] (K,)`` (model y) for the data assignment: the
        axis up to a half-width before its ends, cut at the part's joints (a part extends
        past its joints by the overlap, the data there belong to the other part), and the
        world joint positions ``[(ia, ib, x (3,))]``."""
        hw = _half_width(params)
        hl = params.half_length()
        reach = (hl - hw).clamp_min(0.25 * hl)
        lo, hi = -reach.clone(), reach.clone()
        index = {pid: i for i, pid in enumerate(ids)}
        joints = []
        for j in self.joints:
            if j.a not in index or j.b not in index:
                continue
            ia, ib = index[j.a], index[j.b]
            xa = self._joint_point(j, j.a, params.select(slice(ia, ia + 1)))
            xb = self._joint_point(j, j.b, params.select(slice(ib, ib + 1)))
            xj = 0.5 * (xa + xb)
            joints.append((ia, ib, xj))
            for i, side in ((ia, j.side_a), (ib, j.side_b)):
                yj = axis_coordinates(xj.unsqueeze(0), params.select(slice(i, i + 1)))[0][0]
                if side > 0:
                    hi[i] = torch.minimum(hi[i], yj)
                else:
                    lo[i] = torch.maximum(lo[i], yj)
        bad = hi - lo < 0.5 * hw  # a cut that left no axis: keep the part's whole axis
        lo = torch.where(bad, -reach, lo)
        hi = torch.where(bad, reach, hi)
        return lo, hi, joints

    def _assign(self, points: Tensor, params: PartParams, ids: list[int]) -> tuple[Tensor, Tensor, Tensor]:
        """Force weights ``(K, N)``, each datum's nearest part (index ``(N,)``) and its
        signed distance to that part's surface ``(N,)``: each datum belongs to the part
        whose surface it is nearest, the part approximated by a tube of its half-width
        around its bent axis cut at its joints (:meth:`_segments`; the union of such
        tubes is what the data sample), except the
        *orphans* within ``1 + overlap`` half-widths of a joint, shared by the joint's two
        parts with the fuzzy weights of their squared distances (seed §3.1)."""
        o = self.options
        K = len(ids)
        hw = _half_width(params)
        lo, hi, joints = self._segments(params, ids)
        s = torch.linspace(0.0, 1.0, 17, dtype=points.dtype, device=points.device)
        ys = lo.unsqueeze(-1) + s.unsqueeze(0) * (hi - lo).unsqueeze(-1)  # (K, 17)
        axes = axis_points(params, ys)  # (K, 17, 3)
        sd = torch.stack([_polyline_project(points, axes[k], ys[k])[1] for k in range(K)]) - hw.unsqueeze(-1)
        near = sd.argmin(0)
        weights = torch.nn.functional.one_hot(near, K).T.to(points.dtype)
        for ia, ib, xj in joints:
            r = (1.0 + o.overlap) * float(torch.minimum(hw[ia], hw[ib]))
            orphan = (points - xj).norm(dim=-1) < r
            if not bool(orphan.any()):
                continue
            pair = torch.stack([sd[ia, orphan], sd[ib, orphan]], -1).square()
            fw = fuzzy_weights(pair, fuzzifier=o.fuzzifier)
            weights[:, orphan] = 0.0
            weights[ia, orphan] = fw[:, 0]
            weights[ib, orphan] = fw[:, 1]
        best = sd.min(0)
        return weights, best.indices, best.values

    # ------------------------------------------------------------------ fitting
    def _prior_energy(self, ids: list[int], n_data: Tensor):
        """Energies added to the data forces: a bending stiffness, the least length of the
        bending zone and the point-to-point constraints of the established joints."""
        est = [j for j in self.joints if j.established and j.a in ids and j.b in ids]
        k = self.options.joint_stiffness * n_data
        kb = self.options.bending_stiffness * n_data
        kz = self.options.zone_stiffness * n_data
        zmin = self.options.min_zone
        index = {pid: i for i, pid in enumerate(ids)}
        K = len(ids)

        def energy(model: PartModel) -> Tensor:
            hl = (model.a0 * model.a2).detach()
            theta = model.b0 * (model.b2 - model.b1)
            e = 0.5 * kb * (hl * theta).square()
            short = torch.relu(zmin * hl - (model.b2 - model.b1))
            e = e + 0.5 * kz * short.square()
            if not est:
                return e
            p = model.params
            for j in est:
                ia, ib = index[j.a], index[j.b]
                Ra, ca = zone_frame(p, j.side_a)
                Rb, cb = zone_frame(p, j.side_b)
                xa = ca[ia] + Ra[ia] @ j.p_a
                xb = cb[ib] + Rb[ib] @ j.p_b
                gap = 0.5 * (xa - xb).square().sum() * torch.minimum(k[ia], k[ib])
                onehot = torch.zeros(K, dtype=e.dtype, device=e.device)
                onehot[ia] = 1.0
                onehot[ib] = 1.0
                e = e + gap * onehot
            return e

        return energy

    def _compact(self, points: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Per-part padded data ``(K, n, 3)``, mask ``(K, n)`` and weights ``(K, n)`` of
        the data with a weight above 1e-3 (each part only sees its own data)."""
        sel = weights > 1e-3
        counts = sel.sum(-1)
        n = max(int(counts.max()), 3)
        order = torch.argsort((~sel).to(torch.int8), dim=-1, stable=True)[:, :n]
        mask = torch.gather(sel, 1, order)
        data = points[order]  # (K, n, 3)
        w = torch.gather(weights, 1, order) * mask.to(weights.dtype)
        # parts with fewer than 3 data keep their pose: give them their 3 nearest anyway
        few = mask.sum(-1) < 3
        if bool(few.any()):
            mask = mask.clone()
            mask[few, :3] = True
            w = w.clone()
            w[few, :3] = 1e-6
        return data, mask, w

    def _fit(self, points: Tensor, init: PartParams, ids: list[int], iterations: int,
             straight: Tensor | None = None) -> PartModel:
        o = self.options
        K = len(ids)
        model = PartModel.from_params(init, n_nodes=None)
        fopts = FitOptions(n_samples=o.n_samples, max_iter=iterations, rtol=1e-6, robust="cauchy",
                           robust_scale=o.robust_scale)
        adapting = [self.part(pid).age < o.shape_frames or self.part(pid).parent is None for pid in ids]
        rigid = torch.tensor([not a for a in adapting], device=points.device)
        fixed = {n: rigid for n in ("a1", "a2", "a3", "eps", "taper")} if bool(rigid.any()) else {}
        if straight is not None and bool(straight.any()):
            fixed.update({n: straight for n in ("b0", "b1", "b2")})
        fixed = fixed or None
        for r in range(o.rounds if K > 1 else 1):
            with torch.no_grad():
                if K > 1:
                    weights, _, _ = self._assign(points, model.params.detach(), ids)
                else:
                    weights = torch.ones(1, points.shape[0], dtype=points.dtype, device=points.device)
            data, mask, w = self._compact(points, weights)
            extra = self._prior_energy(ids, w.sum(-1))
            fit_model(model, data, mask=mask, weights=w, options=fopts, extra_energy=extra, fixed=fixed)
        self._guard(model, init)
        return model

    @staticmethod
    @torch.no_grad()
    def _guard(model: PartModel, init: PartParams) -> None:
        """Items whose fit left non-finite values, or changed a part's size by more than a
        factor 1.5 in one frame (a fit gone astray), keep their starting values."""
        p = model.params
        bad = torch.zeros(model.batch_size, dtype=torch.bool, device=model.translation.device)
        for t in (model.translation, model.rotation, model.a1, model.a2, model.a3, model.eps, model.b0):
            bad |= ~torch.isfinite(t.reshape(model.batch_size, -1)).all(-1)
        L0, L1 = init.half_length(), p.half_length()
        bad |= (L1 > 1.5 * L0) | (L1 < L0 / 1.5)
        if bool(bad.any()):
            ref = PartModel.from_params(init, n_nodes=None)
            for name, q in model.named_parameters():
                q[bad] = getattr(ref, name)[bad]

    @torch.no_grad()
    def _errors(self, points: Tensor, model: PartModel, ids: list[int]) -> tuple[Tensor, Tensor]:
        """Final weights ``(K, n)`` and per-part point-to-plane rms ``(K,)``."""
        K = len(ids)
        params = model.params.detach()
        if K > 1:
            weights, _, _ = self._assign(points, params, ids)
        else:
            weights = torch.ones(1, points.shape[0], dtype=points.dtype, device=points.device)
        data, _, w = self._compact(points, weights)
        samples, normals, ok = _grid_samples(model, self.options.n_samples)
        corr = closest_points(data, samples)
        nrm = torch.gather(normals, 1, corr.index.unsqueeze(-1).expand(-1, -1, 3))
        good = torch.gather(ok, 1, corr.index)
        d = torch.where(good, ((data - corr.point) * nrm).sum(-1), corr.sq_dist.sqrt())
        rms = torch.sqrt((w * d.square()).sum(-1) / w.sum(-1).clamp_min(1e-12))
        return weights, rms

    def _store(self, model: PartModel, rms: Tensor, *, record: bool = True) -> None:
        fitted = model.params.detach()
        for i, part in enumerate(self.parts):
            new = fitted.select(slice(i, i + 1))
            if record or not part.rms_history:
                part.prev = part.params if record and part.rms_history else None
                part.rms_history.append(float(rms[i]))
                part.theta_history.append(float(new.bending_angle()[0]))
            else:
                part.rms_history[-1] = float(rms[i])
                part.theta_history[-1] = float(new.bending_angle()[0])
            part.params = new
            if part.baseline_rms is None and part.age >= self.options.baseline_frames:
                own = float(torch.tensor(part.rms_history[:self.options.baseline_frames]).median())
                part.baseline_rms = own if part.inherited_rms is None else min(own, part.inherited_rms)

    @torch.no_grad()
    def _recentre(self, points: Tensor) -> None:
        """Re-centre each straight part born of a split on a cylinder fitted to its tube
        (one-sided scans, see :class:`Tracker3DOptions`): its axis moves onto the
        cylinder's (the least rotation, the centre's projection), its radius is held; a
        fit that would turn it by more than 5 degrees or move it by more than half a
        half-width is ignored."""
        if len(self.parts) < 2:
            return
        ids = [p.id for p in self.parts]
        weights, _, _ = self._assign(points, cat_params([p.params for p in self.parts]), ids)
        # the joints where the parts were fitted (before any of them is re-centred)
        at = [(j, self.joint_position(j)) for j in self.joints if j.a in ids and j.b in ids]
        for i, part in enumerate(self.parts):
            p = part.params
            if part.parent is None or float(p.bending_angle()[0].abs()) > 1e-3:
                continue
            hw, hl = float(_half_width(p)[0]), float(p.half_length()[0])
            data = points[weights[i] >= 0.5]
            if data.shape[0] < 30:
                continue
            y, _ = axis_coordinates(data, p)
            keep = y.abs() < hl - 1.5 * hw  # not the caps
            for j, xj in at:
                if part.id in (j.a, j.b):
                    keep &= (data - xj).norm(dim=-1) > 2.0 * hw
            if int(keep.sum()) < 30:
                continue
            R, c = p.rotation_matrix()[0], p.pose.translation[0]
            u = R[:, 1]
            cyl = fit_cylinder(data[keep], c, u, hw, fit_radius=False)
            if not cyl.converged:
                continue
            u2 = cyl.direction if float(cyl.direction @ u) > 0 else -cyl.direction
            c2 = cyl.point + ((c - cyl.point) @ u2) * u2
            if float(u2 @ u) < math.cos(math.radians(5.0)) or float((c2 - c).norm()) > 0.5 * hw:
                continue
            axis = torch.linalg.cross(u, u2)
            sn = axis.norm()
            if float(sn) > 1e-12:
                turn = axis_angle_to_rotation_matrix((axis / sn * torch.atan2(sn, u @ u2)).reshape(1, 3))[0]
                R = turn @ R
            part.params = p._replace(pose=Pose(c2.reshape(1, 3), matrix_to_quaternion(R).reshape(1, 4)))

    # ------------------------------------------------------------------ bend alignment
    def _align(self, p: PartParams, data: Tensor, *, rigid: bool = False) -> tuple[PartParams, bool | None]:
        """Turn a part about its axis to face its data's bend and re-initialise its bending
        when the data turn much more than the model (see :class:`Tracker3DOptions`).

        Returns the new parameters and whether the part is to be held straight in this
        frame's fit (its data's centreline is straight: bending would only fit noise; or,
        with ``rigid``, a part born of a split whose centreline shows no turning of at
        least ``rigid_turning``); None when the centreline is too short to tell."""
        o = self.options
        prof = centreline_profile(data, p, options=o.kink, shared_radius=bool(self.one_sided))
        if prof.y.numel() < 6:
            return p, None
        hw = float(_half_width(p)[0])
        g0 = p.deformation
        straight = p._replace(deformation=g0._replace(b0=torch.zeros_like(g0.b0)))
        if rigid:
            ka0 = kink_analysis(prof, half_width=hw, half_length=float(p.half_length()[0]), options=o.kink)
            if ka0.turning < o.rigid_turning:
                return straight, True
        R, c = p.rotation_matrix()[0], p.pose.translation[0]
        q = (prof.centroids - c) @ R  # model-frame coordinates of the centres
        y = q[:, 1]
        A = torch.stack([torch.ones_like(y), y], -1)
        xz = q[:, [0, 2]]
        coef = torch.linalg.lstsq(A, xz).solution
        off = xz - A @ coef
        if float(off.square().sum(-1).mean().sqrt()) < o.align_offset * hw:
            return straight, True
        _, _, vh = torch.linalg.svd(off - off.mean(0), full_matrices=False)
        phi = float(torch.atan2(vh[0, 1], vh[0, 0]))
        if phi > math.pi / 2:
            phi -= math.pi
        elif phi <= -math.pi / 2:
            phi += math.pi
        theta_model = float(p.bending_angle()[0])
        if abs(phi) > o.align_angle:
            cp, sp = math.cos(phi), math.sin(phi)
            Ry = torch.tensor([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]], dtype=R.dtype, device=R.device)
            R = R @ Ry
            q = q @ Ry
            p = p._replace(pose=Pose(p.pose.translation, matrix_to_quaternion(R).reshape(1, 4)))
        # the data's signed turning in the model's x-y plane around the kink
        ka = kink_analysis(prof, half_width=hw, half_length=float(p.half_length()[0]), options=o.kink)
        yk = ka.y if math.isfinite(ka.y) else float(y.median())
        g = o.kink.gap * hw
        back, fwd = q[y < yk - g][:, :2], q[y > yk + g][:, :2]
        if back.shape[0] < 3 or fwd.shape[0] < 3:
            return p, False

        def direction(pts: Tensor) -> Tensor:
            _, _, v = torch.linalg.svd(pts - pts.mean(0), full_matrices=False)
            d = v[0]
            return -d if float(d[1]) < 0 else d

        db, df = direction(back), direction(fwd)
        turn = float(torch.atan2(db[0] * df[1] - db[1] * df[0], (db * df).sum()))
        theta_data = -turn  # a bend b0 > 0 turns the axis clockwise in the x-y plane
        if abs(theta_data) - abs(theta_model) < o.reinit_bend and theta_data * theta_model >= 0:
            return p, False
        if abs(theta_data) < o.reinit_bend:
            return p, False
        # re-initialise the bend: a bending zone at the kink, over the whole part (a
        # smooth bend) or in between, each with the curvature that reproduces the data's
        # turning; keep the one whose axis passes closest to the centreline
        L = float(p.half_length()[0])
        w = float(p.half_width()[0])
        inner = L - min(2.0 * w, 0.5 * L)
        dt, dev = R.dtype, R.device
        ys = torch.linspace(-L, L, 49, dtype=dt, device=dev)
        best = None
        half = 0.5 * o.min_zone * L
        for lo, hi in ((yk - half, yk + half), (yk - 0.5 * L, yk + 0.5 * L), (-inner, inner)):
            lo, hi = max(lo, -inner), min(hi, inner)
            if hi - lo < 0.5 * hw:
                continue
            b1 = torch.full((1,), lo, dtype=dt, device=dev)
            b2 = torch.full((1,), hi, dtype=dt, device=dev)
            b0 = theta_data / (hi - lo)
            for _ in range(2):  # the curvature whose axis turns as the data do
                pc = p._replace(deformation=p.deformation._replace(
                    b0=torch.full((1,), b0, dtype=dt, device=dev), b1=b1, b2=b2))
                axq = (axis_points(pc, ys)[0] - c) @ R
                ab, af = axq[ys < yk - g][:, :2], axq[ys > yk + g][:, :2]
                if ab.shape[0] < 3 or af.shape[0] < 3:
                    break
                mb, mf = direction(ab), direction(af)
                m = -float(torch.atan2(mb[0] * mf[1] - mb[1] * mf[0], (mb * mf).sum()))
                if abs(m) < 1e-9:
                    break
                b0 = b0 * theta_data / m
            pc = p._replace(deformation=p.deformation._replace(
                b0=torch.full((1,), b0, dtype=dt, device=dev), b1=b1, b2=b2))
            ax = axis_points(pc, ys)[0]
            near_y, _ = _polyline_project(prof.centroids, ax, ys)
            foot = axis_points(pc, near_y)[0]
            off = (prof.centroids - foot).mean(0)
            rms = float((prof.centroids - foot - off).square().sum(-1).mean().sqrt())
            if best is None or rms < best[0]:
                best = (rms, pc, off)
        if best is None:
            return p, False
        _, pc, off = best
        return pc._replace(pose=Pose(pc.pose.translation + off, pc.pose.rotation)), False

    def _align_all(self, points: Tensor, init: PartParams, ids: list[int]) -> tuple[PartParams, Tensor]:
        """:meth:`_align` for every part; returns the parameters and ``(K,)`` bool: straight."""
        o = self.options
        with torch.no_grad():
            if len(ids) > 1:
                weights, _, _ = self._assign(points, init, ids)
            else:
                weights = torch.ones(1, points.shape[0], dtype=points.dtype, device=points.device)
            out, straight = [], []
            for i, pid in enumerate(ids):
                p = init.select(slice(i, i + 1))
                keep = weights[i] >= 0.5
                hw = float(_half_width(p)[0])
                # the corner at a known joint is no bend of the part
                for j in self.joints:
                    if pid in (j.a, j.b) and j.a in ids and j.b in ids:
                        ia, ib = ids.index(j.a), ids.index(j.b)
                        xj = 0.5 * (self._joint_point(j, j.a, init.select(slice(ia, ia + 1)))
                                    + self._joint_point(j, j.b, init.select(slice(ib, ib + 1))))
                        keep = keep & ((points - xj).norm(dim=-1) >= (1.0 + o.overlap) * hw)
                has_joint = any(pid in (j.a, j.b) for j in self.joints)
                q, st = self._align(p, points[keep], rigid=has_joint)
                if st is None:
                    # too little of the part's centreline to judge (a short link between
                    # two joints): a part with joints is held straight, the first part
                    # bends freely
                    st = has_joint
                    if has_joint:
                        g = q.deformation
                        q = q._replace(deformation=g._replace(b0=torch.zeros_like(g.b0)))
                out.append(q)
                straight.append(st)
        return cat_params(out), torch.tensor(straight, device=points.device)

    # ------------------------------------------------------------------ monitor / split
    def _criteria(self, part: Part3D, ka: KinkAnalysis, hw: float) -> Criteria3DReport:
        o = self.options
        rms = part.rms_history[-1]
        base = part.baseline_rms if part.baseline_rms is not None else float("inf")
        err = rms > o.error_ratio * base + o.error_margin * hw
        hist = part.theta_history[-(o.rate_window + 1):]
        theta = hist[-1] if hist else 0.0
        rate = abs(hist[-1] - hist[0]) / (len(hist) - 1) if len(hist) >= 2 else 0.0
        bend = abs(theta) >= o.bend_angle and rate >= o.bend_rate
        kink = ka.kink and ka.frames >= o.kink_frames
        return Criteria3DReport(bool(err), bool(bend), bool(kink), bool(err and bend and kink), float(rms),
                                float(base), float(theta), float(rate), ka)

    def _part_data(self, points: Tensor, weights: Tensor, i: int, part: Part3D) -> Tensor:
        """The part's data (weight >= 0.5) away from its known joints."""
        hw = float(_half_width(part.params)[0])
        keep = weights[i] >= 0.5
        reach = self.options.kink.joint_margin * hw
        for j in self.joints:
            if part.id in (j.a, j.b):
                keep = keep & ((points - self._joint_point(j, part.id)).norm(dim=-1) >= reach)
        return points[keep]

    def _near_joint(self, part: Part3D, point: Tensor, reach: float) -> bool:
        """Whether ``point (3,)`` lies within ``reach`` of one of the part's joints."""
        return any(float((self._joint_point(j, part.id) - point).norm()) < reach
                   for j in self.joints if part.id in (j.a, j.b))

    def _monitor(self, points: Tensor, weights: Tensor, t: int) -> SplitEvent | None:
        o = self.options
        best = None
        for i, part in enumerate(self.parts):
            p = part.params
            hw = float(_half_width(p)[0])
            hl = float(p.half_length()[0])
            data = self._part_data(points, weights, i, part)
            prof = centreline_profile(data, p, options=o.kink, shared_radius=bool(self.one_sided))
            ka = kink_analysis(prof, half_width=hw, half_length=hl, options=o.kink,
                               history=part.turning_history[-(o.kink_frames - 1):] if o.kink_frames > 1 else ())
            part.turning_history = (part.turning_history + [ka.profile])[-max(o.kink_frames, 1):]
            rep = self._criteria(part, ka, hw)
            part.report = rep
            if len(self.parts) + 1 > o.max_parts:
                continue
            if part.age <= max(o.min_age, o.baseline_frames) or hl < 3.0 * hw:
                continue
            if rep.split and self._near_joint(part, ka.point, o.kink.joint_clearance * hw):
                continue
            if rep.split and (best is None or ka.turning > best[1].turning):
                best = (i, ka)
        if best is None:
            return None
        return self._split(best[0], best[1], t, points, weights)

    def _child(self, data: Tensor, knot: Tensor, toward: int, parent: PartParams, hw: float,
               direction: Tensor | None = None) -> PartParams | None:
        """A new part from the data on one side of a kink.

        Its axis and half-width are those of a cylinder fitted to the data's tube
        (:func:`fit_cylinder`, from the line through the kink point along ``direction``, the
        centreline's direction on that side from the kink analysis's slice centres, or the
        data's principal direction; when that fit fails or leaves the line by more than
        20 degrees: that line and the median distance of the data to it), its model ``y``
        oriented so that ``toward * y`` points at the kink; it runs from the data's far end
        to ``overlap`` half-widths past the kink point's projection on that axis.
        """
        o = self.options
        if data.shape[0] < 16:
            return None
        if direction is None or not bool(torch.isfinite(direction).all()):
            c = data.mean(0)
            _, _, vh = torch.linalg.svd(data - c, full_matrices=False)
            u = vh[0]
        else:
            u = direction / direction.norm()
        # toward > 0: the kink lies at +y of the part (the data at -y)
        X = data - knot
        s = X @ u
        if float(s.median()) * toward > 0:
            u = -u
            s = -s
        radial = (X - s.unsqueeze(-1) * u).norm(dim=-1)
        near = radial < 3.0 * hw  # data of this link, not of a neighbour across the kink
        if int(near.sum()) < 16:
            return None
        own, s, radial = data[near], s[near], radial[near]
        width: float | None = None
        # the link's axis and radius from a cylinder fit to its tube (caps left out): the
        # line through the kink along the centreline and the distances to it are pulled
        # towards the seen side of a one-sided scan
        mid = 0.5 * (s.max() + s.min())
        tube = (s - mid).abs() < 0.5 * (s.max() - s.min()) - hw
        cyl = fit_cylinder(own[tube] if int(tube.sum()) >= 16 else own, knot, u, float(radial.median()))
        if (cyl.converged and 0.5 * hw <= float(cyl.radius) <= 1.5 * hw
                and float((cyl.direction @ u).abs()) > math.cos(math.radians(20.0))):
            u = cyl.direction if float(cyl.direction @ u) > 0 else -cyl.direction
            knot = cyl.point + ((knot - cyl.point) @ u) * u  # the kink point on the fitted axis
            s = (own - knot) @ u
            width = float(cyl.radius)
        ov = o.overlap * hw
        if toward > 0:
            lo, hi = float(torch.quantile(s, 0.01)), ov
        else:
            lo, hi = -ov, float(torch.quantile(s, 0.99))
        if hi - lo < 3.0 * hw:
            return None
        centre = knot + u * 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        if width is None:
            side = (s - 0.5 * (lo + hi)).abs() < half - 1.5 * hw  # the tube, not its end caps
            width = float((radial[side] if int(side.sum()) >= 8 else radial).median().clamp(0.5 * hw, 1.5 * hw))
        # model x: the parent's x axis made perpendicular to the new axis
        Rp = parent.rotation_matrix()[0]
        ex = Rp[:, 0] - (Rp[:, 0] @ u) * u
        if float(ex.norm()) < 1e-6:
            ex = Rp[:, 2] - (Rp[:, 2] @ u) * u
        ex = ex / ex.norm()
        ez = torch.linalg.cross(ex, u)
        R = torch.stack([ex, u, ez], -1)
        dt, dev = data.dtype, data.device
        one = torch.ones(1, dtype=dt, device=dev)
        zero = torch.zeros(1, dtype=dt, device=dev)
        h1 = torch.full((1,), half, dtype=dt, device=dev)
        w1 = torch.full((1,), width, dtype=dt, device=dev) / parent.shape.a0
        return PartParams(Pose(centre.reshape(1, 3), matrix_to_quaternion(R).reshape(1, 4)),
                          Shape(one, w1, h1, w1.clone(), parent.shape.eps.clone()),
                          GlobalDeformation(zero, zero.clone(), -0.35 * h1, 0.35 * h1), None)

    def _split(self, i: int, ka: KinkAnalysis, t: int, points: Tensor, weights: Tensor) -> SplitEvent | None:
        o = self.options
        part = self.parts[i]
        p = part.params
        hw = float(_half_width(p)[0])
        data = points[weights[i] >= 0.5]
        y, _ = axis_coordinates(data, p)
        g = o.kink.gap * hw
        knot = ka.point
        da, db = ka.directions if ka.directions is not None else (None, None)
        ca = self._child(data[y < ka.y - g], knot, +1, p, hw, da)
        cb = self._child(data[y > ka.y + g], knot, -1, p, hw, db)
        if ca is None or cb is None:
            return None
        ida, idb = self._next_part, self._next_part + 1
        self._next_part += 2
        pa = Part3D(ida, part.id, t, ca, inherited_rms=part.baseline_rms)
        pb = Part3D(idb, part.id, t, cb, inherited_rms=part.baseline_rms)
        held = {(j.id, side): self._joint_point(j, part.id) for j in self.joints for side in ("a", "b")
                if getattr(j, side) == part.id}
        self.parts[i:i + 1] = [pa, pb]
        # joints of the old part move to the child that holds them
        for j in self.joints:
            for side in ("a", "b"):
                if getattr(j, side) != part.id:
                    continue
                xw = held[(j.id, side)]
                y_in_parent = float(axis_coordinates(xw.unsqueeze(0), p)[0][0])
                child, cp = (pa, ca) if y_in_parent < ka.y else (pb, cb)
                reattach_joint_end(j, side, child.id, xw, p, cp, zone_frame)
                if j.prior is not None:
                    pr = list(j.prior)
                    pr[0 if side == "a" else 1] = j.p_a if side == "a" else j.p_b
                    j.prior = tuple(pr)
                # the old part was not rigid (it held a kink): an estimate not yet made
                # starts afresh; an established one is re-estimated from the frames to come
                if j.established:
                    j.window_start = len(j.frames)
                else:
                    j.frames = []
        # the new joint: the kink point's projection on each new part's axis
        Ra, cza = zone_frame(ca, 1)
        Rb, czb = zone_frame(cb, -1)
        qa = Ra[0].T @ (knot - cza[0])
        qb = Rb[0].T @ (knot - czb[0])
        qa = torch.stack([torch.zeros_like(qa[0]), qa[1], torch.zeros_like(qa[0])])
        qb = torch.stack([torch.zeros_like(qb[0]), qb[1], torch.zeros_like(qb[0])])
        self.joints.append(Joint3D(self._next_joint, ida, idb, t, qa, qb, 1, -1, prior=(qa.clone(), qb.clone())))
        self._next_joint += 1
        ev = SplitEvent(t, part.id, (ida, idb))
        self.splits.append(ev)
        return ev

    # ------------------------------------------------------------------ joints
    def _update_joints(self, t: int) -> None:
        o = self.options
        for j in self.joints:
            pa, pb = self.part(j.a), self.part(j.b)
            Ra, ca = zone_frame(pa.params, j.side_a)
            Rb, cb = zone_frame(pb.params, j.side_b)
            if min(pa.age, pb.age) <= o.joint_settle:
                continue  # a new part's pose is still converging: its motion is not the joint's
            j.frames.append((Ra[0], ca[0], Rb[0], cb[0]))
            hw = float(torch.minimum(_half_width(pa.params), _half_width(pb.params))[0])
            prior = j.prior if j.prior is not None else (j.p_a, j.p_b)
            if not j.established:
                # all frames so far, else the recent ones (early frames may be inconsistent)
                tries = [j.frames] + ([j.frames[-o.joint_window:]] if len(j.frames) > o.joint_window else [])
                for frames in tries:
                    if self._solve(j, frames, hw, prior):
                        j.established_frame = t
                        if o.joint_crossing is not None:
                            # the axes' crossings in the frames that located it, as the
                            # filter takes them from now on
                            for Ra_, ca_, Rb_, cb_ in frames:
                                j.state = self._crossing_update(j.state, Ra_, ca_, Rb_, cb_, hw)
                            j.p_a, j.p_b = j.state.x[:3], j.state.x[3:]
                        break
            else:
                if j.state is None:
                    sigma2 = (o.joint_noise * hw) ** 2
                    j.state = GaussianState(torch.cat([j.p_a, j.p_b]),
                                            torch.eye(6, dtype=ca.dtype, device=ca.device) * sigma2 * 4)
                # eq. 8 in this frame and the batch solve's priors (the joint near both
                # parts' axes): without those the estimate drifts off the axes, along the
                # hinge axis that eq. 8 leaves free, wherever the parts' fitted frames are
                # biased (one-sided scans pull them towards the camera)
                j.state = axis_joint_update(j.state, Ra[0], ca[0], Rb[0], cb[0], prior=prior,
                                            noise=o.joint_noise * hw, ridge=o.joint_ridge,
                                            axis_weight=o.joint_axis_prior, process_noise=1e-3 * hw)
                if o.joint_crossing is not None:
                    j.state = self._crossing_update(j.state, Ra[0], ca[0], Rb[0], cb[0], hw)
                j.p_a, j.p_b = j.state.x[:3], j.state.x[3:]
                if j.window_start is not None:
                    self._reestimate(j, hw)

    def _crossing_update(self, state: GaussianState, Ra: Tensor, ca: Tensor, Rb: Tensor, cb: Tensor,
                         hw: float) -> GaussianState:
        """The joint's coordinates along both parts' axes measured where the axes cross
        (:func:`~torch_artseg.segmentation.joints.axes_crossing`, each axis uncertain by
        ``joint_crossing`` half-widths), after a random walk of ``joint_slide_noise``
        half-widths along them: a part's fitted frame slides along its axis as its
        neighbour hides and shows its end, which eq. 8 reads as the joint moving with it."""
        o = self.options
        return crossing_update(state, Ra, ca, Rb, cb, lateral=o.joint_crossing * hw,
                               slide=o.joint_slide_noise * hw, min_sin=o.joint_crossing_min_sin)

    def _solve(self, j: Joint3D, frames: list, hw: float, prior: tuple) -> bool:
        """Least-squares joint (seed eq. 8) over ``frames`` once their relative rotation
        reaches ``joint_min_rotation``; sets the Kalman state. False if not (yet) possible."""
        o = self.options
        if len(frames) < max(3, o.joint_min_frames):
            return False
        R0 = torch.stack([f[0] for f in frames])
        c0 = torch.stack([f[1] for f in frames])
        R1 = torch.stack([f[2] for f in frames])
        c1 = torch.stack([f[3] for f in frames])
        rel = R0.transpose(-1, -2) @ R1
        spread = float(_rotation_angle(rel @ rel[0].T).max())
        if spread < o.joint_min_rotation:
            return False
        sol = solve_axis_joint(R0, c0, R1, c1, ridge=o.joint_ridge, axis_weight=o.joint_axis_prior, prior=prior)
        j.residual = float(sol.residual)
        check = j.residual
        if o.joint_axis_prior > 0:
            # a part's frame may slide along its own axis (see solve_axis_joint): judge
            # the gap across the two axes, without its components along them
            gap = (c0 + R0 @ sol.p0) - (c1 + R1 @ sol.p1)
            ax = torch.stack([R0[:, :, 1], R1[:, :, 1]], -1)  # (T, 3, 2)
            q, _ = torch.linalg.qr(ax)
            across = gap - (q @ (q.transpose(-1, -2) @ gap.unsqueeze(-1))).squeeze(-1)
            check = float(across.square().sum(-1).mean().sqrt())
        if check > o.joint_max_residual * hw:
            return False
        j.p_a, j.p_b = sol.p0, sol.p1
        T = R0.shape[0]
        A = torch.cat([R0, -R1], -1).reshape(-1, 6)
        sigma2 = max(j.residual, o.joint_noise * hw) ** 2
        info = A.T @ A + T * torch.diag(_axis_prior_weights(o.joint_ridge, o.joint_axis_prior, dtype=A.dtype,
                                                            device=A.device))
        P = sigma2 * torch.linalg.inv(info)
        j.state = GaussianState(torch.cat([sol.p0, sol.p1]), 0.5 * (P + P.T))
        return True

    def _reestimate(self, j: Joint3D, hw: float) -> None:
        """Re-solve an established joint from the frames since one of its parts was split."""
        if self._solve(j, j.frames[j.window_start:], hw, (j.p_a.clone(), j.p_b.clone())):
            j.window_start = None

    # ------------------------------------------------------------------ public
    def _subsample(self, points: Tensor) -> Tensor:
        n = self.options.max_points
        if points.shape[0] <= n:
            return points
        idx = torch.randperm(points.shape[0], generator=self._gen)[:n].sort().values
        return points[idx.to(points.device)]

    def step(self, points: Tensor, *, allow_split: bool = True) -> FrameState3D:
        """Process the next frame's point cloud.

        Args:
            points: ``(N, 3)`` surface points of the object (any units), N >= 32.
            allow_split: False forbids splitting in this frame.

        Returns:
            :class:`FrameState3D` (``labels`` for all N input points).

        Raises:
            ValueError / TypeError: points not a finite floating ``(N, 3)`` tensor with
                N >= 32.
        """
        check_shape(points, ("N", 3), "points")
        check_floating(points, "points")
        check_finite(points, "points")
        if points.shape[0] < 32:
            raise ValueError(f"points: expected at least 32 points, got {points.shape[0]}")
        o = self.options
        points = points.to(dtype=self.dtype, device=self.device)
        sub = self._subsample(points)
        self.frame += 1
        t = self.frame
        first = not self.parts
        if first:
            p0 = init_from_moments(sub.unsqueeze(0))
            self.parts.append(Part3D(self._next_part, None, t, p0))
            self._next_part += 1
        init = cat_params([_extrapolate(p.params, p.prev, o.velocity_damping) for p in self.parts])
        ids = [p.id for p in self.parts]
        straight = None
        if not first:
            init, straight = self._align_all(sub, init, ids)
        model = self._fit(sub, init, ids, o.first_iterations if first else o.iterations, straight)
        _, rms = self._errors(sub, model, ids)
        self._store(model, rms)
        if self.one_sided is None:
            cover = section_coverage(points, self.parts[0].params, options=o.kink)
            self.one_sided = bool(cover < o.one_sided_coverage)  # nan (no slice): whole
        if self.one_sided:
            self._recentre(sub)
        split = None
        if allow_split:
            # the monitor sees every point (the centreline's noise falls with their number)
            with torch.no_grad():
                w_full, _, _ = self._assign(points, model.params.detach(), ids)
            split = self._monitor(points, w_full, t)
        if split is not None:
            init = cat_params([p.params for p in self.parts])
            ids = [p.id for p in self.parts]
            model = self._fit(sub, init, ids, o.first_iterations // 2)
            _, rms = self._errors(sub, model, ids)
            self._store(model, rms, record=False)
            if self.one_sided:
                self._recentre(sub)
        self._update_joints(t)
        params = cat_params([p.params for p in self.parts])
        with torch.no_grad():
            # labels: the nearest part surface by signed distance (inside a tube counts as
            # nearer; the noise common to both distances near a joint cancels)
            _, near, dist = self._assign(points, params, ids)
            labels = torch.tensor(ids, device=points.device)[near]
            hw_min = float(_half_width(params).min())
            labels = torch.where(dist > o.outlier_distance * hw_min, torch.zeros_like(labels), labels)
        joints = [(j, self.joint_position(j)) for j in self.joints if j.established]
        return FrameState3D(t, list(self.parts), params, joints, labels, rms, split)
