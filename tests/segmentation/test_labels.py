import numpy as np
import pytest
import torch

from torch_artseg.models.part import GlobalDeformation, PartParams, Pose, Shape
from torch_artseg.segmentation.labels import AxisSegment, capsules, label_pixels


def test_label_pixels_bisects_two_capsules_and_ignores_far_pixels():
    mask = np.zeros((60, 100), bool)
    mask[20:40, 5:95] = True
    mask[0:6, 0:6] = True  # far from every capsule: an occluder's pixels
    segs = [AxisSegment(1, np.array([10.0, 30.0]), np.array([50.0, 30.0]), 10.0),
            AxisSegment(2, np.array([50.0, 30.0]), np.array([90.0, 30.0]), 10.0)]
    lab = label_pixels(mask, segs)
    assert lab.dtype == np.uint8
    assert (lab[:, :49][mask[:, :49] & (np.arange(60)[:, None] > 10)] == 1).all()
    assert (lab[:, 51:][mask[:, 51:]] == 2).all()
    assert (lab[0:6, 0:6] == 0).all()
    assert (lab[~mask] == 0).all()


def test_label_pixels_errors():
    with pytest.raises(ValueError):
        label_pixels(np.zeros((3, 4, 2), bool), [])
    with pytest.raises(ValueError):
        label_pixels(np.ones((4, 4), bool), [AxisSegment(300, np.zeros(2), np.ones(2), 1.0)])


def test_capsules_cut_at_joint():
    dt = torch.float64
    one = torch.ones(2, dtype=dt)
    p = PartParams(Pose(torch.tensor([[0.0, 0.0], [0.0, 100.0]], dtype=dt), torch.zeros(2, dtype=dt)),
                   Shape(one, 5 * one, 30 * one, None, one),
                   GlobalDeformation(0 * one, 0 * one, -one, one), None)

    class J:
        a, b, side_a, side_b = 1, 2, 1, -1

    segs = capsules(p, [1, 2], [(J(), torch.tensor([0.0, 50.0], dtype=dt))])
    np.testing.assert_allclose(segs[0].start, [0.0, -25.0])
    np.testing.assert_allclose(segs[0].end, [0.0, 50.0])  # cut at the joint
    np.testing.assert_allclose(segs[1].start, [0.0, 50.0])
    np.testing.assert_allclose(segs[1].end, [0.0, 125.0])
    assert segs[0].half_width == pytest.approx(5.0)


def _reference_labels(mask, segs, margin):
    """Brute force: each mask pixel takes the part of nearest capsule surface (px) among the
    capsules it lies within ``margin`` of their half-widths outside of; none: 0."""
    H, W = mask.shape
    out = np.zeros((H, W), np.uint8)
    for yy in range(H):
        for xx in range(W):
            if not mask[yy, xx]:
                continue
            best, lab = np.inf, 0
            for s in segs:
                v, r = s.vertices(), s.vertex_widths()
                sd = np.inf
                for k in range(len(v) - 1):
                    a, b = v[k], v[k + 1]
                    ab = b - a
                    t = np.clip(((xx - a[0]) * ab[0] + (yy - a[1]) * ab[1]) / max(ab @ ab, 1e-12), 0, 1)
                    q = a + t * ab
                    sd = min(sd, np.hypot(xx - q[0], yy - q[1]) - (r[k] + t * (r[k + 1] - r[k])))
                if sd <= margin * s.half_width and sd < best:
                    best, lab = sd, s.part
            out[yy, xx] = lab
    return out


def test_label_pixels_nearest_surface_of_unequal_and_tapered_parts():
    """A pixel takes the part whose surface is nearest in pixels: near the joint of a thin
    (hw 5) and a thick (hw 15) part, a pixel 4 px from the thin axis and 12.6 px from the
    thick one is inside both and deeper in the thick part (in half-widths it is
    deeper in the thin one: the rule before session 12 gave it to the thin part)."""
    mask = np.ones((50, 120), bool)
    segs = [AxisSegment(1, np.array([10.0, 25.0]), np.array([60.0, 25.0]), 5.0),
            AxisSegment(2, np.array([60.0, 25.0]), np.array([110.0, 25.0]), 15.0)]
    lab = label_pixels(mask, segs)
    # pixel (x 48, y 29): 4 px from the thin axis (signed distance -1 px, -0.2 half-widths),
    # 12.6 px from the thick axis's end at x = 60 (-2.4 px, -0.16 half-widths)
    assert np.hypot(60 - 48, 29 - 25) - 15 == pytest.approx(-2.35, abs=0.01)
    assert lab[29, 48] == 2
    # far inside the thin part
    assert lab[25, 20] == 1
    # a tapered part: half-width 4 at its start, 12 at its end
    taper = AxisSegment(3, np.array([10.0, 25.0]), np.array([100.0, 25.0]), 8.0, widths=np.array([4.0, 12.0]))
    lab = label_pixels(mask, [taper], margin=0.0)
    assert lab[25 + 10, 95] == 3 and lab[25 + 10, 15] == 0  # 10 px off the axis: inside at the wide end only
    with pytest.raises(ValueError, match="widths"):
        AxisSegment(3, np.zeros(2), np.ones(2), 1.0, widths=np.ones(3)).vertex_widths()


def test_label_pixels_windows_equal_the_brute_force_rule():
    """The windowed labelling (finite margin) gives the brute-force nearest-surface labels,
    the margin test included, on random bent, tapered capsules of unequal widths."""
    rng = np.random.default_rng(5)
    mask = rng.random((40, 60)) < 0.7
    segs = []
    for part in (1, 2, 3):
        v = rng.uniform([5, 5], [55, 35], size=(4, 2))
        segs.append(AxisSegment(part, v[0], v[-1], float(rng.uniform(2, 6)), v[1:-1], rng.uniform(1.5, 7, size=4)))
    for margin in (0.0, 1.0, 2.5):
        np.testing.assert_array_equal(label_pixels(mask, segs, margin=margin), _reference_labels(mask, segs, margin))
    np.testing.assert_array_equal(label_pixels(mask, segs, margin=np.inf), _reference_labels(mask, segs, np.inf))


def test_capsules_widths_follow_the_taper():
    dt = torch.float64
    one = torch.ones(1, dtype=dt)
    p = PartParams(Pose(torch.zeros(1, 2, dtype=dt), torch.zeros(1, dtype=dt)),
                   Shape(one, 10 * one, 50 * one, None, one),
                   GlobalDeformation(0.4 * one, 0 * one, -one, one), None)
    (seg,) = capsules(p, [1], n_axis=5)
    w = seg.vertex_widths()
    # axis from y = -40 to 40; half-width 10 (1 + 0.4 y / 50)
    np.testing.assert_allclose(w, 10 * (1 + 0.4 * np.linspace(-40, 40, 5) / 50))
