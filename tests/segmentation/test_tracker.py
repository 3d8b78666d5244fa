"""Round trips: render a synthetic sequence, run the tracker on its contours, compare."""

import math

import numpy as np
import pytest
import torch

from torch_artseg.data import elastic_rod, render_chain, robot_arm_2link
from torch_artseg.data.synthetic import _ramp
from torch_artseg.io import Segmenter, extract_contour
from torch_artseg.geometry.rotations import angle_to_matrix
from torch_artseg.segmentation.criteria import SplitThresholds
from torch_artseg.segmentation.tracker import ArticulatedTracker, Part, TrackerOptions, _rotation_spread
from torch_artseg.tracking import GaussianState


def _run(seq, frames):
    seg, tr = Segmenter(), ArticulatedTracker()
    states = []
    for t in range(frames):
        s = seg.segment(seq.frames[t])
        pts = extract_contour(s.mask, score=s.score, spacing=1.5)
        states.append(tr.step(torch.from_numpy(pts)))
    return tr, states


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_two_link_arm_split_and_joint():
    seq = robot_arm_2link(seed=0, frames=45)
    tr, states = _run(seq, 45)
    assert len(tr.parts) == 2
    assert len(tr.splits) == 1
    bend15 = int(seq.bend_frame()[0])
    # the split comes within 8 frames of the bend reaching 15 degrees
    assert abs(tr.splits[0].frame - bend15) <= 8
    errs = [float(np.linalg.norm(x.numpy() - seq.joints[s.frame, 0])) for s in states for _, x in s.joints]
    assert errs, "the joint was never established"
    assert float(np.median(errs)) < 2.5
    # parts of a split carry their lineage
    assert all(p.parent == tr.splits[0].part for p in tr.parts)


def test_elastic_rod_never_splits():
    seq = elastic_rod(seed=0, frames=45)
    tr, _ = _run(seq, 45)
    assert len(tr.parts) == 1 and not tr.splits


def test_tracker_rejects_bad_points():
    tr = ArticulatedTracker()
    with pytest.raises(ValueError):
        tr.step(torch.zeros(10, 2, dtype=torch.float64))
    with pytest.raises(ValueError):
        tr.step(torch.full((40, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(TypeError):
        tr.step(torch.zeros(40, 2, dtype=torch.long))


def test_no_split_while_the_caller_reports_an_occluded_contour():
    seq = robot_arm_2link(seed=0, frames=45)
    seg, tr = Segmenter(), ArticulatedTracker()
    for t in range(35):
        s = seg.segment(seq.frames[t])
        pts = extract_contour(s.mask, score=s.score, spacing=1.5)
        tr.step(torch.from_numpy(pts), allow_split=False)
    assert len(tr.parts) == 1 and not tr.splits


def test_part_baseline_is_the_settled_error():
    from torch_artseg.segmentation.tracker import Part
    p = Part(1, None, 0, None)
    assert p.baseline(3) == 0.0
    p.rms_history = [1.0, 1.2, 0.9]
    assert p.baseline(3) == pytest.approx(1.0)  # fewer frames than the window: their median
    # a new part fits badly while it settles, then well; the current frame never counts
    p.rms_history = [3.0, 2.8, 2.9, 1.2, 1.1, 1.0, 1.3, 5.0]
    assert p.baseline(3) == pytest.approx(1.1)


def test_part_baseline_takes_the_lower_of_its_own_and_its_parents():
    from torch_artseg.segmentation.tracker import Part
    p = Part(2, 1, 10, None, inherited_baseline=0.5)
    assert p.baseline(3) == 0.0  # nothing fitted yet
    # born over a bent joint: it settles to 2 px, its parent's one-body fit had 0.5
    p.rms_history = [3.0, 2.1, 1.9, 2.0, 2.2, 2.0]
    assert p.baseline(3) == pytest.approx(0.5)
    # a child that fits better than its parent did keeps its own
    p.rms_history = [0.4, 0.3, 0.35, 0.3, 0.9]
    assert p.baseline(3) == pytest.approx(0.3)
    p.inherited_baseline = None
    p.rms_history = [3.0, 2.1, 1.9, 2.0, 2.2, 2.0]
    assert p.baseline(3) == pytest.approx(2.0)


def _bar_contour(dtype):
    """``(276, 2)`` outline of a straight bar along y in [-60, 60], half-width 8, centred
    at the origin (its two sides, then its two ends)."""
    ys = torch.linspace(-60.0, 60.0, 121, dtype=dtype)
    xs = torch.linspace(-8.0, 8.0, 17, dtype=dtype)
    return torch.cat([torch.stack([torch.full_like(ys, 8.0), ys], -1), torch.stack([torch.full_like(ys, -8.0), ys], -1),
                      torch.stack([xs, torch.full_like(xs, 60.0)], -1), torch.stack([xs, torch.full_like(xs, -60.0)], -1)])


@pytest.mark.parametrize("inherit", [True, False])
def test_children_of_a_split_inherit_the_parents_baseline(inherit):
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Part
    d = torch.float64
    pts = _bar_contour(d)
    one = torch.ones(1, dtype=d)
    bar = PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)),
                     Shape(one, 8.0 * one, 60.0 * one, None, 0.5 * one),
                     GlobalDeformation(0 * one, 0 * one, -21.0 * one, 21.0 * one), None)
    tr = ArticulatedTracker(options=TrackerOptions(inherit_baseline=inherit))
    parent = Part(1, None, 1, bar)
    parent.rms_history = [0.6, 0.5, 0.55, 0.5, 0.7, 1.6]
    tr.parts, tr._next_part = [parent], 2
    tr._split(0, 0.0, 7, pts)
    assert [p.parent for p in tr.parts] == [1, 1]
    for child in tr.parts:
        if inherit:
            assert child.inherited_baseline == pytest.approx(parent.baseline(3))
        else:
            assert child.inherited_baseline is None
        child.rms_history = [2.0, 2.1, 1.9, 2.0, 2.3]
        assert child.baseline(3) == pytest.approx(0.5 if inherit else 2.0)


def test_measure_free_end_moves_a_new_part_end_to_its_data():
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    d = torch.float64
    pts = _bar_contour(d)  # a straight bar along y in [-60, 60], half-width 8
    one = torch.ones(1, dtype=d)
    # a new part covering y in [-20, 60] whose kink end is at y = 60: its free end must reach -60
    child = PartParams(Pose(torch.tensor([[0.0, 20.0]], dtype=d), torch.zeros(1, dtype=d)),
                       Shape(one, 8.0 * one, 40.0 * one, None, 0.5 * one),
                       GlobalDeformation(0 * one, 0 * one, -14.0 * one, 14.0 * one), None)
    out = ArticulatedTracker._measure_free_end(child, pts, -1, torch.tensor([0.0, 60.0], dtype=d))
    assert float(out.half_length()[0]) == pytest.approx(60.0, abs=1e-6)
    torch.testing.assert_close(out.pose.translation, torch.zeros(1, 2, dtype=d), atol=1e-6, rtol=0)
    # too few data on the free side: unchanged
    same = ArticulatedTracker._measure_free_end(child, pts[pts[:, 1] > 30], -1, torch.tensor([0.0, 60.0], dtype=d))
    assert same is child
    # an end within a half-width (8) of where its data end is kept; beyond it, moved
    for end, moved in ((-54.0, False), (-50.0, True), (-66.0, False), (-70.0, True)):
        near = PartParams(Pose(torch.tensor([[0.0, 0.5 * (end + 60.0)]], dtype=d), torch.zeros(1, dtype=d)),
                          Shape(one, 8.0 * one, 0.5 * (60.0 - end) * one, None, 0.5 * one),
                          GlobalDeformation(0 * one, 0 * one, -14.0 * one, 14.0 * one), None)
        out = ArticulatedTracker._measure_free_end(near, pts, -1, torch.tensor([0.0, 60.0], dtype=d))
        assert (out is not near) == moved, end
        if moved:
            assert float(out.half_length()[0]) == pytest.approx(60.0, abs=1e-6)


def test_robust_joint_ignores_a_bad_frame_and_unseen_frames():
    from torch_artseg.geometry.rotations import angle_to_matrix
    from torch_artseg.segmentation.joints import solve_joint, solve_joint_robust
    d = torch.float64
    T = 12
    ang = torch.linspace(0.0, 0.8, T, dtype=d)
    R0 = torch.eye(2, dtype=d).expand(T, 2, 2)
    c0 = torch.zeros(T, 2, dtype=d)
    joint = torch.tensor([30.0, 5.0], dtype=d)  # world, part 0 is fixed: p0 = joint
    p1 = torch.tensor([0.0, -25.0], dtype=d)
    R1 = angle_to_matrix(ang)
    c1 = joint - (R1 @ p1)
    c1_bad = c1.clone()
    c1_bad[5] += torch.tensor([15.0, -10.0], dtype=d)  # a badly fitted frame
    noise = torch.eye(2, dtype=d) * 1.0
    rob = solve_joint_robust(R0, c0, R1, c1_bad, noise=noise)
    sol = rob.estimate
    assert float((sol.p0 - joint).norm()) < 0.5 and float(sol.residual) < 0.25 * 10.0
    assert float(rob.weights[5]) < 0.05 and float(rob.weights[torch.arange(T) != 5].min()) > 0.5
    plain = solve_joint(R0, c0, R1, c1_bad)
    assert float((plain.p0 - joint).norm()) > float((sol.p0 - joint).norm())
    # the same frame flagged as unseen (a coasting part) is left out exactly
    seen = torch.ones(T, dtype=torch.bool)
    seen[5] = False
    rob2 = solve_joint_robust(R0, c0, R1, c1_bad, noise=noise, mask=seen)
    torch.testing.assert_close(rob2.estimate.p0, joint, atol=1e-6, rtol=0)
    assert float(rob2.estimate.residual) < 1e-6 and float(rob2.weights[5]) == 0.0




def test_three_link_finger_parts_and_both_joints():
    # the middle link has no free end: only its joints locate it along its axis
    from torch_artseg.data import finger_3link
    seq = finger_3link(seed=3, frames=60)
    tr, states = _run(seq, 60)
    assert len(tr.parts) == 3 and len(tr.splits) == 2
    errs = {}
    for s in states:
        for j, x in s.joints:
            d = np.linalg.norm(seq.joints[s.frame] - x.numpy(), axis=-1)
            errs.setdefault(j.id, []).append(d)
    assert len(errs) == 2, "both joints must be established"
    # each found joint matches a different true joint, within 2.5 px median
    meds = {jid: np.median(np.stack(v), axis=0) for jid, v in errs.items()}
    best = {jid: int(np.argmin(m)) for jid, m in meds.items()}
    assert sorted(best.values()) == [0, 1]
    assert all(float(meds[jid][k]) < 2.5 for jid, k in best.items())


def test_four_link_chain_parts_and_joints():
    """Each new part is monitored again (DESIGN.md §3), so a 4-link chain ends in 4 parts:
    three splits, three joints, each matching a different true joint within 2.5 px median
    (two middle links, located along their axes only by their joints)."""
    from torch_artseg.data import random_chain
    seq = random_chain(4, seed=1)
    tr, states = _run(seq, seq.n_frames)
    assert len(tr.parts) == 4 and len(tr.splits) == 3
    errs = {}
    for s in states:
        for j, x in s.joints:
            errs.setdefault(j.id, []).append(np.linalg.norm(seq.joints[s.frame] - x.numpy(), axis=-1))
    assert len(errs) == 3, "all three joints must be established"
    meds = {jid: np.median(np.stack(v), axis=0) for jid, v in errs.items()}
    best = {jid: int(np.argmin(m)) for jid, m in meds.items()}
    assert sorted(best.values()) == [0, 1, 2]
    assert all(float(meds[jid][k]) < 2.5 for jid, k in best.items()), meds


def test_joint_noise_is_axial_for_a_middle_link():
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    one = torch.ones(1, dtype=d)

    def params(x):
        return PartParams(Pose(torch.tensor([[x, 0.0]], dtype=d), torch.zeros(1, dtype=d)),
                          Shape(one * 10.0, one, one * 4.0, None, one),
                          GlobalDeformation(0 * one, 0 * one, -one, one), None)

    tr = ArticulatedTracker()
    tr.parts = [Part(1, None, 0, params(0.0)), Part(2, None, 0, params(80.0)), Part(3, None, 0, params(160.0))]
    z = torch.zeros(2, dtype=d)
    tr.joints = [Joint(1, 1, 2, 0, z, z), Joint(2, 2, 3, 0, z, z)]
    R = torch.eye(2, dtype=d).expand(4, 2, 2)
    noise, prec, hw = tr._joint_noise(tr.joints[0], R, R)
    o = tr.options
    # part 1 has a free end: isotropic; part 2 is a middle link: uncertain along its axis (y)
    torch.testing.assert_close(noise[0, 0, 0], torch.tensor(2 * (o.joint_noise * 10.0) ** 2, dtype=d))
    torch.testing.assert_close(noise[0, 1, 1],
                               torch.tensor((o.joint_noise * 10.0) ** 2 + (o.joint_axial_noise * 10.0) ** 2, dtype=d))
    assert hw == 10.0 and float(prec[0, 0]) == float(prec[2, 2]) > 0 and float(prec[1, 1]) == 0.0


def test_near_gap_marks_the_points_next_to_a_gap():
    t = torch.linspace(0, 2 * np.pi, 201, dtype=torch.float64)[:-1]
    ring = torch.stack([50 * torch.cos(t), 20 * torch.sin(t)], -1)
    assert ArticulatedTracker._near_gap(ring) is None  # a whole contour has no gap
    cut = torch.cat([ring[:80], ring[120:]])  # 40 points hidden
    near = ArticulatedTracker._near_gap(cut)(3.0)
    assert bool(near[79]) and bool(near[80]) and not bool(near[40]) and not bool(near[0])
    # points on the image border count as a gap: their neighbours' turning is the picture's
    border = torch.zeros(200, dtype=torch.bool)
    border[100:110] = True
    near = ArticulatedTracker._near_gap(ring, border)(3.0)
    assert bool(near[99:111].all()) and not bool(near[:90].any()) and not bool(near[120:].any())
    assert ArticulatedTracker._near_gap(ring, torch.zeros(200, dtype=torch.bool)) is None
    tr = ArticulatedTracker()
    with pytest.raises(ValueError, match="border"):
        tr.step(ring, border=border[:10])
    with pytest.raises(TypeError, match="bool"):
        tr.step(ring, border=border.double())


def _straight_part(x, y):
    """float64 parameters of a straight part along y centred at ``(x, y)``: half-width 10,
    half-length 40, squareness 1."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    d = torch.float64
    one = torch.ones(1, dtype=d)
    return PartParams(Pose(torch.tensor([[x, y]], dtype=d), torch.zeros(1, dtype=d)),
                      Shape(one * 10.0, one, one * 4.0, None, one),
                      GlobalDeformation(0 * one, 0 * one, -one, one), None)


def test_a_coasting_part_stays_joined_to_its_seen_neighbour():
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    params = _straight_part
    tr = ArticulatedTracker()
    tr.parts = [Part(1, None, 0, params(0.0, 0.0)), Part(2, None, 0, params(3.0, 75.0))]  # part 2 drifted
    tr.joints = [Joint(1, 1, 2, 0, torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -40.0], dtype=d))]
    tr.parts[1].coasting = True
    before = tr.parts[1].params.pose.rotation.clone()
    tr._pin_coasting()
    j = tr.joints[0]
    torch.testing.assert_close(tr._joint_point(j, 1), tr._joint_point(j, 2))
    torch.testing.assert_close(tr.parts[1].params.pose.rotation, before)  # rotation kept
    torch.testing.assert_close(tr.parts[0].params.pose.translation, torch.zeros(1, 2, dtype=d))  # seen part untouched


def test_a_joint_corner_spans_the_wider_part():
    """The data ignored for kinks around a joint reach (kink_window + overlap) half-widths
    of the part plus the wider of the two half-widths: where a thin link meets a thick one,
    the thick link's outline turns up to its own half-width from the joint."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    one = torch.ones(1, dtype=d)

    def params(y, hw, hl):
        return PartParams(Pose(torch.tensor([[0.0, y]], dtype=d), torch.zeros(1, dtype=d)),
                          Shape(one, one * hw, one * hl, None, one * 0.5),
                          GlobalDeformation(0 * one, 0 * one, -0.35 * hl * one, 0.35 * hl * one), None)

    opts = TrackerOptions()
    k = opts.thresholds.kink_window + opts.overlap
    # a thick part (half-width 15) below y = 0 and a thin one (7) above, joined at the origin
    tr = ArticulatedTracker(options=opts)
    thick, thin = Part(1, None, 0, params(-40.0, 15.0, 40.0)), Part(2, None, 0, params(40.0, 7.0, 40.0))
    tr.parts = [thick, thin]
    tr.joints = [Joint(1, 1, 2, 0, torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -40.0], dtype=d))]
    r = torch.linspace(0.0, 60.0, 601, dtype=d)
    pts = torch.stack([torch.zeros_like(r), r], -1)  # data at distance r from the joint
    for part, reach in ((thin, k * 7.0 + 15.0), (thick, k * 15.0 + 15.0)):
        corner = tr._joint_corners(part, pts)
        assert bool(corner[r < reach - 1e-9].all()) and not bool(corner[r > reach + 1e-9].any())
    # equal widths: (kink_window + overlap + 1) half-widths; no joint: nothing is ignored
    tr.parts = [Part(1, None, 0, params(-40.0, 7.0, 40.0)), Part(2, None, 0, params(40.0, 7.0, 40.0))]
    corner = tr._joint_corners(tr.parts[0], pts)
    assert not bool(corner[r > (k + 1.0) * 7.0 + 1e-9].any()) and bool(corner[r < (k + 1.0) * 7.0 - 1e-9].all())
    tr.joints = []
    assert not bool(tr._joint_corners(tr.parts[0], pts).any())


def test_settling_frames_weigh_less_in_a_joint():
    """The first frames of a part after its split are poorer joint evidence: their noise is
    joint_settle_scale times larger (variance factor its square), then back to 1."""
    from torch_artseg.segmentation.tracker import TrackerOptions

    tr = ArticulatedTracker()
    s = tr._settle_scale([0, 4, 5, 9])
    assert s.tolist() == [9.0, 9.0, 1.0, 1.0]
    off = ArticulatedTracker(options=TrackerOptions(joint_settle_scale=1.0))
    assert off._settle_scale([0, 1, 2]).tolist() == [1.0, 1.0, 1.0]
    assert ArticulatedTracker(options=TrackerOptions(joint_settle_frames=0))._settle_scale([0]).tolist() == [1.0]


def test_frames_from_before_a_split_count_rotation_but_locate_nothing():
    """A joint not yet established when one of its parts splits keeps the parent's frames
    (``Joint.stale``): they count towards the relative rotation needed to establish it,
    but are left out of where it is (the parent's zone frame need not have moved rigidly
    with the child)."""
    from torch_artseg.geometry.rotations import angle_to_matrix
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    one = torch.ones(1, dtype=d)
    params = PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)),
                        Shape(one * 10.0, one, one * 4.0, None, one), GlobalDeformation(0 * one, 0 * one, -one, one),
                        None)
    tr = ArticulatedTracker()
    tr.parts = [Part(1, None, 0, params), Part(2, None, 0, params)]
    joint, p1 = torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -30.0], dtype=d)
    # 8 frames from before the split (joint 0 -> 21 degrees, part 1's frame 6 px off at
    # the joint, as a parent's bending zone would leave it), then 5 frames (21 -> 29 degrees)
    ang = torch.cat([torch.linspace(0.0, 0.37, 8, dtype=d), torch.linspace(0.37, 0.5, 5, dtype=d)])
    R1 = angle_to_matrix(ang)
    c1 = joint - (R1 @ p1)
    c0 = torch.zeros(13, 2, dtype=d)
    c0[:8, 0] = -6.0

    def joint_with(stale, n):
        j = Joint(1, 1, 2, 0, torch.zeros(2, dtype=d), torch.zeros(2, dtype=d), side_a=0, side_b=0)
        j.frames = [(torch.eye(2, dtype=d), c0[t], R1[t], c1[t]) for t in range(n)]
        j.seen, j.ages, j.stale = [True] * n, [10] * n, stale
        return j

    sol = tr._solve_history(joint_with(8, 13))
    assert sol is not None  # 29 degrees in all, 8 of them after the split
    torch.testing.assert_close(sol.p0, joint, atol=0.05, rtol=0)
    torch.testing.assert_close(sol.p1, p1, atol=0.05, rtol=0)
    kept = tr._solve_history(joint_with(0, 13))  # the old rule: every frame locates it
    assert kept is None or float((kept.p0 - joint).norm()) > 1.0
    assert tr._solve_history(joint_with(8, 10)) is None  # fewer than 3 frames since the split
    assert tr._solve_history(joint_with(0, 5)) is None  # 14 degrees: too little rotation


def test_a_part_over_links_of_unequal_width_keeps_rounded_ends():
    # a straight chain of a thin, a wide and a thin link: one superellipse over it fits
    # best as a pointed (eps > 1) shape whose ends overshoot the data, and the new parts
    # of its first split would inherit those ends; the tracker keeps eps <= 1
    lengths, radii = [70.0, 84.0, 52.0], [[8.0, 8.0], [14.0, 14.0], [8.0, 8.0]]
    seq = render_chain(lengths=lengths, radii=radii, joint_angles=np.zeros((1, 2)), base_xy=(40.0, 120.0),
                       seed=0, name="thin_wide_thin")
    s = Segmenter().segment(seq.frames[0])
    pts = torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5))
    extent = 0.5 * sum(lengths) + 8.0  # half the object's length, tip to tip
    halves = {}
    for bound in (1.0, 2.0):
        tr = ArticulatedTracker(options=TrackerOptions(max_squareness=bound))
        for _ in range(3):
            tr.step(pts)
        p = tr.parts[0].params
        assert float(p.shape.eps[0]) <= bound + 1e-12
        halves[bound] = float(p.half_length()[0])
    # the rounded model's ends stay near the tips (within a thin link's half-width);
    # the pointed one overshoots them by more than a wide link's half-width
    assert abs(halves[1.0] - extent) < 8.0
    assert halves[2.0] - extent > 14.0


def _link_match(seq, t, params):
    """For each part: (distance of its centre to the nearest true link's axis segment,
    angle between the part's axis and that link, in degrees)."""
    V = seq.link_axes[t]
    out = []
    for i in range(params.pose.translation.shape[0]):
        c = params.pose.translation[i].numpy()
        ang = float(params.pose.rotation[i])
        axis = np.array([-np.sin(ang), np.cos(ang)])
        best = None
        for k in range(V.shape[0] - 1):
            a, b = V[k], V[k + 1]
            u = (b - a) / np.linalg.norm(b - a)
            s = np.clip((c - a) @ u, 0.0, np.linalg.norm(b - a))
            d = float(np.linalg.norm(c - (a + s * u)))
            dang = float(np.degrees(np.arccos(min(1.0, abs(axis @ u)))))
            if best is None or d < best[0]:
                best = (d, dang, k)
        out.append(best)
    return out


@pytest.fixture(scope="module")
def arm_contours():
    seq = robot_arm_2link(seed=0, frames=48)
    seg = Segmenter()
    pts = []
    for t in range(48):
        s = seg.segment(seq.frames[t])
        pts.append(torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5)))
    return seq, pts


@pytest.mark.parametrize("occluded", [False, True])
@pytest.mark.parametrize("reacquire", [True, False])
def test_a_lost_part_is_reacquired(reacquire, occluded, arm_contours):
    # a part whose data slid onto its neighbour (as behind an occluder) is turned about its
    # joint back onto the contour that no part explains; without that it stays lost. Also
    # in frames the caller knows to be occluded (what the occluder leaves of a link)
    seq, pts = arm_contours
    opts = TrackerOptions() if reacquire else TrackerOptions(reacquire_fraction=None)
    tr = ArticulatedTracker(options=opts)
    for t in range(40):
        tr.step(pts[t])
    assert len(tr.parts) == 2 and tr.joints
    a, b = tr.parts
    b.params = b.params._replace(pose=a.params.pose)  # lost: on top of the other part
    b.pose_filter = None
    for t in range(40, 48):
        st = tr.step(pts[t], occluded=occluded)
    match = _link_match(seq, 47, st.params)
    links = {k for _, _, k in match}
    ok = len(links) == 2 and all(d < 10.0 and dang < 15.0 for d, dang, _ in match)
    assert ok == reacquire, match


@pytest.mark.parametrize("support", [None, 0.9])
def test_an_occluded_frame_sees_the_joints_of_parts_clear_of_the_occluder(support, arm_contours):
    """``joint_clear_support``: in a frame known to be occluded, a joint whose two parts
    keep their data and lie away from the contour's gaps counts as seen; a part next to
    a gap (where the occluder's edges were cut out) is not clear; None: no joint of an
    occluded frame is seen."""
    _, pts = arm_contours
    tr = ArticulatedTracker(options=TrackerOptions(joint_clear_support=support))
    for t in range(40):
        st = tr.step(pts[t])
    assert len(tr.parts) == 2 and len(tr.joints) == 1
    a, b = tr.parts
    j = tr.joints[0]
    st = tr.step(pts[40], occluded=True)  # an occluder elsewhere in the picture: no gap
    assert j.seen[-1] == (support is not None)
    clear = tr._clear_of_occluder(pts[40].to(torch.float64), st.weights)
    assert clear == ({a.id, b.id} if support is not None else set())
    # cut 12 points out of the middle of part a's data: a gap there
    st = tr.step(pts[41])
    w = st.weights
    mine = torch.nonzero((w[0] >= 0.5) & (w[1] < 0.1)).flatten()
    cut = mine[len(mine) // 2 - 6: len(mine) // 2 + 6]
    keep = torch.ones(pts[41].shape[0], dtype=torch.bool)
    keep[cut] = False
    clear = tr._clear_of_occluder(pts[41][keep].to(torch.float64), w[:, keep])
    assert clear == ({b.id} if support is not None else set())
    tr.step(pts[42][: pts[42].shape[0] // 2], occluded=True)  # half the contour hidden
    assert not j.seen[-1]
    with pytest.raises(ValueError, match="joint_clear_support"):
        TrackerOptions(joint_clear_support=1.5)
    with pytest.raises(ValueError, match="joint_clear_support"):
        TrackerOptions(joint_clear_support=float("nan"))


@pytest.mark.parametrize("frames", [1, 2, 3])
def test_a_kink_must_persist_for_kink_frames(frames):
    """A kink counts once it was seen in ``kink_frames`` consecutive monitored frames at the
    same place (within 1.5 half-widths along the axis); a frame without it, or one with it
    elsewhere, starts the count again."""
    import math

    from torch_artseg.segmentation.criteria import evaluate_split
    from torch_artseg.segmentation.tracker import Part

    d = torch.float64
    hw = 8.0
    my = torch.linspace(-60.0, 60.0, 121, dtype=d)

    def frame(at):  # a profile with one 20-degree kink at model y = at (None: no kink)
        prof = torch.full_like(my, math.radians(2.0))
        if at is not None:
            prof[(my - at).abs() <= 1.0] = math.radians(20.0)
        turning = float(prof.max())
        rep = evaluate_split(rms=1.0, baseline=0.5, theta_history=[0.0, 0.1, 0.2, 0.3], half_width=hw,
                             turning=turning, kink_y=float(at) if at is not None else float("nan"))
        return prof, rep

    tr = ArticulatedTracker(options=TrackerOptions(kink_frames=frames))
    part = Part(1, None, 0, None)
    seen = []
    for i, at in enumerate([10.0, 12.0, 9.0, 30.0, 31.0, None, 30.0, 30.0, 30.0]):
        prof, rep = frame(at)
        seen.append(tr._kink_persists(part, prof, my, rep, hw))
        assert len(part.kinks) == min(i + 1, max(frames - 1, 1))  # only what is looked back at
    # runs of the same kink: frames 0-2 at y ~ 10 (within 1.5 hw = 12), 3-4 at y ~ 30, then
    # a frame without kink, then 6-8 at y = 30
    expect = {1: [True] * 9,  # nothing to look back at (the frame's own kink decides)
              2: [False, True, True, False, True, False, False, True, True],
              3: [False, False, True, False, False, False, False, False, True]}[frames]
    assert seen == expect


def test_kink_frames_must_be_a_positive_integer():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="kink_frames"):
            TrackerOptions(kink_frames=bad)


def test_parts_born_of_a_split_bend_less_easily():
    """The bending energy ``0.5 k n (L theta)^2`` of a part born of a split uses
    ``child_bending_stiffness``, the first part ``bending_stiffness``; in an occluded frame
    both use ``bending_stiffness``."""
    from torch_artseg.models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Part
    d = torch.float64
    one = torch.ones(2, dtype=d)
    params = PartParams(Pose(torch.zeros(2, 2, dtype=d), torch.zeros(2, dtype=d)),
                        Shape(one, one * 8.0, one * 40.0, None, one),
                        GlobalDeformation(0 * one, 0.01 * one, -10.0 * one, 10.0 * one), None)
    n = torch.tensor([50.0, 30.0], dtype=d)
    theta, L = 0.01 * 20.0, 40.0
    for kb, kc in ((0.002, 0.008), (0.002, 0.002), (0.001, 0.0)):
        tr = ArticulatedTracker(options=TrackerOptions(bending_stiffness=kb, child_bending_stiffness=kc))
        tr.parts = [Part(1, None, 0, params), Part(2, 1, 0, params)]
        e = tr._prior_energy([1, 2], n)(PartModel.from_params(params, n_nodes=None))
        expected = 0.5 * torch.tensor([kb, kc], dtype=d) * n * (L * theta) ** 2
        torch.testing.assert_close(e, expected)
        # in a frame known to be occluded a hidden joint can be neither seen nor split at:
        # every part bends as easily as the first
        e = tr._prior_energy([1, 2], n, occluded=True)(PartModel.from_params(params, n_nodes=None))
        torch.testing.assert_close(e, 0.5 * kb * n * (L * theta) ** 2)
    for name in ("bending_stiffness", "child_bending_stiffness"):
        for bad in (-0.001, float("nan"), True):
            with pytest.raises(ValueError, match=name):
                TrackerOptions(**{name: bad})


def test_measure_width_takes_both_sides_of_an_offset_axis():
    """A new part's axis (a chord of its parent's bent centreline) may run off its link's
    middle: the half-width is half the distance between the two sides, not the median
    distance of both sides' data to the axis (which the nearer side pulls down)."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    d = torch.float64
    ys = torch.linspace(-60.0, 60.0, 121, dtype=d)
    r = 13.0
    one = torch.ones(1, dtype=d)
    for offset in (0.0, 3.0, -5.0):
        # a bar of half-width 13 along y; the new part's axis runs `offset` px beside its middle
        pts = torch.cat([torch.stack([torch.full_like(ys, r - offset), ys], -1),
                         torch.stack([torch.full_like(ys, -r - offset), ys], -1)])
        child = PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)),
                           Shape(one, 10.0 * one, 60.0 * one, None, 0.5 * one),
                           GlobalDeformation(0 * one, 0 * one, -14.0 * one, 14.0 * one), None)
        out = ArticulatedTracker._measure_width(child, pts)
        assert float(out.half_width()[0]) == pytest.approx(r, abs=1e-6), offset
    # data on one side only: the median distance to the axis
    pts = torch.stack([torch.full_like(ys, 11.0), ys], -1)
    out = ArticulatedTracker._measure_width(child, pts)
    assert float(out.half_width()[0]) == pytest.approx(11.0, abs=1e-6)
    # the width stays within [0.5, 1.5] of the parent's
    far = torch.cat([torch.stack([torch.full_like(ys, 19.0), ys], -1), torch.stack([torch.full_like(ys, -19.0), ys], -1)])
    out = ArticulatedTracker._measure_width(child, far)
    assert float(out.half_width()[0]) == pytest.approx(15.0, abs=1e-6)


def test_shape_and_section_frames_must_be_integers():
    for name in ("shape_frames", "section_frames"):
        for bad in (-1, 1.5, True, None):
            with pytest.raises(ValueError, match=name):
                TrackerOptions(**{name: bad})


@pytest.mark.parametrize("section", [0, 3])
def test_section_frames_adapt_a_new_parts_cross_section_then_hold_it(section):
    """A part born of a split keeps its length; its half-width and squareness follow the
    data during its first ``section_frames`` frames only (none by default)."""
    seq = robot_arm_2link(seed=0, frames=30)
    seg, tr = Segmenter(), ArticulatedTracker(options=TrackerOptions(section_frames=section))
    history = {}  # part id -> [(a1, a2, eps)] per frame
    for t in range(30):
        s = seg.segment(seq.frames[t])
        st = tr.step(torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5)))
        for k, p in enumerate(st.parts):
            history.setdefault(p.id, []).append(tuple(float(v[k]) for v in (st.params.shape.a1, st.params.shape.a2,
                                                                              st.params.shape.eps)))
    assert tr.splits, "the arm did not split"
    born = [pid for pid in history if pid not in (1,)]
    assert born
    for pid in born:
        h = np.array(history[pid])  # rows: frames since the split (the split frame first)
        assert len(h) > section + 3
        np.testing.assert_allclose(h[:, 1], h[0, 1], rtol=0, atol=1e-12)  # the length is held
        # after its first `section` fits the cross-section no longer changes
        np.testing.assert_allclose(h[section + 1:, [0, 2]], np.broadcast_to(h[section, [0, 2]], h[section + 1:, [0, 2]].shape),
                                   rtol=0, atol=1e-12)
        if section:
            assert np.abs(h[1:section + 1, [0, 2]] - h[0, [0, 2]]).max() > 1e-6  # it did adapt


def test_section_guard_holds_a_cross_section_whose_fit_got_worse():
    """A new part still adapting its cross-section whose error of fit grows by more than
    ``section_guard`` times in a frame holds it for good (the frame is fitted again)."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Part
    d = torch.float64
    one = torch.ones(1, dtype=d)
    params = PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)), Shape(one, 8 * one, 40 * one, None, one),
                        GlobalDeformation(0 * one, 0 * one, -10 * one, 10 * one), None)
    tr = ArticulatedTracker(options=TrackerOptions(section_frames=5, section_guard=1.5))
    root, young, old = Part(1, None, 0, params), Part(2, 1, 0, params), Part(3, 1, 0, params)
    root.rms_history, young.rms_history, old.rms_history = [1.0], [1.0, 1.0], [1.0] * 6
    tr.parts = [root, young, old]
    # within the bound: nothing held
    assert not tr._guard_sections([1, 2, 3], torch.tensor([9.0, 1.4, 9.0], dtype=d))
    assert not young.section_held
    # the young part's error grew by more than 1.5 times: held; the first part and a part
    # past its section_frames are not concerned
    assert tr._guard_sections([1, 2, 3], torch.tensor([9.0, 1.6, 9.0], dtype=d))
    assert young.section_held and not root.section_held and not old.section_held
    assert not tr._guard_sections([1, 2, 3], torch.tensor([9.0, 9.0, 9.0], dtype=d))  # held once
    off = ArticulatedTracker(options=TrackerOptions(section_frames=5, section_guard=None))
    for bad in (1.0, 0.5, True, float("nan")):
        with pytest.raises(ValueError, match="section_guard"):
            TrackerOptions(section_guard=bad)
    assert off.options.section_guard is None


def test_joint_position_trusts_a_middle_link_little_along_its_axis():
    """The reported joint combines the two parts' points by their covariances: a middle
    link (both ends joints) is located along its axis only by its joints, so there its
    point counts for little; across, and between two parts of one joint, it is the mean."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    one = torch.ones(1, dtype=d)

    def part(pid, xy):
        return Part(pid, 1, 0, PartParams(Pose(torch.tensor([xy], dtype=d), torch.zeros(1, dtype=d)),
                                          Shape(one, 8 * one, 40 * one, None, 0.5 * one),
                                          GlobalDeformation(0 * one, 0 * one, -10 * one, 10 * one), None))
    o = TrackerOptions()
    tr = ArticulatedTracker(options=o)
    tr.parts = [part(2, [0.0, 0.0]), part(3, [0.0, 80.0]), part(4, [0.0, -80.0])]
    # part 2 carries the joint at (0, 40), part 3 at (1, 44) (model frames = world frames here)
    j = Joint(1, 2, 3, 0, torch.tensor([0.0, 40.0], dtype=d), torch.tensor([1.0, -36.0], dtype=d))
    other = Joint(2, 4, 2, 0, torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -40.0], dtype=d))
    tr.joints = [j]
    torch.testing.assert_close(tr.joint_position(j), torch.tensor([0.5, 42.0], dtype=d))  # two leaves: the midpoint
    tr.joints = [j, other]  # part 2 is now a middle link
    x = tr.joint_position(j)
    lat, ax = o.joint_noise * 8.0, o.joint_axial_noise * 8.0
    y = (40.0 / ax ** 2 + 44.0 / lat ** 2) / (1 / ax ** 2 + 1 / lat ** 2)
    torch.testing.assert_close(x, torch.tensor([0.5, y], dtype=d))
    assert y > 43.9


def test_zone_margins_keep_bends_away_from_joint_ends():
    """Each end of a part that is a joint keeps its bending zone ``2 w + k w_n`` away
    (``w_n`` the neighbour's half-width, ``k = joint_zone_margin``), established or not;
    a free end keeps only the model's own margin; None: no margins. The fitted model
    carries them, so its projection keeps the zone there."""
    from torch_artseg.models.part import GlobalDeformation, PartModel, PartParams, Pose, Shape
    from torch_artseg.models.part import cat_params
    from torch_artseg.segmentation.tracker import Joint, Part
    d = torch.float64
    one = torch.ones(1, dtype=d)

    def part(pid, w):
        return Part(pid, 1, 0, PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)),
                                          Shape(one, w * one, 60 * one, None, 0.5 * one),
                                          GlobalDeformation(0 * one, 0.01 * one, -55 * one, -45 * one), None))
    widths = {2: 14.0, 4: 9.0, 5: 10.0}
    for k in (1.0, 0.5):
        tr = ArticulatedTracker(options=TrackerOptions(joint_zone_margin=k))
        tr.parts = [part(pid, w) for pid, w in widths.items()]
        # 2 (+y end) -- 4 (-y end), established; 4 (+y end) -- 5 (-y end), not yet
        j1 = Joint(1, 2, 4, 0, torch.zeros(2, dtype=d), torch.zeros(2, dtype=d), established_frame=0)
        j2 = Joint(2, 4, 5, 0, torch.zeros(2, dtype=d), torch.zeros(2, dtype=d))
        tr.joints = [j1, j2]
        ids = [2, 4, 5]
        params = cat_params([tr.part(i).params for i in ids])
        got = tr._zone_margins(ids, params)
        want = torch.tensor([[0.0, 28 + 9 * k], [18 + 14 * k, 18 + 10 * k], [20 + 9 * k, 0.0]], dtype=d)
        torch.testing.assert_close(got, want)
        # a neighbour outside the fitted batch still counts
        torch.testing.assert_close(tr._zone_margins([5], tr.part(5).params), want[2:])
        model = PartModel.from_params(params, n_nodes=None).set_zone_margin(got)
        model.project_()
        L = 60.0
        b1, b2 = model.b1.detach(), model.b2.detach()
        assert float(b1[1]) >= -L + float(want[1, 0]) - 1e-9  # part 4's zone off both joint ends
        assert float(b2[1]) <= L - float(want[1, 1]) + 1e-9
        assert float(b1[2]) >= -L + float(want[2, 0]) - 1e-9
    tr = ArticulatedTracker(options=TrackerOptions(joint_zone_margin=None))
    tr.parts, tr.joints = [part(2, 14.0), part(4, 9.0)], [j1]
    assert tr._zone_margins([2, 4], cat_params([tr.part(2).params, tr.part(4).params])) is None
    assert ArticulatedTracker()._zone_margins([2], part(2, 14.0).params) is None  # no joints
    for bad in (-1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="joint_zone_margin"):
            TrackerOptions(joint_zone_margin=bad)


@pytest.mark.parametrize("hold, margin", [(True, 1.5), (True, None), (False, None)])
def test_an_occluded_part_is_held_at_its_split_before_its_joint_is_established(hold, margin, arm_contours):
    # behind an occluder that hides the far 65 % of the lower link right after the split,
    # before the joint has turned enough to be established: the split's kink holds the
    # lower part at the joint; without it the part slides along its axis onto its neighbour
    # (the hold is shown alone, without joint_zone_margin, which by itself keeps the part
    # straight at the joint and so reduces the slide: 5.5 px instead of 6 and more)
    seq, pts = arm_contours
    tr = ArticulatedTracker(options=TrackerOptions(hold_unestablished=hold, swing_coasting=hold,
                                                   joint_zone_margin=margin))
    split, worst = None, 0.0
    for t in range(40):
        p = pts[t].numpy()
        hidden = split is not None and t <= split + 14
        if hidden:
            V = seq.link_axes[t]
            tip = np.linalg.norm(p - V[2], axis=1)
            p = p[(tip > 0.65 * np.linalg.norm(V[2] - V[1])) | (np.linalg.norm(p - V[0], axis=1) < tip)]
        st = tr.step(torch.from_numpy(p), occluded=hidden)
        if split is None and st.split is not None:
            split = t
            assert not tr.joints[0].established
        elif hidden:
            V = seq.link_axes[t]
            c = st.params.pose.translation.numpy()
            worst = max(worst, float(np.linalg.norm(c - 0.5 * (V[1] + V[2]), axis=1).min()))
    assert split is not None
    assert (worst < 6.0) == hold, worst


@pytest.mark.parametrize("swing", [True, False])
def test_a_coasting_part_turns_with_what_it_sees_of_itself(swing, arm_contours):
    # the far 60 % of the lower link hidden (it coasts: coast_fraction 0.6) while the arm
    # turns back (frames played backwards, two at a time): the prediction goes on forwards,
    # the joined part follows what is left of its link
    seq, pts = arm_contours
    tr = ArticulatedTracker(options=TrackerOptions(swing_coasting=swing, coast_fraction=0.6))
    for t in range(44):
        tr.step(pts[t])
    assert len(tr.parts) == 2 and tr.joints[0].established
    errors = []
    for t in range(43, 28, -2):
        p = pts[t].numpy()
        V = seq.link_axes[t]
        tip = np.linalg.norm(p - V[2], axis=1)
        p = p[(tip > 0.6 * np.linalg.norm(V[2] - V[1])) | (np.linalg.norm(p - V[0], axis=1) < tip)]
        st = tr.step(torch.from_numpy(p), occluded=True)
        c = st.params.pose.translation.numpy()
        i = int(np.argmin(np.linalg.norm(c - 0.5 * (V[1] + V[2]), axis=1)))
        assert tr.parts[i].coasting
        d = V[2] - V[1]
        err = (float(st.params.pose.rotation[i]) - np.arctan2(-d[0], d[1]) + np.pi / 2) % np.pi - np.pi / 2
        errors.append(abs(np.degrees(err)))
    assert (max(errors) < 3.0) == swing and (max(errors) > 8.0) != swing, errors


def _bend_then_hold(frames, *, stop):
    """A 2-link arm that bends at 1.5 degrees a frame from frame 5 until ``stop`` degrees,
    then holds still."""
    t = np.arange(frames, dtype=np.float64)
    a = np.radians(np.minimum(1.5 * np.clip(t - 5.0, 0.0, None), stop))
    return render_chain(lengths=[90.0, 80.0], radii=[12.0, 10.0], joint_angles=a[:, None],
                        base_xy=(70.0, 150.0), base_angle=-0.4, seed=5)


def _track(seq, frames, **options):
    """The tracker (with ``options``) run on the sub-pixel outlines of ``frames`` frames:
    ``(tracker, states)``."""
    seg, tr = Segmenter(), ArticulatedTracker(options=TrackerOptions(**options))
    states = []
    for t in range(frames):
        s = seg.segment(seq.frames[t])
        states.append(tr.step(torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5))))
    return tr, states


def _still_run(seq, frames, **options):
    tr, states = _track(seq, frames, **options)
    errs = [float(np.linalg.norm(x.numpy() - seq.joints[st.frame, 0])) for st in states for _, x in st.joints]
    return tr, errs


@pytest.mark.parametrize("still", [10, None])
@pytest.mark.parametrize("stop", [16.0, 30.0])
def test_a_joint_whose_parts_stop_turning_is_established(still, stop):
    """A bend that stops soon after its split (at 12 degrees) turns the parts by less than
    joint_min_rotation. Once they have held still for joint_still_frames frames the joint
    is established: from the motion when they turned joint_still_motion (the 30 degree
    bend: 18 degrees after the split), else with the split's kink as prior (16 degrees);
    without the rule it never is."""
    tr, errs = _still_run(_bend_then_hold(50, stop=stop), 50, joint_still_frames=still)
    assert len(tr.parts) == 2 and len(tr.joints) == 1
    if still is None:
        assert not tr.joints[0].established
    else:
        assert tr.joints[0].established and len(errs) >= 10
        assert float(np.median(errs)) < (1.0 if stop == 30.0 else 3.0)


@pytest.mark.parametrize("motion,crossing", [(math.radians(6.0), None), (None, None), (None, 0.1)])
def test_a_still_joint_that_turned_is_located_by_its_motion(motion, crossing):
    """A 27 degree bend that stops: 15 degrees after the split, less than
    joint_min_rotation, but enough for eq. (8) to place the joint better than the split's
    kink does (a single frame's corner: about 1.6 px off here). Established at the kink,
    the joint is also brought back by where the parts' axes cross (``joint_crossing``,
    on by default: 0.3 px)."""
    tr, errs = _still_run(_bend_then_hold(50, stop=27.0), 50, joint_still_motion=motion, joint_crossing=crossing)
    assert tr.joints[0].established
    med = float(np.median(errs))
    assert med < 0.6 if (motion is not None or crossing is not None) else med > 1.0


def test_rotation_spread_is_the_range_of_the_relative_turn():
    """A joint that bends 18 degrees one way and then 27 back has turned through 27 degrees
    (the conditioning of eq. 8 is in the range of rotations it saw), not 18."""
    deg = torch.tensor([0.0, 10.0, 18.0, 5.0, -9.0], dtype=torch.float64)
    R0 = angle_to_matrix(torch.full_like(deg, 0.3))
    R1 = angle_to_matrix(0.3 + torch.deg2rad(deg))
    assert math.degrees(_rotation_spread(R0, R1)) == pytest.approx(27.0)
    assert math.degrees(_rotation_spread(R0[:3], R1[:3])) == pytest.approx(18.0)
    mask = torch.tensor([True, True, True, False, False])
    assert math.degrees(_rotation_spread(R0, R1, mask)) == pytest.approx(18.0)


def test_joint_still_options_are_checked():
    with pytest.raises(ValueError, match="joint_still_frames"):
        TrackerOptions(joint_still_frames=2)
    with pytest.raises(ValueError, match="joint_still_rotation"):
        TrackerOptions(joint_still_rotation=0.0)
    with pytest.raises(ValueError, match="joint_still_motion"):
        TrackerOptions(joint_still_motion=-0.1)


@pytest.mark.parametrize("misfit", [True, False])
def test_a_part_whose_shape_falls_behind_keeps_its_contour(misfit, monkeypatch):
    """A lone part over a 3-link chain bending into a Z, not allowed to split (as while an
    occluder hides it): its one bend cannot follow, it fits to several px. The gate allows
    for that misfit (gate_misfit) and the part keeps its contour and stays on the object;
    without it the part gates out its own data, a tenth of it or more for 10 frames and more
    (on this silhouette it then follows what is left, off the object; with the chain's dark
    rim fitted, ``Segmenter(dark_rim_in_mask=True)``, it stays nearer)."""
    t = np.arange(45.0)
    a = np.radians(np.minimum(3.0 * np.clip(t - 5, 0, None), 65))
    seq = render_chain(lengths=[59, 82, 79], radii=[[12.5, 9.5], [7.5, 10.7], [11.1, 7.7]],
                       joint_angles=np.stack([-a, 1.1 * a], -1), base_xy=(60.0, 80.0), base_angle=0.5, seed=3)
    gate, acc = ArticulatedTracker._gate, []

    def spy(self, *args, **kwargs):
        out = gate(self, *args, **kwargs)
        if out is not None:
            acc.append(float(out.float().mean()))
        return out

    monkeypatch.setattr(ArticulatedTracker, "_gate", spy)
    seg, tr = Segmenter(), ArticulatedTracker(options=TrackerOptions(gate_misfit=misfit))
    far = 0.0
    for k in range(45):
        s = seg.segment(seq.frames[k])
        tr.step(torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5)), allow_split=False,
                occluded=False)
        ys, xs = np.nonzero(seq.labels[k])
        far = max(far, float(np.linalg.norm(tr.parts[0].params.pose.translation[0].numpy()
                                            - [xs.mean(), ys.mean()])))
    if misfit:
        assert min(acc) > 0.9 and far < 40.0
    else:
        assert sum(x < 0.9 for x in acc) >= 10


@pytest.mark.parametrize("misfit", [0.15, None])
def test_a_chain_bending_into_a_z_splits(misfit):
    """A 3-link chain whose joints bend by -22 and +23 degrees: one part fits the Z with a
    bend that cancels, under criterion 2's bend_angle, however badly it fits. With
    SplitThresholds.misfit_error its error of fit stands for the bend, and the chain gets
    its three parts and two joints; without it, it stays one part."""
    u = _ramp(50, 10, 25)
    q = np.stack([np.radians(-22) * u, np.radians(23) * u], -1)
    seq = render_chain(lengths=[75.0, 80.0, 70.0], radii=[11.0, 10.0, 10.0], joint_angles=q,
                       base_xy=(40.0, 100.0), base_angle=0.1, seed=4)
    tr, states = _track(seq, 50, thresholds=SplitThresholds(misfit_error=misfit))
    st = states[-1]
    if misfit is None:
        assert len(tr.parts) == 1
    else:
        assert len(tr.parts) == 3 and len(st.joints) == 2
        err = [float(np.linalg.norm(x.numpy() - seq.joints[49], axis=-1).min()) for _, x in st.joints]
        assert max(err) < 2.0


def test_a_long_z_whose_bending_zone_misses_both_joints_splits_in_time():
    """A 3-link chain of long thin links (100 px, radius 7) bending into a Z (-32 and +48
    degrees): the lone part's one bend cancels and its bending zone settles near an end,
    away from both joints, where criterion 3 found no kink while its error of fit grew to
    half a half-width and more; it split 10 frames after the bend reached 15 degrees. Once
    the error of fit is far beyond the baseline (``misfit_error``) the kink is looked for
    along the whole part: it splits within the 8 frames asked for, at a joint."""
    T = 40
    q = np.stack([np.radians(-41) * _ramp(T, 16, 33), np.radians(61) * _ramp(T, 18, 30)], -1)
    seq = render_chain(lengths=[100.0, 100.0, 100.0], radii=[7.0, 7.0, 7.0], joint_angles=q,
                       base_xy=(23.0, 205.0), base_angle=-0.57, seed=1)
    bend = int(seq.bend_frame(math.radians(15.0)).min())
    seg, tr = Segmenter(), ArticulatedTracker()
    split = None
    for t in range(T):
        s = seg.segment(seq.frames[t])
        tr.step(torch.from_numpy(extract_contour(s.mask, score=s.score, spacing=1.5)))
        if len(tr.parts) > 1:
            split = t
            break
    assert split is not None and split <= bend + 8
    # split at a joint: one part over one link, the other over two (round ends included)
    lengths = sorted(2 * float(p.params.half_length()[0]) for p in tr.parts)
    assert lengths[0] == pytest.approx(107.0, abs=15.0) and lengths[1] == pytest.approx(207.0, abs=20.0)


def test_the_kink_is_looked_for_along_the_whole_part_only_under_a_misfit_within_its_half_width():
    """Criterion 3's stretch of the major axis (``_kink_zone``): the part's bending zone,
    except while its error of fit is far beyond its baseline (``is_misfit``) and under its
    half-width, not in an occluded frame; then the whole part (a Z's cancelling bend leaves
    its zone anywhere). A part whose data lie beyond its half-width has slid off its link
    (a corner of what it overlaps split it into a stub) and keeps its zone."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Part
    d = torch.float64
    one = torch.ones(1, dtype=d)
    hw, hl = 8.0, 60.0
    params = PartParams(Pose(torch.zeros(1, 2, dtype=d), torch.zeros(1, dtype=d)),
                        Shape(one, hw * one, hl * one, None, 0.5 * one),
                        GlobalDeformation(0 * one, 1e-3 * one, -14.0 * one, 22.0 * one), None)
    tr = ArticulatedTracker()
    th = tr.options.thresholds
    settled = [0.5] * 12  # a baseline of 0.5 px
    bound = th.misfit_ratio * 0.5 + th.misfit_error * hw  # the misfit's threshold: 2.2 px
    assert bound < hw
    for rms, whole in ((0.6, False), (bound - 0.1, False), (bound + 0.1, True), (hw - 0.1, True),
                       (hw + 0.1, False), (2.0 * hw, False)):
        part = Part(1, None, 0, params, rms_history=settled + [rms])
        zone = tr._kink_zone(part)
        assert zone == ((-hl, hl) if whole else (-14.0, 22.0)), rms
        assert tr._kink_zone(part, occluded=True) == (-14.0, 22.0)
    # no misfit rule: always the zone; a part not yet fitted: its zone
    off = ArticulatedTracker(options=TrackerOptions(thresholds=SplitThresholds(misfit_error=None)))
    assert off._kink_zone(Part(1, None, 0, params, rms_history=settled + [hw - 0.1])) == (-14.0, 22.0)
    assert tr._kink_zone(Part(1, None, 0, params)) == (-14.0, 22.0)


def test_fit_rtol_is_the_fits_tolerance(monkeypatch):
    """The tracker's fits use ``fit_rtol`` as their convergence tolerance: a looser one
    stops them in fewer steps (the first frames of an arm)."""
    from torch_artseg.segmentation import tracker as T

    seq = robot_arm_2link(seed=0, frames=6)
    seg = Segmenter()
    contours = [torch.from_numpy(extract_contour(seg.segment(seq.frames[t]).mask, spacing=1.5)) for t in range(6)]
    steps = {}
    orig = T.fit_model

    def spy(*a, **k):
        res = orig(*a, **k)
        rtol = k["options"].rtol
        steps[rtol] = steps.get(rtol, 0) + int(res.iterations.max())
        return res

    monkeypatch.setattr(T, "fit_model", spy)
    for rtol in (1e-5, 1e-2):
        tr = ArticulatedTracker(options=TrackerOptions(fit_rtol=rtol))
        for pts in contours:
            tr.step(pts)
    assert set(steps) == {1e-5, 1e-2}
    assert steps[1e-2] < steps[1e-5]
    with pytest.raises(ValueError, match="fit_rtol"):
        TrackerOptions(fit_rtol=-1.0)


@pytest.mark.parametrize("angle,lengths,radius", [(40.0, (90.0, 80.0), 9.0), (45.0, (80.0, 80.0), 11.0)])
def test_a_still_chain_bent_from_the_first_frame_does_not_slide_while_alone(angle, lengths, radius):
    """The first part's first fit starts from the contour's moments, a guess whose
    difference from the fit is no motion: its pose filter starts still. (It used to start
    with that difference as its velocity: on a chain already bent when first seen, a
    straight ellipse through its centroid, the lone part then slid 36-38 px over 10
    frames of a still chain; one shrank to a line and lost its data.) While it is alone
    (at least its first 3 frames) it stays where it is, with the link's half-width and an
    error of fit that does not grow. It may then split at its bend, into the chain's two
    links (the first of these does from its fourth frame since session 29's floor on the
    fit's robust scale, which brings its first fit closer), and into nothing more."""
    a = np.full((10, 1), np.radians(angle))
    seq = render_chain(lengths=list(lengths), radii=[radius, radius], joint_angles=a, base_xy=(80.0, 150.0),
                       base_angle=-0.3, seed=3)
    tr, states = _track(seq, 10)
    alone = [s for s in states if len(s.parts) == 1]
    assert len(alone) >= 3 and all(s.split is None for s in alone)
    hw = float(alone[-1].params.half_width()[0])
    assert abs(hw - radius) < 0.1 * radius
    x = [s.params.pose.translation[0] for s in alone]
    assert float((x[-1] - x[0]).norm()) < 0.25 * hw
    rms = [float(s.rms[0]) for s in alone]
    assert max(rms[1:]) <= 1.1 * rms[0]
    assert len(tr.parts) in (1, 2)


@pytest.mark.parametrize("check", [60, None])
def test_an_elastic_rod_cut_by_the_image_border_stays_whole(check):
    """A rod bending smoothly while the image border cuts its base (held-out rod seed 3,
    its base 30 % out of the picture): the bending stiffness keeps the part under-bent
    (about 37 degrees for 48 fitted without it), its error of fit doubles and the
    contour's turning passes half its bend, so that all three criteria hold from frame
    45. Fitted again without the stiffness (and without the border's points), the part
    explains its data and its bend is smooth: no split. Without that check it splits.
    (With ``Segmenter(dark_rim_in_mask=True)``, which fits the rod's dark rim, its error of fit
    stays low enough that it does not split either way.)"""
    from torch_artseg.data import cut_at_base
    from torch_artseg.io import points_inside_image

    seq = cut_at_base(elastic_rod(seed=3, noise_sigma=4.0 / 255.0), 0.3)
    size = (seq.frames.shape[2], seq.frames.shape[1])
    seg, tr = Segmenter(), ArticulatedTracker(options=TrackerOptions(bend_check_iterations=check))
    for t in range(50):
        s = seg.segment(seq.frames[t])
        pts = extract_contour(s.mask, score=s.score, spacing=1.5)
        tr.step(torch.from_numpy(pts), border=torch.from_numpy(~points_inside_image(pts, size)))
    if check is None:
        assert tr.splits, "the check no longer matters here: the test needs another sequence"
    else:
        assert len(tr.parts) == 1 and not tr.splits


def test_bend_check_iterations_is_checked():
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="bend_check_iterations"):
            TrackerOptions(bend_check_iterations=bad)


def test_bend_check_skips_a_part_whose_baseline_is_a_misfit(monkeypatch):
    """The check before a split fits nothing for a part whose own baseline error is beyond
    ``thresholds.misfit_error`` half-widths (it never fitted one body; a lower baseline
    inherited from its parent does not count), nor with the option off; otherwise it fits
    the part again and answers from that fit."""
    from torch_artseg.segmentation import tracker as T
    from torch_artseg.segmentation.criteria import CriteriaReport

    seq = elastic_rod(seed=0)  # straight for its first frames
    tr, _ = _run(seq, 6)
    part = tr.parts[0]
    seg = Segmenter()
    pts = torch.from_numpy(extract_contour(seg.segment(seq.frames[5]).mask, spacing=1.5))
    w = torch.ones(pts.shape[0], dtype=torch.float64)
    hw = float(part.params.half_width()[0])
    fits = []
    orig = T.fit_model
    monkeypatch.setattr(T, "fit_model", lambda *a, **k: fits.append(1) or orig(*a, **k))

    def report(baseline, turning=0.1):
        part.rms_history = [baseline] * 6  # the part's own baseline
        return CriteriaReport(True, True, True, True, 2.0 * baseline, baseline, 0.5, 0.01, turning, 0.0)

    assert not tr._bending_explains(part, pts, w, report(0.2 * hw), hw, None) and not fits
    # its own baseline decides, not one inherited from a parent that fitted one body
    rep = report(0.2 * hw)
    part.inherited_baseline = 0.05 * hw
    assert part.baseline(3) == pytest.approx(0.05 * hw)
    assert not tr._bending_explains(part, pts, w, rep._replace(baseline=0.05 * hw), hw, None) and not fits
    part.inherited_baseline = None
    # a straight rod's own frame and a good fit's baseline: the fit runs and explains it
    # (a turning under the kink floor), unless the turning is a kink for its bend
    assert tr._bending_explains(part, pts, w, report(0.1 * hw), hw, None) and len(fits) == 1
    assert not tr._bending_explains(part, pts, w, report(0.1 * hw, turning=0.4), hw, None) and len(fits) == 2
    tr.options = TrackerOptions(bend_check_iterations=None)
    assert not tr._bending_explains(part, pts, w, report(0.1 * hw), hw, None) and len(fits) == 2


def _wide_and_thin(radii, lengths, seed):
    """A 2-link chain of a wide and a thin link, straight for 8 frames, then bending by 60
    degrees over 25."""
    a = np.radians(60.0) * _ramp(40, 8, 25)
    return render_chain(lengths=list(lengths), radii=list(radii), joint_angles=a[:, None], base_xy=(60.0, 130.0),
                        base_angle=-0.2, seed=seed)


@pytest.mark.parametrize("radii,lengths,crossing", [((15.0, 7.0), (100.0, 50.0), 0.1),
                                                    ((15.0, 7.0), (100.0, 50.0), None),
                                                    ((7.0, 15.0), (50.0, 100.0), 0.1)])
def test_the_joint_follows_the_axes_crossing_where_a_part_slides(radii, lengths, crossing):
    """Where a wide link meets a thin one, the thin link's outline next to the joint lies
    inside the wide part's round end and each part's fitted frame slides along its axis as
    the bend hides and shows it; eq. (8) reads a slide as the joint moving with the part.
    Measured where the two axes cross (``joint_crossing``), the joint does not move with a
    slide: its median error 0.3-0.45 px on such chains, 1.0-1.1 px without."""
    seq = _wide_and_thin(radii, lengths, seed=1)
    tr, states = _track(seq, 40, joint_crossing=crossing)
    errs = [float(np.linalg.norm(x.numpy() - seq.joints[st.frame, 0])) for st in states for _, x in st.joints]
    assert len(tr.parts) == 2 and len(errs) >= 15
    med = float(np.median(errs))
    thin = min(radii)
    if crossing is None:
        assert med > 0.12 * thin
    else:
        assert med < 0.09 * thin


def test_the_crossing_update_moves_the_joint_along_the_axes_only():
    """One crossing update: the joint's coordinates along both axes move towards where the
    axes cross; its coordinates across them do not move."""
    tr = ArticulatedTracker()
    Ra = angle_to_matrix(torch.tensor(0.2, dtype=torch.float64))
    Rb = angle_to_matrix(torch.tensor(1.2, dtype=torch.float64))
    J = torch.tensor([100.0, 80.0], dtype=torch.float64)
    ca, cb = J - 30.0 * Ra[:, 1], J + 20.0 * Rb[:, 1]  # the axes cross at J: p_a = (0, 30), p_b = (0, -20)
    x = torch.tensor([0.5, 33.0, -0.3, -18.0], dtype=torch.float64)
    loose = GaussianState(x, 25.0 * torch.eye(4, dtype=torch.float64))  # 5 px: the crossing, about 1.3 px, wins
    state = tr._crossing_update(loose, Ra, ca, Rb, cb, 10.0)
    assert float(state.x[0]) == pytest.approx(0.5) and float(state.x[2]) == pytest.approx(-0.3)
    assert abs(float(state.x[1]) - 30.0) < 0.25 * 3.0 and abs(float(state.x[3]) + 20.0) < 0.25 * 2.0
    # parallel axes say nothing about where along them the joint is
    same = tr._crossing_update(loose, Ra, ca, Ra, cb, 10.0)
    torch.testing.assert_close(same.x, x)
    # parts that fit their data to 5 px (half a half-width) know their axes no better:
    # the same crossing moves the joint less, and not at all across the axes
    misfit = tr._crossing_update(loose, Ra, ca, Rb, cb, 10.0, fit=5.0)
    assert float(misfit.x[0]) == pytest.approx(0.5) and float(misfit.x[2]) == pytest.approx(-0.3)
    assert abs(float(misfit.x[1]) - 30.0) > abs(float(state.x[1]) - 30.0) + 0.5
    assert abs(float(misfit.x[1]) - 33.0) > 0.5  # still pulled towards the crossing
    # a fit within joint_crossing half-widths (1 px here) changes nothing
    torch.testing.assert_close(tr._crossing_update(loose, Ra, ca, Rb, cb, 10.0, fit=0.8).x, state.x)


def test_a_part_that_has_lost_its_link_does_not_measure_its_joint():
    """A part whose error of fit is beyond ``joint_lost_fit`` half-widths counts for its
    joints as coasting: its frame is not seen and does not update the established joint
    (in frames not known to be occluded)."""
    from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
    from torch_artseg.segmentation.tracker import Joint, Part
    from torch_artseg.tracking import GaussianState
    d = torch.float64
    one = torch.ones(1, dtype=d)

    def params(x, y, angle):
        return PartParams(Pose(torch.tensor([[x, y]], dtype=d), torch.tensor([angle], dtype=d)),
                          Shape(one, one * 10.0, one * 40.0, None, one * 0.5),
                          GlobalDeformation(0 * one, 0 * one, -14.0 * one, 14.0 * one), None)

    def run(rms_b, lost_fit, occluded=False):
        tr = ArticulatedTracker(options=TrackerOptions(joint_lost_fit=lost_fit))
        a, b = Part(1, None, 0, params(0.0, -40.0, 0.0)), Part(2, None, 0, params(3.0, 42.0, 0.3))
        a.rms_history, b.rms_history = [1.0] * 10, [1.0] * 9 + [rms_b]
        tr.parts = [a, b]
        j = Joint(1, 1, 2, 0, torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -40.0], dtype=d),
                  established_frame=0, side_a=0, side_b=0)
        j.state = GaussianState(torch.cat([j.p_a, j.p_b]), torch.eye(4, dtype=d))
        tr.joints = [j]
        x0 = j.state.x.clone()
        tr._update_joints(10, occluded=occluded)
        return j.seen[-1], bool((j.state.x - x0).abs().max() > 1e-6)

    hw = 10.0
    assert run(0.4 * hw, 0.5) == (True, True)  # fits its link: the frame measures the joint
    assert run(0.6 * hw, 0.5) == (False, False)  # beyond half a half-width: it does not
    assert run(0.6 * hw, 0.7) == (True, True)
    # behind a known occluder the error of fit counts the occluder's cut: the joint is
    # updated as before (and, as in every occluded frame, not located)
    assert run(0.6 * hw, 0.5, occluded=True) == (False, True)
    assert run(5.0 * hw, None) == (True, True)  # None: every fitted frame counts
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="joint_lost_fit"):
            TrackerOptions(joint_lost_fit=bad)


@pytest.mark.parametrize("grace, expect", [(0, [True, False, False, False]), (2, [True, True, True, False]), (5, [True, True, True, True])])
def test_misfit_after_occlusion_keeps_the_monitor_in_occluded_mode(grace, expect):
    """For ``misfit_after_occlusion`` frames after the last frame known to be occluded the
    monitor runs as in an occluded frame (no misfit for criterion 2, no whole-part kink
    search); from then on as in a clear one. Frames before any occlusion are clear."""
    a = torch.linspace(0.0, 2.0 * math.pi, 240, dtype=torch.float64)[:-1]
    pts = torch.stack([8.0 * torch.cos(a) + 100.0, 60.0 * torch.sin(a) + 80.0], -1)
    tr = ArticulatedTracker(options=TrackerOptions(misfit_after_occlusion=grace))
    seen = []
    monitor = tr._monitor

    def spy(*args, occluded=False, **kw):
        seen.append(occluded)
        return monitor(*args, occluded=occluded, **kw)

    tr._monitor = spy
    tr.step(pts, occluded=False)
    tr.step(pts, occluded=True)
    for _ in range(3):
        tr.step(pts, occluded=False)
    assert seen[0] is False
    assert seen[1:] == expect
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="misfit_after_occlusion"):
            TrackerOptions(misfit_after_occlusion=bad)


@pytest.mark.parametrize("lost", [0.5, None])
def test_a_lost_lone_part_starts_again_from_the_contour(lost):
    """A lone part whose data all lie many half-widths away for ``lost_frames`` clear
    frames (here the object jumps 60 px aside) starts again from the contour's moments and
    fits it; with ``lost_fraction=None`` it stays where it was, off the object."""
    bar = _bar_contour(torch.float64)
    tr = ArticulatedTracker(options=TrackerOptions(lost_fraction=lost, lost_frames=3))
    for _ in range(5):
        tr.step(bar + torch.tensor([100.0, 100.0], dtype=torch.float64))
    moved = bar + torch.tensor([160.0, 100.0], dtype=torch.float64)
    rms = []
    for _ in range(12):
        st = tr.step(moved)
        rms.append(float(st.rms[0]))
    assert len(tr.parts) == 1
    c = tr.parts[0].params.pose.translation[0]
    if lost is None:
        assert tr.restarts == 0
        assert min(rms[4:]) > 8.0  # beyond its half-width once it stops coasting (max_coast)
    else:
        assert tr.restarts == 1
        assert rms[-1] < 1.0
        assert float((c - torch.tensor([160.0, 100.0], dtype=torch.float64)).norm()) < 1.0


def test_lost_options_are_checked():
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="lost_fraction"):
            TrackerOptions(lost_fraction=bad)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="lost_frames"):
            TrackerOptions(lost_frames=bad)


def _chain_of_three(dx):
    """A tracker holding three straight parts (half-width 10, half-length 40) along y,
    centres at y = 0, 80, 160, joined end to end; the middle one moved ``dx`` aside."""
    from torch_artseg.segmentation.tracker import Joint
    d = torch.float64
    params = _straight_part
    tr = ArticulatedTracker(options=TrackerOptions(off_object_frames=3))
    tr.parts = [Part(1, None, 0, params(0.0, 0.0)), Part(2, None, 0, params(dx, 80.0)),
                Part(3, None, 0, params(0.0, 160.0))]
    end = (torch.tensor([0.0, 40.0], dtype=d), torch.tensor([0.0, -40.0], dtype=d))
    tr.joints = [Joint(1, 1, 2, 0, *end, established_frame=0), Joint(2, 2, 3, 0, *end, established_frame=0)]
    outline = torch.tensor([[-10.0, -40.0], [10.0, -40.0], [10.0, 200.0], [-10.0, 200.0]], dtype=d)
    t = torch.linspace(0.0, 1.0, 50, dtype=d)[:-1, None]
    outline = torch.cat([a + t * (b - a) for a, b in zip(outline, outline.roll(-1, 0))])  # (196, 2)
    return tr, outline


def test_a_middle_part_off_the_object_is_put_back_between_its_joints():
    """A middle part whose axis lies outside the outline for ``off_object_frames`` clear
    frames (an occluded frame neither counts nor breaks the count) is put back, straight,
    between its neighbours' copies of its two established joints; a part on the object,
    or one of whose joints is not established, is left alone."""
    tr, outline = _chain_of_three(30.0)
    assert not tr._replace_off_object(outline)
    assert not tr._replace_off_object(outline, occluded=True)
    assert not tr._replace_off_object(outline)
    assert tr._replace_off_object(outline)
    assert tr.replaced == 1
    p = tr.parts[1].params
    torch.testing.assert_close(p.pose.translation, torch.tensor([[0.0, 80.0]], dtype=torch.float64))
    assert abs(math.remainder(float(p.pose.rotation[0]), 2 * math.pi)) < 1e-9
    assert tr.parts[1].pose_filter is None and tr.parts[1].off_object == 0
    for j in tr.joints:
        torch.testing.assert_close(tr._joint_point(j, j.a), tr._joint_point(j, j.b))
    tr, outline = _chain_of_three(4.0)  # beside its place but on the object: left alone
    for _ in range(5):
        assert not tr._replace_off_object(outline)
    tr, outline = _chain_of_three(30.0)
    tr.joints[1].established_frame = None  # a joint not yet established: no place to put it back
    for _ in range(5):
        assert not tr._replace_off_object(outline)
    tr, outline = _chain_of_three(30.0)
    tr.options = TrackerOptions(off_object_frames=None)
    for _ in range(5):
        assert not tr._replace_off_object(outline)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="off_object_frames"):
            TrackerOptions(off_object_frames=bad)


def test_inside_polygon_matches_opencv():
    import cv2
    from torch_artseg.segmentation.tracker import _inside_polygon
    g = torch.Generator().manual_seed(0)
    a = torch.linspace(0.0, 2.0 * math.pi, 80, dtype=torch.float64)[:-1]
    r = 40.0 + 15.0 * torch.cos(5.0 * a)  # a star
    poly = torch.stack([100.0 + r * torch.cos(a), 80.0 + r * torch.sin(a)], -1)
    q = torch.rand(500, 2, generator=g, dtype=torch.float64) * 120.0 + torch.tensor([40.0, 20.0], dtype=torch.float64)
    got = _inside_polygon(q, poly)
    c = poly.numpy().astype(np.float32).reshape(-1, 1, 2)
    ref = torch.tensor([cv2.pointPolygonTest(c, (float(x), float(y)), True) for x, y in q])
    away = ref.abs() > 1e-6
    assert bool((got[away] == (ref[away] > 0)).all())
    assert 50 < int(got.sum()) < 450
