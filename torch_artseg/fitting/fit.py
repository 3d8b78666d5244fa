"""``fit_part``: fit one deformable part per batch item to 2D or 3D points.

The fit follows the physics-based framework (DESIGN.md §2): data forces from
nearest-point correspondences, integrated by first-order dynamics
(:class:`~torch_artseg.fitting.optimizer.PhysicsOptimizer`). The damping of
each parameter is set from the data (the diagonal of the Gauss–Newton matrix
``sum_i w_i |dx_i/dq|^2``, refreshed as correspondences change), so that one
time unit moves every parameter by a comparable fraction of its own scale and
``dt ~ 1`` is stable whatever the units. The fit runs in two stages as in the
seed: global parameters first (pose, shape, tapering, bending), then, when
``local=True``, the FEM local deformations regularised by the thin-plate
energy.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import torch
from torch import Tensor

from .._checks import check_finite, check_floating, check_same_device_dtype, check_shape
from .._ops import sqnorm
from ..geometry.rotations import matrix_to_quaternion
from ..models.part import (GlobalDeformation, PartModel, PartParams, Pose, Shape, _map, _part_points, contour_u_even)
from .correspondence import closest_points
from .forces import weighted_data_energy
from .optimizer import PhysicsOptimizer

__all__ = ["FitResult", "FitHistory", "FitOptions", "fit_part", "init_from_moments", "fit_model"]

GLOBAL_NAMES = ("translation", "rotation", "a1", "a2", "eps", "taper", "b0", "b1", "b2")


@dataclass
class FitHistory:
    """Per-iteration, per-item fitting log; ``to_csv`` writes it (no TensorBoard)."""

    rows: list[dict] = field(default_factory=list)

    def add(self, iteration: int, stage: str, data_e: Tensor, def_e: Tensor, rms: Tensor, dt: Tensor) -> None:
        for b in range(data_e.shape[0]):
            self.rows.append(dict(iteration=iteration, item=b, stage=stage, data_energy=float(data_e[b]),
                                  deformation_energy=float(def_e[b]), rms=float(rms[b]), dt=float(dt[b])))

    def to_csv(self, path) -> None:
        """Write ``iteration,item,stage,data_energy,deformation_energy,rms,dt`` rows to ``path``."""
        fields = ["iteration", "item", "stage", "data_energy", "deformation_energy", "rms", "dt"]
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(self.rows)


class FitResult(NamedTuple):
    """Result of :func:`fit_part` / :func:`fit_model`.

    model: the fitted :class:`PartModel` (B items); params: detached
    :class:`PartParams`; rms: ``(B,)`` root-mean-square distance of the data
    to the model (data units); iterations: ``(B,)`` accepted+rejected Euler
    steps taken while the item was active; converged: ``(B,)`` bool, True where the
    preconditioned energy decrement fell below the tolerance (False for items stopped by
    ``max_iter`` or whose step shrank to the optimizer's ``dt_min``); energy:
    ``(B,)`` final total energy; history: :class:`FitHistory` or None.
    """

    model: PartModel
    params: PartParams
    rms: Tensor
    iterations: Tensor
    converged: Tensor
    energy: Tensor
    history: FitHistory | None


@dataclass(frozen=True)
class FitOptions:
    """Options of the fit (all keyword arguments of :func:`fit_part`).

    n_samples: model samples for correspondences (2D: contour points, an int; 3D: the
    ``(nu, nv)`` latitude x longitude grid, or an int ``nu`` for ``(nu, 2 nu)``); max_iter: Euler steps per stage (0: the start is only evaluated); rtol: convergence tolerance on
    the relative energy decrease; robust / robust_scale: robust penalty, the
    scale relative to the part's half-width (``robust_scale * a0 a1``), but never below
    half of the half-width the fit started from: a step is accepted where it lowers the
    energy, and a step that shrinks the part lowers its data energy by shrinking the scale
    too (a part born of a split whose width went to nothing in one step, its energy with
    it, was moved 160 px off its data by that step);
    stiffness: ``(w0, w1)`` of the thin-plate energy, per unit of data density
    (multiplied by ``N / 2 pi``); refresh: damping refresh period in steps;
    fit_bending / fit_taper / fit_shape: which global groups move; search:
    correspondence search of 2D contours, ``"vertex"`` (default: nearest model
    sample then its two segments, twice as fast, the exact nearest point on a
    densely sampled contour, see :func:`closest_points`) or ``"segment"``.
    """

    n_samples: int | tuple[int, int] = 192
    max_iter: int = 200
    rtol: float = 1e-5
    robust: str | None = None
    robust_scale: float = 0.5
    stiffness: tuple[float, float] = (1e-2, 1e-3)
    refresh: int = 1
    fit_bending: bool = True
    fit_taper: bool = True
    fit_shape: bool = True
    search: str = "vertex"


def _valid_points(points: Tensor, mask: Tensor | None) -> Tensor:
    check_floating(points, "points")
    check_shape(points, ("B", "N", (2, 3)), "points")
    if points.shape[1] < 3:
        raise ValueError(f"points: expected at least 3 points per item, got {points.shape[1]}")
    if mask is None:
        check_finite(points, "points")
        return torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
    check_shape(mask, tuple(points.shape[:2]), "mask")
    if mask.dtype != torch.bool:
        raise TypeError(f"mask: expected dtype torch.bool, got {mask.dtype}")
    check_finite(points.masked_fill(~mask.unsqueeze(-1), 0.0), "points")
    few = mask.sum(-1) < 3
    if bool(few.any()):
        raise ValueError(f"mask: expected at least 3 valid points per item, got items {few.nonzero().flatten().tolist()}")
    return mask


def init_from_moments(points: Tensor, *, mask: Tensor | None = None, bend_zone: float = 0.35) -> PartParams:
    """Initial parameters from the data's first and second moments.

    Centre = mean; major axis (model y) = principal direction; semi-axes =
    98th percentile of the absolute coordinates along each principal axis.
    Straight (``b0 = 0``), bending zone ``[-bend_zone, bend_zone] * a2``,
    ``eps = 0.6`` (rounded box), no tapering.

    Args:
        points: ``(B, N, d)``; mask: ``(B, N)`` bool.

    Returns:
        :class:`PartParams` with ``local=None``.
    """
    mask = _valid_points(points, mask)
    points = points.masked_fill(~mask.unsqueeze(-1), 0.0)  # padding may hold anything
    w = mask.to(points.dtype).unsqueeze(-1)
    n = w.sum(1)
    c = (points * w).sum(1) / n
    X = (points - c.unsqueeze(1)) * w
    cov = X.transpose(1, 2) @ X / n.unsqueeze(-1)
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    d = points.shape[-1]
    major = evecs[..., -1]
    proj = X @ evecs  # (B, N, d)
    ext = []
    for k in range(d):
        a = proj[..., k].abs().masked_fill(~mask, float("nan"))
        ext.append(torch.nanquantile(a, 0.98, dim=1))
    ext = torch.stack(ext, -1).clamp_min(1e-6)
    B = points.shape[0]
    one = torch.ones(B, dtype=points.dtype, device=points.device)
    zero = torch.zeros_like(one)
    a2 = ext[..., -1]
    if d == 2:
        angle = torch.atan2(-major[..., 0], major[..., 1])
        rot, a1, a3, eps = angle, ext[..., 0], None, 0.6 * one
    else:
        # model axes: x = middle, y = major, z = minor (right-handed)
        ex, ey = evecs[..., 1], evecs[..., 2]
        ez = torch.linalg.cross(ex, ey)
        R = torch.stack([ex, ey, ez], -1)
        rot, a1, a3 = matrix_to_quaternion(R), ext[..., 1], ext[..., 0]
        eps = torch.stack([0.6 * one, 0.6 * one], -1)
    b0 = zero.clone()
    if d == 2:
        # curvature from a parabola x = c0 + c1 y + c2 y^2 through the data in
        # the principal frame: a constant-curvature bend gives x ~ b0 y^2 / 2
        ex = torch.stack([torch.cos(angle), torch.sin(angle)], -1)  # model x axis in the world
        xm, ym = (X * ex.unsqueeze(1)).sum(-1), (X * major.unsqueeze(1)).sum(-1)
        A = torch.stack([torch.ones_like(ym), ym, ym * ym], -1) * w
        rhs = xm.unsqueeze(-1) * w
        G = A.transpose(1, 2) @ A + 1e-9 * torch.eye(3, dtype=A.dtype, device=A.device)
        c2 = torch.linalg.solve(G, A.transpose(1, 2) @ rhs)[:, 2, 0]
        b0 = torch.maximum(torch.minimum(2.0 * c2, 1.0 / a2), -1.0 / a2)
    return PartParams(
        Pose(c, rot), Shape(one, a1, a2, a3, eps),
        GlobalDeformation(zero.clone(), b0, -bend_zone * a2, bend_zone * a2), None)


def _samples_u(model: PartModel, n: int | tuple[int, int]) -> Tensor:
    """Model coordinates of the samples: 2D ``(B, n)`` even in arc length on each
    part's starting shape; 3D the shared ``(N, 2)`` grid."""
    dt, dev = model.translation.dtype, model.translation.device
    if model.dim == 2:
        return contour_u_even(model.params.shape, n)
    from ..models.part import _grid_uv

    return _grid_uv(n, dt, dev)


def _fd_step(name: str, half_length: Tensor) -> Tensor:
    p = _LENGTH_POWER.get(name, 0)
    return 1e-5 * half_length ** p


def _global_jacobian(model: PartModel, u_corr: Tensor, names: list[str], items: Tensor | None = None) -> Tensor:
    """``(B, N, d, P)`` Jacobian of the model points at ``u_corr`` w.r.t. the named
    global parameters (flattened per item, in order), by forward differences
    evaluated in one batched call (it only sets the damping, a preconditioner).
    ``items``: optional ``(b,)`` long indices of the items to evaluate (``u_corr`` is then ``(b, N)``)."""
    base = model.params.detach()
    if items is not None:
        base = base.select(items)
    B = base.pose.translation.shape[0]
    hl = base.half_length()
    sizes = [math.prod(getattr(model, name).shape[1:]) for name in names]
    P = sum(sizes)
    # P moved copies and the base, parameter-major (copy k is items k B .. k B + B - 1),
    # the base last: every parameter repeated P + 1 times, then copy k's coordinate moved
    stacked = _map(base, lambda t: t.repeat(P + 1, *([1] * (t.dim() - 1))))
    steps, k = [], 0
    for name, n in zip(names, sizes):
        # b1 is only ever moved down, the others up (b2 too), so that b1 <= b2 holds
        h = _fd_step(name, hl) * (-1.0 if name == "b1" else 1.0)
        col = _field(stacked, name).view(P + 1, B, n)
        for i in range(n):
            col[k + i, :, i] += h
        steps.append(h.expand(n, B))
        k += n
    u_rep = u_corr.repeat(P + 1, *([1] * (u_corr.dim() - 1)))
    x = _part_points(stacked, u_rep, model.fem, "world", checked=False).reshape(P + 1, B, *u_corr.shape[1:2], -1)
    h = torch.cat(steps, 0).reshape(P, B, 1, 1)
    J = (x[:P] - x[P:]) / h  # (P, B, N, d): forward differences
    return J.permute(1, 2, 3, 0)


def _positive_definite(D: Tensor) -> Tensor:
    """``D (B, P, P)`` with each matrix that is not numerically positive definite (its
    Cholesky factorisation fails: a degenerate part, e.g. a length or width shrunk to
    nothing, makes the Gauss-Newton matrix singular to rounding) replaced by its diagonal,
    each entry at least ``1e-12`` times the largest and at least ``1e-12`` (non-finite
    entries: 1). The damping is a preconditioner: any positive definite one gives descent
    steps."""
    _, info = torch.linalg.cholesky_ex(D)
    bad = info != 0
    if not bool(bad.any()):
        return D
    d = torch.diagonal(D[bad], dim1=-2, dim2=-1)
    d = torch.where(torch.isfinite(d), d, torch.ones_like(d))
    d = torch.maximum(d, 1e-12 * d.abs().amax(-1, keepdim=True).clamp_min(1.0))
    D = D.clone()
    D[bad] = torch.diag_embed(d)
    return D


def _field(p: PartParams, name: str) -> Tensor:
    """The named global parameter of ``p`` (a field of its pose, shape or deformation)."""
    for group in (p.pose, p.shape, p.deformation):
        if name in group._fields:
            return getattr(group, name)
    raise KeyError(name)


def _polyline_u(u_s: Tensor, t: Tensor) -> Tensor:
    """Model parameter ``(B, N)`` at fractional sample positions ``t (B, N)`` along closed
    polylines sampled at increasing ``u_s (B, n)`` (linear between samples, wrapping)."""
    n = u_s.shape[-1]
    t = torch.remainder(t, n)
    i0 = torch.floor(t).long().clamp_max(n - 1)
    f = t - i0.to(t.dtype)
    i1 = torch.remainder(i0 + 1, n)
    u0, u1 = torch.gather(u_s, 1, i0), torch.gather(u_s, 1, i1)
    u1 = torch.where(i1 == 0, u1 + 2 * math.pi, u1)
    return u0 + f * (u1 - u0)


class _Subsample(NamedTuple):
    index: Tensor  # (B, n) long
    valid: Tensor  # (B, n) float, 0 for padding


def _subsample(mask: Tensor, target: int) -> _Subsample:
    """About ``target`` evenly spread valid data per item: every ``ceil(n_b / target)``-th
    valid datum in order (independent of padding, so padded batches match single fits)."""
    n_valid = mask.sum(-1, keepdim=True)
    stride = torch.ceil(n_valid.to(torch.float64) / target).clamp_min(1).to(torch.long)
    rank = torch.cumsum(mask.to(torch.long), -1) - 1
    sel = mask & (rank % stride == 0)
    n = int(sel.sum(-1).max())
    order = torch.argsort((~sel).to(torch.int8), dim=-1, stable=True)[:, :n]
    valid = torch.gather(sel, 1, order).to(torch.float64)
    return _Subsample(order, valid)


def _polyline_normals(samples: Tensor, index: Tensor) -> Tensor:
    """``(B, N, 2)`` unit normals of a closed polyline ``(B, M, 2)`` at the given vertices."""
    M = samples.shape[1]
    nxt = torch.gather(samples, 1, ((index + 1) % M).unsqueeze(-1).expand(*index.shape, 2))
    prv = torch.gather(samples, 1, ((index - 1) % M).unsqueeze(-1).expand(*index.shape, 2))
    t = nxt - prv
    n = torch.stack([t[..., 1], -t[..., 0]], -1)
    return n / sqnorm(n).sqrt().unsqueeze(-1).clamp_min(torch.finfo(n.dtype).tiny)


class _IndexCache:
    """Correspondence indices of the data at the accepted parameters of a fit.

    A full search runs only for the items whose parameters may have moved (the
    optimizer's unconverged items); the others keep their indices, which give
    exactly the same nearest points (``closest_points(index=...)`` re-projects
    onto the two segments next to the cached vertex) at a fraction of the cost.
    """

    def __init__(self, points: Tensor, closed: bool, search: str) -> None:
        self.points, self.closed, self.how = points, closed, search
        self.current: Tensor | None = None
        self.trial: Tensor | None = None

    @torch.no_grad()
    def search(self, samples: Tensor, active: Tensor | None) -> Tensor:
        if self.current is None or active is None or bool(active.all()):
            idx = closest_points(self.points, samples, closed=self.closed, search=self.how).index
        else:
            idx = self.current.clone()
            a = active.nonzero().squeeze(-1)
            if a.numel():
                idx[a] = closest_points(self.points[a], samples[a], closed=self.closed, search=self.how).index
        self.trial = idx
        return idx

    def accept(self, ok: Tensor) -> None:
        """Adopt the last evaluated indices for the items whose step was accepted ``(B,)``."""
        if self.trial is None:
            return
        self.current = self.trial if self.current is None else torch.where(ok.unsqueeze(-1), self.trial, self.current)


def _local_diag(model: PartModel, u_corr: Tensor, w: Tensor) -> Tensor:
    """Diagonal of ``sum_i w_i L_i^T L_i`` for the local dofs, shaped like ``model.local``
    (``u_corr``: 2D ``(B, N)`` contour parameters, 3D ``(B, N, 2)`` (u, v))."""
    if model.dim == 2:
        L = model.fem.interpolation_matrix(u_corr)  # (B, N, 2n)
    else:
        L = model.fem.interpolation_matrix(u_corr[..., 0], u_corr[..., 1])  # (B, N, 4 nu nv)
    diag = (w.unsqueeze(-1) * L.square()).sum(1)
    return diag.reshape(model.local.shape[:-1]).unsqueeze(-1).expand_as(model.local).clone()


# Units of each parameter as a power of length: the damping floor scales with
# (number of data) x length^(2 - 2 p) so that it is dimensionally consistent.
_LENGTH_POWER = {"translation": 1, "a1": 1, "a2": 1, "a3": 1, "b1": 1, "b2": 1, "local": 1,
                 "rotation": 0, "eps": 0, "taper": 0, "b0": -1}


_FLOOR_REL = 1e-4  # the damping floor per datum, relative to length^(2 - 2 p)


def _floor_power(name: str) -> int:
    """The damping floor's power of the length for the named parameter, ``2 - 2 p``."""
    return 2 - 2 * _LENGTH_POWER.get(name, 0)


def _damping_floor(power: int | Tensor, n_data: Tensor, half_length: Tensor, rel: float = _FLOOR_REL) -> Tensor:
    """``rel * n_data * half_length ** power`` (broadcasting; ``power`` from :func:`_floor_power`)."""
    return rel * n_data * half_length ** power


def fit_model(model: PartModel, points: Tensor, *, mask: Tensor | None = None, weights: Tensor | None = None,
              local: bool = False, options: FitOptions = FitOptions(), log: bool = False,
              extra_energy: Callable[[PartModel], Tensor] | None = None,
              fixed: dict[str, Tensor] | None = None, samples_u: Tensor | None = None) -> FitResult:
    """Fit an existing (warm-started) model batch to data in place.

    Args:
        model: :class:`PartModel` with B items (its values are the start).
        points: ``(B, N, d)``; mask: ``(B, N)`` bool; weights: ``(B, N)`` force weights.
        local: also fit the local deformations after the global stage.
        options: :class:`FitOptions`.
        log: record a :class:`FitHistory`.
        extra_energy: optional callable ``model -> (B,)`` adding energies to the
            items (e.g. point-to-point joint constraints between items); it is
            minimised together with the data and deformation energies.
        fixed: optional ``{parameter name: (B,) bool}``: items whose named global
            parameter is held at its current value (e.g. the shape of a rigid part).
        samples_u: optional model coordinates of the model samples, 2D only: ``(B,
            n_samples)`` (default: :func:`~torch_artseg.models.part.contour_u_even` of
            the model's starting shape, computed here; a caller that has it passes it).

    Returns:
        :class:`FitResult`.
    """
    mask = _valid_points(points, mask)
    # the data are constants of the fit (they may come out of a graph: cut it)
    points = points.detach().masked_fill(~mask.unsqueeze(-1), 0.0)  # padding may hold anything
    if weights is not None:
        weights = weights.detach()
    if points.shape[-1] != model.dim:
        raise ValueError(f"points: expected dimension {model.dim} for this model, got {points.shape[-1]}")
    if points.shape[0] != model.batch_size:
        raise ValueError(f"points: expected batch {model.batch_size} (the model's), got {points.shape[0]}")
    w = mask.to(points.dtype) if weights is None else weights * mask.to(points.dtype)
    if weights is not None:
        check_shape(weights, tuple(points.shape[:2]), "weights")
        check_finite(weights, "weights")
        if bool((weights < 0).any()):
            raise ValueError(f"weights: expected values >= 0, got minimum {float(weights.min()):.6g}")
    if options.robust not in (None, "cauchy", "huber"):
        raise ValueError(f"robust: expected one of (None, 'cauchy', 'huber'), got {options.robust!r}")
    if options.robust is not None and not options.robust_scale > 0:
        raise ValueError(f"robust_scale: expected > 0, got {options.robust_scale}")
    ns = options.n_samples
    if model.dim == 2 and not (isinstance(ns, int) and ns >= 8):
        raise ValueError(f"n_samples: expected an int >= 8 for a 2D model, got {ns!r}")
    if model.dim == 3 and not ((isinstance(ns, int) and ns >= 4) or (
            isinstance(ns, tuple) and len(ns) == 2 and all(isinstance(k, int) and k >= 4 for k in ns))):
        raise ValueError(f"n_samples: expected an int >= 4 or a (nu, nv) tuple of ints >= 4 for a 3D model, got {ns!r}")
    if isinstance(options.max_iter, bool) or not isinstance(options.max_iter, int) or options.max_iter < 0:
        raise ValueError(f"max_iter: expected an int >= 0 (0: evaluate the start only), got {options.max_iter!r}")
    if options.search not in ("segment", "vertex"):
        raise ValueError(f"search: expected 'segment' or 'vertex', got {options.search!r}")
    n_data = w.sum(-1).clamp_min(1.0)
    hist = FitHistory() if log else None
    o = options
    if samples_u is None:
        u_s = _samples_u(model, o.n_samples)
    else:
        if model.dim != 2:
            raise ValueError("samples_u: only for 2D models (3D models sample their (u, v) grid)")
        check_shape(samples_u, (model.batch_size, ns), "samples_u")
        check_same_device_dtype(points, {"samples_u": samples_u}, "points")
        u_s = samples_u
    closed = model.dim == 2
    w0, w1 = o.stiffness
    def_scale = n_data / (2 * math.pi)
    B = model.batch_size
    iterations = torch.zeros(B, dtype=torch.long, device=points.device)
    converged = torch.zeros(B, dtype=torch.bool, device=points.device)

    names = ["translation", "rotation"]
    if o.fit_shape:
        names += ["a1", "a2", "eps"] + (["a3"] if model.dim == 3 else [])
    if o.fit_taper:
        names += ["taper"]
    if o.fit_bending:
        names += ["b0", "b1", "b2"]
    stages = [("global", names)]
    if local and model.local is not None:
        stages.append(("local", names + ["local"]))

    cache = _IndexCache(points, closed, o.search)
    # the robust scale's floor: half the starting half-width (see FitOptions.robust_scale)
    a1_floor = (0.5 * model.a1).detach().clone()

    def energies(include_local: bool, index: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        samples = model(u_s)
        scale = o.robust_scale * (model.a0 * torch.maximum(model.a1, a1_floor)).detach()
        if index is None:
            index = cache.search(samples.detach(), None if opt.converged is None else ~opt.converged)
        de = weighted_data_energy(points, samples, w, robust=o.robust, robust_scale=scale, closed=closed,
                                  index=index)
        if include_local and model.local is not None:
            ke = def_scale * model.deformation_energy(w0=w0, w1=w1)
        else:
            ke = torch.zeros_like(de)
        if extra_energy is not None:
            ke = ke + extra_energy(model)
        return de, ke, samples

    for stage, stage_names in stages:
        glob = [n for n in stage_names if n != "local"]
        for p in model.parameters():
            p.requires_grad_(False)
        for n in stage_names:
            getattr(model, n).requires_grad_(True)
        groups = [dict(params=[getattr(model, n) for n in glob], damping=1.0, matrix=True, name="global")]
        if "local" in stage_names:
            groups.append(dict(params=[model.local], damping=1.0, name="local"))
        opt = PhysicsOptimizer(groups, dt=0.5, grow=2.0, dt_max=1.0, rtol=o.rtol, patience=2, project=model.project_)
        include_local = stage == "local"

        sizes = [math.prod(getattr(model, n).shape[1:]) for n in glob]  # per-item coordinates
        # the damping floor's power of the half-length, per flat coordinate of the global group
        floor_power = torch.tensor([_floor_power(n) for n, size in zip(glob, sizes) for _ in range(size)],
                                   dtype=points.dtype, device=points.device)
        # flat indices (per item) of held parameters in the global group
        hold = None
        if fixed:
            cols = []
            for n, size in zip(glob, sizes):
                f = fixed.get(n)
                f = torch.zeros(B, dtype=torch.bool, device=points.device) if f is None else f
                cols.append(f.reshape(B, 1).expand(B, size))
            hold = torch.cat(cols, -1)

        def closure():
            opt.zero_grad(set_to_none=False)
            # the first evaluation of a stage is at the accepted parameters
            de, ke, samples = energies(include_local, cache.current if opt.converged is None else None)
            last["samples"] = samples.detach()
            e = de + ke
            e.sum().backward()
            if fixed:
                with torch.no_grad():
                    for n, f in fixed.items():
                        q = getattr(model, n)
                        if q.grad is not None and n in glob:
                            q.grad[f] = 0.0
            return e.detach()

        last: dict = {}  # the model samples of the latest closure evaluation
        samples_now = None  # the model samples at the accepted parameters
        for it in range(o.max_iter):
            if it % o.refresh == 0:
                with torch.no_grad():
                    if samples_now is None:
                        samples_now = model(u_s)
                    if cache.current is None:
                        cache.current = closest_points(points, samples_now, closed=closed, search=o.search).index
                    corr = closest_points(points, samples_now, closed=closed, index=cache.current)
                    if model.dim == 2:
                        u_corr = _polyline_u(u_s, corr.t)
                    else:
                        u_corr = u_s[corr.index]
                    # the damping is a preconditioner: ~64 correspondences per item
                    # (weights rescaled to the full sum) determine it well enough
                    sub = _subsample(mask, 64)  # (B, n) indices of valid data
                    ws = torch.gather(w, 1, sub.index) * sub.valid.to(w.dtype)
                    ws = ws * (w.sum(-1, keepdim=True) / ws.sum(-1, keepdim=True).clamp_min(1e-12))
                    uc = torch.gather(u_corr, 1, sub.index) if model.dim == 2 else \
                        torch.gather(u_corr, 1, sub.index.unsqueeze(-1).expand(-1, -1, u_corr.shape[-1]))
                    # only the items still moving need a new damping (the others' steps are zero)
                    D_prev = opt.param_groups[0]["damping"]
                    items = None
                    if isinstance(D_prev, Tensor) and opt.converged is not None and bool(opt.converged.any()):
                        items = (~opt.converged).nonzero().squeeze(-1)
                    sel = (lambda t: t) if items is None else (lambda t: t[items])
                    J = _global_jacobian(model, sel(uc), glob, items)  # (b, n, d, P)
                    if closed:
                        # point-to-line Gauss-Newton: only the normal component of a
                        # model point's motion changes its distance to the datum
                        nrm = _polyline_normals(sel(samples_now), sel(torch.gather(corr.index, 1, sub.index)))
                        J = (nrm.unsqueeze(-1) * J).sum(2, keepdim=True)
                    J = J.flatten(1, 2)
                    wj = sel(ws).repeat_interleave(J.shape[1] // ws.shape[1], dim=1).unsqueeze(-1)
                    D = J.transpose(1, 2) @ (wj * J)
                    hl = model.params.half_length().detach()
                    floor = _damping_floor(floor_power, n_data.unsqueeze(-1), hl.unsqueeze(-1))
                    D = D + torch.diag_embed(sel(floor))
                    if hold is not None:
                        # decouple held entries: zero their rows/columns, unit diagonal
                        keep = (~sel(hold)).to(D.dtype)
                        D = D * keep.unsqueeze(-1) * keep.unsqueeze(-2) + torch.diag_embed(sel(hold).to(D.dtype))
                    D = _positive_definite(D)
                    if items is not None:
                        D_full = D_prev.clone()
                        D_full[items] = D
                        D = D_full
                    opt.param_groups[0]["damping"] = D
                    if include_local:
                        d = _local_diag(model, u_corr, w)
                        K = model.fem.stiffness(w0=w0, w1=w1, dtype=d.dtype, device=d.device).diagonal()
                        # per item and dof, like model.local (B, *dofs, d): 2D (B, n, 2, 2), 3D (B, nu, nv, 4, 3)
                        ones = (1,) * (model.local.dim() - 1)
                        d = d + def_scale.reshape(-1, *ones) * K.reshape(1, *model.local.shape[1:-1], 1)
                        d = d + _damping_floor(_floor_power("local"), n_data, hl).reshape(-1, *ones) * 1e-2
                        opt.param_groups[1]["damping"] = d
            was_active = ~opt.converged if opt.converged is not None else torch.ones_like(converged)
            opt.step(closure)
            cache.accept(opt.accepted)
            # the accepted items moved to the trial parameters, whose samples the closure made
            samples_now = torch.where(opt.accepted.reshape(-1, *([1] * (samples_now.dim() - 1))),
                                      last["samples"], samples_now)
            iterations += was_active.long()
            if log:
                with torch.no_grad():
                    de, ke, _ = energies(include_local, cache.current)
                    rms = _rms(points, samples_now, mask, closed, cache.current)
                hist.add(int(iterations.max()), stage, de, ke, rms, opt.dt)
            if bool(opt.converged.all()):
                break
        if opt.converged is not None:  # else max_iter = 0: no step, nothing converged
            converged = opt.converged & ~opt.stalled  # stopped at dt_min is not converged
    for p in model.parameters():
        p.requires_grad_(True)
    with torch.no_grad():
        if samples_now is not None and opt.energy is not None:
            # the last stage's optimizer holds the energies at the accepted parameters (with
            # their correspondences, cache.current), whose samples are samples_now
            energy = opt.energy.clone()
            rms = _rms(points, samples_now, mask, closed, cache.current)
        else:  # no step was taken
            de, ke, _ = energies(local and model.local is not None, cache.current)
            energy = de + ke
            rms = _rms(points, model(u_s), mask, closed, cache.current)
    return FitResult(model, model.params.detach(), rms, iterations, converged, energy, hist)


@torch.no_grad()
def _rms(points: Tensor, samples: Tensor, mask: Tensor, closed: bool, index: Tensor | None = None) -> Tensor:
    corr = closest_points(points, samples, closed=closed, index=index)
    m = mask.to(points.dtype)
    return torch.sqrt((corr.sq_dist * m).sum(-1) / m.sum(-1).clamp_min(1.0))


def fit_part(points: Tensor, *, mask: Tensor | None = None, weights: Tensor | None = None,
             init: PartParams | None = None, local: bool = False, n_nodes: int | tuple[int, int] | None = 16,
             log: bool = False, **options) -> FitResult:
    """Fit one deformable part model per batch item to 2D contour points or 3D points.

    Args:
        points: ``(B, N, 2)`` ordered or unordered contour points (pixels), or
            ``(B, N, 3)`` surface points. Ragged data: pad and pass ``mask``.
        mask: ``(B, N)`` bool, False for padding.
        weights: ``(B, N)`` non-negative force weights (e.g. fuzzy weights).
        init: starting parameters; default :func:`init_from_moments`.
        local: fit FEM local deformations after the global stage (default False).
        n_nodes: FEM nodes (2D: int; 3D: ``(nu, nv)``) used when ``local``.
        log: keep a :class:`FitHistory` in the result (``history.to_csv(path)``).
        **options: fields of :class:`FitOptions` (``max_iter``, ``robust``, ...).

    Returns:
        :class:`FitResult`; a batched call gives what B separate calls give.
    """
    opts = FitOptions(**options)
    mask = _valid_points(points, mask)
    p0 = init if init is not None else init_from_moments(points, mask=mask)
    model = PartModel.from_params(p0, n_nodes=n_nodes if local else None)
    return fit_model(model, points, mask=mask, weights=weights, local=local, options=opts, log=log)
