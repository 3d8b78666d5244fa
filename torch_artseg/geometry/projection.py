"""Cameras and occluding contours (DESIGN.md §5).

Conventions (OpenCV's, shared with kornia):

- **World -> camera.** ``X_cam = R X_world + t`` with ``R`` a ``(..., 3, 3)`` rotation and ``t``
  a ``(..., 3)`` translation. The camera looks along its ``+z`` axis; ``+x`` is to the right of
  the image and ``+y`` down. The camera centre in the world is ``C = -R^T t``.
- **Pixels** ``(x, y) = (column, row)``, origin at the centre of the top-left pixel: the
  centre of a ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)``.
- **Batches.** Camera tensors may carry leading batch dims ``(...)`` that broadcast against
  the points' leading dims (points are ``(..., N, 3)``, one camera per leading index).
- Everything is differentiable in the points and the camera tensors (autograd), so 2D image
  forces reach 3D model parameters through the projection's Jacobian.

A smooth surface meets its image through its **occluding contour**: the points whose normal
is perpendicular to the viewing ray, ``n . (X - C) = 0`` (perspective) or ``n . d = 0``
(orthographic, ``d`` the constant viewing direction). See :func:`occluding_contour`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import NamedTuple, Sequence, Union

import torch
from kornia.geometry.camera import project_points_orthographic
from kornia.geometry.camera.perspective import project_points as _kornia_project_points
from torch import Tensor

from torch_artseg._checks import (
    broadcast_shapes,
    check_finite,
    check_floating,
    check_positive,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)

__all__ = [
    "Extrinsics",
    "OrthographicCamera",
    "PerspectiveCamera",
    "Camera",
    "OccludingContour",
    "look_at",
    "occluding_contour_mask",
    "occluding_contour",
    "load_intrinsics",
]


# ----------------------------------------------------------------------------- helpers


def _rotation_tol(dtype: torch.dtype) -> float:
    return 10.0 * float(torch.finfo(dtype).eps) ** 0.5


def _check_rotation(R: Tensor, name: str) -> None:
    check_tensor(R, name)
    check_floating(R, name)
    check_shape(R, ("*", 3, 3), name)
    check_finite(R, name)
    if R.numel() == 0:
        return
    with torch.no_grad():
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        err = float((R.transpose(-1, -2) @ R - eye).abs().amax())
        tol = _rotation_tol(R.dtype)
        if err > tol:
            raise ValueError(
                f"{name}: expected rotation matrices (R^T R = I within {tol:.2g}), "
                f"got max |R^T R - I| = {err:.3g}"
            )
        if bool((torch.linalg.det(R) <= 0).any()):
            raise ValueError(f"{name}: expected rotations with det = +1, got a reflection")


def _check_points(points: Tensor, name: str = "points") -> None:
    check_tensor(points, name)
    check_floating(points, name)
    check_shape(points, ("*", "N", 3), name)


def _as_like(value: Union[float, Sequence[float], Tensor], like: Tensor, name: str) -> Tensor:
    """A Python number/sequence in ``like``'s dtype and device; a tensor is checked to match."""
    if isinstance(value, Tensor):
        check_same_device_dtype(like, {name: value}, "points")
        return value
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _to_camera(points: Tensor, R: Tensor | None, t: Tensor | None) -> Tensor:
    x = points
    if R is not None:
        check_same_device_dtype(points, {"rotation": R}, "points")
        x = x @ R.transpose(-1, -2)
    if t is not None:
        check_same_device_dtype(points, {"translation": t}, "points")
        x = x + t[..., None, :]
    return x


def _normalize(v: Tensor) -> Tensor:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v / n.clamp_min(torch.finfo(v.dtype).tiny)


# ----------------------------------------------------------------------------- extrinsics


class Extrinsics(NamedTuple):
    """World -> camera transform ``X_cam = rotation @ X + translation``.

    Attributes:
        rotation: ``(..., 3, 3)`` rotation matrix, rows = camera x (right), y (down), z (forward)
            axes in world coordinates.
        translation: ``(..., 3)`` translation, world units.
    """

    rotation: Tensor
    translation: Tensor


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> Extrinsics:
    """World -> camera extrinsics of a camera at ``eye`` looking at ``target``.

    The camera's ``+z`` points from ``eye`` to ``target``; its ``+y`` (image down) is the
    component of ``-up`` perpendicular to the viewing direction, so the world's ``up`` appears
    towards the top of the image; ``+x = y cross z`` (image right). ``target`` then lies on the
    optical axis and projects to the principal point.

    Args:
        eye: ``(..., 3)`` camera centre in world units.
        target: ``(..., 3)`` point to look at; must differ from ``eye``.
        up: ``(..., 3)`` world up direction; must not be parallel to ``target - eye``.
            The three broadcast against each other.

    Returns:
        :class:`Extrinsics` ``(rotation (..., 3, 3), translation (..., 3))`` with
        ``translation = -rotation @ eye``.
    """
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        check_tensor(v, name)
        check_floating(v, name)
        check_shape(v, ("*", 3), name)
        check_finite(v, name)
    check_same_device_dtype(eye, {"target": target, "up": up}, "eye")
    shape = broadcast_shapes(eye.shape, target.shape, up.shape)
    eye, target, up = eye.expand(shape), target.expand(shape), up.expand(shape)
    fwd = target - eye
    fwd_len = torch.linalg.vector_norm(fwd, dim=-1)
    scale = torch.maximum(torch.linalg.vector_norm(eye, dim=-1), torch.linalg.vector_norm(target, dim=-1))
    eps = float(torch.finfo(eye.dtype).eps)
    if bool((fwd_len <= 100 * eps * scale.clamp_min(1.0)).any()):
        raise ValueError("look_at: expected target != eye, got coincident points")
    z = fwd / fwd_len[..., None]
    x = torch.linalg.cross(z, up, dim=-1)
    up_len = torch.linalg.vector_norm(up, dim=-1)
    x_len = torch.linalg.vector_norm(x, dim=-1)
    if bool((x_len <= 1e3 * eps * up_len.clamp_min(torch.finfo(eye.dtype).tiny)).any()) or bool(
        (up_len == 0).any()
    ):
        raise ValueError("look_at: expected up not parallel to target - eye (and non-zero), got parallel")
    x = x / x_len[..., None]
    y = torch.linalg.cross(z, x, dim=-1)
    R = torch.stack([x, y, z], dim=-2)
    t = -(R @ eye[..., None])[..., 0]
    return Extrinsics(R, t)


# ----------------------------------------------------------------------------- cameras


@dataclass(eq=False)
class OrthographicCamera:
    """Scaled orthographic camera: ``pixel = scale * (X_cam.x, X_cam.y) + principal_point``.

    Depth is dropped, so points moved along the viewing direction project to the same pixel.

    Attributes:
        rotation: ``(..., 3, 3)`` world -> camera rotation, or ``None`` for the identity
            (camera looking along world ``+z``, image x = world x, image y = world y).
        translation: ``(..., 3)`` world -> camera translation in world units, or ``None`` for
            zeros. Its z component only shifts the depth returned by :meth:`to_camera`.
        scale: pixels per world unit, a float or a ``(...)`` tensor, > 0. Default 1.
        principal_point: ``(cx, cy)`` pixel where the camera's optical axis lands, a pair of
            floats or a ``(..., 2)`` tensor. Default ``(0, 0)``.

    Python-number defaults take the dtype and device of the points at each call.
    """

    rotation: Tensor | None = None
    translation: Tensor | None = None
    scale: Union[float, Tensor] = 1.0
    principal_point: Union[Sequence[float], Tensor] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.rotation is not None:
            _check_rotation(self.rotation, "rotation")
        if self.translation is not None:
            check_tensor(self.translation, "translation")
            check_floating(self.translation, "translation")
            check_shape(self.translation, ("*", 3), "translation")
            check_finite(self.translation, "translation")
        if isinstance(self.scale, Tensor):
            check_floating(self.scale, "scale")
            check_finite(self.scale, "scale")
            check_positive(self.scale, "scale")
        else:
            s = float(self.scale)
            if not (math.isfinite(s) and s > 0):
                raise ValueError(f"scale: expected a finite value > 0, got {self.scale}")
        if isinstance(self.principal_point, Tensor):
            check_floating(self.principal_point, "principal_point")
            check_shape(self.principal_point, ("*", 2), "principal_point")
            check_finite(self.principal_point, "principal_point")
        else:
            pp = tuple(self.principal_point)
            if len(pp) != 2 or not all(math.isfinite(float(v)) for v in pp):
                raise ValueError(
                    f"principal_point: expected two finite numbers (cx, cy), got {self.principal_point!r}"
                )
        tensors = {
            k: v
            for k, v in (
                ("rotation", self.rotation),
                ("translation", self.translation),
                ("scale", self.scale),
                ("principal_point", self.principal_point),
            )
            if isinstance(v, Tensor)
        }
        if tensors:
            first = next(iter(tensors))
            check_same_device_dtype(tensors[first], tensors, first)

    def to_camera(self, points: Tensor) -> Tensor:
        """World points ``(..., N, 3)`` -> camera-frame points ``(..., N, 3)``, world units."""
        _check_points(points)
        return _to_camera(points, self.rotation, self.translation)

    def project(self, points: Tensor) -> Tensor:
        """World points ``(..., N, 3)`` -> pixel coordinates ``(..., N, 2)`` (x = column, y = row)."""
        xy = project_points_orthographic(self.to_camera(points))
        s = _as_like(self.scale, points, "scale")
        pp = _as_like(self.principal_point, points, "principal_point")
        return xy * s[..., None, None] + pp[..., None, :]

    def view_directions(self, points: Tensor) -> Tensor:
        """Unit viewing direction (camera ``+z`` in world coordinates) per point, ``(..., N, 3)``.

        Constant over the points: an orthographic camera's rays are parallel.
        """
        _check_points(points)
        if self.rotation is None:
            d = torch.zeros(3, dtype=points.dtype, device=points.device)
            d[2] = 1.0
        else:
            check_same_device_dtype(points, {"rotation": self.rotation}, "points")
            d = self.rotation[..., 2, :]
        shape = broadcast_shapes(d[..., None, :].shape, points.shape)
        return d[..., None, :].expand(shape)


@dataclass(eq=False)
class PerspectiveCamera:
    """Pinhole camera: ``pixel = (fx x/z + s y/z + cx, fy y/z + cy)`` for ``X_cam = (x, y, z)``.

    Attributes:
        K: ``(..., 3, 3)`` intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels
            (fx, fy > 0; skew ``s`` usually 0). Pixel convention: OpenCV's (see module docstring).
        rotation: ``(..., 3, 3)`` world -> camera rotation, or ``None`` for the identity.
        translation: ``(..., 3)`` world -> camera translation in world units, or ``None``.

    Points must lie in front of the camera (camera-frame z > 0); points with
    ``|z| <= 1e-8`` follow kornia's placeholder (no division) and are not flagged.
    The divide and intrinsics use :func:`kornia.geometry.camera.perspective.project_points`;
    the skew term, which kornia ignores, is added here.
    """

    K: Tensor
    rotation: Tensor | None = None
    translation: Tensor | None = None

    def __post_init__(self) -> None:
        check_tensor(self.K, "K")
        check_floating(self.K, "K")
        check_shape(self.K, ("*", 3, 3), "K")
        check_finite(self.K, "K")
        with torch.no_grad():
            last = self.K[..., 2, :]
            want = torch.tensor([0.0, 0.0, 1.0], dtype=self.K.dtype, device=self.K.device)
            tol = float(torch.finfo(self.K.dtype).eps) ** 0.5
            if self.K.numel() and float((last - want).abs().amax()) > tol:
                raise ValueError(f"K: expected last row [0, 0, 1], got {last.reshape(-1, 3)[0].tolist()}")
            if self.K.numel() and float(self.K[..., 1, 0].abs().amax()) > 0:
                raise ValueError("K: expected K[1, 0] = 0 (upper-triangular intrinsics)")
        check_positive(self.K[..., 0, 0], "K[0, 0] (fx)")
        check_positive(self.K[..., 1, 1], "K[1, 1] (fy)")
        others = {}
        if self.rotation is not None:
            _check_rotation(self.rotation, "rotation")
            others["rotation"] = self.rotation
        if self.translation is not None:
            check_tensor(self.translation, "translation")
            check_floating(self.translation, "translation")
            check_shape(self.translation, ("*", 3), "translation")
            check_finite(self.translation, "translation")
            others["translation"] = self.translation
        check_same_device_dtype(self.K, others, "K")

    @property
    def center(self) -> Tensor:
        """Camera centre in world coordinates, ``(..., 3)``: ``-R^T t``."""
        if self.translation is None:
            batch = self.rotation.shape[:-2] if self.rotation is not None else ()
            return torch.zeros((*batch, 3), dtype=self.K.dtype, device=self.K.device)
        if self.rotation is None:
            return -self.translation
        return -(self.rotation.transpose(-1, -2) @ self.translation[..., None])[..., 0]

    def to_camera(self, points: Tensor) -> Tensor:
        """World points ``(..., N, 3)`` -> camera-frame points ``(..., N, 3)``, world units."""
        _check_points(points)
        return _to_camera(points, self.rotation, self.translation)

    def project(self, points: Tensor) -> Tensor:
        """World points ``(..., N, 3)`` -> pixel coordinates ``(..., N, 2)`` (x = column, y = row)."""
        xc = self.to_camera(points)
        check_same_device_dtype(points, {"K": self.K}, "points")
        K = self.K[..., None, :, :]  # pair camera b with all N points of batch b
        uv = _kornia_project_points(xc, K)
        z = xc[..., 2:3]
        big = z.abs() > 1e-8
        y_over_z = torch.where(big, xc[..., 1:2] / torch.where(big, z, torch.ones_like(z)), xc[..., 1:2])
        skew = self.K[..., None, 0:1, 1]  # (..., 1, 1)
        return torch.cat([uv[..., :1] + skew * y_over_z, uv[..., 1:]], dim=-1)

    def view_directions(self, points: Tensor) -> Tensor:
        """Unit rays from the camera centre to the points, in world coordinates, ``(..., N, 3)``."""
        _check_points(points)
        check_same_device_dtype(points, {"K": self.K}, "points")
        return _normalize(points - self.center[..., None, :])


Camera = Union[OrthographicCamera, PerspectiveCamera]


# ----------------------------------------------------------------------------- contours


def occluding_contour_mask(normals: Tensor, view_dirs: Tensor, *, tol: float = 1e-2) -> Tensor:
    """Which surface samples lie on the occluding contour (normal perpendicular to the ray).

    Args:
        normals: ``(..., N, 3)`` surface normals (any length > 0; normalised here).
        view_dirs: ``(..., N, 3)`` viewing rays at the same points (e.g. from
            ``camera.view_directions(points)``; normalised here). Broadcasts with ``normals``.
        tol: keyword-only, the largest ``|cos(angle(normal, ray))|`` counted as perpendicular
            (dimensionless, in ``[0, 1]``); default ``1e-2`` (within about 0.57 degrees).

    Returns:
        ``(..., N)`` boolean mask. A sampled grid rarely hits the contour exactly: to locate it
        use :func:`occluding_contour`, which interpolates between samples.
    """
    for name, v in (("normals", normals), ("view_dirs", view_dirs)):
        check_tensor(v, name)
        check_floating(v, name)
        check_shape(v, ("*", "N", 3), name)
    check_same_device_dtype(normals, {"view_dirs": view_dirs}, "normals")
    tol = float(tol)
    if not (0.0 <= tol <= 1.0):
        raise ValueError(f"tol: expected a value in [0, 1], got {tol}")
    cos = (_normalize(normals) * _normalize(view_dirs)).sum(-1)
    return cos.abs() <= tol


class OccludingContour(NamedTuple):
    """Occluding-contour points of a sampled surface, padded to a common length.

    Attributes:
        points: ``(..., M, 3)`` world points where ``n . ray`` changes sign between adjacent
            grid samples, linearly interpolated along the grid edge; zeros where ``mask`` is False.
        normals: ``(..., M, 3)`` unit normals interpolated the same way (then renormalised);
            zeros where padded.
        pixels: ``(..., M, 2)`` the points projected by the camera (x = column, y = row); zeros
            where padded.
        mask: ``(..., M)`` True for real entries. Real entries come first, in grid order
            (all u-edges, then all v-edges), not ordered along the contour curve.
    """

    points: Tensor
    normals: Tensor
    pixels: Tensor
    mask: Tensor


def _edge_pairs(x: Tensor, dim: int, wrap: bool) -> tuple[Tensor, Tensor]:
    """Values at both ends of every grid edge along ``dim`` (negative), flattened over (U, V)."""
    if wrap:
        a, b = x, torch.roll(x, shifts=-1, dims=dim)
    else:
        n = x.shape[dim]
        a, b = x.narrow(dim, 0, n - 1), x.narrow(dim, 1, n - 1)
    return a, b


def occluding_contour(
    points: Tensor,
    normals: Tensor,
    camera: Camera,
    *,
    wrap_u: bool = False,
    wrap_v: bool = False,
) -> OccludingContour:
    """Silhouette generator of a sampled smooth surface: where the normal meets the ray at 90 deg.

    With ``g = n . ray`` (unit normal, unit ray from ``camera.view_directions``) at each grid
    sample, every edge between neighbouring samples (along u and along v) whose ends have
    opposite signs of ``g`` holds a contour crossing, placed at ``a + s (b - a)`` with
    ``s = g_a / (g_a - g_b)``. The crossing points are differentiable in ``points``, ``normals``
    and the camera (the selection of edges is discrete). The error is that of linear
    interpolation, second order in the grid spacing.

    Args:
        points: ``(..., U, V, 3)`` surface samples on a (u, v) grid, world units.
        normals: ``(..., U, V, 3)`` normals at the samples (outward or inward: only the sign
            change matters; normalised here). Same shape as ``points``.
        camera: an :class:`OrthographicCamera` or :class:`PerspectiveCamera` (anything with
            ``view_directions`` and ``project``); its batch dims broadcast with ``...``.
        wrap_u, wrap_v: keyword-only, whether the grid is closed along u (rows) / v (columns),
            so that the last and first samples are neighbours (e.g. longitude of a closed
            surface). Default False.

    Returns:
        :class:`OccludingContour` padded to the largest count ``M`` over the batch (``M`` may
        be 0).
    """
    for name, v in (("points", points), ("normals", normals)):
        check_tensor(v, name)
        check_floating(v, name)
        check_shape(v, ("*", "U", "V", 3), name)
    check_same_device_dtype(points, {"normals": normals}, "points")
    if normals.shape != points.shape:
        raise ValueError(
            f"normals: expected the shape of points {tuple(points.shape)}, got {tuple(normals.shape)}"
        )
    U, V = points.shape[-3], points.shape[-2]
    if U < 1 or V < 1:
        raise ValueError(f"points: expected a non-empty (U, V) grid, got U = {U}, V = {V}")
    flat = points.reshape(*points.shape[:-3], U * V, 3)
    rays = camera.view_directions(flat)  # (B..., U*V, 3)
    batch = rays.shape[:-2]
    pts = points.expand(*batch, U, V, 3)
    nrm = _normalize(normals).expand(*batch, U, V, 3)
    g = (nrm * rays.reshape(*batch, U, V, 3)).sum(-1)  # (B..., U, V)

    cand_p, cand_n, cand_m = [], [], []
    for dim, wrap, n in ((-2, wrap_u, U), (-1, wrap_v, V)):
        if n < 2:
            continue
        ga, gb = _edge_pairs(g, dim, wrap)
        pa, pb = _edge_pairs(pts, dim - 1, wrap)
        na, nb = _edge_pairs(nrm, dim - 1, wrap)
        cross = (ga < 0) != (gb < 0)
        den = torch.where(cross, ga - gb, torch.ones_like(ga))
        s = torch.where(cross, ga / den, torch.zeros_like(ga))[..., None]
        cand_p.append((pa + s * (pb - pa)).flatten(-3, -2))
        cand_n.append((na + s * (nb - na)).flatten(-3, -2))
        cand_m.append(cross.flatten(-2, -1))

    if not cand_m:
        z3 = pts.new_zeros((*batch, 0, 3))
        empty_mask = torch.zeros((*batch, 0), dtype=torch.bool, device=pts.device)
        return OccludingContour(z3, z3, pts.new_zeros((*batch, 0, 2)), empty_mask)
    cp = torch.cat(cand_p, dim=-2)
    cn = torch.cat(cand_n, dim=-2)
    cm = torch.cat(cand_m, dim=-1)
    M = int(cm.sum(-1).max()) if cm.numel() else 0
    order = torch.sort(cm.to(torch.uint8), dim=-1, descending=True, stable=True).indices[..., :M]
    mask = torch.gather(cm, -1, order)
    idx = order[..., None].expand(*order.shape, 3)
    keep = mask[..., None]
    cpts = torch.where(keep, torch.gather(cp, -2, idx), torch.zeros_like(cp[..., :M, :]))
    cnrm = torch.where(keep, _normalize(torch.gather(cn, -2, idx)), torch.zeros_like(cn[..., :M, :]))
    pix = camera.project(cpts) if M > 0 else pts.new_zeros((*batch, 0, 2))
    pix = torch.where(keep, pix, torch.zeros_like(pix))
    return OccludingContour(cpts, cnrm, pix, mask)


# ----------------------------------------------------------------------------- intrinsics file


def load_intrinsics(
    path: Union[str, os.PathLike],
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tensor:
    """Read a pinhole intrinsics matrix ``K`` from a JSON file.

    Accepted contents: a 3x3 nested list ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (pixels,
    OpenCV's pixel convention), or an object ``{"K": [[...], [...], [...]]}`` (other keys are
    ignored).

    Args:
        path: file path.
        dtype: keyword-only, floating dtype of the result, default ``torch.float64``.
        device: keyword-only, device of the result, default the CPU.

    Returns:
        ``(3, 3)`` tensor ``K``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not valid JSON, or holds no 3x3 matrix of finite numbers, or the
            matrix is not an intrinsics matrix (last row ``[0, 0, 1]``, ``fx, fy > 0``,
            ``K[1][0] = 0``).
    """
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno})") from err
    if isinstance(data, dict):
        if "K" not in data:
            raise ValueError(f"{path}: expected a 3x3 list or an object with key 'K', got keys {sorted(data)}")
        data = data["K"]
    ok = (
        isinstance(data, list)
        and len(data) == 3
        and all(isinstance(row, list) and len(row) == 3 for row in data)
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for row in data for v in row)
    )
    if not ok:
        raise ValueError(f"{path}: expected K as a 3x3 list of numbers, got {json.dumps(data)[:200]}")
    if not all(math.isfinite(float(v)) for row in data for v in row):
        raise ValueError(f"{path}: expected finite entries in K, got {data}")
    fx, fy = float(data[0][0]), float(data[1][1])
    if [float(v) for v in data[2]] != [0.0, 0.0, 1.0]:
        raise ValueError(f"{path}: expected the last row of K to be [0, 0, 1], got {data[2]}")
    if float(data[1][0]) != 0.0:
        raise ValueError(f"{path}: expected K[1][0] = 0, got {data[1][0]}")
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{path}: expected focal lengths fx, fy > 0, got fx = {fx}, fy = {fy}")
    return torch.tensor(data, dtype=dtype, device=device)
