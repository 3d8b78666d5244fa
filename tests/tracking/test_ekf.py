"""Tests of torch_artseg.tracking.ekf against independent references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_artseg.tracking import (
    ExtendedKalmanFilter,
    GaussianState,
    UpdateResult,
    constant_velocity,
    ekf_predict,
    ekf_update,
)

f64 = torch.float64


def wrap(a):
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def angle_residual_last(z, hx):
    """Subtraction with the last component (a bearing) wrapped to [-pi, pi)."""
    d = z - hx
    return torch.cat([d[..., :-1], wrap(d[..., -1:])], -1)


def random_spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.5 * np.eye(n))


# --------------------------------------------------------------------------- references


def numpy_kf(x, P, F, Q, H, R, zs):
    """Textbook linear Kalman filter (simple covariance update, explicit inverse)."""
    out = []
    for z in zs:
        x = F @ x
        P = F @ P @ F.T + Q
        y = z - H @ x
        S = H @ P @ H.T + R
        Si = np.linalg.inv(S)
        K = P @ H.T @ Si
        x = x + K @ y
        P = (np.eye(len(x)) - K @ H) @ P
        maha = float(y @ Si @ y)
        ll = -0.5 * (maha + np.log(np.linalg.det(S)) + len(z) * np.log(2 * np.pi))
        out.append((x.copy(), P.copy(), y, S, maha, ll))
    return out


def test_linear_matches_numpy_textbook_kf():
    rng = np.random.default_rng(0)
    n, m, dt = 2, 2, 0.1
    F, Q = constant_velocity(n, dt, q=0.5, dtype=f64)
    Fn, Qn = F.numpy(), Q.numpy()
    Hn = np.hstack([np.eye(m), np.zeros((m, n))]) + 0.1 * rng.standard_normal((m, 2 * n))
    Rn = random_spd(rng, m, 0.05)
    x0 = rng.standard_normal(2 * n)
    P0 = random_spd(rng, 2 * n)
    zs = rng.standard_normal((12, m))
    ref = numpy_kf(x0, P0, Fn, Qn, Hn, Rn, zs)

    st = GaussianState(torch.tensor(x0), torch.tensor(P0))
    H, R = torch.tensor(Hn), torch.tensor(Rn)
    for k, z in enumerate(zs):
        st = ekf_predict(st, None, Q, F=F)
        res = ekf_update(st, torch.tensor(z), None, R, H=H)
        st = res.state
        xr, Pr, yr, Sr, mr, llr = ref[k]
        np.testing.assert_allclose(st.x.numpy(), xr, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.P.numpy(), Pr, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.innovation.numpy(), yr, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(res.S.numpy(), Sr, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(float(res.mahalanobis), mr, rtol=1e-10)
        np.testing.assert_allclose(float(res.log_likelihood), llr, rtol=1e-10)


def test_linear_through_callables_equals_matrices():
    """Linear f/h given as callables (autograd Jacobians) == matrix path."""
    rng = np.random.default_rng(1)
    F = torch.tensor(np.eye(3) + 0.1 * rng.standard_normal((3, 3)))
    H = torch.tensor(rng.standard_normal((2, 3)))
    Q = torch.tensor(random_spd(rng, 3, 0.1))
    R = torch.tensor(random_spd(rng, 2, 0.1))
    st = GaussianState(torch.tensor(rng.standard_normal(3)), torch.tensor(random_spd(rng, 3)))
    z = torch.tensor(rng.standard_normal(2))
    a = ekf_update(ekf_predict(st, None, Q, F=F), z, None, R, H=H)
    pf = ekf_predict(st, lambda x: (F @ x.unsqueeze(-1)).squeeze(-1), Q)
    b = ekf_update(pf, z, lambda x: (H @ x.unsqueeze(-1)).squeeze(-1), R)
    for u, v in zip([a.state.x, a.state.P, a.S, a.mahalanobis], [b.state.x, b.state.P, b.S, b.mahalanobis]):
        torch.testing.assert_close(u, v, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- filterpy

filterpy_kalman = pytest.importorskip("filterpy.kalman")

G_L, DT_P = 9.81 / 1.5, 0.05  # pendulum g/L, time step
LEN = 1.5


def pend_f_torch(x):
    th, om = x[..., 0], x[..., 1]
    return torch.stack([th + DT_P * om, om - DT_P * G_L * torch.sin(th)], -1)


def pend_h_torch(x):
    th = x[..., 0]
    return torch.stack([LEN * torch.sin(th), -LEN * torch.cos(th)], -1)


def pend_f_np(x):
    th, om = x[0, 0], x[1, 0]
    return np.array([[th + DT_P * om], [om - DT_P * G_L * np.sin(th)]])


def pend_F_np(x):
    th = x[0, 0]
    return np.array([[1.0, DT_P], [-DT_P * G_L * np.cos(th), 1.0]])


def pend_h_np(x):
    th = x[0, 0]
    return np.array([[LEN * np.sin(th)], [-LEN * np.cos(th)]])


def pend_H_np(x):
    th = x[0, 0]
    return np.array([[LEN * np.cos(th), 0.0], [LEN * np.sin(th), 0.0]])


def rb_h_torch(x):
    px, py = x[..., 0], x[..., 1]
    return torch.stack([torch.sqrt(px**2 + py**2), torch.atan2(py, px)], -1)


def rb_h_np(x):
    px, py = x[0, 0], x[1, 0]
    return np.array([[np.hypot(px, py)], [np.arctan2(py, px)]])


def rb_H_np(x):
    px, py = x[0, 0], x[1, 0]
    r2 = px**2 + py**2
    r = np.sqrt(r2)
    return np.array([[px / r, py / r, 0, 0], [-py / r2, px / r2, 0, 0]])


def rb_residual_np(a, b):
    d = a - b
    d[1] = (d[1] + np.pi) % (2 * np.pi) - np.pi
    return d


class NonlinearFilterpyEKF(filterpy_kalman.ExtendedKalmanFilter):
    def __init__(self, dim_x, dim_z, fx, FJ):
        super().__init__(dim_x, dim_z)
        self._fx, self._FJ = fx, FJ

    def predict(self, u=0):  # nonlinear mean, linearised covariance
        self.F = self._FJ(self.x)
        super().predict(u)

    def predict_x(self, u=0):
        self.x = self._fx(self.x)


def test_matches_filterpy_pendulum():
    rng = np.random.default_rng(2)
    Qn = np.diag([1e-4, 1e-3])
    Rn = np.diag([0.02, 0.03]) ** 2
    x0, P0 = np.array([0.8, -0.3]), np.diag([0.2, 0.5])
    th, om, zs = 0.6, 0.0, []
    for _ in range(25):
        th, om = th + DT_P * om, om - DT_P * G_L * np.sin(th)
        zs.append(np.array([LEN * np.sin(th), -LEN * np.cos(th)]) + rng.normal(0, [0.02, 0.03]))

    fp = NonlinearFilterpyEKF(2, 2, pend_f_np, pend_F_np)
    fp.x, fp.P, fp.Q, fp.R = x0.reshape(2, 1).copy(), P0.copy(), Qn, Rn
    ek = ExtendedKalmanFilter(
        torch.tensor(x0), torch.tensor(P0), Q=torch.tensor(Qn), R=torch.tensor(Rn), f=pend_f_torch, h=pend_h_torch
    )
    for k, z in enumerate(zs):
        fp.predict()
        ek.predict()
        np.testing.assert_allclose(ek.x.numpy(), fp.x[:, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ek.P.numpy(), fp.P, rtol=1e-10, atol=1e-12)
        if k % 5 == 3:  # a skipped measurement
            fp.update(None, pend_H_np, pend_h_np)
            ek.update(None)
            assert ek.y is None and ek.S is None
        else:
            fp.update(z.reshape(2, 1), pend_H_np, pend_h_np)
            ek.update(torch.tensor(z))
            np.testing.assert_allclose(ek.y.numpy(), fp.y[:, 0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(ek.S.numpy(), fp.S, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(float(ek.mahalanobis), fp.mahalanobis**2, rtol=1e-9)
            np.testing.assert_allclose(float(ek.log_likelihood), fp.log_likelihood, rtol=1e-9)
        np.testing.assert_allclose(ek.x.numpy(), fp.x[:, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ek.P.numpy(), fp.P, rtol=1e-10, atol=1e-13)


def test_matches_filterpy_range_bearing_across_pi():
    """Target crossing the negative x-axis: bearings jump across +-pi."""
    rng = np.random.default_rng(3)
    dt = 0.5
    F, Q = constant_velocity(2, dt, q=0.01, dtype=f64)
    Rn = np.diag([0.1, 0.01]) ** 2
    pos, vel, zs = np.array([-10.0, 3.0]), np.array([0.0, -1.0]), []
    for _ in range(15):
        pos = pos + dt * vel
        z = np.array([np.hypot(*pos), np.arctan2(pos[1], pos[0])]) + rng.normal(0, [0.1, 0.01])
        z[1] = (z[1] + np.pi) % (2 * np.pi) - np.pi
        zs.append(z)
    assert any(z[1] > 3.0 for z in zs) and any(z[1] < -3.0 for z in zs)

    x0 = np.array([-9.5, 3.5, 0.2, -0.8])
    P0 = np.diag([1.0, 1.0, 0.5, 0.5])
    fp = filterpy_kalman.ExtendedKalmanFilter(4, 2)
    fp.x, fp.P, fp.F, fp.Q, fp.R = x0.reshape(4, 1).copy(), P0.copy(), F.numpy(), Q.numpy(), Rn
    ek = ExtendedKalmanFilter(torch.tensor(x0), torch.tensor(P0), Q=Q, R=torch.tensor(Rn), F=F)
    for z in zs:
        fp.predict()
        ek.predict()
        fp.update(z.reshape(2, 1), rb_H_np, rb_h_np, residual=rb_residual_np)
        ek.update(torch.tensor(z), rb_h_torch, residual=angle_residual_last)
        assert abs(float(ek.y[1])) < 0.2  # wrapped, not ~2 pi
        np.testing.assert_allclose(ek.y.numpy(), fp.y[:, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ek.x.numpy(), fp.x[:, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ek.P.numpy(), fp.P, rtol=1e-9, atol=1e-13)


# --------------------------------------------------------------------------- behaviour


def test_residual_hook_wraps_angle():
    x = torch.tensor([math.pi - 0.01], dtype=f64)
    st = GaussianState(x, torch.eye(1, dtype=f64))
    z = torch.tensor([-math.pi + 0.01], dtype=f64)
    R = torch.eye(1, dtype=f64)
    H = torch.eye(1, dtype=f64)
    naive = ekf_update(st, z, None, R, H=H)
    wrapped = ekf_update(st, z, None, R, H=H, residual=lambda a, b: wrap(a - b))
    torch.testing.assert_close(naive.innovation, torch.tensor([-2 * math.pi + 0.02], dtype=f64))
    torch.testing.assert_close(wrapped.innovation, torch.tensor([0.02], dtype=f64))
    # equal-variance prior and measurement: posterior halfway along the short arc
    torch.testing.assert_close(wrapped.state.x, torch.tensor([math.pi], dtype=f64))
    assert float(wrapped.mahalanobis) == pytest.approx(0.02**2 / 2, rel=1e-12)


def _pend_batch(B):
    g = torch.Generator().manual_seed(4)
    x = torch.randn(*B, 2, generator=g, dtype=f64) * 0.5
    A = torch.randn(*B, 2, 2, generator=g, dtype=f64)
    P = A @ A.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=f64)
    z = torch.randn(*B, 2, generator=g, dtype=f64)
    R = torch.diag(torch.tensor([0.1, 0.2], dtype=f64))
    Q = torch.diag(torch.tensor([1e-3, 1e-2], dtype=f64))
    return x, P, z, R, Q


def test_batched_equals_loop():
    B = (3, 2)
    x, P, z, R, Q = _pend_batch(B)
    scale = torch.linspace(0.5, 2.0, 6, dtype=f64).reshape(3, 2, 1)  # per-item closure

    def h(x, scale=scale):
        return pend_h_torch(x) * scale

    pb = ekf_predict(GaussianState(x, P), pend_f_torch, Q)
    ub = ekf_update(pb, z, h, R)
    for i in range(3):
        for j in range(2):
            p1 = ekf_predict(GaussianState(x[i, j], P[i, j]), pend_f_torch, Q)
            u1 = ekf_update(p1, z[i, j], lambda s, c=scale[i, j]: pend_h_torch(s) * c, R)
            torch.testing.assert_close(pb.x[i, j], p1.x, rtol=1e-13, atol=1e-14)
            torch.testing.assert_close(pb.P[i, j], p1.P, rtol=1e-13, atol=1e-14)
            for a, b in zip(
                [ub.state.x, ub.state.P, ub.innovation, ub.S, ub.mahalanobis, ub.log_likelihood],
                [u1.state.x, u1.state.P, u1.innovation, u1.S, u1.mahalanobis, u1.log_likelihood],
            ):
                torch.testing.assert_close(a[i, j], b, rtol=1e-12, atol=1e-13)


def test_broadcasting_shared_state_many_measurements():
    x, P, z, R, Q = _pend_batch((4,))
    res = ekf_update(GaussianState(x[0], P[0]), z, pend_h_torch, R)
    assert res.state.x.shape == (4, 2) and res.state.P.shape == (4, 2, 2)
    assert res.mahalanobis.shape == (4,)
    one = ekf_update(GaussianState(x[0], P[0]), z[2], pend_h_torch, R)
    torch.testing.assert_close(res.state.x[2], one.state.x)


def test_z_none_skips():
    x, P, z, R, Q = _pend_batch((3,))
    st = GaussianState(x, P)
    res = ekf_update(st, None, pend_h_torch, R)
    assert isinstance(res, UpdateResult)
    assert res.state.x is x and res.state.P is P
    assert res.innovation is None and res.S is None
    assert res.mahalanobis is None and res.log_likelihood is None

    kf = ExtendedKalmanFilter(x, P, Q=Q, R=R, f=pend_f_torch, h=pend_h_torch)
    kf.update(z)
    assert kf.y is not None
    kf.predict()
    x_prior = kf.x.clone()
    kf.update(None)
    assert kf.y is None and kf.S is None and kf.mahalanobis is None and kf.log_likelihood is None
    torch.testing.assert_close(kf.x, x_prior, rtol=0, atol=0)
    torch.testing.assert_close(kf.x_post, x_prior, rtol=0, atol=0)


def test_mask_equals_dropping_components():
    rng = np.random.default_rng(5)
    n, m = 4, 5
    x = torch.tensor(rng.standard_normal(n))
    P = torch.tensor(random_spd(rng, n))
    H = torch.tensor(rng.standard_normal((m, n)))
    R = torch.tensor(random_spd(rng, m, 0.3))  # correlated components
    z = torch.tensor(rng.standard_normal(m))
    keep = torch.tensor([True, False, True, True, False])
    zn = z.clone()
    zn[~keep] = float("nan")  # masked-out entries may be missing
    masked = ekf_update(GaussianState(x, P), zn, None, R, H=H, mask=keep)
    idx = keep.nonzero().squeeze(-1)
    sub = ekf_update(GaussianState(x, P), z[idx], None, R[idx][:, idx], H=H[idx])
    torch.testing.assert_close(masked.state.x, sub.state.x, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(masked.state.P, sub.state.P, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(masked.mahalanobis, sub.mahalanobis, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(masked.log_likelihood, sub.log_likelihood, rtol=1e-12, atol=1e-13)
    assert torch.all(masked.innovation[~keep] == 0)

    # all-False mask of one batch item: that item coasts; the others update
    xb, Pb = x.expand(2, n), P.expand(2, n, n)
    mb = torch.stack([keep, torch.zeros(m, dtype=torch.bool)])
    rb = ekf_update(GaussianState(xb, Pb), zn.expand(2, m), None, R, H=H, mask=mb)
    torch.testing.assert_close(rb.state.x[0], sub.state.x, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(rb.state.x[1], x, rtol=0, atol=0)
    torch.testing.assert_close(rb.state.P[1], P, rtol=1e-15, atol=1e-15)
    assert float(rb.mahalanobis[1]) == 0.0 and float(rb.log_likelihood[1]) == 0.0


def test_joseph_form_stays_symmetric_positive_definite():
    """Many steps with a very informative sensor and float32: P stays SPD, symmetric."""
    for dtype in (torch.float32, f64):
        g = torch.Generator().manual_seed(6)
        F, Q = constant_velocity(3, 0.01, q=1e-6, dtype=dtype)
        H = torch.cat([torch.eye(3, dtype=dtype), torch.zeros(3, 3, dtype=dtype)], -1)
        R = 1e-6 * torch.eye(3, dtype=dtype)
        kf = ExtendedKalmanFilter(
            torch.zeros(5, 6, dtype=dtype), 1e3 * torch.eye(6, dtype=dtype), Q=Q, R=R, F=F, H=H
        )
        for _ in range(300):
            kf.predict()
            kf.update(1e-3 * torch.randn(5, 3, generator=g, dtype=dtype))
            assert torch.equal(kf.P, kf.P.transpose(-1, -2))
        assert torch.isfinite(kf.P).all()
        assert bool((torch.linalg.eigvalsh(kf.P.double()) > 0).all())


def test_joseph_form_more_robust_than_simple_form_float32():
    """Broad prior, precise sensor, float32: the simple (I - KH) P often goes indefinite."""
    g = torch.Generator().manual_seed(0)
    T, n, m = 2000, 4, 2
    A = torch.randn(T, n, n, generator=g, dtype=f64)
    P = ((A @ A.transpose(-1, -2) + 1e-3 * torch.eye(n, dtype=f64)) * 1e3).float()
    H = torch.randn(T, m, n, generator=g, dtype=f64).float()
    R = 1e-3 * torch.eye(m)
    post = ekf_update(GaussianState(torch.zeros(T, n), P), torch.zeros(T, m), None, R, H=H).state.P
    assert torch.equal(post, post.transpose(-1, -2))
    # simple form with the same (optimal) gain, written here independently
    S = H @ P @ H.transpose(-1, -2) + R
    K = P @ H.transpose(-1, -2) @ torch.linalg.inv(S)
    simple = (torch.eye(n) - K @ H) @ P
    simple = 0.5 * (simple + simple.transpose(-1, -2))
    bad_joseph = int((torch.linalg.eigvalsh(post.double())[..., 0] <= 0).sum())
    bad_simple = int((torch.linalg.eigvalsh(simple.double())[..., 0] <= 0).sum())
    assert bad_simple > 100  # the regime is hard
    assert 5 * bad_joseph < bad_simple


def test_float32_matches_float64():
    x, P, z, R, Q = _pend_batch((5,))
    r64 = ekf_update(ekf_predict(GaussianState(x, P), pend_f_torch, Q), z, pend_h_torch, R)
    c = lambda t: t.float()  # noqa: E731
    r32 = ekf_update(ekf_predict(GaussianState(c(x), c(P)), pend_f_torch, c(Q)), c(z), pend_h_torch, c(R))
    assert r32.state.x.dtype == torch.float32 and r32.S.dtype == torch.float32
    assert r32.mahalanobis.dtype == torch.float32
    torch.testing.assert_close(r32.state.x.double(), r64.state.x, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(r32.state.P.double(), r64.state.P, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(r32.log_likelihood.double(), r64.log_likelihood, rtol=1e-4, atol=1e-4)


def test_gradcheck_predict_update():
    x, P, z, R, Q = _pend_batch((2,))
    x, P, z = x.requires_grad_(), P.clone().requires_grad_(), z.requires_grad_()

    def fn(x, P, z):
        Ps = 0.5 * (P + P.transpose(-1, -2))
        pr = ekf_predict(GaussianState(x, Ps), pend_f_torch, Q)
        r = ekf_update(pr, z, pend_h_torch, R, residual=angle_residual_last)
        return r.state.x, r.state.P, r.log_likelihood

    assert torch.autograd.gradcheck(fn, (x, P, z))


def test_class_matches_functional_and_overrides():
    x, P, z, R, Q = _pend_batch((3,))
    kf = ExtendedKalmanFilter(x, P, Q=Q, R=R, f=pend_f_torch, h=pend_h_torch)
    pr = kf.predict()
    ref_p = ekf_predict(GaussianState(x, P), pend_f_torch, Q)
    torch.testing.assert_close(pr.x, ref_p.x)
    torch.testing.assert_close(kf.x_prior, ref_p.x)
    res = kf.update(z, R=2 * R)
    ref_u = ekf_update(ref_p, z, pend_h_torch, 2 * R)
    torch.testing.assert_close(kf.x, ref_u.state.x)
    torch.testing.assert_close(kf.P_post, ref_u.state.P)
    torch.testing.assert_close(kf.S, ref_u.S)
    torch.testing.assert_close(res.mahalanobis, kf.mahalanobis)
    # no transition anywhere: identity, only Q added
    kf2 = ExtendedKalmanFilter(x, P, Q=Q)
    kf2.predict()
    torch.testing.assert_close(kf2.x, x)
    torch.testing.assert_close(kf2.P, P + Q)
    with pytest.raises(ValueError, match="R"):
        kf2.update(z, pend_h_torch)


def test_constant_velocity_matches_integrated_noise():
    n, dt, q = 2, 0.3, torch.tensor([0.5, 2.0], dtype=f64)
    F, Q = constant_velocity(n, dt, q=q)
    assert F.dtype == f64 and F.shape == (4, 4) and Q.shape == (4, 4)
    # continuous model dX = A X dt + G dW, A = [[0, I], [0, 0]], G = [0; I]
    A = np.zeros((4, 4))
    A[:2, 2:] = np.eye(2)
    np.testing.assert_allclose(F.numpy(), np.eye(4) + dt * A, atol=1e-15)
    G = np.vstack([np.zeros((2, 2)), np.eye(2)])
    Qc = G @ np.diag(q.numpy()) @ G.T
    s = np.linspace(0, dt, 2001)
    vals = np.stack([(np.eye(4) + t * A) @ Qc @ (np.eye(4) + t * A).T for t in s])
    Q_num = np.trapezoid(vals, s, axis=0) if hasattr(np, "trapezoid") else np.trapz(vals, s, axis=0)
    np.testing.assert_allclose(Q.numpy(), Q_num, rtol=1e-6, atol=1e-12)
    assert bool((torch.linalg.eigvalsh(Q) > 0).all())
    # batched dt, dtype following the tensor
    dts = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float32)
    Fb, Qb = constant_velocity(n, dts, q=0.7)
    assert Fb.shape == (3, 4, 4) and Qb.shape == (3, 4, 4) and Qb.dtype == torch.float32
    F1, Q1 = constant_velocity(n, 0.2, q=0.7, dtype=torch.float32)
    torch.testing.assert_close(Fb[1], F1)
    torch.testing.assert_close(Qb[1], Q1)
    with pytest.raises(ValueError, match="dt"):
        constant_velocity(n, 0.0)
    with pytest.raises(ValueError, match="q"):
        constant_velocity(n, 0.1, q=-1.0)
    with pytest.raises(ValueError, match="q"):
        constant_velocity(n, 0.1, q=torch.ones(3))


# --------------------------------------------------------------------------- errors


def test_errors():
    x, P, z, R, Q = _pend_batch((3,))
    st = GaussianState(x, P)
    with pytest.raises(ValueError, match="state.P"):
        ekf_predict(GaussianState(x, P[..., :1]), pend_f_torch, Q)
    with pytest.raises(ValueError, match="Q"):
        ekf_predict(st, pend_f_torch, Q[:1])
    with pytest.raises(ValueError, match="f\\(x\\)"):
        ekf_predict(st, lambda s: s[..., :1], Q)
    with pytest.raises(ValueError, match="neither"):
        ekf_predict(st, None, Q)
    with pytest.raises(ValueError, match="broadcast"):
        ekf_predict(GaussianState(x, P[:2]), pend_f_torch, Q)
    bad = x.clone()
    bad[1, 0] = float("nan")
    with pytest.raises(ValueError, match="state.x"):
        ekf_predict(GaussianState(bad, P), pend_f_torch, Q)
    with pytest.raises(TypeError, match="dtype"):
        ekf_predict(st, pend_f_torch, Q.float())
    with pytest.raises(TypeError, match="floating"):
        ekf_predict(GaussianState(torch.zeros(2, dtype=torch.long), P[0].long()), None, Q.long(), F=Q.long())
    zb = z.clone()
    zb[0, 1] = float("inf")
    with pytest.raises(ValueError, match="z"):
        ekf_update(st, zb, pend_h_torch, R)
    with pytest.raises(ValueError, match="R"):
        ekf_update(st, z, pend_h_torch, R[:1, :1])
    with pytest.raises(ValueError, match="h\\(x\\)"):
        ekf_update(st, z[..., :1], pend_h_torch, R[:1, :1])
    with pytest.raises(ValueError, match="H"):
        ekf_update(st, z, None, R, H=torch.zeros(2, 3, dtype=f64))
    with pytest.raises(ValueError, match="neither"):
        ekf_update(st, z, None, R)
    with pytest.raises(ValueError, match="positive definite"):
        ekf_update(st, z, pend_h_torch, -10.0 * R)
    with pytest.raises(TypeError, match="bool"):
        ekf_update(st, z, pend_h_torch, R, mask=torch.ones(3, 2))
    with pytest.raises(ValueError, match="mask"):
        ekf_update(st, z, pend_h_torch, R, mask=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="residual"):
        ekf_update(st, z, pend_h_torch, R, residual=lambda a, b: (a - b)[..., :1])
    with pytest.raises(ValueError, match="h\\(x\\)"):
        ekf_update(st, z, lambda s: pend_h_torch(s) / 0.0 * s[..., :1], R)
    with pytest.raises(TypeError, match="GaussianState"):
        ekf_update(x, z, pend_h_torch, R)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_follows_device():
    x, P, z, R, Q = (t.cuda() for t in _pend_batch((3,)))
    r = ekf_update(ekf_predict(GaussianState(x, P), pend_f_torch, Q), z, pend_h_torch, R)
    assert r.state.x.is_cuda and r.log_likelihood.is_cuda
    F, Qc = constant_velocity(2, torch.tensor(0.1, device="cuda"))
    assert F.is_cuda and Qc.is_cuda
