"""Declarative input checks shared by the whole package.

Every public function validates its inputs with these helpers and raises a
``ValueError`` (wrong shape, non-finite values, out-of-range parameters) or a
``TypeError`` (wrong type or dtype) whose message names what was expected and
what was received. ``assert`` is never used for input checks.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = [
    "check_tensor",
    "check_shape",
    "check_floating",
    "check_finite",
    "check_same_device_dtype",
    "check_positive",
]


def check_tensor(x: object, name: str) -> Tensor:
    """Raise ``TypeError`` unless ``x`` is a ``torch.Tensor``; return it."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def check_shape(x: Tensor, pattern: Sequence[str | int], name: str) -> None:
    """Check ``x.shape`` against a pattern such as ``("*", "N", 2)``.

    Pattern entries: an ``int`` must match exactly; a ``str`` names a free size
    (any value, ``"N>0"`` style suffixes are not parsed); a leading ``"*"``
    stands for any number of leading batch dimensions (possibly none).
    A tuple entry of ints (e.g. ``(2, 3)``) accepts any of them.
    """
    check_tensor(x, name)
    pat = list(pattern)
    variadic = bool(pat) and pat[0] == "*"
    if variadic:
        pat = pat[1:]
    ok = x.dim() >= len(pat) if variadic else x.dim() == len(pat)
    if ok:
        tail = x.shape[x.dim() - len(pat):] if pat else ()
        for size, want in zip(tail, pat):
            if isinstance(want, int) and size != want:
                ok = False
            elif isinstance(want, tuple) and size not in want:
                ok = False
    if not ok:
        shown = ", ".join(
            "..." if p == "*" else ("|".join(map(str, p)) if isinstance(p, tuple) else str(p))
            for p in pattern
        )
        raise ValueError(f"{name}: expected shape ({shown}), got {tuple(x.shape)}")


def check_floating(x: Tensor, name: str) -> None:
    """Raise ``TypeError`` unless ``x`` has a floating-point dtype."""
    check_tensor(x, name)
    if not x.dtype.is_floating_point:
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")


def check_finite(x: Tensor, name: str) -> None:
    """Raise ``ValueError`` if ``x`` holds NaN or infinite values."""
    if not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name}: expected finite values, got {n_bad} NaN/inf entries")


def check_same_device_dtype(ref: Tensor, others: dict[str, Tensor], ref_name: str) -> None:
    """Raise ``TypeError`` if any tensor differs from ``ref`` in dtype or device."""
    for name, t in others.items():
        if t.dtype != ref.dtype or t.device != ref.device:
            raise TypeError(
                f"{name}: expected dtype {ref.dtype} on {ref.device} like {ref_name}, "
                f"got dtype {t.dtype} on {t.device}"
            )


def check_positive(x: Tensor, name: str, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` unless every entry of ``x`` is > 0 (or >= 0)."""
    bad = (x < 0) if allow_zero else (x <= 0)
    if bool(bad.any()):
        rel = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected values {rel}, got minimum {float(x.min()):.6g}")


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """``torch.broadcast_shapes`` in plain Python (torch's goes through its
    reference implementation, ~100 µs a call, too slow for per-step checks).

    Raises:
        RuntimeError: shapes that do not broadcast (like torch's).
    """
    n = max((len(s) for s in shapes), default=0)
    out = [1] * n
    for s in shapes:
        for i, k in enumerate(s, start=n - len(s)):
            k = int(k)
            if k == out[i] or k == 1:
                continue
            if out[i] != 1:
                raise RuntimeError(f"shapes {[tuple(x) for x in shapes]} do not broadcast")
            out[i] = k
    return torch.Size(out)
