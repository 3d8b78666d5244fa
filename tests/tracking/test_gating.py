"""Tests of torch_artseg.tracking.gating."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_artseg.tracking import GateResult, chi2_gate, chi2_quantile, gate_points

stats = pytest.importorskip("scipy.stats")

f64 = torch.float64


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 6, 10, 30, 2.5, 0.5])
def test_chi2_quantile_matches_scipy(dof):
    probs = [1e-8, 1e-3, 0.01, 0.1, 0.5, 0.9, 0.95, 0.99, 0.999, 1 - 1e-9]
    got = chi2_quantile(torch.tensor(probs, dtype=f64), dof)
    ref = stats.chi2.ppf(probs, dof)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)


def test_chi2_quantile_large_dof_and_broadcasting():
    probs = torch.tensor([[0.01], [0.5], [0.99]], dtype=f64)
    dofs = torch.tensor([50.0, 100.0, 300.0], dtype=f64)
    got = chi2_quantile(probs, dofs)
    assert got.shape == (3, 3)
    ref = stats.chi2.ppf(probs.numpy(), dofs.numpy())
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-8)  # torch gammainc limits this


def test_chi2_quantile_edges_and_dtype():
    assert float(chi2_quantile(0.0, 3)) == 0.0
    assert math.isinf(float(chi2_quantile(1.0, 3)))
    q32 = chi2_quantile(0.99, 2, dtype=torch.float32)
    assert q32.dtype == torch.float32 and q32.dim() == 0
    assert float(q32) == pytest.approx(-2 * math.log(0.01), rel=1e-6)  # closed form, dof 2
    # monotone in prob
    q = chi2_quantile(torch.linspace(0.01, 0.99, 50, dtype=f64), 3)
    assert bool((q.diff() > 0).all())


def test_chi2_quantile_errors():
    with pytest.raises(ValueError, match="prob"):
        chi2_quantile(1.5, 2)
    with pytest.raises(ValueError, match="prob"):
        chi2_quantile(-0.1, 2)
    with pytest.raises(ValueError, match="prob"):
        chi2_quantile(float("nan"), 2)
    with pytest.raises(ValueError, match="dof"):
        chi2_quantile(0.5, 0)
    with pytest.raises(ValueError, match="dof"):
        chi2_quantile(0.5, torch.tensor([1.0, float("inf")]))
    with pytest.raises(TypeError, match="prob"):
        chi2_quantile("0.5", 2)
    with pytest.raises(TypeError, match="dtype"):
        chi2_quantile(0.5, 2, dtype=torch.int64)


def test_chi2_gate():
    thr = stats.chi2.ppf(0.95, 2)
    m = torch.tensor([0.0, thr * (1 - 1e-9), thr * (1 + 1e-9), 1e6, float("nan")], dtype=f64)
    torch.testing.assert_close(chi2_gate(m, 2, prob=0.95), torch.tensor([True, True, False, False, False]))
    # per-item dof (e.g. number of active measurement components); dof 0 passes only 0
    m2 = torch.tensor([5.0, 5.0, 5.0, 0.0], dtype=torch.float32)
    dof = torch.tensor([1, 3, 6, 0])
    out = chi2_gate(m2, dof, prob=0.95)
    ref = [5.0 <= stats.chi2.ppf(0.95, 1), 5.0 <= stats.chi2.ppf(0.95, 3), 5.0 <= stats.chi2.ppf(0.95, 6), True]
    assert out.tolist() == ref == [False, True, True, True]
    with pytest.raises(ValueError, match="prob"):
        chi2_gate(m, 2, prob=0.0)
    with pytest.raises(ValueError, match="dof"):
        chi2_gate(m, -1)
    with pytest.raises(TypeError, match="floating"):
        chi2_gate(torch.tensor([1, 2]), 2)


def _random_spd(g, shape, d, dtype):
    A = torch.randn(*shape, d, d, generator=g, dtype=dtype)
    return A @ A.transpose(-1, -2) + 0.2 * torch.eye(d, dtype=dtype)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("prob", [0.9, 0.99])
def test_gate_points_inlier_rate_and_outliers(d, prob):
    g = torch.Generator().manual_seed(10 * d + int(prob * 100))
    N = 40000
    cov = _random_spd(g, (N,), d, f64)
    L = torch.linalg.cholesky(cov)
    r = (L @ torch.randn(N, d, 1, generator=g, dtype=f64)).squeeze(-1)  # r ~ N(0, cov)
    # gross outliers: 30 standard deviations along a random direction
    n_out = 500
    u = torch.randn(n_out, d, generator=g, dtype=f64)
    u = u / u.norm(dim=-1, keepdim=True)
    r_out = 30.0 * (L[:n_out] @ u.unsqueeze(-1)).squeeze(-1)
    res = gate_points(torch.cat([r, r_out]), torch.cat([cov, cov[:n_out]]), prob=prob)
    assert isinstance(res, GateResult)
    assert res.accepted.dtype == torch.bool and res.accepted.shape == (N + n_out,)
    rate = res.accepted[:N].double().mean().item()
    sigma = math.sqrt(prob * (1 - prob) / N)
    assert abs(rate - prob) < 4 * sigma
    assert not bool(res.accepted[N:].any())


def test_gate_points_mahalanobis_reference_and_shared_cov():
    g = torch.Generator().manual_seed(1)
    B, N, d = 3, 7, 2
    r = torch.randn(B, N, d, generator=g, dtype=f64)
    cov = _random_spd(g, (B,), d, f64)  # shared by the points of each item
    res = gate_points(r, cov)
    assert res.mahalanobis.shape == (B, N)
    rn, cn = r.numpy(), cov.numpy()
    ref = np.einsum("bni,bij,bnj->bn", rn, np.linalg.inv(cn), rn)
    np.testing.assert_allclose(res.mahalanobis.numpy(), ref, rtol=1e-12)
    per_point = gate_points(r, cov.unsqueeze(1).expand(B, N, d, d))
    torch.testing.assert_close(per_point.mahalanobis, res.mahalanobis)
    assert torch.equal(per_point.accepted, res.accepted)
    torch.testing.assert_close(res.accepted, torch.from_numpy(ref <= stats.chi2.ppf(0.99, d)))
    # one (d, d) covariance for everything
    glob = gate_points(r, cov[0])
    np.testing.assert_allclose(
        glob.mahalanobis.numpy(), np.einsum("bni,ij,bnj->bn", rn, np.linalg.inv(cn[0]), rn), rtol=1e-12
    )


def test_gate_points_float32():
    g = torch.Generator().manual_seed(2)
    r = torch.randn(5, 3, generator=g)
    cov = _random_spd(g, (5,), 3, torch.float32)
    res = gate_points(r, cov)
    assert res.mahalanobis.dtype == torch.float32
    ref = gate_points(r.double(), cov.double())
    torch.testing.assert_close(res.mahalanobis.double(), ref.mahalanobis, rtol=1e-4, atol=1e-5)


def test_gate_points_errors():
    r = torch.zeros(4, 2, dtype=f64)
    cov = torch.eye(2, dtype=f64).expand(4, 2, 2)
    with pytest.raises(ValueError, match="cov"):
        gate_points(r, torch.eye(3, dtype=f64))
    with pytest.raises(ValueError, match="positive definite"):
        gate_points(r, -cov)
    with pytest.raises(ValueError, match="residuals"):
        gate_points(torch.zeros(2, dtype=f64), torch.eye(2, dtype=f64))
    bad = r.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="residuals"):
        gate_points(bad, cov)
    with pytest.raises(TypeError, match="dtype"):
        gate_points(r, cov.float())
    with pytest.raises(ValueError, match="broadcast"):
        gate_points(torch.zeros(3, 4, 2, dtype=f64), torch.eye(2, dtype=f64).expand(2, 2, 2))
