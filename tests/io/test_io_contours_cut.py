"""Contours cut by an occluder or the image border: points along the cut, pieces of a cut silhouette."""

import numpy as np
import pytest

from torch_artseg.io import extract_contour, points_away_from, points_inside_image
from torch_artseg.io.silhouette import components


def _bar():
    m = np.zeros((60, 120), bool)
    m[20:40, 10:110] = True
    return m


def test_points_along_the_cut_are_left_out():
    m = _bar()
    occ = np.zeros_like(m)
    occ[10:50, 50:70] = True  # an occluder across the bar
    left = m & ~occ
    pts = extract_contour(components(left)[0], spacing=1.0)
    keep = points_away_from(pts, occ)
    assert 0 < keep.sum() < len(pts)
    # the kept points are the bar's own edges: away from the occluder by more than 2 px
    assert (pts[keep, 0] < 50 - 2).all()
    # the dropped ones lie along the cut (x just left of the occluder)
    assert (np.abs(pts[~keep, 0] - 49.5) <= 3.0).all()
    assert points_away_from(pts, np.zeros_like(m)).all()
    with pytest.raises(ValueError):
        points_away_from(pts, occ[None])
    with pytest.raises(ValueError):
        points_away_from(pts, occ, distance=0.0)


def test_components_are_the_pieces_largest_first():
    m = _bar()
    m[:, 40:45] = False  # cut in two: 30 and 65 px long
    m[2:4, 2:4] = True  # a speck
    pieces = components(m, min_fraction=0.05)
    assert len(pieces) == 2
    assert pieces[0].sum() > pieces[1].sum() and pieces[0][30, 80] and pieces[1][30, 20]
    assert components(np.zeros_like(m)) == []
    with pytest.raises(ValueError):
        components(m, min_fraction=2.0)


def test_points_along_the_image_border_are_found():
    m = _bar()
    m[20:40, 0:10] = True  # the bar runs out of the image on the left
    pts = extract_contour(m, score=np.where(m, 1.0, -1.0), spacing=1.0)
    inside = points_inside_image(pts, (m.shape[1], m.shape[0]))
    assert 0 < (~inside).sum() < len(pts)
    # the outline along the border (x about 0, its sub-pixel corners up to 1.5 px out) is
    # left out; the bar's own edges are kept up to a pixel from the border
    assert (pts[~inside, 0] <= 1.0).all()
    assert ((pts[~inside, 1] >= 19.0) & (pts[~inside, 1] <= 40.0)).all()
    assert inside[pts[:, 0] > 1.0].all()
    # an outline clear of the border is all inside; the far borders count too
    assert points_inside_image(extract_contour(_bar(), spacing=1.0), (120, 60)).all()
    assert not points_inside_image(np.array([[5.0, 5.0], [118.5, 5.0], [5.0, 59.0]]), (120, 60))[1:].any()
    with pytest.raises(ValueError, match="image_size"):
        points_inside_image(pts, (0, 60))
    with pytest.raises(ValueError, match="distance"):
        points_inside_image(pts, (120, 60), distance=-1.0)
