"""Nearest points on sampled models for each datum, batched and chunked.

A model is given by ``M`` samples along a closed contour (2D, consecutive
samples joined by segments, the last to the first) or an unordered point set
(3D). For closed contours the nearest point of each datum is the exact nearest
point on the whole closed polyline: every segment is searched (brute force, in
chunks of data that bound memory), then the winning segment's projection is
recomputed with autograd. For point sets it is the nearest sample. The
returned point is a differentiable function of the data and of the model
samples (the chosen segment or sample index is not).

The search expands ``|p - a|^2 = |p|^2 - 2 p.a + |a|^2`` into batched matrix
products on coordinates centred on the model, which is several times faster
than forming the ``(B, N, M, d)`` differences; the final point and distance
are recomputed directly, so they carry no expansion round-off.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .._checks import check_floating, check_same_device_dtype, check_shape
from .._ops import dot, sqnorm

__all__ = ["Correspondence", "closest_points"]


class Correspondence(NamedTuple):
    """Nearest model points.

    index: ``(B, N)`` int64 nearest sample (for contours: the nearer end of the
    winning segment); t: ``(B, N)`` position along the polyline as a
    fractional sample index ``index + s`` with ``s in [-1, 1]`` (contours; the
    nearest point lies between samples ``index`` and ``index + s / |s|``,
    indices modulo ``M``; for point sets ``t = index``); point: ``(B, N, d)``
    nearest point; sq_dist: ``(B, N)`` squared distance ``|data - point|^2``.
    """

    index: Tensor
    t: Tensor
    point: Tensor
    sq_dist: Tensor


def _chunk(B: int, M: int, max_elements: int) -> int:
    return max(1, max_elements // max(1, B * M))


def _buffers(k: int, B: int, step: int, M: int, like: Tensor) -> list[Tensor]:
    # reused across chunks: fresh large allocations (page faults) cost more than the arithmetic
    return [torch.empty(B * step * M, dtype=like.dtype, device=like.device) for _ in range(k)]


def _view(buf: Tensor, B: int, n: int, M: int) -> Tensor:
    return buf[: B * n * M].view(B, n, M)


@torch.no_grad()
def _nearest_sample(data: Tensor, samples: Tensor, max_elements: int) -> Tensor:
    """``(B, N)`` index of the nearest sample (no autograd)."""
    B, N, _ = data.shape
    M = samples.shape[1]
    centre = samples.mean(1, keepdim=True)
    A = samples - centre
    a2 = sqnorm(A).unsqueeze(1)  # (B, 1, M)
    At = A.transpose(1, 2)
    P_all = data - centre
    step = min(N, _chunk(B, M, max_elements))
    out = torch.empty(B, N, dtype=torch.long, device=data.device)
    if N == 0:
        return out
    (buf,) = _buffers(1, B, step, M, data)
    for s in range(0, N, step):
        P = P_all[:, s:s + step]
        n = P.shape[1]
        # |p - a|^2 - |p|^2 (the row constant |p|^2 does not change the argmin)
        d = torch.baddbmm(a2, P, At, alpha=-2.0, out=_view(buf, B, n, M))
        out[:, s:s + n] = d.min(dim=-1).indices  # (faster than argmin, same first-minimum rule)
    return out


@torch.no_grad()
def _nearest_segment(data: Tensor, samples: Tensor, max_elements: int) -> Tensor:
    """``(B, N)`` index ``j`` of the nearest segment ``[x_j, x_{j+1 mod M}]`` (no autograd)."""
    B, N, _ = data.shape
    M = samples.shape[1]
    tiny = torch.finfo(data.dtype).tiny
    centre = samples.mean(1, keepdim=True)
    A = samples - centre
    AB = torch.roll(A, -1, dims=1) - A
    len2 = sqnorm(AB).clamp_min(tiny).unsqueeze(1)  # (B, 1, M)
    a2 = sqnorm(A).unsqueeze(1)
    a_ab = dot(A, AB).unsqueeze(1)
    At, ABt = A.transpose(1, 2), AB.transpose(1, 2)
    P_all = data - centre
    step = min(N, _chunk(B, M, max_elements))
    out = torch.empty(B, N, dtype=torch.long, device=data.device)
    if N == 0:
        return out
    b_pa, b_pab, b_t = _buffers(3, B, step, M, data)
    for s in range(0, N, step):
        P = P_all[:, s:s + step]
        n = P.shape[1]
        pa = torch.baddbmm(a2, P, At, alpha=-2.0, out=_view(b_pa, B, n, M))      # |p - a|^2 - |p|^2
        pab = torch.baddbmm(a_ab, P, ABt, beta=-1.0, out=_view(b_pab, B, n, M))  # (p - a).ab
        t = torch.div(pab, len2, out=_view(b_t, B, n, M)).clamp_(0.0, 1.0)
        # |p - a - t ab|^2 - |p|^2 = pa + t (t |ab|^2 - 2 pab), formed in place in pab
        d = pab.mul_(-2.0).addcmul_(t, len2).mul_(t).add_(pa)
        out[:, s:s + n] = d.min(dim=-1).indices  # (faster than argmin, same first-minimum rule)
    return out


@torch.no_grad()
def _window_segment(data: Tensor, samples: Tensor, index: Tensor, window: int) -> Tensor:
    """``(B, N)`` nearest segment among the ``2 window`` around ``index`` (no autograd)."""
    B, N, d = data.shape
    M = samples.shape[1]
    off = torch.arange(-window, window, device=data.device)
    segs = torch.remainder(index.unsqueeze(-1) + off, M)  # (B, N, 2w)
    flat = segs.reshape(B, -1, 1).expand(-1, -1, d)
    a = torch.gather(samples, 1, flat).reshape(B, N, -1, d)
    b = torch.gather(samples, 1, torch.remainder(flat + 1, M)).reshape(B, N, -1, d)
    ab = b - a
    p = data.unsqueeze(2)
    s = (((p - a) * ab).sum(-1) / ab.square().sum(-1).clamp_min(torch.finfo(data.dtype).tiny)).clamp(0.0, 1.0)
    dist = (p - a - s.unsqueeze(-1) * ab).square().sum(-1)
    return torch.gather(segs, 2, dist.argmin(-1, keepdim=True)).squeeze(-1)


def _project_segment(p: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    ab = b - a
    denom = sqnorm(ab).clamp_min(torch.finfo(p.dtype).tiny)
    s = (dot(p - a, ab) / denom).clamp(0.0, 1.0)
    return a + s.unsqueeze(-1) * ab, s


def closest_points(data: Tensor, samples: Tensor, *, closed: bool = True,
                   max_elements: int = 1 << 17, index: Tensor | None = None,
                   window: int | None = None, search: str = "segment") -> Correspondence:
    """Nearest point of each datum on each model.

    Args:
        data: ``(B, N, d)`` data points, ``d`` in {2, 3}.
        samples: ``(B, M, d)`` model samples, same dtype and device; with
            ``closed=True`` they are the ordered vertices of a closed polyline
            (2D contours), ``M >= 2``.
        closed: nearest point on the closed polyline (default True); False
            returns the nearest sample itself (point clouds, 3D surfaces).
        max_elements: keyword-only bound on the ``B x chunk x M`` distance
            blocks held at once (default ``2**17``); any value gives the same
            result.
        index: keyword-only optional ``(B, N)`` int64 sample indices from an
            earlier call (fixed or warm-started correspondences): the search
            is skipped; for contours the point is the nearest one on the two
            segments adjacent to ``index``.
        window: keyword-only; with ``index`` and ``closed``, search the ``2 window``
            segments around ``index`` instead (a local search for correspondences
            that move little between iterations: O(N window) instead of O(N M)).
        search: keyword-only, for contours without ``index``: ``"segment"``
            (default) searches every segment, the exact nearest point;
            ``"vertex"`` finds the nearest sample, then the nearest point on its
            two segments, about twice as fast. Its distance ``d`` exceeds the
            exact one ``r`` only where another part of the contour passes
            within ``sqrt(r^2 + l^2 / 4)`` of the datum (``l`` the longest
            segment), and then by at most ``min(l / 2, l^2 / (8 r))``.

    Returns:
        :class:`Correspondence`; ``point`` and ``sq_dist`` are differentiable
        with respect to ``data`` and ``samples``.
    """
    check_shape(data, ("B", "N", (2, 3)), "data")
    check_shape(samples, (data.shape[0], "M", data.shape[2]), "samples")
    check_floating(data, "data")
    check_same_device_dtype(data, {"samples": samples}, "data")
    if samples.shape[1] < 2:
        raise ValueError(f"samples: expected at least 2 model samples, got {samples.shape[1]}")
    if not max_elements >= 1:
        raise ValueError(f"max_elements: expected >= 1, got {max_elements}")
    if search not in ("segment", "vertex"):
        raise ValueError(f"search: expected 'segment' or 'vertex', got {search!r}")
    B, N, d = data.shape
    M = samples.shape[1]
    if index is None and closed and search == "vertex":
        index = _nearest_sample(data, samples, max_elements)

    def take(i: Tensor) -> Tensor:
        return torch.gather(samples, 1, i.unsqueeze(-1).expand(B, N, d))

    if index is not None:
        check_shape(index, (B, N), "index")
        if index.dtype != torch.long:
            raise TypeError(f"index: expected dtype torch.int64, got {index.dtype}")
        if window is not None and closed:
            if window < 1:
                raise ValueError(f"window: expected >= 1, got {window}")
            j = _window_segment(data, samples, index, min(int(window), M // 2 + 1))
            point, s = _project_segment(data, take(j), take((j + 1) % M))
            upper = s > 0.5
            idx = torch.where(upper, (j + 1) % M, j)
            t = idx.to(data.dtype) + torch.where(upper, s - 1.0, s)
            return Correspondence(idx, t, point, sqnorm(data - point))
        idx = torch.remainder(index, M)
        x = take(idx)
        if not closed:
            return Correspondence(idx, idx.to(data.dtype), x, sqnorm(data - x))
        p_prev, s_prev = _project_segment(data, x, take((idx - 1) % M))
        p_next, s_next = _project_segment(data, x, take((idx + 1) % M))
        d_prev = sqnorm(data - p_prev)
        d_next = sqnorm(data - p_next)
        use_next = d_next <= d_prev
        point = torch.where(use_next.unsqueeze(-1), p_next, p_prev)
        t = idx.to(data.dtype) + torch.where(use_next, s_next, -s_prev)
        return Correspondence(idx, t, point, torch.where(use_next, d_next, d_prev))

    if not closed:
        idx = _nearest_sample(data, samples, max_elements)
        x = take(idx)
        return Correspondence(idx, idx.to(data.dtype), x, sqnorm(data - x))

    j = _nearest_segment(data, samples, max_elements)
    point, s = _project_segment(data, take(j), take((j + 1) % M))
    upper = s > 0.5
    idx = torch.where(upper, (j + 1) % M, j)
    t = idx.to(data.dtype) + torch.where(upper, s - 1.0, s)
    return Correspondence(idx, t, point, sqnorm(data - point))
