"""Tests of fitting 3D superquadric parts through their projected occluding contour."""

from __future__ import annotations

import math

import pytest
import torch

from torch_artseg.data.render3d import chain_3d, tilted_camera
from torch_artseg.fitting.projected import (
    MotionPlane,
    ProjectedFitResult,
    backproject,
    fit_part_projected,
    init_projected,
    projected_contour,
    surface_grid,
)
from torch_artseg.geometry.projection import (
    OrthographicCamera,
    PerspectiveCamera,
    look_at,
)
from torch_artseg.geometry.rotations import matrix_to_quaternion
from torch_artseg.models.part import (
    GlobalDeformation,
    PartModel,
    PartParams,
    Pose,
    Shape,
)

F64 = torch.float64
PLANE = MotionPlane(torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.zeros(3, dtype=F64))


def tube(centre, angle, *, a1=9.0, a2=30.0, eps=(1.0, 0.3), b0=0.0, dtype=F64) -> PartParams:
    """Superquadric tubes in the plane z = 0, model y at ``angle`` (radians) from world x."""
    c = torch.as_tensor(centre, dtype=dtype).reshape(-1, 3)
    B = c.shape[0]
    ang = torch.as_tensor(angle, dtype=dtype).expand(B)
    y = torch.stack([torch.cos(ang), torch.sin(ang), torch.zeros_like(ang)], -1)
    z = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).expand(B, 3)
    x = torch.linalg.cross(y, z, dim=-1)
    q = matrix_to_quaternion(torch.stack([x, y, z], -1))
    one = torch.ones(B, dtype=dtype)
    e = torch.tensor(eps, dtype=dtype).expand(B, 2).clone()
    return PartParams(Pose(c, q), Shape(one, a1 * one, a2 * one, a1 * one, e),
                      GlobalDeformation(0 * one, b0 * one, -a2 / 3 * one, a2 / 3 * one), None)


def outline_points(p: PartParams, camera, grid=(64, 128)) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense 'data': midpoints of a fine projected outline, padded ``(B, N, 2)`` and mask."""
    pc = projected_contour(p, camera, grid=grid)
    mid = 0.5 * (pc.segments[:, :, 0] + pc.segments[:, :, 1])
    return mid, pc.mask


def axis_angle_deg(pa: PartParams, pb: PartParams) -> torch.Tensor:
    """Angle between the model y axes, modulo the superquadric's y -> -y symmetry."""
    ya, yb = pa.rotation_matrix()[:, :, 1], pb.rotation_matrix()[:, :, 1]
    return torch.rad2deg(torch.arccos((ya * yb).sum(-1).abs().clamp(max=1.0)))


@pytest.fixture(scope="module")
def cam30() -> PerspectiveCamera:
    return tilted_camera(tilt=math.radians(30.0), distance=250.0, focal=400.0, image_size=(320, 240))


# ----------------------------------------------------------------------------- outline


def test_sphere_outline_orthographic_and_perspective():
    one = torch.ones(1, dtype=F64)
    sphere = PartParams(Pose(torch.zeros(1, 3, dtype=F64), torch.tensor([[1.0, 0, 0, 0]], dtype=F64)),
                        Shape(one, 2 * one, 2 * one, 2 * one, torch.ones(1, 2, dtype=F64)),
                        GlobalDeformation(0 * one, 0 * one, -one, one), None)
    cam = OrthographicCamera(scale=10.0, principal_point=(50.0, 40.0))
    pc = projected_contour(sphere, cam, grid=(24, 48))
    seg = pc.segments[0][pc.mask[0]]
    r = (seg - torch.tensor([50.0, 40.0], dtype=F64)).norm(dim=-1)
    assert int(pc.mask.sum()) >= 40
    assert float((r - 20.0).abs().max()) < 0.1  # chords of the circle: within interpolation error
    # the segments chain into closed loops: every end point is shared by exactly two segments
    ends = seg.reshape(-1, 2)
    d = (ends[:, None] - ends[None]).norm(dim=-1)
    assert bool(((d < 1e-7).sum(-1) == 2).all())
    # perspective: a sphere of radius r at distance D on the optical axis has an image radius
    # f r / sqrt(D^2 - r^2)
    K = torch.tensor([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]], dtype=F64)
    camp = PerspectiveCamera(K, torch.eye(3, dtype=F64), torch.tensor([0.0, 0.0, 50.0], dtype=F64))
    seg = projected_contour(sphere, camp, grid=(32, 64)).segments[0]
    r = (seg.reshape(-1, 2) - torch.tensor([160.0, 120.0], dtype=F64)).norm(dim=-1)
    want = 400.0 * 2.0 / math.sqrt(50.0 ** 2 - 4.0)
    assert float((r - want).abs().max()) < 0.05


def test_outline_converges_with_grid(cam30):
    p = tube([[5.0, -3.0, 0.0]], 0.3, b0=0.01)
    data, mask = outline_points(p, cam30, grid=(128, 256))
    from torch_artseg.fitting.projected import _nearest_on_segments

    errs = []
    for g in ((12, 24), (24, 48), (48, 96)):
        pc = projected_contour(p, cam30, grid=g)
        near = _nearest_on_segments(data, pc.segments, pc.mask)
        errs.append(float(near.sq_dist[mask].mean().sqrt()))
    assert errs[0] > errs[1] > errs[2]
    assert errs[1] < 0.2 and errs[2] < 0.06  # pixels; second order in the grid spacing


def test_projected_contour_gradcheck():
    cam = tilted_camera(tilt=math.radians(25.0), distance=120.0, focal=200.0, image_size=(160, 120))
    base = tube([[2.0, -1.0, 0.5]], 0.4, a1=6.0, a2=15.0, eps=(0.9, 0.5), b0=0.02)
    topo = projected_contour(base, cam, grid=(6, 12)).mask

    def f(t, q, a1, a2, a3, eps, b0):
        p = PartParams(Pose(t, q), Shape(torch.ones_like(a1), a1, a2, a3, eps),
                       GlobalDeformation(torch.zeros_like(a1), b0, -a2 / 3, a2 / 3), None)
        pc = projected_contour(p, cam, grid=(6, 12))
        assert torch.equal(pc.mask, topo)  # same crossings: the test is about the smooth part
        return pc.segments[pc.mask]

    ins = (base.pose.translation, base.pose.rotation, base.shape.a1, base.shape.a2, base.shape.a3,
           base.shape.eps, base.deformation.b0)
    ins = tuple(x.detach().clone().requires_grad_(True) for x in ins)
    # the surface normals are central differences in (u, v): their rounding noise (~1e-11)
    # swamps a numerical derivative with a 1e-6 step, hence eps = 1e-4 (error O(eps^2))
    assert torch.autograd.gradcheck(f, ins, eps=1e-4, atol=1e-4, rtol=1e-3)


def test_projected_contour_batched_equals_single(cam30):
    p = tube([[5.0, -3.0, 0.0], [-10.0, 8.0, 3.0]], torch.tensor([0.3, -1.1], dtype=F64), b0=0.015)
    both = projected_contour(p, cam30)
    for i in range(2):
        one = projected_contour(p.select(slice(i, i + 1)), cam30)
        n = int(one.mask.sum())
        assert int(both.mask[i].sum()) == n
        assert torch.allclose(both.segments[i][both.mask[i]], one.segments[0][: n], atol=1e-10)


def test_backproject_round_trip(cam30):
    pix = torch.tensor([[[10.0, 20.0], [160.0, 100.0], [300.0, 230.0]]], dtype=F64)
    depth = torch.tensor([[100.0, 250.0, 400.0]], dtype=F64)
    X = backproject(cam30, pix, depth)
    assert torch.allclose(cam30.project(X), pix, atol=1e-9)
    assert torch.allclose(cam30.to_camera(X)[..., 2], depth, atol=1e-9)
    ext = look_at(torch.tensor([1.0, 2.0, -50.0], dtype=F64), torch.zeros(3, dtype=F64),
                  torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    ortho = OrthographicCamera(ext.rotation, ext.translation, 3.0, (50.0, 40.0))
    X = backproject(ortho, pix, depth)
    assert torch.allclose(ortho.project(X), pix, atol=1e-9)
    assert torch.allclose(ortho.to_camera(X)[..., 2], depth, atol=1e-9)


# ----------------------------------------------------------------------------- fitting


def test_round_trip_plane_tilted_perspective(cam30):
    truth = tube([[5.0, -3.0, 0.0]], 0.3, b0=0.012)
    data, mask = outline_points(truth, cam30)
    res = fit_part_projected(data, cam30, mask=mask, plane=PLANE)
    assert isinstance(res, ProjectedFitResult) and isinstance(res.model, PartModel)
    p = res.params
    assert float(res.rms[0]) < 0.3  # pixels (the grid's interpolation error is ~0.1 px)
    assert bool(res.converged[0])
    assert float((p.pose.translation - truth.pose.translation).norm()) < 0.3  # mm, part 60 mm long
    assert float(axis_angle_deg(p, truth)[0]) < 0.5
    assert abs(float(p.shape.a1[0]) - 9.0) < 0.2 and abs(float(p.shape.a2[0]) - 30.0) < 0.5
    # the bending angle (up to the sign the y -> -y symmetry gives it)
    assert abs(abs(float(p.bending_angle()[0])) - float(truth.bending_angle()[0])) < 0.03
    # the model's z axis is held to the hinge axis, the centre on the plane
    assert abs(float(p.rotation_matrix()[0, 2, 2].abs()) - 1.0) < 1e-9
    assert abs(float(p.pose.translation[0, 2])) < 1e-9


def test_round_trip_general_plane(cam30):
    """The same scene in a rotated world frame (plane normal not along z): same image, same fit."""
    Q = axis_rotation(torch.tensor([0.3, -0.5, 0.8], dtype=F64), 0.9)
    truth = tube([[5.0, -3.0, 0.0]], 0.3, b0=0.012)
    data, mask = outline_points(truth, cam30)
    shift = torch.tensor([10.0, -20.0, 5.0], dtype=F64)
    # world' = Q world + shift; camera' maps world' to the same camera frame
    R2 = cam30.rotation @ Q.T
    cam2 = PerspectiveCamera(cam30.K, R2, cam30.translation - R2 @ shift)
    plane2 = MotionPlane(Q @ PLANE.normal, Q @ PLANE.point + shift)
    res = fit_part_projected(data, cam2, mask=mask, plane=plane2)
    p = res.params
    assert float(res.rms[0]) < 0.3
    c_want = Q @ truth.pose.translation[0] + shift
    assert float((p.pose.translation[0] - c_want).norm()) < 0.3
    y_want = Q @ truth.rotation_matrix()[0, :, 1]
    assert float((p.rotation_matrix()[0, :, 1] @ y_want).abs()) > math.cos(math.radians(0.5))
    z_fit = p.rotation_matrix()[0, :, 2]
    assert float((z_fit @ plane2.normal).abs()) > 1 - 1e-9  # model z along the hinge axis


def axis_rotation(axis: torch.Tensor, angle: float) -> torch.Tensor:
    a = axis / axis.norm()
    K = torch.zeros(3, 3, dtype=axis.dtype)
    K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -a[2], a[1], a[2], -a[0], -a[1], a[0]
    return torch.eye(3, dtype=axis.dtype) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_round_trip_rendered_capsule(cam30):
    """Render a capsule by ray casting, extract its outline from the image, fit, compare."""
    from torch_artseg.io import extract_contour

    seq = chain_3d(1, frames=2, tilt=math.radians(30.0), seed=2, image_size=(200, 150), focal=250.0)
    pts = [torch.as_tensor(extract_contour(seq.labels[t].numpy() > 0, score=seq.coverage[t].numpy()))
           for t in range(2)]
    n = max(len(q) for q in pts)
    data = torch.zeros(2, n, 2, dtype=F64)
    mask = torch.zeros(2, n, dtype=torch.bool)
    for t, q in enumerate(pts):
        data[t, : len(q)] = q
        mask[t, : len(q)] = True
    res = fit_part_projected(data, seq.camera, mask=mask, plane=PLANE)
    truth = seq.link_part_params()
    p = res.params
    assert bool((res.rms < 1.0).all())  # pixels (a capsule is not a superquadric)
    assert bool(((p.pose.translation - truth.pose.translation).norm(dim=-1) < 1.0).all())  # mm (1 px ~ 1 mm)
    assert bool((axis_angle_deg(p, truth) < 1.0).all())
    assert bool(((p.shape.a1 - seq.radii[0]).abs() < 0.4).all())


def test_free_pose_recovers_from_perturbed_init(cam30):
    truth = tube([[5.0, -3.0, 0.0]], 0.3, b0=0.01)
    data, mask = outline_points(truth, cam30)
    init = tube([[6.0, -1.5, 0.0]], 0.38, a1=10.0, a2=27.0, b0=0.0)
    res = fit_part_projected(data, cam30, mask=mask, init=init)
    p = res.params
    assert float(res.rms[0]) < 0.3
    # the depth is held (size and depth trade off under perspective): unchanged from init
    z_init = cam30.to_camera(init.pose.translation[:, None])[0, 0, 2]
    z_fit = cam30.to_camera(p.pose.translation[:, None])[0, 0, 2]
    assert abs(float(z_fit - z_init)) < 1e-9
    # the centre's image is recovered
    c_img = cam30.project(p.pose.translation[:, None])[0, 0]
    assert float((c_img - cam30.project(truth.pose.translation[:, None])[0, 0]).norm()) < 0.5
    assert float(axis_angle_deg(p, truth)[0]) < 3.0


def test_init_needs_depth_for_free_perspective(cam30):
    data, mask = outline_points(tube([[0.0, 0.0, 0.0]], 0.0), cam30)
    with pytest.raises(ValueError, match="depth"):
        fit_part_projected(data, cam30, mask=mask)
    p = init_projected(data, cam30, mask=mask, depth=250.0)
    assert abs(float(cam30.to_camera(p.pose.translation[:, None])[0, 0, 2]) - 250.0) < 1e-9
    q = init_projected(data, cam30, mask=mask, plane=PLANE)
    assert abs(float(q.pose.translation[0, 2])) < 1e-9
    assert abs(float(q.shape.a1[0]) - 9.0) < 1.5 and abs(float(q.shape.a2[0]) - 30.0) < 4.0


def test_orthographic_fit():
    ext = look_at(torch.tensor([0.0, 100.0 * math.sin(0.5), -100.0 * math.cos(0.5)], dtype=F64),
                  torch.zeros(3, dtype=F64), torch.tensor([0.0, -1.0, 0.0], dtype=F64))
    cam = OrthographicCamera(ext.rotation, ext.translation, 2.0, (160.0, 120.0))
    truth = tube([[4.0, -2.0, 0.0]], -0.7, b0=0.0)
    data, mask = outline_points(truth, cam)
    res = fit_part_projected(data, cam, mask=mask, plane=PLANE)
    assert float(res.rms[0]) < 0.3
    assert float((res.params.pose.translation - truth.pose.translation).norm()) < 0.3
    assert float(axis_angle_deg(res.params, truth)[0]) < 0.5
    # free pose: the depth is not observable and stays where the init puts it (default 0);
    # from the fronto-parallel init the tilt out of the image plane trades off against the
    # length (weakly determined): the outline is matched, not necessarily the 3D pose
    res2 = fit_part_projected(data, cam, mask=mask)
    assert float(res2.rms[0]) < 1.0
    assert abs(float(cam.to_camera(res2.params.pose.translation[:, None])[0, 0, 2])) < 1e-9


def test_batched_equals_single(cam30):
    t1 = tube([[5.0, -3.0, 0.0]], 0.3, b0=0.01)
    t2 = tube([[-12.0, 6.0, 0.0]], -1.0, a1=7.0, a2=22.0)
    d1, m1 = outline_points(t1, cam30)
    d2, m2 = outline_points(t2, cam30)
    n1, n2 = int(m1.sum()), int(m2.sum())
    n = max(n1, n2)
    data = torch.zeros(2, n, 2, dtype=F64)
    mask = torch.zeros(2, n, dtype=torch.bool)
    data[0, :n1], data[1, :n2] = d1[0, :n1], d2[0, :n2]
    data[1, n2:] = 1e6  # padding may hold anything
    mask[0, :n1], mask[1, :n2] = True, True
    both = fit_part_projected(data, cam30, mask=mask, plane=PLANE, max_iter=15)
    for i, (d, m) in enumerate(((d1, m1), (d2, m2))):
        one = fit_part_projected(d, cam30, mask=m, plane=PLANE, max_iter=15)
        # equal up to rounding: sums over padded data round differently in the last bit, which
        # can move the convergence test by one step at its threshold
        assert torch.allclose(both.rms[i], one.rms[0], atol=1e-4)
        assert abs(int(both.iterations[i]) - int(one.iterations[0])) <= 1
        assert torch.allclose(both.params.pose.translation[i], one.params.pose.translation[0], atol=1e-3)
        assert torch.allclose(both.params.shape.a2[i], one.params.shape.a2[0], atol=1e-3)
    # the same item twice in a batch: the single fit, up to rounding (a batched sum may
    # round differently at each batch position, by SIMD alignment, on some CPUs; a tie
    # between two outline segments then goes either way and the path differs slightly)
    twice = fit_part_projected(torch.cat([d1, d1]), cam30, plane=PLANE, max_iter=15)
    one = fit_part_projected(d1, cam30, plane=PLANE, max_iter=15)
    assert torch.allclose(twice.params.pose.translation, one.params.pose.translation.expand(2, 3), atol=1e-3)
    assert torch.allclose(twice.rms, one.rms.expand(2), atol=1e-4)
    assert (twice.iterations - one.iterations).abs().max() <= 1


def test_float32_and_options(cam30):
    truth = tube([[5.0, -3.0, 0.0]], 0.3)
    data, mask = outline_points(truth, cam30)
    cam32 = PerspectiveCamera(cam30.K.float(), cam30.rotation.float(), cam30.translation.float())
    plane32 = MotionPlane(PLANE.normal.float(), PLANE.point.float())
    res = fit_part_projected(data.float(), cam32, mask=mask, plane=plane32, max_iter=40)
    assert res.params.pose.translation.dtype == torch.float32
    assert float(res.rms[0]) < 0.5
    # fit_shape=False holds the sizes at the init's
    init = init_projected(data, cam30, mask=mask, plane=PLANE)
    held = fit_part_projected(data, cam30, mask=mask, plane=PLANE, init=init, fit_shape=False, max_iter=5)
    assert torch.allclose(held.params.shape.a1, init.shape.a1) and torch.allclose(held.params.shape.a2, init.shape.a2)


def test_bad_inputs(cam30):
    data, mask = outline_points(tube([[0.0, 0.0, 0.0]], 0.0), cam30)
    with pytest.raises(ValueError):
        fit_part_projected(data[..., :1], cam30, plane=PLANE)
    with pytest.raises(TypeError):
        fit_part_projected(data, "camera", mask=mask, plane=PLANE)
    with pytest.raises(TypeError):
        fit_part_projected(data.float(), cam30, mask=mask, plane=PLANE)  # dtype mismatch
    with pytest.raises(TypeError):
        fit_part_projected(data, cam30, mask=mask, plane=PLANE, grid=(8.5, 16))
    with pytest.raises(ValueError):
        fit_part_projected(data, cam30, mask=mask, plane=PLANE, robust="tukey")
    with pytest.raises(TypeError):
        fit_part_projected(data, cam30, mask=mask, plane=PLANE, not_an_option=1)
    with pytest.raises(ValueError):
        fit_part_projected(data, cam30, mask=mask, plane=MotionPlane(torch.zeros(3, dtype=F64), PLANE.point))
    with pytest.raises(ValueError):
        fit_part_projected(data, cam30, mask=mask, init=tube([[0.0, 0.0, 0.0]] * 2, 0.0))  # batch 2 vs 1
    bad = data.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError):
        fit_part_projected(bad, cam30, plane=PLANE)
    with pytest.raises(ValueError):
        surface_grid((1, 8))
