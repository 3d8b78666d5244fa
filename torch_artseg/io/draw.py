"""Drawing overlays and rasterising part labels.

Images are ``uint8`` RGB ``(H, W, 3)``; points are ``(x, y)`` pixel coordinates with the
origin at the centre of the top-left pixel. Each part id has a fixed colour
(:func:`part_color`), the same in overlays and in :func:`colorize_labels`.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

__all__ = ["PALETTE", "part_color", "draw_overlay", "labels_from_parts", "colorize_labels"]

#: RGB colours of part ids 1, 2, 3, ... (cycled): distinct, readable on dark and light
#: backgrounds (Tableau-like).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (23, 190, 207),
    (227, 119, 194),
    (188, 189, 34),
    (140, 86, 75),
    (127, 127, 127),
)

_SHIFT = 4  # fractional bits for sub-pixel drawing
_SCALE = float(1 << _SHIFT)


def part_color(part_id: int) -> tuple[int, int, int]:
    """RGB colour of part ``part_id`` (>= 1): ``PALETTE[(part_id - 1) % len(PALETTE)]``."""
    if int(part_id) < 1:
        raise ValueError(f"part_id: expected an int >= 1, got {part_id}")
    return PALETTE[(int(part_id) - 1) % len(PALETTE)]


def _fixed(points: np.ndarray) -> np.ndarray:
    """(M, 2) float xy -> int32 fixed-point for OpenCV drawing with ``shift=_SHIFT``."""
    return np.round(np.asarray(points, np.float64) * _SCALE).astype(np.int32).reshape(-1, 1, 2)


def _numpy(x) -> np.ndarray:
    """float64 numpy array from an array-like or a (CPU/GPU, grad) torch tensor."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _check_outline(outline: np.ndarray, what: str) -> np.ndarray:
    o = _numpy(outline)
    if o.ndim != 2 or o.shape[1] != 2:
        raise ValueError(f"{what}: expected an outline of shape (M, 2), got {o.shape}")
    if not np.all(np.isfinite(o)):
        raise ValueError(f"{what}: expected finite coordinates, got NaN/inf")
    return o


def draw_overlay(
    frame: np.ndarray,
    *,
    parts: Sequence[tuple[int, np.ndarray]],
    joints: Sequence[tuple[float, float]] = (),
    data_points: np.ndarray | None = None,
    thickness: int | None = None,
    label_parts: bool = True,
) -> np.ndarray:
    """Draw fitted part outlines, joints and (optionally) data points on a frame.

    Args:
        frame: ``uint8 (H, W, 3)`` RGB; not modified.
        parts: ``(part_id, outline)`` pairs; ``outline`` ``(M, 2)`` float ``(x, y)``
            (numpy or torch) is drawn as a closed anti-aliased polyline in the part's
            colour.
        joints: ``(x, y)`` joint positions, drawn as white-ringed dots.
        data_points: optional ``(K, 2)`` data points ``(x, y)`` drawn as small light dots.
        thickness: line thickness in pixels; default ``max(1, round(min(H, W) / 240))``.
        label_parts: write each part's id next to its outline (default True).

    Returns:
        A new ``uint8 (H, W, 3)`` RGB image.
    """
    img = np.asarray(frame)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"frame: expected a uint8 array (H, W, 3), got {img.dtype} {img.shape}")
    out = np.ascontiguousarray(img).copy()
    h, w = out.shape[:2]
    th = int(thickness) if thickness is not None else max(1, int(round(min(h, w) / 240)))
    if data_points is not None:
        dp = _numpy(data_points).reshape(-1, 2)
        dp = dp[np.all(np.isfinite(dp), axis=1)]
        for p in _fixed(dp).reshape(-1, 2):
            cv2.circle(out, (int(p[0]), int(p[1])), int(_SCALE), (235, 235, 235), -1, cv2.LINE_AA, _SHIFT)
    for i, (pid, outline) in enumerate(parts):
        o = _check_outline(outline, f"parts[{i}] outline")
        color = part_color(pid)
        if len(o) >= 2:
            cv2.polylines(out, [_fixed(o)], True, color, th, cv2.LINE_AA, _SHIFT)
        if label_parts and len(o):
            c = o.mean(axis=0)
            scale = max(0.35, min(h, w) / 600.0)
            cv2.putText(
                out, str(int(pid)), (int(round(c[0])), int(round(c[1]))),
                cv2.FONT_HERSHEY_SIMPLEX, scale, color, max(1, th), cv2.LINE_AA,
            )
    r = max(2.0, 0.012 * min(h, w))
    for j in joints:
        j = _numpy(j).reshape(-1)
        x, y = float(j[0]), float(j[1])
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        cen = (int(round(x * _SCALE)), int(round(y * _SCALE)))
        cv2.circle(out, cen, int(round((r + th) * _SCALE)), (255, 255, 255), -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(out, cen, int(round(r * _SCALE)), (20, 20, 20), -1, cv2.LINE_AA, _SHIFT)
    return out


def labels_from_parts(mask: np.ndarray, parts: Sequence[tuple[int, np.ndarray]]) -> np.ndarray:
    """Label every silhouette pixel with the part whose outline contains it.

    Each outline polygon is rasterised (``cv2.fillPoly`` with sub-pixel vertices: a pixel
    is inside when its centre is, up to OpenCV's rounding of each scan-line span to the
    nearest pixel, i.e. within half a pixel at the edges). A mask pixel inside exactly
    one polygon gets that part's id; a pixel inside none or several goes to the part of
    smallest signed distance (distance to the polygon outside it, minus the depth inside
    it; Euclidean distance transforms), i.e. to the nearest part or, where parts
    overlap, to the one it lies deepest in. Pixels outside the mask are 0.

    Args:
        mask: ``(H, W)`` bool (nonzero = object).
        parts: ``(part_id, outline)`` pairs; ids in ``1..255``, ``outline`` ``(M, 2)``
            float ``(x, y)`` closed polygon.

    Returns:
        ``uint8 (H, W)`` labels (all 0 if ``parts`` is empty).
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected shape (H, W), got {m.shape}")
    h, w = m.shape
    labels = np.zeros((h, w), np.uint8)
    ids = []
    for i, (pid, _) in enumerate(parts):
        if not 1 <= int(pid) <= 255:
            raise ValueError(f"parts[{i}]: part id must be in 1..255 for uint8 labels, got {pid}")
        ids.append(int(pid))
    m8 = (m != 0).astype(np.uint8)
    if not ids or not m8.any():
        return labels
    # Work in the bounding box of the mask (plus a margin).
    x, y, bw, bh = cv2.boundingRect(m8)
    pad = 2
    x0, y0, x1, y1 = max(x - pad, 0), max(y - pad, 0), min(x + bw + pad, w), min(y + bh + pad, h)
    sub = m8[y0:y1, x0:x1].astype(bool)
    offset = np.array([x0, y0], np.float64)
    shape = (y1 - y0, x1 - x0)
    inside = np.zeros((len(ids),) + shape, np.uint8)
    for k, (_, outline) in enumerate(parts):
        o = _check_outline(outline, f"parts[{k}] outline")
        if len(o) >= 3:
            cv2.fillPoly(inside[k], [_fixed(o - offset)], 1, cv2.LINE_8, _SHIFT)
    count = inside.sum(axis=0, dtype=np.uint8)
    ids_arr = np.asarray(ids, np.uint8)
    out = np.zeros(shape, np.uint8)
    single = sub & (count == 1)
    if single.any():
        out[single] = ids_arr[np.argmax(inside[:, single], axis=0)]
    todo = sub & (count != 1)
    if todo.any():
        need_in = bool((sub & (count > 1)).any())
        need_out = bool((sub & (count == 0)).any())
        sd = np.empty((len(ids),) + shape, np.float32)
        for k in range(len(ids)):
            d = np.zeros(shape, np.float32)
            ins = inside[k]
            if need_out:
                if ins.any():
                    d += cv2.distanceTransform(1 - ins, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
                else:
                    d += np.float32(np.hypot(*shape) + 1.0)  # empty polygon: farthest
            if need_in:
                d -= cv2.distanceTransform(ins, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            sd[k] = d
        out[todo] = ids_arr[np.argmin(sd[:, todo], axis=0)]
    labels[y0:y1, x0:x1] = out
    return labels


def colorize_labels(labels: np.ndarray) -> np.ndarray:
    """RGB view of a label image: 0 black, part ``i`` in :func:`part_color` ``(i)``.

    Args:
        labels: ``uint8 (H, W)``.

    Returns:
        ``uint8 (H, W, 3)`` RGB.
    """
    lab = np.asarray(labels)
    if lab.ndim != 2 or lab.dtype != np.uint8:
        raise ValueError(f"labels: expected a uint8 array (H, W), got {lab.dtype} {lab.shape}")
    lut = np.zeros((256, 3), np.uint8)
    for i in range(1, 256):
        lut[i] = part_color(i)
    return lut[lab]
