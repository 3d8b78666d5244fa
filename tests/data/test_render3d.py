"""Tests of the 3D chain renderer: ground truth consistent with the projected geometry."""

from __future__ import annotations

import math

import pytest
import torch

from torch_artseg.data.render3d import (
    Sequence3D,
    chain_3d,
    chain_vertices_3d,
    finger_3link_3d,
    link_frames,
    ray_capsule,
    render_chain_3d,
    tilted_camera,
)
from torch_artseg.models.part import part_points

F64 = torch.float64
SMALL = dict(image_size=(112, 84), focal=140.0, frames=4)


@pytest.fixture(scope="module")
def finger30() -> Sequence3D:
    return finger_3link_3d(tilt=math.radians(30.0), seed=3, **SMALL)


def test_tilted_camera_geometry():
    tgt = torch.tensor([5.0, -3.0, 0.0], dtype=F64)
    for tilt in (0.0, math.radians(30.0)):
        cam = tilted_camera(tgt, tilt=tilt, distance=200.0, focal=300.0, image_size=(320, 240))
        optical_axis = cam.rotation[2]
        assert math.isclose(float(optical_axis @ torch.tensor([0.0, 0.0, 1.0], dtype=F64)), math.cos(tilt),
                            abs_tol=1e-12)
        px = cam.project(tgt[None, None])[0, 0]
        assert torch.allclose(px, torch.tensor([159.5, 119.5], dtype=F64), atol=1e-9)
        assert math.isclose(float((cam.center - tgt).norm()), 200.0, rel_tol=1e-12)
    cam0 = tilted_camera(tilt=0.0)
    # at tilt 0 world +x is image right and world +y image down
    d = cam0.project(torch.tensor([[[0.0, 0, 0], [10.0, 0, 0], [0, 10.0, 0]]], dtype=F64))[0]
    assert float(d[1, 0] - d[0, 0]) > 0 and abs(float(d[1, 1] - d[0, 1])) < 1e-9
    assert float(d[2, 1] - d[0, 1]) > 0 and abs(float(d[2, 0] - d[0, 0])) < 1e-9
    with pytest.raises(ValueError):
        tilted_camera(tilt=math.pi / 2)
    with pytest.raises(ValueError):
        tilted_camera(distance=0.0)


def test_ray_capsule_analytic():
    # capsule along x at the origin, radius 2; rays along +z from z = -10
    a = torch.tensor([-5.0, 0.0, 0.0], dtype=F64)
    b = torch.tensor([5.0, 0.0, 0.0], dtype=F64)
    o = torch.tensor([[0.0, 0.0, -10.0], [0.0, 1.0, -10.0], [6.0, 0.0, -10.0], [0.0, 3.0, -10.0],
                      [8.0, 0.0, -10.0]], dtype=F64)
    d = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(5, 3)
    t, dist, tc = ray_capsule(o, d, a, b, torch.full((5,), 2.0, dtype=F64))
    assert math.isclose(float(t[0]), 8.0, abs_tol=1e-12)  # body, straight on
    assert math.isclose(float(t[1]), 10.0 - math.sqrt(3.0), abs_tol=1e-12)  # body, off-centre
    assert math.isclose(float(t[2]), 10.0 - math.sqrt(3.0), abs_tol=1e-12)  # cap sphere at x = 5
    assert math.isinf(float(t[3])) and math.isinf(float(t[4]))  # misses
    assert torch.allclose(dist, torch.tensor([0.0, 1.0, 1.0, 3.0, 3.0], dtype=F64), atol=1e-12)
    assert torch.allclose(tc, torch.full((5,), 10.0, dtype=F64), atol=1e-12)


def test_sequence_shapes_and_frames(finger30):
    s = finger30
    T, K = 4, 3
    W, H = SMALL["image_size"]
    assert s.frames.shape == (T, H, W, 3) and s.frames.dtype == torch.uint8
    assert s.labels.shape == (T, H, W) and s.labels.dtype == torch.uint8
    assert s.coverage.shape == (T, H, W) and s.coverage.dtype == torch.float32
    assert s.vertices.shape == (T, K + 1, 3) and s.joints.shape == (T, K - 1, 3)
    assert s.joints_px.shape == (T, K - 1, 2)
    assert set(torch.unique(s.labels).tolist()) == {0, 1, 2, 3}
    assert s.n_frames == T and s.n_links == K and s.image_size == (W, H)
    assert math.isclose(s.tilt, math.radians(30.0))
    # radii unequal (a finger)
    assert float(s.radii[0]) > float(s.radii[1]) > float(s.radii[2])
    # the object is brighter than the background and the image is noisy
    f = s.frames.to(F64).mean(-1)
    assert float(f[s.labels > 0].mean()) > float(f[s.labels == 0].mean()) + 50
    gray = finger_3link_3d(tilt=math.radians(30.0), seed=3, rgb=False, **SMALL)
    assert gray.frames.shape == (T, H, W)
    assert torch.equal(gray.labels, s.labels)


def test_seed_determinism():
    a = chain_3d(2, seed=5, **SMALL)
    b = chain_3d(2, seed=5, **SMALL)
    c = chain_3d(2, seed=6, **SMALL)
    assert torch.equal(a.frames, b.frames) and torch.equal(a.vertices, b.vertices)
    assert not torch.equal(a.vertices, c.vertices)


def test_labels_match_silhouette_and_coverage(finger30):
    s = finger30
    obj = s.labels > 0
    assert torch.equal(obj, s.visible > 0)
    mismatch = (obj != (s.coverage >= 0.5)).sum()
    assert int(mismatch) <= 2  # float32 rounding of coverage exactly at 0.5 only
    # anti-aliased band: partial coverage only next to the outline
    partial = (s.coverage > 0.02) & (s.coverage < 0.98)
    assert int(partial.sum()) > 0
    assert int((partial & ~obj).sum()) > 0 and int((partial & obj).sum()) > 0


def test_labels_vs_projected_geometry(finger30):
    s = finger30
    cam = s.camera
    T, K = s.n_frames, s.n_links
    H, W = s.labels.shape[1:]
    for k in range(K):
        # points on the visible upper surface along the middle half of each link: label k + 1
        f = torch.linspace(0.3, 0.7, 7, dtype=F64)
        a, b = s.vertices[:, k], s.vertices[:, k + 1]
        axis_pts = a[:, None] + f[None, :, None] * (b - a)[:, None]  # (T, 7, 3)
        px = cam.project(axis_pts).round().long()
        inside = (px[..., 0] >= 0) & (px[..., 0] < W) & (px[..., 1] >= 0) & (px[..., 1] < H)
        assert bool(inside.all())
        lab = s.labels[torch.arange(T)[:, None], px[..., 1], px[..., 0]]
        assert bool((lab == k + 1).all()), (k, lab)
    # points well outside every capsule project to background
    centres = s.link_centres
    x_axis = s.link_rotations[..., 0]
    far = centres + (s.radii[None, :, None] + 6.0) * x_axis  # 6 mm beside each link, in the plane
    px = cam.project(far.reshape(T, -1, 3)).round().long()
    lab = s.labels[torch.arange(T)[:, None], px[..., 1], px[..., 0]]
    assert bool((lab == 0).all())


def test_joints_project_inside_silhouette(finger30):
    s = finger30
    T = s.n_frames
    assert torch.allclose(s.joints_px, s.camera.project(s.joints), atol=1e-9)
    px = s.joints_px.round().long()
    lab = s.labels[torch.arange(T)[:, None], px[..., 1], px[..., 0]]
    assert bool((lab > 0).all())
    # each joint is one of the two links it joins
    for j in range(s.n_links - 1):
        assert bool(((lab[:, j] == j + 1) | (lab[:, j] == j + 2)).all())
    # joints lie in the plane z = 0 and at the link ends
    assert torch.allclose(s.joints[..., 2], torch.zeros_like(s.joints[..., 2]))
    seg = (s.vertices[:, 1:] - s.vertices[:, :-1]).norm(dim=-1)
    assert torch.allclose(seg, s.lengths.expand_as(seg), atol=1e-9)


def test_link_frames_and_part_params(finger30):
    s = finger30
    R = s.link_rotations
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=F64), atol=1e-12)
    y = (s.vertices[:, 1:] - s.vertices[:, :-1]) / s.lengths[None, :, None]
    assert torch.allclose(R[..., 1], y, atol=1e-12)
    assert torch.allclose(R[..., 2], torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand_as(R[..., 2]))
    p = s.link_part_params()
    T, K = s.n_frames, s.n_links
    assert p.pose.translation.shape == (T * K, 3)
    assert torch.allclose(p.rotation_matrix(), R.reshape(T * K, 3, 3), atol=1e-9)
    # the superquadric's tip along +y reaches the capsule's end: vertex + radius
    tip = part_points(p, torch.tensor([[0.0, math.pi / 2]], dtype=F64))[:, 0]
    want = (s.vertices[:, 1:] + s.radii[None, :, None] * y).reshape(T * K, 3)
    assert torch.allclose(tip, want, atol=1e-9)


def test_chain_vertices_and_frames():
    L = torch.tensor([10.0, 5.0], dtype=F64)
    q = torch.tensor([[math.pi / 2]], dtype=F64)
    v = chain_vertices_3d(L, q, torch.zeros(1, 2, dtype=F64), torch.zeros(1, dtype=F64))
    assert torch.allclose(v[0], torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [10.0, 5.0, 0]], dtype=F64), atol=1e-12)
    c, R = link_frames(v)
    assert torch.allclose(c[0, 1], torch.tensor([10.0, 2.5, 0.0], dtype=F64))
    assert torch.allclose(R[0, 1, :, 0], torch.tensor([1.0, 0.0, 0.0], dtype=F64), atol=1e-12)  # x = y cross z
    with pytest.raises(ValueError):
        chain_vertices_3d(L, torch.zeros(1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64), torch.zeros(1, dtype=F64))


def test_render_errors():
    cam = tilted_camera()
    v = torch.zeros(1, 3, 3, dtype=F64)
    v[0, 1, 0] = 10.0
    v[0, 2, 0] = 20.0
    with pytest.raises(ValueError):
        render_chain_3d(v, torch.tensor([2.0], dtype=F64), cam)  # radii do not match K = 2
    with pytest.raises(ValueError):
        render_chain_3d(v, torch.tensor([2.0, -1.0], dtype=F64), cam)
    with pytest.raises(TypeError):
        render_chain_3d(v, torch.tensor([2.0, 1.0], dtype=F64), "camera")
    behind = v.clone()
    behind[..., 2] = -400.0
    with pytest.raises(ValueError):
        render_chain_3d(behind, torch.tensor([2.0, 1.0], dtype=F64), cam)
    with pytest.raises(ValueError):
        chain_3d(0)
    with pytest.raises(TypeError):
        finger_3link_3d(frames=2.5)
