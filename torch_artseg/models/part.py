"""The deformable part model ``x = c + R (T(e(u; a); b) + d(u))`` (seed §2, DESIGN.md §1).

Functional core (:func:`part_points`) plus the :class:`PartModel` ``nn.Module``
that holds the parameters. Parameters are grouped in typed containers:

- :class:`Pose`: ``translation (B, d)``; ``rotation`` an angle ``(B,)`` in
  radians (2D) or a unit quaternion ``(B, 4)`` wxyz (3D).
- :class:`Shape`: superellipse / superquadric ``a0`` (scale), ``a1`` (semi-axis
  along x, minor), ``a2`` (semi-axis along y, the major axis that bends),
  ``a3`` (z, 3D only), ``eps`` squareness ``(B,)`` (2D) or ``(B, 2)`` (3D).
- :class:`GlobalDeformation`: ``taper (B,)`` and the piecewise bending
  ``b0`` (curvature), ``b1 <= b2`` (bending zone along y, model units).
- ``local``: FEM nodal dofs, ``(B, n_nodes, 2, 2)`` in 2D (see
  :class:`~torch_artseg.models.fem.ContourFEM`) or ``(B, nu, nv, 4, 3)`` in 3D.

Model coordinates: 2D ``u (..., N)`` in ``[-pi, pi)``; 3D ``uv (..., N, 2)``
with latitude ``u in [-pi/2, pi/2]`` and longitude ``v in [-pi, pi)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.autograd.forward_ad as fwAD
from torch import Tensor, nn

from .._checks import (check_finite, check_floating, check_positive, check_same_device_dtype, check_shape,
                       check_tensor)
from .._ops import rotate, sqnorm
from ..geometry.deformations import _piecewise_bend, _taper, bending_zone, check_bending_params, piecewise_bend, taper
from ..geometry.primitives import _superellipse, signed_power, superellipse, superquadric
from ..geometry.rotations import angle_to_matrix, normalize_quaternion, quaternion_to_matrix
from .fem import ContourFEM, GridFEM

__all__ = [
    "Pose",
    "Shape",
    "GlobalDeformation",
    "PartParams",
    "SampledModel",
    "part_points",
    "part_primitive",
    "validate_params",
    "PartModel",
    "contour_u",
    "contour_u_even",
    "cat_params",
]


class Pose(NamedTuple):
    """Rigid pose: ``translation (B, d)``; ``rotation (B,)`` radians (2D) or ``(B, 4)`` wxyz (3D)."""

    translation: Tensor
    rotation: Tensor


class Shape(NamedTuple):
    """Primitive: ``a0, a1, a2 (B,)``; ``a3 (B,)`` or None in 2D; ``eps (B,)`` (2D) / ``(B, 2)`` (3D)."""

    a0: Tensor
    a1: Tensor
    a2: Tensor
    a3: Tensor | None
    eps: Tensor


class GlobalDeformation(NamedTuple):
    """Tapering ``taper (B,)`` and piecewise bending ``b0, b1, b2 (B,)``."""

    taper: Tensor
    b0: Tensor
    b1: Tensor
    b2: Tensor


class PartParams(NamedTuple):
    """All parameters of a batch of part models."""

    pose: Pose
    shape: Shape
    deformation: GlobalDeformation
    local: Tensor | None

    @property
    def dim(self) -> int:
        return self.pose.translation.shape[-1]

    def rotation_matrix(self) -> Tensor:
        """``(B, d, d)`` rotation matrices of the model frames."""
        if self.dim == 2:
            return angle_to_matrix(self.pose.rotation)
        return quaternion_to_matrix(self.pose.rotation)

    def half_length(self) -> Tensor:
        """``(B,)`` half-length along the major axis, ``a0 a2``."""
        return self.shape.a0 * self.shape.a2

    def half_width(self) -> Tensor:
        """``(B,)`` half-width across the major axis (along x), ``a0 a1``."""
        return self.shape.a0 * self.shape.a1

    def bending_angle(self) -> Tensor:
        """``(B,)`` total bending angle ``b0 (b2 - b1)``, radians."""
        d = self.deformation
        return d.b0 * (d.b2 - d.b1)

    def detach(self) -> "PartParams":
        """A copy detached from autograd."""
        return _map(self, lambda t: t.detach().clone())

    def select(self, index) -> "PartParams":
        """Index the batch dimension (int, slice, bool mask or long tensor)."""
        return _map(self, lambda t: t[index])


def cat_params(ps: list[PartParams]) -> PartParams:
    """Concatenate :class:`PartParams` along the batch (all with or all without ``local``)."""
    if not ps:
        raise ValueError("cat_params: expected at least one PartParams, got none")

    def cat(ts):
        return None if ts[0] is None else torch.cat(ts, 0)

    return PartParams(
        Pose(*(cat([getattr(p.pose, n) for p in ps]) for n in Pose._fields)),
        Shape(*(cat([getattr(p.shape, n) for p in ps]) for n in Shape._fields)),
        GlobalDeformation(*(cat([getattr(p.deformation, n) for p in ps]) for n in GlobalDeformation._fields)),
        cat([p.local for p in ps]),
    )


def _map(p: PartParams, fn) -> PartParams:
    def m(t):
        return None if t is None else fn(t)

    return PartParams(
        Pose(m(p.pose.translation), m(p.pose.rotation)),
        Shape(m(p.shape.a0), m(p.shape.a1), m(p.shape.a2), m(p.shape.a3), m(p.shape.eps)),
        GlobalDeformation(*(m(t) for t in p.deformation)),
        m(p.local),
    )


class SampledModel(NamedTuple):
    """Points sampled on a batch of models.

    points: ``(B, N, d)`` world points; normals: ``(B, N, d)`` outward unit
    normals; u: ``(N,)`` (2D) or ``(N, 2)`` (3D) model coordinates; zone:
    ``(B, N)`` int64 (0 fixed, 1 bending, 2 relocation); model_y: ``(B, N)``
    undeformed major-axis coordinate.
    """

    points: Tensor
    normals: Tensor
    u: Tensor
    zone: Tensor
    model_y: Tensor


def validate_params(p: PartParams) -> None:
    """Raise clear errors for inconsistent shapes, non-finite or out-of-range values.

    Raises:
        TypeError: ``p`` is not a :class:`PartParams`, an entry is not a
            tensor, not floating point, or differs in dtype/device from
            ``translation``.
        ValueError: wrong shapes (see the module docstring), non-finite
            values, sizes ``a0..a3`` or ``eps`` not > 0, ``b1 > b2``, a zero
            quaternion, or a missing ``a3`` in 3D.
    """
    if not isinstance(p, PartParams):
        raise TypeError(f"params: expected a PartParams, got {type(p).__name__}")
    t = p.pose.translation
    check_floating(t, "translation")
    check_shape(t, ("B", (2, 3)), "translation")
    B, d = t.shape
    if d == 3 and p.shape.a3 is None:
        raise ValueError("a3: expected a (B,) tensor for a 3D model, got None")
    named = {"rotation": p.pose.rotation, "a0": p.shape.a0, "a1": p.shape.a1, "a2": p.shape.a2,
             "eps": p.shape.eps}
    if d == 3:
        named["a3"] = p.shape.a3
    named.update(zip(GlobalDeformation._fields, p.deformation))
    if p.local is not None:
        named["local"] = p.local
    for name, v in named.items():
        check_floating(v, name)
    check_same_device_dtype(t, named, "translation")
    if d == 2:
        check_shape(p.pose.rotation, (B,), "rotation (2D angle)")
        check_shape(p.shape.eps, (B,), "eps")
    else:
        check_shape(p.pose.rotation, (B, 4), "rotation (3D quaternion wxyz)")
        check_shape(p.shape.eps, (B, 2), "eps")
    for name in ("a0", "a1", "a2", "a3") if d == 3 else ("a0", "a1", "a2"):
        v = named[name]
        check_shape(v, (B,), name)
        check_finite(v, name)
        check_positive(v, name)
    check_finite(p.shape.eps, "eps")
    check_positive(p.shape.eps, "eps")
    for name, v in zip(GlobalDeformation._fields, p.deformation):
        check_shape(v, (B,), name)
    check_bending_params(p.deformation.b0, p.deformation.b1, p.deformation.b2)
    for name, v in (("translation", t), ("rotation", p.pose.rotation), ("taper", p.deformation.taper)):
        check_finite(v, name)
    if d == 3 and bool((p.pose.rotation.norm(dim=-1) == 0).any()):
        raise ValueError("rotation: expected non-zero quaternions (wxyz), got a zero quaternion")
    if p.local is not None:
        if d == 2:
            check_shape(p.local, (B, "n_nodes", 2, 2), "local (2D FEM dofs)")
        else:
            check_shape(p.local, (B, "nu", "nv", 4, 3), "local (3D FEM dofs)")
        check_finite(p.local, "local")


def part_primitive(p: PartParams, u: Tensor) -> Tensor:
    """Undeformed primitive points ``e(u)`` in the model frame, ``(B, N, d)``."""
    return _primitive(p, u, checked=True)


def _primitive(p: PartParams, u: Tensor, *, checked: bool) -> Tensor:
    s = p.shape
    B = s.a0.shape[0]
    if p.dim == 2:
        uu = u.expand(B, *u.shape[-1:]) if u.dim() == 1 else u
        return (superellipse if checked else _superellipse)(uu, s.a0, s.a1, s.a2, s.eps)
    uv = u.expand(B, *u.shape[-2:]) if u.dim() == 2 else u
    return superquadric(uv[..., 0], uv[..., 1], s.a0, s.a1, s.a2, s.a3, s.eps[..., 0], s.eps[..., 1])


def _local(p: PartParams, u: Tensor, fem) -> Tensor | None:
    if p.local is None or fem is None:
        return None
    B = p.local.shape[0]
    if p.dim == 2:
        uu = u.expand(B, *u.shape[-1:]) if u.dim() == 1 else u
        return fem.displacement(p.local, uu)
    uv = u.expand(B, *u.shape[-2:]) if u.dim() == 2 else u
    return fem.displacement(p.local, uv[..., 0], uv[..., 1])


def part_points(p: PartParams, u: Tensor, *, fem: ContourFEM | GridFEM | None = None,
                frame: str = "world") -> Tensor:
    """Model points ``x = c + R (T(e(u)) + d(u))``.

    Args:
        p: parameters of B models.
        u: 2D: ``(N,)`` shared or ``(B, N)`` per-model contour parameters
            (radians); 3D: ``(N, 2)`` or ``(B, N, 2)`` (u, v).
        fem: the finite-element discretisation of ``p.local`` (needed when
            ``p.local`` is not None).
        frame: ``"world"`` (default) or ``"model"`` (skip ``c + R``).

    Returns:
        ``(B, N, d)`` points.
    """
    if frame not in ("world", "model"):
        raise ValueError(f"frame: expected 'world' or 'model', got {frame!r}")
    return _part_points(p, u, fem, frame, checked=True)


def _part_points(p: PartParams, u: Tensor, fem: ContourFEM | GridFEM | None, frame: str, *,
                 checked: bool) -> Tensor:
    """:func:`part_points`; ``checked=False`` skips the geometry functions' input checks
    (for parameters kept valid by their owner, e.g. a :class:`PartModel` in a fit)."""
    e = _primitive(p, u, checked=checked)
    g = p.deformation
    if checked:
        s = taper(e, g.taper, p.half_length())
        s = piecewise_bend(s, g.b0, g.b1, g.b2)
    else:
        s = _taper(e, g.taper, p.half_length())
        s = _piecewise_bend(s, g.b0, g.b1, g.b2)
    d = _local(p, u, fem)
    if d is not None:
        s = s + d
    if frame == "model":
        return s
    R = p.rotation_matrix()
    # x = c + R s, unrolled over the coordinates (faster than a tiny batched matmul)
    return p.pose.translation.unsqueeze(-2) + rotate(R, s)


def _grid_uv(n: int | tuple[int, int], dtype, device) -> Tensor:
    nu, nv = (n, 2 * n) if isinstance(n, int) else n
    k = 1e-3
    u = torch.linspace(-math.pi / 2 + k, math.pi / 2 - k, nu, dtype=dtype, device=device)
    v = torch.arange(nv, dtype=dtype, device=device) * (2 * math.pi / nv) - math.pi
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    return torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)


def contour_u(n: int, *, dtype=torch.float64, device=None) -> Tensor:
    """``(n,)`` equally spaced contour parameters in ``[-pi, pi)``."""
    return torch.arange(n, dtype=dtype, device=device) * (2 * math.pi / n) - math.pi


@torch.no_grad()
def contour_u_even(shape: Shape, n: int, *, oversample: int = 8) -> Tensor:
    """``(B, n)`` contour parameters spaced evenly in arc length along each superellipse.

    Equal steps in ``u`` crowd a squarish superellipse's samples into its corners
    and leave its sides almost empty (the first sample off the middle of a side
    lies at ``y = a2 (2 pi / n)^eps``: 37 px for ``a2 = 120``, ``eps = 0.43``,
    ``n = 96``), so a bent side would be drawn with long chords. The primitive is
    traced here through its smooth radial form ``v -> (cos v, sin v) / ||.||_{2/eps}``,
    the same curve, with ``u = atan2(S(v)^(1/eps), C(v)^(1/eps))``; ``oversample * n``
    radial samples give the arc length, inverted by linear interpolation. The
    parameters start at ``u = -pi`` and increase; they are constants (no autograd),
    like :func:`contour_u`: the data forces use the nearest points, not the samples'
    positions along the curve.

    Args:
        shape: :class:`Shape` of B 2D parts (``a0, a1, a2, eps`` each ``(B,)``).
        n: number of parameters per part (>= 4).
        oversample: radial samples per output parameter for the arc length (default 8).

    Returns:
        ``(B, n)`` parameters in ``[-pi, pi)``, radians.
    """
    if n < 4:
        raise ValueError(f"n: expected >= 4, got {n}")
    a0, a1, a2, eps = (t.detach() for t in (shape.a0, shape.a1, shape.a2, shape.eps))
    dtype, device = a1.dtype, a1.device
    M = oversample * n
    v = torch.arange(M, dtype=dtype, device=device) * (2 * math.pi / M) - math.pi  # (M,)
    inv = (1.0 / eps).unsqueeze(-1)  # (B, 1)
    u_dense = torch.atan2(signed_power(torch.sin(v), inv), signed_power(torch.cos(v), inv))  # (B, M)
    pts = superellipse(u_dense, a0, a1, a2, eps)  # (B, M, 2)
    seg = sqnorm(torch.roll(pts, -1, 1) - pts).sqrt()  # (B, M)
    cum = torch.cat([torch.zeros_like(seg[:, :1]), torch.cumsum(seg, -1)], -1)  # (B, M + 1)
    total = cum[:, -1:]
    target = torch.arange(n, dtype=dtype, device=device) * (1.0 / n) * total  # (B, n)
    k = torch.searchsorted(cum.contiguous(), target.contiguous(), right=True).clamp(1, M) - 1
    c0, c1 = torch.gather(cum, 1, k), torch.gather(cum, 1, k + 1)
    f = ((target - c0) / (c1 - c0).clamp_min(torch.finfo(dtype).tiny)).clamp(0.0, 1.0)
    v_even = v[k] + f * (2 * math.pi / M)
    u = torch.atan2(signed_power(torch.sin(v_even), inv), signed_power(torch.cos(v_even), inv))
    # the start (v = -pi, the middle of the -x side) is u = -pi exactly; atan2's (-pi, pi]
    # would return it as +pi
    u[:, 0] = -math.pi
    return u


def _central_difference(fn, u: Tensor, direction: Tensor, dim: int) -> Tensor:
    """Direction of ``d fn(u) / d u`` along ``direction`` by central differences.

    Step ``eps^(1/3)`` rad (balances truncation and rounding); in 3D the latitude
    step stays below half the distance to the pole. Only the direction is meant.
    """
    h = float(torch.finfo(u.dtype).eps) ** (1.0 / 3.0)
    if dim == 3:
        hu = (0.5 * (math.pi / 2 - u[..., :1].abs())).clamp(min=1e-3 * h, max=h)
        step = direction * torch.cat([hu, torch.full_like(hu, h)], -1)
    else:
        step = direction * h
    return fn(u + step) - fn(u - step)


class PartModel(nn.Module):
    """A batch of B deformable part models (2D superellipse or 3D superquadric).

    Args:
        batch: number of models B.
        dim: 2 (planar contours) or 3 (surfaces).
        n_nodes: FEM nodes, ``int`` along the contour in 2D or ``(nu, nv)`` in
            3D; ``0`` / ``None`` disables local deformations.
        dtype, device: of the parameters.
        max_squareness: upper bound on ``eps`` kept by :meth:`project_` (default 2.0, the
            diamond). ``eps <= 1`` keeps the ends of the major axis rounded (ellipse) or
            square, never pointed: a pointed superellipse fitted to a part spanning
            links of unequal width describes the width profile, not the part's ends.

    Attributes:
        zone_margin: None (default) or ``(B, 2)``: per item, the least distance of the
            bending zone from the part's ``-y`` and ``+y`` ends, kept by :meth:`project_`
            on top of its own ``min(2 w, L/2)`` (e.g. where an end is a joint, whose
            neighbour's outline a bend there would fit); a part whose margins leave no
            room for its zone stays straight. Set with :meth:`set_zone_margin`.

    Defaults: unit ellipse (``a0 = 1, a1 = 0.5, a2 = 1, eps = 1``), no
    tapering, straight (``b0 = 0``), bending zone ``[-a2/3, a2/3]``, zero local
    displacements. Use :meth:`from_params` to build from a :class:`PartParams`.
    """

    def __init__(self, batch: int = 1, *, dim: int = 2, n_nodes: int | tuple[int, int] | None = 16,
                 dtype: torch.dtype = torch.float32, device=None, max_squareness: float = 2.0) -> None:
        super().__init__()
        if not 0.1 < max_squareness <= 2.0:
            raise ValueError(f"max_squareness: expected a value in (0.1, 2], got {max_squareness!r}")
        self.max_squareness = float(max_squareness)
        self.zone_margin: Tensor | None = None
        if dim not in (2, 3):
            raise ValueError(f"dim: expected 2 or 3, got {dim}")
        if batch < 1:
            raise ValueError(f"batch: expected >= 1, got {batch}")
        self.dim = dim
        kw = dict(dtype=dtype, device=device)
        B = batch
        self.translation = nn.Parameter(torch.zeros(B, dim, **kw))
        if dim == 2:
            self.rotation = nn.Parameter(torch.zeros(B, **kw))
            self.eps = nn.Parameter(torch.ones(B, **kw))
        else:
            self.rotation = nn.Parameter(torch.tensor([1.0, 0, 0, 0], **kw).repeat(B, 1))
            self.eps = nn.Parameter(torch.ones(B, 2, **kw))
        self.a0 = nn.Parameter(torch.ones(B, **kw))
        self.a1 = nn.Parameter(torch.full((B,), 0.5, **kw))
        self.a2 = nn.Parameter(torch.ones(B, **kw))
        self.a3 = nn.Parameter(torch.full((B,), 0.5, **kw)) if dim == 3 else None
        self.taper = nn.Parameter(torch.zeros(B, **kw))
        self.b0 = nn.Parameter(torch.zeros(B, **kw))
        self.b1 = nn.Parameter(torch.full((B,), -1.0 / 3.0, **kw))
        self.b2 = nn.Parameter(torch.full((B,), 1.0 / 3.0, **kw))
        if n_nodes:
            if dim == 2:
                self.fem = ContourFEM(int(n_nodes))
                self.local = nn.Parameter(torch.zeros(B, int(n_nodes), 2, 2, **kw))
            else:
                nu, nv = n_nodes if not isinstance(n_nodes, int) else (n_nodes, 2 * n_nodes)
                self.fem = GridFEM(nu, nv)
                self.local = nn.Parameter(torch.zeros(B, nu, nv, 4, 3, **kw))
        else:
            self.fem = None
            self.local = None

    # -- typed views -------------------------------------------------------
    @property
    def params(self) -> PartParams:
        """The live parameters (autograd-connected) as a :class:`PartParams`."""
        return PartParams(
            Pose(self.translation, self.rotation),
            Shape(self.a0, self.a1, self.a2, self.a3, self.eps),
            GlobalDeformation(self.taper, self.b0, self.b1, self.b2),
            self.local,
        )

    @property
    def batch_size(self) -> int:
        return self.translation.shape[0]

    @torch.no_grad()
    def set_params(self, p: PartParams) -> "PartModel":
        """Copy values from ``p`` (same batch size and dim) into the parameters."""
        validate_params(p)
        own = self.params
        pairs = [(own.pose.translation, p.pose.translation), (own.pose.rotation, p.pose.rotation)]
        # pair the shape fields by name: a 2D model has no a3 (an a3 given in p is ignored)
        pairs += [(dst, src) for dst, src in zip(own.shape, p.shape) if dst is not None]
        pairs += list(zip(own.deformation, p.deformation))
        if own.local is not None and p.local is not None:
            pairs.append((own.local, p.local))
        elif own.local is not None:
            own.local.zero_()
        for dst, src in pairs:
            if dst.shape != src.shape:
                raise ValueError(f"set_params: expected shape {tuple(dst.shape)}, got {tuple(src.shape)}")
            dst.copy_(src)
        return self

    def set_zone_margin(self, margin: Tensor | None) -> "PartModel":
        """Set :attr:`zone_margin`: ``(B, 2)`` least distances (>= 0, model units) of the
        bending zone from the ``-y`` and ``+y`` ends, in the parameters' dtype and device;
        None removes it. Takes effect at the next :meth:`project_`."""
        if margin is not None:
            check_tensor(margin, "zone_margin")
            check_shape(margin, (self.batch_size, 2), "zone_margin")
            check_same_device_dtype(self.a2, {"zone_margin": margin}, "the parameters")
            check_finite(margin, "zone_margin")
            if bool((margin < 0).any()):
                raise ValueError(f"zone_margin: expected values >= 0, got minimum {float(margin.min()):.6g}")
        self.zone_margin = margin
        return self

    @classmethod
    def from_params(cls, p: PartParams, *, n_nodes: int | tuple[int, int] | None = None,
                    max_squareness: float = 2.0) -> "PartModel":
        """Build a model holding copies of ``p``; ``n_nodes`` defaults to that of ``p.local``;
        ``max_squareness`` as in the constructor."""
        validate_params(p)
        d = p.dim
        if n_nodes is None and p.local is not None:
            n_nodes = p.local.shape[1] if d == 2 else tuple(p.local.shape[1:3])
        t = p.pose.translation
        m = cls(t.shape[0], dim=d, n_nodes=n_nodes, dtype=t.dtype, device=t.device, max_squareness=max_squareness)
        return m.set_params(p)

    # -- evaluation ----------------------------------------------------------
    def forward(self, u: Tensor) -> Tensor:
        """World points ``(B, N, d)`` at model coordinates ``u`` (see :func:`part_points`).

        The parameters are not checked again here: the module keeps them valid
        (:meth:`set_params` validates, :meth:`project_` keeps them in range)."""
        check_floating(u, "u")
        return _part_points(self.params, u, self.fem, "world", checked=False)

    def sample(self, n: int | tuple[int, int] = 128, *, with_normals: bool = True,
               even: bool = False) -> SampledModel:
        """Sample every model at shared model coordinates.

        Args:
            n: 2D: number of contour points (equally spaced in u); 3D: ``nu``
                (``nv = 2 nu``) or ``(nu, nv)``.
            with_normals: also compute the outward unit normals (default True).
            even: 2D only: per-model parameters spaced evenly in arc length
                (:func:`contour_u_even`; ``u`` is then ``(B, n)``) instead of in u
                (default False).

        Returns:
            :class:`SampledModel` with points ``(B, N, d)``, outward unit
            normals (from the exact tangents ``dx/du`` (2D) or ``dx/dv x dx/du``
            (3D), forward-mode autograd; differentiable in the parameters),
            ``u``, zones and the undeformed major-axis coordinate.

        Note:
            For ``eps != 1`` the primitive's speed is 0 or infinite at the axis
            parameters (multiples of pi/2, which ``contour_u(n)`` hits when
            ``4 | n``); with local deformations the normal there is
            ill-conditioned (dominated by ``d_u`` for ``eps > 1``).
        """
        p = self.params
        dtype, device = self.translation.dtype, self.translation.device
        if self.dim == 2:
            u = contour_u_even(p.shape, int(n)) if even else contour_u(int(n), dtype=dtype, device=device)
        else:
            u = _grid_uv(n, dtype, device)
        pts = self(u)
        model_y = part_primitive(p, u)[..., 1]
        zone = bending_zone(model_y, p.deformation.b1, p.deformation.b2)
        normals = self._normals(u, n) if with_normals else torch.zeros_like(pts)
        return SampledModel(pts, normals, u, zone, model_y)

    def _normals(self, u: Tensor, n) -> Tensor:
        # Tangents dx/du (and dx/dv in 3D) of the model-frame points by
        # forward-mode autograd (torch.func.jvp: exact derivatives of the evaluated
        # model, composable with torch.func transforms and with reverse-mode
        # autograd in the parameters), rotated into the world frame. Inside a
        # torch.autograd.forward_ad level, which cannot nest, central differences
        # are used instead.
        p = self.params
        R = p.rotation_matrix()

        def model_points(uu: Tensor) -> Tensor:
            return part_points(p, uu, fem=self.fem, frame="model")

        def tangent(direction: Tensor) -> Tensor:
            if getattr(fwAD, "_current_level", -1) >= 0:  # inside a forward-AD level: no nested jvp
                t = _central_difference(model_points, u, direction, self.dim)
            else:
                t = torch.func.jvp(model_points, (u,), (direction,))[1]
            return rotate(R, t)

        if self.dim == 2:
            t = tangent(torch.ones_like(u))
            nrm = torch.stack([t[..., 1], -t[..., 0]], -1)
        else:
            one, zero = torch.ones_like(u[..., 0]), torch.zeros_like(u[..., 0])
            tu = tangent(torch.stack([one, zero], -1))
            tv = tangent(torch.stack([zero, one], -1))
            nrm = torch.linalg.cross(tv, tu)
        return nrm / sqnorm(nrm).sqrt().unsqueeze(-1).clamp_min(torch.finfo(nrm.dtype).tiny)

    def zone(self, u: Tensor) -> Tensor:
        """Zone ``(B, N)`` (0 fixed, 1 bending, 2 relocation) of the model points at ``u``."""
        p = self.params
        y = part_primitive(p, u)[..., 1]
        return bending_zone(y, p.deformation.b1, p.deformation.b2)

    def deformation_energy(self, *, w0: float = 1e-2, w1: float = 1.0) -> Tensor:
        """``(B,)`` thin-plate-under-tension energy ``1/2 q_d^T K q_d`` of the local dofs."""
        if self.local is None:
            return torch.zeros_like(self.a0)
        return self.fem.energy(self.local, w0=w0, w1=w1)

    @torch.no_grad()
    def project_(self) -> None:
        """Project parameters back into their valid ranges (in place).

        Sizes stay positive, the squareness in ``[0.1, max_squareness]``, quaternions
        unit, ``|taper| < 0.9``,
        and the bending zone ``b1 <= b2`` stays in the part's interior: at least
        ``min(2 w, L/2)`` from either end (``L = a0 a2`` the half-length, ``w =
        a0 a1`` the half-width), so that a bend is never absorbed by the rounded
        ends, and at least ``w`` long (a zone of zero length could not bend); with a
        :attr:`zone_margin`, also that far from each end; where the margins leave less
        than the zone's length, the part does not bend (``b0 = 0``; its zone is centred
        in what they leave, within the interior). Called by the fitter after each step.
        """
        for a in (self.a0, self.a1, self.a2, self.a3):
            if a is not None:
                a.clamp_(min=1e-6)
        self.eps.clamp_(0.1, self.max_squareness)
        self.taper.clamp_(-0.9, 0.9)
        L = self.a0 * self.a2
        inner = L - torch.minimum(2.0 * self.a0 * self.a1, 0.5 * L)
        # a zone of zero length cannot bend (the angle b0 (b2 - b1) and its gradient in b0
        # vanish): keep it at least a half-width long (or the whole interior, if shorter)
        m = torch.minimum(self.a0 * self.a1, inner)
        lo, hi = -inner, inner
        if self.zone_margin is not None:
            lo = torch.maximum(lo, self.zone_margin[:, 0] - L)
            hi = torch.minimum(hi, L - self.zone_margin[:, 1])
            # margins that leave less than the zone's length: centre it in what they leave
            centre = torch.maximum(torch.minimum(0.5 * (lo + hi), inner - 0.5 * m), -inner + 0.5 * m)
            tight = (hi - lo) < m
            lo = torch.where(tight, centre - 0.5 * m, lo)
            hi = torch.where(tight, centre + 0.5 * m, hi)
            self.b0.masked_fill_(tight, 0.0)  # no room left for a bend: the part is straight
        self.b1.copy_(torch.maximum(torch.minimum(self.b1, hi), lo))
        self.b2.copy_(torch.maximum(torch.minimum(self.b2, hi), self.b1))
        mid = 0.5 * (self.b1 + self.b2)
        mid = torch.maximum(torch.minimum(mid, hi - 0.5 * m), lo + 0.5 * m)
        short = (self.b2 - self.b1) < m
        self.b1.copy_(torch.where(short, mid - 0.5 * m, self.b1))
        self.b2.copy_(torch.where(short, mid + 0.5 * m, self.b2))
        if self.dim == 3:
            self.rotation.copy_(normalize_quaternion(self.rotation))
