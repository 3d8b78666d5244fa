"""Tests for torch_artseg.geometry.deformations (taper, Barr bending, the seed's piecewise bending)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

import torch_artseg
from torch_artseg.geometry.deformations import (BENDING, FIXED, RELOCATION, barr_bend, bending_zone, piecewise_bend,
                                                safe_sinc, safe_versinc, taper)

DTYPES = [torch.float32, torch.float64]
F64 = torch.float64


def _ref_eq2(points: np.ndarray, b0: float, b1: float, b2: float) -> np.ndarray:
    """The seed's eq. (1)-(2) written directly with 1/b0 (b0 != 0), one model."""
    e1, e2 = points[:, 0], points[:, 1]
    y0 = 0.5 * (b1 + b2)
    e2h = np.where(e2 <= b1, b1, np.where(e2 >= b2, b2, e2))
    th = b0 * (e2h - y0)
    s1 = np.cos(th) * (e1 - 1.0 / b0) + 1.0 / b0 + np.sin(th) * (e2 - e2h)
    s2 = -np.sin(th) * (e1 - 1.0 / b0) + y0 + np.cos(th) * (e2 - e2h)
    out = points.copy()
    out[:, 0], out[:, 1] = s1, s2
    return out


def _rand_points(gen: torch.Generator, shape, dim, dtype=F64) -> torch.Tensor:
    p = torch.rand(*shape, dim, generator=gen, dtype=F64) * 2.0 - 1.0
    p[..., 1] *= 1.5
    return p.to(dtype)


def _t(x, dtype=F64):
    return torch.as_tensor(x, dtype=dtype)


def test_public_reexport():
    assert torch_artseg.piecewise_bend is piecewise_bend


# --------------------------------------------------------------------------- piecewise bending: values


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", [2, 3])
def test_identity_at_zero_curvature_exactly(dtype, dim):
    gen = torch.Generator().manual_seed(0)
    pts = _rand_points(gen, (2, 3, 40), dim, dtype)
    zeros = torch.zeros(2, 3, dtype=dtype)
    b1 = torch.full((2, 3), -0.4, dtype=dtype)
    b2 = torch.full((2, 3), 0.6, dtype=dtype)
    out = piecewise_bend(pts, zeros, b1, b2)
    assert out.shape == pts.shape and out.dtype == dtype
    assert torch.equal(out, pts)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("b0,b1,b2", [(0.8, -0.5, 0.5), (-1.7, -0.2, 0.9), (0.3, -1.0, -0.1), (2.5, 0.0, 0.0)])
def test_matches_eq2_with_reciprocal(dim, b0, b1, b2):
    gen = torch.Generator().manual_seed(1)
    pts = _rand_points(gen, (60,), dim)
    got = piecewise_bend(pts, _t(b0), _t(b1), _t(b2))
    np.testing.assert_allclose(got.numpy(), _ref_eq2(pts.numpy(), b0, b1, b2), rtol=1e-12, atol=1e-12)


def test_batched_equals_per_item_and_float32():
    gen = torch.Generator().manual_seed(2)
    pts = _rand_points(gen, (4, 30), 2)
    b0 = torch.tensor([0.0, 1e-9, 0.7, -1.2], dtype=F64)
    b1 = torch.tensor([-0.5, -0.1, 0.2, -1.0], dtype=F64)
    b2 = torch.tensor([0.5, 0.3, 0.2, 0.4], dtype=F64)
    out = piecewise_bend(pts, b0, b1, b2)
    for i in range(4):
        torch.testing.assert_close(out[i], piecewise_bend(pts[i], b0[i], b1[i], b2[i]), rtol=0, atol=0)
    out32 = piecewise_bend(pts.float(), b0.float(), b1.float(), b2.float())
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out, rtol=0, atol=2e-6)


@pytest.mark.parametrize("b0", [0.0, 1e-4, 0.9, -2.0])
def test_continuous_at_zone_ends(b0):
    b1, b2 = -0.3, 0.5
    x = torch.linspace(-0.6, 0.6, 7, dtype=F64)
    for y_end in (b1, b2):
        for h in (1e-7, 1e-10):
            lo = torch.stack([x, torch.full_like(x, y_end - h)], -1)
            hi = torch.stack([x, torch.full_like(x, y_end + h)], -1)
            a = piecewise_bend(lo, _t(b0), _t(b1), _t(b2))
            b = piecewise_bend(hi, _t(b0), _t(b1), _t(b2))
            assert float((a - b).abs().max()) < 4 * h  # Lipschitz: no jump across y = b1, b2


def _rigid_fit(src: np.ndarray, dst: np.ndarray):
    """Least-squares rigid transform dst ~ src @ M.T + c (Kabsch), returning (M, c, max residual)."""
    ms, md = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - ms).T @ (dst - md))
    D = np.eye(src.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T))
    M = Vt.T @ D @ U.T
    c = md - ms @ M.T
    return M, c, np.abs(src @ M.T + c - dst).max()


@pytest.mark.parametrize("dim", [2, 3])
def test_end_zones_move_rigidly(dim):
    """Fixed (y <= b1) and relocation (y >= b2) zones: rigid motions by -+ b0 (b2 - b1) / 2.

    Note: with the seed's eq. (1)-(2) the bend is centred at y0 = (b1 + b2)/2, so the
    "fixed" zone is rotated by theta(b1) = -b0 (b2 - b1)/2 (the paper's text calls it
    unchanged; its formula does not keep it so). The cross-section at y0 is what stays put.
    """
    b0, b1, b2 = 1.3, -0.4, 0.6
    gen = torch.Generator().manual_seed(3)
    pts = _rand_points(gen, (400,), dim)
    out = piecewise_bend(pts, _t(b0), _t(b1), _t(b2)).numpy()
    p = pts.numpy()
    for mask, theta in ((p[:, 1] <= b1, b0 * (b1 - 0.5 * (b1 + b2))), (p[:, 1] >= b2, b0 * (b2 - 0.5 * (b1 + b2)))):
        src, dst = p[mask], out[mask]
        assert len(src) > 20
        d_src = np.linalg.norm(src[:, None] - src[None], axis=-1)
        d_dst = np.linalg.norm(dst[:, None] - dst[None], axis=-1)
        np.testing.assert_allclose(d_dst, d_src, atol=1e-12)
        M, _, res = _rigid_fit(src, dst)
        assert res < 1e-12
        # rotation by -theta in the (x, y) plane: [[cos, sin], [-sin, cos]]
        np.testing.assert_allclose(M[:2, :2], [[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]],
                                   atol=1e-12)
    # the middle cross-section y = y0 is unchanged
    mid = torch.stack([torch.linspace(-0.5, 0.5, 5, dtype=F64), torch.full((5,), 0.1, dtype=F64)], -1)
    torch.testing.assert_close(piecewise_bend(mid, _t(b0), _t(b1), _t(b2)), mid, rtol=0, atol=1e-15)


@pytest.mark.parametrize("b0", [0.7, -1.9])
def test_bending_zone_centreline_has_curvature_b0(b0):
    b1, b2 = -0.5, 0.5
    y = torch.linspace(b1, b2, 41, dtype=F64)
    line = torch.stack([torch.zeros_like(y), y], -1)
    c = piecewise_bend(line, _t(b0), _t(b1), _t(b2)).numpy()
    # on a circle of radius 1/|b0| about (1/b0, y0)
    centre = np.array([1.0 / b0, 0.5 * (b1 + b2)])
    np.testing.assert_allclose(np.linalg.norm(c - centre, axis=-1), 1.0 / abs(b0), rtol=1e-12)
    # Menger curvature of consecutive triples = |b0|, with the sign of b0 (turning direction)
    a, b, d = c[:-2], c[1:-1], c[2:]
    cross = (b - a)[:, 0] * (d - a)[:, 1] - (b - a)[:, 1] * (d - a)[:, 0]
    k = 2 * cross / (np.linalg.norm(b - a, axis=-1) * np.linalg.norm(d - b, axis=-1) * np.linalg.norm(d - a, axis=-1))
    np.testing.assert_allclose(-k, b0, rtol=1e-8)
    # arc length is preserved: chord = 2 sin(b0 dy / 2) / b0
    dy = float(y[1] - y[0])
    np.testing.assert_allclose(np.linalg.norm(np.diff(c, axis=0), axis=-1), 2 * np.sin(b0 * dy / 2) / b0, rtol=1e-10)


def test_z_unchanged_in_3d():
    gen = torch.Generator().manual_seed(4)
    pts = _rand_points(gen, (2, 50), 3)
    out = piecewise_bend(pts, _t([1.1, -0.4]), _t([-0.3, -0.8]), _t([0.2, 0.9]))
    assert torch.equal(out[..., 2], pts[..., 2])
    torch.testing.assert_close(out[..., :2], piecewise_bend(pts[..., :2], _t([1.1, -0.4]), _t([-0.3, -0.8]),
                                                            _t([0.2, 0.9])), rtol=0, atol=0)


# --------------------------------------------------------------------------- piecewise bending: gradients


def _grid_points(dim: int, b1: float, b2: float) -> torch.Tensor:
    """Points in all three zones, none within 1e-3 of the zone ends (the map is only C0 there)."""
    ys = torch.tensor([b1 - 0.3, b1 - 0.01, b1 + 0.05, 0.5 * (b1 + b2) + 0.01, b2 - 0.02, b2 + 0.03, b2 + 0.4],
                      dtype=F64)
    xs = torch.tensor([-0.4, 0.0, 0.35], dtype=F64)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    p = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)
    if dim == 3:
        p = torch.cat([p, torch.linspace(-0.5, 0.5, p.shape[0], dtype=F64)[:, None]], -1)
    return p


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("b0", [0.0, 1e-9, -1e-9, 1e-4, 0.05, -0.8])
def test_piecewise_bend_gradcheck(dim, b0):
    b1, b2 = -0.4, 0.5
    pts = _grid_points(dim, b1, b2).requires_grad_(True)
    args = (pts, _t([b0]).requires_grad_(True), _t([b1]).requires_grad_(True), _t([b2]).requires_grad_(True))
    assert gradcheck(lambda p, a, b, c: piecewise_bend(p[None], a, b, c), args, eps=1e-6, atol=1e-8, rtol=1e-6)


def _analytic_db0_at_zero(p: np.ndarray, b1: float, b2: float) -> np.ndarray:
    """d/db0 of eq. (2) at b0 = 0 (limit): dX = s^2/2 + s r, dY = -s x, s = yh - y0, r = y - yh."""
    yh = np.clip(p[:, 1], b1, b2)
    s, r = yh - 0.5 * (b1 + b2), p[:, 1] - yh
    return np.stack([0.5 * s * s + s * r, -s * p[:, 0]], -1)


def test_gradients_at_zero_curvature_equal_the_limit():
    b1, b2 = -0.4, 0.5
    pts = _grid_points(2, b1, b2)

    def grads(b0: float):
        p = pts.clone().requires_grad_(True)
        b = [_t(v).requires_grad_(True) for v in (b0, b1, b2)]
        out = piecewise_bend(p, *b)
        # Jacobian of each output coordinate w.r.t. b0, b1, b2 and the points
        res = []
        for c in range(2):
            g = torch.autograd.grad(out[:, c].sum(), [p, *b], retain_graph=True)
            res.append([t.clone() for t in g])
        return res, out

    g0, out0 = grads(0.0)
    for t in [x for row in g0 for x in row]:
        assert bool(torch.isfinite(t).all())
    # the b0-derivative at 0, per point, from the analytic limit
    d = []
    for i in range(pts.shape[0]):
        b0 = _t(0.0).requires_grad_(True)
        o = piecewise_bend(pts[i:i + 1], b0, _t(b1), _t(b2))
        d.append(torch.stack([torch.autograd.grad(o[0, c], b0, retain_graph=True)[0] for c in range(2)]))
    np.testing.assert_allclose(torch.stack(d).numpy(), _analytic_db0_at_zero(pts.numpy(), b1, b2), atol=1e-14)
    # gradients at b0 -> 0 converge to those at b0 = 0 (linearly in b0)
    for b0 in (1e-3, 1e-5, 1e-7, -1e-6):
        gb, _ = grads(b0)
        for row0, rowb in zip(g0, gb):
            for t0, tb in zip(row0, rowb):
                torch.testing.assert_close(tb, t0, rtol=0, atol=5 * abs(b0))


@pytest.mark.parametrize("dtype", DTYPES)
def test_safe_sinc_versinc_match_reference_across_series_cut(dtype):
    th = torch.tensor([0.0, 1e-8, -1e-5, 9.99e-4, 1.001e-3, -0.0199, 0.0201, 0.3, -2.0, 3.0], dtype=F64)
    ref_sinc = np.where(th.numpy() == 0, 1.0, np.sin(th.numpy()) / np.where(th.numpy() == 0, 1, th.numpy()))
    # (1 - cos t) / t = 2 sin^2(t/2) / t, written without cancellation
    ref_vers = np.where(th.numpy() == 0, 0.0,
                        2 * np.sin(th.numpy() / 2) ** 2 / np.where(th.numpy() == 0, 1, th.numpy()))
    tol = 1e-15 if dtype == F64 else 1e-7
    np.testing.assert_allclose(safe_sinc(th.to(dtype)).double().numpy(), ref_sinc, rtol=tol, atol=tol)
    np.testing.assert_allclose(safe_versinc(th.to(dtype)).double().numpy(), ref_vers, rtol=tol, atol=tol)
    assert safe_sinc(th.to(dtype)).dtype == dtype
    x = th.clone().requires_grad_(True)
    assert gradcheck(safe_sinc, (x,), eps=1e-7, atol=1e-8)
    assert gradcheck(safe_versinc, (x,), eps=1e-7, atol=1e-8)


# --------------------------------------------------------------------------- taper, Barr bending


@pytest.mark.parametrize("dim", [2, 3])
def test_taper_values_and_gradcheck(dim):
    gen = torch.Generator().manual_seed(5)
    pts = _rand_points(gen, (2, 20), dim)
    t, L = _t([0.0, 0.4]), _t([1.5, 2.0])
    out = taper(pts, t, L)
    assert torch.equal(out[0], pts[0])
    assert torch.equal(out[..., 1], pts[..., 1])
    scale = 1 + 0.4 * pts[1, :, 1] / 2.0
    torch.testing.assert_close(out[1, :, 0], pts[1, :, 0] * scale, rtol=1e-15, atol=0)
    if dim == 3:
        torch.testing.assert_close(out[1, :, 2], pts[1, :, 2] * scale, rtol=1e-15, atol=0)
    args = (pts.clone().requires_grad_(True), t.clone().requires_grad_(True), L.clone().requires_grad_(True))
    assert gradcheck(taper, args, eps=1e-6, atol=1e-8)


def test_barr_bend_generalises_piecewise_and_gradcheck_at_zero():
    gen = torch.Generator().manual_seed(6)
    pts = _rand_points(gen, (3, 25), 2)
    k, lo, hi = _t([0.0, 0.6, -1.1]), _t([-0.5, -0.2, 0.0]), _t([0.5, 0.8, 0.3])
    torch.testing.assert_close(barr_bend(pts, k, 0.5 * (lo + hi), lo, hi), piecewise_bend(pts, k, lo, hi),
                               rtol=0, atol=0)
    # Barr's own variant: bend centred at ymin keeps the zone y <= ymin unchanged
    out = barr_bend(pts, k, lo, lo, hi)
    fixed = pts[..., 1] <= lo[:, None]
    assert bool(fixed.any())
    torch.testing.assert_close(out[fixed], pts[fixed], rtol=0, atol=1e-15)
    assert torch.equal(barr_bend(pts, torch.zeros(3, dtype=F64), _t([0.1, 0.2, 0.3]), lo, hi), pts)
    p = _grid_points(2, -0.4, 0.5).requires_grad_(True)
    args = [_t([v]).requires_grad_(True) for v in (0.0, 0.1, -0.4, 0.5)]
    assert gradcheck(lambda q, *a: barr_bend(q[None], *a), (p, *args), eps=1e-6, atol=1e-8)


def test_bending_zone_labels():
    y = torch.tensor([[-1.0, -0.5, -0.2, 0.3, 0.5, 0.9], [-1.0, -0.5, -0.2, 0.3, 0.5, 0.9]], dtype=F64)
    z = bending_zone(y, _t([-0.5, 0.3]), _t([0.5, 0.3]))
    assert z.dtype == torch.int64
    assert z.tolist() == [[FIXED, FIXED, BENDING, BENDING, RELOCATION, RELOCATION],
                          [FIXED, FIXED, FIXED, RELOCATION, RELOCATION, RELOCATION]]  # y = b1 = b2: relocation


# --------------------------------------------------------------------------- errors


def test_piecewise_bend_errors():
    pts = torch.zeros(2, 5, 2, dtype=F64)
    b = torch.zeros(2, dtype=F64)
    lo, hi = -torch.ones(2, dtype=F64), torch.ones(2, dtype=F64)
    with pytest.raises(ValueError, match="points"):
        piecewise_bend(torch.zeros(5, 4, dtype=F64), b[0], lo[0], hi[0])
    with pytest.raises(ValueError, match="points"):
        piecewise_bend(torch.zeros(5, dtype=F64), b[0], lo[0], hi[0])
    with pytest.raises(TypeError, match="points"):
        piecewise_bend(torch.zeros(2, 5, 2, dtype=torch.int64), b, lo, hi)
    with pytest.raises(TypeError):
        piecewise_bend(pts, 0.0, lo, hi)
    with pytest.raises(TypeError, match="b0"):
        piecewise_bend(pts, b.float(), lo, hi)
    with pytest.raises(ValueError, match="b0"):
        piecewise_bend(pts, torch.zeros(3, dtype=F64), lo, hi)
    with pytest.raises(ValueError, match="b2"):
        piecewise_bend(pts, b, lo, torch.ones(2, 5, dtype=F64))
    with pytest.raises(ValueError, match="b1 <= b2"):
        piecewise_bend(pts, b, hi, lo)
    with pytest.raises(ValueError, match="b0"):
        piecewise_bend(pts, torch.tensor([0.0, float("nan")], dtype=F64), lo, hi)
    with pytest.raises(ValueError, match="b1"):
        piecewise_bend(pts, b, torch.tensor([-float("inf"), 0.0], dtype=F64), hi)
    # a scalar parameter broadcasts over the batch
    assert piecewise_bend(pts, b[0], lo[0], hi[0]).shape == pts.shape


def test_taper_errors():
    pts = torch.zeros(2, 5, 2, dtype=F64)
    with pytest.raises(ValueError, match="half_length"):
        taper(pts, torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match="t"):
        taper(pts, torch.zeros(4, dtype=F64), torch.ones(2, dtype=F64))
