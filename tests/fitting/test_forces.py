"""Tests of the data forces as losses: DataForceLoss, data_energy, robust_rho."""

from __future__ import annotations

import math

import pytest
import torch

import torch_artseg
from torch_artseg.fitting.correspondence import closest_points
from torch_artseg.fitting.forces import DataForceLoss, data_energy, robust_rho
from torch_artseg.models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape, contour_u, part_points

F64 = torch.float64
DTYPES = [torch.float32, torch.float64]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Single-threaded: on a small, loaded machine intra-op threads of these small tensors
    mostly wait on each other; results are the same."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _params(B: int, dtype=F64, seed: int = 0) -> PartParams:
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.rand(*s, generator=g, dtype=F64)

    a2 = 40 + 20 * r(B)
    p = PartParams(
        Pose(100 + 20 * (r(B, 2) - 0.5), 6 * (r(B) - 0.5)),
        Shape(torch.ones(B, dtype=F64), a2 * (0.25 + 0.15 * r(B)), a2, None, 0.5 + 0.4 * r(B)),
        GlobalDeformation(0.2 * (r(B) - 0.5), (r(B) - 0.5) / a2, -0.4 * a2, 0.4 * a2), None)
    return PartParams(Pose(*(t.to(dtype) for t in p.pose)), Shape(*(None if t is None else t.to(dtype) for t in p.shape)),
                      GlobalDeformation(*(t.to(dtype) for t in p.deformation)), None)


def _data(p: PartParams, N: int, *, sigma: float, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    dtype = p.pose.translation.dtype
    B = p.pose.translation.shape[0]
    u = torch.rand(B, N, generator=g, dtype=F64).to(dtype) * 2 * math.pi - math.pi
    x = part_points(p, u)
    return x + sigma * torch.randn(x.shape, generator=g, dtype=F64).to(dtype)


def _samples(p: PartParams, M: int = 128) -> torch.Tensor:
    return part_points(p, contour_u(M, dtype=p.pose.translation.dtype))


def test_public_module():
    assert torch_artseg.DataForceLoss is DataForceLoss
    loss = DataForceLoss()
    assert isinstance(loss, torch.nn.Module)


@pytest.mark.parametrize("dtype", DTYPES)
def test_energy_matches_half_weighted_sum_of_squares(dtype):
    p = _params(3, dtype)
    data, samples = _data(p, 50, sigma=2.0), _samples(p)
    w = torch.rand(3, 50, generator=torch.Generator().manual_seed(2), dtype=F64).to(dtype)
    e = data_energy(data, samples, weights=w)
    # independent nearest points: brute force on a 20x finer resampling of the polyline
    t = torch.linspace(0, 1, 21, dtype=dtype)[:-1]
    seg_a, seg_b = samples, torch.roll(samples, -1, 1)
    fine = (seg_a.unsqueeze(2) + t.reshape(1, 1, -1, 1) * (seg_b - seg_a).unsqueeze(2)).flatten(1, 2)
    ref_sq = (data.unsqueeze(2) - fine.unsqueeze(1)).square().sum(-1).min(-1).values
    ref = 0.5 * (w * ref_sq).sum(-1)
    # the fine resampling overestimates each distance by at most (h/20)^2 / 4
    assert torch.all(e <= ref + 1e-3 * ref.abs())
    torch.testing.assert_close(e, ref, rtol=2e-3, atol=1e-3)
    assert e.shape == (3,) and e.dtype == dtype


def test_reductions_and_weights():
    p = _params(2)
    data, samples = _data(p, 40, sigma=1.5), _samples(p)
    per = DataForceLoss(reduction="none")(data, samples)
    assert per.shape == (2,)
    torch.testing.assert_close(DataForceLoss(reduction="sum")(data, samples), per.sum())
    torch.testing.assert_close(DataForceLoss(reduction="mean")(data, samples), per.sum() / 80)
    mask = torch.ones(2, 40, dtype=torch.bool)
    mask[1, 30:] = False
    torch.testing.assert_close(DataForceLoss(reduction="mean")(data, samples, mask=mask),
                               DataForceLoss(reduction="sum")(data, samples, mask=mask) / 70)
    # energy is linear in the weights; a zero weight removes a datum
    w = torch.full((2, 40), 3.0, dtype=F64)
    torch.testing.assert_close(DataForceLoss(reduction="none")(data, samples, weights=w), 3.0 * per)
    w0 = torch.ones(2, 40, dtype=F64)
    w0[:, :10] = 0.0
    torch.testing.assert_close(DataForceLoss(reduction="none")(data, samples, weights=w0),
                               DataForceLoss(reduction="none")(data[:, 10:].contiguous(), samples))


@pytest.mark.parametrize("robust", [None, "cauchy", "huber"])
def test_mask_equals_dropping_padding(robust):
    p = _params(2)
    full = _data(p, 30, sigma=1.0)
    samples = _samples(p).requires_grad_(True)
    padded = full.clone()
    padded[1, 20:] = float("nan")
    mask = torch.ones(2, 30, dtype=torch.bool)
    mask[1, 20:] = False
    padded.requires_grad_(True)
    loss = DataForceLoss(robust=robust, robust_scale=1.0, reduction="none")
    e = loss(padded, samples, mask=mask)
    assert torch.isfinite(e).all()
    torch.testing.assert_close(e[0], loss(full[:1], samples[:1])[0])
    torch.testing.assert_close(e[1], loss(full[1:, :20].contiguous(), samples[1:])[0])
    gd, gs = torch.autograd.grad(e.sum(), (padded, samples))
    assert torch.isfinite(gd).all() and torch.isfinite(gs).all()
    assert torch.all(gd[1, 20:] == 0)
    gs_ref = torch.autograd.grad(loss(full[1:, :20].contiguous(), samples[1:]).sum(), samples)[0]
    torch.testing.assert_close(gs[1], gs_ref[1])


def test_gradient_wrt_data_is_minus_the_force():
    # E = 1/2 sum w |d - x|^2  =>  dE/dd = w (d - x) = -f (the force on the model is +f)
    p = _params(2)
    data = _data(p, 35, sigma=2.0).requires_grad_(True)
    samples = _samples(p)
    w = torch.rand(2, 35, generator=torch.Generator().manual_seed(3), dtype=F64)
    e = DataForceLoss()(data, samples, weights=w)
    (g,) = torch.autograd.grad(e, data)
    x = closest_points(data.detach(), samples).point
    torch.testing.assert_close(g, w.unsqueeze(-1) * (data.detach() - x))


@pytest.mark.parametrize("robust", [None, "cauchy", "huber"])
def test_gradcheck_wrt_data_and_model_parameters(robust):
    """Gradients w.r.t. data and a PartModel's parameters match finite differences."""
    p = _params(2, seed=4)
    data = _data(p, 12, sigma=3.0, seed=5).requires_grad_(True)
    u = contour_u(64, dtype=F64)
    loss = DataForceLoss(robust=robust, robust_scale=2.0, reduction="sum")
    leaves = [p.pose.translation.clone(), p.pose.rotation.clone(), p.shape.a1.clone(), p.shape.a2.clone(),
              p.shape.eps.clone(), p.deformation.taper.clone(), p.deformation.b0.clone()]
    for t in leaves:
        t.requires_grad_(True)

    def f(d, t, rot, a1, a2, eps, taper, b0):
        q = PartParams(Pose(t, rot), Shape(p.shape.a0, a1, a2, None, eps),
                       GlobalDeformation(taper, b0, p.deformation.b1, p.deformation.b2), None)
        return loss(d, part_points(q, u))

    assert torch.autograd.gradcheck(f, (data, *leaves), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_usable_as_training_loss_through_part_model():
    """DataForceLoss back-propagates into every global parameter of a PartModel."""
    p = _params(2, seed=6)
    data = _data(p, 60, sigma=1.0)
    model = PartModel.from_params(p, n_nodes=8)
    with torch.no_grad():
        model.translation.add_(2.0)
        model.local.normal_(0, 0.5, generator=torch.Generator().manual_seed(0))
    loss = DataForceLoss(reduction="mean")(data, model(contour_u(128, dtype=F64)))
    loss.backward()
    for name in ("translation", "rotation", "a1", "a2", "eps", "taper", "b0", "b1", "b2", "local"):
        g = getattr(model, name).grad
        assert g is not None and torch.isfinite(g).all(), name
    assert model.translation.grad.abs().sum() > 0 and model.local.grad.abs().sum() > 0
    # a small gradient step lowers the loss (the gradient is a descent direction)
    grads = [prm.grad for prm in model.parameters() if prm.grad is not None]
    lr = 1e-3 * float(loss.detach()) / float(sum(g.square().sum() for g in grads))  # first-order decrease 0.1 %
    with torch.no_grad():
        for prm in model.parameters():
            if prm.grad is not None:
                prm.sub_(lr * prm.grad)
        after = DataForceLoss(reduction="mean")(data, model(contour_u(128, dtype=F64)))
    assert after < loss
    assert float(loss.detach() - after) == pytest.approx(1e-3 * float(loss.detach()), rel=0.2)


def test_robust_rho_closed_forms():
    sq = torch.tensor([0.0, 1e-6, 0.25, 1.0, 4.0, 100.0, 1e6], dtype=F64)
    c = 2.0
    torch.testing.assert_close(robust_rho(sq, kind=None, scale=c), sq)
    torch.testing.assert_close(robust_rho(sq, kind="cauchy", scale=c), c * c * torch.log1p(sq / (c * c)))
    r = sq.sqrt()
    torch.testing.assert_close(robust_rho(sq, kind="huber", scale=c), torch.where(r <= c, sq, 2 * c * r - c * c))
    # both equal sq to first order for small residuals
    small = torch.tensor([1e-8, 1e-6], dtype=F64)
    for kind in ("cauchy", "huber"):
        torch.testing.assert_close(robust_rho(small, kind=kind, scale=c), small, rtol=1e-6, atol=0)


@pytest.mark.parametrize("kind", ["cauchy", "huber"])
def test_robust_influence_is_bounded(kind):
    # the pull of a datum, d rho / d r, grows linearly (2 r) without a robust penalty
    r = torch.tensor([0.1, 1.0, 10.0, 100.0, 1000.0], dtype=F64, requires_grad=True)
    c = 1.0
    (g,) = torch.autograd.grad(robust_rho(r * r, kind=kind, scale=c).sum(), r)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g[0], 2 * r[0].detach(), rtol=2e-2, atol=0)
    assert torch.all(g <= 2 * c + 1e-12)
    if kind == "cauchy":
        assert g[-1] < 1e-2  # redescending
    else:
        torch.testing.assert_close(g[2:], torch.full((3,), 2 * c, dtype=F64))


def _fit_pose(data: torch.Tensor, p_true: PartParams, start_shift, robust, scale):
    """Fit translation and rotation of a known shape by L-BFGS on DataForceLoss."""
    t = (p_true.pose.translation + torch.as_tensor(start_shift[:2], dtype=F64)).clone().requires_grad_(True)
    rot = (p_true.pose.rotation + start_shift[2]).clone().requires_grad_(True)
    u = contour_u(160, dtype=F64)
    loss = DataForceLoss(robust=robust, robust_scale=scale, reduction="sum")
    opt = torch.optim.LBFGS([t, rot], lr=1.0, max_iter=200, tolerance_grad=1e-10, tolerance_change=1e-12,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        q = PartParams(Pose(t, rot), p_true.shape, p_true.deformation, None)
        e = loss(data, part_points(q, u)) / data.shape[1]
        e.backward()
        return e

    for _ in range(3):
        opt.step(closure)
    return t.detach(), rot.detach()


def test_robust_fit_with_ten_percent_gross_outliers():
    p = _params(1, seed=8)
    L = 2 * float(p.shape.a2)
    N = 300
    data = _data(p, N, sigma=0.01 * L, seed=9)
    g = torch.Generator().manual_seed(10)
    n_out = N // 10
    # a cluster of gross outliers on one side (e.g. a second object), 0.4 - 0.8 L away
    ang = float(p.pose.rotation)
    side = torch.tensor([math.cos(ang), math.sin(ang)], dtype=F64)  # model x axis in the world
    off = (0.4 + 0.4 * torch.rand(n_out, 1, generator=g, dtype=F64)) * L * side
    jitter = 0.15 * L * (torch.rand(n_out, 2, generator=g, dtype=F64) - 0.5)
    out_pts = p.pose.translation + off + jitter
    idx = torch.randperm(N, generator=g)[:n_out]
    data = data.clone()
    data[0, idx] = out_pts
    shift = (0.02 * L, -0.02 * L, 0.05)
    half_width = float(p.shape.a1)
    errs = {}
    for robust in (None, "cauchy", "huber"):
        t, rot = _fit_pose(data, p, shift, robust, 0.1 * half_width)
        errs[robust] = (float((t - p.pose.translation).norm()) / L, abs(float(rot - p.pose.rotation)))
    # plain least squares is dragged towards the outliers; robust fits stay close
    assert errs[None][0] > 0.02
    for robust in ("cauchy", "huber"):
        assert errs[robust][0] < 0.25 * errs[None][0], errs
        assert errs[robust][0] < 0.01, errs
        assert errs[robust][1] < 0.02, errs


def test_option_and_input_errors():
    p = _params(1)
    data, samples = _data(p, 10, sigma=1.0), _samples(p)
    with pytest.raises(ValueError, match="robust"):
        DataForceLoss(robust="tukey")
    with pytest.raises(ValueError, match="reduction"):
        DataForceLoss(reduction="max")
    with pytest.raises(ValueError, match="robust"):
        data_energy(data, samples, robust="l1")
    with pytest.raises(ValueError, match="robust_scale"):
        DataForceLoss(robust="cauchy", robust_scale=0.0)(data, samples)
    with pytest.raises(ValueError, match="weights"):
        DataForceLoss()(data, samples, weights=-torch.ones(1, 10, dtype=F64))
    with pytest.raises(ValueError, match="weights"):
        DataForceLoss()(data, samples, weights=torch.ones(1, 9, dtype=F64))
    with pytest.raises(TypeError, match="bool"):
        DataForceLoss()(data, samples, mask=torch.ones(1, 10))
    with pytest.raises(ValueError, match="mask"):
        DataForceLoss()(data, samples, mask=torch.ones(1, 11, dtype=torch.bool))
    bad = data.clone()
    bad[0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        DataForceLoss()(bad, samples)
    with pytest.raises(ValueError, match="shape"):
        DataForceLoss()(data[0], samples[0])


@pytest.mark.parametrize("closed", [True, False])
def test_energy_gradient_equals_gradient_through_the_full_projection(closed):
    # data_energy differentiates the distance at the found segment position only
    # (envelope theorem); it must give the gradient of the fully differentiable
    # nearest-point distance, for the data and the samples
    p = _params(3)
    data = _data(p, 60, sigma=2.0).requires_grad_(True)
    samples = _samples(p).requires_grad_(True)
    e = data_energy(data, samples, closed=closed)
    gd, gs = torch.autograd.grad(e.sum(), (data, samples))
    ref = 0.5 * closest_points(data, samples, closed=closed).sq_dist.sum()
    rd, rs = torch.autograd.grad(ref, (data, samples))
    torch.testing.assert_close(e.detach(), 0.5 * closest_points(data, samples, closed=closed).sq_dist.sum(-1).detach())
    torch.testing.assert_close(gd, rd, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gs, rs, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("robust", [None, "cauchy", "huber"])
def test_weighted_data_energy_equals_data_energy(robust):
    from torch_artseg.fitting.forces import weighted_data_energy
    p = _params(3)
    data = _data(p, 50, sigma=2.0)
    samples = _samples(p)
    g = torch.Generator().manual_seed(3)
    w = torch.rand(3, 50, generator=g, dtype=data.dtype)
    mask = torch.rand(3, 50, generator=g) > 0.2
    ref = data_energy(data, samples, mask=mask, weights=w, robust=robust, robust_scale=1.5)
    out = weighted_data_energy(data.masked_fill(~mask.unsqueeze(-1), 0.0), samples, w * mask, robust=robust,
                               robust_scale=1.5)
    torch.testing.assert_close(out, ref)
