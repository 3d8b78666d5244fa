"""Tests of the fuzzy force-assignment weights (seed §3.1 as corrected in DESIGN.md §2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_artseg
from torch_artseg.fitting.fuzzy import FuzzyWeights, fuzzy_weights

DTYPES = [torch.float32, torch.float64]


def _rand_sq(shape, dtype, seed=0, lo=1e-2, hi=1e2):
    g = torch.Generator().manual_seed(seed)
    # log-uniform distances spanning four decades
    e = torch.rand(shape, generator=g, dtype=torch.float64)
    return (lo * (hi / lo) ** e).to(dtype)


def _reference(sq: np.ndarray, m: float) -> np.ndarray:
    """Fuzzy c-means membership written directly: D^(-1/(m-1)) normalised (float64 numpy)."""
    a = np.asarray(sq, dtype=np.float64) ** (-1.0 / (m - 1.0))
    return a / a.sum(-1, keepdims=True)


def test_public_export():
    assert torch_artseg.fuzzy_weights is fuzzy_weights


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("m", [1.5, 2.0, 3.0])
def test_sum_to_one_and_matches_reference(dtype, m):
    sq = _rand_sq((7, 4), dtype)
    w = fuzzy_weights(sq, fuzzifier=m)
    assert w.dtype == dtype and w.shape == sq.shape
    assert torch.all(w >= 0) and torch.all(w <= 1)
    torch.testing.assert_close(w.sum(-1), torch.ones(7, dtype=dtype))
    ref = _reference(sq.double().numpy(), m)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(w.double().numpy(), ref, rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_two_models_fuzzifier_two_is_d2_over_sum(dtype):
    sq = _rand_sq((50, 2), dtype, seed=1)
    w = fuzzy_weights(sq)
    d1, d2 = sq[:, 0], sq[:, 1]
    torch.testing.assert_close(w[:, 0], d2 / (d1 + d2))
    torch.testing.assert_close(w[:, 1], d1 / (d1 + d2))


@pytest.mark.parametrize("dtype", DTYPES)
def test_nearer_model_weighs_more(dtype):
    sq = _rand_sq((200, 5), dtype, seed=2)
    w = fuzzy_weights(sq)
    # the weights are ordered exactly opposite to the distances
    order_d = torch.argsort(sq, dim=-1)
    order_w = torch.argsort(w, dim=-1, descending=True)
    assert torch.equal(order_d, order_w)
    assert torch.equal(w.argmax(-1), sq.argmin(-1))


def test_sharpens_as_ratio_grows():
    ratios = torch.tensor([1.0, 1.5, 2.0, 4.0, 10.0, 100.0, 1e4], dtype=torch.float64)
    sq = torch.stack([torch.ones_like(ratios), ratios], -1)  # model 0 nearer by the ratio
    w = fuzzy_weights(sq)[:, 0]
    assert w[0] == pytest.approx(0.5)
    assert torch.all(w[1:] > w[:-1])  # strictly increasing
    assert w[-1] > 0.9998
    # a fuzzifier closer to 1 is harder, a larger one fuzzier
    s = torch.tensor([[1.0, 4.0]], dtype=torch.float64)
    hard, mid, soft = (fuzzy_weights(s, fuzzifier=f)[0, 0] for f in (1.2, 2.0, 4.0))
    assert hard > mid > soft > 0.5


@pytest.mark.parametrize("dtype", DTYPES)
def test_zero_distance_is_exactly_one_hot(dtype):
    sq = torch.tensor([[0.0, 1e-30, 5.0], [3.0, 0.0, 0.0], [0.0, 1.0, 2.0]], dtype=dtype)
    w = fuzzy_weights(sq)
    expected = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [1.0, 0.0, 0.0]], dtype=dtype)
    assert torch.equal(w, expected)


@pytest.mark.parametrize("dtype,scale", [(torch.float64, 1e30), (torch.float32, 1e30),
                                         (torch.float64, 1e300), (torch.float32, 1e38),
                                         (torch.float64, 1e-300), (torch.float32, 1e-30)])
def test_huge_and_tiny_distances_are_stable(dtype, scale):
    sq = torch.tensor([[1.0, 3.0], [2.0, 2.0]], dtype=torch.float64) * scale
    sq = sq.to(dtype)
    assert torch.isfinite(sq).all()
    w = fuzzy_weights(sq)
    assert torch.isfinite(w).all()
    expected = torch.tensor([[0.75, 0.25], [0.5, 0.5]], dtype=dtype)
    torch.testing.assert_close(w, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
def test_mask(dtype):
    sq = _rand_sq((6, 3), dtype, seed=3)
    mask = torch.tensor([[True, True, True], [True, False, True], [False, True, True],
                         [True, True, False], [False, False, True], [True, False, False]])
    w = fuzzy_weights(sq, mask=mask)
    assert torch.all(w[~mask] == 0)
    torch.testing.assert_close(w.sum(-1), torch.ones(6, dtype=dtype))
    for i in range(6):  # equals the weights computed over the allowed models only
        sub = fuzzy_weights(sq[i, mask[i]].unsqueeze(0))[0]
        torch.testing.assert_close(w[i, mask[i]], sub)
    # disallowed entries are ignored, even when they are infinite or NaN
    bad = sq.clone()
    bad[~mask] = float("inf")
    bad[1, 1] = float("nan")
    torch.testing.assert_close(fuzzy_weights(bad, mask=mask), w)


def test_mask_errors():
    sq = torch.ones(4, 2)
    with pytest.raises(ValueError, match="at least one allowed model"):
        fuzzy_weights(sq, mask=torch.tensor([[True, True], [False, False], [True, False], [True, True]]))
    with pytest.raises(TypeError, match="bool"):
        fuzzy_weights(sq, mask=torch.ones(4, 2))
    with pytest.raises(ValueError, match="mask"):
        fuzzy_weights(sq, mask=torch.ones(4, 3, dtype=torch.bool))


def test_input_errors():
    with pytest.raises(ValueError, match=">= 0"):
        fuzzy_weights(torch.tensor([[1.0, -1.0]]))
    with pytest.raises(ValueError, match="finite"):
        fuzzy_weights(torch.tensor([[1.0, float("nan")]]))
    with pytest.raises(ValueError, match="fuzzifier"):
        fuzzy_weights(torch.ones(3, 2), fuzzifier=1.0)
    with pytest.raises(TypeError, match="floating"):
        fuzzy_weights(torch.ones(3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="shape"):
        fuzzy_weights(torch.ones(3))


def test_batched_leading_dims_equal_loop():
    sq = _rand_sq((2, 3, 5, 4), torch.float64, seed=4)
    w = fuzzy_weights(sq, fuzzifier=2.5)
    for a in range(2):
        for b in range(3):
            torch.testing.assert_close(w[a, b], fuzzy_weights(sq[a, b], fuzzifier=2.5), rtol=0, atol=0)


def test_module_equals_function():
    sq = _rand_sq((5, 3), torch.float64, seed=5)
    mask = torch.rand(5, 3, generator=torch.Generator().manual_seed(0)) > 0.3
    mask[:, 0] = True
    mod = FuzzyWeights(fuzzifier=3.0)
    assert isinstance(mod, torch.nn.Module)
    torch.testing.assert_close(mod(sq, mask), fuzzy_weights(sq, fuzzifier=3.0, mask=mask))
    with pytest.raises(ValueError):
        FuzzyWeights(fuzzifier=0.5)


@pytest.mark.parametrize("m", [2.0, 3.0])
def test_gradcheck(m):
    sq = _rand_sq((4, 3), torch.float64, seed=6, lo=0.1, hi=10.0).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda s: fuzzy_weights(s, fuzzifier=m), (sq,))
    mask = torch.tensor([[True, True, False], [True, True, True], [False, True, True], [True, False, True]])
    assert torch.autograd.gradcheck(lambda s: fuzzy_weights(s, fuzzifier=m, mask=mask), (sq,))


def test_float32_matches_float64():
    sq = _rand_sq((30, 3), torch.float64, seed=7)
    torch.testing.assert_close(fuzzy_weights(sq.float()).double(), fuzzy_weights(sq), rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- the seed's eq. (5)


def _eq5_as_printed(D: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Eq. (5) of the seed, literally: p_j = 1/m + sum_k D_j (P_jk - 1/m) / sum_j D_j.

    D: (m,) squared distances of one datum to its nearest point x^j on each model j;
    P: (m, m) memberships, P[j, k] = certainty that model point x^j belongs to model k.
    """
    m = D.shape[0]
    return np.array([1.0 / m + sum(D[j] * (P[j, k] - 1.0 / m) for k in range(m)) / D.sum()
                     for j in range(m)])


def _eq5_swapped(D: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Eq. (5) with the summation index in the numerator read as k: sum_k D_k (P_kj - 1/m)."""
    m = D.shape[0]
    return np.array([1.0 / m + sum(D[k] * (P[k, j] - 1.0 / m) for k in range(m)) / D.sum()
                     for j in range(m)])


def _minimise_text_energy(D: np.ndarray) -> np.ndarray:
    """Minimiser of the energy the text describes, by solving its KKT system numerically.

    E(p) = sum_j (1 / D_j) sum_k (p_k - P_jk)^2 with one-hot P (the datum's membership
    vector close to each model point's membership, weighted by inverse squared
    distance), subject to sum_k p_k = 1.
    """
    m = D.shape[0]
    P = np.eye(m)
    inv = 1.0 / D
    # dE/dp_k = 2 sum_j inv_j (p_k - P_jk) = lam ;  sum p = 1
    A = np.zeros((m + 1, m + 1))
    rhs = np.zeros(m + 1)
    for k in range(m):
        A[k, k] = 2.0 * inv.sum()
        A[k, m] = -1.0
        rhs[k] = 2.0 * (inv * P[:, k]).sum()
    A[m, :m] = 1.0
    rhs[m] = 1.0
    return np.linalg.solve(A, rhs)[:m]


@pytest.mark.parametrize("m", [2, 3, 5])
def test_eq5_as_printed_gives_uniform_weights(m):
    rng = np.random.default_rng(m)
    P = np.eye(m)  # one-hot memberships of model points, as the seed defines them
    for _ in range(5):
        D = rng.uniform(0.1, 10.0, size=m)
        # as printed: 1/m whatever the distances (the numerator sums P_jk - 1/m to zero)
        np.testing.assert_allclose(_eq5_as_printed(D, P), np.full(m, 1.0 / m), rtol=0, atol=1e-15)
        # index swapped: D_j / sum D, the farthest model gets the largest weight
        sw = _eq5_swapped(D, P)
        np.testing.assert_allclose(sw, D / D.sum(), rtol=1e-12)
        assert sw.argmax() == D.argmax()
        # the library's weights are the minimiser of the energy the text describes
        w = fuzzy_weights(torch.as_tensor(D).unsqueeze(0))[0].numpy()
        np.testing.assert_allclose(w, _minimise_text_energy(D), rtol=1e-12)
        assert w.argmax() == D.argmin()


def test_eq3_as_printed_is_minimised_by_uniform_weights():
    """Eq. (3) read literally, sum_j sum_k (p_j - P_jk)^2 / D_j, is also minimised by 1/m."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(0)
    m = 3
    P = np.eye(m)
    D = rng.uniform(0.5, 5.0, size=m)

    def energy(p):
        return sum((p[j] - P[j, k]) ** 2 / D[j] for j in range(m) for k in range(m))

    res = minimize(energy, x0=np.array([0.7, 0.2, 0.1]), method="SLSQP",
                   constraints=[{"type": "eq", "fun": lambda p: p.sum() - 1.0}], tol=1e-14)
    np.testing.assert_allclose(res.x, np.full(m, 1.0 / m), atol=1e-6)
