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

__all__ = ["AxisSegment", "label_pixels", "capsules"]


class AxisSegment(NamedTuple):
    """A part's capsule: ``start (2,)``, ``end (2,)`` (x, y) pixels and ``half_width`` pixels."""

    part: int
    start: np.ndarray
    end: np.ndarray
    half_width: float


def label_pixels(mask: np.ndarray, segments: Sequence[AxisSegment], *, margin: float = 1.0) -> np.ndarray:
    """Label the pixels of ``mask (H, W) bool`` with the id of the nearest capsule.

    Args:
        mask: the silhouette (it may include an occluder's pixels).
        segments: the parts' capsules.
        margin: mask pixels farther than ``margin`` half-widths outside every capsule
            belong to no part (an occluder, a shadow) and get 0 (default 1.0).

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


def capsules(params, part_ids: Sequence[int], joints: Sequence = ()) -> list[AxisSegment]:
    """The parts' capsules: axis along each model's y between ``-(a2 - a1)`` and
    ``a2 - a1`` (half-width ``a0 a1``), an end that carries a joint cut at the joint.

    Args:
        params: :class:`~torch_artseg.models.part.PartParams` of the parts (2D), batch order
            = ``part_ids``.
        part_ids: the parts' ids.
        joints: ``(joint, x)`` pairs, ``joint`` with ``a``, ``b``, ``side_a``, ``side_b``
            (which end of each part holds it: -1 / +1) and ``x`` its world position ``(2,)``
            (e.g. ``FrameState.joints``).
    """
    R = params.rotation_matrix().detach().cpu().numpy()
    c = params.pose.translation.detach().cpu().numpy()
    hw = (params.shape.a0 * params.shape.a1).detach().cpu().numpy()
    hl = params.half_length().detach().cpu().numpy()
    out = []
    for k, pid in enumerate(part_ids):
        reach = max(float(hl[k] - hw[k]), 0.0)
        ends = {-1: c[k] - reach * R[k][:, 1], 1: c[k] + reach * R[k][:, 1]}
        for j, x in joints:
            x = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, float)[:2]
            if pid == j.a:
                ends[j.side_a] = x
            elif pid == j.b:
                ends[j.side_b] = x
        out.append(AxisSegment(int(pid), ends[-1], ends[1], float(hw[k])))
    return out
