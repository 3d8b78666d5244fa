"""Which of two joined parts is in front where their capsules overlap.

Around a joint the two parts' capsules overlap (each part's round end lies inside the
other part's body). :func:`~torch_artseg.segmentation.labels.label_pixels` splits that
overlap by the nearest surface (the bisector for equal widths), which is what a renderer
that shades each pixel by its nearest link, or a depth buffer over links lying in one
plane, shows. A renderer that draws one link over the other (a painter's order, or links
at different depths) shows the front link's whole round end instead, and a pixel there
belongs to the front part.

The image tells the two apart: a part's shading is a function of the lateral position
across its axis (a cylinder under a distant light). Each part's profile (mean colour in
bins of the lateral coordinate ``s = offset / half-width`` in [-1, 1]) is learnt from
its own pixels beside its centreline (not in its round ends) away from the joints; in
the overlap, the pixels that the nearest rule gives to ``a`` but that lie inside ``b``'s
capsule are explained either by ``a``'s profile (nearest rule) or by ``b``'s (``b`` in
front), and the same the other way round.
:func:`overlap_evidence` measures one frame; :class:`OverlapOrder` adds the evidence up
over the frames and decides per joint: ``b`` in front when ``b``'s profile explains its
disputed pixels clearly better and ``a``'s does not explain its own, else the nearest
rule stays.

Conventions: images ``(H, W, C)`` (any channels, uint8 or float), labels ``(H, W)``
part ids (0 none), (x, y) pixel coordinates from the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from .labels import AxisSegment

__all__ = ["OverlapEvidence", "overlap_evidence", "OverlapOrder", "relabel_front"]


class OverlapEvidence(NamedTuple):
    """One frame's evidence at a joint between parts ``a`` and ``b``.

    ``a_gain`` / ``a_total``: over the pixels the nearest rule gives to ``b`` but that lie
    inside ``a``'s capsule, the sum of ``e_b - e_a`` / of ``e_b + e_a`` (``e_k`` the
    squared colour residual of part ``k``'s shading profile): ``a_gain / a_total`` near 1
    means ``a`` is drawn there (``a`` in front), near -1 that ``b`` is. ``a_pixels``: how
    many pixels. ``b_*`` the same the other way round. All zero when a profile could not
    be learnt (too few pixels of a part away from the joints)."""

    a_gain: float
    a_total: float
    a_pixels: int
    b_gain: float
    b_total: float
    b_pixels: int


_NONE = OverlapEvidence(0.0, 0.0, 0, 0.0, 0.0, 0)


def _window(segs: Sequence[AxisSegment], shape: tuple[int, int], pad: float) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` (inclusive) holding the capsules ``segs`` grown by ``pad`` px."""
    h, w = shape
    lo = np.min([s.vertices().min(0) - s.vertex_widths().max() for s in segs], 0) - pad
    hi = np.max([s.vertices().max(0) + s.vertex_widths().max() for s in segs], 0) + pad
    x0, y0 = np.clip(np.floor(lo), 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(np.ceil(hi), 0, [w - 1, h - 1]).astype(int)
    if x1 < x0 or y1 < y0 or hi[0] < 0 or hi[1] < 0 or lo[0] > w - 1 or lo[1] > h - 1:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def _around(point: np.ndarray, reach: float, shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` (inclusive) of the pixels within ``reach`` px of ``point (2,)``
    in x and y, clipped to an image of ``shape (H, W)``; None when none is in it."""
    h, w = shape
    x0, y0 = max(int(np.floor(point[0] - reach)), 0), max(int(np.floor(point[1] - reach)), 0)
    x1, y1 = min(int(np.ceil(point[0] + reach)), w - 1), min(int(np.ceil(point[1] + reach)), h - 1)
    return None if x1 < x0 or y1 < y0 else (x0, y0, x1, y1)


def _joint_reach(a: AxisSegment, b: AxisSegment) -> float:
    """The neighbourhood of a joint where the two parts' capsules may overlap: twice the
    larger half-width, and a pixel."""
    return 2.0 * float(max(a.vertex_widths().max(), b.vertex_widths().max())) + 1.0


def _axis_coords(seg: AxisSegment, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance ``sd`` to ``seg``'s capsule, lateral coordinate ``s`` (the offset
    from the nearest centreline piece's line over the half-width there, unclipped) and
    ``body`` (the nearest centreline point is not one of its two ends: the point lies
    beside the centreline, not in a round end) of the points ``(px, py)`` (broadcasting
    arrays)."""
    v, r = seg.vertices(), seg.vertex_widths()
    sd = np.full(np.broadcast(px, py).shape, np.inf)
    s = np.zeros_like(sd)
    body = np.zeros(sd.shape, bool)
    last = len(v) - 2
    for k in range(len(v) - 1):
        a, b = v[k], v[k + 1]
        abx, aby = float(b[0] - a[0]), float(b[1] - a[1])
        ln = max(float(np.hypot(abx, aby)), 1e-12)
        qx, qy = px - float(a[0]), py - float(a[1])
        u = (qx * abx + qy * aby) / (ln * ln)
        t = np.clip(u, 0.0, 1.0)
        wk = np.maximum(r[k] + t * (r[k + 1] - r[k]), 1e-6)
        d = np.hypot(qx - t * abx, qy - t * aby) - wk
        lat = (qy * abx - qx * aby) / ln / wk  # left of the direction a -> b is positive
        nearer = d < sd
        sd = np.where(nearer, d, sd)
        s = np.where(nearer, lat, s)
        inner = np.ones(sd.shape, bool)
        if k == 0:
            inner &= u > 0.0
        if k == last:
            inner &= u < 1.0
        body = np.where(nearer, inner, body)
    return sd, s, body


def _profile(img: np.ndarray, s: np.ndarray, bins: int) -> np.ndarray | None:
    """``(bins, C)`` mean colour of the pixels ``img (N, C)`` in bins of ``s (N,)`` over
    [-1, 1]; bins with fewer than 2 pixels are interpolated from their neighbours. None
    when fewer than half of the bins have pixels."""
    idx = np.clip(((s + 1.0) * 0.5 * bins).astype(int), 0, bins - 1)
    n = np.bincount(idx, minlength=bins)
    ok = n >= 2
    if ok.sum() * 2 < bins:
        return None
    prof = np.stack([np.bincount(idx, img[:, c], minlength=bins) for c in range(img.shape[1])], -1)
    prof = prof / np.maximum(n, 1)[:, None]
    centres = np.arange(bins, dtype=np.float64)
    for c in range(prof.shape[1]):
        prof[:, c] = np.interp(centres, centres[ok], prof[ok, c])
    return prof


def _residual(img: np.ndarray, s: np.ndarray, prof: np.ndarray) -> np.ndarray:
    bins = prof.shape[0]
    idx = np.clip(((np.clip(s, -1.0, 1.0) + 1.0) * 0.5 * bins).astype(int), 0, bins - 1)
    return ((img - prof[idx]) ** 2).sum(-1)


def overlap_evidence(image: np.ndarray, labels: np.ndarray, seg_a: AxisSegment, seg_b: AxisSegment,
                     joints: Sequence[np.ndarray], *, segments: Sequence[AxisSegment] = (), bins: int = 12,
                     core: float = 0.3, inset: float = 1.0, stride: int = 2,
                     body_only: bool = True) -> OverlapEvidence:
    """One frame's evidence on which of the joined parts ``seg_a``, ``seg_b`` is in front
    where their capsules overlap (see the module's docstring).

    Args:
        image: ``(H, W, C)`` or ``(H, W)`` the frame (uint8 or float).
        labels: ``(H, W)`` the nearest-part labels (:func:`label_pixels`), ids as the
            segments' ``part``.
        seg_a, seg_b: the two parts' capsules.
        joints: the points ``(2,)`` (x, y) of every joint of the frame, the one between
            ``a`` and ``b`` first. A part's profile is learnt from its pixels farther than
            its half-width plus a pixel from each joint (not its round ends).
        segments: every part's capsule in the frame (may include ``seg_a``, ``seg_b``): a
            profile pixel lies inside no other part's capsule (default: only the two).
        bins: lateral bins of a profile (default 12).
        core: a disputed pixel lies deeper than ``core`` times the claiming part's
            half-width inside its capsule: an error of the fitted widths or joint moves
            the capsule's rim, and the pixels just inside it may be the other part's
            (default 0.3).
        inset: a profile pixel lies this many px inside its capsule (default 1.0).
        stride: the profiles are learnt on every ``stride``-th pixel in x and y (default 2).
        body_only: a disputed pixel lies beside the centreline of the part the nearest
            rule gives it to, not in that part's round end (default True): a renderer
            that shades each pixel by its nearest link shades a round end as a sphere,
            which no lateral profile explains. Profiles are learnt beside the
            centrelines only, always.
    """
    img = np.asarray(image)
    lab = np.asarray(labels)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or lab.ndim != 2 or img.shape[:2] != lab.shape:
        raise ValueError(f"image (H, W, C) and labels (H, W) of one size expected, got {img.shape} and {lab.shape}")
    if len(joints) == 0:
        raise ValueError("joints: expected at least the joint between the two parts")
    scale = 1.0 / 255.0 if img.dtype == np.uint8 else 1.0
    win = _window([seg_a, seg_b], lab.shape, 1.0)
    if win is None:
        return _NONE
    x0, y0, x1, y1 = win
    # profiles, on a coarse grid
    pts = [np.asarray(j, float).reshape(-1)[:2] for j in joints]
    others = {int(s.part): s for s in segments}
    others.update({int(seg_a.part): seg_a, int(seg_b.part): seg_b})
    gy, gx = np.mgrid[y0:y1 + 1:stride, x0:x1 + 1:stride]
    gx, gy = gx.astype(np.float64), gy.astype(np.float64)
    coarse = {pid: _axis_coords(seg, gx, gy) for pid, seg in others.items()}
    lab_c = lab[y0:y1 + 1:stride, x0:x1 + 1:stride]
    profs = []
    for seg in (seg_a, seg_b):
        sd, s, body = coarse[int(seg.part)]
        sel = (lab_c == seg.part) & (sd < -inset) & body
        for pid, (sd_o, _, _) in coarse.items():
            if pid != seg.part:
                sel &= sd_o > inset
        reach_own = float(seg.vertex_widths().max()) + 1.0
        for p in pts:
            sel &= np.hypot(gx - p[0], gy - p[1]) > reach_own
        if sel.sum() < 2 * bins:
            return _NONE
        prof = _profile(img[y0:y1 + 1:stride, x0:x1 + 1:stride][sel].astype(np.float64) * scale, s[sel], bins)
        if prof is None:
            return _NONE
        profs.append(prof)
    # the disputed pixels, in the joint's neighbourhood at full resolution
    near = _around(pts[0], _joint_reach(seg_a, seg_b), lab.shape)
    if near is None:
        return _NONE
    jx0, jy0, jx1, jy1 = near
    gy, gx = np.mgrid[jy0:jy1 + 1, jx0:jx1 + 1].astype(np.float64)
    sd_a, s_a, body_a = _axis_coords(seg_a, gx, gy)
    sd_b, s_b, body_b = _axis_coords(seg_b, gx, gy)
    lw = lab[jy0:jy1 + 1, jx0:jx1 + 1]
    iw = img[jy0:jy1 + 1, jx0:jx1 + 1].astype(np.float64) * scale
    out = []
    for mine, other, sd_mine, prof_mine, prof_other, s_mine, s_other, body_other in (
            (seg_a, seg_b, sd_a, profs[0], profs[1], s_a, s_b, body_b),
            (seg_b, seg_a, sd_b, profs[1], profs[0], s_b, s_a, body_a)):
        depth = max(0.5, core * float(mine.vertex_widths().max()))
        d = (lw == other.part) & (sd_mine < -depth)
        if body_only:
            d &= body_other
        if not d.any():
            out += [0.0, 0.0, 0]
            continue
        e_mine = _residual(iw[d], s_mine[d], prof_mine)
        e_other = _residual(iw[d], s_other[d], prof_other)
        out += [float((e_other - e_mine).sum()), float((e_other + e_mine).sum()), int(d.sum())]
    return OverlapEvidence(*out)


def relabel_front(labels: np.ndarray, mask: np.ndarray, front: AxisSegment, back: AxisSegment,
                  joint: np.ndarray) -> np.ndarray:
    """``labels (H, W)`` with the pixels of ``mask (H, W)`` labelled ``back.part`` that lie
    inside ``front``'s capsule near ``joint (2,)`` (within twice the larger half-width)
    given to ``front.part``: ``front`` drawn over ``back`` at their joint. A new array."""
    out = np.array(labels, copy=True)
    near = _around(np.asarray(joint, float).reshape(-1)[:2], _joint_reach(front, back), out.shape)
    if near is None:
        return out
    x0, y0, x1, y1 = near
    gy, gx = np.mgrid[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
    sd, _, _ = _axis_coords(front, gx, gy)
    win = out[y0:y1 + 1, x0:x1 + 1]
    take = (win == back.part) & (sd <= 0.0) & np.asarray(mask, bool)[y0:y1 + 1, x0:x1 + 1]
    win[take] = front.part
    return out


@dataclass
class _Claim:
    """One part's claim to be in front at a joint, summed over frames: the gain and total
    of :class:`OverlapEvidence` on its disputed pixels, their number and area (in the
    narrower part's half-width squared), the frames with such pixels and those of them
    with a positive gain."""

    gain: float = 0.0
    total: float = 0.0
    pixels: int = 0
    area: float = 0.0
    frames: int = 0
    agreeing: int = 0

    def add(self, gain: float, total: float, pixels: int, w2: float) -> None:
        self.gain += gain
        self.total += total
        self.pixels += pixels
        self.area += pixels / w2
        self.frames += pixels > 0
        self.agreeing += gain > 0

    @property
    def ratio(self) -> float:
        return self.gain / self.total if self.total > 0 else 0.0


@dataclass(kw_only=True)
class OverlapOrder:
    """The evidence of :func:`overlap_evidence` added up over frames per joint (pair of
    part ids), and the decision it supports.

    Args:
        min_ratio: a part is taken to be in front when the summed gain over the summed
            total of its disputed pixels exceeds this (default 0.1), the other part's
            ratio is below 0 (its own disputed pixels are not its shading) and
            ``min_agreement`` of the frames with such pixels showed a gain.
        min_pixels: and at least this many of its disputed pixels were seen, in units of
            the narrower part's half-width squared (default 2.0, i.e. about two thirds of
            a round end's area, summed over the frames).
        min_agreement: the fraction of those frames whose own gain is positive (default
            0.8): a front part's shading explains its disputed pixels frame after frame,
            an accident of the fit now and then.
        bins: lateral bins of a shading profile (default 12).
    """

    min_ratio: float = 0.1
    min_pixels: float = 2.0
    min_agreement: float = 0.8
    bins: int = 12
    _tally: dict = field(default_factory=dict, repr=False)  # (claimant, other) -> _Claim

    def __post_init__(self) -> None:
        if not (np.isfinite(self.min_ratio) and 0.0 <= self.min_ratio < 1.0):
            raise ValueError(f"min_ratio: expected a number in [0, 1), got {self.min_ratio!r}")
        if not (np.isfinite(self.min_agreement) and 0.0 <= self.min_agreement <= 1.0):
            raise ValueError(f"min_agreement: expected a number in [0, 1], got {self.min_agreement!r}")
        if not (np.isfinite(self.min_pixels) and self.min_pixels >= 0.0):
            raise ValueError(f"min_pixels: expected a finite number >= 0, got {self.min_pixels!r}")
        if int(self.bins) != self.bins or self.bins < 2:
            raise ValueError(f"bins: expected an integer >= 2, got {self.bins!r}")

    def update(self, image: np.ndarray, labels: np.ndarray, segments: Sequence[AxisSegment],
               joints: Sequence[tuple[int, int, np.ndarray]], *, exclude: np.ndarray | None = None) -> None:
        """Add one frame's evidence at each joint ``(a, b, point (2,))`` whose parts are
        among ``segments``.

        ``exclude``: optional ``bool (H, W)``, pixels that must not enter the evidence (an
        occluder's and its surroundings, whose colours are not the parts' shading): they
        are taken for no part's, and a joint with one within twice the larger half-width
        and a pixel of it (a disc of :func:`relabel_front`'s reach) learns nothing this
        frame.
        """
        by_id = {int(s.part): s for s in segments}
        pts = [np.asarray(p, float).reshape(-1)[:2] for _, _, p in joints]
        ex = None if exclude is None else np.asarray(exclude, bool)
        if ex is not None:
            if ex.shape != np.shape(labels):
                raise ValueError(f"exclude: expected the labels' shape {np.shape(labels)}, got {ex.shape}")
            if ex.any():
                labels = np.where(ex, 0, labels)
                ex_y, ex_x = np.nonzero(ex)
            else:
                ex = None
        for i, (a, b, _) in enumerate(joints):
            if a not in by_id or b not in by_id:
                continue
            if ex is not None and float(np.hypot(ex_x - pts[i][0], ex_y - pts[i][1]).min()) \
                    <= _joint_reach(by_id[a], by_id[b]):
                continue
            others = [pts[i]] + [p for k, p in enumerate(pts) if k != i]
            ev = overlap_evidence(image, labels, by_id[a], by_id[b], others, segments=segments, bins=self.bins)
            w2 = max(float(min(by_id[a].vertex_widths().max(), by_id[b].vertex_widths().max())) ** 2, 1.0)
            for key, (gain, total, pixels) in (((a, b), ev[:3]), ((b, a), ev[3:])):
                self._tally.setdefault(key, _Claim()).add(gain, total, pixels, w2)

    def evidence(self, a: int, b: int) -> OverlapEvidence:
        """The summed evidence at the joint of parts ``a`` and ``b`` (as ``a``, ``b``)."""
        ca, cb = self._tally.get((a, b), _Claim()), self._tally.get((b, a), _Claim())
        return OverlapEvidence(ca.gain, ca.total, ca.pixels, cb.gain, cb.total, cb.pixels)

    def front(self, a: int, b: int) -> int | None:
        """The part (``a`` or ``b``) in front at their joint, or None (nearest rule)."""
        ca, cb = self._tally.get((a, b), _Claim()), self._tally.get((b, a), _Claim())
        for part, mine, other in ((b, cb, ca), (a, ca, cb)):
            if mine.area >= self.min_pixels and mine.ratio > self.min_ratio and other.ratio < 0.0 \
                    and mine.agreeing >= self.min_agreement * mine.frames:
                return part
        return None

    def apply(self, labels: np.ndarray, mask: np.ndarray, segments: Sequence[AxisSegment],
              joints: Sequence[tuple[int, int, np.ndarray]]) -> np.ndarray:
        """``labels`` with each joint whose front part is decided drawn in that order
        (:func:`relabel_front`); ``labels`` itself when none is."""
        by_id = {int(s.part): s for s in segments}
        out = labels
        for a, b, p in joints:
            if a not in by_id or b not in by_id:
                continue
            f = self.front(a, b)
            if f is None:
                continue
            back = b if f == a else a
            out = relabel_front(out, mask, by_id[f], by_id[back], p)
        return out
