"""Chi-square validation gates for Kalman-filter innovations and per-point residuals.

The filter's prediction defines a search region (seed §3.3): a datum whose residual
``r`` with covariance ``C`` has squared Mahalanobis distance ``r^T C^-1 r`` above the
chi-square quantile of probability ``prob`` (degrees of freedom = dimension of ``r``) is
rejected as spurious, e.g. an edge of an occluder. Under the model an inlier is
accepted with probability ``prob``.

Everything is torch only (the quantile inverts ``torch.special.gammainc``); results
follow the device of the inputs.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Optional

import torch
from torch import Tensor

from torch_artseg._checks import (
    broadcast_shapes,
    check_finite,
    check_floating,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)

__all__ = ["GateResult", "chi2_quantile", "chi2_gate", "gate_points"]

_BISECTION_STEPS = 100  # log-space bisection: ~700 / 2^100, far below float64 eps
_TINY = 1e-300


class GateResult(NamedTuple):
    """Result of :func:`gate_points`.

    Attributes:
        accepted: bool, shape ``(..., N)``; True = inside the gate (an inlier).
        mahalanobis: squared Mahalanobis distance ``r^T C^-1 r``, shape ``(..., N)``.
    """

    accepted: Tensor
    mahalanobis: Tensor


def _as_float64(v: float | Tensor, name: str, device: Optional[torch.device]) -> Tensor:
    if isinstance(v, Tensor):
        if v.dtype == torch.bool or v.is_complex():
            raise TypeError(f"{name}: expected a real number or tensor, got dtype {v.dtype}")
        return v.to(torch.float64)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{name}: expected a number or a tensor, got {type(v).__name__}")
    return torch.tensor(float(v), dtype=torch.float64, device=device)


def _quantile64(p: Tensor, k: Tensor) -> Tensor:
    """Chi-square quantile in float64 by bisection on log(x); p in [0, 1], k > 0."""
    p, k = torch.broadcast_tensors(p, k)
    a = 0.5 * k
    upper = p > 0.5
    target = torch.where(upper, 1.0 - p, p)
    hi_x = k + 100.0 * torch.sqrt(k) + 3000.0  # beyond the quantile of 1 - 1e-300
    lo = torch.full_like(p, math.log(_TINY))
    hi = torch.log(hi_x)
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        half_x = 0.5 * torch.exp(mid)
        go_right = torch.where(
            upper,
            torch.special.gammaincc(a, half_x) > target,
            torch.special.gammainc(a, half_x) < target,
        )
        lo = torch.where(go_right, mid, lo)
        hi = torch.where(go_right, hi, mid)
    x = torch.exp(0.5 * (lo + hi))
    x = torch.where(p <= 0, torch.zeros_like(x), x)
    return torch.where(p >= 1, torch.full_like(x, math.inf), x)


@functools.lru_cache(maxsize=256)
def _quantile_scalar(prob: float, dof: float) -> float:
    p = torch.tensor(prob, dtype=torch.float64)
    k = torch.tensor(dof, dtype=torch.float64)
    return float(_quantile64(p, k))


def _check_prob_dof(p: Tensor, k: Tensor) -> None:
    check_finite(k, "dof")
    if bool(torch.isnan(p).any()):
        raise ValueError("prob: expected values in [0, 1], got NaN")
    if bool(((p < 0) | (p > 1)).any()):
        raise ValueError(
            f"prob: expected values in [0, 1], got range [{float(p.min()):.6g}, {float(p.max()):.6g}]"
        )
    if bool((k <= 0).any()):
        raise ValueError(f"dof: expected values > 0, got minimum {float(k.min()):.6g}")


def chi2_quantile(
    prob: float | Tensor,
    dof: int | float | Tensor,
    *,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """Quantile (inverse CDF) of the chi-square distribution, torch only.

    Solves ``P(k/2, x/2) = prob`` (regularised lower incomplete gamma, evaluated through
    the upper tail when ``prob > 0.5`` for accuracy near 1) by bisection on ``log x`` in
    float64; accurate to ~1e-15 relative for dof <= 30 and ~1e-9 beyond (the accuracy
    of torch.special.gammainc for large shape parameters).

    Args:
        prob: probability in ``[0, 1]``, float or tensor (broadcasts with ``dof``).
        dof: degrees of freedom ``k > 0`` (need not be an integer), number or tensor.
        dtype: floating dtype of the result. Default float64.

    Returns:
        Tensor of the broadcast shape of ``prob`` and ``dof`` (0-dim for two numbers),
        on their device; 0 for ``prob = 0`` and ``inf`` for ``prob = 1``.

    Raises:
        ValueError: ``prob`` outside ``[0, 1]`` or NaN; ``dof`` not finite or not > 0.
        TypeError: non-numeric inputs or a non-floating ``dtype``.
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype: expected a floating-point torch.dtype, got {dtype}")
    device = next((v.device for v in (prob, dof) if isinstance(v, Tensor)), None)
    p = _as_float64(prob, "prob", device)
    k = _as_float64(dof, "dof", device)
    _check_prob_dof(p, k)
    return _quantile64(p, k).to(dtype)


def chi2_gate(
    mahalanobis_sq: Tensor,
    dof: int | float | Tensor,
    *,
    prob: float = 0.99,
) -> Tensor:
    """Chi-square validation gate: True where ``mahalanobis_sq <= chi2_quantile(prob, dof)``.

    Args:
        mahalanobis_sq: squared Mahalanobis distances, floating tensor of any shape.
        dof: degrees of freedom, a number or a tensor broadcasting with
            ``mahalanobis_sq`` (e.g. the number of active components per item).
            ``dof = 0`` gives a threshold of 0 (an item with nothing measured passes).
        prob: gate probability in ``(0, 1]``; an inlier is accepted with this
            probability. Default 0.99.

    Returns:
        Bool tensor of the broadcast shape, True = accepted. NaN distances are rejected.

    Raises:
        ValueError: ``prob`` outside ``(0, 1]``, ``dof`` negative or not finite.
        TypeError: non-tensor or non-floating ``mahalanobis_sq``.
    """
    check_tensor(mahalanobis_sq, "mahalanobis_sq")
    check_floating(mahalanobis_sq, "mahalanobis_sq")
    if isinstance(prob, bool) or not isinstance(prob, (int, float)) or not (0.0 < prob <= 1.0):
        raise ValueError(f"prob: expected a number in (0, 1], got {prob!r}")
    dev, dt = mahalanobis_sq.device, mahalanobis_sq.dtype
    if isinstance(dof, Tensor):
        k = _as_float64(dof, "dof", dev).to(dev)
        check_finite(k, "dof")
        if bool((k < 0).any()):
            raise ValueError(f"dof: expected values >= 0, got minimum {float(k.min()):.6g}")
        pos = k > 0
        thr = _quantile64(torch.full_like(k, float(prob)), torch.where(pos, k, torch.ones_like(k)))
        thr = torch.where(pos, thr, torch.zeros_like(thr)).to(dt)
    else:
        if isinstance(dof, bool) or not isinstance(dof, (int, float)) or not math.isfinite(dof) or dof < 0:
            raise ValueError(f"dof: expected a finite number >= 0, got {dof!r}")
        thr = _quantile_scalar(float(prob), float(dof)) if dof > 0 else 0.0
    return mahalanobis_sq <= thr


def gate_points(
    residuals: Tensor,
    cov: Tensor,
    *,
    prob: float = 0.99,
) -> GateResult:
    """Per-point chi-square gate for ``N`` residual vectors of dimension ``d``.

    Args:
        residuals: ``r = datum - prediction``, shape ``(..., N, d)`` (d = 2 or 3 for
            image / space points; any d works).
        cov: residual covariance (e.g. projected prediction covariance + measurement
            noise), either per point ``(..., N, d, d)`` — recognised by having one more
            dimension than ``residuals`` — or shared by all points ``(..., d, d)``. The
            leading dimensions broadcast; each matrix must be symmetric positive definite.
        prob: gate probability in ``(0, 1]``; an inlier drawn from ``N(0, cov)`` is
            accepted with this probability. Default 0.99.

    Returns:
        :class:`GateResult` ``(accepted (..., N) bool, mahalanobis (..., N))`` with the
        broadcast batch shape. Distances are computed by triangular solves with the
        Cholesky factor of ``cov``.

    Raises:
        ValueError: wrong shapes, non-finite values, a ``cov`` that is not positive
            definite, ``prob`` outside ``(0, 1]``.
        TypeError: non-tensors, non-floating dtypes, dtype/device mismatch.
    """
    check_tensor(residuals, "residuals")
    check_floating(residuals, "residuals")
    check_shape(residuals, ("*", "N", "d"), "residuals")
    d = residuals.shape[-1]
    check_tensor(cov, "cov")
    check_shape(cov, ("*", d, d), "cov")
    check_same_device_dtype(residuals, {"cov": cov}, "residuals")
    check_finite(residuals, "residuals")
    check_finite(cov, "cov")
    if cov.dim() != residuals.dim() + 1:
        cov = cov.unsqueeze(-3)  # shared by the N points
    try:
        batch = broadcast_shapes(residuals.shape[:-1], cov.shape[:-2])
    except RuntimeError:
        raise ValueError(
            f"cov: shape {tuple(cov.shape)} does not broadcast with residuals {tuple(residuals.shape)}"
        ) from None
    L, info = torch.linalg.cholesky_ex(cov)
    if bool((info != 0).any()):
        raise ValueError(
            f"cov: expected symmetric positive definite matrices, got {int((info != 0).sum())} that are not"
        )
    r = residuals.expand(tuple(batch) + (d,)).unsqueeze(-1)
    L = L.expand(tuple(batch) + (d, d))
    w = torch.linalg.solve_triangular(L, r, upper=False).squeeze(-1)
    maha = (w * w).sum(-1)
    return GateResult(chi2_gate(maha, d, prob=prob), maha)
