"""Synthetic 3D point-cloud sequences (torch_artseg.data.synthetic3d): geometry and ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torch_artseg.data.synthetic3d import (
    axis_angle_matrix,
    chain_2link_cloud,
    chain_3link_cloud,
    elastic_rod_cloud,
    render_chain_cloud,
    render_rod_cloud,
)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def test_clean_chain_points_lie_on_their_link_and_outside_the_others():
    seq = chain_3link_cloud(frames=6, seed=3, n_points=1500, noise=0.0)
    assert seq.points.shape == (6, 1500, 3) and seq.labels.shape == (6, 1500)
    assert seq.joints.shape == (6, 2, 3) and seq.link_axes.shape == (6, 4, 3)
    for t in (0, 5):
        for k in range(3):
            own = seq.labels[t] == k + 1
            assert own.sum() > 200
            d = _segment_distance(seq.points[t][own], seq.link_axes[t, k], seq.link_axes[t, k + 1])
            np.testing.assert_allclose(d, seq.radii[k], atol=1e-9)  # on its own capsule's surface
            for m in range(3):  # never inside another link (the union's surface)
                dm = _segment_distance(seq.points[t][own], seq.link_axes[t, m], seq.link_axes[t, m + 1])
                assert np.all(dm >= seq.radii[m] * (1 - 1e-6))
        # joints are the shared vertices, link lengths are kept
        np.testing.assert_allclose(np.linalg.norm(np.diff(seq.link_axes[t], axis=0), axis=1), seq.lengths)
        np.testing.assert_allclose(seq.joints[t], seq.link_axes[t, 1:3])


def test_noise_is_one_percent_of_size_and_seeded():
    a = chain_2link_cloud(frames=3, seed=5, n_points=3000)
    b = chain_2link_cloud(frames=3, seed=5, n_points=3000)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, chain_2link_cloud(frames=3, seed=6, n_points=3000).points)
    assert a.size == pytest.approx(a.lengths.sum() + a.radii[0] + a.radii[-1])
    assert a.noise == pytest.approx(0.01 * a.size)
    clean = chain_2link_cloud(frames=3, seed=5, n_points=3000, noise=0.0)
    # same draws up to the noise: the residual is the noise itself
    res = a.points - clean.points
    assert np.std(res) == pytest.approx(a.noise, rel=0.05)


def test_joint_angles_and_hinge_axes_reproduce_the_relative_rotations():
    seq = chain_3link_cloud(frames=20, seed=1, n_points=400)
    for t in (0, 10, 19):
        for j in range(2):
            R0, R1 = seq.link_rotations[t, j], seq.link_rotations[t, j + 1]
            expect = axis_angle_matrix(seq.hinge_axes[t, j], seq.joint_angles[t, j]) @ R0
            np.testing.assert_allclose(R1, expect, atol=1e-12)
            assert abs(seq.hinge_axes[t, j] @ R0[:, 1]) < 1e-12  # hinge perpendicular to the link
    # non-parallel hinges by default: the two axes differ (in the frame of link 2)
    # the first hinge axis is fixed in link 1 and is also fixed in link 2 (it is the rotation
    # axis between them); compare both hinges in the frame of link 2
    h0 = seq.link_rotations[5, 1].T @ seq.hinge_axes[5, 0]
    h1 = seq.link_rotations[5, 1].T @ seq.hinge_axes[5, 1]
    assert math.degrees(math.acos(min(1.0, abs(h0 @ h1)))) > 30.0


def test_motion_starts_straight_then_bends():
    seq = chain_2link_cloud(frames=40, seed=0)
    straight = seq.info["straight_frames"]
    assert np.all(seq.joint_angles[:straight] == 0)
    assert math.radians(55) <= np.abs(seq.joint_angles[-1, 0]) <= math.radians(85)


def test_view_dependent_scan_keeps_the_side_facing_the_viewer():
    view = np.array([0.0, 0.0, 1.0])
    seq = chain_2link_cloud(frames=2, seed=2, n_points=800, view=view, noise=0.0)
    assert np.all(seq.normals[0] @ view > 0)
    assert seq.info["view"] == [0.0, 0.0, 1.0]


def test_rod_is_a_smooth_arc_without_joints():
    seq = elastic_rod_cloud(frames=12, seed=4, n_points=1500, noise=0.0)
    assert seq.n_links == 1 and seq.joints.shape == (12, 0, 3) and np.all(seq.labels == 1)
    t = 11
    cl = seq.centreline[t]
    # every clean point lies at one radius from the (densely sampled) centreline
    d = np.min(np.linalg.norm(seq.points[t][:, None] - cl[None], axis=-1), axis=1)
    assert np.all(np.abs(d - seq.radii[0]) < 0.05 * seq.radii[0])
    # constant curvature: equal turning between equally spaced tangents
    tan = np.diff(cl, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    turn = np.arccos(np.clip((tan[1:] * tan[:-1]).sum(1), -1, 1))
    assert np.ptp(turn) < 1e-6
    assert turn.sum() == pytest.approx(abs(seq.info["bend_angles"][t]), rel=0.05)


def test_input_errors():
    base = dict(base_rotations=np.eye(3)[None], base_positions=np.zeros((1, 3)))
    with pytest.raises(ValueError, match="radius below half"):
        render_chain_cloud(lengths=[1.0], radii=[0.6], hinge_axes=np.zeros((0, 3)), joint_angles=np.zeros((1, 0)),
                           **base)
    with pytest.raises(ValueError, match="joint_angles"):
        render_chain_cloud(lengths=[1.0, 1.0], radii=[0.1, 0.1], hinge_axes=[[0, 0, 1.0]],
                           joint_angles=np.zeros((1, 2)), **base)
    with pytest.raises(ValueError, match="perpendicular"):
        render_chain_cloud(lengths=[1.0, 1.0], radii=[0.1, 0.1], hinge_axes=[[0, 1.0, 0]],
                           joint_angles=np.zeros((1, 1)), **base)
    with pytest.raises(ValueError, match="rotation"):
        render_rod_cloud(length=2.0, radius=0.1, bend_angles=[0.0], base_rotations=2 * np.eye(3)[None],
                         base_positions=np.zeros((1, 3)))
    with pytest.raises(TypeError, match="seed"):
        chain_2link_cloud(seed="x")
    with pytest.raises(ValueError, match="view"):
        chain_2link_cloud(view=[0, 0, 0])
