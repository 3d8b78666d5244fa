"""Tests for torch_artseg.models.part (typed parameters, the part model x = c + R (T(e) + d))."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from matplotlib.path import Path
from torch.autograd import gradcheck

import torch_artseg
from torch_artseg.geometry.deformations import BENDING, FIXED, RELOCATION
from torch_artseg.geometry.primitives import signed_power
from torch_artseg.geometry.rotations import angle_to_matrix, normalize_quaternion, quaternion_to_matrix
from torch_artseg.models.fem import ContourFEM, GridFEM
from torch_artseg.models.part import (GlobalDeformation, PartModel, PartParams, Pose, SampledModel, Shape, contour_u,
                                      part_points, part_primitive, validate_params)

DTYPES = [torch.float32, torch.float64]
F64 = torch.float64

# torch's first forward-mode AD call (the normals) loads jvp decompositions through torch.jit.script
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")


def _params(B: int, dim: int, *, seed: int = 0, nodes=None, dtype=F64, local_scale: float = 0.03) -> PartParams:
    """Random valid parameters of B models (bent, tapered, rotated, translated)."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.rand(*shape, generator=g, dtype=F64)

    t = (r(B, dim) - 0.5) * 4.0
    if dim == 2:
        rot, eps, a3 = (r(B) - 0.5) * 6.0, 0.6 + 0.8 * r(B), None
    else:
        rot = normalize_quaternion(torch.randn(B, 4, generator=g, dtype=F64))
        eps, a3 = 0.6 + 0.8 * r(B, 2), 0.3 + 0.4 * r(B)
    a0, a1, a2 = 0.5 + r(B), 0.2 + 0.4 * r(B), 0.8 + r(B)
    taper = (r(B) - 0.5) * 0.6
    b0 = (r(B) - 0.5) * 1.5
    b0[0] = 0.0  # the common straight case
    L = a2  # bending zone in model units, inside the part (a0 >= 0.5)
    b1, b2 = -(0.1 + 0.3 * r(B)) * L, (0.1 + 0.3 * r(B)) * L
    local = None
    if nodes is not None:
        shape = (B, nodes, 2, 2) if dim == 2 else (B, *nodes, 4, 3)
        local = local_scale * torch.randn(*shape, generator=g, dtype=F64)
    p = PartParams(Pose(t, rot), Shape(a0, a1, a2, a3, eps), GlobalDeformation(taper, b0, b1, b2), local)
    return _cast(p, dtype)


def _cast(p: PartParams, dtype) -> PartParams:
    def m(x):
        return None if x is None else x.to(dtype)

    return PartParams(Pose(*map(m, p.pose)), Shape(*map(m, p.shape)), GlobalDeformation(*map(m, p.deformation)),
                      m(p.local))


def _R(p: PartParams) -> torch.Tensor:
    return angle_to_matrix(p.pose.rotation) if p.dim == 2 else quaternion_to_matrix(p.pose.rotation)


# --------------------------------------------------------------------------- containers


def test_typed_containers_and_public_api():
    assert torch_artseg.PartModel is PartModel and torch_artseg.PartParams is PartParams
    for cls, fields in ((Pose, ("translation", "rotation")), (Shape, ("a0", "a1", "a2", "a3", "eps")),
                        (GlobalDeformation, ("taper", "b0", "b1", "b2")),
                        (PartParams, ("pose", "shape", "deformation", "local")),
                        (SampledModel, ("points", "normals", "u", "zone", "model_y"))):
        assert issubclass(cls, tuple) and cls._fields == fields
    m = PartModel(3, n_nodes=8, dtype=F64)
    p = m.params
    assert isinstance(p.pose, Pose) and isinstance(p.shape, Shape) and isinstance(p.deformation, GlobalDeformation)
    assert p.dim == 2 and p.shape.a3 is None
    assert p.pose.translation is m.translation and p.local is m.local  # live, autograd-connected
    assert p.rotation_matrix().shape == (3, 2, 2)
    torch.testing.assert_close(p.half_length(), m.a0 * m.a2)
    torch.testing.assert_close(p.half_width(), m.a0 * m.a1)
    q = _params(3, 2, seed=1)
    torch.testing.assert_close(q.bending_angle(), q.deformation.b0 * (q.deformation.b2 - q.deformation.b1))
    d = m.params.detach()
    assert not d.pose.translation.requires_grad and d.pose.translation.data_ptr() != m.translation.data_ptr()
    s = q.select(slice(1, 3))
    assert s.pose.translation.shape == (2, 2) and s.shape.a3 is None
    m3 = PartModel(2, dim=3, n_nodes=(3, 4), dtype=F64)
    assert m3.params.dim == 3 and m3.params.rotation_matrix().shape == (2, 3, 3)
    assert m3.local.shape == (2, 3, 4, 4, 3)


# --------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", [2, 3])
def test_sample_shapes_and_dtypes(dtype, dim):
    nodes = 8 if dim == 2 else (4, 6)
    m = PartModel.from_params(_params(2, dim, seed=2, nodes=nodes, dtype=dtype))
    assert m.translation.dtype == dtype
    s = m.sample(24 if dim == 2 else (6, 8))
    N = 24 if dim == 2 else 48
    assert s.points.shape == (2, N, dim) and s.normals.shape == (2, N, dim)
    assert s.u.shape == ((N,) if dim == 2 else (N, 2))
    assert s.zone.shape == (2, N) and s.zone.dtype == torch.int64
    assert s.model_y.shape == (2, N)
    for t in (s.points, s.normals, s.u, s.model_y):
        assert t.dtype == dtype and bool(torch.isfinite(t).all())
    torch.testing.assert_close(s.normals.norm(dim=-1), torch.ones(2, N, dtype=dtype))
    if dim == 2:
        torch.testing.assert_close(s.u, contour_u(24, dtype=dtype))
    # float32 agrees with float64 on the same parameters (normals: without local dofs, whose random
    # values on the pole rows of a 3D grid fold the surface there)
    n = 24 if dim == 2 else (6, 8)
    p64 = _params(2, dim, seed=2, nodes=nodes, dtype=F64)
    s64 = PartModel.from_params(p64).sample(n)
    torch.testing.assert_close(s.points.double(), s64.points, rtol=0, atol=1e-4 if dtype == torch.float32 else 0)
    n32 = PartModel.from_params(_cast(p64._replace(local=None), dtype)).sample(n).normals
    n64 = PartModel.from_params(p64._replace(local=None)).sample(n).normals
    torch.testing.assert_close(n32.double(), n64, rtol=0, atol=2e-3 if dtype == torch.float32 else 0)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("eps", [1.0, 0.7])
def test_superellipse_normals_match_implicit_gradient(dtype, eps):
    """Straight untapered superellipses: normal = R grad F / |.|, F = |x/A|^(2/eps) + |y/B|^(2/eps)."""
    p = _params(2, 2, seed=3, dtype=F64)
    g = p.deformation
    p = p._replace(shape=p.shape._replace(eps=torch.full((2,), eps, dtype=F64)),
                   deformation=g._replace(taper=torch.zeros(2, dtype=F64), b0=torch.zeros(2, dtype=F64)))
    m = PartModel.from_params(_cast(p, dtype))
    s = m.sample(200)
    pm = part_points(p, s.u.double(), frame="model")  # model frame, float64
    A = (p.shape.a0 * p.shape.a1)[:, None]
    Bm = (p.shape.a0 * p.shape.a2)[:, None]
    k = 2.0 / eps
    gx = k * signed_power(pm[..., 0] / A, k - 1) / A
    gy = k * signed_power(pm[..., 1] / Bm, k - 1) / Bm
    n = torch.stack([gx, gy], -1)
    n = n / n.norm(dim=-1, keepdim=True)
    n_world = (_R(p)[:, None] @ n[..., None])[..., 0]
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert float((s.normals.detach().double() - n_world).norm(dim=-1).max()) < tol
    # outward: away from the centroid (= translation for a symmetric part)
    assert bool(((s.points - m.translation[:, None]) * s.normals).sum(-1).gt(0).all())


@pytest.mark.parametrize("dtype", DTYPES)
def test_ellipsoid_normals_match_implicit_gradient(dtype):
    p = _params(2, 3, seed=4, dtype=F64)
    g = p.deformation
    p = p._replace(shape=p.shape._replace(eps=torch.ones(2, 2, dtype=F64)),
                   deformation=g._replace(taper=torch.zeros(2, dtype=F64), b0=torch.zeros(2, dtype=F64)))
    m = PartModel.from_params(_cast(p, dtype))
    s = m.sample((8, 12))
    pm = part_points(p, s.u.double(), frame="model")
    ax = torch.stack([p.shape.a1, p.shape.a2, p.shape.a3], -1) * p.shape.a0[:, None]
    n = pm / ax[:, None] ** 2
    n = n / n.norm(dim=-1, keepdim=True)
    n_world = (_R(p)[:, None] @ n[..., None])[..., 0]
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert float((s.normals.detach().double() - n_world).norm(dim=-1).max()) < tol
    assert bool(((s.points - m.translation[:, None]) * s.normals).sum(-1).gt(0).all())


def _implicit_normal_model(p: PartParams, u: torch.Tensor) -> torch.Tensor:
    """Model-frame unit normals of T(e(u)) from the primitive's implicit gradient pushed through the
    Jacobian of the global deformation (normals map by J^-T), the Jacobian by autograd: no finite differences."""
    e = part_primitive(p, u).detach().requires_grad_(True)
    from torch_artseg.geometry.deformations import piecewise_bend, taper
    g = p.deformation
    out = piecewise_bend(taper(e, g.taper, p.half_length()), g.b0, g.b1, g.b2)
    J = torch.stack([torch.autograd.grad(out[..., c].sum(), e, retain_graph=True)[0] for c in range(2)], -2)
    A = (p.shape.a0 * p.shape.a1)[:, None]
    Bm = (p.shape.a0 * p.shape.a2)[:, None]
    k = 2.0 / p.shape.eps[:, None]
    grad = torch.stack([k * signed_power(e[..., 0] / A, k - 1) / A, k * signed_power(e[..., 1] / Bm, k - 1) / Bm], -1)
    n = torch.linalg.solve(J.transpose(-1, -2), grad.detach()[..., None])[..., 0]
    return n / n.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normals_of_bent_tapered_contours_match_analytic(dtype):
    p = _params(3, 2, seed=5)
    p = p._replace(deformation=p.deformation._replace(b0=torch.tensor([0.0, 0.9, -1.2], dtype=F64)),
                   shape=p.shape._replace(eps=torch.tensor([1.0, 0.8, 1.3], dtype=F64)))
    s = PartModel.from_params(_cast(p, dtype)).sample(150)
    u = s.u.double()
    n_world = (_R(p)[:, None] @ _implicit_normal_model(p, u)[..., None])[..., 0]
    # away from the zone ends y = b1, b2, where eq. (2) leaves a slight kink in the contour for x != 0
    y = part_primitive(p, u)[..., 1]
    far = ((y - p.deformation.b1[:, None]).abs() > 2e-2) & ((y - p.deformation.b2[:, None]).abs() > 2e-2)
    err = (s.normals.detach().double() - n_world).norm(dim=-1)[far]
    assert float(err.max()) < (1e-5 if dtype == torch.float32 else 1e-12)


def test_normals_outward_on_locally_deformed_contours():
    p = _params(3, 2, seed=5, nodes=12, local_scale=0.01)
    p = p._replace(deformation=p.deformation._replace(b0=torch.tensor([0.0, 0.9, -1.2], dtype=F64)))
    s = PartModel.from_params(p).sample(300)
    for b in range(3):
        pts, nrm = s.points[b].detach().numpy(), s.normals[b].detach().numpy()
        path = Path(pts, closed=True)
        delta = 1e-3 * np.ptp(pts, axis=0).max()
        assert not path.contains_points(pts + delta * nrm).any()
        assert path.contains_points(pts - delta * nrm).all()


def test_zones_and_model_y():
    p = _params(3, 2, seed=6)
    m = PartModel.from_params(p)
    s = m.sample(90)
    ref_y = (p.shape.a0 * p.shape.a2)[:, None] * signed_power(torch.sin(s.u), p.shape.eps[:, None])
    torch.testing.assert_close(s.model_y, ref_y)
    b1, b2 = p.deformation.b1[:, None], p.deformation.b2[:, None]
    assert torch.equal(s.zone == FIXED, s.model_y <= b1)
    assert torch.equal(s.zone == RELOCATION, s.model_y >= b2)
    assert torch.equal(s.zone == BENDING, (s.model_y > b1) & (s.model_y < b2))
    for z in (FIXED, BENDING, RELOCATION):
        assert bool((s.zone == z).any(dim=1).all())
    assert torch.equal(m.zone(s.u), s.zone)
    torch.testing.assert_close(part_primitive(p, s.u)[..., 1], s.model_y)


def test_world_transform_and_rotation_convention():
    p = _params(2, 2, seed=7, nodes=6)
    u = contour_u(40)
    world = part_points(p, u, fem=ContourFEM(6))
    model = part_points(p, u, fem=ContourFEM(6), frame="model")
    ref = p.pose.translation[:, None] + (_R(p)[:, None] @ model[..., None])[..., 0]
    torch.testing.assert_close(world, ref, rtol=0, atol=1e-14)
    # angle pi/2 maps the model point at u = 0, (a0 a1, 0), onto +y
    m = PartModel(1, n_nodes=None, dtype=F64)
    with torch.no_grad():
        m.rotation.fill_(math.pi / 2)
        m.translation.copy_(torch.tensor([[3.0, -1.0]], dtype=F64))
    x = m(torch.zeros(1, dtype=F64))
    torch.testing.assert_close(x, torch.tensor([[[3.0, -0.5]]], dtype=F64), rtol=0, atol=1e-15)
    torch.testing.assert_close(m(u), part_points(m.params, u, fem=m.fem))


# --------------------------------------------------------------------------- local deformation, energy


@pytest.mark.parametrize("dim", [2, 3])
def test_local_deformation_is_rotated_fem_displacement(dim):
    nodes = 10 if dim == 2 else (4, 6)
    p = _params(2, dim, seed=8, nodes=nodes, local_scale=0.1)
    m = PartModel.from_params(p)
    flat = PartModel.from_params(p._replace(local=torch.zeros_like(p.local)))
    s, s0 = m.sample(50 if dim == 2 else (5, 7)), flat.sample(50 if dim == 2 else (5, 7))
    if dim == 2:
        d = ContourFEM(10).displacement(p.local, s.u.expand(2, -1))
    else:
        uv = s.u.expand(2, -1, -1)
        d = GridFEM(*nodes).displacement(p.local, uv[..., 0], uv[..., 1])
    expect = (_R(p)[:, None] @ d[..., None])[..., 0]
    torch.testing.assert_close(s.points - s0.points, expect, rtol=0, atol=1e-13)
    assert float(expect.abs().max()) > 1e-2


@pytest.mark.parametrize("dim", [2, 3])
def test_deformation_energy_is_half_qKq(dim):
    nodes = 7 if dim == 2 else (3, 5)
    p = _params(2, dim, seed=9, nodes=nodes, local_scale=0.2)
    m = PartModel.from_params(p)
    fem = ContourFEM(7) if dim == 2 else GridFEM(*nodes)
    for w0, w1 in ((1e-2, 1.0), (0.5, 0.0), (0.0, 2.0)):
        K = fem.stiffness(w0=w0, w1=w1, dtype=F64)
        q = p.local.reshape(2, fem.n_dofs, dim)
        ref = 0.5 * torch.einsum("bic,ij,bjc->b", q, K, q)
        got = m.deformation_energy(w0=w0, w1=w1)
        assert got.shape == (2,)
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-12)
    # gradient = K q (the elastic force)
    m.deformation_energy(w0=0.3, w1=1.0).sum().backward()
    K = fem.stiffness(w0=0.3, w1=1.0, dtype=F64)
    torch.testing.assert_close(m.local.grad.reshape(2, fem.n_dofs, dim), torch.einsum("ij,bjc->bic", K, q))
    # no local dofs: zero energy of the parameters' dtype
    m0 = PartModel(2, n_nodes=None, dtype=torch.float32)
    e0 = m0.deformation_energy()
    assert e0.dtype == torch.float32 and torch.equal(e0, torch.zeros(2))


# --------------------------------------------------------------------------- batching


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("dim", [2, 3])
def test_batched_equals_per_item(dtype, dim):
    nodes = 8 if dim == 2 else (4, 5)
    n = 32 if dim == 2 else (5, 6)
    p = _params(3, dim, seed=10, nodes=nodes, dtype=dtype)
    m = PartModel.from_params(p)
    s = m.sample(n)
    e = m.deformation_energy()
    tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
    for i in range(3):
        mi = PartModel.from_params(p.select(slice(i, i + 1)))
        si = mi.sample(n)
        torch.testing.assert_close(s.points[i:i + 1], si.points, **tol)
        torch.testing.assert_close(s.normals[i:i + 1], si.normals, **tol)
        torch.testing.assert_close(s.model_y[i:i + 1], si.model_y, **tol)
        assert torch.equal(s.zone[i:i + 1], si.zone)
        torch.testing.assert_close(e[i:i + 1], mi.deformation_energy(), **tol)


# --------------------------------------------------------------------------- gradients


def _gradcheck_forward(dim: int, nodes, u: torch.Tensor, fem):
    p = _params(2, dim, seed=11, nodes=nodes)
    leaves = [p.pose.translation, p.pose.rotation, p.shape.a0, p.shape.a1, p.shape.a2]
    if dim == 3:
        leaves.append(p.shape.a3)
    leaves += [p.shape.eps, *p.deformation, p.local]
    leaves = [t.clone().requires_grad_(True) for t in leaves]

    def f(*xs):
        xs = list(xs)
        t, rot, a0, a1, a2 = xs[:5]
        a3 = xs.pop(5) if dim == 3 else None
        eps, taper, b0, b1, b2, local = xs[5:]
        q = PartParams(Pose(t, rot), Shape(a0, a1, a2, a3, eps), GlobalDeformation(taper, b0, b1, b2), local)
        return part_points(q, u, fem=fem)

    assert gradcheck(f, leaves, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_forward_gradcheck_2d():
    _gradcheck_forward(2, 5, contour_u(9) + 0.05, ContourFEM(5))


def test_forward_gradcheck_3d():
    u = torch.tensor([[-1.2, -2.0], [-0.4, 0.7], [0.0, 3.0], [0.5, -0.3], [1.3, 1.9]], dtype=F64)
    _gradcheck_forward(3, (3, 4), u, GridFEM(3, 4))


@pytest.mark.parametrize("dim", [2, 3])
def test_model_backward_reaches_every_parameter(dim):
    nodes = 6 if dim == 2 else (3, 4)
    m = PartModel.from_params(_params(2, dim, seed=12, nodes=nodes))
    s = m.sample(40 if dim == 2 else (5, 6))
    (s.points.square().sum() + s.normals[..., 0].sum()).backward()
    for name, prm in m.named_parameters():
        assert prm.grad is not None and bool(torch.isfinite(prm.grad).all()), name
        assert float(prm.grad.abs().max()) > 0, name


# --------------------------------------------------------------------------- validation


def _bad_params():
    p2, p3 = _params(2, 2, seed=13, nodes=5), _params(2, 3, seed=13, nodes=(3, 4))
    sh2, g2 = p2.shape, p2.deformation
    nan = torch.tensor([0.0, float("nan")], dtype=F64)
    return [
        (ValueError, "translation", p2._replace(pose=Pose(torch.zeros(2, 4, dtype=F64), p2.pose.rotation))),
        (ValueError, "rotation", p2._replace(pose=Pose(p2.pose.translation, torch.zeros(2, 4, dtype=F64)))),
        (ValueError, "rotation", p3._replace(pose=Pose(p3.pose.translation, torch.zeros(2, 4, dtype=F64)))),
        (ValueError, "a1", p2._replace(shape=sh2._replace(a1=torch.zeros(3, dtype=F64)))),
        (TypeError, "a0", p2._replace(shape=sh2._replace(a0=torch.ones(2, dtype=torch.int64)))),
        (TypeError, "a2", p2._replace(shape=sh2._replace(a2=sh2.a2.float()))),
        (TypeError, "local", p2._replace(local=p2.local.float())),
        (TypeError, "rotation", p2._replace(pose=Pose(p2.pose.translation, [0.0, 1.0]))),
        (ValueError, "translation", p2._replace(pose=Pose(p2.pose.translation + nan[:, None], p2.pose.rotation))),
        (ValueError, "a0", p2._replace(shape=sh2._replace(a0=sh2.a0 + nan))),
        (ValueError, "local", p2._replace(local=p2.local * float("inf"))),
        (ValueError, "b0", p2._replace(deformation=g2._replace(b0=g2.b0 + nan))),
        (ValueError, "a1", p2._replace(shape=sh2._replace(a1=-sh2.a1))),
        (ValueError, "a0", p2._replace(shape=sh2._replace(a0=torch.zeros(2, dtype=F64)))),
        (ValueError, "eps", p2._replace(shape=sh2._replace(eps=torch.zeros(2, dtype=F64)))),
        (ValueError, "eps", p2._replace(shape=sh2._replace(eps=torch.ones(2, 2, dtype=F64)))),
        (ValueError, "b1 <= b2", p2._replace(deformation=g2._replace(b1=g2.b2 + 0.1))),
        (ValueError, "b2", p2._replace(deformation=g2._replace(b2=torch.ones(3, dtype=F64)))),
        (ValueError, "a3", p3._replace(shape=p3.shape._replace(a3=None))),
        (ValueError, "a3", p3._replace(shape=p3.shape._replace(a3=-p3.shape.a3))),
        (ValueError, "quaternion", p3._replace(pose=Pose(p3.pose.translation, torch.zeros(2, 4, dtype=F64)))),
        (ValueError, "local", p2._replace(local=torch.zeros(2, 5, 2, 3, dtype=F64))),
        (ValueError, "local", p3._replace(local=torch.zeros(2, 3, 4, 2, 3, dtype=F64))),
        (ValueError, "local", p2._replace(local=torch.zeros(3, 5, 2, 2, dtype=F64))),
    ]


@pytest.mark.parametrize("fn", [validate_params, PartModel.from_params], ids=["validate", "from_params"])
@pytest.mark.parametrize("case", range(len(_bad_params())))
def test_invalid_params_raise(fn, case):
    exc, match, p = _bad_params()[case]
    with pytest.raises(exc, match=match):
        fn(p)


def test_valid_params_pass_and_other_errors():
    for p in (_params(2, 2, seed=14), _params(2, 3, seed=14, nodes=(3, 4))):
        validate_params(p)
    with pytest.raises(TypeError, match="PartParams"):
        validate_params((1, 2, 3, 4))
    with pytest.raises(ValueError, match="dim"):
        PartModel(1, dim=4)
    with pytest.raises(ValueError, match="batch"):
        PartModel(0)
    with pytest.raises(ValueError, match="frame"):
        part_points(_params(1, 2), contour_u(4), frame="camera")
    with pytest.raises(ValueError, match="shape"):
        PartModel(2, n_nodes=None, dtype=F64).set_params(_params(3, 2))


def test_from_params_copies_and_ignores_a3_in_2d():
    p = _params(2, 2, seed=15, nodes=6)
    m = PartModel.from_params(p)
    assert m.local.shape == (2, 6, 2, 2) and isinstance(m.fem, ContourFEM)
    with torch.no_grad():
        m.a0.add_(1.0)
    assert not torch.equal(m.a0, p.shape.a0)  # a copy
    # regression: an a3 given to a 2D model must not shift eps (fields are paired by name)
    q = p._replace(shape=p.shape._replace(a3=torch.full((2,), 7.0, dtype=F64)))
    m2 = PartModel.from_params(q)
    torch.testing.assert_close(m2.eps.detach(), p.shape.eps, rtol=0, atol=0)
    torch.testing.assert_close(m2.a2.detach(), p.shape.a2, rtol=0, atol=0)
    # float32 parameters build a float32 model
    assert PartModel.from_params(_params(1, 3, dtype=torch.float32)).a3.dtype == torch.float32


@pytest.mark.parametrize("dim", [2, 3])
def test_project_restores_valid_ranges(dim):
    m = PartModel(3, dim=dim, n_nodes=None, dtype=F64)
    with torch.no_grad():
        m.a0.copy_(torch.tensor([1.0, 2.0, 0.5], dtype=F64))
        m.a1.copy_(torch.tensor([-1.0, 0.0, 0.3], dtype=F64))
        m.a2.copy_(torch.tensor([1.0, -0.5, 2.0], dtype=F64))
        if dim == 3:
            m.a3.copy_(torch.tensor([0.0, -2.0, 0.4], dtype=F64))
            m.rotation.copy_(torch.tensor([[3.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.4, 2.0], [-1.0, 1.0, 1.0, -1.0]],
                                          dtype=F64))
            m.eps.copy_(torch.tensor([[5.0, -1.0], [0.0, 1.0], [0.7, 1.2]], dtype=F64))
        else:
            m.eps.copy_(torch.tensor([5.0, -1.0, 0.7], dtype=F64))
        m.taper.copy_(torch.tensor([3.0, -2.0, 0.1], dtype=F64))
        m.b1.copy_(torch.tensor([0.4, -5.0, 3.0], dtype=F64))
        m.b2.copy_(torch.tensor([-0.4, 5.0, 3.5], dtype=F64))
    R_before = m.params.rotation_matrix().detach().clone()
    m.project_()
    p = m.params.detach()
    validate_params(p)  # no exception: a valid model again
    L = p.half_length()
    d = p.deformation
    assert bool((d.b1 <= d.b2).all())
    assert bool((d.b1 >= -L).all()) and bool((d.b2 <= L).all())
    # the zone keeps a length (a zero-length zone cannot bend): at least a half-width, or
    # the whole interior when that is shorter
    inner = L - torch.minimum(2.0 * p.shape.a0 * p.shape.a1, 0.5 * L)
    need = torch.minimum(p.shape.a0 * p.shape.a1, inner)
    assert bool((d.b2 - d.b1 >= need - 1e-12).all())
    for a in (p.shape.a0, p.shape.a1, p.shape.a2) + ((p.shape.a3,) if dim == 3 else ()):
        assert bool((a > 0).all())
    assert bool((p.shape.eps > 0).all()) and bool((d.taper.abs() < 1).all())
    if dim == 3:
        torch.testing.assert_close(p.pose.rotation.norm(dim=-1), torch.ones(3, dtype=F64))
        torch.testing.assert_close(p.rotation_matrix(), R_before)  # same rotations
    # a valid model is left unchanged
    q = _params(2, dim, seed=16)
    mv = PartModel.from_params(q)
    mv.project_()
    for a, b in zip(mv.params.detach().deformation, q.deformation):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(mv.a1.detach(), q.shape.a1, rtol=0, atol=0)


@pytest.mark.parametrize("dim", [2, 3])
def test_zone_margin_keeps_the_bending_zone_from_the_ends(dim):
    """``zone_margin (B, 2)``: the zone keeps that far from the -y and +y ends (on top of
    ``min(2 w, L/2)``) and at least its length ``min(w, interior)``; margins leaving less
    than that centre it in what they leave; zero margins are no margins."""
    B = 4
    m = PartModel(B, dim=dim, n_nodes=None, dtype=F64)
    with torch.no_grad():
        m.a1.fill_(5.0)
        m.a2.fill_(50.0)  # L = 50, w = 5: the model's own interior is [-40, 40], zone length 5
        m.b1.fill_(-45.0)
        m.b2.fill_(-30.0)  # a zone pushed against the -y end
        m.b0.fill_(0.01)
    margin = torch.tensor([[0.0, 0.0], [30.0, 0.0], [0.0, 45.0], [60.0, 60.0]], dtype=F64)
    m.set_zone_margin(margin)
    m.project_()
    b1, b2 = m.b1.detach(), m.b2.detach()
    # item 0: no margin, the interior bound; item 1: 30 from the -y end
    torch.testing.assert_close(b1[:2], torch.tensor([-40.0, -20.0], dtype=F64))
    torch.testing.assert_close(b2[:2], torch.tensor([-30.0, -15.0], dtype=F64))
    # item 2: 45 from the +y end (b2 <= 5); item 3: the margins overlap: a centred zone
    torch.testing.assert_close(b1[2:], torch.tensor([-40.0, -2.5], dtype=F64))
    torch.testing.assert_close(b2[2:], torch.tensor([-30.0, 2.5], dtype=F64))
    # ... and no room for a bend: that part is straight, the others keep their bends
    torch.testing.assert_close(m.b0.detach(), torch.tensor([0.01, 0.01, 0.01, 0.0], dtype=F64))
    # zero margins are bitwise the model without margins
    q = _params(3, dim, seed=21)
    with torch.no_grad():
        q.deformation.b1.mul_(3.0)
        q.deformation.b2.mul_(3.0)
    a, b = PartModel.from_params(q), PartModel.from_params(q)
    b.set_zone_margin(torch.zeros(3, 2, dtype=F64))
    a.project_()
    b.project_()
    for x, y in ((a.b1, b.b1), (a.b2, b.b2)):
        torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert b.set_zone_margin(None).zone_margin is None
    for bad, match in ((torch.zeros(3, dtype=F64), "zone_margin"), (torch.zeros(2, 2, dtype=F64), "zone_margin"),
                       (torch.full((3, 2), -1.0, dtype=F64), ">= 0"),
                       (torch.full((3, 2), math.nan, dtype=F64), "NaN|finite")):
        with pytest.raises(ValueError, match=match):
            b.set_zone_margin(bad)
    with pytest.raises(TypeError, match="zone_margin.*dtype"):
        b.set_zone_margin(torch.zeros(3, 2, dtype=torch.float32))


@pytest.mark.parametrize("dim", [2, 3])
def test_max_squareness_bounds_eps_in_project(dim):
    q = _params(3, dim, seed=5)
    eps = torch.tensor([0.3, 1.4, 1.9], dtype=F64)
    q = q._replace(shape=q.shape._replace(eps=eps if dim == 2 else torch.stack([eps, eps.flip(0)], -1)))
    free = PartModel.from_params(q)  # default bound 2.0: nothing moves
    free.project_()
    torch.testing.assert_close(free.eps.detach(), q.shape.eps, rtol=0, atol=0)
    m = PartModel.from_params(q, max_squareness=1.0)
    assert m.max_squareness == 1.0
    m.project_()
    torch.testing.assert_close(m.eps.detach(), q.shape.eps.clamp_max(1.0), rtol=0, atol=0)
    with pytest.raises(ValueError, match="max_squareness"):
        PartModel(1, dim=dim, max_squareness=2.5)
    with pytest.raises(ValueError, match="max_squareness"):
        PartModel(1, dim=dim, max_squareness=0.05)


@pytest.mark.parametrize("dim", [2, 3])
def test_normals_inside_forward_ad_level_fall_back_to_differences(dim):
    import torch.autograd.forward_ad as fwAD

    nodes = 6 if dim == 2 else (3, 4)
    m = PartModel.from_params(_params(2, dim, seed=17, nodes=nodes, local_scale=0.01))
    n = 40 if dim == 2 else (6, 8)
    ref = m.sample(n).normals
    with fwAD.dual_level():
        got = m.sample(n).normals
    # differences vs exact forward-mode tangents. Excluded: the axis parameters (multiples of pi/2),
    # where the superellipse's speed is 0 or infinite for eps != 1 so that the normal of a locally
    # deformed model is ill-conditioned there, and the pole rows of the 3D grid
    s = m.sample(n)
    ang = s.u if dim == 2 else s.u[:, 1]
    r = torch.remainder(ang, math.pi / 2)
    keep = (r > 1e-3) & (r < math.pi / 2 - 1e-3)
    if dim == 3:
        keep &= s.u[:, 0].abs() < 1.5
    assert int(keep.sum()) > 10
    torch.testing.assert_close(got[:, keep], ref[:, keep], rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_contour_u_even_spaces_samples_evenly_in_arc_length(dtype):
    from torch_artseg.models.part import Shape, contour_u_even
    from torch_artseg.geometry.primitives import superellipse
    one = torch.ones(3, dtype=dtype)
    shape = Shape(one, torch.tensor([10.0, 20.0, 5.0], dtype=dtype), torch.tensor([120.0, 40.0, 5.0], dtype=dtype),
                  None, torch.tensor([0.3, 1.0, 1.6], dtype=dtype))
    n = 96
    u = contour_u_even(shape, n)
    assert u.shape == (3, n) and u.dtype == dtype
    assert bool((u[:, 1:] > u[:, :-1]).all()) and bool((u >= -math.pi).all()) and bool((u < math.pi).all())
    torch.testing.assert_close(u[:, 0], torch.full((3,), -math.pi, dtype=dtype))
    pts = superellipse(u, shape.a0, shape.a1, shape.a2, shape.eps)
    seg = (torch.roll(pts, -1, 1) - pts).norm(dim=-1)
    spread = (seg.amax(-1) - seg.amin(-1)) / seg.mean(-1)
    assert bool((spread < 0.1).all()), spread
    # equal steps in u leave long chords on a squarish part: the point of the function
    uu = torch_artseg.models.contour_u(n, dtype=dtype).expand(3, n)
    seg_u = (torch.roll(superellipse(uu, shape.a0, shape.a1, shape.a2, shape.eps), -1, 1) - superellipse(
        uu, shape.a0, shape.a1, shape.a2, shape.eps)).norm(dim=-1)
    assert float(seg_u[0].max()) > 5 * float(seg[0].max())


def test_sample_even_option():
    from torch_artseg.models.part import contour_u_even
    p = PartModel(2)
    with torch.no_grad():
        p.a1.fill_(0.2)
        p.eps.fill_(0.4)
    s = p.sample(64, even=True, with_normals=True)
    assert s.u.shape == (2, 64) and s.points.shape == (2, 64, 2)
    torch.testing.assert_close(s.u, contour_u_even(p.params.shape, 64))
    torch.testing.assert_close(s.normals.norm(dim=-1), torch.ones(2, 64, dtype=s.points.dtype))
