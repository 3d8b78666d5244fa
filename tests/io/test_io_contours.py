import numpy as np
import pytest

from torch_artseg.io import (
    contour_normals,
    contour_tangent_angles,
    extract_contour,
    resample_contour,
    signed_area,
)

H, W = 90, 100
CX, CY, R = 48.37, 41.71, 23.3


def shoelace(p):
    """Independent reference: 1/2 sum of cross products (x_i, y_i) x (x_{i+1}, y_{i+1})."""
    q = np.roll(p, -1, axis=0)
    return 0.5 * np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1])


def disk_mask():
    yy, xx = np.mgrid[0:H, 0:W].astype(float)
    return (xx - CX) ** 2 + (yy - CY) ** 2 <= R**2


def chords(p):
    return np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)


@pytest.mark.parametrize("use_score", [False, True])
@pytest.mark.parametrize("spacing", [0.5, 1.0, 2.0])
def test_disk_boundary_accuracy_spacing_orientation(shapes, use_score, spacing):
    mask = disk_mask()
    score = shapes["coverage"](shapes["disk"](CX, CY, R), H, W).astype(np.float32) if use_score else None
    p = extract_contour(mask, score=score, spacing=spacing)
    assert p.dtype == np.float64 and p.ndim == 2 and p.shape[1] == 2
    err = np.hypot(p[:, 0] - CX, p[:, 1] - CY) - R
    assert np.abs(err).max() <= (0.3 if use_score else 0.7)
    # uniform arc-length spacing: N = round(perimeter / spacing)
    c = chords(p)
    assert abs(len(p) - 2 * np.pi * R / spacing) <= 0.02 * len(p) + 1
    assert c.min() >= 0.9 * spacing and c.max() <= 1.05 * spacing
    assert c.std() <= 0.03 * spacing
    # counter-clockwise on screen == negative shoelace area with y down
    a = shoelace(p)
    assert a < 0
    assert np.isclose(signed_area(p), a)
    assert abs(-a - np.pi * R**2) <= 0.01 * np.pi * R**2


def test_orientation_screen_ccw_explicit():
    # Starts at the top-left; along the top edge the contour moves left, along the
    # bottom edge right: counter-clockwise as seen on screen (y down).
    mask = np.zeros((40, 50), bool)
    mask[10:30, 5:45] = True
    p = extract_contour(mask)
    assert np.hypot(p[0, 0] - 4.5, p[0, 1] - 9.5) < 1.5
    i = int(np.argmin(np.hypot(p[:, 0] - 25, p[:, 1] - 9.5)))
    assert p[i, 1] == pytest.approx(9.5, abs=0.05)  # the crack between object and background
    assert p[(i + 1) % len(p), 0] < p[i, 0]
    j = int(np.argmin(np.hypot(p[:, 0] - 25, p[:, 1] - 29.5)))
    assert p[(j + 1) % len(p), 0] > p[j, 0]
    # every outline, whatever its shape, has the same sign
    L = np.zeros((40, 50), bool)
    L[5:35, 5:15] = True
    L[25:35, 5:40] = True
    for m in (mask, L, disk_mask()):
        assert shoelace(extract_contour(m)) < 0


def _rect_dist(p, cx, cy, a, b, th):
    c, s = np.cos(th), np.sin(th)
    u = (p[:, 0] - cx) * c + (p[:, 1] - cy) * s
    v = -(p[:, 0] - cx) * s + (p[:, 1] - cy) * c
    du, dv = np.abs(u) - a, np.abs(v) - b
    signed = np.hypot(np.maximum(du, 0), np.maximum(dv, 0)) + np.minimum(np.maximum(du, dv), 0)
    corner = np.hypot(np.abs(u) - a, np.abs(v) - b)
    return signed, corner


@pytest.mark.parametrize("theta", [0.0, 0.3, np.pi / 4])
def test_rectangle(shapes, theta):
    h, w = 80, 100
    args = (50.3, 39.6, 30.2, 15.7, theta)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    inside = shapes["box"](*args)
    mask = inside(xx, yy)
    cov = shapes["coverage"](inside, h, w).astype(np.float32)
    p = extract_contour(mask, score=cov)
    d, corner = _rect_dist(p, *args)
    away = corner > 2.0
    assert np.abs(d[away]).max() <= 0.3
    assert np.abs(d).max() <= 0.5  # the 0.5 level rounds the corners slightly
    p0 = extract_contour(mask)
    d0, corner0 = _rect_dist(p0, *args)
    assert np.abs(d0[corner0 > 2.0]).max() <= 0.7
    assert shoelace(p) < 0 and shoelace(p0) < 0


def test_largest_component_and_offset():
    mask = np.zeros((60, 80), bool)
    yy, xx = np.mgrid[0:60, 0:80]
    mask |= (xx - 20) ** 2 + (yy - 20) ** 2 <= 5**2
    mask |= (xx - 55) ** 2 + (yy - 35) ** 2 <= 15**2
    p = extract_contour(mask)
    r = np.hypot(p[:, 0] - 55, p[:, 1] - 35)
    assert np.abs(r - 15).max() < 0.8


def test_tiny_components():
    m = np.zeros((10, 10), bool)
    m[4, 6] = True
    p = extract_contour(m)
    assert len(p) >= 3 and shoelace(p) < 0
    assert np.allclose(p.mean(axis=0), [6, 4], atol=0.3)


def test_normals_and_tangents():
    p = extract_contour(disk_mask())
    n = contour_normals(p)
    radial = (p - [CX, CY]) / np.hypot(p[:, 0] - CX, p[:, 1] - CY)[:, None]
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert (n * radial).sum(axis=1).min() > 0.9
    # outward whatever the orientation
    n_rev = contour_normals(p[::-1])
    assert np.allclose(n_rev, n[::-1])
    # batch == per-item loop
    q = np.stack([p, p[::-1] * 0.5 + 3.0])
    nb = contour_normals(q)
    assert nb.shape == q.shape
    for i in range(2):
        assert np.allclose(nb[i], contour_normals(q[i]))
    assert np.allclose(signed_area(q), [signed_area(q[0]), signed_area(q[1])])
    # tangent angles: perpendicular to normals; one full turn, clockwise in y-down angles
    ang = contour_tangent_angles(p)
    t = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert np.abs((t * n).sum(axis=1)).max() < 1e-9
    steps = np.angle(np.exp(1j * np.diff(ang, append=ang[:1])))  # wrapped turning per step
    assert steps.sum() == pytest.approx(-2 * np.pi, abs=1e-6)
    un = contour_tangent_angles(p, unwrap=True)
    assert np.abs(np.diff(un)).max() < np.pi
    assert un[-1] - un[0] == pytest.approx(-2 * np.pi, abs=0.3)
    assert contour_tangent_angles(q).shape == (2, len(p))


def test_resample_square():
    sq = np.array([[0, 0], [0, 10], [10, 10], [10, 0]], float)
    r = resample_contour(sq, 1.0)
    assert len(r) == 40
    assert np.allclose(r[0], sq[0])
    on_edge = (np.isclose(r[:, 0], 0) | np.isclose(r[:, 0], 10) | np.isclose(r[:, 1], 0) | np.isclose(r[:, 1], 10))
    assert on_edge.all()
    assert np.allclose(chords(r), 1.0)
    assert np.sign(shoelace(r)) == np.sign(shoelace(sq))


def test_errors():
    with pytest.raises(ValueError, match="empty"):
        extract_contour(np.zeros((5, 5), bool))
    with pytest.raises(ValueError, match="shape"):
        extract_contour(np.ones((5, 5, 2), bool))
    with pytest.raises(ValueError, match="score"):
        extract_contour(np.ones((5, 5), bool), score=np.ones((4, 5)))
    with pytest.raises(ValueError, match="spacing"):
        extract_contour(np.ones((5, 5), bool), spacing=0)
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 2\)"):
        contour_normals(np.zeros((5, 3)))
