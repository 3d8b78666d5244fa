"""Tests for torch_artseg.data.synthetic (NumPy-only renderer with ground truth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torch_artseg.data import synthetic as syn
from torch_artseg.data import (
    Background,
    Lighting,
    Occluder,
    Shadow,
    box_arm,
    capsule_signed_distance,
    chain_vertices,
    elastic_rod,
    finger_3link,
    random_chain,
    render_chain,
    render_elastic_rod,
    robot_arm_2link,
)

W, H = 320, 240
FLAT = Background(rgb=(0.4, 0.4, 0.4))


# --------------------------------------------------------------------------- #
# Independent references
# --------------------------------------------------------------------------- #
def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = b - a
    u = np.clip(((p - a) @ e) / (e @ e), 0.0, 1.0)
    return np.linalg.norm(p - (a + u[..., None] * e), axis=-1)


def _union_of_discs(p: np.ndarray, a, b, ra, rb, n=4001) -> np.ndarray:
    """min over t of |p - c(t)| - r(t): the hull of two discs is the union of the
    interpolated discs; for outside points this is the exact distance."""
    t = np.linspace(0.0, 1.0, n)
    c = np.asarray(a)[None] + t[:, None] * (np.asarray(b) - np.asarray(a))[None]
    r = ra + t * (rb - ra)
    out = np.full(p.shape[:-1], np.inf)
    for ci, ri in zip(c, r):
        out = np.minimum(out, np.linalg.norm(p - ci, axis=-1) - ri)
    return out


def _pixel_grid(w=W, h=H) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([xs, ys], axis=-1)


def _hull_area(L, r1, r2):
    beta = math.asin((r1 - r2) / L)
    return (r1 + r2) * L * math.cos(beta) + 0.5 * r1 ** 2 * (math.pi + 2 * beta) + \
        0.5 * r2 ** 2 * (math.pi - 2 * beta)


def _bent_chain(**kw):
    T = 4
    q = np.stack([np.linspace(0, 1.0, T), np.linspace(0, -0.8, T)], axis=1)
    args = dict(lengths=[70.0, 60.0, 55.0], radii=[12.0, 10.0, 9.0], joint_angles=q,
                base_xy=(60.3, 80.6), base_angle=0.2, image_size=(W, H), background=FLAT,
                noise_sigma=0.0, seed=0)
    args.update(kw)
    return render_chain(**args)


@pytest.fixture(scope="module")
def presets():
    out = {}
    for s in (0, 1):
        out[("arm", s)] = robot_arm_2link(frames=20, seed=s, occluder=(s == 1))
        out[("finger", s)] = finger_3link(frames=20, seed=s, occluder=(s == 0))
        out[("rod", s)] = elastic_rod(frames=20, seed=s)
        out[("chain3", s)] = random_chain(3, frames=20, seed=s + 10, occluder=(s == 1))
    return out


# --------------------------------------------------------------------------- #
# Geometry
# --------------------------------------------------------------------------- #
def test_chain_vertices_matches_complex_forward_kinematics():
    rng = np.random.default_rng(3)
    T, K = 7, 4
    L = rng.uniform(20, 90, size=K)
    q = rng.uniform(-1.5, 1.5, size=(T, K - 1))
    base = rng.uniform(0, 300, size=(T, 2))
    th = rng.uniform(-3, 3, size=T)
    v = chain_vertices(L, q, base, th)
    assert v.shape == (T, K + 1, 2) and v.dtype == np.float64
    for t in range(T):
        z = complex(*base[t])
        ang = th[t]
        ref = [z]
        for k in range(K):
            if k > 0:
                ang += q[t, k - 1]
            z = z + L[k] * complex(math.cos(ang), math.sin(ang))
            ref.append(z)
        np.testing.assert_allclose(v[t, :, 0], [c.real for c in ref], atol=1e-9)
        np.testing.assert_allclose(v[t, :, 1], [c.imag for c in ref], atol=1e-9)
    # a single base broadcast over frames equals the repeated one
    v1 = chain_vertices(L, q, base[0], th[0])
    v2 = chain_vertices(L, q, np.repeat(base[:1], T, 0), np.full(T, th[0]))
    np.testing.assert_allclose(v1, v2)
    # float32 inputs give the same float64 geometry
    v3 = chain_vertices(L.astype(np.float32), q.astype(np.float32), base.astype(np.float32),
                        th.astype(np.float32))
    assert v3.dtype == np.float64
    np.testing.assert_allclose(v3, v, atol=1e-3)


@pytest.mark.parametrize("ra,rb", [(10.0, 10.0), (14.0, 7.0), (6.0, 12.0)])
def test_capsule_signed_distance_against_union_of_discs(ra, rb):
    rng = np.random.default_rng(0)
    a, b = np.array([10.0, -5.0]), np.array([70.0, 30.0])
    p = rng.uniform(-40, 120, size=(3000, 2))
    d = capsule_signed_distance(p, a, b, ra, rb)
    ref = _union_of_discs(p, a, b, ra, rb)
    assert d.shape == (3000,)
    np.testing.assert_array_equal(d < 0, ref < 0)
    out = ref > 0.05
    assert out.sum() > 1000
    np.testing.assert_allclose(d[out], ref[out], atol=2e-3)
    # eikonal: |grad d| = 1 away from the axis
    h = 1e-4
    gx = (capsule_signed_distance(p + [h, 0], a, b, ra, rb) - capsule_signed_distance(p - [h, 0], a, b, ra, rb)) / (2 * h)
    gy = (capsule_signed_distance(p + [0, h], a, b, ra, rb) - capsule_signed_distance(p - [0, h], a, b, ra, rb)) / (2 * h)
    off_axis = _segment_distance(p, a, b) > 1.0
    np.testing.assert_allclose(np.hypot(gx, gy)[off_axis], 1.0, atol=1e-4)


# --------------------------------------------------------------------------- #
# render_chain
# --------------------------------------------------------------------------- #
def test_render_chain_shapes_and_dtypes():
    s = _bent_chain()
    T, K = 4, 3
    assert s.frames.shape == (T, H, W, 3) and s.frames.dtype == np.uint8
    assert s.labels.shape == (T, H, W) and s.labels.dtype == np.uint8
    assert s.labels_full.shape == (T, H, W) and s.labels_full.dtype == np.uint8
    assert s.occluder.shape == (T, H, W) and s.occluder.dtype == bool
    assert s.joints.shape == (T, K - 1, 2) and s.joint_angles.shape == (T, K - 1)
    assert s.link_axes.shape == (T, K + 1, 2)
    assert s.lengths.shape == (K,) and s.radii.shape == (K, 2)
    assert s.centreline.ndim == 3 and s.centreline.shape[0] == T
    assert (s.n_frames, s.n_links, s.image_size) == (T, K, (W, H))
    assert set(np.unique(s.labels_full)) == {0, 1, 2, 3}
    np.testing.assert_array_equal(s.joints, s.link_axes[:, 1:-1])
    np.testing.assert_array_equal(s.labels, s.labels_full)  # no occluder
    assert not s.occluder.any()


def test_joint_angles_reproduce_link_axes():
    s = _bent_chain()
    e = np.diff(s.link_axes, axis=1)
    ang = np.arctan2(e[..., 1], e[..., 0])
    rel = np.angle(np.exp(1j * np.diff(ang, axis=1)))
    np.testing.assert_allclose(rel, s.joint_angles, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e, axis=-1), np.broadcast_to(s.lengths, (4, 3)), atol=1e-9)
    np.testing.assert_allclose(ang[:, 0], 0.2, atol=1e-12)


def test_labels_match_independent_nearest_capsule():
    s = _bent_chain()
    grid = _pixel_grid()
    for t in range(s.n_frames):
        d = np.stack([_segment_distance(grid, s.link_axes[t, k], s.link_axes[t, k + 1]) - s.radii[k, 0]
                      for k in range(3)])
        ref = np.where(d.min(0) < 0, d.argmin(0) + 1, 0)
        # ties between links can only flip pixels whose distances are equal
        diff = ref != s.labels_full[t]
        srt = np.sort(d, axis=0)
        ambiguous = (np.abs(srt[1] - srt[0]) < 1e-9) | (np.abs(d.min(0)) < 1e-9)
        assert not np.any(diff & ~ambiguous)
        # a pixel near each link's middle carries that link's id
        for k in range(3):
            mid = 0.5 * (s.link_axes[t, k] + s.link_axes[t, k + 1])
            x, y = np.rint(mid).astype(int)
            assert s.labels_full[t, y, x] == k + 1
        # far from every axis: background
        assert np.all(s.labels_full[t][d.min(0) > 1.0] == 0)


def test_labelled_area_matches_analytic_capsule_area():
    r, L = 10.0, np.array([60.0, 70.0, 80.0])
    s = render_chain(lengths=L, radii=np.full(3, r), joint_angles=np.zeros((1, 2)),
                     base_xy=(30.37, 100.21), base_angle=0.0, image_size=(W, H),
                     background=FLAT, noise_sigma=0.0)
    lab = s.labels_full[0]
    total = math.pi * r * r + 2 * r * L.sum()
    assert abs((lab > 0).sum() - total) / total < 0.01
    # collinear equal links: interior joints split the union perpendicular to the axis
    expect = [2 * r * L[0] + 0.5 * math.pi * r * r, 2 * r * L[1], 2 * r * L[2] + 0.5 * math.pi * r * r]
    for k in range(3):
        assert abs((lab == k + 1).sum() - expect[k]) / expect[k] < 0.02


@pytest.mark.parametrize("r1,r2", [(14.0, 8.0), (7.0, 13.0)])
def test_tapered_link_area(r1, r2):
    L = 80.0
    s = render_chain(lengths=[L], radii=[[r1, r2]], joint_angles=np.zeros((1, 0)),
                     base_xy=(100.4, 60.7), base_angle=0.6, image_size=(W, H),
                     background=FLAT, noise_sigma=0.0)
    area = _hull_area(L, r1, r2)
    assert abs((s.labels_full[0] > 0).sum() - area) / area < 0.01
    assert s.joints.shape == (1, 0, 2)


def test_render_chain_shading_profile_is_lambertian_cylinder():
    albedo = np.array([0.9, 0.6, 0.3])
    light = Lighting(direction=(0.0, 0.0, 1.0), ambient=0.2, diffuse=0.8)
    s = render_chain(lengths=[150.0], radii=[15.0], joint_angles=np.zeros((1, 0)),
                     base_xy=(80.0, 120.0), base_angle=0.0, image_size=(W, H),
                     object_rgb=albedo, background=FLAT, lighting=light, noise_sigma=0.0,
                     blur_sigma=0.0)
    col = s.frames[0, 106:135, 155].astype(np.float64) / 255.0  # x = 155 is mid-link
    v = np.arange(106, 135) - 120.0
    inside = np.abs(v) <= 13
    ref = albedo[None] * (0.2 + 0.8 * np.sqrt(1 - (v[inside] / 15.0) ** 2))[:, None]
    np.testing.assert_allclose(col[inside], ref, atol=0.6 / 255)
    assert col[14, 0] > col[1, 0]  # brighter on the axis than near the rim


def test_render_is_deterministic_per_seed_and_noise_level():
    a = _bent_chain(noise_sigma=4 / 255, seed=5)
    b = _bent_chain(noise_sigma=4 / 255, seed=5)
    c = _bent_chain(noise_sigma=4 / 255, seed=6)
    np.testing.assert_array_equal(a.frames, b.frames)
    assert np.any(a.frames != c.frames)
    np.testing.assert_array_equal(a.labels, c.labels)  # geometry does not depend on the seed


def test_noise_std_on_flat_background():
    s = render_chain(lengths=[60.0], radii=[8.0], joint_angles=np.zeros((3, 0)),
                     base_xy=(20.0, 20.0), image_size=(W, H), background=FLAT,
                     noise_sigma=4 / 255, blur_sigma=0.7, seed=1)
    region = s.frames[:, 80:, 120:].astype(np.float64)  # far from the object
    assert abs(region.std() - 4.0) < 0.2  # uint8 units (quantisation adds 1/12)
    assert abs(region.mean() - 0.4 * 255) < 0.2
    z = render_chain(lengths=[60.0], radii=[8.0], joint_angles=np.zeros((1, 0)),
                     base_xy=(20.0, 20.0), image_size=(W, H), background=FLAT, noise_sigma=0.0)
    assert np.all(z.frames[:, 80:, 120:] == round(0.4 * 255))


def test_shaded_background_and_shadow():
    bg = Background(rgb=(0.6, 0.6, 0.6), gradient=0.3, gradient_angle=0.0, vignette=0.2)
    s = render_chain(lengths=[100.0], radii=[10.0], joint_angles=np.zeros((1, 0)),
                     base_xy=(110.0, 100.0), image_size=(W, H), background=bg, noise_sigma=0.0)
    f = s.frames[0].astype(float)
    assert f[120, 300, 0] > f[120, 20, 0] + 30  # brighter to the right (gradient)
    assert f[5, 160, 0] < f[120, 160, 0]  # vignette darkens the border
    kw = dict(lengths=[100.0], radii=[10.0], joint_angles=np.zeros((1, 0)), base_xy=(110.0, 100.0),
              image_size=(W, H), background=FLAT, noise_sigma=0.0)
    plain = render_chain(**kw).frames[0].astype(float)
    shaded = render_chain(**kw, shadow=Shadow(offset=(0.0, 16.0), blur_sigma=1.0, strength=0.5)).frames[0].astype(float)
    assert shaded[100 + 22, 160, 0] < plain[100 + 22, 160, 0] - 30  # under the shifted object
    np.testing.assert_array_equal(shaded[200:, :], plain[200:, :])  # far away: untouched


def test_occluder_hides_labels_and_draws_in_front():
    T = 8
    q = np.zeros((T, 1))
    occ = Occluder(start_frame=2, end_frame=6, start_xy=(160.0, 60.0), end_xy=(160.0, 180.0),
                   size=(20.0, 12.0), shape="rectangle", rgb=(0.1, 0.9, 0.1), angle=0.3)
    kw = dict(lengths=[90.0, 80.0], radii=[12.0, 10.0], joint_angles=q, base_xy=(75.0, 120.0),
              image_size=(W, H), object_rgb=(0.9, 0.2, 0.2), background=FLAT, seed=3)
    s = render_chain(**kw, occluder=occ)
    ref = render_chain(**kw)
    present = s.occluder.any(axis=(1, 2))
    np.testing.assert_array_equal(present, [False, False, True, True, True, True, False, False])
    assert np.all(s.labels[s.occluder] == 0)
    np.testing.assert_array_equal(s.labels[~s.occluder], s.labels_full[~s.occluder])
    np.testing.assert_array_equal(s.labels_full, ref.labels_full)
    assert (s.occluder & (s.labels_full > 0)).sum() > 100  # it does cross the object
    for t in (0, 1, 6, 7):  # same seed and no occluder: identical frames
        np.testing.assert_array_equal(s.frames[t], ref.frames[t])
    # deep inside the occluder the colour is the occluder's (green), not the object's (red)
    inner = s.occluder[3].copy()
    for _ in range(3):
        inner[1:-1, 1:-1] &= inner[:-2, 1:-1] & inner[2:, 1:-1] & inner[1:-1, :-2] & inner[1:-1, 2:]
    px = s.frames[3][inner & (s.labels_full[3] > 0)].astype(float)
    assert px.shape[0] > 20 and np.all(px[:, 1] > px[:, 0] + 60)
    # the middle position is the average of the path ends
    np.testing.assert_allclose(occ.position(2), (160.0, 60.0))
    np.testing.assert_allclose(occ.position(5), (160.0, 180.0))
    assert occ.position(6) is None


def test_bend_frame():
    T = 30
    q = np.stack([np.linspace(0, 1.0, T), np.zeros(T)], axis=1)
    s = render_chain(lengths=[60.0, 60.0, 60.0], radii=[8.0, 8.0, 8.0], joint_angles=q,
                     base_xy=(60.0, 60.0), image_size=(W, H), noise_sigma=0.0)
    thr = math.radians(15)
    expect = int(np.argmax(q[:, 0] >= thr))
    np.testing.assert_array_equal(s.bend_frame(), [expect, -1])
    np.testing.assert_array_equal(s.bend_frame(0.5), [int(np.argmax(q[:, 0] >= 0.5)), -1])
    with pytest.raises(ValueError, match="threshold_rad"):
        s.bend_frame(-1.0)


# --------------------------------------------------------------------------- #
# Elastic rod
# --------------------------------------------------------------------------- #
def test_render_elastic_rod_smooth_arc_and_single_label():
    T = 5
    kappa = np.linspace(0.0, 2.0, T) / 180.0  # total turn up to 2 rad
    s = render_elastic_rod(length=180.0, radius=11.0, curvature=kappa, base_xy=(60.0, 60.0),
                           base_angle=0.1, image_size=(W, H), background=FLAT, noise_sigma=0.0)
    assert set(np.unique(s.labels_full)) == {0, 1}
    assert s.joints.shape == (T, 0, 2) and s.joint_angles.shape == (T, 0)
    assert s.bend_frame().shape == (0,)
    c = s.centreline
    ds = np.linalg.norm(np.diff(c, axis=1), axis=-1)
    np.testing.assert_allclose(ds.sum(axis=1), 180.0, rtol=1e-4)
    tang = np.unwrap(np.arctan2(np.diff(c[..., 1], axis=1), np.diff(c[..., 0], axis=1)), axis=1)
    turn = np.diff(tang, axis=1)
    step = 180.0 / (c.shape[1] - 1)  # arc length between samples
    # constant curvature: equal turning per step, no kink anywhere
    np.testing.assert_allclose(turn, np.broadcast_to(kappa[:, None] * step, turn.shape), atol=1e-9)
    np.testing.assert_allclose(tang[:, 0], 0.1 + 0.5 * kappa * step, atol=1e-9)
    # points lie on the circle of radius 1/kappa
    centre = c[-1, 0] + np.array([-math.sin(0.1), math.cos(0.1)]) / kappa[-1]
    np.testing.assert_allclose(np.linalg.norm(c[-1] - centre, axis=-1), 1 / kappa[-1], rtol=1e-9)
    grid = _pixel_grid()
    for t in (0, T - 1):
        dmin = np.full((H, W), np.inf)
        for i in range(c.shape[1] - 1):
            dmin = np.minimum(dmin, _segment_distance(grid, c[t, i], c[t, i + 1]))
        lab = s.labels_full[t]
        assert np.all(lab[dmin < 11.0 - 0.6] == 1)
        assert np.all(lab[dmin > 11.0 + 0.6] == 0)
    np.testing.assert_allclose(s.link_axes[:, 0], np.broadcast_to([60.0, 60.0], (T, 2)))


# --------------------------------------------------------------------------- #
# Presets
# --------------------------------------------------------------------------- #
def test_presets_keep_object_inside_with_margin(presets):
    m = 8  # px (the presets keep 10)
    for key, s in presets.items():
        lab = s.labels_full
        assert lab[:, :m].max() == 0 and lab[:, -m:].max() == 0, key
        assert lab[:, :, :m].max() == 0 and lab[:, :, -m:].max() == 0, key
        assert (lab > 0).sum(axis=(1, 2)).min() > 500, key
        if key[0] == "rod":  # discs along the centreline
            pts, r = s.centreline, np.full(s.centreline.shape[1], s.radii[0, 0])
        else:  # the end discs of every link (a capsule is their hull)
            pts = np.concatenate([s.link_axes[:, :-1], s.link_axes[:, 1:]], axis=1)
            r = np.concatenate([s.radii[:, 0], s.radii[:, 1]])
        lo, hi = pts - r[None, :, None], pts + r[None, :, None]
        assert lo.min() >= m and hi[..., 0].max() <= W - 1 - m and hi[..., 1].max() <= H - 1 - m, key


def test_preset_motion_starts_straight_then_bends(presets):
    for key, s in presets.items():
        nstraight = s.info["straight_frames"]
        assert 5 <= nstraight <= 15, key
        if key[0] == "rod":
            kap = s.info["curvature"]
            assert np.all(kap[:nstraight] == 0), key
            turn = abs(kap[-1]) * s.lengths[0]
            assert math.radians(60) <= turn <= math.radians(151), key
            continue
        q = s.joint_angles
        assert np.all(q[:nstraight] == 0), key
        final = np.abs(q[-1])
        assert np.all(final >= math.radians(39)) and np.all(final <= math.radians(81)), key
        bf = s.bend_frame()
        assert np.all(bf >= nstraight), key
        # each joint bends monotonically (smooth ramp)
        assert np.all(np.diff(np.abs(q), axis=0) >= -1e-12), key


def test_preset_shapes(presets):
    arm = presets[("arm", 0)]
    assert arm.n_links == 2 and np.all(arm.radii[:, 0] == arm.radii[:, 1])
    assert arm.radii[1, 0] <= arm.radii[0, 0]
    fin = presets[("finger", 1)]
    assert fin.n_links == 3
    assert np.all(fin.radii[:, 0] > fin.radii[:, 1])  # tapered phalanges
    assert fin.lengths[0] > fin.lengths[1] > fin.lengths[2]
    q = fin.joint_angles[-1]
    assert np.sign(q[0]) == np.sign(q[1])  # a finger flexes one way
    for key in (("chain3", 0), ("chain3", 1)):
        c = presets[key]
        assert c.n_links == 3
        assert np.all((c.lengths >= 50) & (c.lengths <= 100))
        assert np.all((c.radii >= 7) & (c.radii <= 15))
    one = random_chain(1, frames=3, seed=2)
    assert one.n_links == 1 and one.joints.shape == (3, 0, 2)


def test_preset_occluders(presets):
    for key in (("arm", 1), ("finger", 0), ("chain3", 1)):
        s = presets[key]
        (occ,) = s.info["occluders"]
        assert 10 <= occ.end_frame - occ.start_frame <= 20  # 10-25, clipped to 20 frames
        frames_with = np.nonzero(s.occluder.any(axis=(1, 2)))[0]
        assert frames_with.min() >= occ.start_frame and frames_with.max() < occ.end_frame
        assert (s.occluder & (s.labels_full > 0)).sum() > 0, key
        assert np.all(s.labels[s.occluder] == 0)
        obj = np.asarray(s.info["object_rgb"]).reshape(-1, 3)
        assert np.all(np.linalg.norm(obj - np.asarray(occ.rgb), axis=1) > 0.3), key
    assert not presets[("arm", 0)].occluder.any()


def test_presets_deterministic_and_varied():
    a = robot_arm_2link(frames=3, seed=4)
    b = robot_arm_2link(frames=3, seed=4)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.link_axes, b.link_axes)
    brighter = []
    for seed in range(8):
        s = finger_3link(frames=2, seed=seed)
        lum = s.frames[0].astype(float) @ np.array([0.299, 0.587, 0.114])
        obj, bg = lum[s.labels_full[0] > 0].mean(), lum[s.labels_full[0] == 0].mean()
        assert abs(obj - bg) > 25  # contrast, in uint8 units
        assert (obj > bg) == s.info["object_brighter"]
        brighter.append(obj > bg)
    assert any(brighter) and not all(brighter)
    lengths = {tuple(np.round(random_chain(2, frames=2, seed=s).lengths, 3)) for s in range(4)}
    assert len(lengths) == 4


# --------------------------------------------------------------------------- #
# Errors
# --------------------------------------------------------------------------- #
def test_bad_arguments_raise_clear_errors():
    ok = dict(lengths=[60.0, 60.0], radii=[10.0, 8.0], joint_angles=np.zeros((3, 1)),
              base_xy=(50.0, 50.0))
    with pytest.raises(ValueError, match="radii"):
        render_chain(**{**ok, "radii": [10.0, -1.0]})
    with pytest.raises(ValueError, match="joint_angles"):
        render_chain(**{**ok, "joint_angles": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="joint_angles"):
        render_chain(**{**ok, "joint_angles": np.zeros(3)})
    with pytest.raises(ValueError, match="lengths"):
        render_chain(**{**ok, "lengths": [60.0, 0.0]})
    with pytest.raises(ValueError, match="finite"):
        render_chain(**{**ok, "lengths": [60.0, np.nan]})
    with pytest.raises(ValueError, match="length"):
        render_chain(**{**ok, "radii": [[30.0, 5.0], [8.0, 8.0]], "lengths": [20.0, 60.0]})
    with pytest.raises(ValueError, match="base_xy"):
        render_chain(**{**ok, "base_xy": np.zeros((2, 2))})
    with pytest.raises(ValueError, match="image_size"):
        render_chain(**ok, image_size=(0, 100))
    with pytest.raises(TypeError, match="image_size"):
        render_chain(**ok, image_size=(320.5, 240))
    with pytest.raises(ValueError, match="object_rgb"):
        render_chain(**ok, object_rgb=(1.5, 0.0, 0.0))
    with pytest.raises(TypeError, match="seed"):
        render_chain(**ok, seed="abc")
    with pytest.raises(ValueError, match="noise_sigma"):
        render_chain(**ok, noise_sigma=-0.1)
    with pytest.raises(TypeError, match="occluder"):
        render_chain(**ok, occluder="ellipse")
    with pytest.raises(ValueError, match="shape"):
        Occluder(start_frame=0, end_frame=5, start_xy=(0, 0), end_xy=(1, 1), shape="star")
    with pytest.raises(ValueError, match="start_frame"):
        Occluder(start_frame=5, end_frame=5, start_xy=(0, 0), end_xy=(1, 1))
    with pytest.raises(ValueError, match="size"):
        Occluder(start_frame=0, end_frame=5, start_xy=(0, 0), end_xy=(1, 1), size=(3.0, -1.0))
    with pytest.raises(ValueError, match="rgb"):
        Background(rgb=(0.1, 0.2))
    with pytest.raises(ValueError, match="direction"):
        Lighting(direction=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="curvature"):
        render_elastic_rod(length=100.0, radius=5.0, curvature=[0.0, 0.07], base_xy=(50, 50))
    with pytest.raises(ValueError, match="radius"):
        render_elastic_rod(length=100.0, radius=-5.0, curvature=[0.0], base_xy=(50, 50))
    with pytest.raises(ValueError, match="n_links"):
        random_chain(0)
    with pytest.raises(ValueError, match="frames"):
        robot_arm_2link(frames=1)
    with pytest.raises(ValueError, match="could not fit"):
        finger_3link(frames=4, image_size=(64, 48))
    with pytest.raises(ValueError, match="distinct"):
        capsule_signed_distance(np.zeros((3, 2)), (1.0, 1.0), (1.0, 1.0), 2.0)


def test_module_does_not_import_cv2_or_torch():
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(syn))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    assert not names & {"cv2", "torch", "scipy"}


# --------------------------------------------------------------------------- #
# Box links (link_shape="box") and the box_arm preset
# --------------------------------------------------------------------------- #
def _rounded_box_ref(p: np.ndarray, a, b, h: float, c: float) -> np.ndarray:
    """Textbook rounded-rectangle distance: the bar from ``h`` before ``a`` to ``h``
    past ``b``, half-width ``h``, corner radius ``c`` (untapered links only)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    e = b - a
    L = np.linalg.norm(e)
    ux, nx = e / L, np.array([-e[1], e[0]]) / L
    q = p - 0.5 * (a + b)
    loc = np.stack([np.abs(q @ ux) - (0.5 * L + h - c), np.abs(q @ nx) - (h - c)], axis=-1)
    return (np.linalg.norm(np.maximum(loc, 0.0), axis=-1) + np.minimum(loc.max(axis=-1), 0.0) - c)


def _flat_render(**kw):
    """No noise, blur or shading: a pixel's colour tells its coverage alpha."""
    args = dict(image_size=(W, H), object_rgb=(1.0, 1.0, 1.0), background=(0.0, 0.0, 0.0),
                lighting=Lighting(ambient=1.0, diffuse=0.0), noise_sigma=0.0, blur_sigma=0.0,
                link_shape="box")
    args.update(kw)
    return render_chain(**args)


def test_capsule_default_output_unchanged():
    q = np.stack([np.linspace(0, 0.9, 3)], axis=1)
    kw = dict(lengths=[40.0, 30.0], radii=[[9.0, 7.0], [7.0, 5.0]], joint_angles=q,
              base_xy=(20.3, 30.6), base_angle=0.3, image_size=(96, 72),
              shadow=Shadow(offset=(3.0, 4.0)), noise_sigma=4 / 255, seed=7)
    ref = render_chain(**kw)
    # box-only options are ignored for capsules
    s = render_chain(**kw, link_shape="capsule", corner=0.9, bevel=0.1, hub=2.0)
    assert s.frames.tobytes() == ref.frames.tobytes()
    assert s.labels_full.tobytes() == ref.labels_full.tobytes()
    assert ref.info["link_shape"] == "capsule" and "corner" not in ref.info
    box = render_chain(**kw, link_shape="box")
    assert box.info["link_shape"] == "box" and box.info["corner"] == 0.3
    assert np.any(box.labels_full != ref.labels_full)


@pytest.mark.parametrize("angle", [0.0, 0.7])
def test_box_signed_distance_at_hand_computed_points(angle):
    # bar from (90, 90) to (170, 110) before rounding (h = 10 past each vertex),
    # corner radius 0.5 * 10 = 5: rounded-corner centres at (95, 95), (165, 105)...
    a, b = np.array([100.0, 100.0]), np.array([160.0, 100.0])
    pts = np.array([[130.0, 100.0], [130.0, 104.0], [130.0, 113.0], [95.0, 100.0],
                    [85.0, 100.0], [90.0, 90.0], [170.0, 110.0], [92.0, 92.0], [175.0, 100.0]])
    expect = [-10.0, -6.0, 3.0, -5.0, 5.0, 5 * math.sqrt(2) - 5, 5 * math.sqrt(2) - 5,
              3 * math.sqrt(2) - 5, 5.0]
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    o = np.array([30.0, -20.0])
    tr = lambda x: (x - a) @ rot.T + a + o  # noqa: E731  rigid motion of the whole scene
    d = syn.box_signed_distance(tr(pts), tr(a), tr(b), 10.0, corner=0.5)
    np.testing.assert_allclose(d, expect, atol=1e-9)
    # the corner of the unrounded rectangle is outside, the inner point near it inside
    assert d[5] > 0 > d[7]


@pytest.mark.parametrize("ha,hb,corner", [(10.0, 10.0, 0.3), (14.0, 7.0, 0.6), (6.0, 12.0, 1.0)])
def test_box_signed_distance_exact(ha, hb, corner):
    rng = np.random.default_rng(1)
    a, b = np.array([10.0, -5.0]), np.array([70.0, 30.0])
    p = rng.uniform(-40, 120, size=(600, 2))
    d = syn.box_signed_distance(p, a, b, ha, hb, corner=corner)
    # reference: the rounded shape is the inner trapezoid dilated by c, so
    # d = (signed distance to the inner trapezoid, from dense boundary samples) - c
    e = b - a
    L = np.linalg.norm(e)
    ux, nx = e / L, np.array([-e[1], e[0]]) / L
    m = (hb - ha) / (L + ha + hb)
    s, c = math.hypot(1.0, m), corner * min(ha, hb)
    u0, u1 = -ha + c, L + hb - c
    wa, wb = ha + c * (m - s), hb - c * (m + s)
    poly = np.array([[u0, -wa], [u0, wa], [u1, wb], [u1, -wb]])
    P = a + poly[:, :1] * ux + poly[:, 1:] * nx
    t = np.linspace(0.0, 1.0, 800, endpoint=False)[:, None]
    bd = np.concatenate([P[i] + t * (P[(i + 1) % 4] - P[i]) for i in range(4)])
    dist = np.linalg.norm(p[:, None] - bd[None], axis=-1).min(axis=1)
    cross = np.stack([(P[(i + 1) % 4] - P[i])[0] * (p - P[i])[:, 1]
                      - (P[(i + 1) % 4] - P[i])[1] * (p - P[i])[:, 0] for i in range(4)])
    inside = np.all(cross >= 0, axis=0) | np.all(cross <= 0, axis=0)
    ref = np.where(inside, -dist, dist) - c
    np.testing.assert_allclose(d, ref, atol=0.02)  # the sampling step is < 0.15 px
    if ha == hb:
        np.testing.assert_allclose(d, _rounded_box_ref(p, a, b, ha, c), atol=1e-9)
    # the analytic unit normal is the gradient (eikonal), also inside
    h = 1e-5
    f = lambda x: syn.box_signed_distance(x, a, b, ha, hb, corner=corner)  # noqa: E731
    gx_num = (f(p + [h, 0]) - f(p - [h, 0])) / (2 * h)
    gy_num = (f(p + [0, h]) - f(p - [0, h])) / (2 * h)
    _, gx, gy = syn._box_sdf_parts(p[:, 0], p[:, 1], a, b, ha, hb, corner)
    smooth = np.abs(np.hypot(gx_num, gy_num) - 1.0) < 1e-4  # off the medial axis
    assert smooth.mean() > 0.95
    np.testing.assert_allclose(np.hypot(gx, gy), 1.0, atol=1e-12)
    np.testing.assert_allclose(gx[smooth], gx_num[smooth], atol=1e-5)
    np.testing.assert_allclose(gy[smooth], gy_num[smooth], atol=1e-5)


def test_box_with_full_corner_is_a_capsule():
    rng = np.random.default_rng(2)
    a, b = np.array([5.0, 5.0]), np.array([50.0, -20.0])
    p = rng.uniform(-30, 80, size=(500, 2))
    np.testing.assert_allclose(syn.box_signed_distance(p, a, b, 9.0, corner=1.0),
                               capsule_signed_distance(p, a, b, 9.0), atol=1e-9)


def test_box_hub_coverage_and_labels():
    # link 1 (h = 12) along +x to the joint (120, 60), link 2 (h = 8) down from it
    kw = dict(lengths=[60.0, 60.0], radii=[12.0, 8.0], joint_angles=[[math.pi / 2]],
              base_xy=(60.0, 60.0), corner=0.5)
    s = _flat_render(**kw, hub=18.2 / 12.0)  # hub radius 18.2 px
    lab = s.labels_full[0]
    # (120, 42): 18 px above the joint, 6 px above link 1, 10 px beyond link 2's end:
    # only the hub covers it, d = -0.2, so the alpha (= pixel value) is 0.7
    assert lab[42, 120] == 1
    assert abs(s.frames[0, 42, 120, 0] / 255.0 - 0.7) < 0.01
    # (130, 74): inside the hub (d = -1), closer to link 2's flank (2 px) than to link
    # 1's rounded corner (2.94 px): it belongs to link 2
    assert lab[74, 130] == 2
    assert lab[40, 120] == 0  # 20 px from the joint: outside the hub
    plain = _flat_render(**kw, hub=0.0).labels_full[0]
    assert plain[42, 120] == 0 and plain[74, 130] == 0
    # the default hub (the wider half-width) lies inside the wider link's end square
    np.testing.assert_array_equal(_flat_render(**kw).labels_full[0], plain)
    # a single bar: unrounded corner at (132, 48), corner arc of radius 6 about (126, 54)
    s1 = _flat_render(lengths=[60.0], radii=[12.0], joint_angles=np.zeros((1, 0)),
                      base_xy=(60.0, 60.0), corner=0.5)
    assert s1.labels_full[0, 49, 131] == 0  # d = |(5, 5)| - 6 = 1.07: cut off by the rounding
    assert s1.labels_full[0, 54, 126] == 1
    d = math.hypot(4.0, 4.0) - 6.0  # pixel (130, 50): 0.34 px inside the corner arc
    assert s1.labels_full[0, 50, 130] == 1
    assert abs(s1.frames[0, 50, 130, 0] / 255.0 - (0.5 - d)) < 0.01


def test_box_chain_labels_are_nearest_link_and_joints_are_vertices():
    T = 3
    q = np.stack([np.linspace(0.3, 1.2, T), np.linspace(-0.2, -1.0, T)], axis=1)
    L, h, hub = [70.0, 60.0, 55.0], [12.0, 10.0, 8.0], 1.3
    s = render_chain(lengths=L, radii=h, joint_angles=q, base_xy=(50.3, 70.6), base_angle=0.2,
                     image_size=(W, H), background=FLAT, noise_sigma=0.0, seed=0,
                     link_shape="box", corner=0.4, hub=hub)
    v = chain_vertices(L, q, (50.3, 70.6), 0.2)
    np.testing.assert_allclose(s.link_axes, v, atol=1e-12)
    np.testing.assert_allclose(s.joints, v[:, 1:-1], atol=1e-12)
    np.testing.assert_allclose(s.radii, np.stack([h, h], axis=1))
    grid = _pixel_grid()
    for t in range(T):
        d = np.stack([_rounded_box_ref(grid, v[t, k], v[t, k + 1], h[k], 0.4 * h[k])
                      for k in range(3)])
        hubs = [np.linalg.norm(grid - v[t, j + 1], axis=-1) - hub * max(h[j], h[j + 1])
                for j in range(2)]
        union = np.minimum(d.min(0), np.minimum(*hubs))
        ref = np.where(union < 0, d.argmin(0) + 1, 0)
        srt = np.sort(d, axis=0)
        ambiguous = (np.abs(srt[1] - srt[0]) < 1e-9) | (np.abs(union) < 1e-9)
        assert not np.any((ref != s.labels_full[t]) & ~ambiguous)
        assert (np.minimum(*hubs) < d.min(0) - 1).sum() > 20  # the hubs do stick out
        assert set(np.unique(s.labels_full[t])) == {0, 1, 2, 3}


def test_box_shading_flat_face_bevelled_edge():
    albedo = np.array([0.9, 0.6, 0.3])
    light = Lighting(direction=(0.0, -0.6, 0.8), ambient=0.2, diffuse=0.8)
    s = render_chain(lengths=[150.0], radii=[15.0], joint_angles=np.zeros((1, 0)),
                     base_xy=(80.0, 120.0), image_size=(W, H), object_rgb=albedo,
                     background=FLAT, lighting=light, noise_sigma=0.0, blur_sigma=0.0,
                     link_shape="box", bevel=0.4)
    col = s.frames[0, 104:137, 155, 0].astype(np.float64) / 255.0  # y = 104..136 at mid-link
    v = np.arange(104, 137) - 120.0
    flat = np.abs(v) <= 15 - 6 - 0.5  # the face: more than bevel * h = 6 px from the edge
    np.testing.assert_allclose(col[flat], albedo[0] * (0.2 + 0.8 * 0.8), atol=0.6 / 255)
    # the bevel facing the light (top, -y) is brighter than the face, the other darker
    assert col[v == -13][0] > col[v == 0][0] + 0.02
    assert col[v == 13][0] < col[v == 0][0] - 0.1


def test_box_arm_preset():
    s = box_arm(frames=12, seed=0, image_size=(240, 180))
    assert s.name == "box_arm_2link" and s.n_links == 2 and s.info["link_shape"] == "box"
    assert 0.1 <= s.info["corner"] <= 0.6 and s.info["hub"] == 1.0
    lab = s.labels_full
    m = 8
    assert lab[:, :m].max() == 0 and lab[:, -m:].max() == 0
    assert lab[:, :, :m].max() == 0 and lab[:, :, -m:].max() == 0
    assert set(np.unique(lab)) == {0, 1, 2}
    nstraight = s.info["straight_frames"]
    assert np.all(s.joint_angles[:nstraight] == 0) and np.abs(s.joint_angles[-1]).min() > 0
    np.testing.assert_array_equal(s.joints, s.link_axes[:, 1:-1])
    occ = box_arm(3, frames=16, seed=1, occluder=True, image_size=(240, 180))
    assert occ.n_links == 3 and len(occ.info["occluders"]) == 1
    assert (occ.occluder & (occ.labels_full > 0)).sum() > 0
    assert np.all(occ.labels[occ.occluder] == 0)


def test_box_arm_deterministic_and_varied():
    a = box_arm(frames=3, seed=4, image_size=(240, 180))
    b = box_arm(frames=3, seed=4, image_size=(240, 180))
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.link_axes, b.link_axes)
    shapes, metallic = set(), set()
    for seed in range(6):
        s = box_arm(3, frames=2, seed=seed)
        assert np.all((s.lengths >= 60) & (s.lengths <= 100))
        assert np.all((s.radii >= 7) & (s.radii <= 15))
        assert np.all(s.radii[:, 0] == s.radii[:, 1])
        assert np.all(np.diff(s.radii[:, 0]) <= 0)  # later links no wider
        lum = s.frames[0].astype(float) @ np.array([0.299, 0.587, 0.114])
        assert abs(lum[s.labels_full[0] > 0].mean() - lum[s.labels_full[0] == 0].mean()) > 25
        shapes.add((tuple(np.round(s.lengths, 3)), round(s.info["corner"], 6)))
        metallic.add(s.info["metallic"])
    assert len(shapes) == 6 and metallic == {True, False}


def test_box_bad_arguments_raise_clear_errors():
    ok = dict(lengths=[60.0, 60.0], radii=[10.0, 8.0], joint_angles=np.zeros((1, 1)),
              base_xy=(50.0, 50.0), image_size=(64, 48))
    with pytest.raises(ValueError, match="link_shape"):
        render_chain(**ok, link_shape="sphere")
    with pytest.raises(TypeError, match="link_shape"):
        render_chain(**ok, link_shape=1)
    for bad in (0.0, -0.2, 1.5, math.nan):
        with pytest.raises(ValueError, match="corner"):
            render_chain(**ok, link_shape="box", corner=bad)
    with pytest.raises(TypeError, match="corner"):
        render_chain(**ok, link_shape="box", corner="round")
    with pytest.raises(ValueError, match="bevel"):
        render_chain(**ok, link_shape="box", bevel=0.0)
    with pytest.raises(ValueError, match="hub"):
        render_chain(**ok, link_shape="box", hub=-1.0)
    with pytest.raises(ValueError, match="radii"):
        render_chain(**{**ok, "radii": [10.0, 0.0]}, link_shape="box")
    # a taper that is too steep for a capsule is fine for a box
    render_chain(**{**ok, "radii": [[30.0, 5.0], [8.0, 8.0]], "lengths": [20.0, 60.0]},
                 link_shape="box")
    with pytest.raises(ValueError, match="half_width_a"):
        syn.box_signed_distance(np.zeros((3, 2)), (0.0, 0.0), (5.0, 0.0), -2.0)
    with pytest.raises(ValueError, match="corner"):
        syn.box_signed_distance(np.zeros((3, 2)), (0.0, 0.0), (5.0, 0.0), 2.0, corner=2.0)
    with pytest.raises(ValueError, match="distinct"):
        syn.box_signed_distance(np.zeros((3, 2)), (1.0, 1.0), (1.0, 1.0), 2.0)
    with pytest.raises(ValueError, match="n_links"):
        box_arm(0)
    with pytest.raises(TypeError, match="n_links"):
        box_arm(2.0)
    with pytest.raises(ValueError, match="frames"):
        box_arm(frames=1)
    with pytest.raises(TypeError, match="seed"):
        box_arm(seed="abc")
    with pytest.raises(ValueError, match="could not fit"):
        box_arm(frames=4, image_size=(64, 48))


@pytest.mark.parametrize("seed", [0, 1])  # cut along x and along y
def test_cut_at_base_puts_the_base_end_out_of_the_image(seed):
    seq = syn.finger_3link(seed=seed, frames=12)
    cut = syn.cut_at_base(seq, 0.3)
    x0, x1, y0, y1 = cut.info["crop"]
    W, H = cut.image_size
    assert (W, H) == (x1 - x0, y1 - y0) and (W < seq.image_size[0] or H < seq.image_size[1])
    np.testing.assert_array_equal(cut.frames, seq.frames[:, y0:y1, x0:x1])
    np.testing.assert_array_equal(cut.labels, seq.labels[:, y0:y1, x0:x1])
    np.testing.assert_allclose(cut.joints + [x0, y0], seq.joints)
    np.testing.assert_allclose(cut.link_axes + [x0, y0], seq.link_axes)
    base, first = cut.link_axes[:, 0], cut.link_axes[:, 1]
    for t in range(cut.n_frames):
        # the base end and 30 % of the base link lie outside, the first joint inside
        for f in (0.0, 0.29):
            x, y = base[t] + f * (first[t] - base[t])
            assert not (-0.5 <= x < W - 0.5 and -0.5 <= y < H - 0.5)
        x, y = first[t]
        assert 0 <= x < W and 0 <= y < H
        # the base link touches the border: its pixels reach the crop's edge
        lab = cut.labels_full[t] == 1
        assert lab[0].any() or lab[-1].any() or lab[:, 0].any() or lab[:, -1].any()
    with pytest.raises(ValueError, match="fraction"):
        syn.cut_at_base(seq, 1.0)
