import json
import math

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_artseg.geometry.projection import (
    Extrinsics,
    OccludingContour,
    OrthographicCamera,
    PerspectiveCamera,
    load_intrinsics,
    look_at,
    occluding_contour,
    occluding_contour_mask,
)

F64 = torch.float64


def rot3(axis_angle):
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3) via the matrix exponential."""
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )
    return torch.linalg.matrix_exp(K)


def sphere_grid(center, radius, U=61, V=120):
    dtype = center.dtype
    u = torch.linspace(-math.pi / 2, math.pi / 2, U, dtype=dtype)
    v = torch.arange(V, dtype=dtype) * (2 * math.pi / V)
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    n = torch.stack([torch.cos(uu) * torch.cos(vv), torch.cos(uu) * torch.sin(vv), torch.sin(uu)], -1)
    return center + radius * n, n


def K_matrix(fx=500.0, fy=400.0, cx=320.0, cy=240.0, skew=0.0, dtype=F64):
    return torch.tensor([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


# ----------------------------------------------------------------------------- perspective


def test_perspective_hand_computed():
    cam = PerspectiveCamera(K_matrix())
    X = torch.tensor([[1.0, 2.0, 10.0], [0.0, 0.0, 3.0], [-2.0, 1.0, 4.0]], dtype=F64)
    expected = torch.tensor([[370.0, 320.0], [320.0, 240.0], [70.0, 340.0]], dtype=F64)
    torch.testing.assert_close(cam.project(X), expected)
    # a translation along z changes depth
    cam_t = PerspectiveCamera(K_matrix(), translation=torch.tensor([0.0, 0.0, 5.0], dtype=F64))
    torch.testing.assert_close(cam_t.project(torch.tensor([[1.0, 2.0, 5.0]], dtype=F64)), expected[:1])
    # skew adds s * y / z to the column
    cam_s = PerspectiveCamera(K_matrix(skew=10.0))
    torch.testing.assert_close(cam_s.project(X[:1]), expected[:1] + torch.tensor([[2.0, 0.0]], dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_perspective_matches_direct_formula_batched(dtype):
    rng = np.random.default_rng(0)
    B, N = 3, 20
    R = Rotation.random(B, random_state=1).as_matrix()
    t = rng.normal(size=(B, 3)) + np.array([0, 0, 8.0])
    K = np.stack([K_matrix(400 + 50 * b, 380 + 20 * b, 300 + b, 200 - b, skew=2.0 * b).numpy() for b in range(B)])
    X = rng.normal(size=(B, N, 3))
    Xc = X @ R.transpose(0, 2, 1) + t[:, None]
    x, y = Xc[..., 0] / Xc[..., 2], Xc[..., 1] / Xc[..., 2]
    u = K[:, None, 0, 0] * x + K[:, None, 0, 1] * y + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * y + K[:, None, 1, 2]
    ref = np.stack([u, v], -1)
    cam = PerspectiveCamera(
        torch.tensor(K, dtype=dtype), torch.tensor(R, dtype=dtype), torch.tensor(t, dtype=dtype)
    )
    out = cam.project(torch.tensor(X, dtype=dtype))
    assert out.shape == (B, N, 2) and out.dtype == dtype
    tol = 1e-9 if dtype == F64 else 2e-3
    np.testing.assert_allclose(out.numpy(), ref, atol=tol, rtol=0)
    # batched == loop
    for b in range(B):
        cam_b = PerspectiveCamera(cam.K[b], cam.rotation[b], cam.translation[b])
        one = cam_b.project(torch.tensor(X[b], dtype=dtype))
        torch.testing.assert_close(out[b], one)
    # one batch of cameras, shared points: broadcast
    shared = cam.project(torch.tensor(X[0], dtype=dtype))
    assert shared.shape == (B, N, 2)
    torch.testing.assert_close(shared[0], out[0])


def test_perspective_matches_opencv():
    rng = np.random.default_rng(2)
    rvec = np.array([0.2, -0.3, 0.1])
    tvec = np.array([0.1, -0.2, 6.0])
    K = K_matrix(600, 610, 320.5, 239.5).numpy()
    X = rng.normal(size=(30, 3))
    ref, _ = cv2.projectPoints(X, rvec, tvec, K, None)
    R = cv2.Rodrigues(rvec)[0]
    cam = PerspectiveCamera(torch.tensor(K), torch.tensor(R), torch.tensor(tvec))
    np.testing.assert_allclose(cam.project(torch.tensor(X)).numpy(), ref[:, 0], atol=1e-8)


def test_perspective_to_camera_center_view_directions():
    R = torch.tensor(Rotation.from_rotvec([0.3, 0.5, -0.2]).as_matrix())
    t = torch.tensor([0.5, -1.0, 4.0], dtype=F64)
    cam = PerspectiveCamera(K_matrix(), R, t)
    X = torch.randn(2, 7, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    Xc = cam.to_camera(X)
    torch.testing.assert_close((Xc - t) @ R, X)
    C = cam.center
    torch.testing.assert_close(cam.to_camera(C[None]), torch.zeros(1, 3, dtype=F64), atol=1e-12, rtol=0)
    d = cam.view_directions(X)
    assert d.shape == X.shape
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(2, 7, dtype=F64))
    lam = (X - C).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(C + lam * d, X)


def test_perspective_gradcheck():
    g = torch.Generator().manual_seed(3)
    X = (torch.randn(5, 3, generator=g, dtype=F64) + torch.tensor([0, 0, 6.0], dtype=F64)).requires_grad_()
    aa = torch.tensor([0.1, -0.2, 0.3], dtype=F64, requires_grad=True)
    t = torch.tensor([0.2, 0.1, 0.5], dtype=F64, requires_grad=True)
    f = torch.tensor([500.0, 450.0, 3.0, 320.0, 240.0], dtype=F64, requires_grad=True)

    def fn(X, aa, t, f):
        zero, one = torch.zeros((), dtype=F64), torch.ones((), dtype=F64)
        K = torch.stack(
            [torch.stack([f[0], f[2], f[3]]), torch.stack([zero, f[1], f[4]]), torch.stack([zero, zero, one])]
        )
        return PerspectiveCamera(K, rot3(aa), t).project(X)

    assert torch.autograd.gradcheck(fn, (X, aa, t, f))
    assert torch.autograd.gradcheck(lambda X: PerspectiveCamera(K_matrix()).view_directions(X), (X,))


# ----------------------------------------------------------------------------- orthographic


def test_orthographic_hand_computed_and_ignores_depth():
    cam = OrthographicCamera(scale=2.0, principal_point=(10.0, 20.0))
    X = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, -50.0], [0.0, 0.0, 0.0]], dtype=F64)
    torch.testing.assert_close(cam.project(X), torch.tensor([[12.0, 24.0], [12.0, 24.0], [10.0, 20.0]], dtype=F64))
    R = torch.tensor(Rotation.from_rotvec([0.4, -0.7, 0.2]).as_matrix())
    cam = OrthographicCamera(R, torch.tensor([1.0, 2.0, 3.0], dtype=F64), 3.5, (100.0, 50.0))
    Y = torch.randn(9, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    d = cam.view_directions(Y)
    torch.testing.assert_close(d, R[2].expand(9, 3))
    shift = torch.linspace(-5, 5, 9, dtype=F64)[:, None]
    torch.testing.assert_close(cam.project(Y + shift * d), cam.project(Y))
    # hand formula
    Yc = Y @ R.T + torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    torch.testing.assert_close(cam.project(Y), 3.5 * Yc[:, :2] + torch.tensor([100.0, 50.0], dtype=F64))
    torch.testing.assert_close(cam.to_camera(Y), Yc)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_orthographic_batched_equals_loop(dtype):
    R = torch.tensor(Rotation.random(4, random_state=5).as_matrix(), dtype=dtype)
    t = torch.randn(4, 3, dtype=dtype, generator=torch.Generator().manual_seed(2))
    s = torch.tensor([1.0, 2.0, 0.5, 3.0], dtype=dtype)
    pp = torch.randn(4, 2, dtype=dtype, generator=torch.Generator().manual_seed(3))
    X = torch.randn(4, 6, 3, dtype=dtype, generator=torch.Generator().manual_seed(4))
    cam = OrthographicCamera(R, t, s, pp)
    out = cam.project(X)
    assert out.dtype == dtype and out.shape == (4, 6, 2)
    for b in range(4):
        cam_b = OrthographicCamera(R[b], t[b], float(s[b]), tuple(pp[b].tolist()))
        torch.testing.assert_close(out[b], cam_b.project(X[b]))
    assert cam.view_directions(X).shape == (4, 6, 3)


def test_orthographic_gradcheck():
    g = torch.Generator().manual_seed(6)
    X = torch.randn(2, 4, 3, generator=g, dtype=F64, requires_grad=True)
    aa = torch.tensor([0.3, 0.1, -0.4], dtype=F64, requires_grad=True)
    t = torch.randn(3, generator=g, dtype=F64, requires_grad=True)
    s = torch.tensor(2.5, dtype=F64, requires_grad=True)
    pp = torch.tensor([3.0, 4.0], dtype=F64, requires_grad=True)
    fn = lambda X, aa, t, s, pp: OrthographicCamera(rot3(aa), t, s, pp).project(X)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (X, aa, t, s, pp))


# ----------------------------------------------------------------------------- look_at


def test_look_at():
    eye = torch.tensor([3.0, -4.0, 2.0], dtype=F64)
    target = torch.tensor([0.5, 0.5, -0.5], dtype=F64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    ext = look_at(eye, target, up)
    assert isinstance(ext, Extrinsics)
    R, t = ext
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64))
    torch.testing.assert_close(torch.linalg.det(R), torch.tensor(1.0, dtype=F64))
    cam = PerspectiveCamera(K_matrix(), R, t)
    torch.testing.assert_close(cam.center, eye)
    torch.testing.assert_close(cam.project(target[None]), torch.tensor([[320.0, 240.0]], dtype=F64))
    assert float(cam.to_camera(target[None])[0, 2]) > 0  # in front
    # world up appears towards the top of the image (smaller row)
    above = cam.project((target + 0.1 * up)[None])
    assert float(above[0, 1]) < 240.0
    ortho = OrthographicCamera(R, t, 2.0, (5.0, 6.0))
    torch.testing.assert_close(ortho.project(target[None]), torch.tensor([[5.0, 6.0]], dtype=F64))
    # batched == loop
    eyes = torch.randn(5, 3, dtype=F64, generator=torch.Generator().manual_seed(0)) * 4
    Rb, tb = look_at(eyes, target, up)
    assert Rb.shape == (5, 3, 3) and tb.shape == (5, 3)
    for i in range(5):
        Ri, ti = look_at(eyes[i], target, up)
        torch.testing.assert_close(Rb[i], Ri)
        torch.testing.assert_close(tb[i], ti)
    with pytest.raises(ValueError, match="parallel"):
        look_at(torch.zeros(3, dtype=F64), torch.tensor([0.0, 0.0, 2.0], dtype=F64), up)
    with pytest.raises(ValueError, match="eye"):
        look_at(target, target, up)


# ----------------------------------------------------------------------------- contours


def test_occluding_contour_mask():
    _, n = sphere_grid(torch.zeros(3, dtype=F64), 1.0, U=5, V=8)  # latitudes -90, -45, 0, 45, 90 deg
    n = n.reshape(-1, 3)
    d = OrthographicCamera().view_directions(n)  # along +z: the equator is the contour
    m = occluding_contour_mask(5.0 * n, d)
    expected = (n[:, 2].abs() < 1e-12)
    assert torch.equal(m, expected) and int(m.sum()) == 8
    assert int(occluding_contour_mask(n, d, tol=1.0).sum()) == n.shape[0]
    with pytest.raises(ValueError, match="tol"):
        occluding_contour_mask(n, d, tol=-0.1)


def _angles_cover(pix, center, bins=36):
    ang = torch.atan2(pix[:, 1] - center[1], pix[:, 0] - center[0])
    hist = torch.histc(ang, bins=bins, min=-math.pi, max=math.pi)
    return bool((hist > 0).all())


def test_occluding_contour_sphere_orthographic():
    c = torch.tensor([0.3, -0.2, 0.5], dtype=F64)
    r = 1.3
    pts, nrm = sphere_grid(c, r)
    R, t = look_at(torch.tensor([4.0, 2.0, 3.0], dtype=F64), c, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    cam = OrthographicCamera(R, t, 50.0, (320.0, 240.0))
    out = occluding_contour(pts, nrm, cam, wrap_v=True)
    assert isinstance(out, OccludingContour)
    P = out.points[out.mask]
    assert P.shape[0] > 100 and bool(out.mask.all())
    # on the sphere, in the plane through the centre perpendicular to the view direction
    torch.testing.assert_close((P - c).norm(dim=-1), torch.full((P.shape[0],), r, dtype=F64), atol=2e-3 * r, rtol=0)
    assert float(((P - c) @ R[2]).abs().max()) < 2e-3 * r
    # a circle of radius scale * r around the projected centre
    pc = cam.project(c[None])[0]
    rad = (out.pixels[out.mask] - pc).norm(dim=-1)
    torch.testing.assert_close(rad, torch.full_like(rad, 50.0 * r), atol=2e-3 * 50.0 * r, rtol=0)
    assert _angles_cover(out.pixels[out.mask], pc)
    # interpolated normals are perpendicular to the rays
    assert float((out.normals[out.mask] @ R[2]).abs().max()) < 2e-3


def test_occluding_contour_sphere_perspective():
    c = torch.tensor([1.0, 0.5, -0.5], dtype=F64)
    r, D, f = 1.0, 5.0, 400.0
    direction = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    eye = c + D * direction / direction.norm()
    R, t = look_at(eye, c, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    cam = PerspectiveCamera(K_matrix(f, f, 320.0, 240.0), R, t)
    pts, nrm = sphere_grid(c, r)
    out = occluding_contour(pts, nrm, cam, wrap_v=True)
    P = out.points[out.mask]
    assert P.shape[0] > 100
    # 3D: tangent cone from the eye, (X - c) . (X - eye) = 0 and |X - eye| = sqrt(D^2 - r^2)
    assert float(((P - c) * (P - eye)).sum(-1).abs().max()) < 5e-3 * r * D
    torch.testing.assert_close(
        (P - eye).norm(dim=-1), torch.full((P.shape[0],), math.sqrt(D**2 - r**2), dtype=F64), atol=5e-3 * r, rtol=0
    )
    # image: on the optical axis the silhouette is a circle of radius f r / sqrt(D^2 - r^2)
    rad = (out.pixels[out.mask] - torch.tensor([320.0, 240.0], dtype=F64)).norm(dim=-1)
    expected = f * r / math.sqrt(D**2 - r**2)
    torch.testing.assert_close(rad, torch.full_like(rad, expected), atol=3e-3 * expected, rtol=0)
    assert _angles_cover(out.pixels[out.mask], (320.0, 240.0))
    # perspective rays are not parallel: the contour is the small circle nearer the eye, not the
    # great circle perpendicular to the optical axis
    assert float(((P - c) @ R[2]).mean()) < -0.1 * r


def test_occluding_contour_batched_equals_loop():
    c = torch.tensor([0.0, 0.0, 0.0], dtype=F64)
    pts, nrm = sphere_grid(c, 1.0, U=21, V=40)
    eyes = torch.tensor([[0.0, 0.0, 6.0], [4.0, 1.0, 0.5], [0.5, 3.0, -2.5]], dtype=F64)
    R, t = look_at(eyes, c, torch.tensor([0.3, 0.2, 1.0], dtype=F64))
    K = torch.stack([K_matrix(300.0 + 100 * i, 300.0, 10.0, 20.0) for i in range(3)])
    cam = PerspectiveCamera(K, R, t)
    out = occluding_contour(pts, nrm, cam, wrap_v=True)
    assert out.points.shape[0] == 3 and out.mask.shape == out.points.shape[:2]
    counts = out.mask.sum(-1)
    for i in range(3):
        one = occluding_contour(pts, nrm, PerspectiveCamera(K[i], R[i], t[i]), wrap_v=True)
        n = int(one.mask.sum())
        assert int(counts[i]) == n and bool(one.mask.all())
        torch.testing.assert_close(out.points[i, :n], one.points)
        torch.testing.assert_close(out.normals[i, :n], one.normals)
        torch.testing.assert_close(out.pixels[i, :n], one.pixels)
        assert not bool(out.mask[i, n:].any())
        assert bool((out.points[i, n:] == 0).all())


def test_occluding_contour_no_crossing_and_wrap():
    # a flat patch facing the camera has no contour
    u, v = torch.meshgrid(torch.linspace(0, 1, 4, dtype=F64), torch.linspace(0, 1, 5, dtype=F64), indexing="ij")
    pts = torch.stack([u, v, torch.zeros_like(u)], -1)
    nrm = torch.zeros_like(pts)
    nrm[..., 2] = 1.0
    out = occluding_contour(pts, nrm, OrthographicCamera())
    assert out.points.shape == (0, 3) and out.mask.shape == (0,)
    # a sphere viewed along +y: the contour is the great circle y = 0 (longitudes 0 and 180 deg);
    # with longitudes offset by half a step, the v = 0 half lies on the seam edge (last -> first)
    U, V = 11, 16
    uu, vv = torch.meshgrid(
        torch.linspace(-math.pi / 2, math.pi / 2, U, dtype=F64), (torch.arange(V, dtype=F64) + 0.5) * (2 * math.pi / V),
        indexing="ij",
    )
    n = torch.stack([torch.cos(uu) * torch.cos(vv), torch.cos(uu) * torch.sin(vv), torch.sin(uu)], -1)
    cam = OrthographicCamera(*look_at(torch.tensor([0.0, -5.0, 0.0], dtype=F64), torch.zeros(3, dtype=F64),
                                      torch.tensor([0.0, 0.0, 1.0], dtype=F64)))
    a = occluding_contour(n, n, cam, wrap_v=True)
    b = occluding_contour(n, n, cam, wrap_v=False)
    Pa, Pb = a.points[a.mask], b.points[b.mask]
    assert float(Pa[:, 1].abs().max()) < 1e-12  # exactly on y = 0 (linear in sin v across the edge)
    assert int((Pa[:, 0] > 0.1).sum()) >= U - 4 and int((Pa[:, 0] < -0.1).sum()) >= U - 4
    assert int((Pb[:, 0] > 0.1).sum()) == 0 and int((Pb[:, 0] < -0.1).sum()) >= U - 4


def test_occluding_contour_gradcheck():
    pts0, n0 = sphere_grid(torch.zeros(3, dtype=F64), 1.0, U=7, V=9)
    eye = torch.tensor([4.0, 1.0, 1.5], dtype=F64, requires_grad=True)
    c = torch.tensor([0.1, -0.1, 0.2], dtype=F64, requires_grad=True)
    rad = torch.tensor(1.2, dtype=F64, requires_grad=True)

    def fn(eye, c, rad):
        R, t = look_at(eye, c, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
        out = occluding_contour(c + rad * n0, n0, PerspectiveCamera(K_matrix(), R, t), wrap_v=True)
        return out.points, out.pixels

    assert torch.autograd.gradcheck(fn, (eye, c, rad))


# ----------------------------------------------------------------------------- intrinsics file


def test_load_intrinsics(tmp_path):
    K = [[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]]
    p = tmp_path / "k.json"
    p.write_text(json.dumps(K))
    out = load_intrinsics(p)
    assert out.shape == (3, 3) and out.dtype == F64
    torch.testing.assert_close(out, torch.tensor(K, dtype=F64))
    p.write_text(json.dumps({"K": K, "width": 640}))
    out32 = load_intrinsics(str(p), dtype=torch.float32)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32, torch.tensor(K))


@pytest.mark.parametrize(
    "content, match",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"intrinsics": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}), "key 'K'"),
        (json.dumps([[1, 0, 0], [0, 1, 0]]), "3x3"),
        (json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]), "3x3"),
        (json.dumps([[1, 0, "a"], [0, 1, 0], [0, 0, 1]]), "3x3"),
        (json.dumps([[True, 0, 0], [0, 1, 0], [0, 0, 1]]), "3x3"),
        (json.dumps(5), "3x3"),
        ("[[NaN, 0, 0], [0, 1, 0], [0, 0, 1]]", "finite"),
        (json.dumps([[1, 0, 0], [0, 1, 0], [0, 1, 1]]), "last row"),
        (json.dumps([[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), "fx"),
        (json.dumps([[1, 0, 0], [0.5, 1, 0], [0, 0, 1]]), r"K\[1\]\[0\]"),
    ],
)
def test_load_intrinsics_errors(tmp_path, content, match):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(ValueError, match=match):
        load_intrinsics(p)


def test_load_intrinsics_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_intrinsics(tmp_path / "nope.json")


# ----------------------------------------------------------------------------- input errors


def test_camera_input_errors():
    with pytest.raises(ValueError, match="rotation"):
        PerspectiveCamera(K_matrix(), 1.1 * torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="det"):
        OrthographicCamera(-torch.eye(3, dtype=F64))
    with pytest.raises(ValueError, match="last row"):
        PerspectiveCamera(torch.ones(3, 3, dtype=F64))
    with pytest.raises(ValueError, match="fx"):
        PerspectiveCamera(K_matrix(fx=-1.0))
    with pytest.raises(ValueError, match="K"):
        PerspectiveCamera(torch.eye(4, dtype=F64))
    with pytest.raises(TypeError):
        PerspectiveCamera(K_matrix(), translation=torch.zeros(3))
    with pytest.raises(ValueError, match="scale"):
        OrthographicCamera(scale=0.0)
    with pytest.raises(ValueError, match="principal_point"):
        OrthographicCamera(principal_point=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="translation"):
        OrthographicCamera(translation=torch.zeros(2, dtype=F64))
    cam = PerspectiveCamera(K_matrix())
    with pytest.raises(ValueError, match="points"):
        cam.project(torch.zeros(4, 2, dtype=F64))
    with pytest.raises(TypeError):
        cam.project(torch.zeros(4, 3))  # float32 points, float64 camera
    with pytest.raises(TypeError):
        cam.project(torch.zeros(4, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="normals"):
        occluding_contour(torch.zeros(3, 4, 3, dtype=F64), torch.zeros(3, 5, 3, dtype=F64), cam)
    # Python-number defaults follow the points' dtype
    assert OrthographicCamera().project(torch.zeros(2, 3)).dtype == torch.float32
    assert OrthographicCamera().project(torch.zeros(2, 3, dtype=F64)).dtype == F64
