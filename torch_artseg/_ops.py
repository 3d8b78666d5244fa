"""Small vector operations over a tiny last dimension (2 or 3 coordinates).

``x.sum(-1)`` over a last dimension of size 2 or 3 runs a generic reduction
kernel that is an order of magnitude slower on CPU than adding the unbound
coordinates; these helpers do the latter (and keep autograd).
"""

from __future__ import annotations

from torch import Tensor

__all__ = ["dot", "sqnorm", "rotate"]


def dot(a: Tensor, b: Tensor) -> Tensor:
    """``(..., d), (..., d) -> (...)``: sum over the last dimension of ``a * b`` (broadcasting)."""
    out = a[..., 0] * b[..., 0]
    for k in range(1, a.shape[-1]):
        out = out + a[..., k] * b[..., k]
    return out


def sqnorm(a: Tensor) -> Tensor:
    """``(..., d) -> (...)``: squared Euclidean norm over the last dimension."""
    return dot(a, a)


def rotate(R: Tensor, s: Tensor) -> Tensor:
    """``R (B, d, d)`` applied to points ``s (B, N, d)``: ``(B, N, d)`` with ``x_n = R s_n``."""
    out = s[..., 0:1] * R[..., None, :, 0]
    for k in range(1, s.shape[-1]):
        out = out + s[..., k:k + 1] * R[..., None, :, k]
    return out
