"""Ordered, uniformly sampled, sub-pixel outer contours of binary silhouettes.

Conventions (used by every function here):

* Points are ``(x, y)`` in pixels, ``x`` = column, ``y`` = row, origin at the centre of
  the top-left pixel (OpenCV's convention), as ``float64`` arrays ``(..., N, 2)``.
* A contour is a closed polygon: point ``N-1`` connects back to point ``0`` (the first
  point is not repeated).
* Orientation: contours returned by :func:`extract_contour` run **counter-clockwise as
  seen on the screen** (y pointing down). In the numbers ``(x, y)`` that is a *negative*
  shoelace area, ``A = 1/2 sum(x_i y_{i+1} - x_{i+1} y_i) < 0`` (see
  :func:`signed_area`). Reverse the point order (``points[::-1]``) to get the opposite
  orientation, e.g. the positive (counter-clockwise in a right-handed x-y frame) one.
* Tangent at point ``i``: direction of ``p_{i+1} - p_{i-1}``; outward normal: the tangent
  rotated by 90 degrees towards the outside, whichever the orientation.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "extract_contour",
    "resample_contour",
    "signed_area",
    "contour_normals",
    "contour_tangent_angles",
    "points_away_from",
    "points_inside_image",
]


def _as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., N, 2), got {p.shape}")
    if p.shape[-2] < 3:
        raise ValueError(f"{name}: expected a closed contour of at least 3 points, got {p.shape[-2]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: expected finite coordinates, got NaN/inf")
    return p


def signed_area(points: np.ndarray) -> np.ndarray:
    """Shoelace area of closed polygons.

    Args:
        points: ``(..., N, 2)`` polygon vertices ``(x, y)``.

    Returns:
        ``(...)`` float64 ``1/2 sum(x_i y_{i+1} - x_{i+1} y_i)`` in square pixels. With
        image coordinates (y down) a polygon that runs counter-clockwise on screen has a
        **negative** area.
    """
    p = _as_points(points)
    q = np.roll(p, -1, axis=-2)
    return 0.5 * np.sum(p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1], axis=-1)


def _tangents(p: np.ndarray, half_window: int = 1) -> np.ndarray:
    """Unit tangents ``p_{i+k} - p_{i-k}`` (closed curves), ``(..., N, 2)``."""
    t = np.roll(p, -half_window, axis=-2) - np.roll(p, half_window, axis=-2)
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    return t / np.where(n > 0, n, 1.0)


def contour_normals(points: np.ndarray, *, half_window: int = 1) -> np.ndarray:
    """Outward unit normals of closed contours.

    Args:
        points: ``(..., N, 2)`` contour points ``(x, y)``, either orientation.
        half_window: the tangent at ``i`` is the direction of ``p[i+k] - p[i-k]`` with
            ``k = half_window`` (default 1, central differences; larger smooths).

    Returns:
        ``(..., N, 2)`` float64 unit vectors pointing out of the enclosed region.
    """
    p = _as_points(points)
    if not isinstance(half_window, (int, np.integer)) or half_window < 1:
        raise ValueError(f"half_window: expected an int >= 1, got {half_window!r}")
    t = _tangents(p, int(half_window))
    # For a negative shoelace area (screen-CCW with y down) the outside lies to the
    # (-ty, tx) side; flip for the other orientation.
    s = np.where(signed_area(p) < 0, 1.0, -1.0)[..., None, None]
    return s * np.stack([-t[..., 1], t[..., 0]], axis=-1)


def contour_tangent_angles(points: np.ndarray, *, unwrap: bool = False) -> np.ndarray:
    """Direction of the tangent at each contour point, in radians.

    Args:
        points: ``(..., N, 2)`` closed contour points ``(x, y)``.
        unwrap: if True, remove the ``2 pi`` jumps along the contour (``np.unwrap``), so
            that a simple closed curve's angles change by ``-/+ 2 pi`` in total.

    Returns:
        ``(..., N)`` float64 ``atan2(dy, dx)`` of ``p[i+1] - p[i-1]``, in ``(-pi, pi]``
        unless ``unwrap``. Angles are measured in image coordinates (x right, y down),
        i.e. clockwise on screen.
    """
    p = _as_points(points)
    d = np.roll(p, -1, axis=-2) - np.roll(p, 1, axis=-2)
    ang = np.arctan2(d[..., 1], d[..., 0])
    return np.unwrap(ang, axis=-1) if unwrap else ang


def resample_contour(points: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Resample a closed polyline at uniform arc length.

    Args:
        points: ``(N, 2)`` closed polyline ``(x, y)``.
        spacing: target distance between consecutive points in pixels (> 0). The actual
            spacing is ``perimeter / M`` with ``M = max(3, round(perimeter / spacing))``.

    Returns:
        ``(M, 2)`` float64 points, starting at ``points[0]``, in the same orientation.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"points: expected shape (N >= 2, 2), got {p.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing: expected > 0, got {spacing}")
    closed = np.concatenate([p, p[:1]], axis=0)
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])  # drop repeated vertices
    closed = closed[keep]
    if len(closed) < 3:
        raise ValueError("points: the polyline is degenerate (fewer than 2 distinct points)")
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    perim = cum[-1]
    m = max(3, int(round(perim / spacing)))
    s = np.arange(m) * (perim / m)
    x = np.interp(s, cum, closed[:, 0])
    y = np.interp(s, cum, closed[:, 1])
    return np.stack([x, y], axis=1)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of float32 ``img`` at float ``x, y`` (same shape), edge-replicated."""
    shape = x.shape
    xf = x.astype(np.float32).reshape(-1)
    yf = y.astype(np.float32).reshape(-1)
    out = np.empty(xf.shape, np.float32)
    chunk = 32000  # cv2.remap needs map sizes below 32767
    for i in range(0, len(xf), chunk):
        mx = xf[i : i + chunk].reshape(1, -1)
        my = yf[i : i + chunk].reshape(1, -1)
        out[i : i + chunk] = cv2.remap(
            img, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        ).reshape(-1)
    return out.reshape(shape)


def _refine(points: np.ndarray, score: np.ndarray, spacing: float, search: float) -> np.ndarray:
    """Move each point along its normal to the nearest descending 0.5 crossing of score."""
    k = max(1, int(round(2.0 / spacing)))
    if 2 * k >= len(points):
        k = max(1, (len(points) - 1) // 2)
    normals = contour_normals(points, half_window=k)
    step = 0.25
    offs = np.arange(-search, search + 0.5 * step, step)
    px = points[:, 0:1] + offs[None, :] * normals[:, 0:1]
    py = points[:, 1:2] + offs[None, :] * normals[:, 1:2]
    v = _bilinear(score, px, py).astype(np.float64)  # (N, K), inside -> outside
    a, b = v[:, :-1], v[:, 1:]
    cross = (a >= 0.5) & (b < 0.5)
    frac = np.where(cross, (a - 0.5) / np.where(cross, a - b, 1.0), 0.0)
    pos = offs[None, :-1] + frac * step
    dist = np.where(cross, np.abs(pos), np.inf)
    j = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    found = np.isfinite(dist[rows, j])
    shift = np.where(found, pos[rows, j], 0.0)
    return points + shift[:, None] * normals


def extract_contour(
    mask: np.ndarray,
    *,
    score: np.ndarray | None = None,
    spacing: float = 1.0,
    search: float = 2.0,
    iterations: int = 2,
) -> np.ndarray:
    """Outer boundary of the largest connected component of a mask, sub-pixel.

    Args:
        mask: ``(H, W)`` bool (or any numeric type, nonzero = object).
        score: optional ``(H, W)`` float map whose 0.5 level line is the object's edge
            (high inside), e.g. :func:`torch_artseg.io.silhouette.foreground_score` or an
            anti-aliased coverage image. Without it the mask itself, blurred by a
            Gaussian of 0.8 px, plays that role (the edge then lies half-way between
            object and background pixel centres).
        spacing: arc-length distance between consecutive points in pixels (default 1.0;
            the actual value is ``perimeter / N``, see :func:`resample_contour`).
        search: how far (pixels) each point may move along its normal (default 2.0).
        iterations: refinement rounds (move to the 0.5 level, resample; default 2).

    Returns:
        ``(N, 2)`` float64 points ``(x, y)``, uniformly spaced, counter-clockwise on
        screen (negative :func:`signed_area`), starting near the top-left of the outline
        (the topmost boundary pixel, leftmost among ties). 8-connected components.
        Where the object touches the image border the contour follows the outermost
        pixel centres.

    Raises:
        ValueError: the mask is not 2-D, has no foreground pixel, or ``score`` has
            another shape.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    if not spacing > 0:
        raise ValueError(f"spacing: expected > 0, got {spacing}")
    if not search > 0:
        raise ValueError(f"search: expected > 0, got {search}")
    m8 = (m != 0).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    if n <= 1:
        raise ValueError("mask: expected at least one foreground pixel, got an empty mask")
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    h, w = m8.shape
    bx, by, bw, bh = (int(v) for v in stats[best, :4])
    pad = int(np.ceil(search)) + 4
    x0, y0 = max(bx - pad, 0), max(by - pad, 0)
    x1, y1 = min(bx + bw + pad, w), min(by + bh + pad, h)
    comp = (lab[y0:y1, x0:x1] == best).astype(np.uint8)

    if score is None:
        sc = cv2.GaussianBlur(comp.astype(np.float32), (0, 0), 0.8)
    else:
        s = np.asarray(score)
        if s.shape != m.shape:
            raise ValueError(f"score: expected shape {m.shape} (the mask's), got {s.shape}")
        sc = np.ascontiguousarray(s[y0:y1, x0:x1], dtype=np.float32)

    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    chain = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    if len(np.unique(chain, axis=0)) < 3:
        # One or two pixels, or a one-pixel-thick line: use the pixel squares' outline.
        xs, ys = chain[:, 0], chain[:, 1]
        chain = np.array(
            [
                [xs.min() - 0.5, ys.min() - 0.5],
                [xs.min() - 0.5, ys.max() + 0.5],
                [xs.max() + 0.5, ys.max() + 0.5],
                [xs.max() + 0.5, ys.min() - 0.5],
            ]
        )
    # Start at the topmost (then leftmost) point, orient screen-CCW (negative area).
    start = int(np.lexsort((chain[:, 0], chain[:, 1]))[0])
    chain = np.roll(chain, -start, axis=0)
    if signed_area(chain) > 0:
        chain = np.concatenate([chain[:1], chain[:0:-1]], axis=0)
    pts = resample_contour(chain, spacing)
    for _ in range(max(0, int(iterations))):
        if len(pts) < 3:
            break
        pts = resample_contour(_refine(pts, sc, spacing, search), spacing)
    if signed_area(pts) > 0:  # refinement cannot flip a sane contour, but be safe
        pts = np.concatenate([pts[:1], pts[:0:-1]], axis=0)
    pts[:, 0] += x0
    pts[:, 1] += y0
    return pts


def points_away_from(points: np.ndarray, region: np.ndarray, *, distance: float = 2.0) -> np.ndarray:
    """Which contour points lie farther than ``distance`` px from every pixel of ``region``.

    Where an occluder is cut out of a silhouette, the silhouette's outline follows the
    occluder's edge for a while: those points are the occluder's, not the object's, and
    must exert no force on the models (the contour is missing there). ``distance`` is a
    tolerance of the pixel grid (the outline lies half a pixel off the cut pixels, and the
    cut is opened by a pixel), not a size.

    Args:
        points: ``(N, 2)`` float ``(x, y)`` pixel coordinates.
        region: ``bool (H, W)`` pixels (e.g. the occluder's).
        distance: px, > 0 (default 2.0).

    Returns:
        ``bool (N,)``: True where the point is farther than ``distance`` from ``region``
        (all True for an empty region).
    """
    p = _as_points(points)
    r = np.asarray(region)
    if r.ndim != 2:
        raise ValueError(f"region: expected a (H, W) mask, got shape {r.shape}")
    if not distance > 0:
        raise ValueError(f"distance: expected > 0, got {distance}")
    if not r.any():
        return np.ones(len(p), dtype=bool)
    dist = cv2.distanceTransform(np.where(r, 0, 255).astype(np.uint8), cv2.DIST_L2, 5)
    h, w = r.shape
    xi = np.clip(np.rint(p[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.rint(p[:, 1]).astype(int), 0, h - 1)
    return dist[yi, xi] > distance


def points_inside_image(points: np.ndarray, image_size: tuple[int, int], *, distance: float = 1.0) -> np.ndarray:
    """Which contour points lie farther than ``distance`` px inside the image's outermost
    pixel centres.

    Where an object runs out of the image its silhouette's outline follows the image
    border (:func:`extract_contour`): those points are where the picture ends, not the
    object, and must exert no force on the models. ``distance`` is a tolerance of the pixel
    grid (the sub-pixel refinement moves border points by up to about a pixel), not a size.

    Args:
        points: ``(N, 2)`` float ``(x, y)`` pixel coordinates (from the centre of the
            top-left pixel).
        image_size: ``(W, H)``.
        distance: px, >= 0 (default 1.0).

    Returns:
        ``bool (N,)``: True where ``distance < x < W - 1 - distance`` and likewise for y.
    """
    p = _as_points(points)
    if len(image_size) != 2 or min(int(v) for v in image_size) < 1:
        raise ValueError(f"image_size: expected (W, H) of positive ints, got {image_size!r}")
    if not distance >= 0:
        raise ValueError(f"distance: expected >= 0, got {distance}")
    w, h = (int(v) for v in image_size)
    x, y = p[:, 0], p[:, 1]
    return (x > distance) & (x < w - 1 - distance) & (y > distance) & (y < h - 1 - distance)
