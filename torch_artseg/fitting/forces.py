"""Data forces as weighted losses (DESIGN.md §2).

Each datum ``d_i`` pulls its nearest model point ``x_i`` with force
``f_i = w_i (d_i - x_i)``; with correspondences and weights held fixed this is
exactly ``-grad`` of ``E = 1/2 sum_i w_i |d_i - x_i|^2``, so autograd yields
the generalised forces ``f_q = sum_i L_i^T f_i``. A robust option replaces
``|r|^2`` by ``rho(|r|^2)`` (Cauchy or Huber, scale in data units), which
bounds the pull of outliers.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .._checks import check_finite, check_floating, check_positive, check_shape
from .._ops import sqnorm
from .correspondence import closest_points

__all__ = ["robust_rho", "data_energy", "weighted_data_energy", "DataForceLoss"]

_ROBUST = (None, "cauchy", "huber")


def robust_rho(sq: Tensor, *, kind: str | None, scale: Tensor | float) -> Tensor:
    """Robust penalty of squared residuals ``sq (...)``; ``kind`` None gives ``sq`` itself.

    ``cauchy``: ``c^2 log(1 + sq / c^2)``; ``huber``: ``sq`` inside ``|r| <= c``,
    ``2 c |r| - c^2`` outside. ``scale`` is ``c`` in data units, broadcastable.
    Both equal ``sq`` to first order for small residuals.
    """
    if kind is None:
        return sq
    c = torch.as_tensor(scale, dtype=sq.dtype, device=sq.device)
    check_positive(c, "robust_scale")
    c2 = c ** 2
    if kind == "cauchy":
        return c2 * torch.log1p(sq / c2)
    if kind == "huber":
        r = torch.sqrt(sq.clamp_min(torch.finfo(sq.dtype).tiny))
        c = torch.sqrt(c2)
        return torch.where(r <= c, sq, 2.0 * c * r - c2)
    raise ValueError(f"robust: expected one of {_ROBUST}, got {kind!r}")


def _sq_dist(data: Tensor, samples: Tensor, *, closed: bool, index: Tensor | None) -> Tensor:
    """``(B, N)`` squared distances to the nearest model points, differentiable.

    The nearest point is found without autograd; the distance is then formed
    from the winning segment's two vertices at the (constant) position ``s``
    along it. By the envelope theorem this has the gradient of the exact
    distance with respect to data and samples (``d|r|^2/ds = 0`` at the
    optimum, or ``s`` is clamped at an end), with a far smaller graph.
    """
    with torch.no_grad():
        corr = closest_points(data, samples, closed=closed, index=index)
    B, N, d = data.shape
    if not closed:
        x = torch.gather(samples, 1, corr.index.unsqueeze(-1).expand(B, N, d))
        return sqnorm(data - x)
    M = samples.shape[1]
    j = torch.floor(corr.t)
    s = (corr.t - j).unsqueeze(-1)
    j = torch.remainder(j.long(), M)
    a = torch.gather(samples, 1, j.unsqueeze(-1).expand(B, N, d))
    b = torch.gather(samples, 1, torch.remainder(j + 1, M).unsqueeze(-1).expand(B, N, d))
    return sqnorm(data - (a + s * (b - a)))


def data_energy(data: Tensor, samples: Tensor, *, mask: Tensor | None = None,
                weights: Tensor | None = None, robust: str | None = None,
                robust_scale: Tensor | float = 1.0, closed: bool = True,
                index: Tensor | None = None) -> Tensor:
    """Per-item data energy ``1/2 sum_i m_i w_i rho(|d_i - x_i|^2)``.

    Args:
        data: ``(B, N, d)`` data points (ragged data: pad and pass ``mask``;
            padded entries may hold any value, NaN included).
        samples: ``(B, M, d)`` model samples (closed polyline when ``closed``).
        mask: ``(B, N)`` bool, False for padding.
        weights: ``(B, N)`` non-negative force weights (e.g. fuzzy weights).
        robust, robust_scale: see :func:`robust_rho`; a tensor scale is
            per item, ``(B,)``.
        closed: refine correspondences onto the polyline (2D contours).
        index: optional ``(B, N)`` int64 fixed correspondences, see
            :func:`~torch_artseg.fitting.correspondence.closest_points`.

    Returns:
        ``(B,)`` energies, differentiable w.r.t. ``data`` and ``samples``.
    """
    check_floating(data, "data")
    check_shape(data, ("B", "N", (2, 3)), "data")
    if robust not in _ROBUST:
        raise ValueError(f"robust: expected one of {_ROBUST}, got {robust!r}")
    if mask is not None:
        check_shape(mask, tuple(data.shape[:2]), "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask: expected dtype torch.bool, got {mask.dtype}")
        data = torch.where(mask.unsqueeze(-1), data, torch.zeros_like(data))
    check_finite(data, "data")
    if weights is not None:
        check_shape(weights, tuple(data.shape[:2]), "weights")
        check_finite(weights, "weights")
        if bool((weights < 0).any()):
            raise ValueError(f"weights: expected values >= 0, got minimum {float(weights.min()):.6g}")
    if robust is not None:
        check_positive(torch.as_tensor(robust_scale, dtype=data.dtype), "robust_scale")
    w = torch.ones(data.shape[:2], dtype=data.dtype, device=data.device) if weights is None else weights.to(data.dtype)
    if mask is not None:
        w = w * mask.to(w.dtype)
    return weighted_data_energy(data, samples, w, robust=robust, robust_scale=robust_scale, closed=closed, index=index)


def weighted_data_energy(data: Tensor, samples: Tensor, w: Tensor, *, robust: str | None = None,
                         robust_scale: Tensor | float = 1.0, closed: bool = True,
                         index: Tensor | None = None) -> Tensor:
    """:func:`data_energy` without input checks, for inner loops whose inputs were checked once.

    Args:
        data: ``(B, N, d)`` finite data (padding already zeroed); samples: ``(B, M, d)``;
        w: ``(B, N)`` non-negative weights with the mask folded in; robust, robust_scale
            (positive), closed, index: as for :func:`data_energy`.

    Returns:
        ``(B,)`` energies.
    """
    sq = _sq_dist(data, samples, closed=closed, index=index)
    if robust is None:
        rho = sq
    else:
        c = torch.as_tensor(robust_scale, dtype=sq.dtype, device=sq.device)
        if c.dim():
            c = c.reshape(-1, *([1] * (sq.dim() - 1)))
        c2 = c * c
        if robust == "cauchy":
            rho = c2 * torch.log1p(sq / c2)
        else:
            r = torch.sqrt(sq.clamp_min(torch.finfo(sq.dtype).tiny))
            rho = torch.where(r <= c, sq, 2.0 * c * r - c2)
    return 0.5 * (w * rho).sum(-1)


class DataForceLoss(nn.Module):
    """Data-force energy as a loss module: data ``(B, N, d)`` against model samples ``(B, M, d)``.

    Usable as a training loss inside another network: differentiable with
    respect to the model samples (hence the model parameters) and to the data.

    Args:
        robust: None (default), ``"cauchy"`` or ``"huber"``.
        robust_scale: robust scale in data units (default 1.0).
        closed: samples are a closed contour (default True).
        reduction: ``"none"`` gives ``(B,)``, ``"sum"`` or ``"mean"`` a scalar
            (``"mean"`` divides by the number of valid data).
    """

    def __init__(self, *, robust: str | None = None, robust_scale: float = 1.0,
                 closed: bool = True, reduction: str = "sum") -> None:
        super().__init__()
        if robust not in _ROBUST:
            raise ValueError(f"robust: expected one of {_ROBUST}, got {robust!r}")
        if reduction not in ("none", "sum", "mean"):
            raise ValueError(f"reduction: expected 'none', 'sum' or 'mean', got {reduction!r}")
        self.robust, self.robust_scale, self.closed, self.reduction = robust, robust_scale, closed, reduction

    def forward(self, data: Tensor, samples: Tensor, *, mask: Tensor | None = None,
                weights: Tensor | None = None) -> Tensor:
        e = data_energy(data, samples, mask=mask, weights=weights, robust=self.robust,
                        robust_scale=self.robust_scale, closed=self.closed)
        if self.reduction == "none":
            return e
        if self.reduction == "sum":
            return e.sum()
        n = data.shape[0] * data.shape[1] if mask is None else mask.sum()
        return e.sum() / n
