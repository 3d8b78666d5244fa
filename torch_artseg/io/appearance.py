"""The object's colour model: tells the object's pixels from an occluder's inside a silhouette.

The silhouette of :mod:`~torch_artseg.io.silhouette` is everything that differs from
the background, so an occluder in front of the object joins it. The object's colour
(mean and covariance in RGB, shading included) is learnt from the pixels labelled as
parts in earlier frames (:meth:`ColourModel.update`); silhouette pixels far from it in
Mahalanobis distance, that is in units of the model's own spread, are *foreign*.

:meth:`ColourModel.foreign` is the per-frame test: the foreign pixels of a silhouette,
grouped into blobs, and their area relative to the object's. Two things are not
foreign although their colour is off the model:

- the silhouette's rim: within ``band`` px of the background its pixels mix the object's
  colour with the (possibly shadowed) background's, so there a pixel whose colour is a
  non-negative combination ``v * object_mean + u * background`` (``0 <= u <= 1``) within
  the threshold is the object's edge, not an occluder (without a background image the
  rim is not tested at all);
- isolated pixels (noise, thin rims): the foreign pixels are opened by a 3x3 disc and
  blobs smaller than ``min_blob`` of the object's area are dropped;
- the object's own highlights, where the caller says where the object is expected
  (``expected``: e.g. the parts' outlines in the last frame): a blob inside it whose
  colours are the object's mean colour lit and brightened towards white, as a sensor
  clips them (:meth:`ColourModel.highlight_distance`). A link that turns its side to
  the light shows a highlight its colour model never learnt; without this rule it was
  taken for an occluder for the rest of the sequence.

A blob inside the object's connected component is in front of the object: it is grown
over the rest of its own object (connected pixels nearer a shade of the blob's colour than
the object's model: an occluder's shaded side may come close to the object's colour; as
far as ``reach`` times the blob's size, and beyond that where the object is not
``expected``) and cut out. A blob in another component is beside the object: that component is dropped.

:class:`OcclusionDetector` switches the occlusion flag on and off from the relative area
of the blobs in front, with hysteresis, and returns the silhouette with them cut out.

Colours are RGB in ``[0, 1]`` (uint8 frames are divided by 255). Nothing here prints or
draws random numbers.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from .silhouette import largest_component

__all__ = ["ColourModel", "ForeignPixels", "OcclusionDetector", "OcclusionState"]

_DISC3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
#: A colour with a channel at or above this (of 1) is clipped by the sensor: a highlight
#: there leaves the dichromatic cone, so the cone test neither learns from nor tests it.
_CLIPPED = 0.97


def _check_frame_mask(frame: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    frame = np.asarray(frame)
    mask = np.asarray(mask)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame: expected an RGB image (H, W, 3), got shape {frame.shape}")
    if mask.shape != frame.shape[:2]:
        raise ValueError(f"mask: expected shape {frame.shape[:2]} (the frame's H, W), got {mask.shape}")
    return frame, mask.astype(bool)


def _as_unit(px: np.ndarray) -> np.ndarray:
    """Colours as float64 in [0, 1] (uint8 divided by 255, floats kept)."""
    if px.dtype == np.uint8:
        return px.astype(np.float64) / 255.0
    return px.astype(np.float64)


class ForeignPixels(NamedTuple):
    """Result of :meth:`ColourModel.foreign`.

    Attributes:
        pixels: ``bool (H, W)``, the pixels of the foreign blobs inside the object's
            connected component of the silhouette, grown over their own rims (the
            pixels to remove); all False when there is none.
        fraction: their blobs' total area divided by the object's area (the object's
            component without the foreign pixels): 0 when there is none.
        blobs: number of foreign blobs counted in ``fraction``.
        separate: ``bool (H, W)``, the silhouette's other connected components that hold
            a foreign blob (something beside the object, not in front of it).
        beside: the area of the foreign blobs in those components relative to the
            object's area.
    """

    pixels: np.ndarray
    fraction: float
    blobs: int
    separate: np.ndarray
    beside: float


class ColourModel:
    """Running Gaussian model of the object's RGB colour, and the foreign-colour test.

    Args (all keyword-only):
        rate: weight of each new frame in the running mean/covariance (default 0.3).
        threshold: squared Mahalanobis distance above which a pixel is not the object
            (default 50, i.e. about 7 standard deviations of the model: far in the tail of
            chi-square with 3 dof, so shading and noise stay in).
        min_pixels: pixels needed to (re)estimate the model (default 50).
        band: width in px of the silhouette's rim where a pixel may mix the object's and
            the background's colours (default 4.0; covers the optics' blur and the
            segmenter's faint-edge growth). The model is learnt from labelled pixels
            deeper than ``band / 2`` inside the silhouette.
        min_blob: smallest foreign blob counted, as a fraction of the object's area
            (default 0.002).
        reach: how far a foreign blob is grown over the rest of its object (the
            occluder's shaded side, whose colour may come close to the object's), in
            units of the blob's equivalent radius ``sqrt(area / pi)`` (default 1.0; at
            least ``band`` px).
        cone: a pixel is also foreign when its colour lies off the object's dichromatic cone
            (the colours ``a * body + b * white``, ``a, b >= 0``: the body colour shaded, plus
            a white illuminant's highlight; ``body`` the direction of the object's median
            colour) by more than ``cone`` times the 90th percentile of the object's own
            distances to it (and at least 3 grey levels; colours with a clipped channel,
            >= 0.97, are neither learnt nor tested), and its squared Mahalanobis
            distance exceeds ``cone_floor`` (default 4.0; None: the Gaussian test only).
            Highlights stretch the Gaussian from the body colour to white: a yellow
            occluder on a blue, highlighted link lay at squared distances 14-55
            (threshold 50), and was taken for the object.
        cone_floor: the squared Mahalanobis distance a pixel must exceed before the cone
            test applies (default 10.0): the object's own common colours are never foreign.
        min_shade: the darkest shade of a blob's colour that its growth takes for the
            occluder's shaded side, as a fraction of its median colour (default 0.2). With 0
            (until session 13) the shade line ran through black, and a dark object's pixels
            next to the occluder were nearer it than the object's model: the occluded arm
            lost a 2-3 px band along the occluder (its labels on the occluded frames 0.93
            -> 0.96 with 0.2).
        highlight: with ``expected`` given to :meth:`foreign`, a foreign blob of which at
            least ``highlight_inside`` (default 0.9) of the pixels lie in ``expected`` and
            within ``highlight`` times the model's noise (the square root of its
            covariance's least eigenvalue; at least 3 grey levels) of the object's
            highlight colours (:meth:`highlight_distance`) is the object's own highlight,
            not foreign (default 3.0; None: no such rule). On a blue link of the second
            renderer whose side turned to the light, the highlight's colours lay within
            1.5 grey levels of them, a grey at 35 and other hues at 60 or more, with a
            tolerance of 19.
        min_body: the least multiple of the mean colour in a highlight's colour (default
            0.5): a highlight lies on the lit side of a part, and a grey has no body colour.
        highlight_inside: see ``highlight``.
    """

    def __init__(self, *, rate: float = 0.3, threshold: float = 50.0, min_pixels: int = 50,
                 band: float = 4.0, min_blob: float = 0.002, reach: float = 1.0,
                 min_shade: float = 0.2, cone: float | None = 4.0, cone_floor: float = 10.0,
                 highlight: float | None = 3.0, min_body: float = 0.5, highlight_inside: float = 0.9) -> None:
        if not 0 < rate <= 1:
            raise ValueError(f"rate: expected in (0, 1], got {rate}")
        if not (np.isfinite(threshold) and threshold > 0):
            raise ValueError(f"threshold: expected a squared Mahalanobis distance > 0, got {threshold}")
        if not (isinstance(min_pixels, (int, np.integer)) and min_pixels >= 4):
            raise ValueError(f"min_pixels: expected an int >= 4, got {min_pixels!r}")
        if not (np.isfinite(band) and band >= 0):
            raise ValueError(f"band: expected a width in px >= 0, got {band}")
        if not 0 <= min_blob < 1:
            raise ValueError(f"min_blob: expected a fraction of the object's area in [0, 1), got {min_blob}")
        self.rate, self.threshold, self.min_pixels = float(rate), float(threshold), int(min_pixels)
        if not (np.isfinite(reach) and reach >= 0):
            raise ValueError(f"reach: expected a multiple of the blob's radius >= 0, got {reach}")
        self.band, self.min_blob, self.reach = float(band), float(min_blob), float(reach)
        if not 0 <= min_shade < 1:
            raise ValueError(f"min_shade: expected a fraction of the blob's colour in [0, 1), got {min_shade}")
        self.min_shade = float(min_shade)
        if cone is not None and not (np.isfinite(cone) and cone > 0):
            raise ValueError(f"cone: expected None or a factor > 0, got {cone}")
        if not (np.isfinite(cone_floor) and cone_floor >= 0):
            raise ValueError(f"cone_floor: expected a squared Mahalanobis distance >= 0, got {cone_floor}")
        self.cone = None if cone is None else float(cone)
        self.cone_floor = float(cone_floor)
        if highlight is not None and not (np.isfinite(highlight) and highlight > 0):
            raise ValueError(f"highlight: expected None or a factor > 0, got {highlight}")
        if not (np.isfinite(min_body) and min_body > 0):
            raise ValueError(f"min_body: expected a multiple of the mean colour > 0, got {min_body}")
        if not 0 < highlight_inside <= 1:
            raise ValueError(f"highlight_inside: expected a fraction in (0, 1], got {highlight_inside}")
        self.highlight = None if highlight is None else float(highlight)
        self.min_body, self.highlight_inside = float(min_body), float(highlight_inside)
        self.body: np.ndarray | None = None  # (3,) unit direction of the body colour
        self.cone_spread: float | None = None  # the object's own 90th-percentile distance to its cone
        self.mean: np.ndarray | None = None  # (3,)
        self.cov: np.ndarray | None = None  # (3, 3)
        self._icov: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        """True once the model has been learnt from a frame."""
        return self.mean is not None

    def reset(self) -> None:
        """Forget the learnt colour."""
        self.mean = self.cov = self._icov = None
        self.body = self.cone_spread = None

    # ------------------------------------------------------------------ learning

    def update(self, frame: np.ndarray, object_pixels: np.ndarray, *, interior: bool = True) -> bool:
        """Learn from ``frame (H, W, 3)`` (uint8, or float in [0, 1]) at ``object_pixels (H, W) bool``.

        Args:
            frame: the frame.
            object_pixels: the object's pixels (e.g. those labelled as parts).
            interior: learn only from the pixels deeper than ``band / 2`` inside
                ``object_pixels`` (default True: the rim's mixed colours stay out of the
                model); when that leaves fewer than ``min_pixels``, all of them are used.

        Once learnt, pixels farther than ``threshold`` from the model are left out (an
        occluder's pixels mislabelled as the object do not pull the model towards them).

        Returns:
            True if the model was updated (enough pixels), False otherwise.
        """
        frame, m = _check_frame_mask(frame, object_pixels)
        if interior and self.band > 0:
            r = self.band / 2.0
            deep = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 3) > r
            if int(deep.sum()) >= self.min_pixels:
                m = deep
        px = _as_unit(frame[m])
        if self.mean is not None and len(px):
            px = px[self.distance2(px) <= self.threshold]
        if len(px) < self.min_pixels:
            return False
        mu = px.mean(0)
        c = np.cov(px.T) + np.eye(3) * (2.0 / 255.0) ** 2
        med = np.median(px, axis=0)
        body = med / max(float(np.linalg.norm(med)), 1e-12)
        if self.mean is None:
            self.mean, self.cov = mu, c
            self.body = body
        else:
            a = self.rate
            self.mean = (1 - a) * self.mean + a * mu
            self.cov = (1 - a) * self.cov + a * c
            self.body = (1 - a) * self.body + a * body
            self.body = self.body / max(float(np.linalg.norm(self.body)), 1e-12)
        self._icov = np.linalg.inv(self.cov)
        unclipped = px[px.max(1) < _CLIPPED]  # a clipped channel leaves the cone: not its spread
        if len(unclipped) >= self.min_pixels:
            spread = float(np.percentile(self.cone_distance(unclipped), 90))
            self.cone_spread = spread if self.cone_spread is None else \
                (1 - self.rate) * self.cone_spread + self.rate * spread
        return True

    def cone_distance(self, colours: np.ndarray) -> np.ndarray:
        """Euclidean distance ``(N,)`` of ``colours (N, 3)`` (uint8, or float in [0, 1]) to
        the object's dichromatic cone ``{a * body + b * white : a, b >= 0}`` (``white`` =
        (1, 1, 1) / sqrt 3). Raises RuntimeError before the model is learnt."""
        self._require()
        c = _as_unit(np.asarray(colours))
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"colours: expected shape (N, 3), got {c.shape}")
        m = self.body
        w = np.full(3, 1.0 / np.sqrt(3.0))
        best = np.linalg.norm(c, axis=1)  # a = b = 0
        for e in (m, w):  # one edge of the cone
            t = np.maximum(c @ e, 0.0)
            best = np.minimum(best, np.linalg.norm(c - t[:, None] * e, axis=1))
        G = np.array([[1.0, float(m @ w)], [float(m @ w), 1.0]])
        if abs(np.linalg.det(G)) > 1e-9:  # the face between them
            ab = np.linalg.solve(G, np.stack([c @ m, c @ w]))
            inside = (ab >= 0).all(0)
            if inside.any():
                proj = ab[0][:, None] * m + ab[1][:, None] * w
                best = np.where(inside, np.linalg.norm(c - proj, axis=1), best)
        return best

    def highlight_distance(self, colours: np.ndarray) -> np.ndarray:
        """Euclidean distance ``(N,)`` of ``colours (N, 3)`` (uint8, or float in [0, 1]) to
        the object's own highlights as a sensor records them: ``min(1, a * mean + b)`` per
        channel, ``mean`` the model's mean colour, ``a >= min_body`` (the body colour lit, as
        where a highlight is), ``b >= 0`` a white illuminant's highlight. A channel at or
        above the clipping level (0.97) only bounds the model from below there; a colour
        with every channel clipped is at distance 0. Raises RuntimeError before the model
        is learnt."""
        self._require()
        c = _as_unit(np.asarray(colours))
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"colours: expected shape (N, 3), got {c.shape}")
        mu = np.maximum(self.mean, 1e-6)
        clipped = c >= _CLIPPED  # (N, 3)
        free = ~clipped
        n_free = free.sum(1)

        def r2_at(a):  # a (A, N): the squared residual (A, N) with the best b for each a
            am = a[..., None] * mu  # (A, N, 3)
            rest = c[None] - am  # what b must explain
            # b: the free channels' mean of what is left, at least 0 and at least what
            # the clipped channels need to reach the clipping level
            need = np.where(clipped[None], _CLIPPED - am, -np.inf).max(-1)
            mean_free = np.where(free[None], rest, 0.0).sum(-1) / np.maximum(n_free, 1)[None]
            b = np.maximum(np.maximum(mean_free, need), 0.0)
            return np.where(free[None], (rest - b[..., None]) ** 2, 0.0).sum(-1)

        # a on a geometric grid from min_body to where every channel of a * mean clips,
        # then on a finer one between the best value's neighbours
        n = len(c)
        lo = np.log(self.min_body)
        hi = np.log(max(_CLIPPED / float(mu.min()), self.min_body * 1.01))
        step = (hi - lo) / 31
        grid = np.linspace(lo, hi, 32)[:, None] * np.ones((1, n))
        best = grid[np.argmin(r2_at(np.exp(grid)), 0), np.arange(n)]
        fine = np.clip(best[None] + np.linspace(-step, step, 33)[:, None], lo, hi)
        return np.sqrt(r2_at(np.exp(fine)).min(0))

    # ------------------------------------------------------------------ tests

    def _require(self) -> None:
        if self.mean is None:
            raise RuntimeError("the colour model has not been learnt yet: call update() first")

    def distance2(self, colours: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of ``colours (N, 3)`` (uint8, or float in [0, 1])
        to the model: ``(N,)`` float64. Raises RuntimeError before the model is learnt."""
        self._require()
        c = np.asarray(colours)
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"colours: expected shape (N, 3), got {c.shape}")
        d = _as_unit(c) - self.mean
        return np.einsum("ni,ij,nj->n", d, self._icov, d)

    def mixed_distance2(self, colours: np.ndarray, background: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distance of ``colours (N, 3)`` to the colours that mix the
        object's mean with the local ``background (N, 3)`` (both uint8 or float in
        [0, 1]): ``min over v >= 0, 0 <= u <= 1`` of ``|c - v mean - u background|^2`` in the
        model's metric. ``v`` covers shading, ``u < 1`` a shadowed background. ``(N,)``."""
        self._require()
        c, b = _as_unit(np.asarray(colours)), _as_unit(np.asarray(background))
        if c.shape != b.shape or c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"colours, background: expected two (N, 3) arrays, got {c.shape} and {b.shape}")
        W, m = self._icov, self.mean
        Wm = W @ m
        mm = float(m @ Wm)
        bb = np.einsum("ni,ij,nj->n", b, W, b)
        mb = b @ Wm
        mc = c @ Wm
        bc = np.einsum("ni,ij,nj->n", b, W, c)
        cc = np.einsum("ni,ij,nj->n", c, W, c)

        def resid(v, u, k=slice(None)):
            return cc[k] - 2 * v * mc[k] - 2 * u * bc[k] + v * v * mm + 2 * v * u * mb[k] + u * u * bb[k]

        best = cc.copy()  # v = u = 0
        # u = 0 edge, u = 1 edge, v = 0 edge
        v0 = np.maximum(mc / max(mm, 1e-12), 0.0)
        best = np.minimum(best, resid(v0, 0.0))
        v1 = np.maximum((mc - mb) / max(mm, 1e-12), 0.0)
        best = np.minimum(best, resid(v1, 1.0))
        u0 = np.clip(bc / np.maximum(bb, 1e-12), 0.0, 1.0)
        best = np.minimum(best, resid(0.0, u0))
        # interior optimum
        det = mm * bb - mb * mb
        ok = det > 1e-12 * np.maximum(mm * bb, 1e-30)
        with np.errstate(divide="ignore", invalid="ignore"):
            vi = (bb * mc - mb * bc) / det
            ui = (mm * bc - mb * mc) / det
        ok &= (vi >= 0) & (ui >= 0) & (ui <= 1)
        if ok.any():
            best[ok] = np.minimum(best[ok], resid(vi[ok], ui[ok], ok))
        return np.maximum(best, 0.0)

    def _highlights(self, frame: np.ndarray, lab: np.ndarray, blobs: np.ndarray,
                    expected: np.ndarray) -> np.ndarray:
        """``bool (len(blobs),)``: which foreign blobs (ids into the blob image ``lab
        (H, W)``) are the object's own highlights: at least ``highlight_inside`` of their
        pixels lie in ``expected`` and are within ``highlight`` times the model's least
        standard deviation (its noise across the shading; at least 3 grey levels) of its
        highlight colours (:meth:`highlight_distance`); ``expected``: ``bool (H, W)``."""
        # the model's noise across its shading: its covariance's least spread
        noise = float(np.sqrt(max(float(np.linalg.eigvalsh(self.cov)[0]), 0.0)))
        tol = max(self.highlight * noise, 3.0 / 255.0)
        out = np.zeros(len(blobs), bool)
        for i, k in enumerate(blobs):
            by, bx = np.nonzero(lab == k)
            if expected[by, bx].mean() < self.highlight_inside:
                continue
            near = self.highlight_distance(frame[by, bx]) <= tol
            out[i] = near.mean() >= self.highlight_inside
        return out

    def foreign(self, frame: np.ndarray, mask: np.ndarray, *,
                background: np.ndarray | None = None, expected: np.ndarray | None = None) -> ForeignPixels:
        """The foreign-colour test of one frame.

        Args:
            frame: ``(H, W, 3)`` RGB, uint8 (or float in [0, 1]).
            mask: ``bool (H, W)`` silhouette (object and anything in front of it).
            background: optional ``(H, W, 3)`` background colour behind each pixel (uint8,
                or float in [0, 1]; e.g. :attr:`~torch_artseg.io.Segmentation.background`).
                With it, rim pixels that mix the object's and the background's colours are
                not foreign; without it, the rim (``band`` px) is left out of the test.
            expected: optional ``bool (H, W)``, where the object is expected (e.g. its
                parts' outlines in the last frame, grown by their motion): a foreign blob
                inside it of the object's highlight colours is not foreign (``highlight``),
                and no other blob grows over it; outside it, a blob grows over the
                pixels nearer a shade of its colour than the object's model as far as they
                are connected, not only ``reach`` (no object is expected there: a large
                occluder lit in a small patch, whose dark side is close to the object's
                colour). Without it, no blob is a highlight and every growth stops at
                ``reach``.

        Returns:
            :class:`ForeignPixels` (nothing foreign before the model is learnt).
        """
        frame, mask = _check_frame_mask(frame, mask)
        h, w = mask.shape
        if expected is not None:
            if np.shape(expected) != (h, w):
                raise ValueError(f"expected: expected shape {(h, w)} (the frame's H, W), got {np.shape(expected)}")
            expected = np.asarray(expected).astype(bool)
        none = ForeignPixels(np.zeros((h, w), bool), 0.0, 0, np.zeros((h, w), bool), 0.0)
        if self.mean is None or not mask.any():
            return none
        m8 = mask.astype(np.uint8)
        ys, xs = np.nonzero(mask)
        px = _as_unit(frame[ys, xs])
        d2 = self.distance2(px)
        off = d2 > self.threshold
        if self.cone is not None and self.body is not None and self.cone_spread is not None:
            maybe = ~off & (d2 > self.cone_floor) & (px.max(1) < _CLIPPED)
            if maybe.any():
                i = np.flatnonzero(maybe)
                far = self.cone_distance(px[i]) > max(self.cone * self.cone_spread, 3.0 / 255.0)
                off[i[far]] = True
        if not off.any():
            return none
        if self.band > 0:
            depth = cv2.distanceTransform(cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0),
                                          cv2.DIST_L2, 3)[1:-1, 1:-1]
            rim = off & (depth[ys, xs] <= self.band)
            if rim.any():
                if background is None:
                    off[rim] = False
                else:
                    bgr = np.asarray(background)
                    if bgr.shape != frame.shape:
                        raise ValueError(f"background: expected shape {frame.shape}, got {bgr.shape}")
                    i = np.flatnonzero(rim)
                    mixed = self.mixed_distance2(frame[ys[i], xs[i]], bgr[ys[i], xs[i]]) <= self.threshold
                    off[i[mixed]] = False
        cand = np.zeros((h, w), np.uint8)
        cand[ys[off], xs[off]] = 1
        core = cv2.morphologyEx(cand, cv2.MORPH_OPEN, _DISC3)
        if not core.any():
            return none
        # the object's component: the silhouette component holding most object-coloured pixels
        n_comp, comp = cv2.connectedComponents(m8, connectivity=8)
        comp_px = comp[ys, xs]
        own = np.bincount(comp_px[~off], minlength=n_comp)
        own[0] = 0
        obj = int(np.argmax(own))
        area = float(own[obj])
        if area <= 0:  # nothing of the object's colour: the test cannot tell
            return none
        n_b, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        sizes = stats[:, cv2.CC_STAT_AREA].copy()
        sizes[0] = 0
        big = sizes >= max(self.min_blob * area, 1.0)
        # which silhouette component each blob lies in (a blob is inside one component)
        blob_comp = np.zeros(n_b, np.int64)
        by, bx = np.nonzero(core)
        blob_comp[lab[by, bx]] = comp[by, bx]
        # other components holding a foreign blob: something beside the object
        beside = np.zeros(n_comp, bool)
        beside[blob_comp[big & (blob_comp != obj)]] = True
        beside[0] = False
        separate = beside[comp] & mask
        beside_area = float(sizes[big & (blob_comp != obj)].sum()) / area
        in_obj = (comp == obj).astype(np.uint8)
        keep = np.flatnonzero(big & (blob_comp == obj))
        lit = None  # the object's own highlights, with their rims: neither cut nor grown over
        if len(keep) and expected is not None and self.highlight is not None:
            hl = self._highlights(frame, lab, keep, expected)
            if hl.any():
                lut = np.zeros(n_b, np.uint8)
                lut[keep[hl]] = 1
                lit = cv2.dilate(lut[lab], _DISC3).astype(bool)
                keep = keep[~hl]
        if len(keep) == 0:
            return ForeignPixels(np.zeros((h, w), bool), 0.0, 0, separate, beside_area)
        lut = np.zeros(n_b, np.uint8)
        lut[keep] = 1
        blobs = lut[lab]
        # Grow the blobs over the rest of the occluder: connected pixels that are foreign, or
        # whose colour lies nearer a shade of the blob's own colour (v * its median colour,
        # v >= min_shade: its shaded side may come close to the object's colour) than to the
        # object's model; as far as ``reach`` times the largest blob's equivalent radius (at
        # least ``band`` px); then one more pixel (its blend with the object or the background).
        sel = comp_px == obj
        oy, ox = ys[sel], xs[sel]
        colours = _as_unit(frame[oy, ox])
        nearer = np.zeros(len(oy), bool)
        W = self._icov
        for k in keep:
            mo = np.median(_as_unit(frame[lab == k]), axis=0)
            Wmo = W @ mo
            v = np.maximum(colours @ Wmo / max(float(mo @ Wmo), 1e-12), self.min_shade)
            r = colours - v[:, None] * mo
            nearer |= np.einsum("ni,ij,nj->n", r, W, r) < d2[sel]
        grow_set = cand.copy()
        grow_set[oy[nearer], ox[nearer]] = 1
        grow_set &= in_obj
        if lit is not None:
            grow_set[lit] = 0
        steps = max(int(np.ceil(self.band)), int(np.ceil(self.reach * np.sqrt(sizes[keep].max() / np.pi))), 1)
        region = blobs.copy()
        for _ in range(steps):
            nxt = (cv2.dilate(region, _DISC3) & grow_set) | blobs
            if np.array_equal(nxt, region):
                break
            region = nxt
        if expected is not None:
            # where the object is not expected, the occluder's pixels of its own shades reach
            # as far as they are connected (a small lit patch of a large occluder whose dark
            # side is close to the object's colour)
            away = (grow_set & ~expected) | region
            n_a, lab_a = cv2.connectedComponents(away.astype(np.uint8), connectivity=8)
            hit = np.zeros(n_a, bool)
            hit[lab_a[region.astype(bool)]] = True
            hit[0] = False
            region = hit[lab_a].astype(np.uint8)
        region = cv2.dilate(region, _DISC3) & m8
        return ForeignPixels(region.astype(bool), float(sizes[keep].sum()) / area, int(len(keep)),
                             separate, beside_area)

    def object_mask(self, frame: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """``mask`` without the pixels whose colour is not the object's (unchanged until learnt)."""
        frame, mask = _check_frame_mask(frame, mask)
        if self.mean is None:
            return mask
        ys, xs = np.nonzero(mask)
        bad = self.distance2(frame[ys, xs]) > self.threshold
        out = mask.copy()
        out[ys[bad], xs[bad]] = False
        return out


class OcclusionState(NamedTuple):
    """Result of :meth:`OcclusionDetector.step`.

    Attributes:
        occluded: the occlusion flag after this frame (hysteresis applied).
        mask: ``bool (H, W)`` the object's silhouette: the input without the separate
            foreign components (:attr:`ForeignPixels.separate`) and, while ``occluded``,
            the largest connected component left when the foreign pixels are cut out
            (opened by one px, so the thin rims left where they were cut away go too).
            In a frame without foreign colour, the input unchanged.
        visible: ``bool (H, W)`` the object's visible pixels: ``mask`` and, when the
            foreign pixels cut the object in pieces, the other pieces too (opened by one
            px). Label these.
        silhouette: ``bool (H, W)`` the input without the separate foreign components
            only (the object with whatever is in front of it).
        fraction: the frame's foreign area relative to the object's
            (:attr:`ForeignPixels.fraction`).
        foreign: ``bool (H, W)`` the foreign pixels found in this frame.
    """

    occluded: bool
    mask: np.ndarray
    visible: np.ndarray
    silhouette: np.ndarray
    fraction: float
    foreign: np.ndarray


class OcclusionDetector:
    """Per-frame occluder detection by colour, with hysteresis.

    The flag switches on in a frame whose foreign blobs in front of the object
    (:meth:`ColourModel.foreign`) cover at least ``on_fraction`` of the object's area. It
    switches off again once the foreign colour has gone: after ``hold`` consecutive frames
    whose foreign blobs, in front of the object or beside it, cover less than
    ``off_fraction`` of it (the object's model needs a few frames to settle after it
    reappears). While the flag is on the colour model is not updated (:meth:`learn` does
    nothing), so an occluder cannot become part of it.

    Args (all keyword-only):
        colours: the :class:`ColourModel` to use (default: a new one with default options).
        on_fraction: foreign area, relative to the object's, that switches the flag on
            (default 0.01).
        off_fraction: foreign area below which the foreign colour counts as gone (default
            0.003; at most ``on_fraction``).
        hold: frames the foreign colour must have been gone before the flag switches off
            (default 2; 1 = the first such frame).
        min_kept: when the foreign pixels are cut out, the largest remaining component
            must keep at least this fraction of the silhouette, or the silhouette is kept
            whole (default 0.2: an occluder that hides nearly everything cannot be cut out).
    """

    def __init__(self, *, colours: ColourModel | None = None, on_fraction: float = 0.01,
                 off_fraction: float = 0.003, hold: int = 2, min_kept: float = 0.2) -> None:
        if colours is not None and not isinstance(colours, ColourModel):
            raise TypeError(f"colours: expected a ColourModel or None, got {type(colours).__name__}")
        if not 0 < on_fraction < 1:
            raise ValueError(f"on_fraction: expected a fraction in (0, 1), got {on_fraction}")
        if not 0 <= off_fraction <= on_fraction:
            raise ValueError(f"off_fraction: expected in [0, on_fraction={on_fraction}], got {off_fraction}")
        if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 1:
            raise ValueError(f"hold: expected an int >= 1, got {hold!r}")
        if not 0 <= min_kept <= 1:
            raise ValueError(f"min_kept: expected a fraction in [0, 1], got {min_kept}")
        self.colours = colours if colours is not None else ColourModel()
        self.on_fraction, self.off_fraction = float(on_fraction), float(off_fraction)
        self.hold, self.min_kept = int(hold), float(min_kept)
        self.occluded = False
        self._gone = 0

    def reset(self) -> None:
        """Switch the flag off and forget the colour model."""
        self.occluded = False
        self._gone = 0
        self.colours.reset()

    def step(self, frame: np.ndarray, mask: np.ndarray, *,
             background: np.ndarray | None = None, expected: np.ndarray | None = None) -> OcclusionState:
        """Test one frame and update the flag.

        Args:
            frame: ``(H, W, 3)`` RGB, uint8 (or float in [0, 1]).
            mask: ``bool (H, W)`` silhouette.
            background: optional ``(H, W, 3)`` background colour (see :meth:`ColourModel.foreign`).
            expected: optional ``bool (H, W)`` where the object is expected (see
                :meth:`ColourModel.foreign`).

        Returns:
            :class:`OcclusionState`.
        """
        fp = self.colours.foreign(frame, mask, background=background, expected=expected)
        if not self.occluded:
            self.occluded = fp.fraction >= self.on_fraction
            self._gone = 0
        else:
            present = fp.fraction + fp.beside
            self._gone = self._gone + 1 if present < self.off_fraction else 0
            if self._gone >= self.hold:
                self.occluded, self._gone = False, 0
        sil = np.asarray(mask).astype(bool)
        if fp.separate.any():
            sil = sil & ~fp.separate
        out = visible = sil
        if self.occluded and fp.pixels.any():
            rest = sil & ~fp.pixels
            kept = largest_component(rest)
            if kept.sum() >= self.min_kept * sil.sum():
                out = kept
                visible = cv2.morphologyEx(rest.astype(np.uint8), cv2.MORPH_OPEN, _DISC3).astype(bool) | kept
        return OcclusionState(self.occluded, out, visible, sil, fp.fraction, fp.pixels)

    def learn(self, frame: np.ndarray, object_pixels: np.ndarray) -> bool:
        """Update the colour model from the object's pixels of a frame (e.g. those labelled
        as parts), unless the flag is on. Returns True if the model was updated."""
        if self.occluded:
            return False
        return self.colours.update(frame, object_pixels)
