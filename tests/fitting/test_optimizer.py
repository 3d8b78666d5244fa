"""Tests of PhysicsOptimizer (explicit-Euler first-order dynamics) and max_stable_dt."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_artseg
from torch_artseg.fitting.optimizer import PhysicsOptimizer, max_stable_dt

F64 = torch.float64


def _spd(B: int, n: int, *, seed: int, cond: float = 10.0, dtype=F64) -> torch.Tensor:
    """Random SPD matrices with eigenvalues log-spaced in [1, cond]."""
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(B, n, n, generator=g, dtype=F64))
    lam = torch.logspace(0, float(np.log10(cond)), n, dtype=F64)
    return (Q * lam) @ Q.transpose(1, 2)


class Quadratic:
    """Per-item energies E_b(q) = 1/2 q^T A_b q - b_b^T q of a (B, n) parameter."""

    def __init__(self, A: torch.Tensor, b: torch.Tensor, q0: torch.Tensor):
        self.A, self.b = A, b
        self.q = torch.nn.Parameter(q0.clone())
        self.calls = 0

    def energy(self) -> torch.Tensor:
        q = self.q
        return 0.5 * (q.unsqueeze(1) @ self.A @ q.unsqueeze(-1)).reshape(-1) - (self.b * q).sum(-1)

    def closure_for(self, opt):
        def closure():
            self.calls += 1
            opt.zero_grad()
            e = self.energy()
            e.sum().backward()
            return e

        return closure

    def solution(self) -> torch.Tensor:
        return torch.linalg.solve(self.A, self.b)


def _run(opt, prob: Quadratic, steps: int, record=False):
    closure = prob.closure_for(opt)
    hist = []
    for _ in range(steps):
        e = opt.step(closure)
        if record:
            hist.append((e.clone(), opt.accepted.clone(), opt.converged.clone(), prob.q.detach().clone()))
        if bool(opt.converged.all()):
            break
    return hist


def test_public_export():
    assert torch_artseg.PhysicsOptimizer is PhysicsOptimizer
    assert issubclass(PhysicsOptimizer, torch.optim.Optimizer)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_converges_to_the_minimiser_of_a_quadratic(dtype):
    B, n = 4, 5
    A = _spd(B, n, seed=0, cond=20.0).to(dtype)
    b = torch.randn(B, n, generator=torch.Generator().manual_seed(1), dtype=F64).to(dtype)
    prob = Quadratic(A, b, torch.zeros(B, n, dtype=dtype))
    opt = PhysicsOptimizer([prob.q], dt=1.0, rtol=1e-10 if dtype == F64 else 1e-6, atol=1e-14)
    _run(opt, prob, 3000)
    assert bool(opt.converged.all())
    tol = 1e-4 if dtype == F64 else 2e-2
    torch.testing.assert_close(prob.q.detach(), prob.solution(), rtol=tol, atol=tol)
    assert opt.dt.shape == (B,) and opt.dt.dtype == dtype


def test_energy_never_increases_on_accepted_steps():
    B, n = 3, 6
    A = _spd(B, n, seed=2, cond=100.0)
    b = torch.randn(B, n, generator=torch.Generator().manual_seed(3), dtype=F64)
    prob = Quadratic(A, b, torch.randn(B, n, generator=torch.Generator().manual_seed(4), dtype=F64) * 5)
    opt = PhysicsOptimizer([prob.q], dt=10.0, grow=2.0)  # starts far above the stable step
    prev = prob.energy().detach()
    n_rejected = 0
    for e, acc, _, q in _run(opt, prob, 200, record=True):
        assert torch.all(e <= prev + 1e-12)
        assert torch.all(e[~acc] == prev[~acc])  # rejected items keep their energy
        n_rejected += int((~acc).sum())
        # the reported energy is that of the current state
        e_q = 0.5 * (q.unsqueeze(1) @ A @ q.unsqueeze(-1)).reshape(-1) - (b * q).sum(-1)
        torch.testing.assert_close(e, e_q)
        prev = e
    assert n_rejected > 0  # the adaptation was exercised


def test_energy_property_is_that_of_the_current_parameters():
    """``energy`` is None before the first step and after ``reset``; after a step it equals
    the energies of the current (accepted) parameters, what ``step`` returned."""
    B, n = 2, 4
    A = _spd(B, n, seed=7)
    b = torch.randn(B, n, generator=torch.Generator().manual_seed(8), dtype=F64)
    prob = Quadratic(A, b, torch.randn(B, n, generator=torch.Generator().manual_seed(9), dtype=F64))
    opt = PhysicsOptimizer([prob.q], dt=1.0)
    assert opt.energy is None
    e = opt.step(prob.closure_for(opt))
    torch.testing.assert_close(opt.energy, e)
    torch.testing.assert_close(opt.energy, prob.energy().detach())
    opt.reset()
    assert opt.energy is None


def test_per_item_dt_adaptation_is_independent():
    """A stiff item does not slow down or destabilise a soft one in the same batch."""
    n = 3
    soft = torch.diag(torch.tensor([1.0, 0.8, 0.5], dtype=F64))
    stiff = torch.diag(torch.tensor([1e4, 5e3, 2e3], dtype=F64))  # stiff but well conditioned
    b = torch.ones(2, n, dtype=F64)
    q0 = torch.zeros(2, n, dtype=F64)
    both = Quadratic(torch.stack([soft, stiff]), b, q0)
    alone = Quadratic(soft.unsqueeze(0), b[:1], q0[:1])
    opt_b = PhysicsOptimizer([both.q], dt=1.0)
    opt_a = PhysicsOptimizer([alone.q], dt=1.0)
    hb = _run(opt_b, both, 400, record=True)
    ha = _run(opt_a, alone, 400, record=True)
    # the soft item follows exactly the trajectory it has alone
    for (eb, _, cb, qb), (ea, _, ca, qa) in zip(hb, ha):
        torch.testing.assert_close(qb[0], qa[0], rtol=0, atol=0)
        assert bool(cb[0]) == bool(ca[0])
    assert len(ha) <= len(hb)
    # the stiff item's dt settled near its own stability limit 2 / 1e4, the soft one's did not
    assert float(opt_b.dt[1]) < 4e-3 < float(opt_b.dt[0])
    torch.testing.assert_close(both.q.detach(), both.solution(), rtol=1e-3, atol=1e-3)


def test_matrix_damping_is_a_newton_step_for_a_quadratic():
    B, n = 3, 4
    A = _spd(B, n, seed=5, cond=1e3)
    b = torch.randn(B, n, generator=torch.Generator().manual_seed(6), dtype=F64)
    q0 = torch.randn(B, n, generator=torch.Generator().manual_seed(7), dtype=F64)
    prob = Quadratic(A, b, q0)
    opt = PhysicsOptimizer([dict(params=[prob.q], damping=A, matrix=True)], dt=1.0)
    opt.step(prob.closure_for(opt))
    # q - A^-1 (A q - b) = A^-1 b in one step
    torch.testing.assert_close(prob.q.detach(), prob.solution(), rtol=1e-10, atol=1e-10)


def test_matrix_damping_over_several_parameters_uses_their_concatenation():
    B = 2
    A = _spd(B, 5, seed=8, cond=50.0)
    b = torch.randn(B, 5, generator=torch.Generator().manual_seed(9), dtype=F64)
    x = torch.nn.Parameter(torch.zeros(B, 2, dtype=F64))     # flat entries 0, 1
    y = torch.nn.Parameter(torch.zeros(B, 3, 1, dtype=F64))  # flat entries 2, 3, 4
    opt = PhysicsOptimizer([dict(params=[x, y], damping=A, matrix=True)], dt=1.0)

    def closure():
        opt.zero_grad()
        q = torch.cat([x, y.reshape(B, 3)], -1)
        e = 0.5 * (q.unsqueeze(1) @ A @ q.unsqueeze(-1)).reshape(-1) - (b * q).sum(-1)
        e.sum().backward()
        return e

    opt.step(closure)
    sol = torch.linalg.solve(A, b)
    torch.testing.assert_close(x.detach(), sol[:, :2], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(y.detach().reshape(B, 3), sol[:, 2:], rtol=1e-10, atol=1e-10)


def test_matrix_damping_must_be_spd():
    q = torch.nn.Parameter(torch.ones(1, 2, dtype=F64))
    D = torch.tensor([[[1.0, 0.0], [0.0, -1.0]]], dtype=F64)
    opt = PhysicsOptimizer([dict(params=[q], damping=D, matrix=True)])

    def closure():
        opt.zero_grad()
        e = q.square().sum(-1)
        e.sum().backward()
        return e

    with pytest.raises(ValueError, match="positive definite"):
        opt.step(closure)


def test_diagonal_damping_per_item_and_parameter():
    # D dq/dt = -(q - 1) with D = d: one step of dt = d moves q exactly to 1
    d = torch.tensor([[0.5, 2.0], [4.0, 1.0]], dtype=F64)
    q = torch.nn.Parameter(torch.zeros(2, 2, dtype=F64))
    opt = PhysicsOptimizer([dict(params=[q], damping=d)], dt=1.0, adaptive=False)

    def closure():
        opt.zero_grad()
        e = 0.5 * (q - 1).square().sum(-1)
        e.sum().backward()
        return e

    opt.step(closure)
    torch.testing.assert_close(q.detach(), 1.0 / d)


@pytest.mark.parametrize("damping", [1.0, "vector"])
def test_max_stable_dt_is_two_over_lambda_max(damping):
    B, n = 3, 4
    K = _spd(B, n, seed=10, cond=30.0) * 7.0
    D = torch.rand(B, n, generator=torch.Generator().manual_seed(11), dtype=F64) + 0.5 if damping == "vector" else 1.0
    got = max_stable_dt(K, D)
    Dm = np.ones((B, n)) if damping == 1.0 else D.numpy()
    ref = [2.0 / np.max(np.linalg.eigvals(np.diag(1.0 / Dm[i]) @ K[i].numpy()).real) for i in range(B)]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10)
    # zero stiffness: any step is stable
    assert torch.isinf(max_stable_dt(torch.zeros(2, 3, 3, dtype=F64))).all()


@pytest.mark.parametrize("factor,stable", [(0.95, True), (1.05, False)])
def test_plain_euler_is_stable_exactly_below_max_stable_dt(factor, stable):
    B, n = 2, 3
    K = _spd(B, n, seed=12, cond=10.0)
    d = torch.tensor([[1.0, 2.0, 0.5], [3.0, 1.0, 1.0]], dtype=F64)
    dt = float(max_stable_dt(K, d).min()) * factor
    K = K[:1]
    d = d[:1]
    dt = float(max_stable_dt(K, d)) * factor
    prob = Quadratic(K, torch.zeros(1, n, dtype=F64), torch.ones(1, n, dtype=F64))
    opt = PhysicsOptimizer([dict(params=[prob.q], damping=d)], dt=dt, adaptive=False, rtol=0.0, atol=0.0)
    closure = prob.closure_for(opt)
    for _ in range(300):
        opt.step(closure)
    assert float(opt.dt) == pytest.approx(dt)  # the non-adaptive step stays fixed
    size = float(prob.q.detach().norm())
    if stable:
        assert size < 1e-3
    else:
        assert size > 1e3


def test_converged_items_are_frozen_and_flagged():
    A = torch.stack([torch.eye(2, dtype=F64), 50.0 * torch.eye(2, dtype=F64)])
    prob = Quadratic(A, torch.ones(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64))
    opt = PhysicsOptimizer([prob.q], dt=1.0, rtol=1e-8)
    closure = prob.closure_for(opt)
    frozen_at = None
    for _ in range(500):
        opt.step(closure)
        if frozen_at is None and bool(opt.converged[0]) and not bool(opt.converged[1]):
            frozen_at = prob.q.detach()[0].clone()
        if frozen_at is not None:
            torch.testing.assert_close(prob.q.detach()[0], frozen_at, rtol=0, atol=0)
        if bool(opt.converged.all()):
            break
    assert frozen_at is not None and bool(opt.converged.all())


def test_project_keeps_iterates_feasible_and_stops_at_the_bound():
    # minimise 1/2 |q - (2, -1)|^2_A subject to q >= 0 (projection by clamping);
    # with a coupled matrix damping the projected step is not a descent direction at the bound
    A = torch.tensor([[[2.0, 0.9], [0.9, 1.0]]], dtype=F64)
    target = torch.tensor([[2.0, -1.0]], dtype=F64)
    q = torch.nn.Parameter(torch.tensor([[1.0, 1.0]], dtype=F64))
    seen = []

    def project():
        q.data.clamp_(min=0.0)

    opt = PhysicsOptimizer([dict(params=[q], damping=A, matrix=True)], dt=1.0, project=project)

    def closure():
        opt.zero_grad()
        seen.append(float(q.detach().min()))
        r = (q - target).unsqueeze(-1)
        e = 0.5 * (r.transpose(1, 2) @ A @ r).reshape(-1)
        e.sum().backward()
        return e

    for _ in range(100):
        opt.step(closure)
        if bool(opt.converged.all()):
            break
    assert bool(opt.converged.all())
    assert min(seen) >= 0.0  # every evaluated state was feasible
    # the constrained minimiser: q2 = 0 and dE/dq1 = 2 (q1 - 2) + 0.9 (0 + 1) = 0, q1 = 1.55
    # (projecting the full Newton step would stall at (2, 0))
    torch.testing.assert_close(q.detach(), torch.tensor([[1.55, 0.0]], dtype=F64), rtol=1e-3, atol=1e-3)


def test_reset_restarts_after_the_problem_changes():
    A = torch.eye(2, dtype=F64).unsqueeze(0)
    prob = Quadratic(A, torch.ones(1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64))
    opt = PhysicsOptimizer([prob.q], dt=0.5, rtol=1e-10)
    _run(opt, prob, 200)
    assert bool(opt.converged.all())
    prob.b = -torch.ones(1, 2, dtype=F64)  # new data
    opt.reset()
    _run(opt, prob, 200)
    torch.testing.assert_close(prob.q.detach(), -torch.ones(1, 2, dtype=F64), rtol=1e-4, atol=1e-4)


def test_errors():
    q = torch.nn.Parameter(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="dt"):
        PhysicsOptimizer([q], dt=0.0)
    with pytest.raises(ValueError, match="shrink"):
        PhysicsOptimizer([q], shrink=1.5)
    opt = PhysicsOptimizer([q])
    with pytest.raises(ValueError, match="closure"):
        opt.step(None)
    with pytest.raises(TypeError, match="Tensor"):
        opt.step(lambda: 1.0)


def test_an_item_that_cannot_decrease_is_stalled_not_converged():
    # item 0: a quadratic; item 1: its force points uphill (a wrong gradient), so every
    # step is rejected until dt reaches dt_min
    q = torch.tensor([[3.0], [3.0]], dtype=torch.float64, requires_grad=True)
    opt = PhysicsOptimizer([q], dt=1.0, dt_min=1e-6)

    def closure():
        opt.zero_grad()
        e = (q.square()).sum(-1)
        (e[0] - e[1]).backward()
        return e.detach()

    for _ in range(60):
        opt.step(closure)
        if bool(opt.converged.all()):
            break
    assert bool(opt.converged.all())
    assert opt.stalled.tolist() == [False, True]
    assert abs(float(q[0, 0].detach())) < 1e-3 and float(q[1, 0].detach()) == 3.0
