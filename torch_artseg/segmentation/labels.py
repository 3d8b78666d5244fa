"""Per-pixel part labels from the fitted parts' axes.

Each part is a capsule around its axis segment: from its free end(s) to the
joint(s) it shares with its neighbours (the overlap past a joint that the
models keep for fitting is cut at the joint). An object pixel belongs to the
part of smallest capsule signed distance ``|p - axis| - half_width``, so the
boundary between two parts is the bisector at their joint.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["AxisSegment", "label_pixels"]


class AxisSegment(NamedTuple):
    """A part's capsule: ``start (2,)``, ``end (2,)`` (x, y) pixels and ``half_width`` pixels."""

    part: int
    start: np.ndarray
    end: np.ndarray
    half_width: float


def label_pixels(mask: np.ndarray, segments: Sequence[AxisSegment], *, margin: float = 0.5) -> np.ndarray:
    """Label the pixels of ``mask (H, W) bool`` with the id of the nearest capsule.

    Args:
        mask: the silhouette (it may include an occluder's pixels).
        segments: the parts' capsules.
        margin: mask pixels farther than ``margin`` half-widths outside every capsule
            belong to no part (an occluder, a shadow) and get 0 (default 0.5).

    Returns:
        ``uint8 (H, W)``: 0 outside the mask or the capsules, else a part id (1..255).
    """
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    out = np.zeros(m.shape, dtype=np.uint8)
    if not segments:
        return out
    for s in segments:
        if not 1 <= int(s.part) <= 255:
            raise ValueError(f"part id: expected 1..255, got {s.part}")
    ys, xs = np.nonzero(m)
    p = np.stack([xs, ys], -1).astype(np.float64)
    best = np.full(len(p), np.inf)
    lab = np.zeros(len(p), dtype=np.uint8)
    for s in segments:
        a, b = np.asarray(s.start, float), np.asarray(s.end, float)
        ab = b - a
        t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[:, None] * ab), axis=-1) - float(s.half_width)
        d = d / max(float(s.half_width), 1e-12)  # in half-widths, comparable across parts
        better = d < best
        best[better] = d[better]
        lab[better] = int(s.part)
    lab[best > margin] = 0
    out[ys, xs] = lab
    return out
