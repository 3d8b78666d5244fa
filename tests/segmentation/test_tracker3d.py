"""The 3D part-decomposition state machine (torch_artseg.segmentation.tracker3d).

End to end on synthetic surface point clouds with noise 1 % of the object's size:
a 3-link chain with non-parallel hinges must give 3 parts and 2 joints within 2 % of
the size; an elastic rod bending smoothly must never split. Unit tests cover the kink
criterion, the end-zone frames and the joint estimate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_artseg.data.synthetic3d import chain_2link_cloud, chain_3link_cloud, elastic_rod_cloud
from torch_artseg.models.part import PartModel
from torch_artseg.segmentation.joints import solve_joint
from torch_artseg.segmentation.tracker3d import (
    ArticulatedTracker3D,
    CentrelineProfile,
    KinkOptions,
    Tracker3DOptions,
    axis_points,
    centreline_profile,
    fit_cylinder,
    section_coverage,
    kink_analysis,
    axis_joint_update,
    solve_axis_joint,
    zone_frame,
)
from torch_artseg.segmentation.tracker3d import _axis_prior_weights
from torch_artseg.tracking import GaussianState

FAST = Tracker3DOptions(max_points=1000)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The tracker's many small operations run fastest (and reproducibly) on one thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _run(seq, options=FAST):
    tr = ArticulatedTracker3D(options=options)
    states = [tr.step(torch.from_numpy(seq.points[t])) for t in range(seq.n_frames)]
    return tr, states


def _joint_errors(seq, states):
    """Median distance (over the frames it is reported) of each joint to its nearest true joint."""
    errs: dict[int, list] = {}
    for t, st in enumerate(states):
        for j, x in st.joints:
            d = np.linalg.norm(seq.joints[t] - x.numpy(), axis=1)
            errs.setdefault(j.id, []).append((int(np.argmin(d)), float(d.min())))
    out = {}
    for jid, v in errs.items():
        ks = {k for k, _ in v}
        out[jid] = (ks, float(np.median([e for _, e in v])), len(v))
    return out


@pytest.fixture(scope="module")
def chain3():
    seq = chain_3link_cloud(frames=30, seed=1, n_points=1200)
    tr, states = _run(seq)
    return seq, tr, states


def test_three_link_chain_gives_three_parts_and_two_joints_within_two_percent(chain3):
    seq, tr, states = chain3
    assert len(tr.parts) == 3
    assert len(tr.splits) == 2
    # one split at a time, each after the joint started bending
    first_bend = seq.info["straight_frames"]
    assert all(s.frame > first_bend for s in tr.splits)
    errs = _joint_errors(seq, states)
    assert len(errs) == 2
    matched = set()
    for jid, (ks, med, n) in errs.items():
        assert len(ks) == 1 and n >= 3  # always the same true joint, reported for several frames
        matched |= ks
        assert med <= 0.02 * seq.size, (jid, med / seq.size)
    assert matched == {0, 1}


def test_three_link_chain_labels_and_lineage(chain3):
    seq, tr, states = chain3
    last = states[-1]
    found = last.labels.numpy()
    assert found.shape == (seq.n_points,) and set(np.unique(found)) <= {p.id for p in last.parts}
    # best one-to-one matching of found parts to true links
    import itertools

    ids = [p.id for p in last.parts]
    best = max(np.mean([dict(zip(ids, perm)).get(f, -1) == t for f, t in zip(found, seq.labels[-1])])
               for perm in itertools.permutations([1, 2, 3]))
    assert best >= 0.9
    # lineage: the live parts descend from the first part through the recorded splits
    parents = {s.part for s in tr.splits}
    assert 1 in parents and all(p.parent in parents for p in tr.parts)


def test_elastic_rod_never_splits():
    seq = elastic_rod_cloud(frames=30, seed=201, n_points=1200)
    tr, states = _run(seq)
    assert len(tr.parts) == 1 and not tr.splits and not tr.joints
    # the part follows the rod's smooth bend
    bend = abs(seq.info["bend_angles"][-1])
    assert abs(float(states[-1].params.bending_angle()[0])) == pytest.approx(bend, rel=0.35)


def _profile(points, y):
    return CentrelineProfile(torch.as_tensor(y), torch.as_tensor(points), torch.ones(len(y), dtype=torch.float64))


def test_kink_analysis_tells_a_kink_from_a_smooth_bend():
    hw, L = 0.15, 1.6
    g = np.random.default_rng(0)
    y = np.arange(-L + 0.1, L - 0.1, 0.5 * hw)
    # (a) two straight links meeting at y = 0.3 with a 30 degree kink
    th = math.radians(30)
    s = y - 0.3
    kinked = np.where(s[:, None] < 0, np.stack([0 * s, s, 0 * s], -1),
                      np.stack([np.sin(th) * s, np.cos(th) * s, 0 * s], -1)) + [0, 0.3, 0]
    kinked += g.normal(scale=0.004, size=kinked.shape)
    ka = kink_analysis(_profile(kinked, y), half_width=hw, half_length=L)
    assert ka.kink and abs(ka.y - 0.3) < 1.5 * hw
    assert np.linalg.norm(ka.point.numpy() - [0, 0.3, 0]) < hw
    assert ka.turning == pytest.approx(th, abs=math.radians(5))
    # (b) an arc turning 100 degrees over the same length: larger total turning, no kink
    k = math.radians(100) / (2 * L)
    arc = np.stack([(1 - np.cos(k * (y + L))) / k, np.sin(k * (y + L)) / k, 0 * y], -1)
    arc += g.normal(scale=0.004, size=arc.shape)
    kb = kink_analysis(_profile(arc, y), half_width=hw, half_length=L)
    assert not kb.kink and kb.turning > math.radians(12)
    # (c) straight: nothing
    straight = np.stack([0 * y, y, 0 * y], -1) + g.normal(scale=0.004, size=arc.shape)
    assert not kink_analysis(_profile(straight, y), half_width=hw, half_length=L).kink
    # a too short profile has no testable slice
    short = kink_analysis(_profile(kinked[:5], y[:5]), half_width=hw, half_length=L)
    assert not short.kink and math.isnan(short.y)


def test_centreline_profile_follows_a_tube_axis():
    seq = chain_3link_cloud(frames=2, seed=2, n_points=3000, noise=0.0)
    m = PartModel(1, dim=3, n_nodes=None, dtype=torch.float64)
    a, b = seq.link_axes[0, 0], seq.link_axes[0, 3]
    u = (b - a) / np.linalg.norm(b - a)
    # a model along the whole (straight, unbent at frame 0) chain
    ex = np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.cross(u, [1.0, 0.0, 0.0])
    ex /= np.linalg.norm(ex)
    R = torch.tensor(np.stack([ex, u, np.cross(ex, u)], -1))
    from torch_artseg.geometry.rotations import matrix_to_quaternion

    with torch.no_grad():
        m.translation.copy_(torch.tensor(0.5 * (a + b)).reshape(1, 3))
        m.rotation.copy_(matrix_to_quaternion(R).reshape(1, 4))
        m.a2.fill_(0.5 * float(np.linalg.norm(b - a)) + seq.radii.max())
        m.a1.fill_(0.15)
        m.a3.fill_(0.15)
    prof = centreline_profile(torch.from_numpy(seq.points[0]), m.params.detach(), options=KinkOptions())
    assert prof.y.numel() > 20
    c = prof.centroids.numpy()
    d = np.linalg.norm(np.cross(c - a, u), axis=1)  # distance to the true (straight) axis
    assert np.max(d) < 0.1 * seq.radii.min()


def test_zone_frames_carry_the_end_zones_rigidly():
    m = PartModel(2, dim=3, n_nodes=None, dtype=torch.float64)
    with torch.no_grad():
        m.b0.copy_(torch.tensor([0.0, 0.8]))
        m.b1.fill_(-0.3)
        m.b2.fill_(0.2)
        m.translation.copy_(torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]]))
        m.rotation.copy_(torch.tensor([[0.9, 0.1, -0.3, 0.2], [0.5, 0.5, 0.5, 0.5]]))
        m.project_()
    p = m.params.detach()
    R0, c0 = zone_frame(p, 0)
    for side, ys in ((1, torch.tensor([0.4, 0.7, 0.9])), (-1, torch.tensor([-0.9, -0.5]))):
        R, c = zone_frame(p, side)
        ys = ys.to(torch.float64)
        world = axis_points(p, ys)  # (2, M, 3)
        local = torch.stack([torch.zeros_like(ys), ys, torch.zeros_like(ys)], -1)
        expect = c.unsqueeze(1) + local @ R.transpose(-1, -2)
        torch.testing.assert_close(world, expect, atol=1e-12, rtol=0)
    # without bending every zone frame is the model frame
    R1, c1 = zone_frame(p.select(slice(0, 1)), 1)
    torch.testing.assert_close(R1, R0[:1])
    torch.testing.assert_close(c1, c0[:1])


def _hinge_motion(T=12, spread=math.radians(50), seed=0):
    g = torch.Generator().manual_seed(seed)
    from torch_artseg.geometry.rotations import quaternion_to_matrix

    def rot(axis, angle):
        axis = axis / axis.norm()
        K = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=torch.float64)
        return torch.eye(3, dtype=torch.float64) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K

    p0 = torch.tensor([0.0, 0.55, 0.0], dtype=torch.float64)  # the joint on both parts' axes
    p1 = torch.tensor([0.0, -0.45, 0.0], dtype=torch.float64)
    hinge = torch.tensor([0.3, 0.0, 1.0], dtype=torch.float64)  # in part 0's frame
    R0s, c0s, R1s, c1s = [], [], [], []
    for t in range(T):
        q = torch.randn(4, generator=g, dtype=torch.float64)
        R0 = quaternion_to_matrix(q / q.norm())
        c0 = torch.randn(3, generator=g, dtype=torch.float64)
        R1 = R0 @ rot(hinge, spread * t / (T - 1))
        x = c0 + R0 @ p0
        R0s.append(R0), c0s.append(c0), R1s.append(R1), c1s.append(x - R1 @ p1)
    return torch.stack(R0s), torch.stack(c0s), torch.stack(R1s), torch.stack(c1s), p0, p1


def test_solve_axis_joint_recovers_a_hinge_and_pins_it_to_the_axes():
    R0, c0, R1, c1, p0, p1 = _hinge_motion()
    prior = (torch.tensor([0.0, 0.4, 0.0], dtype=torch.float64), torch.tensor([0.0, -0.3, 0.0], dtype=torch.float64))
    sol = solve_axis_joint(R0, c0, R1, c1, prior=prior)
    torch.testing.assert_close(sol.p0, p0, atol=2e-3, rtol=0)  # the ridge shifts it by ~1e-3
    torch.testing.assert_close(sol.p1, p1, atol=2e-3, rtol=0)
    assert float(sol.residual) < 1e-2
    # with the axis prior off it is solve_joint
    plain = solve_axis_joint(R0, c0, R1, c1, prior=prior, axis_weight=0.0)
    ref = solve_joint(R0, c0, R1, c1, ridge=1e-3, prior=prior)
    torch.testing.assert_close(plain.p0, ref.p0)
    # frames sliding along their axes (a fit artefact) bias the plain estimate off the
    # axes; the axis prior keeps the joint where the axes meet
    slide = 0.03 * torch.sin(torch.linspace(0, 3, R0.shape[0], dtype=torch.float64))
    c1s = c1 + slide.unsqueeze(-1) * R1[:, :, 1]
    biased = solve_joint(R0, c0, R1, c1s, ridge=1e-3, prior=prior)
    pinned = solve_axis_joint(R0, c0, R1, c1s, prior=prior)
    err_plain = float((biased.points - (c0 + R0 @ p0)).norm(dim=-1).median())
    err_axis = float((pinned.points - (c0 + R0 @ p0)).norm(dim=-1).median())
    assert err_axis < err_plain
    with pytest.raises(ValueError, match=">= 0"):
        solve_axis_joint(R0, c0, R1, c1, prior=prior, ridge=-1.0)


def test_axis_joint_update_is_the_recursive_batch_solve():
    """Updating the batch solution of the first frames with the later ones, one at a time,
    gives the batch solution of all frames (priors included); frames that slide along
    their axes keep it there, where a filter of eq. 8 alone drifts off the axes."""
    R0, c0, R1, c1, p0, p1 = _hinge_motion(T=30)
    slide = 0.03 * torch.sin(torch.linspace(0, 3, R0.shape[0], dtype=torch.float64))
    c1 = c1 + slide.unsqueeze(-1) * R1[:, :, 1]
    prior = (torch.tensor([0.0, 0.4, 0.0], dtype=torch.float64), torch.tensor([0.0, -0.3, 0.0], dtype=torch.float64))
    noise, T0 = 0.05, 8
    first = solve_axis_joint(R0[:T0], c0[:T0], R1[:T0], c1[:T0], prior=prior)
    A = torch.cat([R0[:T0], -R1[:T0]], -1).reshape(-1, 6)
    lam = _axis_prior_weights(1e-3, 0.1, dtype=A.dtype)
    P = noise ** 2 * torch.linalg.inv(A.T @ A + T0 * torch.diag(lam))
    state = GaussianState(torch.cat([first.p0, first.p1]), P)
    plain = state
    for t in range(T0, R0.shape[0]):
        state = axis_joint_update(state, R0[t], c0[t], R1[t], c1[t], prior=prior, noise=noise)
        plain = axis_joint_update(plain, R0[t], c0[t], R1[t], c1[t], prior=prior, noise=noise, ridge=0.0,
                                  axis_weight=0.0)
    full = solve_axis_joint(R0, c0, R1, c1, prior=prior)
    torch.testing.assert_close(state.x, torch.cat([full.p0, full.p1]), atol=1e-9, rtol=0)
    off_axis = lambda x: float(x[[0, 2, 3, 5]].norm())  # noqa: E731
    assert off_axis(state.x) < 0.75 * off_axis(plain.x)
    with pytest.raises(ValueError, match="noise"):
        axis_joint_update(state, R0[0], c0[0], R1[0], c1[0], prior=prior, noise=0.0)
    with pytest.raises(ValueError, match="process_noise"):
        axis_joint_update(state, R0[0], c0[0], R1[0], c1[0], prior=prior, noise=0.1, process_noise=-1.0)
    with pytest.raises(ValueError, match="R0"):
        axis_joint_update(state, R0[:2], c0[0], R1[0], c1[0], prior=prior, noise=0.1)


def test_step_rejects_bad_points_and_options():
    tr = ArticulatedTracker3D()
    with pytest.raises(ValueError, match="points"):
        tr.step(torch.zeros(100, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="at least 32"):
        tr.step(torch.randn(10, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="finite"):
        tr.step(torch.full((64, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(TypeError, match="Tracker3DOptions"):
        ArticulatedTracker3D(options=object())
    with pytest.raises(ValueError, match="max_points"):
        ArticulatedTracker3D(options=Tracker3DOptions(max_points=8))
    with pytest.raises(TypeError, match="one_sided"):
        ArticulatedTracker3D(options=Tracker3DOptions(one_sided="yes"))
    with pytest.raises(ValueError, match="one_sided_coverage"):
        ArticulatedTracker3D(options=Tracker3DOptions(one_sided_coverage=0.0))


def _tube(n, radius, half_length, *, arc=math.pi, noise=0.0, seed=0):
    """``n`` points on a straight tube along a tilted axis (angles ``[0, arc)`` about it,
    the seen side of a one-sided scan when ``arc = pi``); returns points, a point on the
    axis, its direction and the unit direction towards the seen side."""
    g = np.random.default_rng(seed)
    u = np.array([0.3, 0.9, 0.2])
    u /= np.linalg.norm(u)
    e1 = np.cross(u, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    c = np.array([0.4, -0.2, 1.0])
    t = g.uniform(-half_length, half_length, n)
    phi = g.uniform(0.0, arc, n)
    pts = c + t[:, None] * u + radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    pts = pts + noise * g.standard_normal(pts.shape)
    seen = np.cos(0.5 * arc) * e1 + np.sin(0.5 * arc) * e2
    return pts, c, u, seen


def test_fit_cylinder_recovers_a_half_tube():
    r = 0.2
    pts, c, u, seen = _tube(600, r, 1.0, noise=0.02)
    P = torch.from_numpy(pts)
    # start off the axis towards the seen side, tilted, with too small a radius
    tilt = u + 0.08 * np.cross(u, seen)
    start_c = torch.from_numpy(c + 0.3 * r * seen)
    fit = fit_cylinder(P, start_c, torch.from_numpy(tilt), 0.8 * r)
    assert fit.converged and fit.rms > 0
    d = fit.direction.numpy()
    assert math.degrees(math.acos(min(1.0, abs(float(d @ u))))) < 1.0
    off = fit.point.numpy() - c
    assert np.linalg.norm(off - (off @ u) * u) < 0.05 * r
    assert float(fit.radius) == pytest.approx(r, rel=0.03)
    # the distances to the starting axis and an algebraic fit are pulled towards the
    # seen side; the cylinder is not: same answer with outliers (10 %, 1-3 radii off)
    g = np.random.default_rng(1)
    far = c + g.uniform(-1, 1, (60, 1)) * u + (1.0 + 2.0 * g.uniform(size=(60, 1))) * r * seen
    fit2 = fit_cylinder(torch.from_numpy(np.concatenate([pts, far])), start_c, torch.from_numpy(tilt), 0.8 * r)
    off2 = fit2.point.numpy() - c
    assert np.linalg.norm(off2 - (off2 @ u) * u) < 0.1 * r
    assert float(fit2.radius) == pytest.approx(r, rel=0.06)
    # the radius held
    held = fit_cylinder(P, start_c, torch.from_numpy(tilt), 1.1 * r, fit_radius=False)
    assert held.converged and float(held.radius) == pytest.approx(1.1 * r, rel=1e-12)
    # too few points: the start back, not converged; bad shapes raise
    few = fit_cylinder(P[:5], start_c, torch.from_numpy(u), r)
    assert not few.converged and torch.equal(few.point, start_c)
    with pytest.raises(ValueError, match="points"):
        fit_cylinder(P[:, :2], start_c, torch.from_numpy(u), r)
    with pytest.raises(ValueError, match="direction"):
        fit_cylinder(P, start_c, torch.zeros(2, dtype=torch.float64), r)


def _model_along(c, u, half_length, half_width):
    from torch_artseg.geometry.rotations import matrix_to_quaternion

    m = PartModel(1, dim=3, n_nodes=None, dtype=torch.float64)
    ex = np.cross(u, [0.0, 0.0, 1.0])
    ex /= np.linalg.norm(ex)
    R = torch.tensor(np.stack([ex, u, np.cross(ex, u)], -1))
    with torch.no_grad():
        m.translation.copy_(torch.tensor(c).reshape(1, 3))
        m.rotation.copy_(matrix_to_quaternion(R).reshape(1, 4))
        m.a2.fill_(half_length)
        m.a1.fill_(half_width)
        m.a3.fill_(half_width)
    return m.params.detach()


def test_shared_radius_centreline_and_coverage_of_a_half_tube():
    r = 0.15
    half, c, u, seen = _tube(4000, r, 1.5, noise=0.03, seed=3)
    whole, *_ = _tube(4000, r, 1.5, arc=2 * math.pi, noise=0.03, seed=3)
    p = _model_along(c, u, 1.5, r)
    P = torch.from_numpy(half)

    def offsets(prof):
        x = prof.centroids.numpy() - c
        x = x - (x @ u)[:, None] * u
        return x @ seen, np.linalg.norm(x, axis=1)

    alg, alg_d = offsets(centreline_profile(P, p))
    geo, geo_d = offsets(centreline_profile(P, p, shared_radius=True))
    # the algebraic fit of half circles is pulled towards the seen side; one radius for
    # all slices is not, and scatters less
    assert np.median(alg) > 0.12 * r
    assert abs(np.median(geo)) < 0.1 * r and abs(np.median(geo)) < 0.4 * np.median(alg)
    assert np.median(geo_d) < 0.5 * np.median(alg_d)
    # coverage: about 2/3 of 12 sectors for the half tube (noise spills over), 1 for the whole
    assert section_coverage(P, p) < 0.75
    assert section_coverage(torch.from_numpy(whole), p) > 0.95
    assert math.isnan(section_coverage(P[:0], p))
    with pytest.raises(ValueError, match="bins"):
        section_coverage(P, p, bins=2)


def test_one_sided_scan_of_a_chain_is_detected_and_its_joint_within_two_percent():
    # the half of the object that faces a depth camera (back faces culled)
    seq = chain_2link_cloud(frames=30, seed=100, n_points=1200, view=(0.3, -0.2, 1.0))
    tr, states = _run(seq)
    assert tr.one_sided is True
    assert len(tr.parts) == 2 and len(tr.splits) == 1
    errs = _joint_errors(seq, states)
    assert len(errs) == 1
    (ks, med, n), = errs.values()
    assert ks == {0} and n >= 3
    assert med <= 0.02 * seq.size, med / seq.size
    # each link re-centred on its tube: its axis within a fifth of its radius of the truth
    last = states[-1].params
    for i in range(2):
        c = last.pose.translation[i].numpy()
        d = [np.linalg.norm(np.cross(c - seq.link_axes[-1, k], seq.link_rotations[-1, k][:, 1])) for k in range(2)]
        assert min(d) < 0.2 * seq.radii.min()
    # a whole-surface cloud is not taken for a scan; the option overrides the detection
    whole = ArticulatedTracker3D(options=FAST)
    whole.step(torch.from_numpy(chain_2link_cloud(frames=2, seed=100, n_points=1200).points[0]))
    assert whole.one_sided is False
    assert ArticulatedTracker3D(options=Tracker3DOptions(one_sided=True)).one_sided is True


def test_one_sided_scan_of_a_rod_does_not_split():
    seq = elastic_rod_cloud(frames=30, seed=200, n_points=1200, view=(0.3, -0.2, 1.0))
    tr, _ = _run(seq)
    assert tr.one_sided is True
    assert len(tr.parts) == 1 and not tr.splits


def test_a_kink_at_a_known_joint_does_not_split_again():
    # a one-sided 3-link scan whose middle-and-base part sees, at frame 17, the corner of
    # the joint it already has (its data reach past that joint): without the clearance
    # (joint_clearance=0) it splits there and ends with 4 parts, 3 splits by frame 20
    seq = chain_3link_cloud(frames=40, seed=7, n_points=2000, view=(0.3, -0.2, 1.0))
    tr = ArticulatedTracker3D()
    for t in range(21):
        tr.step(torch.from_numpy(seq.points[t]))
    assert len(tr.parts) == 3 and len(tr.splits) == 2
    # the splits come at the two true joints: each joint (established or still at its
    # split's kink) within a radius of a different one. (Their frames are not fixed: the
    # second split came at frame 19 or, with MKL's numerical path pinned by
    # MKL_CBWR=COMPATIBLE, at 17, both at the true joint: a borderline kink whose frame
    # moves with the last bits of the floating-point sums.)
    hw = float(seq.radii.max())
    assert 12 <= tr.splits[0].frame < tr.splits[1].frame <= 20
    nearest = []
    for j in tr.joints:
        d = np.linalg.norm(seq.joints[20] - tr.joint_position(j).numpy(), axis=1)
        assert d.min() < hw
        nearest.append(int(d.argmin()))
    assert sorted(nearest) == [0, 1]
