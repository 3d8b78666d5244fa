import math

import pytest
import torch

from torch_artseg.segmentation.criteria import (SplitThresholds, contour_turning, evaluate_split, is_misfit,
                                                kink_profile, kink_strength)


def _polyline(vertices, spacing=1.0):
    pts = []
    V = torch.tensor(vertices, dtype=torch.float64)
    for a, b in zip(V, torch.roll(V, -1, 0)):
        n = max(1, int((b - a).norm() / spacing))
        t = torch.arange(n, dtype=torch.float64).unsqueeze(-1) / n
        pts.append(a + t * (b - a))
    return torch.cat(pts)


def test_turning_square_corners_and_circle():
    sq = _polyline([(0, 0), (40, 0), (40, 40), (0, 40)])
    turn = contour_turning(sq, 4.0)
    # four corners of 90 degrees, straight elsewhere
    assert turn.abs().max() == pytest.approx(math.pi / 2, abs=1e-6)
    assert int((turn.abs() > 1.0).sum()) <= 4 * 8
    far = turn.abs()[torch.tensor([10, 30, 50, 70])]
    assert torch.all(far < 1e-9)
    # circle of radius 30: turning ~ window / radius (chord midpoints one window apart)
    u = torch.arange(600, dtype=torch.float64) * (2 * math.pi / 600)
    circ = 30 * torch.stack([torch.cos(u), torch.sin(u)], -1)
    tc = contour_turning(circ, 4.0)
    assert torch.allclose(tc.abs(), torch.full_like(tc, 4.0 / 30.0), rtol=0.05)


def test_kink_strength_articulated_vs_smooth():
    # a kinked centreline (two straight halves, 30 degrees) vs a smooth arc with the same turn
    hw = 8.0
    ang = math.radians(30)
    # kinked outline: polygon of a bent bar (inner corner sharp)
    kinked = _polyline([(-hw, -60), (hw, -60), (hw, 0),
                        (hw + 60 * math.sin(ang), 60 * math.cos(ang)),
                        (-hw + 60 * math.sin(ang), 60 * math.cos(ang) + 2 * hw * math.sin(ang) / 2), (-hw, 0)])
    y = kinked[:, 1]
    t_k, _ = kink_strength(kinked, y, b1=-20.0, b2=20.0, half_length=70.0, half_width=hw)
    assert t_k > math.radians(20)
    # smooth arc bar: radius 120 along the centreline, bend of 30 degrees over its length
    s = torch.linspace(-60, 60, 240, dtype=torch.float64)
    R = 60 / ang * 2
    th = s / R
    centre = torch.stack([R * (1 - torch.cos(th)), R * torch.sin(th)], -1)
    nrm = torch.stack([torch.cos(th), -torch.sin(th)], -1)
    outline = torch.cat([centre + hw * nrm, (centre - hw * nrm).flip(0)])
    t_s, _ = kink_strength(outline, s.repeat(2), b1=-40.0, b2=40.0, half_length=60.0, half_width=hw)
    assert t_s < math.radians(9)


def test_evaluate_split_needs_all_three():
    th = SplitThresholds()
    hist = [0.0, 0.05, 0.15, 0.3]
    base = dict(rms=0.8, baseline=0.3, theta_history=hist, half_width=10.0, turning=0.4, kink_y=3.0, thresholds=th)
    assert evaluate_split(**base).split
    assert not evaluate_split(**{**base, "rms": 0.3}).split  # no error growth
    assert not evaluate_split(**{**base, "theta_history": [0.3, 0.3, 0.3, 0.3]}).split  # no bending rate
    assert not evaluate_split(**{**base, "turning": 0.05}).split  # no kink (elastic)


def test_a_misfit_far_beyond_the_baseline_stands_for_the_bend():
    """A Z: two opposite bends fitted by one that cancels (0.15 rad, under bend_angle, no
    rate), rms 3.0 px against a baseline of 0.22 on a part 10 px in half-width: criterion 2
    holds by the misfit, and with the kink the part splits; not in an occluded frame, not
    with misfit_error None, not under the bound 2 * 0.22 + 0.15 * 10 = 1.94 px, not without
    the kink."""
    th = SplitThresholds()
    z = dict(rms=3.0, baseline=0.22, theta_history=[-0.15] * 4, half_width=10.0, turning=0.25, kink_y=20.0,
             thresholds=th)
    assert evaluate_split(**z).split and evaluate_split(**z).bending
    assert not evaluate_split(**z, misfit_bend=False).split
    assert not evaluate_split(**{**z, "thresholds": SplitThresholds(misfit_error=None)}).split
    assert not evaluate_split(**{**z, "rms": 1.9}).split
    assert evaluate_split(**{**z, "rms": 2.0}).split
    assert not evaluate_split(**{**z, "turning": 0.1}).split


def test_the_misfit_may_have_a_baseline_of_its_own():
    """``misfit_baseline``: the misfit is measured from it, criterion 1 from ``baseline``
    (the tracker's inherited baseline). rms 3.0 on a part 10 px in half-width: against
    a baseline of 0.22 both hold; with the misfit measured from 1.0 (bound 3.5 px) the
    misfit does not stand for the bend, while criterion 1 still holds."""
    z = dict(rms=3.0, baseline=0.22, theta_history=[-0.15] * 4, half_width=10.0, turning=0.25, kink_y=20.0)
    assert evaluate_split(**z, misfit_baseline=None) == evaluate_split(**z)
    r = evaluate_split(**z, misfit_baseline=1.0)
    assert r.error and not r.bending and not r.split and r.baseline == pytest.approx(0.22)
    assert evaluate_split(**z, misfit_baseline=1.0 - 0.26).bending  # bound 2 * 0.74 + 1.5 = 2.98 px
    # criterion 1 reads only baseline
    assert not evaluate_split(**{**z, "baseline": 3.0}, misfit_baseline=0.22).error


def test_is_misfit_is_the_bound_criterion_2_uses():
    """``rms > misfit_ratio * baseline + misfit_error * half_width`` (2 * 0.22 + 0.15 * 10 =
    1.94 px), never with misfit_error None."""
    assert is_misfit(2.0, 0.22, 10.0) and not is_misfit(1.9, 0.22, 10.0)
    assert is_misfit(1.0, 0.22, 10.0, SplitThresholds(misfit_error=0.05))
    assert not is_misfit(100.0, 0.22, 10.0, SplitThresholds(misfit_error=None))


def test_turning_rejects_bad_input():
    with pytest.raises(ValueError):
        contour_turning(torch.zeros(5, 2, dtype=torch.float64), 1.0)
    with pytest.raises(ValueError):
        contour_turning(torch.zeros(20, 3, dtype=torch.float64), 1.0)


def test_kink_on_one_side_only_is_no_kink_with_sides():
    # a straight bar whose top edge has a ragged stretch (a noisy, shaded side): one side
    # turns, the other does not; a real bend turns both sides
    hw = 8.0
    top = [(x, hw + (2.5 if x == 10 else 0.0)) for x in range(-60, 61, 2)]
    bottom = [(x, -hw) for x in range(60, -61, -2)]
    bar = _polyline(top + bottom)
    y, side = bar[:, 0], bar[:, 1] > 0
    t1, _ = kink_strength(bar, y, b1=-30.0, b2=30.0, half_length=60.0, half_width=hw)
    assert t1 > math.radians(9)  # the one-sided test takes the spike for a kink
    t2, _ = kink_strength(bar, y, b1=-30.0, b2=30.0, half_length=60.0, half_width=hw, side=side)
    assert t2 < math.radians(3)
    # a bar bent by 30 degrees at y = 0: both sides turn there
    ang = math.radians(30)
    c, s_ = math.cos(ang), math.sin(ang)
    bent = _polyline([(-60, -hw), (0, -hw), (60 * c, -hw + 60 * s_), (60 * c - 2 * hw * s_, hw + 60 * s_ - 0.0),
                      (0 - hw * math.tan(ang / 2), hw), (-60, hw)])
    yb = bent[:, 0]
    sb = bent[:, 1] > bent[:, 0].clamp_min(0) * math.tan(ang)
    t3, y3 = kink_strength(bent, yb, b1=-30.0, b2=30.0, half_length=60.0, half_width=hw, side=sb)
    assert t3 > math.radians(20) and abs(y3) < 2 * hw


def _bent_bar(hw, angles, seg=50.0):
    """Outline of a bar of half-width ``hw`` whose centreline is straight pieces of length
    ``seg`` turning by ``angles`` (radians) at each joint; returns points and centreline y."""
    import numpy as np

    heads = np.cumsum([0.0] + list(angles))
    c = [np.zeros(2)]
    for h in heads:
        c.append(c[-1] + seg * np.array([np.sin(h), np.cos(h)]))
    c = np.array(c)
    left, right = [], []
    for k in range(len(c)):
        d_in, d_out = heads[max(k - 1, 0)], heads[min(k, len(heads) - 1)]
        h = 0.5 * (d_in + d_out)  # mitre direction at the vertex
        n = np.array([np.cos(h), -np.sin(h)])
        w = hw / np.cos(0.5 * (d_out - d_in))
        left.append(c[k] + w * n)
        right.append(c[k] - w * n)
    poly = _polyline([tuple(v) for v in left + right[::-1]])
    return poly, poly[:, 1] - float(c[:, 1].mean())


def test_kink_profile_sees_both_joints_of_a_two_joint_bend():
    """A part spanning two joints (a 3-link chain not yet split) turns at both: the profile
    holds a kink at each, the strongest is kink_strength's."""
    hw = 8.0
    pts, y = _bent_bar(hw, [math.radians(35), math.radians(-30)])
    prof = kink_profile(pts, y, b1=-60.0, b2=60.0, half_length=85.0, half_width=hw)
    assert prof.shape == y.shape
    strong = prof >= math.radians(12)
    ys = y[strong]
    # two clusters, about one link length apart
    assert float(ys.max() - ys.min()) > 35.0
    t, ky = kink_strength(pts, y, b1=-60.0, b2=60.0, half_length=85.0, half_width=hw)
    assert t == pytest.approx(float(prof.max()))
    assert float(y[int(prof.argmax())]) == pytest.approx(ky)
    # outside the bending zone: -1, and no zone at all gives (0, nan)
    assert torch.all(prof[(y < -61.0 - hw) | (y > 61.0 + hw)] == -1.0)
    t0, y0 = kink_strength(pts, y + 1000.0, b1=-60.0, b2=60.0, half_length=85.0, half_width=hw)
    assert t0 == 0.0 and math.isnan(y0)


def _bar(hw, ang, *, jitter=0.0, seed=0):
    """Outline of a bar of half-width ``hw`` bent by ``ang`` at y = 0 (two straight halves),
    ~1 px spacing, each point moved along the outline's normal by N(0, jitter) px."""
    c, s = math.cos(ang), math.sin(ang)
    out = _polyline([(-hw, -60), (hw, -60), (hw, 0), (hw + 60 * s, 60 * c),
                     (-hw + 60 * s, 60 * c + 2 * hw * s / 2), (-hw, 0)])
    if jitter:
        g = torch.Generator().manual_seed(seed)
        tang = torch.roll(out, -1, 0) - torch.roll(out, 1, 0)
        nrm = torch.stack([-tang[:, 1], tang[:, 0]], -1) / tang.norm(dim=-1, keepdim=True)
        out = out + jitter * torch.randn(out.shape[0], 1, generator=g, dtype=out.dtype) * nrm
    return out


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_the_wide_window_keeps_a_corner_and_averages_out_a_ragged_edge(seed):
    hw = 8.0
    one = SplitThresholds(kink_window_wide=None)
    two = SplitThresholds()
    # a straight bar with a ragged outline (0.2 px jitter): over one half-width its
    # turning passes the 9 degree floor somewhere, over two it does not
    ragged = _bar(hw, 0.0, jitter=0.2, seed=seed)
    y = ragged[:, 1]
    kw = dict(b1=-40.0, b2=40.0, half_length=60.0, half_width=hw)
    t_one, _ = kink_strength(ragged, y, thresholds=one, **kw)
    t_two, _ = kink_strength(ragged, y, thresholds=two, **kw)
    assert t_one > math.radians(9)
    assert t_two < math.radians(9) and t_two < 0.85 * t_one
    # a 20 degree corner keeps its angle with both windows
    bent = _bar(hw, math.radians(20), jitter=0.2, seed=seed)
    t_c, _ = kink_strength(bent, bent[:, 1], thresholds=two, **kw)
    assert t_c == pytest.approx(math.radians(20), abs=math.radians(3))
