"""Global deformations: tapering, Barr-style bending and the seed's piecewise bending.

All functions act on model-frame points ``(..., N, 2)`` or ``(..., N, 3)`` whose
second coordinate ``y`` is the major axis; they are the identity at zero
parameters and differentiable everywhere (including at zero curvature).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._checks import (broadcast_shapes, check_finite, check_floating, check_positive, check_same_device_dtype,
                       check_shape, check_tensor)

__all__ = [
    "taper",
    "barr_bend",
    "piecewise_bend",
    "bending_zone",
    "FIXED",
    "BENDING",
    "RELOCATION",
    "safe_sinc",
    "safe_versinc",
]

#: Zone labels returned by :func:`bending_zone`.
FIXED, BENDING, RELOCATION = 0, 1, 2


def _series_cut(dtype: torch.dtype) -> float:
    return 1e-3 if dtype == torch.float64 else 2e-2


def safe_sinc(theta: Tensor) -> Tensor:
    """``sin(theta) / theta`` with value 1 and exact finite gradients at 0."""
    return _sinc_versinc(theta)[0]


def safe_versinc(theta: Tensor) -> Tensor:
    """``(1 - cos(theta)) / theta`` with value 0 and exact finite gradients at 0."""
    return _sinc_versinc(theta)[1]


def _sinc_versinc(theta: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`safe_sinc` and :func:`safe_versinc` of the same angles, sharing their work:
    below the series cut, their Taylor series; above it, ``sin t / t`` and
    ``2 sin^2(t / 2) / t`` (``1 - cos t`` without cancellation for small t)."""
    small = theta.abs() < _series_cut(theta.dtype)
    t = theta.masked_fill(small, 1.0)
    t2 = theta * theta
    t4 = t2 * t2
    sinc = torch.where(small, 1.0 - t2 / 6.0 + t4 / 120.0, torch.sin(t) / t)
    half = torch.sin(0.5 * t)
    versinc = torch.where(small, theta / 2.0 - theta * t2 / 24.0 + theta * t2 * t2 / 720.0, 2.0 * half * half / t)
    return sinc, versinc


def _check_points(points: Tensor) -> None:
    check_shape(points, ("*", "N", (2, 3)), "points")
    check_floating(points, "points")


def _check_batch_params(points: Tensor, params: dict[str, Tensor]) -> None:
    """Per-batch parameters: tensors of the points' dtype/device whose shape broadcasts to ``points.shape[:-2]``."""
    batch = tuple(points.shape[:-2])
    for name, v in params.items():
        check_tensor(v, name)
        check_floating(v, name)
    check_same_device_dtype(points, params, "points")
    for name, v in params.items():
        try:
            ok = tuple(broadcast_shapes(v.shape, batch)) == batch
        except RuntimeError:
            ok = False
        if not ok:
            raise ValueError(
                f"{name}: expected a shape broadcastable to the points' batch shape {batch}, got {tuple(v.shape)}"
            )


def taper(points: Tensor, t: Tensor, half_length: Tensor) -> Tensor:
    """Linear tapering along the major axis ``y``.

    The minor coordinates (x, and z in 3D) are scaled by ``1 + t y / half_length``.

    Args:
        points: ``(..., N, 2|3)`` model-frame points.
        t: ``(...)`` tapering coefficient (0 = none; ``|t| < 1`` keeps the part convex).
        half_length: ``(...)`` positive normaliser, usually ``a0 a2``.

    Returns:
        ``(..., N, 2|3)`` tapered points.

    Raises:
        TypeError / ValueError as :func:`piecewise_bend`; ValueError if
        ``half_length <= 0``.
    """
    _check_points(points)
    _check_batch_params(points, {"t": t, "half_length": half_length})
    check_positive(half_length, "half_length")
    return _taper(points, t, half_length)


def _taper(points: Tensor, t: Tensor, half_length: Tensor) -> Tensor:
    """:func:`taper` without the input checks."""
    y = points[..., 1]
    scale = 1.0 + t.unsqueeze(-1) * y / half_length.unsqueeze(-1)
    if points.shape[-1] == 2:
        return torch.stack([points[..., 0] * scale, y], dim=-1)
    out = points * scale.unsqueeze(-1)
    return torch.cat([out[..., :1], points[..., 1:2], out[..., 2:]], dim=-1)


def barr_bend(points: Tensor, k: Tensor, y0: Tensor, ymin: Tensor, ymax: Tensor) -> Tensor:
    """Barr's (1984) bending of the x coordinate along the ``y`` axis.

    ``yh = clamp(y, ymin, ymax)``, ``theta = k (yh - y0)``;
    ``X = cos(theta) x + (1 - cos theta)/k + sin(theta)(y - yh)``,
    ``Y = -sin(theta) x + y0 + sin(theta)/k + cos(theta)(y - yh)``; z unchanged.
    The centre of bending ``y0`` is a free parameter (the seed's variant ties
    it to the middle of the zone, see :func:`piecewise_bend`).

    Args:
        points: ``(..., N, 2|3)``; k: ``(...)`` curvature (1/length, may be 0);
        y0, ymin, ymax: ``(...)`` with ``ymin <= ymax``.

    Returns:
        ``(..., N, 2|3)`` bent points; exact and with finite gradients at ``k = 0``.
        Parameters must broadcast to ``points.shape[:-2]`` and share the points'
        dtype/device (TypeError / ValueError otherwise).
    """
    _check_points(points)
    _check_batch_params(points, {"k": k, "y0": y0, "ymin": ymin, "ymax": ymax})
    return _bend(points, k, y0, ymin, ymax)


def _bend(points: Tensor, k: Tensor, y0: Tensor, ymin: Tensor, ymax: Tensor) -> Tensor:
    """:func:`barr_bend` without the input checks."""
    x, y = points[..., 0], points[..., 1]
    k, y0, lo, hi = (v.unsqueeze(-1) for v in (k, y0, ymin, ymax))
    yh = torch.minimum(torch.maximum(y, lo), hi)
    s = yh - y0
    theta = k * s
    sn = torch.sin(theta)
    sc, vs = _sinc_versinc(theta)
    cm1 = -theta * vs  # cos(theta) - 1, accurate for small theta
    rest = y - yh
    # written as point + displacement (y0 + s = yh, yh + rest = y), so that the
    # map is bitwise the identity at k = 0: every displacement term is then 0
    big_x = x + (cm1 * x + s * vs + sn * rest)
    big_y = y + (-sn * x + s * (sc - 1.0) + cm1 * rest)
    xy = torch.stack([big_x, big_y], dim=-1)
    return xy if points.shape[-1] == 2 else torch.cat([xy, points[..., 2:]], dim=-1)


def check_bending_params(b0: Tensor, b1: Tensor, b2: Tensor) -> None:
    """Raise ``ValueError`` for non-finite bending parameters or ``b1 > b2``."""
    for name, v in (("b0", b0), ("b1", b1), ("b2", b2)):
        check_floating(v, name)
        check_finite(v, name)
    if bool((b1 > b2).any()):
        raise ValueError(
            f"bending zone: expected b1 <= b2, got b1 - b2 up to {float((b1 - b2).max()):.6g}"
        )


def piecewise_bend(points: Tensor, b0: Tensor, b1: Tensor, b2: Tensor) -> Tensor:
    """The seed's piecewise bending, eq. (1–2), along the second coordinate.

    With ``yh = clamp(y, b1, b2)``, ``y0 = (b1 + b2) / 2``, ``theta = b0 (yh - y0)``:
    ``X = cos(theta) x + (1 - cos theta)/b0 + sin(theta)(y - yh)``,
    ``Y = -sin(theta) x + y0 + sin(theta)/b0 + cos(theta)(y - yh)``, z unchanged.
    The fixed zone ``y <= b1`` and the relocation zone ``y >= b2`` move
    rigidly, the bending zone bends with constant curvature ``b0``. The
    ``1/b0`` terms are evaluated as ``(yh - y0) sinc(theta)`` and
    ``(yh - y0)(1 - cos theta)/theta`` (series near 0), so that the function
    is exactly the identity at ``b0 = 0`` with finite gradients there.

    Args:
        points: ``(..., N, 2)`` or ``(..., N, 3)`` model-frame points.
        b0: ``(...)`` curvature of the bending zone (1 / length units).
        b1, b2: ``(...)`` ends of the bending zone along y, ``b1 <= b2``.

    Returns:
        Bent points, same shape as ``points``.

    Raises:
        TypeError: non-tensor or non-floating inputs, or parameters whose
            dtype/device differ from the points'.
        ValueError: wrong shapes (points not ``(..., N, 2|3)``, parameters not
            broadcastable to ``points.shape[:-2]``), non-finite parameters or
            ``b1 > b2``.
    """
    _check_points(points)
    _check_batch_params(points, {"b0": b0, "b1": b1, "b2": b2})
    check_bending_params(b0, b1, b2)
    return _piecewise_bend(points, b0, b1, b2)


def _piecewise_bend(points: Tensor, b0: Tensor, b1: Tensor, b2: Tensor) -> Tensor:
    """:func:`piecewise_bend` without the input checks: the centre of bending is the middle
    of the zone."""
    return _bend(points, b0, 0.5 * (b1 + b2), b1, b2)


def bending_zone(y: Tensor, b1: Tensor, b2: Tensor) -> Tensor:
    """Zone of each point: :data:`FIXED` (``y <= b1``), :data:`BENDING`, :data:`RELOCATION` (``y >= b2``).

    Args:
        y: ``(..., N)`` undeformed major-axis coordinate; b1, b2: ``(...)``.

    Returns:
        ``(..., N)`` int64 zone labels.
    """
    lo, hi = b1.unsqueeze(-1), b2.unsqueeze(-1)
    zone = torch.full(y.shape, BENDING, dtype=torch.int64, device=y.device)
    zone = torch.where(y <= lo, torch.full_like(zone, FIXED), zone)
    return torch.where(y >= hi, torch.full_like(zone, RELOCATION), zone)
