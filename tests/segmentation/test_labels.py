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
