import numpy as np
import pytest

from torch_artseg.io import PALETTE, colorize_labels, draw_overlay, labels_from_parts, part_color

H, W = 60, 90


def rect_poly(x0, y0, x1, y1):
    """Polygon whose inside holds exactly the pixel centres x0..x1, y0..y1 (inclusive)."""
    return np.array([[x0 - 0.4, y0 - 0.4], [x1 + 0.4, y0 - 0.4], [x1 + 0.4, y1 + 0.4], [x0 - 0.4, y1 + 0.4]])


def rect_signed_distance(x, y, r):
    """Signed distance of pixel centres to the axis-aligned rectangle r=(x0,y0,x1,y1) of
    pixel centres (negative inside: minus the depth)."""
    x0, y0, x1, y1 = r
    dx = np.maximum(np.maximum(x0 - x, x - x1), 0)
    dy = np.maximum(np.maximum(y0 - y, y - y1), 0)
    outside = np.hypot(dx, dy)
    depth = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y]) + 1
    return np.where(outside > 0, outside, -np.maximum(depth, 0))


def test_labels_two_overlapping_rectangles():
    ra, rb = (10, 15, 50, 40), (35, 20, 80, 45)
    mask = np.zeros((H, W), bool)
    mask[12:50, 8:84] = True  # covers both rectangles and some pixels outside both
    mask[0:3, 0:3] = True  # far from both, nearer to A
    lab = labels_from_parts(mask, [(3, rect_poly(*ra)), (7, rect_poly(*rb))])
    assert lab.dtype == np.uint8 and lab.shape == (H, W)
    yy, xx = np.mgrid[0:H, 0:W]
    sa, sb = rect_signed_distance(xx, yy, ra), rect_signed_distance(xx, yy, rb)
    in_a, in_b = sa < 0, sb < 0
    np.testing.assert_array_equal(lab[~mask], 0)
    only_a, only_b = mask & in_a & ~in_b, mask & in_b & ~in_a
    assert (lab[only_a] == 3).all() and (lab[only_b] == 7).all()
    # overlap and outside: the nearest / deepest part (skip near-ties)
    rest = mask & ~only_a & ~only_b & (np.abs(sa - sb) > 1.5)
    want = np.where(sa < sb, 3, 7)
    np.testing.assert_array_equal(lab[rest], want[rest])
    assert set(np.unique(lab[mask])) == {3, 7}
    assert lab[1, 1] == 3
    overlap = mask & in_a & in_b
    assert (lab[overlap] == 3).sum() > 0 and (lab[overlap] == 7).sum() > 0


def test_labels_edge_cases():
    mask = np.ones((10, 10), bool)
    assert (labels_from_parts(mask, []) == 0).all()
    assert (labels_from_parts(np.zeros((10, 10), bool), [(1, rect_poly(2, 2, 5, 5))]) == 0).all()
    lab = labels_from_parts(mask, [(5, rect_poly(2, 2, 5, 5))])
    assert (lab == 5).all()  # a single part takes every mask pixel
    with pytest.raises(ValueError, match="1..255"):
        labels_from_parts(mask, [(256, rect_poly(2, 2, 5, 5))])
    with pytest.raises(ValueError, match="shape"):
        labels_from_parts(mask, [(1, np.zeros((4, 3)))])


def test_draw_overlay():
    frame = np.full((H, W, 3), 40, np.uint8)
    before = frame.copy()
    outline = np.array([[10.0, 10.0], [40.0, 10.0], [40.0, 30.0], [10.0, 30.0]])
    out = draw_overlay(frame, parts=[(2, outline)], joints=[(60.0, 30.0)], data_points=np.array([[75.0, 50.0]]))
    np.testing.assert_array_equal(frame, before)
    assert out.dtype == np.uint8 and out.shape == frame.shape
    col = np.array(part_color(2))
    # the outline is drawn in the part's colour along the top edge (row 10)
    edge = out[10, 20:30].astype(int)
    assert np.abs(edge - col).sum(axis=1).max() < 40  # anti-aliased: nearly full colour
    pal = np.array(PALETTE)
    nearest = np.argmin(np.abs(edge[:, None, :] - pal[None]).sum(axis=2), axis=1)
    assert (nearest == 1).all()
    # far from the drawings the frame is unchanged
    np.testing.assert_array_equal(out[50:, :60], frame[50:, :60])
    # joint: bright ring around a dark centre
    assert out[30, 60].max() < 60
    assert out[26:35, 56:65].min(axis=2).max() > 200
    assert out[50, 75].min() > 150  # data point
    with pytest.raises(ValueError, match="frame"):
        draw_overlay(frame[..., 0], parts=[])


def test_colorize_and_palette():
    lab = np.array([[0, 1, 2], [11, 12, 255]], np.uint8)
    rgb = colorize_labels(lab)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].tolist() == [0, 0, 0]
    for (i, j) in [(0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]:
        assert tuple(rgb[i, j]) == part_color(int(lab[i, j]))
    assert part_color(1) == PALETTE[0] and part_color(1 + len(PALETTE)) == PALETTE[0]
    assert len(set(PALETTE)) == len(PALETTE)
    with pytest.raises(ValueError):
        part_color(0)
