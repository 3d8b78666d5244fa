"""Tests for torch_artseg.geometry.primitives (signed power, superellipse, superquadric)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from torch_artseg.geometry.primitives import signed_power, superellipse, superellipse_tangent, superquadric

DTYPES = [torch.float32, torch.float64]
F64 = torch.float64


def _ref_signed_power(x: np.ndarray, eps) -> np.ndarray:
    return np.sign(x) * np.abs(x) ** eps


# --------------------------------------------------------------------------- signed_power


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("eps", [0.1, 0.5, 1.0, 1.7, 3.0])
def test_signed_power_matches_reference_away_from_zero(dtype, eps):
    x = torch.linspace(-1.0, 1.0, 41, dtype=F64)
    x = x[x.abs() > 1e-3]
    got = signed_power(x.to(dtype), eps)
    assert got.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    np.testing.assert_allclose(got.double().numpy(), _ref_signed_power(x.numpy(), eps), rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_signed_power_exact_zero_odd_and_continuous(dtype):
    eps = torch.tensor([0.3, 1.0, 2.5], dtype=dtype)
    zero = torch.zeros(3, dtype=dtype)
    assert torch.equal(signed_power(zero, eps), zero)
    x = torch.tensor([1e-9, 1e-7, 3e-5, 0.2, 0.9], dtype=dtype)[:, None]
    assert torch.equal(signed_power(-x, eps), -signed_power(x, eps))
    # no jump where the linear continuation near 0 takes over (knee 1e-6 / 1e-4)
    k = 1e-6 if dtype == torch.float64 else 1e-4
    below = signed_power(torch.tensor([k * (1 - 1e-6)], dtype=dtype), eps)
    above = signed_power(torch.tensor([k], dtype=dtype), eps)
    torch.testing.assert_close(below, above, rtol=1e-5, atol=0.0)
    # monotone increasing through 0
    xs = torch.linspace(-1e-3, 1e-3, 2001, dtype=dtype)
    ys = signed_power(xs, torch.tensor(0.4, dtype=dtype))
    assert bool((ys[1:] >= ys[:-1]).all())


@pytest.mark.parametrize("eps", [0.3, 0.8, 1.0, 1.6, 2.5])
def test_signed_power_gradcheck_near_and_at_zero(eps):
    # entries at 0, inside the linear knee, just outside it, and ordinary values;
    # none sits on the knee itself (a kink of the continuation)
    x = torch.tensor([0.0, 1e-9, -3e-7, 4e-6, -2e-5, 1e-3, -0.05, 0.4, -0.93], dtype=F64, requires_grad=True)
    e = torch.full((9,), eps, dtype=F64, requires_grad=True)
    assert gradcheck(signed_power, (x, e), eps=1e-8, atol=1e-7, rtol=1e-5)
    y = signed_power(x, e)
    gx, ge = torch.autograd.grad(y.sum(), (x, e))
    assert bool(torch.isfinite(gx).all()) and bool(torch.isfinite(ge).all())
    assert ge[0] == 0.0  # 0^eps = 0 for every eps


def test_signed_power_gradient_matches_analytic():
    x = torch.tensor([-0.8, -0.2, 0.01, 0.5, 0.99], dtype=F64, requires_grad=True)
    e = torch.tensor([0.4, 0.9, 1.3, 2.0, 0.2], dtype=F64, requires_grad=True)
    gx, ge = torch.autograd.grad(signed_power(x, e).sum(), (x, e))
    xa, ea = x.detach().numpy(), e.detach().numpy()
    np.testing.assert_allclose(gx.numpy(), ea * np.abs(xa) ** (ea - 1), rtol=1e-12)
    np.testing.assert_allclose(ge.numpy(), np.sign(xa) * np.abs(xa) ** ea * np.log(np.abs(xa)), rtol=1e-12)


def test_signed_power_rejects_integer_input():
    with pytest.raises(TypeError):
        signed_power(torch.arange(3), 0.5)


# --------------------------------------------------------------------------- superellipse


def _implicit_2d(p: np.ndarray, A1, A2, eps) -> np.ndarray:
    return np.abs(p[..., 0] / A1) ** (2 / eps) + np.abs(p[..., 1] / A2) ** (2 / eps)


@pytest.mark.parametrize("dtype", DTYPES)
def test_superellipse_on_implicit_curve_and_batched(dtype):
    a0 = torch.tensor([1.0, 2.0, 0.5], dtype=dtype)
    a1 = torch.tensor([0.5, 0.3, 1.0], dtype=dtype)
    a2 = torch.tensor([1.0, 1.5, 0.7], dtype=dtype)
    eps = torch.tensor([1.0, 0.4, 1.8], dtype=dtype)
    u = torch.linspace(-math.pi, math.pi, 50, dtype=dtype)[:-1]
    e = superellipse(u.expand(3, -1), a0, a1, a2, eps)
    assert e.shape == (3, 49, 2) and e.dtype == dtype
    for b in range(3):
        f = _implicit_2d(e[b].double().numpy(), float(a0[b] * a1[b]), float(a0[b] * a2[b]), float(eps[b]))
        np.testing.assert_allclose(f, 1.0, atol=1e-4 if dtype == torch.float32 else 1e-10)
        single = superellipse(u, a0[b], a1[b], a2[b], eps[b])
        torch.testing.assert_close(e[b], single, rtol=0, atol=0)
    # exact ellipse for eps = 1, and the axis points
    torch.testing.assert_close(e[0, :, 0], 0.5 * torch.cos(u), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(e[0, :, 1], torch.sin(u), rtol=1e-6, atol=1e-6)


def test_superellipse_gradcheck():
    u = torch.tensor([-math.pi, -math.pi / 2, -1.0, 0.0, 0.3, math.pi / 2, 2.5], dtype=F64, requires_grad=True)
    params = [torch.tensor([v], dtype=F64, requires_grad=True) for v in (1.3, 0.4, 1.1)]
    for eps in (0.3, 1.0, 1.7):
        e = torch.tensor([eps], dtype=F64, requires_grad=True)
        assert gradcheck(lambda u_, a0, a1, a2, e_: superellipse(u_[None], a0, a1, a2, e_),
                         (u, *params, e), eps=1e-7, atol=1e-6)


def test_superellipse_tangent_matches_autograd():
    u = torch.tensor([-2.8, -1.2, -0.4, 0.6, 1.3, 2.2], dtype=F64, requires_grad=True)
    a0, a1, a2 = (torch.tensor([v], dtype=F64) for v in (1.2, 0.6, 1.4))
    for eps in (0.5, 1.0, 1.5):
        e = torch.tensor([eps], dtype=F64)
        pts = superellipse(u[None], a0, a1, a2, e)
        jac = torch.stack([torch.autograd.grad(pts[0, :, c].sum(), u, retain_graph=True)[0] for c in range(2)], -1)
        t = superellipse_tangent(u.detach()[None], a0, a1, a2, e)[0]
        torch.testing.assert_close(t, jac, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- superquadric


def _implicit_3d(p: np.ndarray, A, e1, e2) -> np.ndarray:
    xy = np.abs(p[..., 0] / A[0]) ** (2 / e2) + np.abs(p[..., 1] / A[1]) ** (2 / e2)
    return xy ** (e2 / e1) + np.abs(p[..., 2] / A[2]) ** (2 / e1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_superquadric_on_implicit_surface(dtype):
    uu, vv = torch.meshgrid(torch.linspace(-1.5, 1.5, 9, dtype=dtype),
                            torch.linspace(-math.pi, math.pi, 13, dtype=dtype)[:-1], indexing="ij")
    u, v = uu.reshape(1, -1), vv.reshape(1, -1)
    for a, (e1, e2) in [((1.0, 0.5, 1.0, 0.3), (1.0, 1.0)), ((2.0, 0.3, 0.8, 0.6), (0.5, 1.4))]:
        t = [torch.tensor([x], dtype=dtype) for x in a]
        p = superquadric(u, v, *t, torch.tensor([e1], dtype=dtype), torch.tensor([e2], dtype=dtype))
        assert p.shape == (1, 108, 3) and p.dtype == dtype
        A = [a[0] * a[1], a[0] * a[2], a[0] * a[3]]
        np.testing.assert_allclose(_implicit_3d(p[0].double().numpy(), A, e1, e2), 1.0,
                                   atol=1e-4 if dtype == torch.float32 else 1e-9)
    # eps = 1: the ellipsoid in closed form
    p = superquadric(u, v, *[torch.tensor([1.0], dtype=dtype)] * 4, torch.ones(1, dtype=dtype),
                     torch.ones(1, dtype=dtype))
    ref = torch.stack([torch.cos(u) * torch.cos(v), torch.cos(u) * torch.sin(v), torch.sin(u)], -1)
    torch.testing.assert_close(p, ref)


def test_superquadric_gradcheck():
    u = torch.tensor([-math.pi / 2, -0.7, 0.0, 0.4, 1.2, math.pi / 2], dtype=F64, requires_grad=True)
    v = torch.tensor([-math.pi, -math.pi / 2, 0.0, 0.9, math.pi / 2, 2.7], dtype=F64, requires_grad=True)
    a = [torch.tensor([x], dtype=F64, requires_grad=True) for x in (1.2, 0.5, 1.1, 0.4)]
    e1 = torch.tensor([0.6], dtype=F64, requires_grad=True)
    e2 = torch.tensor([1.3], dtype=F64, requires_grad=True)
    assert gradcheck(lambda u_, v_, *rest: superquadric(u_[None], v_[None], *rest), (u, v, *a, e1, e2),
                     eps=1e-7, atol=1e-6)
