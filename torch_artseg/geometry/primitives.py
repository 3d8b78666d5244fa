"""Superellipse (2D) and superquadric (3D) primitives with safe signed powers.

Conventions (used throughout the package):

- 2D model frame: the part's major axis is the second coordinate ``y`` (the
  seed's ``e2``), the minor axis is ``x``. Contour parameter ``u`` in radians,
  ``u in [-pi, pi)``, counter-clockwise in a right-handed (x, y) frame.
- 3D: latitude ``u in [-pi/2, pi/2]``, longitude ``v in [-pi, pi)``; the major
  axis is again the second coordinate.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import check_floating

__all__ = ["signed_power", "superellipse", "superquadric", "superellipse_tangent"]


def _knee(dtype: torch.dtype) -> float:
    # Below |x| < knee the signed power is continued linearly through 0, which
    # keeps values exact at 0 and every gradient finite (|x|^eps has an infinite
    # slope at 0 for eps < 1 and log|x| is -inf at 0).
    return 1e-4 if dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-6


def signed_power(x: Tensor, eps: Tensor | float) -> Tensor:
    """Signed power ``sign(x) |x|^eps``, differentiable everywhere.

    Args:
        x: any shape, floating point.
        eps: exponent, broadcastable to ``x``; positive.

    Returns:
        Tensor of the broadcast shape. For ``|x| < k`` (``k = 1e-6`` in float64,
        ``1e-4`` in float32) the function is continued linearly,
        ``x k^(eps-1)``, so that the value at 0 is exactly 0 and the gradients
        with respect to ``x`` and ``eps`` are finite everywhere.
    """
    check_floating(x, "x")
    return _signed_power(x, torch.as_tensor(eps, dtype=x.dtype, device=x.device))


def _signed_power(x: Tensor, eps: Tensor) -> Tensor:
    """:func:`signed_power` without the input checks (``eps`` a tensor like ``x``)."""
    k = _knee(x.dtype)
    ax = x.abs()
    big = ax >= k
    # below the knee the outer branch is discarded: any finite value will do there
    outer = torch.sign(x) * torch.exp(eps * torch.log(ax.clamp_min(k)))
    inner = x * torch.exp((eps - 1.0) * math.log(k))
    return torch.where(big, outer, inner)


def superellipse(u: Tensor, a0: Tensor, a1: Tensor, a2: Tensor, eps: Tensor) -> Tensor:
    """Superellipse ``e(u) = a0 (a1 C(u)^eps, a2 S(u)^eps)`` (DESIGN.md §1).

    Args:
        u: ``(..., N)`` contour parameter, radians.
        a0: ``(...)`` overall scale; a1: ``(...)`` semi-axis along x (minor);
        a2: ``(...)`` semi-axis along y (major); eps: ``(...)`` squareness
            (1 = ellipse, -> 0 = rectangle).

    Returns:
        ``(..., N, 2)`` points in the model frame.
    """
    check_floating(u, "u")
    return _superellipse(u, a0, a1, a2, eps)


def _superellipse(u: Tensor, a0: Tensor, a1: Tensor, a2: Tensor, eps: Tensor) -> Tensor:
    """:func:`superellipse` without the input checks."""
    # both coordinates' signed powers in one call: (..., N, 2) against (..., 1, 1)
    cs = torch.stack([torch.cos(u), torch.sin(u)], dim=-1)
    axes = torch.stack([a0 * a1, a0 * a2], dim=-1).unsqueeze(-2)
    return axes * _signed_power(cs, eps.unsqueeze(-1).unsqueeze(-1))


def superellipse_tangent(u: Tensor, a0: Tensor, a1: Tensor, a2: Tensor, eps: Tensor) -> Tensor:
    """Unnormalised tangent ``de/du`` of :func:`superellipse`, ``(..., N, 2)``.

    Computed from the smooth parametrisation ``(cos u, sin u)`` direction when
    the signed power would give an infinite slope: the direction is that of the
    exact derivative wherever it is finite.
    """
    a0, a1, a2, e = (t.unsqueeze(-1) for t in (a0, a1, a2, eps))
    c, s = torch.cos(u), torch.sin(u)
    k = _knee(u.dtype)
    ac = c.abs().clamp_min(k)
    as_ = s.abs().clamp_min(k)
    # d/du sign(c)|c|^e = -e |c|^(e-1) s ; d/du sign(s)|s|^e = e |s|^(e-1) c
    dx = -a0 * a1 * e * ac ** (e - 1.0) * s
    dy = a0 * a2 * e * as_ ** (e - 1.0) * c
    return torch.stack([dx, dy], dim=-1)


def superquadric(
    u: Tensor, v: Tensor, a0: Tensor, a1: Tensor, a2: Tensor, a3: Tensor, e1: Tensor, e2: Tensor
) -> Tensor:
    """Superquadric ``e(u, v) = a0 (a1 Cu^e1 Cv^e2, a2 Cu^e1 Sv^e2, a3 Su^e1)``.

    Args:
        u: ``(..., N)`` latitude in ``[-pi/2, pi/2]``; v: ``(..., N)`` longitude
            in ``[-pi, pi)``, radians.
        a0: ``(...)`` scale; a1, a2, a3: ``(...)`` semi-axes along x, y, z;
        e1, e2: ``(...)`` squareness in latitude and longitude.

    Returns:
        ``(..., N, 3)`` points in the model frame.
    """
    check_floating(u, "u")
    a0, a1, a2, a3, e1, e2 = (t.unsqueeze(-1) for t in (a0, a1, a2, a3, e1, e2))
    cu = signed_power(torch.cos(u), e1)
    su = signed_power(torch.sin(u), e1)
    cv = signed_power(torch.cos(v), e2)
    sv = signed_power(torch.sin(v), e2)
    return torch.stack([a0 * a1 * cu * cv, a0 * a2 * cu * sv, a0 * a3 * su], dim=-1)
