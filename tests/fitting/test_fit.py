"""Tests of fit_part on synthetic contours generated with PartModel itself.

Data: bent superellipse contours x = c + R T(e(u)), sampled at points equally
spaced in arc length (like an image contour), plus isotropic Gaussian noise of
standard deviation 1 % of the part's length ``L = 2 a0 a2`` per coordinate,
from a seeded ``torch.Generator``.
"""

from __future__ import annotations

import csv
import math

import pytest
import torch

import torch_artseg
from torch_artseg.fitting.correspondence import closest_points
from torch_artseg.fitting.fit import FitHistory, FitResult, fit_part
from torch_artseg.models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape, contour_u, part_primitive

F64 = torch.float64

# torch's first forward-mode AD call loads jvp decompositions through torch.jit.script
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Run the fits single-threaded: on a small, loaded machine intra-op threads of these
    small tensors mostly wait on each other (tens of times slower); results are the same."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _true_params(B: int, *, seed: int, dtype=F64) -> PartParams:
    """Random bent parts: L = 80..120 px, width 25-40 % of length, bend 0.4-1.0 rad over 80 % of L."""
    g = torch.Generator().manual_seed(seed)

    def U(lo, hi):
        return (lo + (hi - lo) * torch.rand(B, generator=g, dtype=F64)).to(dtype)

    a2 = U(40.0, 60.0)
    sign = torch.where(torch.rand(B, generator=g) < 0.5, -1.0, 1.0).to(dtype)
    b1, b2 = -0.4 * a2, 0.4 * a2
    angle = U(0.4, 1.0) * sign
    return PartParams(
        Pose(torch.stack([U(80.0, 120.0), U(80.0, 120.0)], -1), U(-math.pi, math.pi)),
        Shape(torch.ones_like(a2), a2 * U(0.25, 0.4), a2, None, U(0.45, 0.9)),
        GlobalDeformation(torch.zeros_like(a2), angle / (b2 - b1), b1, b2), None)


def _arclength_u(model: PartModel, N: int, dense: int = 4096) -> torch.Tensor:
    """(B, N) contour parameters of N points equally spaced in arc length."""
    dtype = model.translation.dtype
    ud = contour_u(dense, dtype=dtype)
    with torch.no_grad():
        pts = model(ud)
    seg = (torch.roll(pts, -1, 1) - pts).norm(dim=-1)
    B = pts.shape[0]
    s = torch.cat([torch.zeros(B, 1, dtype=dtype), seg.cumsum(-1)], -1)
    ue = torch.cat([ud, ud[:1] + 2 * math.pi]).expand(B, -1).contiguous()
    target = s[:, -1:] * torch.arange(N, dtype=dtype) / N
    k = torch.searchsorted(s, target).clamp(1, dense)
    s0, s1 = s.gather(1, k - 1), s.gather(1, k)
    u0, u1 = ue.gather(1, k - 1), ue.gather(1, k)
    u = u0 + (target - s0) / (s1 - s0) * (u1 - u0)
    return torch.remainder(u + math.pi, 2 * math.pi) - math.pi


def _contours(p: PartParams, N: int, *, sigma_rel: float, seed: int) -> torch.Tensor:
    model = PartModel.from_params(p)
    u = _arclength_u(model, N)
    with torch.no_grad():
        x = model(u)
    g = torch.Generator().manual_seed(seed)
    L = (2 * p.shape.a0 * p.shape.a2).reshape(-1, 1, 1)
    return x + sigma_rel * L * torch.randn(x.shape, generator=g, dtype=F64).to(x.dtype)


def _rms_to(params: PartParams, data: torch.Tensor, n: int = 2000) -> torch.Tensor:
    with torch.no_grad():
        pts = PartModel.from_params(params)(contour_u(n, dtype=data.dtype))
        return closest_points(data, pts).sq_dist.mean(-1).sqrt()


def _hausdorff(pa: PartParams, pb: PartParams, n: int = 1000) -> torch.Tensor:
    u = contour_u(n, dtype=pa.pose.translation.dtype)
    with torch.no_grad():
        a, b = PartModel.from_params(pa)(u), PartModel.from_params(pb)(u)
        return torch.maximum(closest_points(a, b).sq_dist.max(-1).values,
                             closest_points(b, a).sq_dist.max(-1).values).sqrt()


def _param_errors(fit: PartParams, true: PartParams) -> dict[str, torch.Tensor]:
    """Errors modulo the model's symmetry: rotating by pi and negating b0 (and the zone) is the same shape."""
    L = 2 * true.shape.a0 * true.shape.a2
    flip = torch.cos(fit.pose.rotation - true.pose.rotation) < 0
    sgn = torch.where(flip, -1.0, 1.0).to(L.dtype)
    rot = torch.remainder(fit.pose.rotation - true.pose.rotation + math.pi / 2, math.pi) - math.pi / 2
    fd, td = fit.deformation, true.deformation
    return dict(
        translation=(fit.pose.translation - true.pose.translation).norm(dim=-1) / L,
        rotation=rot.abs(),
        a1=(fit.shape.a0 * fit.shape.a1 / (true.shape.a0 * true.shape.a1) - 1).abs(),
        a2=(fit.shape.a0 * fit.shape.a2 / (true.shape.a0 * true.shape.a2) - 1).abs(),
        bend_angle=(sgn * fd.b0 * (fd.b2 - fd.b1) - td.b0 * (td.b2 - td.b1)).abs(),
        b0=(sgn * fd.b0 / td.b0 - 1).abs(),
    )


# Tolerances of the recovery test (σ = 1 % of L per coordinate, N = 300 points):
# contour within 1.5 % of L everywhere (Hausdorff), centre within 1 % of L,
# orientation within 0.04 rad, semi-axes within 3 %, total bending angle within
# 0.08 rad, curvature b0 within 25 % (the free bending zone [b1, b2] trades
# curvature against zone length: the angle b0 (b2 - b1) is the well-determined
# quantity), and an rms error no larger than that of the true parameters.
TOL = dict(hausdorff=0.015, translation=0.01, rotation=0.04, a1=0.03, a2=0.03, bend_angle=0.08, b0=0.25)


def _check_recovery(res: FitResult, p: PartParams, data: torch.Tensor, scale: float = 1.0) -> None:
    L = 2 * p.shape.a0 * p.shape.a2
    assert bool(res.converged.all())
    assert torch.all(res.rms <= _rms_to(p, data) * (1 + 1e-3 * scale))
    assert torch.all(_hausdorff(res.params, p) / L < TOL["hausdorff"] * scale)
    for name, err in _param_errors(res.params, p).items():
        assert torch.all(err < TOL[name] * scale), (name, err.tolist())


def test_public_export():
    assert torch_artseg.fit_part is fit_part


def test_recovers_pose_size_and_bending_float64():
    p = _true_params(4, seed=0)
    data = _contours(p, 300, sigma_rel=0.01, seed=1)
    res = fit_part(data)
    assert isinstance(res, FitResult)
    assert res.rms.shape == (4,) and res.params.pose.translation.dtype == F64
    _check_recovery(res, p, data)
    # the rms of the fit is the noise level (normal component of the noise ~ σ)
    sigma = 0.01 * 2 * p.shape.a2
    assert torch.all((res.rms / sigma - 1).abs() < 0.15)


def test_recovers_pose_size_and_bending_float32():
    p = _true_params(2, seed=2, dtype=torch.float32)
    data = _contours(p, 300, sigma_rel=0.01, seed=3)
    res = fit_part(data)
    assert res.params.pose.translation.dtype == torch.float32 and res.rms.dtype == torch.float32
    _check_recovery(res, p, data, scale=1.5)


def test_batched_call_equals_separate_calls():
    p = _true_params(3, seed=4)
    data = _contours(p, 200, sigma_rel=0.01, seed=5)
    batch = fit_part(data)
    for i in range(3):
        one = fit_part(data[i:i + 1])
        for a, b in zip(_flat(batch.params), _flat(one.params)):
            torch.testing.assert_close(a[i:i + 1], b, rtol=1e-7, atol=1e-7)
        torch.testing.assert_close(batch.rms[i:i + 1], one.rms, rtol=1e-7, atol=1e-9)
        assert int(batch.iterations[i]) == int(one.iterations[0])


def _flat(p: PartParams) -> list[torch.Tensor]:
    return [t for grp in (p.pose, p.shape, p.deformation) for t in grp if t is not None]


@pytest.mark.parametrize("fill", [0.0, float("nan")])
def test_mask_and_padding_equal_unpadded_fits(fill):
    p = _true_params(2, seed=6)
    full = _contours(p, 240, sigma_rel=0.01, seed=7)
    short = full[1:, ::2].contiguous()  # the second item has 120 points
    padded = torch.full_like(full, fill)
    padded[0] = full[0]
    padded[1, :120] = short[0]
    mask = torch.zeros(2, 240, dtype=torch.bool)
    mask[0] = True
    mask[1, :120] = True
    res = fit_part(padded, mask=mask)
    ref0, ref1 = fit_part(full[:1]), fit_part(short)
    for i, ref in ((0, ref0), (1, ref1)):
        for a, b in zip(_flat(res.params), _flat(ref.params)):
            torch.testing.assert_close(a[i:i + 1], b, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(res.rms[i:i + 1], ref.rms, rtol=1e-6, atol=1e-8)


def _bumped(B: int, N: int, *, seed: int, height: float, width: float) -> tuple[torch.Tensor, PartParams]:
    """Contours with a Gaussian bump (height, width relative to L) pushed out along the normal
    in the middle of one long side; noise σ = 1 % of L."""
    p = _true_params(B, seed=seed)
    model = PartModel.from_params(p)
    u = _arclength_u(model, N)
    with torch.no_grad():
        x = model(u)
        h = 1e-5
        tan = model(u + h) - model(u - h)
    normal = torch.stack([tan[..., 1], -tan[..., 0]], -1)
    normal = normal / normal.norm(dim=-1, keepdim=True)
    y = part_primitive(p, u)[..., 1]
    L = (2 * p.shape.a2).reshape(-1, 1)
    side = u.abs() < math.pi / 2
    bump = height * L * torch.exp(-0.5 * (y / (width * L)) ** 2) * side
    g = torch.Generator().manual_seed(seed + 100)
    noise = 0.01 * L.unsqueeze(-1) * torch.randn(x.shape, generator=g, dtype=F64)
    return x + bump.unsqueeze(-1) * normal + noise, p


def test_local_deformations_absorb_a_bump_and_stay_smooth():
    data, p = _bumped(2, 240, seed=8, height=0.08, width=0.1)
    L = 2 * p.shape.a2
    sigma = 0.01 * L
    opts = dict(max_iter=80)
    glob = fit_part(data, **opts)
    soft = fit_part(data, local=True, stiffness=(1e-3, 1e-4), **opts)
    stiff = fit_part(data, local=True, stiffness=(1e-3, 1e-2), **opts)
    # the global model cannot follow the bump; the local field takes it up to the noise level
    assert torch.all(glob.rms > 1.25 * sigma)
    assert torch.all(soft.rms < 0.8 * glob.rms)
    assert torch.all(soft.rms < 1.05 * sigma)
    assert torch.all(stiff.rms <= glob.rms * (1 + 1e-6))
    # a stiffer rigidity w1 gives a smoother field: lower bending energy under a common measure
    e_soft = soft.model.deformation_energy(w0=0.0, w1=1.0)
    e_stiff = stiff.model.deformation_energy(w0=0.0, w1=1.0)
    assert torch.all(e_stiff < e_soft)
    # and the field is smooth, no oscillation at the element scale: the harmonics above
    # n_nodes / 2 = 8 along the contour hold a tiny fraction of the field's energy
    uu = contour_u(720, dtype=F64).expand(2, -1)
    hf = {}
    for name, res in (("soft", soft), ("stiff", stiff)):
        d = res.model.fem.displacement(res.params.local, uu)
        assert torch.all(d.norm(dim=-1).max(-1).values < 0.15 * L)
        power = torch.fft.rfft(d, dim=1).abs().square().sum(-1)
        hf[name] = power[:, 9:].sum(-1) / power[:, 1:].sum(-1)
    assert torch.all(hf["soft"] < 0.03)
    assert torch.all(hf["stiff"] < hf["soft"])


def test_history_to_csv(tmp_path):
    p = _true_params(2, seed=9)
    data = _contours(p, 150, sigma_rel=0.01, seed=10)
    res = fit_part(data, log=True, max_iter=15)
    assert isinstance(res.history, FitHistory)
    path = tmp_path / "hist.csv"
    res.history.to_csv(path)
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    with open(path) as fh:
        header = fh.readline().strip()
    assert header == "iteration,item,stage,data_energy,deformation_energy,rms,dt"
    assert len(rows) > 0 and len(rows) % 2 == 0
    assert {r["item"] for r in rows} == {"0", "1"}
    assert {r["stage"] for r in rows} == {"global"}
    for r in rows:
        for k in ("data_energy", "deformation_energy", "rms", "dt"):
            assert math.isfinite(float(r[k]))
    # the last logged rms of each item is the result's
    for b in range(2):
        last = [r for r in rows if r["item"] == str(b)][-1]
        assert float(last["rms"]) == pytest.approx(float(res.rms[b]), rel=1e-6)
    assert fit_part(data, max_iter=2).history is None


def test_input_errors():
    p = _true_params(1, seed=11)
    data = _contours(p, 50, sigma_rel=0.01, seed=12)
    bad = data.clone()
    bad[0, 7, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fit_part(bad)
    with pytest.raises(ValueError, match="shape"):
        fit_part(data[0])
    with pytest.raises(ValueError, match="shape"):
        fit_part(torch.cat([data, data], -1))  # (B, N, 4)
    with pytest.raises(ValueError, match="at least 3"):
        fit_part(data[:, :2])
    mask = torch.zeros(1, 50, dtype=torch.bool)
    mask[0, :2] = True
    with pytest.raises(ValueError, match="at least 3"):
        fit_part(data, mask=mask)
    with pytest.raises(TypeError, match="bool"):
        fit_part(data, mask=torch.ones(1, 50))
    with pytest.raises(ValueError, match="mask"):
        fit_part(data, mask=torch.ones(1, 49, dtype=torch.bool))
    with pytest.raises(TypeError, match="floating"):
        fit_part(data.long())
    with pytest.raises(TypeError):
        fit_part(data, not_an_option=1)
    # a 2D contour takes an int number of samples; a 3D grid an int or (nu, nv)
    with pytest.raises(ValueError, match="n_samples"):
        fit_part(data, n_samples=(8, 16))
    with pytest.raises(ValueError, match="n_samples"):
        fit_part(data, n_samples=4)
    pts3 = torch.randn(1, 40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    with pytest.raises(ValueError, match="n_samples"):
        fit_part(pts3, n_samples=(8,))


def test_fit_part_3d_superquadric_points():
    """A noisy (1% of size) superquadric point set: centre within 2% of the half-length,
    semi-axes within 5%, rms at the noise level. Data with autograd history are constants."""
    dt = torch.float64
    g = torch.Generator().manual_seed(21)
    q = torch.tensor([[0.9, 0.1, 0.3, -0.2]], dtype=dt)
    q = q / q.norm()
    one = torch.ones(1, dtype=dt)
    truth = PartParams(Pose(torch.tensor([[5.0, -3.0, 2.0]], dtype=dt), q),
                       Shape(one, 8 * one, 30 * one, 5 * one, torch.tensor([[0.8, 0.8]], dtype=dt)),
                       GlobalDeformation(0 * one, 0 * one, -10 * one, 10 * one), None)
    model = PartModel.from_params(truth)
    pts = model.sample((16, 32), with_normals=False).points  # carries a graph: must not matter
    pts = pts + 0.3 * torch.randn(pts.shape, generator=g, dtype=dt)
    res = fit_part(pts, max_iter=40)
    assert float((res.params.pose.translation - truth.pose.translation).norm()) < 0.02 * 30
    for name, want in (("a1", 8.0), ("a2", 30.0), ("a3", 5.0)):
        assert abs(float(getattr(res.params.shape, name)) - want) < 0.05 * want, name
    assert float(res.rms) < 0.6


def test_fit_part_3d_local_deformations_absorb_a_bump():
    """3D points of a superquadric with a bump on one side: the local (FEM grid) stage
    runs (it raised a TypeError before session 12: the grid's interpolation matrix takes
    u and v) and fits the bump better than the global model alone."""
    dt = torch.float64
    g = torch.Generator().manual_seed(22)
    one = torch.ones(1, dtype=dt)
    truth = PartParams(Pose(torch.zeros(1, 3, dtype=dt), torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dt)),
                       Shape(one, 8 * one, 30 * one, 8 * one, torch.tensor([[1.0, 1.0]], dtype=dt)),
                       GlobalDeformation(0 * one, 0 * one, -10 * one, 10 * one), None)
    pts = PartModel.from_params(truth).sample((12, 24), with_normals=False).points.detach()
    bump = 3.0 * torch.exp(-((pts[..., 1] - 5.0) ** 2) / 50.0) * (pts[..., 0] > 0)
    pts = pts + torch.stack([bump, torch.zeros_like(bump), torch.zeros_like(bump)], -1)
    pts = pts + 0.1 * torch.randn(pts.shape, generator=g, dtype=dt)
    plain = fit_part(pts, max_iter=15)
    local = fit_part(pts, max_iter=15, local=True, n_nodes=(6, 8))
    assert local.params.local is not None and float(local.params.local.abs().max()) > 0.1
    assert float(local.rms) < 0.9 * float(plain.rms)


def test_samples_u_given_equals_default_and_is_checked():
    """fit_model with the samples' coordinates passed in (as the tracker does, having them
    already) gives the fit it computes by default; wrong shapes and dtypes are refused."""
    from torch_artseg.fitting.fit import FitOptions, fit_model
    from torch_artseg.models.part import contour_u_even

    p = _true_params(2, seed=21)
    data = _contours(p, 150, sigma_rel=0.01, seed=22)
    start = fit_part(data, max_iter=2).params
    opts = FitOptions(max_iter=6)
    a = fit_model(PartModel.from_params(start), data, options=opts)
    u = contour_u_even(start.shape, opts.n_samples)
    b = fit_model(PartModel.from_params(start), data, options=opts, samples_u=u)
    for x, y in zip(_flat(a.params), _flat(b.params)):
        assert torch.equal(x, y)
    assert torch.equal(a.rms, b.rms) and torch.equal(a.energy, b.energy)
    with pytest.raises(ValueError, match="samples_u"):
        fit_model(PartModel.from_params(start), data, options=opts, samples_u=u[:, :-1])
    with pytest.raises(TypeError, match="samples_u"):
        fit_model(PartModel.from_params(start), data, options=opts, samples_u=u.float())


def test_result_energy_and_rms_are_those_of_the_returned_parameters():
    """The result's energy and rms (taken from the last accepted step) equal a fresh
    evaluation of the returned parameters with the same correspondences' rule."""
    from torch_artseg.fitting.fit import init_from_moments
    from torch_artseg.fitting.forces import data_energy
    from torch_artseg.models.part import contour_u_even

    p = _true_params(2, seed=23)
    data = _contours(p, 150, sigma_rel=0.01, seed=24)
    res = fit_part(data, max_iter=8)
    # the fit samples its models at coordinates even in arc length on the starting shape
    u = contour_u_even(init_from_moments(data).shape, 192)
    with torch.no_grad():
        samples = PartModel.from_params(res.params)(u)
    # rms: distance to the closed polyline of the model's samples, vertex-seeded as in the fit
    corr = closest_points(data, samples, search="vertex")
    torch.testing.assert_close(res.rms, corr.sq_dist.mean(-1).sqrt(), rtol=1e-9, atol=1e-12)
    e = data_energy(data, samples, index=corr.index)
    torch.testing.assert_close(res.energy, e, rtol=1e-9, atol=1e-12)


def test_damping_that_is_not_positive_definite_falls_back_to_its_diagonal():
    """A degenerate part makes the Gauss-Newton damping singular to rounding: the fit then
    preconditions that item with the matrix's (positive) diagonal instead of failing."""
    from torch_artseg.fitting.fit import _positive_definite

    good = torch.tensor([[4.0, 1.0], [1.0, 3.0]], dtype=F64)
    singular = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=F64) * 1e6  # rank 1
    zero_row = torch.tensor([[2.0, 0.0], [0.0, 0.0]], dtype=F64)
    nan = torch.tensor([[float("nan"), 0.0], [0.0, 5.0]], dtype=F64)
    D = torch.stack([good, singular, zero_row, nan])
    out = _positive_definite(D)
    assert torch.equal(out[0], good)  # positive definite: kept
    assert int(torch.linalg.cholesky_ex(out)[1].abs().sum()) == 0
    for k in (1, 2, 3):
        assert torch.count_nonzero(out[k] - torch.diag(torch.diagonal(out[k]))) == 0
    assert torch.allclose(torch.diagonal(out[1]), torch.full((2,), 1e6, dtype=F64))
    assert float(out[2, 1, 1]) > 0 and float(out[2, 0, 0]) == 2.0
    assert float(out[3, 0, 0]) == 1.0 and float(out[3, 1, 1]) == 5.0
    assert torch.equal(_positive_definite(good.expand(3, 2, 2)), good.expand(3, 2, 2))


def test_max_iter_zero_evaluates_the_start_only():
    """``max_iter=0`` takes no step: the start comes back with its own energy and rms
    (those of a one-step fit's start are not comparable, so against a fresh evaluation);
    a negative count is refused."""
    from torch_artseg.fitting.fit import init_from_moments
    from torch_artseg.fitting.forces import data_energy
    from torch_artseg.models.part import contour_u_even

    p = _true_params(2, seed=25)
    data = _contours(p, 150, sigma_rel=0.01, seed=26)
    p0 = init_from_moments(data)
    res = fit_part(data, init=p0, max_iter=0)
    torch.testing.assert_close(res.params.pose.translation, p0.pose.translation, rtol=0, atol=0)
    torch.testing.assert_close(res.params.shape.a1, p0.shape.a1, rtol=0, atol=0)
    assert res.iterations.tolist() == [0, 0] and not bool(res.converged.any())
    u = contour_u_even(p0.shape, 192)
    with torch.no_grad():
        samples = PartModel.from_params(p0)(u)
    corr = closest_points(data, samples, search="vertex")
    torch.testing.assert_close(res.rms, corr.sq_dist.mean(-1).sqrt(), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(res.energy, data_energy(data, samples, index=corr.index), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="max_iter"):
        fit_part(data, max_iter=-1)


def test_the_robust_scale_follows_the_half_width_down_to_half_the_start():
    """The robust scale is ``robust_scale`` times the part's half-width, but never below half
    the half-width the fit started from: a step that shrinks the part lowers its data
    energy by shrinking the scale too, and without the floor a part born of a split
    collapsed to no width in one accepted step (its energy with it) and left its data. The
    returned energy is that of the returned parameters under that scale."""
    from torch_artseg.fitting.forces import data_energy
    from torch_artseg.models.part import contour_u_even

    p = _true_params(2, seed=33)
    data = _contours(p, 150, sigma_rel=0.01, seed=34)
    for wide in (1.6, 3.0):  # the fit narrows the part to 1 / wide of its start
        p0 = p._replace(shape=p.shape._replace(a1=wide * p.shape.a1))
        res = fit_part(data, init=p0, robust="cauchy", max_iter=40)
        assert torch.all(res.params.shape.a1 < 0.8 * p0.shape.a1)
        u = contour_u_even(p0.shape, 192)
        with torch.no_grad():
            samples = PartModel.from_params(res.params)(u)
        corr = closest_points(data, samples, search="vertex")

        def energy(a1):
            return data_energy(data, samples, robust="cauchy", robust_scale=0.5 * res.params.shape.a0 * a1,
                               index=corr.index)

        floor = 0.5 * p0.shape.a1
        torch.testing.assert_close(res.energy, energy(torch.maximum(res.params.shape.a1, floor)),
                                   rtol=1e-9, atol=1e-12)
        if wide == 3.0:
            assert torch.all(res.params.shape.a1 < floor)  # the floor holds the scale
            assert not torch.allclose(res.energy, energy(res.params.shape.a1), rtol=1e-3)
