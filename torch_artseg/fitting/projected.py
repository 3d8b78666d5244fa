"""Fit 3D superquadric parts to 2D image contours through their projected occluding contour.

DESIGN.md §5: a 3D model meets 2D image data through its **occluding contour**, the curve
on the surface where the normal is perpendicular to the viewing ray; projected by the
camera it is the outline of the model's silhouette. Each 2D datum pulls the nearest
point of that projected outline, ``f = w (d - x)``, exactly ``-grad`` of
``1/2 sum w |d - x|^2`` with the correspondences held, and autograd carries it back
through the projection (kornia's pinhole / orthographic projection in
:mod:`torch_artseg.geometry.projection`) and the part model to the 3D parameters. The
parameters move by the first-order dynamics of DESIGN.md §2
(:class:`~torch_artseg.fitting.optimizer.PhysicsOptimizer`), damped by the Gauss-Newton
matrix of the point-to-outline distances.

The projected outline (:func:`projected_contour`) is found by marching squares on the
model's ``(u, v)`` sample grid: ``g = n . ray`` is evaluated at every grid sample, its
zero crossings are located on the grid edges by linear interpolation, and the crossings
of each grid cell are joined into line segments. The outline is thus a set of pixel
segments, differentiable in the parameters and the camera (the choice of crossed edges
is discrete). For a convex model (``b0 = 0``, ``eps <= 2``) every point of the occluding
contour lies on the silhouette's outline; for a bent model, parts of the contour
generator that are hidden behind the model itself are kept (no visibility test), which
matters only where a strongly bent part is seen end-on.

What the image determines
-------------------------
* **Orthographic camera**: depth (translation along the viewing direction) does not
  change the image at all.
* **Perspective camera**: scaling the whole part and its distance from the camera centre
  by the same factor gives exactly the same image, so size and depth trade off.
* **Out-of-image-plane tilt**: the outline of a tube of length ``L`` tilted by ``alpha``
  out of the image plane is nearly that of a tube of length ``L cos alpha`` in the image
  plane, and ``+alpha`` and ``-alpha`` look alike (exactly alike under orthographic
  projection); from a single view the tilt and the length ``a2`` are only weakly
  determined (by perspective foreshortening of the width).
* **Roll about the major axis** of a round straight tube is nearly unobservable.

Two parametrisations fix or regularise these directions:

* **Free pose** (``plane=None``): the centre is parametrised by its pixel position and its
  camera-frame depth; the depth is held at the value given by ``depth`` (or by ``init``)
  unless ``fit_depth=True`` (use that only when the size is known, e.g. ``fit_shape=False``
  with a calibrated ``init``). Rotation is a wxyz quaternion (renormalised after each
  step). The tilt/length and roll directions are left to the data (weak); give a good
  ``init`` where they matter.
* **Motion plane** (``plane=MotionPlane(normal, point)``): the articulated-motion case of
  the seed (parallel hinge axes, motion in the plane normal to them). The model's ``z``
  axis (the axis its bending plane is normal to) is held parallel to the hinge axis
  ``normal``, its centre on the plane; the pose has 3 degrees of freedom (2 in-plane
  translations, the angle about the normal) and everything, depth and tilt included, is
  determined by the image when the camera's extrinsics relative to the plane are known.

Shapes: ``a0`` is held at 1 (as in :func:`~torch_artseg.fitting.fit.fit_part`);
``round_section=True`` (default) ties ``a3 = a1`` (a tube with a round cross-section,
which a tilted view cannot tell from an elliptical one without many views), the
cross-section exponent ``e1`` is held (a square cross-section seen obliquely looks like a
wider round one) and ``a2 >= a1, a3`` keeps ``y`` the major axis.

Symmetry: a superquadric without tapering is unchanged by a half turn about its ``z`` axis
(``x, y -> -x, -y``, with ``b0, (b1, b2) -> -b0, (-b2, -b1)``) and, in free pose, by others;
a fit may return any of the equivalent frames, so make frames consistent over a sequence
(e.g. ``y`` agreeing with the previous frame's) before using them for joints.

When the motion is planar and viewed along the hinge axes (the plane parallel to the image
plane), the 2D :func:`~torch_artseg.fitting.fit.fit_part` on the image is equivalent up to
the image scale and several times faster: it stays the default path there.

Conventions: pixels ``(x, y)`` = (column, row), origin at the centre of the top-left pixel;
angles in radians; quaternions wxyz (Hamilton); world units are those of the camera's
extrinsics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import (
    check_finite,
    check_floating,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)
from ..geometry.projection import Camera, OrthographicCamera, PerspectiveCamera
from ..geometry.rotations import (
    matrix_to_quaternion,
    normalize_quaternion,
)
from ..models.part import (
    GlobalDeformation,
    PartModel,
    PartParams,
    Pose,
    Shape,
    part_points,
    validate_params,
)
from .fit import _subsample, _valid_points, init_from_moments
from .forces import _ROBUST, robust_rho
from .optimizer import PhysicsOptimizer

__all__ = [
    "MotionPlane",
    "ProjectedContour",
    "ProjectedFitOptions",
    "ProjectedFitResult",
    "backproject",
    "fit_part_projected",
    "init_projected",
    "projected_contour",
    "surface_grid",
]


# ----------------------------------------------------------------------------- containers


class MotionPlane(NamedTuple):
    """The plane of an articulated motion with parallel hinge axes.

    Attributes:
        normal: ``(3,)`` or ``(B, 3)`` hinge-axis direction in world coordinates (any length
            > 0; normalised internally). The fitted model's ``z`` axis is held parallel to it.
        point: ``(3,)`` or ``(B, 3)`` a point of the plane (world units); the fitted model's
            centre stays on the plane through it.
    """

    normal: Tensor
    point: Tensor


class ProjectedContour(NamedTuple):
    """The projected occluding contour of B models as line segments (padded).

    Attributes:
        segments: ``(B, S, 2, 2)`` pixel end points ``(x, y)`` of each segment; zeros where padded.
        mask: ``(B, S)`` bool, True for real segments (real ones first, in grid order, not
            ordered along the outline).
        uv: ``(B, S, 2, 2)`` model coordinates (latitude u, longitude v; radians) of the end
            points; ``v`` may leave ``[-pi, pi)`` by one grid step (unwrapped within a cell).
        points: ``(B, S, 2, 3)`` world end points on the surface.
    """

    segments: Tensor
    mask: Tensor
    uv: Tensor
    points: Tensor


@dataclass(frozen=True)
class ProjectedFitOptions:
    """Options of :func:`fit_part_projected` (all keyword arguments there).

    Attributes:
        grid: ``(nu, nv)`` latitude x longitude samples of the surface for the occluding
            contour (default ``(16, 96)``: the outline of an elongated part viewed from the
            side runs along the longitude, and flat-sided profiles (small ``e2``) crowd the
            longitude samples at the corners); the outline's error is second order in the
            grid spacing.
        max_iter: Euler steps (default 120).
        rtol: convergence tolerance on the relative energy decrement (default 1e-4: the
            energy has flat valleys, e.g. curvature against position along the axis, that a
            tighter tolerance creeps along for many steps for sub-0.01 px gains).
        fit_shape: move ``a1, a2, (a3), eps`` (default True); fit_taper: move the tapering
            (default False: tubes); fit_bending: move ``b0, b1, b2`` (default True).
        round_section: tie ``a3 = a1`` (default True).
        fit_eps: which squareness exponents move, ``(e1, e2)`` (default ``(False, True)``):
            ``e1`` shapes the cross-section normal to the major axis (1 = round), ``e2`` the
            profile in the bending plane. A square cross-section seen obliquely looks like a
            wider round one, so ``e1`` and the width trade off; it is held by default.
        fit_depth: free pose only: also move the centre's depth (default False, see the
            module docstring).
        robust: None (default), ``"cauchy"`` or ``"huber"`` penalty of the residuals.
        robust_scale: the robust scale in pixels (default 2.0).
        n_jacobian: data per item used for the Gauss-Newton damping (default 96).
    """

    grid: tuple[int, int] = (16, 96)
    max_iter: int = 120
    rtol: float = 1e-4
    fit_shape: bool = True
    fit_taper: bool = False
    fit_bending: bool = True
    round_section: bool = True
    fit_eps: tuple[bool, bool] = (False, True)
    fit_depth: bool = False
    robust: str | None = None
    robust_scale: float = 2.0
    n_jacobian: int = 96

    def __post_init__(self) -> None:
        g = tuple(self.grid)
        if len(g) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in g):
            raise TypeError(f"grid: expected two ints (nu, nv), got {self.grid!r}")
        if g[0] < 3 or g[1] < 4:
            raise ValueError(f"grid: expected nu >= 3 and nv >= 4, got {self.grid!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"max_iter: expected an int >= 1, got {self.max_iter!r}")
        if not (self.rtol >= 0 and math.isfinite(self.rtol)):
            raise ValueError(f"rtol: expected a finite value >= 0, got {self.rtol!r}")
        if self.robust not in _ROBUST:
            raise ValueError(f"robust: expected one of {_ROBUST}, got {self.robust!r}")
        if not (self.robust_scale > 0 and math.isfinite(self.robust_scale)):
            raise ValueError(f"robust_scale: expected a finite value > 0, got {self.robust_scale!r}")
        if not (isinstance(self.n_jacobian, int) and self.n_jacobian >= 8):
            raise ValueError(f"n_jacobian: expected an int >= 8, got {self.n_jacobian!r}")


class ProjectedFitResult(NamedTuple):
    """Result of :func:`fit_part_projected`.

    Attributes:
        model: the fitted :class:`PartModel` (dim 3, B items, no local deformations).
        params: its detached :class:`PartParams`.
        rms: ``(B,)`` root-mean-square distance of the data to the projected outline, pixels.
        iterations: ``(B,)`` Euler steps taken while the item was active.
        converged: ``(B,)`` bool.
        energy: ``(B,)`` final data energy ``1/2 sum w rho(d^2)``, pixels^2.
    """

    model: PartModel
    params: PartParams
    rms: Tensor
    iterations: Tensor
    converged: Tensor
    energy: Tensor


# ----------------------------------------------------------------------------- cameras


def _check_camera(camera: object, like: Tensor, B: int) -> None:
    if not isinstance(camera, (OrthographicCamera, PerspectiveCamera)):
        raise TypeError(f"camera: expected an OrthographicCamera or PerspectiveCamera, got {type(camera).__name__}")
    tensors = {k: v for k, v in vars(camera).items() if isinstance(v, Tensor)}
    check_same_device_dtype(like, tensors, "contour_points")
    batch = _camera_batch(camera)
    if batch not in ((), (B,)):
        raise ValueError(f"camera: expected no batch dimensions or ({B},), got {batch}")


def _camera_batch(camera: Camera) -> tuple[int, ...]:
    shapes = []
    if isinstance(camera, PerspectiveCamera):
        shapes.append(tuple(camera.K.shape[:-2]))
    else:
        if isinstance(camera.scale, Tensor):
            shapes.append(tuple(camera.scale.shape))
        if isinstance(camera.principal_point, Tensor):
            shapes.append(tuple(camera.principal_point.shape[:-1]))
    if camera.rotation is not None:
        shapes.append(tuple(camera.rotation.shape[:-2]))
    if camera.translation is not None:
        shapes.append(tuple(camera.translation.shape[:-1]))
    out: tuple[int, ...] = ()
    for sh in shapes:  # numpy broadcasting of the batch shapes (torch.broadcast_shapes is slow)
        n = max(len(out), len(sh))
        a, b = (1,) * (n - len(out)) + out, (1,) * (n - len(sh)) + sh
        dims = []
        for x, y in zip(a, b):
            if x != y and 1 not in (x, y):
                raise ValueError(f"camera: batch shapes {shapes} do not broadcast")
            dims.append(max(x, y) if 1 in (x, y) else x)
        out = tuple(dims)
    return out


def _frame(camera: Camera, B: int, like: Tensor) -> tuple[Tensor, Tensor]:
    kw = dict(dtype=like.dtype, device=like.device)
    R = camera.rotation if camera.rotation is not None else torch.eye(3, **kw)
    t = camera.translation if camera.translation is not None else torch.zeros(3, **kw)
    return R.expand(B, 3, 3), t.expand(B, 3)


def _items(camera: Camera, B: int, like: Tensor) -> Camera:
    """The camera with every tensor expanded to a leading batch ``(B,)``."""
    R, t = _frame(camera, B, like)
    if isinstance(camera, PerspectiveCamera):
        return PerspectiveCamera(camera.K.expand(B, 3, 3).contiguous(), R.contiguous(), t.contiguous())
    s = torch.as_tensor(camera.scale, dtype=like.dtype, device=like.device).expand(B).contiguous()
    pp = torch.as_tensor(camera.principal_point, dtype=like.dtype, device=like.device).expand(B, 2).contiguous()
    return OrthographicCamera(R.contiguous(), t.contiguous(), s, pp)


def _repeat(camera: Camera, n: int) -> Camera:
    """An item camera (batch B) repeated ``n`` times along its batch: batch ``n B``."""
    def rep(x: Tensor) -> Tensor:
        return x.repeat(n, *([1] * (x.dim() - 1)))

    if isinstance(camera, PerspectiveCamera):
        return PerspectiveCamera(rep(camera.K), rep(camera.rotation), rep(camera.translation))
    return OrthographicCamera(rep(camera.rotation), rep(camera.translation), rep(camera.scale),
                              rep(camera.principal_point))


def _pixel_scale(camera: Camera, depth: Tensor) -> Tensor:
    """Pixels per world unit at camera-frame ``depth`` ``(B,)`` (item camera)."""
    if isinstance(camera, PerspectiveCamera):
        f = torch.sqrt(camera.K[:, 0, 0] * camera.K[:, 1, 1])
        return f / depth.clamp_min(torch.finfo(depth.dtype).tiny)
    return camera.scale.expand_as(depth)


def backproject(camera: Camera, pixels: Tensor, depth: Tensor) -> Tensor:
    """World points that project to ``pixels`` at camera-frame depth ``depth``.

    Args:
        camera: :class:`OrthographicCamera` or :class:`PerspectiveCamera` with batch dims
            ``(...)`` (or none), one camera per leading index as in ``camera.project``.
        pixels: ``(..., N, 2)`` pixel coordinates ``(x, y)``.
        depth: ``(..., N)`` camera-frame ``z`` (world units; > 0 for a perspective camera).

    Returns:
        ``(..., N, 3)`` world points ``X`` with ``camera.project(X) = pixels`` and
        ``camera.to_camera(X)[..., 2] = depth``. Differentiable in all inputs.
    """
    check_tensor(pixels, "pixels")
    check_floating(pixels, "pixels")
    check_shape(pixels, ("*", "N", 2), "pixels")
    check_tensor(depth, "depth")
    check_same_device_dtype(pixels, {"depth": depth}, "pixels")
    kw = dict(dtype=pixels.dtype, device=pixels.device)
    if isinstance(camera, PerspectiveCamera):
        K = camera.K[..., None, :, :]
        fx, fy, sk, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 1], K[..., 0, 2], K[..., 1, 2]
        yn = (pixels[..., 1] - cy) / fy
        xn = (pixels[..., 0] - cx - sk * yn) / fx
        dep = depth.expand_as(xn)
        xc = torch.stack([xn * dep, yn * dep, dep], -1)
    elif isinstance(camera, OrthographicCamera):
        s = torch.as_tensor(camera.scale, **kw)
        pp = torch.as_tensor(camera.principal_point, **kw)
        xy = (pixels - pp[..., None, :]) / s[..., None, None]
        xc = torch.cat([xy, depth.expand(xy.shape[:-1])[..., None]], -1)
    else:
        raise TypeError(f"camera: expected an OrthographicCamera or PerspectiveCamera, got {type(camera).__name__}")
    if camera.translation is not None:
        xc = xc - camera.translation[..., None, :]
    if camera.rotation is not None:
        xc = xc @ camera.rotation  # row vectors: R^T x
    return xc


def _rays(camera: Camera, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """World ray origins and (unnormalised) directions through ``pixels (B, n, 2)`` (item camera)."""
    one = torch.ones_like(pixels[..., 0])
    far = backproject(camera, pixels, one)
    if isinstance(camera, PerspectiveCamera):
        o = camera.center[:, None, :].expand_as(far)
    else:
        o = backproject(camera, pixels, 0.0 * one)
    return o, far - o


# ----------------------------------------------------------------------------- contour


def surface_grid(grid: tuple[int, int], *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> Tensor:
    """Cell-centred ``(u, v)`` samples of a superquadric surface, ``(nu, nv, 2)``.

    ``u_i = -pi/2 + (i + 1/2) pi / nu`` (latitude), ``v_j = -pi + (j + 1/2) 2 pi / nv``
    (longitude, periodic), radians; the half-step offsets keep the samples off the axis
    parameters where the signed powers are steepest.
    """
    nu, nv = int(grid[0]), int(grid[1])
    if nu < 2 or nv < 3:
        raise ValueError(f"grid: expected nu >= 2 and nv >= 3, got {grid!r}")
    u = -math.pi / 2 + (torch.arange(nu, dtype=dtype, device=device) + 0.5) * (math.pi / nu)
    v = -math.pi + (torch.arange(nv, dtype=dtype, device=device) + 0.5) * (2 * math.pi / nv)
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    return torch.stack([uu, vv], -1)


def _surface(p: PartParams, uv: Tensor, fem=None) -> tuple[Tensor, Tensor]:
    """World points and unit normals ``(B, N, 3)`` of the models at ``uv`` ``(N, 2)`` or ``(B, N, 2)``.

    The tangents ``dx/du``, ``dx/dv`` are central differences of the model-frame points with
    a step ``h = eps^(1/3)`` radians (truncation and rounding balanced: relative error about
    ``eps^(2/3)``, 4e-11 in float64), in one batched evaluation; the normal only locates
    the contour crossings, and it stays a smooth function of the parameters. (Forward-mode
    autograd gives the same to rounding but costs several times more.)
    """
    h = float(torch.finfo(uv.dtype).eps) ** (1.0 / 3.0)
    N = uv.shape[-2]
    du = torch.zeros_like(uv)
    du[..., 0] = h
    dv = torch.zeros_like(uv)
    dv[..., 1] = h
    stacked = torch.cat([uv, uv + du, uv - du, uv + dv, uv - dv], -2)
    s = part_points(p, stacked, fem=fem, frame="model")
    x0, xu1, xu0, xv1, xv0 = s.split(N, dim=-2)
    R = p.rotation_matrix()
    rot = lambda x: (x.unsqueeze(-2) * R.unsqueeze(-3)).sum(-1)
    pts = p.pose.translation.unsqueeze(-2) + rot(x0)
    n = rot(torch.linalg.cross(xv1 - xv0, xu1 - xu0, dim=-1))
    return pts, n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)


def projected_contour(params: PartParams, camera: Camera, *, grid: tuple[int, int] = (16, 96),
                      fem=None) -> ProjectedContour:
    """The silhouette outline of 3D part models under a camera, as pixel line segments.

    Marching squares of ``g = n . ray`` on the surface grid :func:`surface_grid`: every
    grid edge whose ends have opposite signs of ``g`` holds a crossing at
    ``a + s (b - a)``, ``s = g_a / (g_a - g_b)``; the crossings of each grid cell are joined
    (2 per cell, or 4 at a saddle, paired by the sign at the cell centre). Differentiable in
    the parameters (through the points, the normals and ``s``) and the camera.

    Args:
        params: :class:`PartParams` of B 3D models.
        camera: :class:`OrthographicCamera` or :class:`PerspectiveCamera`, unbatched or with
            batch ``(B,)``; same dtype and device as the parameters.
        grid: keyword-only ``(nu, nv)`` surface samples (default ``(16, 96)``).
        fem: the FEM of ``params.local`` if it is not None.

    Returns:
        :class:`ProjectedContour` padded to the largest segment count ``S`` over the batch.
    """
    validate_params(params)
    if params.dim != 3:
        raise ValueError(f"params: expected 3D models, got dim {params.dim}")
    t = params.pose.translation
    B = t.shape[0]
    _check_camera(camera, t, B)
    nu, nv = int(grid[0]), int(grid[1])
    du, dv = math.pi / nu, 2 * math.pi / nv
    roll_v = lambda x: torch.roll(x, -1, 2)
    # 1. topology (which grid edges hold a crossing, how they join) on the whole grid, no autograd
    with torch.no_grad():
        uvg = surface_grid((nu, nv), dtype=t.dtype, device=t.device)
        pts, nrm = _surface(params, uvg.reshape(-1, 2), fem)
        g = (nrm * camera.view_directions(pts)).sum(-1).reshape(B, nu, nv)
        neg = g < 0
        cv = neg != roll_v(neg)  # v-edges (i, j) -> (i, j+1 mod nv)
        cu = neg[:, :-1] != neg[:, 1:]  # u-edges (i, j) -> (i+1, j)
        # cell (i, j): e0 = v-edge (i, j), e1 = u-edge (i, j+1), e2 = v-edge (i+1, j), e3 = u-edge (i, j)
        cm = torch.stack([cv[:, :-1], roll_v(cu), cv[:, 1:], cu], -1)  # (B, nu-1, nv, 4)
        count = cm.sum(-1)
        ci = cm.to(torch.int8)
        first = ci.argmax(-1)
        last = 3 - ci.flip(-1).argmax(-1)
        centre = 0.25 * (g[:, :-1] + roll_v(g[:, :-1]) + g[:, 1:] + roll_v(g[:, 1:]))
        same = (g[:, :-1] < 0) == (centre < 0)  # saddle: the centre joins corners 00 and 11
        four = count == 4
        a0 = torch.where(four, torch.zeros_like(first), first)
        a1 = torch.where(four, torch.where(same, torch.ones_like(first), torch.full_like(first, 3)), last)
        b0_ = torch.where(same, torch.full_like(first, 2), torch.ones_like(first))
        b1_ = torch.where(same, torch.full_like(first, 3), torch.full_like(first, 2))
        idx = torch.stack([torch.stack([a0, a1], -1), torch.stack([b0_, b1_], -1)], -2)  # (B, nu-1, nv, 2, 2)
        valid = torch.stack([count >= 2, four], -1).reshape(B, -1)  # (B, cells * 2 slots)
        idx = idx.reshape(B, -1, 2)
        S = int(valid.sum(-1).max()) if valid.numel() else 0
        order = torch.sort(valid.to(torch.int8), dim=-1, descending=True, stable=True).indices[:, :S]
        mask = torch.gather(valid, 1, order)
        cell = order // 2
        edge = torch.gather(idx, 1, order[..., None].expand(B, S, 2))  # (B, S, 2) edge ids 0..3
        # grid end points of each crossed edge, in cell-local (unwrapped) model coordinates
        ui = -math.pi / 2 + ((cell // nv).to(t.dtype) + 0.5) * du
        vj = -math.pi + ((cell % nv).to(t.dtype) + 0.5) * dv
        ui, vj = ui[..., None].expand(B, S, 2), vj[..., None].expand(B, S, 2)
        # (du, dv) offsets of the edge's two ends, per edge id: e0, e1, e2, e3
        offs = torch.tensor([[[0, 0], [0, 1]], [[0, 1], [1, 1]], [[1, 0], [1, 1]], [[0, 0], [1, 0]]],
                            dtype=t.dtype, device=t.device)[edge]  # (B, S, 2, 2 ends, 2)
        base = torch.stack([ui, vj], -1)[..., None, :]  # (B, S, 2, 1, 2)
        step = torch.tensor([du, dv], dtype=t.dtype, device=t.device)
        ends_uv = base + offs * step  # (B, S, 2 segment ends, 2 edge ends, 2)
        ends_uv = torch.where(mask[..., None, None, None], ends_uv, torch.zeros_like(ends_uv))
    if S == 0:
        z = t.new_zeros((B, 0, 2, 2))
        return ProjectedContour(z, mask, z.clone(), t.new_zeros((B, 0, 2, 3)))
    # 2. the crossings, differentiable, from the models evaluated at the crossed edges' ends only
    pe, ne = _surface(params, ends_uv.reshape(B, 4 * S, 2), fem)
    ge = (ne * camera.view_directions(pe)).sum(-1).reshape(B, S, 2, 2)
    pe = pe.reshape(B, S, 2, 2, 3)
    ga, gb = ge[..., 0], ge[..., 1]
    den = ga - gb
    ok = den != 0
    s = torch.where(ok, ga / torch.where(ok, den, torch.ones_like(den)), torch.full_like(den, 0.5))
    seg_p = pe[..., 0, :] + s[..., None] * (pe[..., 1, :] - pe[..., 0, :])  # (B, S, 2, 3)
    seg_uv = ends_uv[..., 0, :] + s[..., None] * (ends_uv[..., 1, :] - ends_uv[..., 0, :])
    keep = mask[..., None, None]
    seg_p = torch.where(keep, seg_p, torch.zeros_like(seg_p))
    seg_uv = torch.where(keep, seg_uv, torch.zeros_like(seg_uv))
    pix = camera.project(seg_p.reshape(B, 2 * S, 3)).reshape(B, S, 2, 2)
    pix = torch.where(keep, pix, torch.zeros_like(pix))
    return ProjectedContour(pix, mask, seg_uv, seg_p)


class _Nearest(NamedTuple):
    index: Tensor  # (B, N) segment
    s: Tensor  # (B, N) position along it in [0, 1]
    point: Tensor  # (B, N, 2)
    sq_dist: Tensor  # (B, N)


def _nearest_on_segments(data: Tensor, seg: Tensor, mask: Tensor, *, max_elements: int = 1 << 21) -> _Nearest:
    """Nearest point of each datum ``(B, N, 2)`` on the segments ``(B, S, 2, 2)`` (masked)."""
    B, N, _ = data.shape
    S = seg.shape[1]
    with torch.no_grad():
        # |p - a - t ab|^2 expanded into batched products (p . a, p . ab): no (B, n, S, 2) temporaries
        a = seg[:, :, 0].detach()
        ab = seg[:, :, 1].detach() - a
        len2 = (ab * ab).sum(-1).clamp_min(torch.finfo(data.dtype).tiny)[:, None]  # (B, 1, S)
        a2 = (a * a).sum(-1)[:, None]
        a_ab = (a * ab).sum(-1)[:, None]
        at, abt = a.transpose(1, 2), ab.transpose(1, 2)
        step = max(1, max_elements // max(1, B * S))
        idx = torch.empty(B, N, dtype=torch.long, device=data.device)
        big = torch.finfo(data.dtype).max
        for i in range(0, N, step):
            p = data[:, i:i + step]
            p2 = (p * p).sum(-1)[..., None]
            w_ab = torch.bmm(p, abt) - a_ab  # (p - a) . ab
            w2 = p2 - 2.0 * torch.bmm(p, at) + a2  # |p - a|^2
            t = (w_ab / len2).clamp_(0.0, 1.0)
            d2 = w2 - t * (2.0 * w_ab - t * len2)
            d2 = d2.masked_fill_(~mask[:, None], big)
            idx[:, i:i + step] = d2.argmin(-1)
    e = torch.gather(seg, 1, idx[..., None, None].expand(B, N, 2, 2))
    a, b = e[:, :, 0], e[:, :, 1]
    ab = b - a
    s = (((data - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(torch.finfo(data.dtype).tiny)).clamp(0.0, 1.0)
    x = a + s[..., None] * ab
    return _Nearest(idx, s, x, (data - x).square().sum(-1))


# ----------------------------------------------------------------------------- parametrisation


_LEN, _PIX, _ONE, _INV = "length", "pixel", "one", "inverse"


class _Layout:
    """Columns of the flat per-item parameter vector ``theta (B, P)``."""

    def __init__(self, plane: bool) -> None:
        pose = [("s", 2, _LEN), ("phi", 1, _ONE)] if plane else \
            [("pix", 2, _PIX), ("depth", 1, _LEN), ("quat", 4, _ONE)]
        self.entries = pose + [("a1", 1, _LEN), ("a2", 1, _LEN), ("a3", 1, _LEN), ("eps", 2, _ONE),
                               ("taper", 1, _ONE), ("b0", 1, _INV), ("b1", 1, _LEN), ("b2", 1, _LEN)]
        self.plane = plane
        self.slices: dict[str, slice] = {}
        k = 0
        for name, n, _ in self.entries:
            self.slices[name] = slice(k, k + n)
            k += n
        self.P = k

    def col(self, theta: Tensor, name: str) -> Tensor:
        sl = self.slices[name]
        v = theta[..., sl]
        return v[..., 0] if sl.stop - sl.start == 1 else v

    def units(self) -> list[str]:
        return [u for _, n, u in self.entries for _ in range(n)]


class _Context(NamedTuple):
    camera: Camera  # item camera, batch M
    plane_q: Tensor | None  # (M, 4) quaternion of the plane frame [e1 e2 n]
    plane_p: Tensor | None  # (M, 3) plane origin
    plane_R: Tensor | None  # (M, 3, 3) columns e1, e2, n
    round_section: bool


def _quat_mul(a: Tensor, b: Tensor) -> Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def _build(theta: Tensor, lay: _Layout, ctx: _Context) -> PartParams:
    """:class:`PartParams` of the flat parameters ``theta (M, P)``."""
    c = lay.col
    if lay.plane:
        s = c(theta, "s")
        R = ctx.plane_R
        centre = ctx.plane_p + s[:, :1] * R[:, :, 0] + s[:, 1:] * R[:, :, 1]
        half = 0.5 * c(theta, "phi")
        qz = torch.stack([torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)], -1)
        quat = _quat_mul(ctx.plane_q, qz)
    else:
        centre = backproject(ctx.camera, c(theta, "pix")[:, None], c(theta, "depth")[:, None])[:, 0]
        quat = c(theta, "quat")
    a1 = c(theta, "a1")
    a3 = a1 if ctx.round_section else c(theta, "a3")
    one = torch.ones_like(a1)
    return PartParams(Pose(centre, quat), Shape(one, a1, c(theta, "a2"), a3, c(theta, "eps")),
                      GlobalDeformation(c(theta, "taper"), c(theta, "b0"), c(theta, "b1"), c(theta, "b2")), None)


def _plane_frame(plane: MotionPlane, B: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    if not isinstance(plane, MotionPlane):
        raise TypeError(f"plane: expected a MotionPlane, got {type(plane).__name__}")
    n, p = plane.normal, plane.point
    for name, v in (("plane.normal", n), ("plane.point", p)):
        check_tensor(v, name)
        check_floating(v, name)
        check_shape(v, ("*", 3), name)
        check_finite(v, name)
        if v.dim() == 2 and v.shape[0] != B or v.dim() > 2:
            raise ValueError(f"{name}: expected shape (3,) or ({B}, 3), got {tuple(v.shape)}")
    check_same_device_dtype(like, {"plane.normal": n, "plane.point": p}, "contour_points")
    n = n.expand(B, 3)
    nn_ = n.norm(dim=-1, keepdim=True)
    if bool((nn_ <= 0).any()):
        raise ValueError("plane.normal: expected non-zero vectors, got a zero normal")
    n = n / nn_
    # e1: the world axis least aligned with n, made orthogonal to it
    eye = torch.eye(3, dtype=like.dtype, device=like.device)
    helper = eye[n.abs().argmin(-1)]
    e1 = torch.linalg.cross(n, helper, dim=-1)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(n, e1, dim=-1)
    R = torch.stack([e1, e2, n], -1)
    return R, matrix_to_quaternion(R), p.expand(B, 3)


def _theta_from_params(p: PartParams, lay: _Layout, ctx: _Context) -> Tensor:
    """Flat parameters reproducing ``p`` (on the plane: its pose projected onto the constraints)."""
    B = p.pose.translation.shape[0]
    cols: dict[str, Tensor] = {}
    Rm = p.rotation_matrix()
    b0 = p.deformation.b0
    if lay.plane:
        Rp = ctx.plane_R
        d = p.pose.translation - ctx.plane_p
        cols["s"] = torch.stack([(d * Rp[:, :, 0]).sum(-1), (d * Rp[:, :, 1]).sum(-1)], -1)
        y = Rm[:, :, 1]
        cols["phi"] = torch.atan2(-(y * Rp[:, :, 0]).sum(-1), (y * Rp[:, :, 1]).sum(-1))
        # the bending direction is model +x: keep it when the given frame's z opposes n
        flip = (Rm[:, :, 2] * Rp[:, :, 2]).sum(-1) < 0
        b0 = torch.where(flip, -b0, b0)
    else:
        pix = ctx.camera.project(p.pose.translation[:, None])[:, 0]
        cols["pix"] = pix
        cols["depth"] = ctx.camera.to_camera(p.pose.translation[:, None])[:, 0, 2]
        cols["quat"] = normalize_quaternion(p.pose.rotation)
    a0 = p.shape.a0
    cols.update(a1=a0 * p.shape.a1, a2=a0 * p.shape.a2, a3=a0 * p.shape.a3, eps=p.shape.eps,
                taper=p.deformation.taper, b0=b0 / a0, b1=a0 * p.deformation.b1, b2=a0 * p.deformation.b2)
    parts = []
    for name, n, _ in lay.entries:
        v = cols[name]
        parts.append(v.reshape(B, n))
    return torch.cat(parts, -1)


def _project_theta(theta: Tensor, lay: _Layout, ctx: _Context, depth_min: Tensor | None,
                   size_min: Tensor) -> None:
    """Keep ``theta`` feasible, in place: ``a2 >= max(a1, a3, 0.02 L0)``, ``a1, a3 >= 1e-3 L0`` (``L0 =
    size_min``, the initial half-length, so that finite-difference steps stay feasible), eps
    in [0.1, 2], |taper| < 0.9, bending zone inside the part, unit quaternions, positive depth."""
    c = lambda n: theta[:, lay.slices[n]]
    a2 = c("a2")
    a2.copy_(torch.maximum(a2, 0.02 * size_min[:, None]))
    for n in ("a1", "a3"):
        v = c(n)
        v.copy_(torch.maximum(v, 1e-3 * size_min[:, None]))
    if ctx.round_section:
        c("a3").copy_(c("a1"))
    # y is the major axis: a2 >= a1, a3 (else a part seen only by its two sides can turn by
    # 90 degrees, its flat sides matching the data with the axes swapped)
    a2.copy_(torch.maximum(a2, torch.maximum(c("a1"), c("a3"))))
    c("eps").clamp_(0.1, 2.0)
    c("taper").clamp_(-0.9, 0.9)
    L = a2[:, 0]
    inner = L - torch.minimum(2.0 * c("a1")[:, 0], 0.5 * L)
    b1, b2 = c("b1")[:, 0], c("b2")[:, 0]
    b1.copy_(torch.maximum(torch.minimum(b1, inner), -inner))
    b2.copy_(torch.maximum(torch.minimum(b2, inner), b1))
    if not lay.plane:
        q = c("quat")
        q.copy_(normalize_quaternion(q))
        if depth_min is not None:
            d = c("depth")
            d.copy_(torch.maximum(d, depth_min[:, None]))


# ----------------------------------------------------------------------------- initialisation


def init_projected(contour_points: Tensor, camera: Camera, *, mask: Tensor | None = None,
                   depth: float | Tensor | None = None, plane: MotionPlane | None = None) -> PartParams:
    """Initial 3D parameters from the 2D moments of image contour points.

    The 2D moments (:func:`~torch_artseg.fitting.fit.init_from_moments`: centroid, principal
    axis, extents, a parabola's curvature) are back-projected: with ``plane``, the centroid's
    ray and the two ends of the major axis are intersected with the motion plane (the model's
    ``z`` axis is the plane normal); otherwise they are placed at camera-frame ``depth``
    parallel to the image plane (model ``z`` towards the camera). Widths use the pixel size
    at the centre's depth; ``a3 = a1``; ``eps = (1.0, 0.5)``; curvature converted to world units
    with the bending direction matched to the image.

    Args:
        contour_points: ``(B, N, 2)`` pixel coordinates.
        camera: orthographic or perspective, unbatched or batch ``(B,)``.
        mask: ``(B, N)`` bool, False for padding.
        depth: camera-frame depth of the centre, a float or ``(B,)`` tensor; required for a
            perspective camera without ``plane`` (default for orthographic: 0).
        plane: :class:`MotionPlane`; takes precedence over ``depth``.

    Returns:
        :class:`PartParams` (dim 3, ``local=None``).
    """
    mask = _valid_points(contour_points, mask)
    if contour_points.shape[-1] != 2:
        raise ValueError(f"contour_points: expected (B, N, 2) pixels, got {tuple(contour_points.shape)}")
    B = contour_points.shape[0]
    like = contour_points
    _check_camera(camera, like, B)
    cam = _items(camera, B, like)
    p2 = init_from_moments(contour_points, mask=mask)
    c2 = p2.pose.translation
    ang = p2.pose.rotation
    ex2 = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    ey2 = torch.stack([-torch.sin(ang), torch.cos(ang)], -1)
    a1px, a2px, b0px = p2.shape.a1, p2.shape.a2, p2.deformation.b0
    ends = torch.stack([c2 + a2px[:, None] * ey2, c2 - a2px[:, None] * ey2, c2], 1)  # (B, 3, 2)
    if plane is not None:
        Rp, _, p0 = _plane_frame(plane, B, like)
        o, d = _rays(cam, ends)
        n = Rp[:, :, 2]
        den = (d * n[:, None]).sum(-1)
        if bool((den.abs() < 1e-9 * d.norm(dim=-1)).any()):
            raise ValueError("plane: the viewing rays are parallel to the motion plane")
        lam = ((p0[:, None] - o) * n[:, None]).sum(-1) / den
        if isinstance(camera, PerspectiveCamera) and bool((lam[:, 2] <= 0).any()):
            raise ValueError("plane: the data's viewing rays meet the motion plane behind the camera")
        X = o + lam[..., None] * d
        z_axis = n
    else:
        if depth is None:
            if isinstance(camera, PerspectiveCamera):
                raise ValueError("depth: a perspective camera needs the centre's depth (or init, or plane)")
            depth = 0.0
        dep = torch.as_tensor(depth, dtype=like.dtype, device=like.device).expand(B)
        check_finite(dep, "depth")
        if isinstance(camera, PerspectiveCamera) and bool((dep <= 0).any()):
            raise ValueError(f"depth: expected values > 0 for a perspective camera, got {dep.tolist()}")
        X = backproject(cam, ends, dep[:, None].expand(B, 3))
        z_axis = -cam.rotation[:, 2, :]  # towards the camera
    centre = X[:, 2]
    yv = X[:, 0] - X[:, 1]
    a2 = 0.5 * yv.norm(dim=-1)
    y = yv / yv.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(like.dtype).tiny)
    z = z_axis - (z_axis * y).sum(-1, keepdim=True) * y
    z = z / z.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(like.dtype).tiny)
    x = torch.linalg.cross(y, z, dim=-1)
    R = torch.stack([x, y, z], -1)
    zc = cam.to_camera(centre[:, None])[:, 0, 2]
    ppu = _pixel_scale(cam, zc)  # pixels per world unit
    a1 = a1px / ppu
    # the 2D bend is towards the 2D model's +x: match the sign to the image of the 3D +x axis
    h = 0.1 * a2
    xi = cam.project(torch.stack([centre, centre + h[:, None] * x], 1))
    sign = torch.where(((xi[:, 1] - xi[:, 0]) * ex2).sum(-1) >= 0, 1.0, -1.0).to(like.dtype)
    b0 = (sign * b0px * ppu).clamp(-1.0 / a2, 1.0 / a2)
    one = torch.ones_like(a1)
    eps = torch.stack([one, 0.5 * one], -1)
    bz = 0.35 * a2
    return PartParams(Pose(centre, matrix_to_quaternion(R)), Shape(one, a1, a2, a1.clone(), eps),
                      GlobalDeformation(torch.zeros_like(a1), b0, -bz, bz), None)


# ----------------------------------------------------------------------------- fitting


def _jacobian(theta: Tensor, lay: _Layout, ctx_rep: _Context, uv: Tensor, normal2: Tensor,
              steps: Tensor) -> Tensor:
    """``(B, n, P)`` derivative of the outline-normal component of the projected model points
    at fixed model coordinates ``uv (B, n, 2)``, by central differences in one batched call
    (a preconditioner only: it sets the damping)."""
    B, P = theta.shape
    eye = torch.eye(P, dtype=theta.dtype, device=theta.device)
    delta = eye[:, None, :] * steps[None, :, :]  # (P, B, P)
    # b1 is only ever moved down and b2 up (a one-sided shift of the central pair), so that
    # b1 <= b2 holds in every evaluation
    shift = torch.zeros(P, dtype=theta.dtype, device=theta.device)
    shift[lay.slices["b1"]] = -1.0
    shift[lay.slices["b2"]] = 1.0
    off = delta * shift[:, None, None]
    stacked = torch.cat([theta[None] + delta + off, theta[None] - delta + off], 0).reshape(2 * P * B, P)
    p = _build(stacked, lay, ctx_rep)
    uv_rep = uv.repeat(2 * P, 1, 1)
    x = part_points(p, uv_rep)
    pix = ctx_rep.camera.project(x).reshape(2, P, B, uv.shape[1], 2)
    dx = (pix[0] - pix[1]) / (2.0 * steps.t()[:, :, None, None])  # (P, B, n, 2)
    return (dx * normal2[None]).sum(-1).permute(1, 2, 0)


def fit_part_projected(contour_points: Tensor, camera: Camera, *, mask: Tensor | None = None,
                       weights: Tensor | None = None, init: PartParams | None = None,
                       depth: float | Tensor | None = None, plane: MotionPlane | None = None,
                       **options) -> ProjectedFitResult:
    """Fit one 3D superquadric part per batch item to 2D image contour points.

    The model's projected occluding contour (:func:`projected_contour`) is pulled onto the
    data: each datum pulls its nearest outline point; the energy
    ``1/2 sum_i w_i rho(|d_i - x_i|^2)`` (pixels^2) is minimised over the 3D parameters by the
    first-order dynamics of DESIGN.md §2 with a Gauss-Newton damping, the gradient reaching
    the 3D parameters through the camera projection by autograd. See the module docstring
    for what the image determines and how the rest is fixed.

    Args:
        contour_points: ``(B, N, 2)`` image points ``(x, y)`` in pixels (ordered or not; an
            open piece of an outline is fine). Ragged data: pad and pass ``mask``.
        camera: :class:`OrthographicCamera` or :class:`PerspectiveCamera` (pinhole ``K`` and
            optional extrinsics), unbatched or batch ``(B,)``; same dtype/device as the points.
        mask: ``(B, N)`` bool, False for padding.
        weights: ``(B, N)`` non-negative force weights (e.g. fuzzy weights).
        init: starting :class:`PartParams` (dim 3); default :func:`init_projected`. With
            ``plane`` its pose is projected onto the plane constraint.
        depth: free pose: camera-frame depth of the centre for the initialisation (float or
            ``(B,)``); ignored when ``init`` is given (its depth is used) or with ``plane``.
        plane: :class:`MotionPlane`: constrain the model's z axis to the hinge axis and its
            centre to the plane (3-dof pose, fully observable with a known camera).
        **options: fields of :class:`ProjectedFitOptions`.

    Returns:
        :class:`ProjectedFitResult`; a batched call gives what B separate calls give.

    Raises:
        TypeError / ValueError: bad shapes, dtypes, cameras or options; a model whose
            outline is empty (e.g. behind the camera).
    """
    o = ProjectedFitOptions(**options)
    check_tensor(contour_points, "contour_points")
    mask = _valid_points(contour_points, mask)
    if contour_points.shape[-1] != 2:
        raise ValueError(f"contour_points: expected (B, N, 2) pixels, got {tuple(contour_points.shape)}")
    data = contour_points.detach().masked_fill(~mask[..., None], 0.0)
    B = data.shape[0]
    dt_, dev = data.dtype, data.device
    _check_camera(camera, data, B)
    w = mask.to(dt_)
    if weights is not None:
        check_floating(weights, "weights")
        check_shape(weights, (B, data.shape[1]), "weights")
        check_finite(weights, "weights")
        if bool((weights < 0).any()):
            raise ValueError(f"weights: expected values >= 0, got minimum {float(weights.min()):.6g}")
        w = w * weights.detach().to(dt_)
    n_data = w.sum(-1).clamp_min(torch.finfo(dt_).tiny)

    cam = _items(camera, B, data)
    lay = _Layout(plane is not None)
    if plane is not None:
        Rp, qp, p0 = _plane_frame(plane, B, data)
        ctx = _Context(cam, qp, p0, Rp, o.round_section)
    else:
        ctx = _Context(cam, None, None, None, o.round_section)
    if init is None:
        init = init_projected(data, camera, mask=mask, depth=depth, plane=plane)
    else:
        validate_params(init)
        if init.dim != 3 or init.pose.translation.shape[0] != B:
            raise ValueError(f"init: expected 3D parameters of batch {B}, got dim {init.dim}, "
                             f"batch {init.pose.translation.shape[0]}")
        check_same_device_dtype(data, {"init": init.pose.translation}, "contour_points")
    with torch.no_grad():
        theta0 = _theta_from_params(init.detach(), lay, ctx)
    depth_min = None
    if plane is None and isinstance(camera, PerspectiveCamera):
        depth_min = 1e-3 * theta0[:, lay.slices["depth"]][:, 0]
        if bool((depth_min <= 0).any()):
            raise ValueError("init: expected the part in front of the camera (positive depth)")

    # which columns move
    free = {n: True for n, _, _ in lay.entries}
    if not lay.plane:
        free["depth"] = o.fit_depth
    for n in ("a1", "a2", "a3", "eps"):
        free[n] = o.fit_shape
    if o.round_section:
        free["a3"] = False
    free["taper"] = o.fit_taper
    for n in ("b0", "b1", "b2"):
        free[n] = o.fit_bending
    hold_list = [not free[n] for n, k, _ in lay.entries for _ in range(k)]
    e_col = lay.slices["eps"].start
    for i, f in enumerate(o.fit_eps):
        hold_list[e_col + i] = hold_list[e_col + i] or not bool(f)
    hold_cols = torch.tensor(hold_list, device=dev)
    hold = hold_cols[None].expand(B, lay.P)

    theta = theta0.clone().requires_grad_(True)
    ctx_fd = ctx._replace(camera=_repeat(cam, 2 * lay.P),
                          plane_q=None if ctx.plane_q is None else ctx.plane_q.repeat(2 * lay.P, 1),
                          plane_p=None if ctx.plane_p is None else ctx.plane_p.repeat(2 * lay.P, 1),
                          plane_R=None if ctx.plane_R is None else ctx.plane_R.repeat(2 * lay.P, 1, 1))

    size_min = theta0[:, lay.slices["a2"]][:, 0].clone()

    def project() -> None:
        with torch.no_grad():
            _project_theta(theta, lay, ctx, depth_min, size_min)

    project()
    grid = tuple(o.grid)

    def energy(th: Tensor) -> tuple[Tensor, _Nearest, ProjectedContour, Tensor]:
        """Per-item energies (inf for an item whose outline is empty), correspondences, outline."""
        pc = projected_contour(_build(th, lay, ctx), cam, grid=grid)
        empty = pc.mask.sum(-1) == 0
        if pc.segments.shape[1] == 0:  # every outline empty: a dummy segment keeps shapes valid
            pc = pc._replace(segments=pc.segments.new_zeros((B, 1, 2, 2)) + 0.0 * th.sum(),
                             mask=torch.ones(B, 1, dtype=torch.bool, device=dev),
                             uv=pc.uv.new_zeros((B, 1, 2, 2)), points=pc.points.new_zeros((B, 1, 2, 3)))
        near = _nearest_on_segments(data, pc.segments, pc.mask | empty[:, None])
        rho = robust_rho(near.sq_dist, kind=o.robust, scale=o.robust_scale)
        e = 0.5 * (w * rho).sum(-1)
        return torch.where(empty, torch.full_like(e, float("inf")), e), near, pc, empty

    # column scales: typical change of each column, from the data's size
    with torch.no_grad():
        p_init = _build(theta.detach(), lay, ctx)
        L = p_init.shape.a2  # half-length, world units
        Lpx = torch.sqrt((data - (data * w[..., None]).sum(1, keepdim=True) / n_data[:, None, None]).square()
                         .sum(-1).mul(w).sum(-1) / n_data).clamp_min(1.0)  # pixels
        scale_of = {_LEN: L, _PIX: Lpx, _ONE: torch.ones_like(L), _INV: 1.0 / L}
        col_scale = torch.stack([scale_of[u] for u in lay.units()], -1)  # (B, P)
        rel = 1e-5 if dt_ == torch.float64 else 1e-3
        fd_steps = rel * col_scale
        floor = 1e-4 * n_data[:, None] * (Lpx[:, None] / col_scale) ** 2

    opt = PhysicsOptimizer([dict(params=[theta], damping=1.0, matrix=True)], dt=0.5, grow=2.0, dt_max=1.0,
                           rtol=o.rtol, patience=2, project=project)
    keep = (~hold).to(dt_)

    # the last two evaluated states (the optimizer's current one and its trial step): the
    # correspondences for the damping are reused when the state did not change since
    cache: list[tuple[Tensor, _Nearest, ProjectedContour]] = []

    def remember(th: Tensor, near: _Nearest, pc: ProjectedContour) -> None:
        cache.append((th.detach().clone(), _Nearest(*(t.detach() for t in near)),
                      ProjectedContour(*(t.detach() for t in pc))))
        del cache[:-2]

    def closure() -> Tensor:
        opt.zero_grad(set_to_none=False)
        e, near, pc, _ = energy(theta)
        e.masked_fill(~torch.isfinite(e), 0.0).sum().backward()
        with torch.no_grad():
            theta.grad.masked_fill_(hold, 0.0)
        remember(theta, near, pc)
        return e.detach()

    with torch.no_grad():
        if bool(energy(theta.detach())[3].any()):
            raise ValueError("init: a model's projected outline is empty (is the part in front of the camera?)")
    sub = _subsample(mask, o.n_jacobian)
    iterations = torch.zeros(B, dtype=torch.long, device=dev)
    for _ in range(o.max_iter):
        with torch.no_grad():
            hit = [c for c in cache if torch.equal(c[0], theta)]
            if hit:
                _, near, pc = hit[-1]
            else:
                _, near, pc, _ = energy(theta.detach())
            idx = torch.gather(near.index, 1, sub.index)
            s = torch.gather(near.s, 1, sub.index)
            seg_uv = torch.gather(pc.uv, 1, idx[..., None, None].expand(*idx.shape, 2, 2))
            uv = seg_uv[:, :, 0] + s[..., None] * (seg_uv[:, :, 1] - seg_uv[:, :, 0])
            seg = torch.gather(pc.segments, 1, idx[..., None, None].expand(*idx.shape, 2, 2))
            tan = seg[:, :, 1] - seg[:, :, 0]
            nrm = torch.stack([-tan[..., 1], tan[..., 0]], -1)
            nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(dt_).tiny)
            J = _jacobian(theta.detach(), lay, ctx_fd, uv, nrm, fd_steps)  # (B, n, P)
            ws = torch.gather(w, 1, sub.index) * sub.valid.to(dt_)
            ws = ws * (w.sum(-1, keepdim=True) / ws.sum(-1, keepdim=True).clamp_min(torch.finfo(dt_).tiny))
            D = J.transpose(1, 2) @ (ws[..., None] * J) + torch.diag_embed(floor)
            D = D * keep[:, :, None] * keep[:, None, :] + torch.diag_embed(hold.to(dt_))
            opt.param_groups[0]["damping"] = D
        was_active = ~opt.converged if opt.converged is not None else torch.ones(B, dtype=torch.bool, device=dev)
        opt.step(closure)
        iterations += was_active.long()
        if bool(opt.converged.all()):
            break
    with torch.no_grad():
        e, near, _, _ = energy(theta.detach())
        rms = torch.sqrt((near.sq_dist * mask.to(dt_)).sum(-1) / mask.sum(-1).clamp_min(1).to(dt_))
        params = _build(theta.detach(), lay, ctx)
        params = params._replace(pose=params.pose._replace(rotation=normalize_quaternion(params.pose.rotation)))
    model = PartModel.from_params(params)
    return ProjectedFitResult(model, model.params.detach(), rms, iterations, opt.converged.clone(), e)
