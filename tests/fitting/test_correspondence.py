"""Tests of nearest-point correspondences on closed polylines and point sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_artseg.fitting.correspondence import Correspondence, closest_points

DTYPES = [torch.float32, torch.float64]


def _brute_polyline(data: np.ndarray, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point on a closed polyline, one datum and one segment at a time (float64)."""
    M = verts.shape[0]
    best_d = np.full(data.shape[0], np.inf)
    best_p = np.zeros_like(data)
    for i, p in enumerate(data):
        for j in range(M):
            a, b = verts[j], verts[(j + 1) % M]
            ab = b - a
            L2 = float(ab @ ab)
            s = 0.0 if L2 == 0 else min(1.0, max(0.0, float((p - a) @ ab) / L2))
            q = a + s * ab
            d = float((p - q) @ (p - q))
            if d < best_d[i]:
                best_d[i], best_p[i] = d, q
    return best_d, best_p


def _brute_points(data: np.ndarray, verts: np.ndarray) -> np.ndarray:
    return np.array([min(float((p - v) @ (p - v)) for v in verts) for p in data])


def _star_polygon(M: int, rng: np.random.Generator, d: int = 2) -> np.ndarray:
    """An irregular, non-convex closed polygon with uneven vertex spacing."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, size=M))
    r = rng.uniform(3.0, 10.0, size=M)
    pts = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    if d == 3:
        pts = np.concatenate([pts, rng.uniform(-2, 2, size=(M, 1))], -1)
    return pts + 50.0


def _problem(B=3, N=40, M=17, d=2, seed=0, dtype=torch.float64):
    rng = np.random.default_rng(seed)
    verts = np.stack([_star_polygon(M, rng, d) for _ in range(B)])
    data = 50.0 + rng.uniform(-14, 14, size=(B, N, d))
    return torch.as_tensor(data, dtype=dtype), torch.as_tensor(verts, dtype=dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("d", [2, 3])
def test_closed_matches_brute_force(dtype, d):
    data, verts = _problem(d=d, dtype=dtype, seed=d)
    c = closest_points(data, verts)
    assert isinstance(c, Correspondence)
    assert c.point.shape == data.shape and c.sq_dist.shape == data.shape[:2]
    assert c.index.dtype == torch.long and c.point.dtype == dtype
    rtol = 1e-4 if dtype == torch.float32 else 1e-10
    for b in range(data.shape[0]):
        ref_d, ref_p = _brute_polyline(data[b].double().numpy(), verts[b].double().numpy())
        np.testing.assert_allclose(c.sq_dist[b].double().numpy(), ref_d, rtol=rtol, atol=rtol)
        # the point is unique for data in general position
        np.testing.assert_allclose(c.point[b].double().numpy(), ref_p, rtol=rtol, atol=10 * rtol)
    # sq_dist is the distance to the returned point
    torch.testing.assert_close(c.sq_dist, (data - c.point).square().sum(-1))


def test_nearest_point_on_a_segment_whose_ends_are_not_the_nearest_vertices():
    # a long segment [(0,0), (10,0)] and a vertex at (5, 2.5): the datum (5, 0.8) is
    # nearer to the segment (0.8) than to any vertex (1.7 to (5, 2.5)), so searching
    # only the segments next to the nearest vertex would miss it
    verts = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [5.0, 2.5], [0.0, 5.0]]], dtype=torch.float64)
    data = torch.tensor([[[5.0, 0.8]]], dtype=torch.float64)
    c = closest_points(data, verts)
    torch.testing.assert_close(c.point, torch.tensor([[[5.0, 0.0]]], dtype=torch.float64))
    assert float(c.sq_dist) == pytest.approx(0.64)
    assert float(c.t) == pytest.approx(0.5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_index_and_t_locate_the_point(dtype):
    data, verts = _problem(B=2, N=60, M=11, dtype=dtype, seed=5)
    c = closest_points(data, verts)
    M = verts.shape[1]
    s = c.t - c.index.to(dtype)
    assert torch.all(s.abs() <= 0.5 + 1e-6)  # index is the nearer end of the winning segment
    lo = torch.floor(c.t).long()
    frac = (c.t - lo.to(dtype)).unsqueeze(-1)
    a = torch.gather(verts, 1, (lo % M).unsqueeze(-1).expand(-1, -1, 2))
    b = torch.gather(verts, 1, ((lo + 1) % M).unsqueeze(-1).expand(-1, -1, 2))
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(a + frac * (b - a), c.point, rtol=tol, atol=tol)


@pytest.mark.parametrize("closed", [True, False])
def test_chunking_gives_the_same_result(closed):
    data, verts = _problem(B=2, N=37, M=13, seed=7)
    full = closest_points(data, verts, closed=closed)
    for me in (1, 7, 26, 1000):
        part = closest_points(data, verts, closed=closed, max_elements=me)
        for x, y in zip(full, part):
            assert torch.equal(x, y)


@pytest.mark.parametrize("dtype", DTYPES)
def test_point_set_matches_brute_force(dtype):
    data, verts = _problem(d=3, dtype=dtype, seed=9)
    c = closest_points(data, verts, closed=False)
    rtol = 1e-4 if dtype == torch.float32 else 1e-10
    for b in range(data.shape[0]):
        ref = _brute_points(data[b].double().numpy(), verts[b].double().numpy())
        np.testing.assert_allclose(c.sq_dist[b].double().numpy(), ref, rtol=rtol, atol=rtol)
    torch.testing.assert_close(c.point, torch.gather(verts, 1, c.index.unsqueeze(-1).expand(-1, -1, 3)))
    assert torch.equal(c.t, c.index.to(dtype))


def test_dense_contour_data_near_the_curve():
    # the typical use: a finely sampled smooth contour and data close to it
    u = torch.arange(192, dtype=torch.float64) * (2 * math.pi / 192)
    verts = torch.stack([20 * torch.cos(u), 50 * torch.sin(u)], -1).unsqueeze(0) + 100
    g = torch.Generator().manual_seed(0)
    uu = torch.rand(1, 300, generator=g, dtype=torch.float64) * 2 * math.pi
    data = torch.stack([20 * torch.cos(uu), 50 * torch.sin(uu)], -1) + 100
    data = data + torch.randn(data.shape, generator=g, dtype=torch.float64)
    c = closest_points(data, verts)
    ref_d, _ = _brute_polyline(data[0].numpy(), verts[0].numpy())
    np.testing.assert_allclose(c.sq_dist[0].numpy(), ref_d, rtol=1e-10, atol=1e-10)


def test_index_hint_refines_on_adjacent_segments():
    data, verts = _problem(B=2, N=30, M=15, seed=11)
    c = closest_points(data, verts)
    h = closest_points(data, verts, index=c.index)
    torch.testing.assert_close(h.point, c.point)
    torch.testing.assert_close(h.sq_dist, c.sq_dist)
    # a fixed, possibly stale index still gives a point on a segment next to it
    stale = (c.index + 3) % verts.shape[1]
    s = closest_points(data, verts, index=stale)
    assert torch.all(s.sq_dist >= c.sq_dist - 1e-12)
    assert torch.all((s.t - stale.double()).abs() <= 1.0)
    with pytest.raises(TypeError, match="int64"):
        closest_points(data, verts, index=c.index.int())
    with pytest.raises(ValueError, match="index"):
        closest_points(data, verts, index=c.index[:, :5])


@pytest.mark.parametrize("closed", [True, False])
def test_gradcheck_wrt_data_and_samples(closed):
    data, verts = _problem(B=2, N=6, M=7, seed=13)
    data.requires_grad_(True)
    verts.requires_grad_(True)

    def f(x, v):
        c = closest_points(x, v, closed=closed)
        return c.point, c.sq_dist

    assert torch.autograd.gradcheck(f, (data, verts), eps=1e-6, atol=1e-6)


def test_gradient_of_distance_is_the_data_force():
    # d/d(data) of |d - x(d)|^2 is 2 (d - x): the correspondence moves tangentially only
    data, verts = _problem(B=1, N=25, M=9, seed=17)
    data.requires_grad_(True)
    c = closest_points(data, verts)
    (g,) = torch.autograd.grad(c.sq_dist.sum(), data)
    torch.testing.assert_close(g, 2 * (data - c.point).detach())


def test_input_errors():
    data, verts = _problem(B=2, N=5, M=6)
    with pytest.raises(ValueError, match="samples"):
        closest_points(data, verts[:1])
    with pytest.raises(ValueError, match="samples"):
        closest_points(data, verts[:, :1])
    with pytest.raises(ValueError, match="data"):
        closest_points(data[0], verts[0])
    with pytest.raises(TypeError, match="dtype"):
        closest_points(data, verts.float())
    with pytest.raises(TypeError, match="floating"):
        closest_points(data.long(), verts.long())
    with pytest.raises(ValueError, match="max_elements"):
        closest_points(data, verts, max_elements=0)


def test_empty_data():
    _, verts = _problem(B=2, N=1, M=6)
    c = closest_points(torch.zeros(2, 0, 2, dtype=torch.float64), verts)
    assert c.point.shape == (2, 0, 2) and c.index.shape == (2, 0)


def test_window_search_matches_full_search_for_small_moves():
    g = torch.Generator().manual_seed(3)
    u = torch.arange(64, dtype=torch.float64) * (2 * torch.pi / 64)
    samples = torch.stack([30 * torch.cos(u), 12 * torch.sin(u)], -1).unsqueeze(0)
    data = samples[:, ::2] * 1.05 + 0.3 * torch.randn(1, 32, 2, generator=g, dtype=torch.float64)
    full = closest_points(data, samples)
    moved = samples.roll(1, dims=1)  # the model's samples shift by one index
    ref = closest_points(data, moved)
    win = closest_points(data, moved, index=full.index, window=4)
    torch.testing.assert_close(win.sq_dist, ref.sq_dist)
    torch.testing.assert_close(win.point, ref.point)
    with pytest.raises(ValueError):
        closest_points(data, moved, index=full.index, window=0)


def test_vertex_search_is_exact_on_a_dense_contour():
    u = torch.arange(192, dtype=torch.float64) * (2 * math.pi / 192)
    verts = torch.stack([20 * torch.cos(u), 50 * torch.sin(u)], -1).unsqueeze(0) + 100
    g = torch.Generator().manual_seed(1)
    uu = torch.rand(1, 400, generator=g, dtype=torch.float64) * 2 * math.pi
    data = torch.stack([20 * torch.cos(uu), 50 * torch.sin(uu)], -1) + 100
    data = data + 2.0 * torch.randn(data.shape, generator=g, dtype=torch.float64)
    exact = closest_points(data, verts)
    fast = closest_points(data, verts, search="vertex")
    torch.testing.assert_close(fast.sq_dist, exact.sq_dist, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(fast.point, exact.point, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vertex_search_error_is_within_its_stated_bound(seed):
    # irregular, non-convex polygons with long segments: the vertex search may
    # miss, by at most min(l / 2, l^2 / (8 r)) in distance (l the longest segment)
    data, verts = _problem(B=4, N=200, M=13, seed=seed)
    exact = closest_points(data, verts)
    fast = closest_points(data, verts, search="vertex")
    r, dv = exact.sq_dist.sqrt(), fast.sq_dist.sqrt()
    seg = (torch.roll(verts, -1, 1) - verts).norm(dim=-1).amax(-1, keepdim=True)
    bound = torch.minimum(seg / 2, seg ** 2 / (8 * r.clamp_min(1e-12)))
    assert bool((dv >= r - 1e-9).all())
    assert bool((dv - r <= bound + 1e-9).all())
    assert bool((dv - r > 1e-9).any())  # the test polygons do make it miss somewhere


def test_unknown_search_is_rejected():
    data, verts = _problem()
    with pytest.raises(ValueError, match="search"):
        closest_points(data, verts, search="grid")
