"""Nearest points on sampled models for each datum, batched and chunked.

A model is given by ``M`` samples along a closed contour (2D, consecutive
samples joined by segments, the last to the first) or an unordered point set
(3D). For each datum the nearest sample is found by brute force in chunks that
bound memory, then (for closed contours) refined to the exact nearest point on
the two adjacent segments. The refined point is a differentiable function of
the data and of the model samples (the chosen index is not).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import check_floating, check_shape

__all__ = ["Correspondence", "closest_points"]


class Correspondence(NamedTuple):
    """Nearest model points.

    index: ``(B, N)`` nearest sample; t: ``(B, N)`` fractional position in
    ``[index - 1, index + 1]`` expressed as a fractional sample index
    (``index + s``, ``s in [-1, 1]``), for contours; point: ``(B, N, d)``
    nearest point; sq_dist: ``(B, N)`` squared distance.
    """

    index: Tensor
    t: Tensor
    point: Tensor
    sq_dist: Tensor


def _nearest_index(data: Tensor, samples: Tensor, max_elements: int) -> Tensor:
    B, N, _ = data.shape
    M = samples.shape[1]
    step = max(1, max_elements // max(1, B * M))
    out = []
    with torch.no_grad():
        for s in range(0, N, step):
            diff = data[:, s:s + step].unsqueeze(2) - samples.unsqueeze(1)
            out.append(diff.square().sum(-1).argmin(dim=-1))
    return torch.cat(out, dim=1) if out else torch.zeros(B, 0, dtype=torch.long, device=data.device)


def _project_segment(p: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    ab = b - a
    denom = (ab * ab).sum(-1).clamp_min(torch.finfo(p.dtype).tiny)
    s = (((p - a) * ab).sum(-1) / denom).clamp(0.0, 1.0)
    return a + s.unsqueeze(-1) * ab, s


def closest_points(data: Tensor, samples: Tensor, *, closed: bool = True,
                   max_elements: int = 1 << 24) -> Correspondence:
    """Nearest point of each datum on each model.

    Args:
        data: ``(B, N, d)`` data points.
        samples: ``(B, M, d)`` model samples; with ``closed=True`` they are the
            ordered vertices of a closed polyline (2D contours).
        closed: refine onto the polyline's segments (default True); False
            returns the nearest sample itself (point clouds, 3D surfaces).
        max_elements: bound on the ``B x chunk x M`` distance block held at once.

    Returns:
        :class:`Correspondence`.
    """
    check_shape(data, ("B", "N", (2, 3)), "data")
    check_shape(samples, (data.shape[0], "M", data.shape[2]), "samples")
    check_floating(data, "data")
    if samples.shape[1] < 2:
        raise ValueError(f"samples: expected at least 2 model samples, got {samples.shape[1]}")
    B, N, d = data.shape
    M = samples.shape[1]
    idx = _nearest_index(data, samples, max_elements)

    def take(i: Tensor) -> Tensor:
        return torch.gather(samples, 1, i.unsqueeze(-1).expand(B, N, d))

    x = take(idx)
    if not closed:
        return Correspondence(idx, idx.to(data.dtype), x, (data - x).square().sum(-1))
    prev_i, next_i = (idx - 1) % M, (idx + 1) % M
    p_prev, s_prev = _project_segment(data, x, take(prev_i))
    p_next, s_next = _project_segment(data, x, take(next_i))
    d_prev = (data - p_prev).square().sum(-1)
    d_next = (data - p_next).square().sum(-1)
    use_next = d_next <= d_prev
    point = torch.where(use_next.unsqueeze(-1), p_next, p_prev)
    t = idx.to(data.dtype) + torch.where(use_next, s_next, -s_prev)
    sq = torch.where(use_next, d_next, d_prev)
    return Correspondence(idx, t, point, sq)
