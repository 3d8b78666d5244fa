import math

import numpy as np
import pytest
import torch

from torch_artseg.segmentation.joints import JointSolution, axes_crossing, joint_residuals, solve_joint


def rot2(theta):
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def rot3(axis_angle):
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) via the matrix exponential."""
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )
    return torch.linalg.matrix_exp(K)


def chain(d, T, *, gen, dtype=torch.float64, batch=(), hinge_axis=None, relative_constant=False):
    """Synthetic two-link chain: random part-0 poses, random relative rotations about the joint."""
    p0 = torch.randn(*batch, d, generator=gen, dtype=dtype)
    p1 = torch.randn(*batch, d, generator=gen, dtype=dtype)
    c0 = 3 * torch.randn(*batch, T, d, generator=gen, dtype=dtype)
    if d == 2:
        R0 = rot2(torch.rand(*batch, T, generator=gen, dtype=dtype) * 2 * math.pi)
        rel = torch.rand(*batch, T, generator=gen, dtype=dtype) * 2 - 1
        if relative_constant:
            rel = rel[..., :1].expand_as(rel)
        Q = rot2(rel)
    else:
        R0 = rot3(torch.randn(*batch, T, 3, generator=gen, dtype=dtype))
        if hinge_axis is not None:
            ang = torch.rand(*batch, T, 1, generator=gen, dtype=dtype) * 2 - 1
            Q = rot3(ang * hinge_axis.to(dtype))
        else:
            aa = torch.randn(*batch, T, 3, generator=gen, dtype=dtype) * 0.7
            if relative_constant:
                aa = aa[..., :1, :].expand_as(aa)
            Q = rot3(aa)
    R1 = R0 @ Q
    # c0 + R0 p0 = c1 + R1 p1
    c1 = c0 + (R0 @ p0[..., None, :, None])[..., 0] - (R1 @ p1[..., None, :, None])[..., 0]
    return R0, c0, R1, c1, p0, p1


@pytest.mark.parametrize("d", [2, 3])
def test_exact_recovery_float64(d):
    gen = torch.Generator().manual_seed(d)
    R0, c0, R1, c1, p0, p1 = chain(d, 6, gen=gen)
    sol = solve_joint(R0, c0, R1, c1)
    assert isinstance(sol, JointSolution)
    torch.testing.assert_close(sol.p0, p0, atol=1e-8, rtol=0)
    torch.testing.assert_close(sol.p1, p1, atol=1e-8, rtol=0)
    world = c0 + (R0 @ p0[:, None])[..., 0]
    torch.testing.assert_close(sol.points, world, atol=1e-8, rtol=0)
    assert sol.points.shape == (6, d)
    assert float(sol.residual) < 1e-10
    assert float(sol.conditioning) > 0.05
    assert sol.p0.dtype == torch.float64


@pytest.mark.parametrize("d", [2, 3])
def test_exact_recovery_float32(d):
    gen = torch.Generator().manual_seed(10 + d)
    R0, c0, R1, c1, p0, p1 = chain(d, 8, gen=gen, dtype=torch.float32)
    sol = solve_joint(R0, c0, R1, c1)
    assert sol.p0.dtype == torch.float32 and sol.residual.dtype == torch.float32
    torch.testing.assert_close(sol.p0, p0, atol=1e-4, rtol=0)
    torch.testing.assert_close(sol.p1, p1, atol=1e-4, rtol=0)


def test_two_frames_is_the_seed_system():
    # Seed eq. (8) with exactly two frames in 2D: a square 4x4 system, solved exactly.
    gen = torch.Generator().manual_seed(3)
    R0, c0, R1, c1, p0, p1 = chain(2, 2, gen=gen)
    A = torch.cat([torch.cat([R0[0], -R1[0]], -1), torch.cat([R0[1], -R1[1]], -1)], -2)
    b = torch.cat([c1[0] - c0[0], c1[1] - c0[1]])
    x = torch.linalg.solve(A, b)
    sol = solve_joint(R0, c0, R1, c1)
    torch.testing.assert_close(torch.cat([sol.p0, sol.p1]), x, atol=1e-10, rtol=0)
    # conditioning: tan(theta / 4) for two frames whose relative angle differs by theta
    Q = R0.transpose(-1, -2) @ R1
    ang = torch.atan2(Q[..., 1, 0], Q[..., 0, 0])
    theta = (ang[1] - ang[0]).abs()
    torch.testing.assert_close(sol.conditioning, torch.tan(theta / 4), atol=1e-10, rtol=0)


@pytest.mark.parametrize("d", [2, 3])
def test_matches_numpy_lstsq_with_noise(d):
    gen = torch.Generator().manual_seed(20 + d)
    R0, c0, R1, c1, _, _ = chain(d, 12, gen=gen)
    c1 = c1 + 0.05 * torch.randn(c1.shape, generator=gen, dtype=c1.dtype)
    w = torch.rand(12, generator=gen, dtype=torch.float64) + 0.1
    sol = solve_joint(R0, c0, R1, c1, weights=w)
    A = np.concatenate([R0.numpy(), -R1.numpy()], axis=-1).reshape(-1, 2 * d)
    b = (c1 - c0).numpy().reshape(-1)
    sw = np.repeat(np.sqrt(w.numpy()), d)
    x, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
    np.testing.assert_allclose(torch.cat([sol.p0, sol.p1]).numpy(), x, atol=1e-10)
    r = (A @ x - b).reshape(12, d)
    rms = np.sqrt((w.numpy() * (r**2).sum(-1)).sum() / w.numpy().sum())
    np.testing.assert_allclose(float(sol.residual), rms, rtol=1e-10)
    # residuals helper agrees with the stacked system's residual
    res = joint_residuals(R0, c0, R1, c1, sol.p0, sol.p1)
    np.testing.assert_allclose(res.numpy(), r, atol=1e-10)


@pytest.mark.parametrize("d", [2, 3])
def test_noise_error_shrinks_with_more_frames(d):
    gen = torch.Generator().manual_seed(40 + d)

    def mean_error(T, trials=30):
        R0, c0, R1, c1, p0, p1 = chain(d, T, gen=gen, batch=(trials,))
        c0 = c0 + 0.05 * torch.randn(c0.shape, generator=gen, dtype=c0.dtype)
        c1 = c1 + 0.05 * torch.randn(c1.shape, generator=gen, dtype=c1.dtype)
        sol = solve_joint(R0, c0, R1, c1)
        return float(((sol.p0 - p0).norm(dim=-1) + (sol.p1 - p1).norm(dim=-1)).mean())

    e_few, e_many = mean_error(4), mean_error(400)
    assert e_many < 0.25 * e_few
    assert e_many < 0.02


@pytest.mark.parametrize("d", [2, 3])
def test_batched_equals_loop(d):
    gen = torch.Generator().manual_seed(50 + d)
    R0, c0, R1, c1, _, _ = chain(d, 7, gen=gen, batch=(2, 3))
    c1 = c1 + 0.1 * torch.randn(c1.shape, generator=gen, dtype=c1.dtype)
    w = torch.rand(2, 3, 7, generator=gen, dtype=torch.float64)
    sol = solve_joint(R0, c0, R1, c1, weights=w, ridge=1e-3)
    assert sol.p0.shape == (2, 3, d) and sol.points.shape == (2, 3, 7, d)
    assert sol.residual.shape == (2, 3) and sol.conditioning.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            one = solve_joint(R0[i, j], c0[i, j], R1[i, j], c1[i, j], weights=w[i, j], ridge=1e-3)
            for a, b in zip(sol, one):
                torch.testing.assert_close(a[i, j], b, atol=1e-12, rtol=1e-12)


def test_broadcast_batch_dims():
    gen = torch.Generator().manual_seed(60)
    R0, c0, R1, c1, _, _ = chain(2, 5, gen=gen)
    c1b = c1 + 0.1 * torch.randn(4, 5, 2, generator=gen, dtype=c1.dtype)
    sol = solve_joint(R0, c0, R1, c1b)
    assert sol.p0.shape == (4, 2)
    one = solve_joint(R0, c0, R1, c1b[2])
    torch.testing.assert_close(sol.p1[2], one.p1)


def test_weights():
    gen = torch.Generator().manual_seed(70)
    R0, c0, R1, c1, p0, p1 = chain(2, 10, gen=gen)
    bad = c1.clone()
    bad[3] += 5.0
    bad[7] -= 3.0
    w = torch.ones(10, dtype=torch.float64)
    w[3] = 0
    w[7] = 0
    # zero weights remove the corrupted frames entirely
    sol = solve_joint(R0, c0, R1, bad, weights=w)
    torch.testing.assert_close(sol.p0, p0, atol=1e-8, rtol=0)
    assert float(sol.residual) < 1e-10
    assert float(solve_joint(R0, c0, R1, bad).residual) > 0.1
    # the scale of the weights does not matter
    noisy = c1 + 0.1 * torch.randn(c1.shape, generator=gen, dtype=c1.dtype)
    wr = torch.rand(10, generator=gen, dtype=torch.float64)
    a = solve_joint(R0, c0, R1, noisy, weights=wr)
    b = solve_joint(R0, c0, R1, noisy, weights=17.0 * wr)
    torch.testing.assert_close(a.p0, b.p0)
    # integer weight == duplicated frame
    wi = torch.ones(10, dtype=torch.float64)
    wi[2] = 3.0
    dup = [0, 1, 2, 2, 2, 3, 4, 5, 6, 7, 8, 9]
    a = solve_joint(R0, c0, R1, noisy, weights=wi)
    b = solve_joint(R0[dup], c0[dup], R1[dup], noisy[dup])
    torch.testing.assert_close(a.p0, b.p0)
    torch.testing.assert_close(a.p1, b.p1)
    torch.testing.assert_close(a.residual, b.residual)


@pytest.mark.parametrize("d", [2, 3])
def test_degenerate_no_relative_rotation(d):
    gen = torch.Generator().manual_seed(80 + d)
    R0, c0, R1, c1, p0, p1 = chain(d, 9, gen=gen, relative_constant=True)
    sol = solve_joint(R0, c0, R1, c1)
    assert float(sol.conditioning) < 1e-6
    # still a consistent articulation: the observable combination is satisfied
    assert float(sol.residual) < 1e-8
    Q = R0[0].T @ R1[0]
    torch.testing.assert_close(sol.p0 - Q @ sol.p1, p0 - Q @ p1, atol=1e-8, rtol=0)
    # the minimum-norm solution: orthogonal to the null space {(Q v, v)}
    null = torch.cat([Q, torch.eye(d, dtype=Q.dtype)], 0)  # (2d, d) basis
    x = torch.cat([sol.p0, sol.p1])
    assert float((null.T @ x).abs().max()) < 1e-8
    # a ridge toward the true joint picks it out of the null space
    sol_r = solve_joint(R0, c0, R1, c1, ridge=1e-6, prior=(p0, p1))
    torch.testing.assert_close(sol_r.p0, p0, atol=1e-6, rtol=0)


def test_degenerate_3d_hinge_axis_undetermined():
    gen = torch.Generator().manual_seed(90)
    axis = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    R0, c0, R1, c1, p0, p1 = chain(3, 12, gen=gen, hinge_axis=axis)
    sol = solve_joint(R0, c0, R1, c1)
    assert float(sol.conditioning) < 1e-6
    assert float(sol.residual) < 1e-8
    # p1 is right up to a shift along the hinge axis (in part 1's frame)
    err = sol.p1 - p1
    perp = err - (err @ axis) * axis
    assert float(perp.norm()) < 1e-8
    # a ball joint (non-coplanar relative rotation axes) in the same setting is well posed
    R0, c0, R1, c1, _, _ = chain(3, 12, gen=gen)
    assert float(solve_joint(R0, c0, R1, c1).conditioning) > 0.05


def test_ridge_pulls_to_prior():
    gen = torch.Generator().manual_seed(95)
    R0, c0, R1, c1, p0, p1 = chain(2, 6, gen=gen)
    q0 = torch.tensor([10.0, -4.0], dtype=torch.float64)
    q1 = torch.tensor([1.0, 2.0], dtype=torch.float64)
    big = solve_joint(R0, c0, R1, c1, ridge=1e8, prior=(q0, q1))
    torch.testing.assert_close(big.p0, q0, atol=1e-5, rtol=0)
    torch.testing.assert_close(big.p1, q1, atol=1e-5, rtol=0)
    small = solve_joint(R0, c0, R1, c1, ridge=1e-3, prior=(q0, q1))
    dist_small = float((small.p0 - p0).norm())
    assert 0 < dist_small < 0.1
    mid = solve_joint(R0, c0, R1, c1, ridge=1.0, prior=(q0, q1))
    assert dist_small < float((mid.p0 - p0).norm()) < float((q0 - p0).norm())


@pytest.mark.parametrize("d", [2, 3])
def test_gradcheck(d):
    gen = torch.Generator().manual_seed(100 + d)
    T = 4
    n_ang = 1 if d == 2 else 3
    a0 = torch.randn(T, n_ang, generator=gen, dtype=torch.float64, requires_grad=True)
    a1 = torch.randn(T, n_ang, generator=gen, dtype=torch.float64, requires_grad=True)
    c0 = torch.randn(T, d, generator=gen, dtype=torch.float64, requires_grad=True)
    c1 = torch.randn(T, d, generator=gen, dtype=torch.float64, requires_grad=True)
    w = (torch.rand(T, generator=gen, dtype=torch.float64) + 0.5).requires_grad_()
    make = (lambda a: rot2(a[..., 0])) if d == 2 else rot3

    def f(a0, c0, a1, c1, w):
        s = solve_joint(make(a0), c0, make(a1), c1, weights=w, ridge=1e-2)
        return s.p0, s.p1, s.points, s.residual

    assert torch.autograd.gradcheck(f, (a0, c0, a1, c1, w))


def test_residual_gradient_finite_at_exact_fit():
    gen = torch.Generator().manual_seed(110)
    R0, c0, R1, c1, _, _ = chain(2, 5, gen=gen)
    c1 = c1.clone().requires_grad_()
    sol = solve_joint(R0, c0, R1, c1)
    sol.residual.backward()
    assert torch.isfinite(c1.grad).all()


def test_input_errors():
    gen = torch.Generator().manual_seed(120)
    R0, c0, R1, c1, p0, p1 = chain(2, 5, gen=gen)
    with pytest.raises(ValueError, match="T = 2"):
        solve_joint(R0[:1], c0[:1], R1[:1], c1[:1])
    with pytest.raises(ValueError, match="R0"):
        solve_joint(torch.eye(4, dtype=torch.float64).expand(5, 4, 4), c0, R1, c1)
    with pytest.raises(ValueError, match="c1"):
        solve_joint(R0, c0, R1, c1[:4])
    with pytest.raises(ValueError, match="c0"):
        solve_joint(R0, torch.zeros(5, 3, dtype=torch.float64), R1, c1)
    R3 = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    with pytest.raises(ValueError, match="R1"):
        solve_joint(R0, c0, R3, c1)
    with pytest.raises(ValueError, match="rotation"):
        solve_joint(R0 * 1.1, c0, R1, c1)
    refl = R1.clone()
    refl[:, :, 0] *= -1
    with pytest.raises(ValueError, match="det"):
        solve_joint(R0, c0, refl, c1)
    bad = c1.clone()
    bad[2, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        solve_joint(R0, c0, R1, bad)
    with pytest.raises(TypeError):
        solve_joint(R0, c0, R1, c1.to(torch.float32))
    with pytest.raises(TypeError):
        solve_joint(R0, c0.to(torch.int64), R1, c1)
    with pytest.raises(TypeError):
        solve_joint(R0, c0.tolist(), R1, c1)
    with pytest.raises(ValueError, match="weights"):
        solve_joint(R0, c0, R1, c1, weights=torch.ones(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        solve_joint(R0, c0, R1, c1, weights=-torch.ones(5, dtype=torch.float64))
    with pytest.raises(ValueError, match="sum"):
        solve_joint(R0, c0, R1, c1, weights=torch.zeros(5, dtype=torch.float64))
    with pytest.raises(ValueError, match="ridge"):
        solve_joint(R0, c0, R1, c1, ridge=-1.0)
    with pytest.raises(ValueError, match="broadcast"):
        solve_joint(R0.expand(2, 5, 2, 2), c0, R1.expand(3, 5, 2, 2), c1)
    with pytest.raises(ValueError, match="p1"):
        joint_residuals(R0, c0, R1, c1, p0, torch.zeros(3, dtype=torch.float64))


# ----------------------------------------------------------------------------- MAP / robust

from torch_artseg.segmentation.joints import link_point_noise, solve_joint_map, solve_joint_robust  # noqa: E402


def test_map_with_isotropic_noise_equals_least_squares():
    gen = torch.Generator().manual_seed(11)
    for d in (2, 3):
        R0, c0, R1, c1, p0, p1 = chain(d, 9, gen=gen)
        c1 = c1 + 0.01 * torch.randn(c1.shape, generator=gen, dtype=c1.dtype)
        ls = solve_joint(R0, c0, R1, c1)
        mp = solve_joint_map(R0, c0, R1, c1, noise=0.3 * torch.eye(d, dtype=torch.float64))
        torch.testing.assert_close(mp.p0, ls.p0)
        torch.testing.assert_close(mp.p1, ls.p1)
        torch.testing.assert_close(mp.residual, ls.residual)
        assert mp.covariance.shape == (2 * d, 2 * d) and mp.mahalanobis.shape == (9,)


def test_map_batched_equals_loop_and_gradcheck():
    gen = torch.Generator().manual_seed(12)
    R0, c0, R1, c1, _, _ = chain(2, 7, gen=gen, batch=(3,))
    N = link_point_noise(R0, 0.1, 0.5) + link_point_noise(R1, 0.1, 0.1)
    L = torch.zeros(4, 4, dtype=torch.float64)
    L[0, 0] = L[2, 2] = 4.0
    batched = solve_joint_map(R0, c0, R1, c1, noise=N, prior_precision=L)
    for i in range(3):
        one = solve_joint_map(R0[i], c0[i], R1[i], c1[i], noise=N[i], prior_precision=L)
        torch.testing.assert_close(batched.p0[i], one.p0)
        torch.testing.assert_close(batched.covariance[i], one.covariance)
    c1g = c1[0].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda c: torch.cat(solve_joint_map(R0[0], c0[0], R1[0], c, noise=N[0], prior_precision=L)[:2]), (c1g,))


def test_link_point_noise_is_anisotropic_along_the_axis():
    R = rot2(torch.tensor([0.3], dtype=torch.float64))
    C = link_point_noise(R, 0.1, 2.0)[0]
    u, n = R[0, :, 1], R[0, :, 0]
    torch.testing.assert_close(u @ C @ u, torch.tensor(4.0, dtype=torch.float64))
    torch.testing.assert_close(n @ C @ n, torch.tensor(0.01, dtype=torch.float64))
    with pytest.raises(ValueError, match="positive"):
        link_point_noise(R, 0.0, 1.0)


def test_map_tolerates_a_part_sliding_along_its_axis():
    # part 1 (a middle link) is mislocated along its own axis by a different amount in each
    # frame; its noise model says so, and the MAP estimate is much closer than plain LS
    gen = torch.Generator().manual_seed(13)
    T = 15
    R0, c0, R1, c1, p0, p1 = chain(2, T, gen=gen)
    slide = 2.0 * torch.randn(T, generator=gen, dtype=torch.float64)
    c1s = c1 + slide[:, None] * R1[:, :, 1]
    plain = solve_joint(R0, c0, R1, c1s)
    N = link_point_noise(R0, 0.05, 0.05) + link_point_noise(R1, 0.05, 5.0)
    mp = solve_joint_map(R0, c0, R1, c1s, noise=N)
    err_plain = float((plain.p0 - p0).norm())
    err_map = float((mp.p0 - p0).norm())
    assert err_map < 0.2 * err_plain and err_map < 0.1


def test_map_prior_pins_an_undetermined_joint_and_errors():
    gen = torch.Generator().manual_seed(14)
    R0, c0, R1, c1, _, _ = chain(2, 6, gen=gen, relative_constant=True)
    eye = torch.eye(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="does not determine"):
        solve_joint_map(R0, c0, R1, c1, noise=eye)
    q = torch.tensor([1.0, 2.0, 0.0, 0.0], dtype=torch.float64)
    sol = solve_joint_map(R0, c0, R1, c1, noise=eye, prior_mean=q, prior_precision=1e-3 * torch.eye(4, dtype=torch.float64))
    assert torch.isfinite(sol.p0).all() and float(sol.residual) < 1e-2  # nearly any attached point fits
    with pytest.raises(ValueError, match="positive definite"):
        solve_joint_map(R0, c0, R1, c1, noise=-eye)
    with pytest.raises(ValueError, match="prior_mean"):
        solve_joint_map(R0, c0, R1, c1, noise=eye, prior_mean=q)
    with pytest.raises(ValueError):
        solve_joint_map(R0, c0, R1, c1, noise=torch.eye(3, dtype=torch.float64))


def test_robust_batched_equals_loop():
    gen = torch.Generator().manual_seed(15)
    R0, c0, R1, c1, _, _ = chain(2, 10, gen=gen, batch=(2,))
    c1 = c1.clone()
    c1[0, 3] += 5.0
    c1[1, 7] -= 4.0
    eye = 0.01 * torch.eye(2, dtype=torch.float64)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 0] = False
    b = solve_joint_robust(R0, c0, R1, c1, noise=eye, mask=mask)
    for i in range(2):
        one = solve_joint_robust(R0[i], c0[i], R1[i], c1[i], noise=eye, mask=mask[i])
        torch.testing.assert_close(b.estimate.p0[i], one.estimate.p0)
        torch.testing.assert_close(b.weights[i], one.weights)
    assert float(b.weights[0, 3]) < 0.05 and float(b.weights[1, 7]) < 0.05 and float(b.weights[1, 0]) == 0.0
    with pytest.raises(TypeError, match="bool"):
        solve_joint_robust(R0, c0, R1, c1, noise=eye, mask=mask.double())


# ----------------------------------------------------------------------------- axes_crossing


def _axes_through(J, R0, R1, y0, y1):
    """Frames whose axes pass through ``J``: origins ``J - y R[:, 1]``."""
    return J - y0[..., None] * R0[..., :, 1], J - y1[..., None] * R1[..., :, 1]


@pytest.mark.parametrize("d", [2, 3])
def test_axes_crossing_finds_the_common_point(d):
    gen = torch.Generator().manual_seed(20)
    R0, _, R1, _, _, _ = chain(d, 6, gen=gen)
    J = torch.randn(6, d, generator=gen, dtype=torch.float64)
    y0 = torch.randn(6, generator=gen, dtype=torch.float64) * 3
    y1 = torch.randn(6, generator=gen, dtype=torch.float64) * 3
    c0, c1 = _axes_through(J, R0, R1, y0, y1)
    cr = axes_crossing(R0, c0, R1, c1, lateral=0.1)
    torch.testing.assert_close(cr.y0, y0)
    torch.testing.assert_close(cr.y1, y1)
    torch.testing.assert_close(cr.point, J)
    cosang = (R0[..., :, 1] * R1[..., :, 1]).sum(-1)
    torch.testing.assert_close(cr.sin_angle, (1 - cosang ** 2).sqrt())


def test_axes_crossing_ignores_a_slide_along_an_axis():
    # a part's frame that slides along its own axis moves its coordinate of the crossing
    # by exactly the slide, and the crossing not at all
    gen = torch.Generator().manual_seed(21)
    R0, _, R1, _, _, _ = chain(2, 5, gen=gen)
    J = torch.randn(5, 2, generator=gen, dtype=torch.float64)
    c0, c1 = _axes_through(J, R0, R1, torch.full((5,), 4.0, dtype=torch.float64),
                           torch.full((5,), -3.0, dtype=torch.float64))
    slide = torch.linspace(-2.0, 2.0, 5, dtype=torch.float64)
    cr = axes_crossing(R0, c0 + slide[:, None] * R0[:, :, 1], R1, c1, lateral=0.1)
    torch.testing.assert_close(cr.y0, 4.0 - slide)
    torch.testing.assert_close(cr.point, J)


def test_axes_crossing_3d_skew_lines_closest_approach():
    R0 = torch.eye(3, dtype=torch.float64)
    R1 = rot3(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))  # its y axis along -x
    c0 = torch.zeros(3, dtype=torch.float64)
    c1 = torch.tensor([0.0, 2.0, 1.0], dtype=torch.float64)  # 1 above the first axis
    cr = axes_crossing(R0, c0, R1, c1, lateral=0.1)
    assert float(cr.y0) == pytest.approx(2.0)
    assert float(cr.y1) == pytest.approx(0.0, abs=1e-12)
    torch.testing.assert_close(cr.point, torch.tensor([0.0, 2.0, 0.5], dtype=torch.float64))
    assert float(cr.sin_angle) == pytest.approx(1.0)


def test_axes_crossing_covariance_matches_monte_carlo():
    gen = torch.Generator().manual_seed(22)
    R0 = rot2(torch.tensor(0.3, dtype=torch.float64))
    R1 = rot2(torch.tensor(1.4, dtype=torch.float64))
    J = torch.tensor([3.0, -2.0], dtype=torch.float64)
    c0, c1 = _axes_through(J, R0, R1, torch.tensor(5.0, dtype=torch.float64), torch.tensor(-4.0, dtype=torch.float64))
    lat = 0.1
    n = 20000
    n0 = torch.randn(n, 1, generator=gen, dtype=torch.float64) * lat
    n1 = torch.randn(n, 1, generator=gen, dtype=torch.float64) * lat
    cr = axes_crossing(R0.expand(n, 2, 2), c0 + n0 * R0[:, 0], R1.expand(n, 2, 2), c1 + n1 * R1[:, 0], lateral=lat)
    emp = torch.cov(torch.stack([cr.y0, cr.y1]))
    ref = axes_crossing(R0, c0, R1, c1, lateral=lat).covariance
    torch.testing.assert_close(emp, ref, rtol=0.05, atol=1e-4)
    # perpendicular axes: each coordinate is fixed by the other axis alone, lat^2 I
    perp = axes_crossing(R0, c0, rot2(torch.tensor(0.3 + math.pi / 2, dtype=torch.float64)), c1, lateral=lat)
    torch.testing.assert_close(perp.covariance, lat ** 2 * torch.eye(2, dtype=torch.float64))
    # nearly parallel axes: the coordinates are barely determined
    par = axes_crossing(R0, c0, rot2(torch.tensor(0.31, dtype=torch.float64)), c1, lateral=lat)
    assert float(par.covariance[0, 0]) > 100 * lat ** 2


@pytest.mark.parametrize("d", [2, 3])
def test_axes_crossing_batched_equals_loop_and_gradcheck(d):
    gen = torch.Generator().manual_seed(23)
    R0, c0, R1, c1, _, _ = chain(d, 4, gen=gen)
    cr = axes_crossing(R0, c0, R1, c1, lateral=0.2)
    for t in range(4):
        one = axes_crossing(R0[t], c0[t], R1[t], c1[t], lateral=0.2)
        for a, b in zip(one, cr):
            torch.testing.assert_close(a, b[t])
    c0g, c1g = c0[:2].clone().requires_grad_(), c1[:2].clone().requires_grad_()
    torch.autograd.gradcheck(lambda a, b: axes_crossing(R0[:2], a, R1[:2], b, lateral=0.2)[:2], (c0g, c1g))


def test_axes_crossing_input_errors():
    R = torch.eye(2, dtype=torch.float64)
    c = torch.zeros(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="c0"):
        axes_crossing(R, torch.zeros(3, dtype=torch.float64), R, c, lateral=0.1)
    with pytest.raises(ValueError, match="R0, R1"):
        axes_crossing(R, c, torch.eye(3, dtype=torch.float64), c, lateral=0.1)
    with pytest.raises(ValueError, match="lateral"):
        axes_crossing(R, c, R, c, lateral=0.0)
    with pytest.raises(TypeError):
        axes_crossing(R.float(), c, R, c, lateral=0.1)


def test_crossing_update_3d_moves_only_the_coordinates_along_the_axes():
    from torch_artseg.segmentation.joints import crossing_update
    from torch_artseg.tracking import GaussianState

    R0 = rot3(torch.tensor([0.2, -0.4, 0.1], dtype=torch.float64))
    R1 = R0 @ rot3(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    J = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    c0, c1 = J - 2.0 * R0[:, 1], J + 1.5 * R1[:, 1]  # on the axes: p0 = (0, 2, 0), p1 = (0, -1.5, 0)
    x = torch.tensor([0.05, 2.4, -0.02, 0.03, -1.2, 0.01], dtype=torch.float64)
    st = crossing_update(GaussianState(x, torch.eye(6, dtype=torch.float64)), R0, c0, R1, c1, lateral=0.05,
                         slide=0.1)
    across = [0, 2, 3, 5]
    torch.testing.assert_close(st.x[across], x[across])
    assert abs(float(st.x[1]) - 2.0) < 0.05 and abs(float(st.x[4]) + 1.5) < 0.05
    assert float(st.P[1, 1]) < 0.01  # the crossing (about 0.06 here) now holds them
    # a larger slide noise forgets the state faster: the same with a tight state
    tight = GaussianState(x, 1e-4 * torch.eye(6, dtype=torch.float64))
    a = crossing_update(tight, R0, c0, R1, c1, lateral=0.05, slide=0.0)
    b = crossing_update(tight, R0, c0, R1, c1, lateral=0.05, slide=0.2)
    assert abs(float(a.x[1]) - 2.4) < 0.02 and abs(float(b.x[1]) - 2.0) < 0.1
    # parallel axes: unchanged; bad arguments
    assert crossing_update(tight, R0, c0, R0, c1, lateral=0.05, slide=0.1) is tight
    with pytest.raises(ValueError, match="slide"):
        crossing_update(tight, R0, c0, R1, c1, lateral=0.05, slide=-1.0)
    with pytest.raises(ValueError, match="state.x"):
        crossing_update(GaussianState(x[:4], torch.eye(4, dtype=torch.float64)), R0, c0, R1, c1, lateral=0.05,
                        slide=0.1)
