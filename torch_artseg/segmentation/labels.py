"""Per-pixel part labels from the fitted parts' axes.

Each part is a (bent) capsule around its centreline: the model's y axis through
its global deformations, from its free end(s) to the joint(s) it shares with
its neighbours (the overlap past a joint that the models keep for fitting is
cut at the joint), of the model's half-width, tapered along the axis like the
model. An object pixel belongs to the part of smallest signed distance
``|p - axis| - w`` in pixels (``w`` the half-width at the axis point nearest to
``p``): the part whose surface is nearest, as a renderer that draws each link's
own shape labels its pixels. For two parts of equal widths the boundary at their
joint is the bisector; :mod:`~torch_artseg.segmentation.overlap` decides from the
image when one part is drawn over the other there instead. (Before session 12 the
distance was measured in each part's half-widths, which gave the thinner of two
unequal parts too few pixels.)
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["AxisSegment", "label_pixels", "capsules"]


class AxisSegment(NamedTuple):
    """A part's capsule: centreline from ``start (2,)`` to ``end (2,)`` through the optional
    interior vertices ``inner (K, 2)`` (x, y pixels), and ``half_width`` pixels; optional
    ``widths (K + 2,)``: the half-width at each centreline vertex (a tapered part; linear
    in between), else ``half_width`` everywhere."""

    part: int
    start: np.ndarray
    end: np.ndarray
    half_width: float
    inner: np.ndarray | None = None
    widths: np.ndarray | None = None

    def vertices(self) -> np.ndarray:
        """``(K + 2, 2)`` the centreline polyline."""
        mid = np.zeros((0, 2)) if self.inner is None else np.asarray(self.inner, float).reshape(-1, 2)
        return np.concatenate([np.asarray(self.start, float)[None], mid, np.asarray(self.end, float)[None]])

    def vertex_widths(self) -> np.ndarray:
        """``(K + 2,)`` the half-width at each centreline vertex."""
        n = 2 if self.inner is None else 2 + np.asarray(self.inner).reshape(-1, 2).shape[0]
        if self.widths is None:
            return np.full(n, float(self.half_width))
        w = np.asarray(self.widths, float).reshape(-1)
        if w.shape[0] != n:
            raise ValueError(f"widths: expected {n} half-widths (one per centreline vertex), got {w.shape[0]}")
        return w


def label_pixels(mask: np.ndarray, segments: Sequence[AxisSegment], *, margin: float = 1.0,
                 fill: bool = False) -> np.ndarray:
    """Label the pixels of ``mask (H, W) bool`` with the id of the nearest capsule.

    Args:
        mask: the silhouette (it may include an occluder's pixels).
        segments: the parts' capsules.
        margin: a part cannot take a pixel farther than ``margin`` of its half-widths
            outside its capsule; mask pixels that no part can take belong to none (an
            occluder, a shadow) and get 0 (default 1.0).
        fill: also label the pixels inside a capsule that the mask misses (a
            low-contrast edge the silhouette lost); leave False where the mask was
            cut by an occluder, whose pixels must stay 0 (default False).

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
    if np.isfinite(margin):
        return _label_windows(m, segments, float(margin), fill, out)
    if fill:
        h, w = m.shape
        lo, hi = _capsule_bounds(segments, np.full(2, np.inf), np.full(2, -np.inf))
        x0, y0 = np.clip(np.floor(lo), 0, [w - 1, h - 1]).astype(int)
        x1, y1 = np.clip(np.ceil(hi), 0, [w - 1, h - 1]).astype(int)
        box = np.zeros_like(m)
        box[y0:y1 + 1, x0:x1 + 1] = True
        ys, xs = np.nonzero(m | box)
    else:
        ys, xs = np.nonzero(m)
    inside_mask = m[ys, xs]
    p = np.stack([xs, ys], -1).astype(np.float64)
    best = np.full(len(p), np.inf)
    lab = np.zeros(len(p), dtype=np.uint8)
    px, py = p[:, 0], p[:, 1]
    for s in segments:
        v, r = s.vertices(), s.vertex_widths()
        sd = np.full(len(p), np.inf)
        for k in range(len(v) - 1):
            np.minimum(sd, _segment_sd(px, py, v[k], v[k + 1], r[k], r[k + 1]), out=sd)
        better = sd < best
        best[better] = sd[better]
        lab[better] = int(s.part)
    if fill:
        lab[~inside_mask & (best > 0.0)] = 0  # outside the mask: only the capsules' interior
    out[ys, xs] = lab
    return out


def _capsule_bounds(segments: Sequence[AxisSegment], lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` (x, y) grown to hold every capsule, with a pixel of room."""
    for s in segments:
        v = s.vertices()
        lo = np.minimum(lo, v.min(0) - s.half_width - 1)
        hi = np.maximum(hi, v.max(0) + s.half_width + 1)
    return lo, hi


def _segment_sd(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    """Signed distance (px) of the points ``(px, py)`` (broadcasting arrays) to the capsule
    around the segment ``a b`` of half-widths ``ra`` at ``a`` and ``rb`` at ``b``: the
    distance to the nearest point of the segment minus the half-width there."""
    abx, aby = float(b[0] - a[0]), float(b[1] - a[1])
    qx, qy = px - float(a[0]), py - float(a[1])
    t = np.clip((qx * abx + qy * aby) * (1.0 / max(abx * abx + aby * aby, 1e-12)), 0.0, 1.0)
    dx, dy = qx - t * abx, qy - t * aby
    return np.sqrt(dx * dx + dy * dy) - (ra + t * (rb - ra))


def _label_windows(m: np.ndarray, segments: Sequence[AxisSegment], margin: float, fill: bool,
                   out: np.ndarray) -> np.ndarray:
    """:func:`label_pixels` for a finite margin: a pixel farther than ``margin``
    half-widths outside a capsule cannot take its label, so each axis segment is
    measured only in its own window of the image (the labels are the same)."""
    h, w = m.shape
    ys, xs = np.nonzero(m)
    if len(ys) == 0 and not fill:
        return out
    lo = np.array([xs.min(), ys.min()], float) if len(ys) else np.full(2, np.inf)
    hi = np.array([xs.max(), ys.max()], float) if len(ys) else np.full(2, -np.inf)
    if fill:
        lo, hi = _capsule_bounds(segments, lo, hi)
    x0, y0 = np.clip(np.floor(lo), 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(hi), 0, [w - 1, h - 1]).astype(int)
    gx = np.arange(x0, x1 + 1, dtype=np.float64)[None, :]
    gy = np.arange(y0, y1 + 1, dtype=np.float64)[:, None]
    best = np.full((y1 - y0 + 1, x1 - x0 + 1), np.inf)
    lab = np.zeros(best.shape, dtype=np.uint8)
    for s in segments:
        v, r = s.vertices(), s.vertex_widths()
        hw = float(s.half_width)
        reach = margin * hw + float(r.max()) + 1.0
        sd = np.full(best.shape, np.inf)
        for k in range(len(v) - 1):
            a, b = v[k], v[k + 1]
            wx0 = max(int(np.floor(min(a[0], b[0]) - reach)) - x0, 0)
            wx1 = min(int(np.ceil(max(a[0], b[0]) + reach)) - x0 + 1, best.shape[1])
            wy0 = max(int(np.floor(min(a[1], b[1]) - reach)) - y0, 0)
            wy1 = min(int(np.ceil(max(a[1], b[1]) + reach)) - y0 + 1, best.shape[0])
            if wx0 >= wx1 or wy0 >= wy1:
                continue
            win = (slice(wy0, wy1), slice(wx0, wx1))
            np.minimum(sd[win], _segment_sd(gx[:, wx0:wx1], gy[wy0:wy1], a, b, r[k], r[k + 1]), out=sd[win])
        # a capsule farther than the margin (in its half-widths) cannot take the pixel
        better = (sd < best) & (sd <= margin * hw)
        best[better] = sd[better]
        lab[better] = int(s.part)
    inside = m[y0:y1 + 1, x0:x1 + 1]
    if fill:
        lab[~inside & (best > 0.0)] = 0  # outside the mask: only the capsules' interior
    else:
        lab[~inside] = 0
    out[y0:y1 + 1, x0:x1 + 1] = lab
    return out


def capsules(params, part_ids: Sequence[int], joints: Sequence = (), *, n_axis: int = 9) -> list[AxisSegment]:
    """The parts' capsules: axis along each model's y between ``-(a2 - a1)`` and
    ``a2 - a1`` (half-width ``a0 a1``), an end that carries a joint cut at the joint.

    Args:
        params: :class:`~torch_artseg.models.part.PartParams` of the parts (2D), batch order
            = ``part_ids``.
        part_ids: the parts' ids.
        joints: ``(joint, x)`` pairs, ``joint`` with ``a``, ``b``, ``side_a``, ``side_b``
            (which end of each part holds it: -1 / +1) and ``x`` its world position ``(2,)``
            (e.g. ``FrameState.joints``).
        n_axis: vertices of each centreline polyline (through the bending; default 9).
    """
    import torch

    from ..geometry.deformations import piecewise_bend

    with torch.no_grad():
        hw_t = params.half_width()
        reach = (params.half_length() - hw_t).clamp_min(0.0)
        s = torch.linspace(-1.0, 1.0, n_axis, dtype=reach.dtype, device=reach.device)
        y = reach.unsqueeze(-1) * s  # (B, n) along the undeformed axis
        axis = torch.stack([torch.zeros_like(y), y], -1)
        g = params.deformation
        bent = piecewise_bend(axis, g.b0, g.b1, g.b2)
        R = params.rotation_matrix()
        world = params.pose.translation.unsqueeze(1) + (bent.unsqueeze(-2) * R.unsqueeze(1)).sum(-1)
        # the half-width along the axis, tapered like the model's cross-section
        widths = hw_t.unsqueeze(-1) * (1.0 + g.taper.unsqueeze(-1) * y / params.half_length().unsqueeze(-1))
    world = world.detach().cpu().numpy()
    hw = hw_t.detach().cpu().numpy()
    widths = widths.clamp_min(0.0).detach().cpu().numpy()
    out = []
    for k, pid in enumerate(part_ids):
        ends = {-1: world[k, 0], 1: world[k, -1]}
        for j, x in joints:
            x = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, float)[:2]
            if pid == j.a:
                ends[j.side_a] = x
            elif pid == j.b:
                ends[j.side_b] = x
        out.append(AxisSegment(int(pid), ends[-1], ends[1], float(hw[k]), world[k, 1:-1], widths[k]))
    return out
