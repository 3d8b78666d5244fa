"""Tests for torch_artseg.models.fem (Hermite elements, thin-plate-under-tension stiffness)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_artseg.models.fem import ContourFEM, GridFEM, element_stiffness_1d, hermite_basis

DTYPES = [torch.float32, torch.float64]


# --------------------------------------------------------------------------- independent references


def _cubic_from_hermite(p0, dp0, p1, dp1):
    """Coefficients c0..c3 (ascending) of the cubic on [0, 1] with the given end data (numpy solve)."""
    M = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 1, 1], [0, 1, 2, 3]], dtype=np.float64)
    return np.linalg.solve(M, np.array([p0, dp0, p1, dp1], dtype=np.float64))


def _ref_basis_coeffs():
    """(4, 4): row i = ascending coefficients of the i-th Hermite function, from its defining conditions."""
    return np.stack([_cubic_from_hermite(*np.eye(4)[i]) for i in range(4)])


def _ref_basis(t: np.ndarray, derivative: int = 0) -> np.ndarray:
    C = _ref_basis_coeffs()
    out = []
    for i in range(4):
        p = np.polynomial.Polynomial(C[i]).deriv(derivative)
        out.append(p(t))
    return np.stack(out, axis=-1)


def _ref_1d_matrices(h: float, n: int = 12):
    """Gram matrices int_0^h N^(k)T N^(k) du, k = 0, 1, 2, of the physical basis, by Gauss quadrature."""
    x, w = np.polynomial.legendre.leggauss(n)
    t = (x + 1) / 2
    w = w / 2 * h
    s = np.array([1.0, h, 1.0, h])
    mats = []
    for k in range(3):
        N = _ref_basis(t, k) * s / h**k
        mats.append(np.einsum("q,qi,qj->ij", w, N, N))
    return mats


def _design_closed_form(h: float, w0: float, w1: float) -> np.ndarray:
    A = np.array(
        [[36, 3 * h, -36, 3 * h], [3 * h, 4 * h**2, -3 * h, -(h**2)], [-36, -3 * h, 36, -3 * h], [3 * h, -(h**2), -3 * h, 4 * h**2]]
    )
    B = np.array(
        [[12, 6 * h, -12, 6 * h], [6 * h, 4 * h**2, -6 * h, 2 * h**2], [-12, -6 * h, 12, -6 * h], [6 * h, 2 * h**2, -6 * h, 4 * h**2]]
    )
    return w0 / (30 * h) * A + w1 / h**3 * B


# --------------------------------------------------------------------------- hermite_basis


@pytest.mark.parametrize("dtype", DTYPES)
def test_hermite_basis_matches_defining_conditions(dtype):
    t = torch.linspace(0, 1, 41, dtype=dtype)
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    for k in range(3):
        H = hermite_basis(t, derivative=k)
        assert H.shape == (41, 4) and H.dtype == dtype
        np.testing.assert_allclose(H.double().numpy(), _ref_basis(t.double().numpy(), k), atol=tol)
    # the seed's printed formulas
    tt = t.double()
    seed = torch.stack([1 - 3 * tt**2 + 2 * tt**3, tt * (tt - 1) ** 2, tt**2 * (3 - 2 * tt), tt**2 * (tt - 1)], -1)
    torch.testing.assert_close(hermite_basis(tt), seed)


def test_hermite_reproduces_cubics():
    rng = np.random.default_rng(0)
    t = torch.rand(200, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for _ in range(5):
        c = rng.normal(size=4)
        p = np.polynomial.Polynomial(c)
        dp = p.deriv()
        data = torch.tensor([p(0.0), dp(0.0), p(1.0), dp(1.0)], dtype=torch.float64)
        for k in range(3):
            got = hermite_basis(t, derivative=k) @ data
            want = torch.from_numpy(p.deriv(k)(t.numpy()))
            torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-12)


def test_hermite_partition_of_unity_and_fd():
    t = torch.rand(3, 50, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    H = hermite_basis(t)
    torch.testing.assert_close(H[..., 0] + H[..., 2], torch.ones_like(t))
    eps = 1e-6
    for k in (1, 2):
        fd = (hermite_basis(t + eps, derivative=k - 1) - hermite_basis(t - eps, derivative=k - 1)) / (2 * eps)
        torch.testing.assert_close(hermite_basis(t, derivative=k), fd, atol=1e-7, rtol=1e-7)


def test_hermite_basis_errors():
    with pytest.raises(TypeError):
        hermite_basis(torch.arange(3))
    with pytest.raises(ValueError):
        hermite_basis(torch.zeros(3), derivative=3)
    with pytest.raises(TypeError):
        hermite_basis([0.5])


# --------------------------------------------------------------------------- element_stiffness_1d


@pytest.mark.parametrize("h", [0.3, 1.0, 2.5])
def test_element_stiffness_equals_quadrature_and_closed_form(h):
    w0, w1 = 0.7, 1.9
    _, M1, M2 = _ref_1d_matrices(h)
    K = element_stiffness_1d(h, w0=w0, w1=w1, dtype=torch.float64)
    assert K.shape == (4, 4) and K.dtype == torch.float64
    np.testing.assert_allclose(K.numpy(), w0 * M1 + w1 * M2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(K.numpy(), _design_closed_form(h, w0, w1), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_element_stiffness_batched_tensor_args(dtype):
    h = torch.tensor([0.5, 1.0, 2.0], dtype=dtype)
    w0 = torch.tensor([[0.0], [1.0]], dtype=dtype)
    K = element_stiffness_1d(h, w0=w0, w1=0.5)
    assert K.shape == (2, 3, 4, 4) and K.dtype == dtype
    for i in range(2):
        for j in range(3):
            ref = _design_closed_form(float(h[j]), float(w0[i, 0]), 0.5)
            np.testing.assert_allclose(K[i, j].double().numpy(), ref, rtol=1e-5)


def test_element_stiffness_errors():
    with pytest.raises(ValueError):
        element_stiffness_1d(1.0, w0=-1.0, w1=1.0)
    with pytest.raises(ValueError):
        element_stiffness_1d(1.0, w0=1.0, w1=torch.tensor(-0.1))
    with pytest.raises(ValueError):
        element_stiffness_1d(0.0, w0=1.0, w1=1.0)
    with pytest.raises(ValueError):
        element_stiffness_1d(1.0, w0=float("nan"), w1=1.0)
    with pytest.raises(TypeError):
        element_stiffness_1d(1.0, w0="a", w1=1.0)


# --------------------------------------------------------------------------- ContourFEM


def _away_from_nodes(n, h, gen, lo=-math.pi):
    """Random parameters at least 5% of an element from any node (for finite differences)."""
    k = torch.randint(0, n, (n,), generator=gen)
    t = 0.05 + 0.9 * torch.rand(n, generator=gen, dtype=torch.float64)
    return lo + (k + t) * h


@pytest.mark.parametrize("dtype", DTYPES)
def test_contour_displacement_equals_interpolation_matrix(dtype):
    g = torch.Generator().manual_seed(3)
    fem = ContourFEM(7)
    q = torch.randn(2, 3, 7, 2, 2, generator=g).to(dtype)
    u = (torch.rand(3, 40, generator=g) * 12 - 6).to(dtype)  # includes wrap-around
    d = fem.displacement(q, u)
    assert d.shape == (2, 3, 40, 2) and d.dtype == dtype
    L = fem.interpolation_matrix(u)
    assert L.shape == (3, 40, 14) and L.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(d, L @ q.reshape(2, 3, 14, 2), atol=tol, rtol=tol)
    # rows: partition of unity in the value dofs, 4 non-zeros at most
    torch.testing.assert_close(L[..., 0::2].sum(-1), torch.ones_like(u), atol=tol, rtol=tol)
    assert int((L != 0).sum(-1).max()) <= 4
    # periodicity
    torch.testing.assert_close(fem.displacement(q, u + 2 * math.pi), d, atol=10 * tol, rtol=10 * tol)


def test_contour_interpolates_nodes_and_reproduces_cubics_across_seam():
    fem = ContourFEM(6)
    g = torch.Generator().manual_seed(4)
    q = torch.randn(6, 2, 2, generator=g, dtype=torch.float64)
    uk = fem.nodes(dtype=torch.float64)
    torch.testing.assert_close(fem.displacement(q, uk), q[:, 0])
    torch.testing.assert_close(fem.displacement(q, uk, derivative=1), q[:, 1])
    # last element [u_5, pi) joins node 5 to node 0 (at u = pi == -pi)
    rng = np.random.default_rng(5)
    c = rng.normal(size=4)
    p = np.polynomial.Polynomial(c)
    a, b = float(uk[5]), math.pi
    q2 = q.clone()
    q2[5, 0, 0], q2[5, 1, 0] = p(a), p.deriv()(a)
    q2[0, 0, 0], q2[0, 1, 0] = p(b), p.deriv()(b)
    u = torch.linspace(a, b - 1e-9, 30, dtype=torch.float64)
    for k in range(3):
        got = fem.displacement(q2, u, derivative=k)[:, 0]
        torch.testing.assert_close(got, torch.from_numpy(p.deriv(k)(u.numpy())), atol=1e-10, rtol=1e-10)


def test_contour_derivatives_match_finite_differences():
    fem = ContourFEM(9)
    g = torch.Generator().manual_seed(6)
    q = torch.randn(9, 2, 2, generator=g, dtype=torch.float64)
    u = _away_from_nodes(9, fem.h, g)
    eps = 1e-6
    for k in (1, 2):
        fd = (fem.displacement(q, u + eps, derivative=k - 1) - fem.displacement(q, u - eps, derivative=k - 1)) / (2 * eps)
        torch.testing.assert_close(fem.displacement(q, u, derivative=k), fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_contour_stiffness_symmetric_psd_nullspace(dtype):
    fem = ContourFEM(10)
    for w0, w1 in [(1.0, 0.5), (0.0, 1.0), (1.0, 0.0)]:
        K = fem.stiffness(w0=w0, w1=w1, dtype=dtype)
        assert K.shape == (20, 20) and K.dtype == dtype
        torch.testing.assert_close(K, K.T, atol=0, rtol=0)
        ev = torch.linalg.eigvalsh(K.double())
        scale = float(ev.abs().max())
        assert float(ev.min()) > -1e-5 * scale
        const = torch.zeros(10, 2, dtype=dtype)
        const[:, 0] = 1.7
        assert float((K @ const.reshape(20)).abs().max()) <= 1e-5 * scale
        # only constants, also for w1 alone (a linear field does not close the curve): nullity 1
        assert int((ev < (1e-9 if dtype == torch.float64 else 1e-5) * scale).sum()) == 1


def test_contour_stiffness_assembly_matches_loop():
    n = 5
    fem = ContourFEM(n)
    Ke = _design_closed_form(fem.h, 0.4, 1.3)
    K_ref = np.zeros((2 * n, 2 * n))
    for k in range(n):
        k1 = (k + 1) % n
        G = [2 * k, 2 * k + 1, 2 * k1, 2 * k1 + 1]
        K_ref[np.ix_(G, G)] += Ke
    K = fem.stiffness(w0=0.4, w1=1.3, dtype=torch.float64)
    np.testing.assert_allclose(K.numpy(), K_ref, rtol=1e-12, atol=1e-12)
    # batched tensor weights == per item
    w0 = torch.tensor([0.4, 2.0], dtype=torch.float64)
    Kb = fem.stiffness(w0=w0, w1=1.3)
    assert Kb.shape == (2, 2 * n, 2 * n)
    torch.testing.assert_close(Kb[1], fem.stiffness(w0=2.0, w1=1.3, dtype=torch.float64))


def _smooth(u):
    f = np.sin(u) + 0.3 * np.cos(2 * u) + 0.1 * np.sin(3 * u)
    df = np.cos(u) - 0.6 * np.sin(2 * u) + 0.3 * np.cos(3 * u)
    return f, df


def _contour_quadrature_integral(n, w0, w1, values, slopes):
    """int w0 d'^2 + w1 d''^2 of the piecewise-cubic Hermite interpolant (numpy, per element)."""
    h = 2 * math.pi / n
    x, w = np.polynomial.legendre.leggauss(8)
    t = (x + 1) / 2
    total = 0.0
    for k in range(n):
        k1 = (k + 1) % n
        c = _cubic_from_hermite(values[k], slopes[k] * h, values[k1], slopes[k1] * h)  # in t
        p = np.polynomial.Polynomial(c)
        d1 = p.deriv(1)(t) / h
        d2 = p.deriv(2)(t) / h**2
        total += np.sum(w / 2 * h * (w0 * d1**2 + w1 * d2**2))
    return total


def test_contour_energy_matches_quadrature_and_continuum():
    w0, w1 = 0.8, 0.3
    exact = w0 * math.pi * (1 + 0.36 + 0.09) + w1 * math.pi * (1 + 1.44 + 0.81)
    errs = []
    for n in (16, 32):
        fem = ContourFEM(n)
        uk = fem.nodes(dtype=torch.float64).numpy()
        f, df = _smooth(uk)
        q = torch.zeros(n, 2, 2, dtype=torch.float64)
        q[:, 0, 0] = torch.from_numpy(f)
        q[:, 1, 0] = torch.from_numpy(df)
        q[:, 0, 1] = torch.from_numpy(2 * df)  # second coordinate: the derivative field doubled
        q[:, 1, 1] = torch.from_numpy(2 * (-np.sin(uk) - 1.2 * np.cos(2 * uk) - 0.9 * np.sin(3 * uk)))
        ref = _contour_quadrature_integral(n, w0, w1, f, df) + _contour_quadrature_integral(
            n, w0, w1, q[:, 0, 1].numpy(), q[:, 1, 1].numpy()
        )
        E = fem.energy(q, w0=w0, w1=w1)
        assert E.shape == () and E.dtype == torch.float64
        np.testing.assert_allclose(float(E), 0.5 * ref, rtol=1e-11)
        # first coordinate alone vs the continuum integral of the smooth field
        E0 = float(fem.energy(q[..., :1], w0=w0, w1=w1))
        errs.append(abs(2 * E0 - exact) / exact)
    assert errs[0] < 2e-2 and errs[1] < errs[0] / 3


@pytest.mark.parametrize("dtype", DTYPES)
def test_contour_energy_equals_quadratic_form_and_grad(dtype):
    fem = ContourFEM(8)
    g = torch.Generator().manual_seed(7)
    q = torch.randn(3, 8, 2, 2, generator=g).to(dtype).requires_grad_(True)
    K = fem.stiffness(w0=1.2, w1=0.7, dtype=dtype)
    qf = q.reshape(3, 16, 2)
    E = fem.energy(q, w0=1.2, w1=0.7)
    assert E.shape == (3,) and E.dtype == dtype
    tol = 1e-4 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(E, 0.5 * (qf * (K @ qf)).sum((-2, -1)), rtol=tol, atol=tol)
    (grad,) = torch.autograd.grad(E.sum(), q)
    torch.testing.assert_close(grad.reshape(3, 16, 2), K @ qf.detach(), rtol=tol, atol=tol)


def test_contour_batched_equals_per_item_and_broadcast():
    fem = ContourFEM(6)
    g = torch.Generator().manual_seed(8)
    q = torch.randn(4, 6, 2, 2, generator=g, dtype=torch.float64)
    u = torch.rand(4, 25, generator=g, dtype=torch.float64) * 6 - 3
    d = fem.displacement(q, u)
    E = fem.energy(q, w0=1.0, w1=2.0)
    for i in range(4):
        torch.testing.assert_close(d[i], fem.displacement(q[i], u[i]))
        torch.testing.assert_close(E[i], fem.energy(q[i], w0=1.0, w1=2.0))
    # shared u for all items
    d_shared = fem.displacement(q, u[0])
    for i in range(4):
        torch.testing.assert_close(d_shared[i], fem.displacement(q[i], u[0]))
    # batched tensor weights broadcast with q's batch
    Ew = fem.energy(q, w0=torch.tensor([1.0, 0.0, 2.0, 3.0], dtype=torch.float64), w1=2.0)
    torch.testing.assert_close(Ew[2], fem.energy(q[2], w0=2.0, w1=2.0))


def test_contour_float32_matches_float64():
    fem = ContourFEM(12)
    g = torch.Generator().manual_seed(9)
    q = torch.randn(12, 2, 2, generator=g, dtype=torch.float64)
    u = torch.rand(50, generator=g, dtype=torch.float64) * 6 - 3
    d64 = fem.displacement(q, u)
    d32 = fem.displacement(q.float(), u.float())
    assert d32.dtype == torch.float32
    torch.testing.assert_close(d32.double(), d64, atol=1e-5, rtol=1e-5)


def test_contour_gradcheck():
    fem = ContourFEM(5)
    g = torch.Generator().manual_seed(10)
    q = torch.randn(2, 5, 2, 2, generator=g, dtype=torch.float64, requires_grad=True)
    u = _away_from_nodes(5, fem.h, g)[:4].reshape(1, 4).expand(2, 4).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q_, u_: fem.displacement(q_, u_), (q, u))
    assert torch.autograd.gradcheck(lambda q_, u_: fem.displacement(q_, u_, derivative=1), (q, u))
    assert torch.autograd.gradcheck(lambda u_: fem.interpolation_matrix(u_), (u,))
    w0 = torch.tensor(0.6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda q_, w_: fem.energy(q_, w0=w_, w1=0.3), (q, w0))


def test_contour_errors():
    with pytest.raises(ValueError):
        ContourFEM(2)
    with pytest.raises(TypeError):
        ContourFEM(4.0)
    fem = ContourFEM(4)
    u = torch.zeros(3, dtype=torch.float64)
    with pytest.raises(ValueError):
        fem.displacement(torch.zeros(5, 2, 2, dtype=torch.float64), u)
    with pytest.raises(ValueError):
        fem.displacement(torch.zeros(4, 3, 2, dtype=torch.float64), u)
    with pytest.raises(ValueError):
        fem.displacement(fem.zeros(dtype=torch.float64), torch.tensor([0.0, float("nan")], dtype=torch.float64))
    with pytest.raises(TypeError):
        fem.displacement(fem.zeros(dtype=torch.float64), torch.zeros(3, dtype=torch.float32))
    with pytest.raises(TypeError):
        fem.displacement(fem.zeros(dtype=torch.float64), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError):
        fem.stiffness(w0=-1.0, w1=1.0)
    with pytest.raises(ValueError):
        fem.energy(fem.zeros(), w0=1.0, w1=-2.0)
    with pytest.raises(ValueError):
        fem.displacement(fem.zeros(dtype=torch.float64), u, derivative=3)


# --------------------------------------------------------------------------- GridFEM


def _bicubic(rng):
    C = rng.normal(size=(4, 4))

    def ev(u, v, ku=0, kv=0):
        pu = [np.polynomial.Polynomial(np.eye(4)[i]).deriv(ku)(u) for i in range(4)]
        pv = [np.polynomial.Polynomial(np.eye(4)[j]).deriv(kv)(v) for j in range(4)]
        return sum(C[i, j] * pu[i] * pv[j] for i in range(4) for j in range(4))

    return ev


@pytest.mark.parametrize("j", [2, 5])  # j = nv - 1 is the element across the seam v = pi
def test_grid_reproduces_bicubic_on_element(j):
    fem = GridFEM(4, 6)
    uk, vk = (x.numpy() for x in fem.nodes(dtype=torch.float64))
    rng = np.random.default_rng(11 + j)
    i = 1
    u0, u1 = uk[i], uk[i + 1]
    v0 = vk[j]
    v1 = v0 + fem.hv
    # polynomial in coordinates centred on the element (keeps coefficients tame)
    uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
    comps = [_bicubic(rng) for _ in range(3)]
    q = torch.randn(4, 6, 4, 3, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    for a, uu in ((i, u0), (i + 1, u1)):
        for b, vv in ((j, v0), ((j + 1) % 6, v1)):
            for c, p in enumerate(comps):
                x, y = uu - uc, vv - vc
                q[a, b, :, c] = torch.tensor([p(x, y), p(x, y, 1, 0), p(x, y, 0, 1), p(x, y, 1, 1)])
    su = torch.rand(60, dtype=torch.float64, generator=torch.Generator().manual_seed(13))
    sv = torch.rand(60, dtype=torch.float64, generator=torch.Generator().manual_seed(14)) * 0.999
    u = u0 + su * (u1 - u0)
    v = v0 + sv * (v1 - v0)
    for ku, kv in [(0, 0), (1, 0), (0, 1), (1, 1), (2, 0), (0, 2)]:
        d = fem.displacement(q, u, v, derivative=(ku, kv))
        want = np.stack([p(u.numpy() - uc, v.numpy() - vc, ku, kv) for p in comps], -1)
        np.testing.assert_allclose(d.numpy(), want, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("dtype", DTYPES)
def test_grid_displacement_equals_interpolation_matrix(dtype):
    fem = GridFEM(5, 7)
    g = torch.Generator().manual_seed(15)
    q = torch.randn(2, 5, 7, 4, 3, generator=g).to(dtype)
    u = ((torch.rand(2, 30, generator=g) - 0.5) * math.pi).to(dtype)
    v = (torch.rand(2, 30, generator=g) * 12 - 6).to(dtype)
    u[0, 0], u[0, 1] = -math.pi / 2, math.pi / 2  # poles are inside the domain
    d = fem.displacement(q, u, v)
    assert d.shape == (2, 30, 3) and d.dtype == dtype
    L = fem.interpolation_matrix(u, v)
    assert L.shape == (2, 30, 140)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(d, L @ q.reshape(2, 140, 3), atol=tol, rtol=tol)
    torch.testing.assert_close(L[..., 0::4].sum(-1), torch.ones_like(u), atol=tol, rtol=tol)
    assert int((L != 0).sum(-1).max()) <= 16
    un, vn = fem.nodes(dtype=dtype)
    uu, vv = torch.meshgrid(un, vn, indexing="ij")
    torch.testing.assert_close(fem.displacement(q[0], uu.reshape(-1), vv.reshape(-1)), q[0, :, :, 0].reshape(-1, 3))


def test_grid_element_stiffness_equals_kronecker_closed_form():
    fem = GridFEM(4, 5)
    w0, w1 = 0.9, 0.4
    M0u, M1u, M2u = _ref_1d_matrices(fem.hu)
    M0v, M1v, M2v = _ref_1d_matrices(fem.hv)
    K_ab = w0 * (np.kron(M1u, M0v) + np.kron(M0u, M1v)) + w1 * (
        np.kron(M2u, M0v) + 2 * np.kron(M1u, M1v) + np.kron(M0u, M2v)
    )
    # local order l = (2a + b) * 4 + 2 dv + du  <->  (alpha = 2a + du, beta = 2b + dv)
    perm = np.zeros(16, dtype=int)
    for a in range(2):
        for b in range(2):
            for dv in range(2):
                for du in range(2):
                    perm[(2 * a + b) * 4 + 2 * dv + du] = (2 * a + du) * 4 + (2 * b + dv)
    Ke = fem.element_stiffness(w0=w0, w1=w1, dtype=torch.float64)
    np.testing.assert_allclose(Ke.numpy(), K_ab[np.ix_(perm, perm)], rtol=1e-11, atol=1e-11)
    # more quadrature points change nothing (4 are exact)
    torch.testing.assert_close(fem.element_stiffness(w0=w0, w1=w1, n_quad=7, dtype=torch.float64), Ke)


@pytest.mark.parametrize("dtype", DTYPES)
def test_grid_stiffness_symmetric_psd_nullspace(dtype):
    fem = GridFEM(3, 4)
    n = fem.n_dofs
    un, _ = fem.nodes(dtype=dtype)
    for w0, w1 in [(1.0, 0.5), (0.0, 1.0)]:
        K = fem.stiffness(w0=w0, w1=w1, dtype=dtype)
        assert K.shape == (n, n) and K.dtype == dtype
        torch.testing.assert_close(K, K.T, atol=0, rtol=0)
        ev = torch.linalg.eigvalsh(K.double())
        scale = float(ev.abs().max())
        assert float(ev.min()) > -1e-5 * scale
        const = fem.zeros(dim=1, dtype=dtype)
        const[:, :, 0] = -2.3
        assert float((K @ const.reshape(n)).abs().max()) <= 1e-5 * scale
        lin = fem.zeros(dim=1, dtype=dtype)  # d = u: value u_i, d_u = 1
        lin[:, :, 0, 0] = un[:, None]
        lin[:, :, 1, 0] = 1.0
        r = float((K @ lin.reshape(n)).abs().max())
        if w0 > 0:
            assert r > 1e-3 * scale
            assert int((ev < (1e-9 if dtype == torch.float64 else 1e-5) * scale).sum()) == 1
        else:
            assert r <= 1e-5 * scale


def test_grid_energy_matches_quadrature_of_interpolant():
    fem = GridFEM(4, 5)
    g = torch.Generator().manual_seed(16)
    q = torch.randn(4, 5, 4, 3, generator=g, dtype=torch.float64)
    w0, w1 = 0.7, 0.2
    # fine midpoint-free Gauss rule over the whole domain, per element (8 x 8 points), via displacement
    x, w = np.polynomial.legendre.leggauss(8)
    t = torch.from_numpy((x + 1) / 2)
    wt = torch.from_numpy(w / 2)
    un, vn = fem.nodes(dtype=torch.float64)
    total = torch.zeros((), dtype=torch.float64)
    for i in range(fem.nu - 1):
        for j in range(fem.nv):
            U, V = torch.meshgrid(un[i] + t * fem.hu, vn[j] + t * fem.hv, indexing="ij")
            W = (wt[:, None] * wt[None, :]) * fem.hu * fem.hv
            U, V, W = U.reshape(-1), V.reshape(-1), W.reshape(-1)

            def sq(ku, kv):
                return (fem.displacement(q, U, V, derivative=(ku, kv)) ** 2).sum(-1)

            f = w0 * (sq(1, 0) + sq(0, 1)) + w1 * (sq(2, 0) + 2 * sq(1, 1) + sq(0, 2))
            total = total + (W * f).sum()
    E = fem.energy(q, w0=w0, w1=w1)
    torch.testing.assert_close(E, 0.5 * total, rtol=1e-11, atol=1e-11)
    K = fem.stiffness(w0=w0, w1=w1, dtype=torch.float64)
    qf = q.reshape(-1, 3)
    torch.testing.assert_close(E, 0.5 * (qf * (K @ qf)).sum(), rtol=1e-12, atol=1e-12)


def test_grid_derivatives_match_finite_differences():
    fem = GridFEM(5, 6)
    g = torch.Generator().manual_seed(17)
    q = torch.randn(5, 6, 4, 3, generator=g, dtype=torch.float64)
    u = -math.pi / 2 + (torch.randint(0, 4, (20,), generator=g) + 0.1 + 0.8 * torch.rand(20, generator=g, dtype=torch.float64)) * fem.hu
    v = _away_from_nodes(6, fem.hv, g).repeat(4)[:20]
    eps = 1e-6
    fd_u = (fem.displacement(q, u + eps, v) - fem.displacement(q, u - eps, v)) / (2 * eps)
    fd_v = (fem.displacement(q, u, v + eps) - fem.displacement(q, u, v - eps)) / (2 * eps)
    torch.testing.assert_close(fem.displacement(q, u, v, derivative=(1, 0)), fd_u, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(fem.displacement(q, u, v, derivative=(0, 1)), fd_v, atol=1e-6, rtol=1e-6)
    fd_uv = (fem.displacement(q, u, v + eps, derivative=(1, 0)) - fem.displacement(q, u, v - eps, derivative=(1, 0))) / (2 * eps)
    torch.testing.assert_close(fem.displacement(q, u, v, derivative=(1, 1)), fd_uv, atol=1e-6, rtol=1e-6)


def test_grid_batched_equals_per_item_and_dtypes():
    fem = GridFEM(4, 4)
    g = torch.Generator().manual_seed(18)
    q = torch.randn(3, 4, 4, 4, 3, generator=g, dtype=torch.float64)
    u = (torch.rand(3, 20, generator=g, dtype=torch.float64) - 0.5) * math.pi
    v = torch.rand(3, 20, generator=g, dtype=torch.float64) * 6 - 3
    d = fem.displacement(q, u, v)
    E = fem.energy(q, w0=1.0, w1=0.5)
    assert E.shape == (3,)
    for i in range(3):
        torch.testing.assert_close(d[i], fem.displacement(q[i], u[i], v[i]))
        torch.testing.assert_close(E[i], fem.energy(q[i], w0=1.0, w1=0.5))
    d32 = fem.displacement(q.float(), u.float(), v.float())
    assert d32.dtype == torch.float32
    torch.testing.assert_close(d32.double(), d, atol=1e-5, rtol=1e-5)
    E32 = fem.energy(q.float(), w0=1.0, w1=0.5)
    assert E32.dtype == torch.float32
    torch.testing.assert_close(E32.double(), E, rtol=1e-5, atol=1e-4)


def test_grid_gradcheck():
    fem = GridFEM(3, 4)
    g = torch.Generator().manual_seed(19)
    q = torch.randn(3, 4, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    u = (-math.pi / 2 + (torch.tensor([0, 1, 0, 1]) + 0.2 + 0.6 * torch.rand(4, generator=g, dtype=torch.float64)) * fem.hu)
    v = _away_from_nodes(4, fem.hv, g)
    u.requires_grad_(True)
    v.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q_, u_, v_: fem.displacement(q_, u_, v_), (q, u, v))
    assert torch.autograd.gradcheck(lambda q_: fem.energy(q_, w0=0.5, w1=1.5), (q,))


def test_grid_errors():
    with pytest.raises(ValueError):
        GridFEM(1, 4)
    with pytest.raises(ValueError):
        GridFEM(3, 2)
    fem = GridFEM(3, 4)
    q = fem.zeros(dtype=torch.float64)
    u = torch.zeros(5, dtype=torch.float64)
    with pytest.raises(ValueError):
        fem.displacement(q[:, :3], u, u)
    with pytest.raises(ValueError):
        fem.displacement(q, torch.full((5,), 2.0, dtype=torch.float64), u)  # latitude > pi/2
    with pytest.raises(ValueError):
        fem.displacement(q, u, torch.full((5,), float("inf"), dtype=torch.float64))
    with pytest.raises(ValueError):
        fem.stiffness(w0=1.0, w1=-1.0)
    with pytest.raises(TypeError):
        fem.displacement(q, u, u, derivative=1)
    # float32 rounding of pi/2 is accepted
    fem.displacement(q.float(), torch.tensor([math.pi / 2, -math.pi / 2]), torch.zeros(2))
