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
        mask: optional ``(..., N, M)`` bool, False where datum i may not pull
            model j (weight 0). Every datum needs at least one allowed model.

    Returns:
        ``(..., N, M)`` weights in [0, 1] summing to 1 over M. A zero distance
        gives a one-hot weight (ties share equally); huge distances are stable.
    """
    check_shape(sq_dist, ("*", "N", "M"), "sq_dist")
    check_floating(sq_dist, "sq_dist")
    check_finite(sq_dist, "sq_dist")
    if bool((sq_dist < 0).any()):
        raise ValueError(f"sq_dist: expected values >= 0, got minimum {float(sq_dist.min()):.6g}")
    if not fuzzifier > 1.0:
        raise ValueError(f"fuzzifier: expected a value > 1, got {fuzzifier}")
    tiny = torch.finfo(sq_dist.dtype).tiny
    logits = -torch.log(sq_dist.clamp_min(tiny)) / (fuzzifier - 1.0)
    if mask is not None:
        check_shape(mask, tuple(sq_dist.shape), "mask")
        if bool((~mask.any(dim=-1)).any()):
            raise ValueError("mask: expected every datum to have at least one allowed model")
        logits = logits.masked_fill(~mask, float("-inf"))
    return torch.softmax(logits, dim=-1)


class FuzzyWeights(nn.Module):
    """Module form of :func:`fuzzy_weights` with a fixed ``fuzzifier`` (default 2)."""

    def __init__(self, *, fuzzifier: float = 2.0) -> None:
        super().__init__()
        if not fuzzifier > 1.0:
            raise ValueError(f"fuzzifier: expected a value > 1, got {fuzzifier}")
        self.fuzzifier = fuzzifier

    def forward(self, sq_dist: Tensor, mask: Tensor | None = None) -> Tensor:
        return fuzzy_weights(sq_dist, fuzzifier=self.fuzzifier, mask=mask)
