"""Foreground/background separation of a single object on a smooth background.

No user mask is needed. The model of a frame is: a background that varies smoothly
across the image (gradient, vignette: a low-order polynomial surface per colour
channel), additive noise, soft cast shadows (a moderate darkening of the background
that keeps its chromaticity) and one object of any colour that differs from the
background in colour or brightness.

Algorithm (:class:`Segmenter`):

1. Fit the background surface, by robust (trimmed, iterated) least squares, to a band
   along the image border, then refit it on all pixels classified as background.
2. Noise scale per channel: robust (MAD) spread of the background residuals, floored by
   the spread of neighbouring-pixel differences and by one grey level.
3. Distance ``z`` = colour distance to the background normalised by the noise scale.
   Pixels explained as shadow (darker than the background by a ratio in
   ``[shadow_ratio, 1]`` with the background's chromaticity) are never object; nor those
   of a deeper cast shadow (down to ``deep_shadow_ratio``) whose colour is nearer the
   background's darkening than the object's shading.
4. Threshold: Otsu on ``z``, then the midpoint between background and the object's
   typical contrast (iterated ``t = median(z | z > t) / 2``), never below a noise bound.
   Low-contrast blurred shadows thus stay background.
5. Morphological opening, largest connected component (and components at least
   ``keep_ratio`` times its area, unless their outline is as soft as a blotch's), holes
   filled.
6. Sub-pixel score: ``z`` divided by the *local* contrast of the object (a normalised
   Gaussian average of ``z`` over the object's interior), so that ``0.5`` sits at the
   middle of each blurred edge whatever the object's local colour. The final mask is
   ``score > 0.5`` near the coarse mask.

Coordinates are (x = column, y = row), origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from .frames import InputError

__all__ = ["Segmentation", "Segmenter", "segment_foreground", "foreground_score", "largest_component",
           "components", "components_touching", "within_distance"]

_N_FINE = 20000  # pixels of the regular subgrid used for statistics and the first fit
_N_FIT = 3000


class Segmentation(NamedTuple):
    """Result of :meth:`Segmenter.segment`.

    Attributes:
        mask: ``bool (H, W)``, ``True`` on the object.
        score: ``float32 (H, W)`` in ``[0, 1]``; ``0.5`` is the object's edge (use it for
            sub-pixel contours); shadow pixels are capped below ``0.5``.
        background: ``float32 (H, W, 3)`` fitted background, RGB in ``[0, 1]``.
        noise: ``float32 (3,)`` noise scale per RGB channel, in ``[0, 1]`` units.
        threshold: the coarse threshold on the normalised distance (noise units).
        rim: ``bool (H, W)`` or None: the pixels of a dark rim that ``Segmenter(dark_rim=...)``
            takes for object but leaves out of ``mask`` (``dark_rim_in_mask=False``): object
            pixels for the labels, not for the outline. None when that test is off.
    """

    mask: np.ndarray
    score: np.ndarray
    background: np.ndarray
    noise: np.ndarray
    threshold: float
    rim: np.ndarray | None = None


class _Full(NamedTuple):
    seg: Segmentation
    z: np.ndarray
    t_mid: float
    dilated: np.ndarray
    poly: np.ndarray  # (h, w, 3) the polynomial background alone
    shadow: np.ndarray  # (h, w) bool shadow flags
    z_poly: np.ndarray  # (h, w) the distance to the polynomial alone, in its noise units
    t_poly: float  # the contrast threshold on z_poly
    soft: np.ndarray | None  # (h, w) bool: components dropped as blotches, or None


def _otsu(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's threshold of 1-D non-negative ``values``."""
    hi = float(values.max()) if values.size else 0.0
    if hi <= 0.0:
        return 0.0
    hist, edges = np.histogram(values, bins=bins, range=(0.0, hi))
    hist = hist.astype(np.float64)
    centers = 0.5 * (edges[:-1] + edges[1:])
    w0 = np.cumsum(hist)
    total = w0[-1]
    w1 = total - w0
    m0 = np.cumsum(hist * centers)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu0 = m0 / w0
        mu1 = (m0[-1] - m0) / w1
        between = w0 * w1 * (mu0 - mu1) ** 2
    between = np.nan_to_num(between, nan=-1.0, posinf=-1.0)
    return float(edges[int(np.argmax(between)) + 1])


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill background regions of ``mask`` (uint8 0/1) not connected to the border."""
    h, w = mask.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = mask
    ff_mask = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(pad, ff_mask, (0, 0), 2, flags=4)
    return (pad[1:-1, 1:-1] != 2).astype(np.uint8)


def _keep_components(mask: np.ndarray, keep_ratio: float, gap: float = 0.0,
                     bridge: bool = False) -> tuple[np.ndarray, int]:
    """Keep the largest 8-connected component and those with area >= keep_ratio * largest.

    With ``gap > 0`` a smaller component that is a strip along the largest one (see
    :func:`_strips`) within ``gap`` times its half-thickness (its distance transform's
    maximum) is kept too, and with ``bridge`` the band between them is added (the pixels
    within their separation, plus half a pixel, of both). Returns the cleaned uint8 mask
    and the largest component's area (0 if none)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask), 0
    areas = stats[1:, cv2.CC_STAT_AREA]
    big = int(areas.max())
    kept = np.flatnonzero(areas >= keep_ratio * big) + 1
    if len(kept) == n - 1:
        return (mask != 0).astype(np.uint8), big
    keep = np.zeros(n, np.uint8)
    keep[kept] = 1
    main = lab == int(np.argmax(areas)) + 1
    strips = _strips(main, lab, stats, keep, gap) if gap > 0.0 else []
    for c, _ in strips:
        keep[c] = 1
    if len(kept) == 1 and not strips:
        return main.astype(np.uint8), big
    out = keep[lab]
    if bridge and strips:
        d_main = cv2.distanceTransform((~main).astype(np.uint8), cv2.DIST_L2, 3)
        for c, sep in strips:
            d_c = cv2.distanceTransform((lab != c).astype(np.uint8), cv2.DIST_L2, 3)
            out[(d_main <= sep + 0.5) & (d_c <= sep + 0.5)] = 1
    return out, big


def _thickness(sel: np.ndarray) -> float:
    """The half-thickness of the boolean region ``sel``: its largest distance to its outline."""
    pad = cv2.copyMakeBorder(sel.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    return float(cv2.distanceTransform(pad, cv2.DIST_L2, 3).max())


def _drop_soft(mask: np.ndarray, z: np.ndarray, t: float, factor: float) -> np.ndarray:
    """``mask`` (uint8 0/1) without the components, other than the largest, whose outline
    rises more slowly than an object's edge: their edge width ``t / g`` (``g``: the median,
    along their outline, of the gradient of ``z`` smoothed over 1 px, in noise units per
    px; the image border is not outline) is more than ``factor`` times the largest
    component's half-thickness. Returns ``mask`` itself when nothing is dropped, else a
    copy (the caller tells the dropped pixels by that)."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 2:
        return mask
    main = int(np.argmax(stats[1:, cv2.CC_STAT_AREA])) + 1
    limit = factor * _thickness(lab == main)
    h, w = mask.shape
    out = mask
    for c in range(1, n):
        if c == main:
            continue
        x, y, bw, bh = (int(v) for v in stats[c, :4])
        x0, y0, x1, y1 = max(0, x - 3), max(0, y - 3), min(w, x + bw + 3), min(h, y + bh + 3)
        sel = (lab[y0:y1, x0:x1] == c).astype(np.uint8)
        edge = (sel > 0) & (cv2.erode(sel, np.ones((3, 3), np.uint8)) == 0)
        if not edge.any():
            continue
        zs = cv2.GaussianBlur(z[y0:y1, x0:x1], (0, 0), 1.0)
        grad = cv2.magnitude(cv2.Sobel(zs, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(zs, cv2.CV_32F, 0, 1, ksize=3))
        g = float(np.median(grad[edge])) / 8.0  # (the 3x3 Sobel kernel's gain is 8)
        if t > limit * g:
            if out is mask:
                out = mask.copy()
            out[y0:y1, x0:x1][sel > 0] = 0
    return out


def _strips(main: np.ndarray, lab: np.ndarray, stats: np.ndarray, skip: np.ndarray,
            gap: float) -> list[tuple[int, float]]:
    """``(id, separation px)`` of the components of ``lab`` (with ``stats`` from
    ``cv2.connectedComponentsWithStats``; ``skip (n,)`` nonzero: not a candidate) that are
    strips along the boolean region ``main``: at least half their pixels within ``gap``
    times its half-thickness ``h`` of it, at most half as thick, of area at least ``h**2``."""
    x, y, w, h = cv2.boundingRect(main.astype(np.uint8))
    if w == 0:
        return []
    hm = _thickness(main[y:y + h, x:x + w])
    d = gap * hm
    if d < 1.0:
        return []
    r = int(np.ceil(d)) + 1
    H, W = lab.shape
    x0, y0, x1, y1 = max(x - r, 0), max(y - r, 0), min(x + w + r, W), min(y + h + r, H)
    win, mwin = lab[y0:y1, x0:x1], main[y0:y1, x0:x1]
    dist = cv2.distanceTransform((~mwin).astype(np.uint8), cv2.DIST_L2, 3)
    close = (dist <= d) & (win != 0) & ~mwin
    cand = np.unique(win[close])
    # the cheap tests first: most candidates are specks of noise next to the object
    cand = cand[(skip[cand] == 0) & (stats[cand, cv2.CC_STAT_AREA] >= hm * hm)]
    out = []
    for c in cand:
        c = int(c)
        mine = close & (win == c)
        if 2 * int(np.count_nonzero(mine)) < int(stats[c, cv2.CC_STAT_AREA]):
            continue
        cx, cy, cw, ch = (int(v) for v in stats[c, :4])
        if _thickness(lab[cy:cy + ch, cx:cx + cw] == c) <= 0.5 * hm:
            out.append((c, float(dist[mine].min())))
    return out


class Segmenter:
    """Separate one object from a smooth background, frame after frame.

    The background model (polynomial coefficients and noise scale) is kept between
    calls: from the second frame on it is reused and refitted on the pixels classified
    as background, which is faster and more stable than starting afresh. A frame that
    the kept model does not explain (scene cut, lighting change) is refitted from its own
    border before an error is raised; :meth:`reset` forces that. Frames of another size
    reset the model. About 25-35 ms per 320x240 frame with all the options on (measured
    on one core of a slow 2-core machine; the first frame more).

    Args (all keyword-only):
        degree: total degree of the background polynomial per channel (default 2:
            ``1, x, y, x^2, xy, y^2``; use 3 or 4 for strong vignetting).
        border: width of the border band used for the first fit, as a fraction of
            ``min(W, H)`` (default 0.05, at least 2 px).
        shadow_ratio: smallest brightness ratio (pixel / background) explained as a
            shadow when the chromaticity is kept (default 0.6, i.e. up to 40 %
            darkening); ``None`` disables shadow handling. Objects darker than the
            background only by a ratio above it and of the same chromaticity are
            taken for shadow.
        min_noise_threshold: lower bound of the threshold on the normalised colour
            distance (noise units, default 5.0).
        keep_ratio: components smaller than this fraction of the largest are dropped
            (default 0.2).
        min_area: an object must cover at least this fraction of the image (default
            0.0005) or :class:`InputError` is raised.
        max_area: an object covering more than this fraction (default 0.9) is rejected
            with :class:`InputError` (the background could not be told apart).
        fill_holes: fill holes of the silhouette (default True).
        contrast_fraction: the threshold's place between background and the object's
            typical contrast (default 0.5).
        weak_threshold: hysteresis where the object's edge is faint (a dark shaded side):
            connected pixels above this distance (noise units) join it (default 4; None: off).
        edge_contrast: the object contrast that the sub-pixel edge (score 0.5) is relative to:
            ``"interior"`` (default), a Gaussian average over the object's interior (sigma at
            least 3 px); ``"adjacent"``, the interior within 3 px of the edge, which follows a
            rim darker than the middle (shaded cylinders) and moves such edges outwards.
        shaded_rim: take back the dark, shaded rim of a curved object (default True). A
            shaded surface keeps its colour's chromaticity and loses brightness (``s * c``
            for the local object colour ``c``), whereas a pixel that mixes object and
            background lies between them (``b + a (c - b)``). A pixel next to the object
            joins it when its colour, averaged along its ring around the object, is nearer
            the shading line than the mixing line, differs from the background by more than
            ``weak_threshold`` (default 4) noise units of that average, and is not shadow;
            at most 3 rings are added. Off where the object's colour and the background's
            have the same chromaticity (a shading line through the background): there
            ``dark_rim`` applies.
        shaded_rim_step: with ``shaded_rim``, a ring pixel must also carry at least this
            fraction of its inner neighbours' difference from the background (along their
            colour, both averaged along the ring), unless it is darker than the background
            (a shade below its brightness, which no mixing gives); default None: no such
            test; 0.3 is the value measured. Beyond a sharp edge, the background's pixels
            carry little of it however they are tinted: JPEG and most video keep the chroma
            at half resolution, so the 2-3 background pixels beyond a light object's lit
            edge take its hue at the background's brightness, which the colour test unmixes
            as a deep shade (on a dark background so does a blurred lit edge's tail). With
            0.3, on 14 chains of the sizes set in the second renderer's JPEG styles (seeds
            0-1, session 36), the outline's median distance outside the true edge fell from
            0.5-1.2 px to within 0.15 px and its mean absolute distance from 0.93 to 0.58 px
            (mean over the 14); but a rim whose shade
            crosses the background's brightness gently is lost with the halo (second
            renderer's ``soft`` style), and on its 48 chains the tracker's joints were no
            better (sum of the medians 64.9 -> 69.5 px, labels >= 0.95 on 44 -> 42 of 48):
            hence off by default.
        dark_rim: with ``shaded_rim``, where the shading line of the object's colour passes
            through the background (a dark background, or a grey one under a grey object:
            mixing and shading cannot be told apart by colour), the rim is taken back by its
            profile instead (default 0.6, the value measured, see below; None: off). A pixel
            next to the object, 4-adjacent to it, is rim when its difference to the
            background along the colour of its inner neighbours (the object pixels
            4-adjacent to it) is more than ``dark_rim`` of theirs (both averaged along the
            ring, 1 px, against the noise): a lower bound of its coverage where the shade
            only falls towards the rim, the object's colour at a dark rim not being known.
            It must also differ from the background by more than ``weak_threshold``
            (default 4) noise units of that average, lie nearer the mixing of the
            background and those neighbours than the background darkened down to
            ``deep_shadow_ratio`` (a cast shadow), and not be shadow; at most 3 rings are
            added. Half of the neighbours' difference would be the coverage test of an edge
            that is not blurred; next to a blurred edge the inner neighbour is itself partly
            background, and 0.5 moved such edges outwards (on the project's chains, before
            the average along the ring, 0.6 kept 67-90 % of the rim that 0.5 recovered and
            30-80 % of the pixels beyond the edge it added). A magenta chain on near-black,
            lit from one side, lost its dark side's 2-3 px rim: 15 % of a thin chain's
            pixels, 3.4 % with it. Where the rim goes is ``dark_rim_in_mask``'s choice.
        dark_rim_in_mask: False (default): the rim found by ``dark_rim`` is reported apart,
            in :attr:`Segmentation.rim`, and ``mask`` (hence the outline the parts are
            fitted to) is left as without it; the pipeline labels those pixels with their
            nearest part. True: the rim joins ``mask``. Fitted, the one or two pixels a
            frame it moves on most sequences moved the tracker's joints both ways (the
            second renderer's 48 chains: 2 more of 72 joints beyond 2.5 px; a cropped finger
            whose tip link leaves the picture: its tip joint 1.9 -> 5.8 px mean, session
            29); labelled only, it took the unlabelled rim of that magenta scene's 3-link
            chains from 12-14 % of their pixels to 3 % (labels 0.84-0.92 -> 0.92-0.96,
            session 35).
        deep_shadow_ratio: a darker cast shadow, down to this brightness ratio (default 0.4,
            i.e. up to 60 % darkening; None: off), is taken out of the object where it keeps
            the background's chromaticity and is nearer the background's darkening than the
            object's own shading (its local colour scaled) by ``deep_shadow_margin`` noise
            units (default 1.5; dark colours converge towards black, and a shadow taking
            half a grey background's light lay 1-2 noise units nearer the background's
            darkening than a light object's shading line: a margin of 3 left most of it
            in the object), unless that would take out more than ``max_shadow_fraction``
            (default 1/3) of the object's coarse region (rather a dark object of the
            background's colour). A pixel of a dark
            object's blurred edge, a mix of object and background, also looks like the
            background darkened: one between the rest of the object and the background that
            is more than half object as such a mix stays (a shadow next to the object has
            more shadow beyond it).
        rim_gap: a component smaller than ``keep_ratio`` of the object that lies mostly
            (half its pixels) within this many times the object's half-thickness ``h`` (the
            largest distance from its largest component's pixels to its outline) of it,
            is at most half as thick and has an area of at least ``h**2`` (a strip along
            it) is part of it, and the band between them is filled (default 1.0; 0: off).
            A cylinder lit from the side can be brighter than the background in the middle
            and darker at its shaded side: where its shading crosses the background's
            brightness, a band of its pixels looks like background (and the darker band
            beyond, of the background's hue, like a cast shadow), which cut the shaded side
            off as a thin separate strip (also before the coarse region's opening, which
            erases a rim one pixel wide).
        local_background: correct the polynomial background locally (default True): its
            residual on this frame's background pixels is smoothed (normalised Gaussian
            convolution, sigma the object's largest half-width, at least 4 px) and added,
            so that background structure a low-degree polynomial cannot follow (blotches,
            uneven light) neither counts as object nor inflates the noise scale that the
            thresholds are in units of; the object is then separated again.
        background_memory: with ``local_background``, remember the background seen in
            earlier frames (default 8; 0: off; for a fixed camera): each pixel classified
            background (more than about 4 px from the object, not shadow, less different
            than the contrast threshold or in a blotch dropped by ``soft_edge``) updates a
            running average of its colour (weight 1/``background_memory`` for the new
            frame), and where the object now comes
            near or over a pixel seen before, that memory (smoothed over 1 px, scaled by
            the frame's overall gain) replaces the local smoothing's guess where the two
            differ by more than 2 noise units (blended from 1; the faint-edge growth follows
            a smoothed difference, and a blotch that the guess misses by 1-3 noise units
            joined the object; elsewhere the guess stands). The smoothing
            learns only from pixels that hardly differ from the polynomial, so a blotch of
            the background, lighter or of another hue, that the object moves onto was
            taken for object. A pixel whose new colour differs from its memory by more than
            4 noise units is remembered afresh; when more than 30 % of the remembered
            pixels away from the object disagree (the camera moved, the light changed),
            the memory is dropped.
        soft_edge: a component other than the largest whose outline rises more slowly
            than an object's edge is a smooth variation of the background (a light blotch
            the polynomial and the local correction did not follow), not another object,
            and is dropped (default 0.5; None: off). Its edge width is the low threshold
            divided by the median slope of the distance (smoothed over 1 px) along its
            outline, the image border left out; it is soft when that width is more than
            ``soft_edge`` times the largest component's half-thickness. An object's edge
            rises within its blur (about 0.1 of its half-thickness on the project's
            sequences), a blotch's over its own size (0.56-2 of the object's); dropped,
            it is remembered as background (``background_memory``), and the object moving
            onto it later is not grown into it.
    """

    def __init__(
        self,
        *,
        degree: int = 2,
        border: float = 0.05,
        shadow_ratio: float | None = 0.6,
        min_noise_threshold: float = 5.0,
        keep_ratio: float = 0.2,
        min_area: float = 0.0005,
        max_area: float = 0.9,
        fill_holes: bool = True,
        contrast_fraction: float = 0.5,
        weak_threshold: float | None = 4.0,
        edge_contrast: str = "interior",
        shaded_rim: bool = True,
        shaded_rim_step: float | None = None,
        dark_rim: float | None = 0.6,
        dark_rim_in_mask: bool = False,
        local_background: bool = True,
        deep_shadow_ratio: float | None = 0.4,
        max_shadow_fraction: float = 1.0 / 3.0,
        deep_shadow_margin: float = 1.5,
        rim_gap: float = 1.0,
        background_memory: int = 8,
        soft_edge: float | None = 0.5,
    ) -> None:
        if edge_contrast not in ("interior", "adjacent"):
            raise ValueError(f"edge_contrast: expected 'interior' or 'adjacent', got {edge_contrast!r}")
        self.edge_contrast = edge_contrast
        self.shaded_rim = bool(shaded_rim)
        if shaded_rim_step is not None and not 0.0 < shaded_rim_step < 1.0:
            raise ValueError(f"shaded_rim_step: expected None or a fraction in (0, 1), got {shaded_rim_step!r}")
        self.shaded_rim_step = None if shaded_rim_step is None else float(shaded_rim_step)
        if dark_rim is not None and not 0.0 < dark_rim < 1.0:
            raise ValueError(f"dark_rim: expected None or a fraction in (0, 1), got {dark_rim!r}")
        self.dark_rim = None if dark_rim is None else float(dark_rim)
        self.dark_rim_in_mask = bool(dark_rim_in_mask)
        self.local_background = bool(local_background)
        if not 0.0 < contrast_fraction < 1.0:
            raise ValueError(f"contrast_fraction: expected in (0, 1), got {contrast_fraction}")
        self.contrast_fraction = contrast_fraction
        self.weak_threshold = weak_threshold
        if not isinstance(degree, int) or not 0 <= degree <= 6:
            raise ValueError(f"degree: expected an int in [0, 6], got {degree!r}")
        if not 0.0 < border < 0.5:
            raise ValueError(f"border: expected a fraction in (0, 0.5), got {border}")
        if shadow_ratio is not None and not 0.0 < shadow_ratio < 1.0:
            raise ValueError(f"shadow_ratio: expected None or a ratio in (0, 1), got {shadow_ratio}")
        if not min_noise_threshold > 0:
            raise ValueError(f"min_noise_threshold: expected > 0, got {min_noise_threshold}")
        if not 0.0 <= keep_ratio <= 1.0:
            raise ValueError(f"keep_ratio: expected a fraction in [0, 1], got {keep_ratio}")
        if not 0.0 <= min_area < max_area <= 1.0:
            raise ValueError(
                f"min_area, max_area: expected 0 <= min_area < max_area <= 1, got {min_area}, {max_area}"
            )
        self.degree = degree
        self.border = float(border)
        self.shadow_ratio = shadow_ratio
        if deep_shadow_ratio is not None and not (0.0 < deep_shadow_ratio <= (shadow_ratio or 1.0)):
            raise ValueError(f"deep_shadow_ratio: expected None or a ratio in (0, shadow_ratio], "
                             f"got {deep_shadow_ratio}")
        if not 0.0 < max_shadow_fraction < 1.0:
            raise ValueError(f"max_shadow_fraction: expected a fraction in (0, 1), got {max_shadow_fraction}")
        self.deep_shadow_ratio = deep_shadow_ratio
        self.max_shadow_fraction = float(max_shadow_fraction)
        if not deep_shadow_margin >= 0.0:
            raise ValueError(f"deep_shadow_margin: expected >= 0 (noise units), got {deep_shadow_margin!r}")
        self.deep_shadow_margin = float(deep_shadow_margin)
        if not rim_gap >= 0.0:
            raise ValueError(f"rim_gap: expected >= 0, got {rim_gap}")
        self.rim_gap = float(rim_gap)
        if isinstance(background_memory, bool) or not isinstance(background_memory, (int, np.integer)) \
                or background_memory < 0:
            raise ValueError(f"background_memory: expected an int >= 0, got {background_memory!r}")
        self.background_memory = int(background_memory)
        if soft_edge is not None and not soft_edge > 0.0:
            raise ValueError(f"soft_edge: expected None or > 0, got {soft_edge!r}")
        self.soft_edge = None if soft_edge is None else float(soft_edge)
        self.min_noise_threshold = float(min_noise_threshold)
        self.keep_ratio = float(keep_ratio)
        self.min_area = float(min_area)
        self.max_area = float(max_area)
        self.fill_holes = bool(fill_holes)
        self._size: tuple[int, int] | None = None
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the background model (the next frame is fitted from its border)."""
        self._coef: np.ndarray | None = None  # (K, 3)
        self._noise: np.ndarray | None = None  # (3,)
        self._mem: np.ndarray | None = None  # (h, w, 3) remembered background colour
        self._known: np.ndarray | None = None  # (h, w) float32, 1 where a background was seen

    def _prepare(self, h: int, w: int) -> None:
        if self._size == (w, h):
            return
        self._size = (w, h)
        self.reset()
        d = self.degree
        xs = np.linspace(-1.0, 1.0, w) if w > 1 else np.zeros(1)
        ys = np.linspace(-1.0, 1.0, h) if h > 1 else np.zeros(1)
        self._powers = [(i, k - i) for k in range(d + 1) for i in range(k, -1, -1)]  # (x^i, y^j)
        self._xp = np.stack([xs**i for i in range(d + 1)], axis=1).astype(np.float32)  # (W, d+1)
        self._yp = np.stack([ys**j for j in range(d + 1)], axis=1).astype(np.float32)  # (H, d+1)
        # Two regular subgrids: a fine one for statistics (thresholds, first fit) and a
        # coarse one for the per-frame refit.
        self._grids = {}
        for key, n_target in (("fine", _N_FINE), ("fit", _N_FIT)):
            step = max(1, int(round(np.sqrt(h * w / n_target))))
            xps, yps = self._xp[::step], self._yp[::step]
            a = np.stack(
                [(yps[:, j][:, None] * xps[:, i][None, :]).ravel() for i, j in self._powers], axis=1
            ).astype(np.float32)
            self._grids[key] = (step, a)
        step = self._grids["fine"][0]
        bw = max(2, int(round(self.border * min(w, h))))
        rr = np.arange(0, h, step)[:, None]
        cc = np.arange(0, w, step)[None, :]
        self._fine_border = ((rr < bw) | (rr >= h - bw) | (cc < bw) | (cc >= w - bw)).ravel()
        self._kernel3 = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
        self._kernel5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
        self._kernel7 = cv2.getStructuringElement(cv2.MORPH_RECT, (7, 7))

    # ------------------------------------------------------------------ background fit

    def _eval(self, coef: np.ndarray, step: int = 1) -> np.ndarray:
        """Background image (h, w, 3) float32 on the grid of ``step``, evaluated separably."""
        xp, yp = self._xp[::step], self._yp[::step]
        d = self.degree
        chans = []
        for c in range(3):
            cm = np.zeros((d + 1, d + 1), np.float32)  # [j, i]
            for k, (i, j) in enumerate(self._powers):
                cm[j, i] = coef[k, c]
            chans.append(yp @ (cm @ xp.T))
        return cv2.merge(chans)

    @staticmethod
    def _lsq(a: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Least squares ``a @ c ~ y`` by normal equations in float64: (K, 3)."""
        a64 = a.astype(np.float64)
        ata = a64.T @ a64
        ata[np.diag_indices_from(ata)] += 1e-9 * max(1.0, float(np.trace(ata)))
        return np.linalg.solve(ata, a64.T @ y.astype(np.float64)).astype(np.float32)

    @staticmethod
    def _mad(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-column median and MAD-based scale (1.4826 MAD) of ``r`` (n, C)."""
        rt = np.ascontiguousarray(r.T)
        med = np.median(rt, axis=1)
        return med, 1.4826 * np.median(np.abs(rt - med[:, None]), axis=1)

    def _robust_fit(self, a: np.ndarray, y: np.ndarray, iters: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """Trimmed least squares ``a @ c ~ y``: coefficients (K, 3) and MAD scale (3,)."""
        keep = np.ones(len(y), bool)
        coef = np.zeros((a.shape[1], y.shape[1]), np.float32)
        scale = np.full(y.shape[1], 1.0 / 255.0, np.float32)
        for _ in range(iters):
            if keep.sum() < 2 * a.shape[1]:
                break
            coef = self._lsq(a[keep], y[keep])
            r = y - a @ coef
            med, scale = self._mad(r[keep])
            scale = np.maximum(scale, 1.0 / 255.0).astype(np.float32)
            keep = np.all(np.abs(r - med) <= 3.0 * scale, axis=1)
        return coef, scale

    @staticmethod
    def _diff_noise(img: np.ndarray) -> np.ndarray:
        """Per-channel noise from horizontal neighbour differences (robust to edges)."""
        rows = img[:: max(1, img.shape[0] // 16)]
        d = np.abs(rows[:, 1:] - rows[:, :-1]).reshape(-1, img.shape[2])
        return (1.4826 / np.sqrt(2.0) * np.median(np.ascontiguousarray(d.T), axis=1)).astype(np.float32)

    # ------------------------------------------------------------------ segmentation

    def _distance(self, img: np.ndarray, bg: np.ndarray, sigma: np.ndarray):
        """Normalised colour distance z and shadow flags, both (h, w), for images (h, w, 3)."""
        wts = _inverse_variance(sigma)
        diff = cv2.subtract(img, bg)
        z = cv2.sqrt(cv2.transform(cv2.multiply(diff, diff), wts))
        if self.shadow_ratio is None:
            return z, np.zeros(z.shape, bool)
        fb = cv2.transform(cv2.multiply(img, bg), wts)
        bb = cv2.transform(cv2.multiply(bg, bg), wts) + np.float32(1e-12)
        ff = cv2.transform(cv2.multiply(img, img), wts)
        return z, _shadow_test(fb, bb, ff, self.shadow_ratio)

    def _deepen_shadow(self, img: np.ndarray, bg: np.ndarray, noise: np.ndarray,
                       shadow: np.ndarray, coarse: np.ndarray):
        """Take a deep cast shadow (darkened down to ``deep_shadow_ratio``) out of the
        coarse region (see ``deep_shadow_ratio``). Returns ``(shadow, coarse, deep)``,
        ``deep`` the pixels taken out (None if none)."""
        keep = shadow, coarse, None
        if self.deep_shadow_ratio is None or self.shadow_ratio is None:
            return keep
        x0, y0, x1, y1 = _box_around(coarse, 4)
        box = (slice(y0, y1), slice(x0, x1))
        cb = coarse[box]
        ys, xs = np.nonzero((cb > 0) & ~shadow[box])
        f_px, b_px = img[box][ys, xs], bg[box][ys, xs]
        flag = _shadow_flags(f_px, b_px, noise, self.deep_shadow_ratio)
        if not flag.any():
            return keep
        ys, xs = ys[flag], xs[flag]
        cand = np.zeros(cb.shape, bool)
        cand[ys, xs] = True
        wts = (1.0 / noise.astype(np.float32)).reshape(1, 3)
        fv, bv = f_px[flag] * wts, b_px[flag] * wts  # in noise units
        f = img[box] * wts.reshape(1, 1, 3)
        # the object's local colour: an average (sigma 3 px) over the core of the coarse
        # region less the candidates (in a shadow's core the region is not the object)
        rest = ((cb > 0) & ~cand).astype(np.uint8)
        core = cv2.erode(rest, self._kernel5).astype(np.float32)
        den = cv2.GaussianBlur(core, (0, 0), 3.0)
        num = cv2.GaussianBlur(f * core[..., None], (0, 0), 3.0)
        c = num[ys, xs] / np.maximum(den[ys, xs], 1e-6)[:, None]
        alpha = np.clip((fv * bv).sum(-1) / ((bv * bv).sum(-1) + np.float32(1e-12)), self.deep_shadow_ratio, 1.0)
        d_shadow = np.linalg.norm(fv - alpha[:, None] * bv, axis=-1)
        sc = np.clip((fv * c).sum(-1) / np.maximum((c * c).sum(-1), 1e-12), 0.0, 1.5)
        d_object = np.linalg.norm(fv - sc[:, None] * c, axis=-1)
        # shadow: nearer the background's darkening than the object's own shading (a shaded
        # side keeps the object's colour) by the margin, in noise units
        ok = (d_shadow + np.float32(self.deep_shadow_margin) < d_object) & (den[ys, xs] > 1e-3)
        # but a pixel of a dark object's blurred edge, a mix of object and background, also
        # looks like the background darkened: one between the rest of the object and the
        # background (a shadow next to the object has more shadow beyond it) that is more
        # than half object as such a mix stays
        cmb = c - bv
        mix = ((fv - bv) * cmb).sum(-1) / np.maximum((cmb * cmb).sum(-1), 1e-12)
        edge = ((cv2.dilate(rest, self._kernel3)[ys, xs] > 0)
                & (cv2.dilate((cb == 0).astype(np.uint8), self._kernel3)[ys, xs] > 0))
        ok &= ~(edge & (mix > 0.5))
        n_ok = int(ok.sum())
        if n_ok == 0 or n_ok > self.max_shadow_fraction * int(cv2.countNonZero(coarse)):
            return keep
        deep = np.zeros_like(shadow)
        deep[y0 + ys[ok], x0 + xs[ok]] = True
        coarse = coarse.copy()
        coarse[deep] = 0
        if not coarse.any():
            return keep
        return shadow | deep, coarse, deep

    def _threshold(self, z: np.ndarray) -> float:
        """``contrast_fraction`` of the way from background to the typical object contrast
        (noise units; 0.5 = the midpoint)."""
        t_min = self.min_noise_threshold
        if z.size == 0 or float(z.max()) <= t_min:
            return float("inf")
        t = max(_otsu(z), t_min)
        for _ in range(8):
            above = z[z > t]
            if above.size == 0:
                break
            t_new = max(self.contrast_fraction * float(np.median(above)), t_min)
            if abs(t_new - t) <= 1e-3 * t:
                t = t_new
                break
            t = t_new
        return t

    def segment(self, frame: np.ndarray, *, name: str | None = None) -> Segmentation:
        """Segment one frame.

        Args:
            frame: ``uint8 (H, W, 3)`` RGB (or ``(H, W)`` grayscale), ``H, W >= 8``.
            name: how to call the frame in error messages (e.g. its file name).

        Returns:
            A :class:`Segmentation`.

        Raises:
            InputError: no object found, or the "object" covers nearly the whole image.
            TypeError / ValueError: ``frame`` is not a uint8 image.
        """
        if not isinstance(frame, np.ndarray):
            raise TypeError(f"frame: expected a numpy array, got {type(frame).__name__}")
        if frame.dtype != np.uint8:
            raise TypeError(f"frame: expected dtype uint8, got {frame.dtype}")
        if frame.ndim == 2:
            frame = np.repeat(frame[:, :, None], 3, axis=2)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.shape[0] < 8 or frame.shape[1] < 8:
            raise ValueError(f"frame: expected shape (H, W, 3) with H, W >= 8, got {frame.shape}")
        h, w = frame.shape[:2]
        what = f"frame {name}" if name else "the frame"
        self._prepare(h, w)
        img = np.ascontiguousarray(frame).astype(np.float32) * np.float32(1.0 / 255.0)

        fresh = self._coef is None
        if fresh:
            self._init_model(img)
        try:
            result = self._full(img, what)
        except InputError:
            if fresh:
                self.reset()  # do not keep a model fitted to a frame that failed
                raise
            # The kept model may not fit this frame (scene cut): start again from it.
            fresh = True
            self._mem = self._known = None
            self._init_model(img)
            try:
                result = self._full(img, what)
            except InputError:
                self.reset()
                raise
        # Refit the model on this frame's background, for the next frame (and for this
        # one again if the background changed noticeably, e.g. a lighting change). The
        # pixels it is refitted on are chosen by their distance to the polynomial itself,
        # not to the locally corrected background: that correction learns from pixels not
        # flagged as shadow, i.e. brighter than the polynomial near it, and a polynomial
        # refitted to the pixels near it rose by a fraction of the noise every frame (on
        # a textured background the whole frame was flagged shadow after 5 frames and the
        # texture around the object taken for object).
        step = self._grids["fit"][0]
        change = self._refit(
            "fit",
            np.ascontiguousarray(img[::step, ::step]),
            np.ascontiguousarray(result.poly[::step, ::step]),
            np.ascontiguousarray(result.z_poly[::step, ::step]),
            np.ascontiguousarray(result.dilated[::step, ::step]),
            result.t_poly,
        )
        if change > 10.0 and not fresh:
            # The scene changed (cut, strong lighting change): start again from the border.
            self._init_model(img)
            self._mem = self._known = None
            result = self._full(img, what)
        elif change > 1.0:
            result = self._full(img, what)
        if self.background_memory and self.local_background:
            self._remember(img, result)
        return result.seg

    def _remember(self, img: np.ndarray, result: _Full) -> None:
        """Add this frame's background pixels to the memory (see ``background_memory``)."""
        if self._mem is None:
            self._mem = np.zeros_like(img)  # 0 where no background was seen
            self._known = np.zeros(img.shape[:2], np.float32)
        # (result.dilated is the mask dilated once: a second dilation keeps ~4 px away)
        seen = (result.z < np.float32(result.t_mid))
        if result.soft is not None:
            seen |= result.soft  # a blotch dropped from the mask, all of it
        seen &= (cv2.dilate(result.dilated, self._kernel5) == 0) & ~result.shadow
        wts = _inverse_variance(self._noise)
        diff = cv2.subtract(img, self._mem)
        far = cv2.transform(cv2.multiply(diff, diff), wts) > np.float32(16.0)  # 4 noise units
        fresh = seen & ((self._known == 0.0) | far)
        avg = (seen & ~fresh).astype(np.uint8)
        cv2.accumulateWeighted(img, self._mem, 1.0 / self.background_memory, mask=avg)
        np.copyto(self._mem, img, where=fresh[..., None])
        self._known[fresh] = 1.0

    def _init_model(self, img: np.ndarray) -> None:
        """Fit the background of a new scene: border band, then two refits on the
        pixels classified as background."""
        self._noise_floor = np.maximum(self._diff_noise(img), 1.0 / 255.0).astype(np.float32)
        step, a = self._grids["fine"]
        fine_img = np.ascontiguousarray(img[::step, ::step])
        fine = fine_img.reshape(-1, 3)
        border = self._fine_border
        coef, scale = self._robust_fit(a[border], fine[border])
        self._coef, self._noise = coef, np.maximum(scale, self._noise_floor)
        for _ in range(2):
            bg = self._eval(self._coef, step)
            z, sh = self._distance(fine_img, bg, self._noise)
            t = self._threshold(z[~sh])
            if not np.isfinite(t):
                break
            self._refit("fine", fine_img, bg, z, (z > t) & ~sh, t)

    def _refit(self, grid: str, img_g, bg_g, z_g, fg_g, t: float) -> float:
        """Refit the background on grid pixels away from ``fg_g``; returns the largest
        change of the model on the grid, in noise units."""
        a = self._grids[grid][1]
        y = img_g.reshape(-1, 3)
        # Exclude a margin around the object (blurred edges, shadow cores).
        excl = cv2.dilate(fg_g.astype(np.uint8), self._kernel5).ravel().astype(bool)
        out = np.flatnonzero(~excl)
        bg_pix = out[z_g.ravel()[out] < max(3.0, 0.5 * t)]
        if len(bg_pix) < max(50, 4 * a.shape[1]):
            return 0.0
        coef, _ = self._robust_fit(a[bg_pix], y[bg_pix], iters=2)
        _, mad = self._mad(y[out] - a[out] @ coef)
        change = float(np.abs(a @ coef - bg_g.reshape(-1, 3)).max() / self._noise.min())
        self._coef = coef
        self._noise = np.maximum(mad, self._noise_floor).astype(np.float32)
        return change

    def _full(self, img: np.ndarray, what: str) -> _Full:
        h, w = img.shape[:2]
        n_pix = h * w
        bg = poly = self._eval(self._coef)
        noise = self._noise
        z, shadow = self._distance(img, bg, noise)
        coarse, t_mid, t_low = self._coarse(z, shadow, what)
        z_poly, t_poly = z, t_mid
        if self.local_background:
            # (the correction leaves out what differs clearly from the background, a deep
            # cast shadow too: that is taken out of the object once, after it)
            bg, noise = self._local_background(img, bg, z, shadow, coarse)
            z, shadow = self._distance(img, bg, noise)
            coarse, t_mid, t_low = self._coarse(z, shadow, what)
        shadow, coarse, deep = self._deepen_shadow(img, bg, noise, shadow, coarse)
        core = cv2.erode(coarse, self._kernel5)
        if not core.any():
            core = coarse
        n_core = int(cv2.countNonZero(core))
        level_glob = float(np.median(z[core.astype(bool)]))
        lev_min = np.float32(self.min_noise_threshold)
        # Score = z / local object contrast, computed in the object's bounding box; far
        # from the object the global contrast is used.
        score = z * np.float32(1.0 / max(level_glob, self.min_noise_threshold))
        sig = max(3.0, 0.05 * np.sqrt(float(n_core)))
        x0, y0, x1, y1 = _box_around(coarse, int(np.ceil(3 * sig)) + 3)
        zc = z[y0:y1, x0:x1]
        core_f = core[y0:y1, x0:x1].astype(np.float32)
        num = cv2.GaussianBlur(cv2.multiply(zc, core_f), (0, 0), sig)
        den = cv2.GaussianBlur(core_f, (0, 0), sig)
        eps = np.float32(1e-2)
        level = (num + eps * np.float32(level_glob)) / (den + eps)
        if self.edge_contrast == "adjacent":
            # next to the object, the contrast of its interior just inside (within 3 px): a
            # cylinder's rim is darker than its middle, and the edge's midpoint is relative to it
            zcore = cv2.multiply(zc, core_f)
            num_a = cv2.boxFilter(zcore, -1, (7, 7), normalize=True)
            den_a = cv2.boxFilter(core_f, -1, (7, 7), normalize=True)
            near = den_a > np.float32(0.05)
            level = np.where(near, num_a / np.maximum(den_a, np.float32(1e-6)), level)
        score[y0:y1, x0:x1] = zc / np.maximum(level, lev_min)
        np.clip(score, 0.0, 1.0, out=score)
        np.putmask(score, shadow & (score > 0.45), np.float32(0.45))
        region = cv2.dilate(coarse, self._kernel5)
        mask = (((score > 0.5) & (region > 0)) | (core > 0)).astype(np.uint8)
        if self.weak_threshold is not None:
            mask = self._grow_faint(mask, z, score, img, bg)
        rim = None
        if self.shaded_rim:
            mask, rim = self._grow_shaded(mask, score, img, bg, noise)
        if deep is not None:
            mask[deep] = 0  # the rim growths test shadow only down to shadow_ratio
            if rim is not None:
                rim[deep] = False
        mask, big = _keep_components(mask, self.keep_ratio, self.rim_gap, bridge=True)
        soft = None
        if self.soft_edge is not None:
            kept = _drop_soft(mask, z, t_low, self.soft_edge)
            if kept is not mask:
                soft = (mask != 0) & (kept == 0)
                mask = kept
        if self.fill_holes:
            mask = _fill_holes(mask)
        frac = float(cv2.countNonZero(mask)) / n_pix
        if frac > self.max_area:
            raise InputError(
                f"cannot separate the object from the background in {what}: the object would "
                f"cover {frac:.0%} of the image (expected at most {self.max_area:.0%})"
            )
        if rim is not None:
            # a dark rim around the object's outline as finally kept (3 rings at most)
            rim &= (mask == 0) & (cv2.dilate(mask, self._kernel7) > 0)
        seg = Segmentation(
            mask=mask.astype(bool),
            score=score,
            background=bg,
            noise=noise.copy(),
            threshold=float(t_low),
            rim=rim,
        )
        return _Full(seg, z, t_mid, cv2.dilate(mask, self._kernel5), poly, shadow, z_poly, t_poly, soft)

    def _coarse(self, z: np.ndarray, shadow: np.ndarray, what: str) -> tuple[np.ndarray, float, float]:
        """The object's coarse region (uint8, holes filled), the contrast threshold and
        the low threshold (noise units), from the distances ``z`` and shadow flags."""
        step = self._grids["fine"][0]
        t_mid = self._threshold(z[::step, ::step][~shadow[::step, ::step]])
        if not np.isfinite(t_mid):
            raise InputError(f"no object found in {what}: nothing differs from the background")
        t_low = max(self.min_noise_threshold, 0.5 * t_mid)
        raw = ((z > t_low) & ~shadow).astype(np.uint8)
        coarse = cv2.morphologyEx(raw, cv2.MORPH_OPEN, self._kernel3)
        coarse, big = _keep_components(coarse, self.keep_ratio, self.rim_gap)
        if self.rim_gap > 0.0 and big:
            # a shaded side's dark rim, as thin as a pixel, does not survive the opening
            n, lab, stats, _ = cv2.connectedComponentsWithStats(raw & (coarse == 0), connectivity=8)
            if n > 1:
                strips = _strips(coarse > 0, lab, stats, np.zeros(n, bool), self.rim_gap)
                if strips:
                    coarse[np.isin(lab, [c for c, _ in strips])] = 1
        if big < max(4, self.min_area * z.size):
            raise InputError(
                f"no object found in {what}: the largest region that differs from the "
                f"background has {big} pixels (expected at least {self.min_area:.2%} of the image)"
            )
        if self.fill_holes:
            coarse = _fill_holes(coarse)
        return coarse, t_mid, t_low

    def _local_background(self, img: np.ndarray, bg: np.ndarray, z: np.ndarray, shadow: np.ndarray,
                          coarse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The polynomial background plus its smoothed residual on this frame's background
        pixels, and the noise scale (3,) of what is left (see ``local_background``)."""
        hw = float(cv2.distanceTransform(coarse, cv2.DIST_L2, 3).max())
        sigma = max(4.0, hw)
        # background: away from the object (a margin for its blurred edge), not shadow, and
        # not another thing that differs clearly (an occluder)
        keep = (cv2.dilate(coarse, self._kernel5, iterations=2) == 0) & ~shadow & (z < 3.0)
        if int(keep.sum()) < 50:
            return bg, self._noise
        h, w = coarse.shape
        # the smoothing is done on a grid coarser by about sigma / 4 (then interpolated back)
        f = max(1, int(sigma // 4))
        wgt = keep.astype(np.float32)
        res = cv2.subtract(img, bg) * wgt[..., None]
        if f > 1:
            size = (max(1, w // f), max(1, h // f))
            res_s = cv2.resize(res, size, interpolation=cv2.INTER_AREA)
            wgt_s = cv2.resize(wgt, size, interpolation=cv2.INTER_AREA)
        else:
            res_s, wgt_s = res, wgt
        num = cv2.GaussianBlur(res_s, (0, 0), sigma / f)
        den = cv2.GaussianBlur(wgt_s, (0, 0), sigma / f)
        corr = num / np.maximum(den, np.float32(1e-4))[..., None]
        if f > 1:
            corr = cv2.resize(corr, (w, h), interpolation=cv2.INTER_LINEAR)
        corr = self._recall(img, bg, corr.astype(np.float32), keep)
        bg2 = cv2.add(bg, corr)
        step = self._grids["fine"][0]
        sub = keep[::step, ::step]
        r = cv2.subtract(img, bg2)[::step, ::step][sub]
        if len(r) < 50:
            return bg, self._noise
        _, mad = self._mad(r)
        return bg2, np.maximum(mad, self._noise_floor).astype(np.float32)

    def _recall(self, img: np.ndarray, bg: np.ndarray, corr: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """The local correction ``corr (h, w, 3)`` with the remembered background blended in
        where it is known (see ``background_memory``); ``keep``: this frame's background
        pixels away from the object, on which the memory is checked."""
        if self._mem is None or self._mem.shape[:2] != corr.shape[:2]:
            return corr
        step = self._grids["fine"][0]
        check = keep[::step, ::step] & (self._known[::step, ::step] > 0)
        gain = np.ones(3, np.float32)
        if int(check.sum()) >= 50:
            # the frame's overall gain against the remembered frames' (per channel)
            m, f = self._mem[::step, ::step][check], img[::step, ::step][check]
            gain = ((m * f).sum(0) / np.maximum((m * m).sum(0), 1e-12)).astype(np.float32)
            d = (f - gain * m) / self._noise.reshape(1, 3)
            if float((np.sqrt((d * d).sum(-1)) > 4.0).mean()) > 0.3:
                self._mem = self._known = None  # the scene changed: forget it
                return corr
        # A normalised convolution (the memory is 0 where nothing was seen), trusted where
        # it was seen (weight beta) and where it tells the local guess is wrong by more
        # than a noise unit (fully from 2): elsewhere the guess stands as it was.
        beta = cv2.GaussianBlur(self._known, (0, 0), 1.0)
        num = cv2.GaussianBlur(self._mem, (0, 0), 1.0)
        num *= (gain.reshape(1, 1, 3) / np.maximum(beta, np.float32(1e-3))[..., None])
        delta = cv2.subtract(cv2.subtract(num, bg), corr)  # the memory's correction minus the guess
        wts = _inverse_variance(self._noise)
        dz = cv2.sqrt(cv2.transform(cv2.multiply(delta, delta), wts))
        wgt = beta * np.clip(dz - np.float32(1.0), 0.0, 1.0)
        delta *= wgt[..., None]
        return cv2.add(corr, delta)

    def _grow_faint(self, mask: np.ndarray, z: np.ndarray, score: np.ndarray, img: np.ndarray,
                    bg: np.ndarray) -> np.ndarray:
        """Hysteresis where the object is faint (a dark, shaded side barely off the background).

        A pixel next to the object joins it when the colour difference to the background,
        averaged over its neighbourhood *outside the object* (Gaussian weights, sigma 1 px;
        the object's own pixels are left out, so its edge cannot spill outwards), exceeds
        ``weak_threshold`` times that average's noise (measured on this frame's background
        pixels, so that correlated noise counts), is not explained as shadow, and the
        object's own edge is faint there (its brightest pixel within 2 px is below 6x
        ``weak_threshold`` per-pixel noise units). A side whose colour differs from the
        background by only a few noise levels per pixel thus stands clear of the noise;
        next to a contrasted edge nothing grows, so blurred edges stay where they are.
        Rings of one pixel are added at a time (at most 8), and their score is lifted over 0.5.
        """
        # work in the object's bounding box (with room to grow and background around it)
        x0, y0, x1, y1 = _box_around(mask, 16)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return mask
        box = (slice(y0, y1), slice(x0, x1))
        # noise of the smoothed difference, per channel, on the frame's background away from
        # the object (a subgrid of the whole frame)
        g = cv2.getGaussianKernel(5, 1.0).astype(np.float32)
        far = cv2.dilate(mask, self._kernel5, iterations=3) == 0
        step = self._grids["fine"][0]
        res = cv2.sepFilter2D(cv2.subtract(img, bg), -1, g, g)[::step, ::step][far[::step, ::step]]
        if len(res) < 50:
            return mask
        _, noise_s = self._mad(res)
        noise_s = np.maximum(noise_s, np.float32(0.25 / 255.0)).astype(np.float32)
        grown_box = self._grow_faint_box(np.ascontiguousarray(mask[box]), np.ascontiguousarray(z[box]),
                                         np.ascontiguousarray(img[box]), np.ascontiguousarray(bg[box]), noise_s)
        grown = mask.copy()
        grown[box] = grown_box
        added = (grown > 0) & (mask == 0)
        np.putmask(score, added, np.maximum(score, np.float32(0.55)))
        return grown

    def _grow_faint_box(self, mask: np.ndarray, z: np.ndarray, img: np.ndarray, bg: np.ndarray,
                        noise_s: np.ndarray) -> np.ndarray:
        wt = np.float32(self.weak_threshold)
        g = cv2.getGaussianKernel(5, 1.0).astype(np.float32)
        diff = cv2.subtract(img, bg)
        near = cv2.dilate(z * mask.astype(np.float32), self._kernel5)
        faint_edge = (near > 0) & (near < 6.0 * wt)
        grown = mask.copy()
        for _ in range(8):  # grow a few pixels, one ring at a time
            ring = (cv2.dilate(grown, self._kernel3) > 0) & (grown == 0) & faint_edge
            if not ring.any():
                break
            outside = (grown == 0).astype(np.float32)
            ys, xs = np.nonzero(ring)
            wsum = cv2.sepFilter2D(outside, -1, g, g)[ys, xs]
            part = cv2.sepFilter2D(diff * outside[..., None], -1, g, g)[ys, xs]
            # outside-only sum (conservative next to the object: the missing weight counts as 0)
            zs = np.sqrt(np.square(part / noise_s.reshape(1, 3)).sum(-1))
            mean = part / np.maximum(wsum, np.float32(1e-3))[:, None]
            b = bg[ys, xs]
            keep = zs > wt
            if self.shadow_ratio is not None:
                keep &= ~_shadow_flags(b + mean, b, noise_s, self.shadow_ratio)
            ring[ys[~keep], xs[~keep]] = False
            if not ring.any():
                break
            grown[ring] = 1
            near = cv2.dilate(z * grown.astype(np.float32), self._kernel5)
            faint_edge = (near > 0) & (near < 6.0 * wt)
        return grown

    def _grow_shaded(self, mask: np.ndarray, score: np.ndarray, img: np.ndarray, bg: np.ndarray,
                     noise: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Add the object's shaded rim (see ``shaded_rim`` and ``dark_rim``), in the object's
        bounding box. Returns the grown mask and the dark rim left out of it (``bool (H, W)``;
        None unless ``dark_rim`` is set and ``dark_rim_in_mask`` is False)."""
        x0, y0, x1, y1 = _box_around(mask, 8)
        box = (slice(y0, y1), slice(x0, x1))
        min_distance = 4.0 if self.weak_threshold is None else float(self.weak_threshold)
        img_b, bg_b = np.ascontiguousarray(img[box]), np.ascontiguousarray(bg[box])
        grown = _grow_shaded_box(np.ascontiguousarray(mask[box]), img_b, bg_b, noise,
                                 min_distance=min_distance, shadow_ratio=self.shadow_ratio, kernel=self._kernel3,
                                 step=self.shaded_rim_step)
        rim = None
        if self.dark_rim is not None:
            dark = _grow_dark_rim_box(grown, img_b, bg_b, noise, coverage=self.dark_rim,
                                      min_distance=min_distance, shadow_ratio=self.shadow_ratio,
                                      deep_ratio=self.deep_shadow_ratio or self.shadow_ratio)
            if self.dark_rim_in_mask:
                grown = dark
            else:
                rim = np.zeros(mask.shape, bool)
                rim[box] = (dark > 0) & (grown == 0)
        out = mask.copy()
        out[box] = grown
        added = (out > 0) & (mask == 0)
        np.putmask(score, added, np.maximum(score, np.float32(0.55)))
        return out, rim

    def __call__(self, frame: np.ndarray, *, name: str | None = None) -> np.ndarray:
        """Segment one frame; returns the ``bool (H, W)`` mask (see :meth:`segment`)."""
        return self.segment(frame, name=name).mask


def _shadow_test(fb: np.ndarray, bb: np.ndarray, ff: np.ndarray, ratio: float) -> np.ndarray:
    """Whether a colour ``f`` is the background ``b`` darkened by a ratio in ``[ratio, 1]``
    with its chromaticity kept, from the noise-weighted products ``f.b``, ``b.b`` (plus a
    tiny epsilon) and ``f.f`` (any matching shapes)."""
    alpha = fb / bb
    cd2 = ff - fb * alpha  # |f - alpha b|^2 in noise units
    # Chromaticity kept: within noise (4 sigma) or within 4 % of the shaded colour.
    chroma_ok = (cd2 <= 16.0) | (cd2 <= np.float32(0.04**2) * (alpha * alpha) * bb)
    return (alpha >= ratio) & (alpha <= 1.0) & chroma_ok


def _inverse_variance(sigma: np.ndarray) -> np.ndarray:
    """``(1, 3)`` float32 weights ``1 / sigma**2`` of a per-channel noise ``sigma (3,)``
    (computed in float64), for squared colour distances in noise units."""
    return (1.0 / np.square(sigma.astype(np.float64))).astype(np.float32).reshape(1, 3)


def _shadow_flags(f: np.ndarray, b: np.ndarray, sigma: np.ndarray, ratio: float) -> np.ndarray:
    """The shadow test for colours ``f, b (N, 3)`` (noise ``sigma (3,)``): ``(N,)`` bool."""
    wts = _inverse_variance(sigma)
    return _shadow_test((f * b * wts).sum(-1), (b * b * wts).sum(-1) + np.float32(1e-12),
                        (f * f * wts).sum(-1), ratio)


def _shadow_line_distance(f: np.ndarray, b: np.ndarray, bb: np.ndarray, ratio: float) -> np.ndarray:
    """``(N,)`` distance of colours ``f (N, 3)`` to the background ``b (N, 3)`` darkened by
    a factor in ``[ratio, 1]`` (its shadow line), ``bb`` the squared norms of ``b``."""
    nb = np.sqrt(bb)
    t = np.clip((f * b).sum(-1) / np.maximum(nb, 1e-6), ratio * nb, nb)
    return np.linalg.norm(f - (t / np.maximum(nb, 1e-6))[:, None] * b, axis=-1)


_CROSS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
_NEIGHBOURS = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float32)


def _neighbour_mean(img: np.ndarray, inside: np.ndarray, count: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``(h, w, C)``: each pixel's mean colour of ``img (h, w, C)`` over its neighbours (the
    ``kernel``'s, e.g. :data:`_CROSS`) in ``inside (h, w)`` float 0/1; ``count (h, w)`` their
    number (``inside`` filtered by ``kernel``); 0 where there are none."""
    total = cv2.filter2D(img * inside[..., None], -1, kernel, borderType=cv2.BORDER_CONSTANT)
    total /= np.maximum(count, np.float32(1.0))[..., None]
    return total


def _grow_dark_rim_box(mask: np.ndarray, img: np.ndarray, bg: np.ndarray, noise: np.ndarray, *,
                       coverage: float, min_distance: float, shadow_ratio: float | None,
                       deep_ratio: float | None, rings: int = 3, sigma: float = 1.0) -> np.ndarray:
    """Grow ``mask (h, w) uint8`` by the pixels of a rim whose shading line passes through
    the background (see ``Segmenter(dark_rim=...)``), one ring at a time.

    Colours in noise units (``noise (3,)``). For a ring pixel 4-adjacent to the mask: ``n``
    the mean colour of its 4-adjacent mask pixels; ``f`` its colour and ``n`` averaged along
    the ring (Gaussian weights, ``sigma`` px, over the ring's pixels only, so that the
    decision follows the edge rather than each pixel's noise), ``b`` its background. It
    joins when the background lies within ``min_distance`` of the shading line ``{s n}``,
    ``(f - b).(n - b) > coverage |n - b|^2``, ``|f - b|`` exceeds ``min_distance`` times the
    noise of the average, ``f`` is nearer the line from ``b`` to ``n`` than the background
    darkened down to ``deep_ratio``, and ``f`` is not the background darkened down to
    ``shadow_ratio`` with its chromaticity kept.
    """
    wts = (1.0 / noise.astype(np.float32)).reshape(1, 1, 3)
    imgw, bgw = img * wts, bg * wts
    g = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma)) + 1, sigma).astype(np.float32)
    g2 = (g * g).astype(np.float32)
    grown = mask.copy()
    for _ in range(rings):
        gf = grown.astype(np.float32)
        cnt = cv2.filter2D(gf, -1, _CROSS, borderType=cv2.BORDER_CONSTANT)
        ring = ((cnt > 0) & (grown == 0)).astype(np.float32)
        ys, xs = np.nonzero(ring)
        if len(ys) == 0:
            break
        inner = _neighbour_mean(imgw, gf, cnt, _CROSS)
        den = np.maximum(cv2.sepFilter2D(ring, -1, g, g)[ys, xs], 1e-6)
        scale = np.sqrt(np.maximum(cv2.sepFilter2D(ring, -1, g2, g2)[ys, xs], 1e-12)) / den
        f = cv2.sepFilter2D(imgw * ring[..., None], -1, g, g)[ys, xs] / den[:, None]
        n = cv2.sepFilter2D(inner * ring[..., None], -1, g, g)[ys, xs] / den[:, None]
        b = bgw[ys, xs]
        d, e = f - b, n - b
        a = (d * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-12)
        bb, bn, nn = (b * b).sum(-1), (b * n).sum(-1), (n * n).sum(-1)
        d_bg_line = np.sqrt(np.maximum(bb - bn * bn / np.maximum(nn, 1e-12), 0.0))
        ok = (a > coverage) & (d_bg_line <= min_distance) & (np.linalg.norm(d, axis=-1) > min_distance * scale)
        if deep_ratio is not None:
            ok &= np.linalg.norm(d - a[:, None] * e, axis=-1) < _shadow_line_distance(f, b, bb, deep_ratio)
        if shadow_ratio is not None:
            ok &= ~_shadow_test((f * b).sum(-1), bb + np.float32(1e-12), (f * f).sum(-1), shadow_ratio)
        if not ok.any():
            break
        grown[ys[ok], xs[ok]] = 1
    return grown


def _box_around(mask: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the bounding box of ``mask``'s nonzero pixels grown by
    ``margin`` px, clipped to the image (end-exclusive)."""
    h, w = mask.shape
    bx, by, bw, bh = cv2.boundingRect(mask)
    return max(bx - margin, 0), max(by - margin, 0), min(bx + bw + margin, w), min(by + bh + margin, h)


def _grow_shaded_box(mask: np.ndarray, img: np.ndarray, bg: np.ndarray, noise: np.ndarray, *,
                     min_distance: float, shadow_ratio: float | None, kernel: np.ndarray,
                     step: float | None = None, rings: int = 3, sigma: float = 1.5) -> np.ndarray:
    """Grow ``mask (h, w) uint8`` by the pixels of the object's shaded rim, one ring at a time.

    All colours are compared in noise units (``noise (3,)`` per channel). ``c``: the local
    object colour, a Gaussian average (``2 sigma`` px) of the object's interior. A ring
    pixel's colour ``f`` is its Gaussian average (``sigma`` px) over the same ring only (so
    it never mixes object and background across the edge), with the noise of that average.
    It is unmixed as ``f = (1 - a) b + a s c`` (coverage ``a``, shade ``s``) and joins the
    object when ``a > 0.5``, ``0 <= s <= 1.5``, ``f`` is more than ``min_distance`` noise
    units from ``b`` and that fit is closer than the background's shadow line. With
    ``step``, also when ``(f - b).(n - b) >= step |n - b|^2`` for ``n`` the mean colour of
    its 8 neighbours already in the mask, averaged along the ring like ``f``: it
    carries at least ``step`` of their difference from the background (a pixel beyond a
    sharp edge, however tinted, carries little of it), or it is darker than the background
    along ``c`` by more than ``min_distance`` noise units of its average (a shade below the
    background's brightness, which no mixing of object and background gives).
    """
    wts = (1.0 / noise.astype(np.float32)).reshape(1, 1, 3)
    imgw = img * wts
    core = cv2.erode(mask, kernel)
    if not core.any():
        return mask
    cf = core.astype(np.float32)
    den_c = cv2.GaussianBlur(cf, (0, 0), 2.0 * sigma)
    num_c = cv2.GaussianBlur(imgw * cf[..., None], (0, 0), 2.0 * sigma)
    g = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma)) + 1, sigma).astype(np.float32)
    g2 = (g * g).astype(np.float32)
    wts1 = wts.reshape(1, 3)
    grown = mask.copy()
    for _ in range(rings):
        ring = ((cv2.dilate(grown, kernel) > 0) & (grown == 0) & (den_c > 1e-3)).astype(np.float32)
        ys, xs = np.nonzero(ring)
        if len(ys) == 0:
            break
        den = cv2.sepFilter2D(ring, -1, g, g)[ys, xs]
        den2 = cv2.sepFilter2D(ring, -1, g2, g2)[ys, xs]
        f = cv2.sepFilter2D(imgw * ring[..., None], -1, g, g)[ys, xs] / np.maximum(den, 1e-6)[:, None]
        scale = np.sqrt(np.maximum(den2, 1e-12)) / np.maximum(den, 1e-6)  # noise of the average
        c = num_c[ys, xs] / np.maximum(den_c[ys, xs], 1e-6)[:, None]
        b = bg[ys, xs] * wts1
        d = f - b
        bb = (b * b).sum(-1)
        bc = (b * c).sum(-1)
        cc = (c * c).sum(-1)
        # the background's own distance to the shading line {s c}: shade and background
        # cannot be told apart where the object's chromaticity is the background's
        d_bg_line = np.sqrt(np.maximum(bb - bc * bc / np.maximum(cc, 1e-12), 0.0))
        rb = (d * b).sum(-1)
        rc = (d * c).sum(-1)
        det = bb * cc - bc * bc
        ok_det = det > 1e-6 * bb * cc
        det = np.where(ok_det, det, 1.0)
        a = (-rb * cc + bc * rc) / det  # coverage
        beta = (-bc * rb + bb * rc) / det  # coverage * shade
        ok = (ok_det & (np.linalg.norm(d, axis=-1) > min_distance * scale) & (a > 0.5)
              & (beta >= 0.0) & (beta <= 1.5 * a) & (d_bg_line > min_distance * scale))
        if step is not None:
            gf = grown.astype(np.float32)
            cnt = cv2.filter2D(gf, -1, _NEIGHBOURS, borderType=cv2.BORDER_CONSTANT)
            inner = _neighbour_mean(imgw, gf, cnt, _NEIGHBOURS)
            n = cv2.sepFilter2D(inner * ring[..., None], -1, g, g)[ys, xs] / np.maximum(den, 1e-6)[:, None]
            e = n - b
            # a rim darker than the background (shaded below it) is exempt: beyond a bright
            # inner neighbour it carries a negative share of its difference
            darker = rc < -min_distance * scale * np.sqrt(cc)
            ok &= ((d * e).sum(-1) >= step * (e * e).sum(-1)) | darker
        if shadow_ratio is not None:
            # a darkening of the background that keeps its chromaticity is a shadow
            d_shadow = _shadow_line_distance(f, b, bb, shadow_ratio)
            fit = np.linalg.norm(d + a[:, None] * b - beta[:, None] * c, axis=-1)
            ok &= fit < d_shadow
        if not ok.any():
            break
        grown[ys[ok], xs[ok]] = 1
    return grown


def segment_foreground(frame: np.ndarray, *, name: str | None = None, **options) -> np.ndarray:
    """Silhouette of the object in one frame, without a user mask.

    Args:
        frame: ``uint8 (H, W, 3)`` RGB (or ``(H, W)`` grayscale).
        name: how to call the frame in error messages.
        **options: keyword options of :class:`Segmenter` (``degree``, ``shadow_ratio``,
            ``keep_ratio``, ...).

    Returns:
        ``bool (H, W)`` mask, ``True`` on the object.

    Raises:
        InputError: no object found, or it covers nearly the whole image.
    """
    return Segmenter(**options).segment(frame, name=name).mask


def foreground_score(frame: np.ndarray, *, name: str | None = None, **options) -> np.ndarray:
    """Continuous foreground score of one frame: ``float32 (H, W)`` in ``[0, 1]``.

    ``0.5`` lies on the object's edge (the middle of the blurred step between background
    and object, whatever the local contrast), so the 0.5 level line is a sub-pixel
    contour; see :func:`torch_artseg.io.contours.extract_contour`. Options and errors as
    :func:`segment_foreground`.
    """
    return Segmenter(**options).segment(frame, name=name).score


def largest_component(mask: np.ndarray, *, open_px: int = 1) -> np.ndarray:
    """The largest 8-connected component of ``mask (H, W)`` after a morphological opening
    of radius ``open_px`` (removes thin rims left where another object was cut away).

    Returns:
        ``bool (H, W)``; all False for an empty mask.
    """
    m = (np.asarray(mask) != 0).astype(np.uint8)
    if open_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    kept, _ = _keep_components(m, 1.0)
    return kept.astype(bool)


def components(mask: np.ndarray, *, min_fraction: float = 0.05) -> list[np.ndarray]:
    """The 8-connected components of ``mask (H, W)`` whose area is at least
    ``min_fraction`` of the largest one's, largest first (e.g. the pieces of an object that
    an occluder cuts in two).

    Returns:
        a list of ``bool (H, W)`` masks; empty for an empty mask.
    """
    if not 0.0 <= min_fraction <= 1.0:
        raise ValueError(f"min_fraction: expected a value in [0, 1], got {min_fraction}")
    m = (np.asarray(mask) != 0).astype(np.uint8)
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return []
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(-areas)
    return [lab == (k + 1) for k in order if areas[k] >= min_fraction * areas[order[0]]]


def components_touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """``bool (H, W)``: the 8-connected components of ``mask (H, W)`` that hold at least
    one pixel of ``seeds (H, W)`` (e.g. the pieces of a silhouette that a part reaches,
    leaving out a separate patch of background taken for object)."""
    m = (np.asarray(mask) != 0).astype(np.uint8)
    s = np.asarray(seeds) != 0
    if m.ndim != 2 or s.shape != m.shape:
        raise ValueError(f"mask, seeds: expected two (H, W) arrays of one shape, got {m.shape} and {s.shape}")
    n, lab = cv2.connectedComponents(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    hit = np.zeros(n, bool)
    hit[np.unique(lab[s & (m > 0)])] = True
    hit[0] = False
    return hit[lab]


def within_distance(mask: np.ndarray, distance: float) -> np.ndarray:
    """``bool (H, W)``: the pixels within ``distance`` px (Euclidean, between pixel
    centres) of a pixel of ``mask (H, W)``, the mask's own included (all False for an
    empty mask).

    Raises:
        ValueError: ``mask`` not 2D, or ``distance`` negative or not finite.
    """
    m = np.asarray(mask) != 0
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    if not (np.isfinite(distance) and distance >= 0):
        raise ValueError(f"distance: expected a finite number >= 0, got {distance!r}")
    if not m.any():
        return np.zeros(m.shape, bool)
    d = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return d <= distance
