"""Fuzzy force-assignment weights (seed §3.1, corrected; DESIGN.md §2).

The seed's eq. (5), read as printed, does not do what its text says: with
one-hot model-point memberships ``p_{x_i^j,k}`` its numerator
``sum_k D_ij (p_{x_i^j,k} - 1/m)`` vanishes, giving ``p_ij = 1/m`` for every
datum; read with the indices swapped it gives ``D_ij / sum_k D_ik``, i.e. the
*farthest* model receives the largest weight. The energy the text describes —
a datum's membership vector close to each model point's one-hot membership,
weighted by inverse squared distance, under ``sum_j p_ij = 1`` — is minimised
by the fuzzy c-means membership with fuzzifier 2:
``p_ij = D_ij^-1 / sum_k D_ik^-1``, ``D_ij = |d_i - x_i^j|^2``
(for two models ``p_i1 = D_i2 / (D_i1 + D_i2)``). This module implements that
closed form for a general fuzzifier ``m > 1``:
``p_ij = D_ij^(-1/(m-1)) / sum_k D_ik^(-1/(m-1))``, computed in log space.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .._checks import check_finite, check_floating, check_shape

__all__ = ["fuzzy_weights", "FuzzyWeights"]


def fuzzy_weights(sq_dist: Tensor, *, fuzzifier: float = 2.0, mask: Tensor | None = None) -> Tensor:
    """Certainty weights of N data for M models.

    Args:
        sq_dist: ``(..., N, M)`` squared distances ``D_ij >= 0`` of datum i to
            its nearest point on model j.
        fuzzifier: ``m > 1``; 2 is the seed's energy (default). As ``m -> 1``
            the weights harden towards the nearest model; larger ``m`` is fuzzier.
        mask: keyword-only, optional ``(..., N, M)`` bool, False where datum i
            may not pull model j (weight 0; that entry of ``sq_dist`` is
            ignored and may be inf). Every datum needs at least one allowed model.

    Returns:
        ``(..., N, M)`` weights in [0, 1] summing to 1 over M, dtype and
        device of ``sq_dist``, differentiable where all distances are > 0. A
        zero distance gives an exactly one-hot weight (several zeros share
        equally); huge distances (up to the dtype's max) are stable.
    """
    check_shape(sq_dist, ("*", "N", "M"), "sq_dist")
    check_floating(sq_dist, "sq_dist")
    if not fuzzifier > 1.0:
        raise ValueError(f"fuzzifier: expected a value > 1, got {fuzzifier}")
    if mask is not None:
        check_shape(mask, tuple(sq_dist.shape), "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask: expected dtype torch.bool, got {mask.dtype}")
        if bool((~mask.any(dim=-1)).any()):
            raise ValueError("mask: expected every datum to have at least one allowed model")
        # disallowed entries may hold anything (e.g. inf for "no model point")
        sq_dist = sq_dist.masked_fill(~mask, 1.0)
    check_finite(sq_dist, "sq_dist")
    if bool((sq_dist < 0).any()):
        raise ValueError(f"sq_dist: expected values >= 0, got minimum {float(sq_dist.min()):.6g}")
    tiny = torch.finfo(sq_dist.dtype).tiny
    logits = -torch.log(sq_dist.clamp_min(tiny)) / (fuzzifier - 1.0)
    if mask is not None:
        logits = logits.masked_fill(~mask, float("-inf"))
    w = torch.softmax(logits, dim=-1)
    # a datum lying on a model (zero distance) belongs to it alone; exact ties share
    zero = sq_dist == 0
    if mask is not None:
        zero = zero & mask
    if bool(zero.any()):
        hit = zero.any(dim=-1, keepdim=True)
        onehot = zero.to(w.dtype) / zero.sum(-1, keepdim=True).clamp_min(1).to(w.dtype)
        w = torch.where(hit, onehot, w)
    return w


class FuzzyWeights(nn.Module):
    """Module form of :func:`fuzzy_weights` with a fixed ``fuzzifier`` (default 2)."""

    def __init__(self, *, fuzzifier: float = 2.0) -> None:
        super().__init__()
        if not fuzzifier > 1.0:
            raise ValueError(f"fuzzifier: expected a value > 1, got {fuzzifier}")
        self.fuzzifier = fuzzifier

    def forward(self, sq_dist: Tensor, mask: Tensor | None = None) -> Tensor:
        return fuzzy_weights(sq_dist, fuzzifier=self.fuzzifier, mask=mask)
