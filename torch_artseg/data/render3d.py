"""Image sequences of 3D articulated chains seen by a pinhole camera, with ground truth.

The 2D renderer (:mod:`torch_artseg.data.synthetic`) draws planar chains seen along their
hinge axes. This module renders the same kind of object as a **3D scene**: a chain of
capsule links (a cylinder with hemispherical caps, one radius per link, so the widths
are unequal) joined by hinges whose axes are all parallel, moving in the plane that the
hinge axes are normal to, seen by a :class:`~torch_artseg.geometry.projection.PerspectiveCamera`
tilted away from the hinge axes by a chosen angle. Images are produced by analytic
ray--capsule intersection in torch (no OpenCV), with Lambert + Blinn-Phong shading, a
~1 px anti-aliased silhouette, a slight blur and Gaussian sensor noise.

World frame and camera
----------------------
* World units are arbitrary (the presets use millimetres). The chain moves in the plane
  ``z = 0``; every hinge axis is the world ``z`` axis.
* :func:`tilted_camera` puts the camera at ``distance`` from ``target``: with ``tilt = 0``
  it sits on the ``-z`` side looking along ``+z`` (along the hinge axes), image ``x`` =
  world ``x``, image ``y`` (down) = world ``y``, so at ``tilt = 0`` a link direction at
  angle ``phi`` (radians from ``+x`` towards ``+y``) appears at angle ``phi`` on screen, as
  in the 2D renderer. ``tilt > 0`` rotates the camera position about the in-plane axis
  ``(cos tilt_axis, sin tilt_axis, 0)`` through ``target``, so the optical axis makes the
  angle ``tilt`` with the hinge axes.
* Pixels ``(x, y)`` = (column, row), origin at the centre of the top-left pixel; images
  are ``(H, W)``; ``image_size`` arguments are ``(W, H)``.

Links and their model frames
----------------------------
Link ``k`` (0-based, from the base) runs from chain vertex ``k`` to vertex ``k + 1``; its
model frame (the frame of a :class:`~torch_artseg.models.part.PartModel` of dim 3) has its
origin at the segment's midpoint, ``y`` along the link (base -> tip), ``z`` = the hinge axis
(world ``z``) and ``x = y cross z``; so the model's bending plane (x-y) is the motion plane.
The nearest superquadric is ``a1 = a3 = radius``, ``a2 = length / 2 + radius``
(:meth:`Sequence3D.link_part_params`).

Part ids in ``labels``: 0 background, ``1..K`` the links from the base; a pixel belongs to
the object when its ray meets the union of the capsules, and its id is the link whose axis
the ray passes closest to relative to the radius (``visible`` holds the link hit first).
Randomness comes only from ``seed`` (an ``int``, ``None`` or a :class:`torch.Generator`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..geometry.projection import PerspectiveCamera, look_at
from ..geometry.rotations import matrix_to_quaternion
from ..models.part import GlobalDeformation, PartParams, Pose, Shape

__all__ = [
    "Sequence3D",
    "chain_3d",
    "chain_vertices_3d",
    "finger_3link_3d",
    "link_frames",
    "ray_capsule",
    "render_chain_3d",
    "tilted_camera",
]

_LUMA = (0.299, 0.587, 0.114)


# --------------------------------------------------------------------------- #
# Containers
# --------------------------------------------------------------------------- #
@dataclass(frozen=True, eq=False)
class Sequence3D:
    """A rendered 3D chain sequence with its ground truth (``T`` frames, ``K`` links).

    Attributes:
        frames: ``(T, H, W, 3)`` (RGB) or ``(T, H, W)`` (grayscale) uint8 images.
        labels: ``(T, H, W)`` uint8 part ids (0 background, ``1..K`` from the base): the link
            the pixel's ray passes deepest into (smallest distance to the link's axis segment
            minus its radius), so at a joint the boundary between two links runs through the
            joint's image.
        visible: ``(T, H, W)`` uint8 the link the pixel's ray hits first (same background).
        coverage: ``(T, H, W)`` float32 anti-aliased object coverage in ``[0, 1]``; its 0.5
            level line is the exact silhouette outline (use it as the ``score`` of
            :func:`torch_artseg.io.extract_contour`).
        vertices: ``(T, K+1, 3)`` float64 chain vertices (base end, joints, tip), world units.
        joints: ``(T, K-1, 3)`` float64 internal joints (the hinge centres, in the plane z = 0).
        joints_px: ``(T, K-1, 2)`` float64 the joints projected by ``camera``, pixels.
        link_centres: ``(T, K, 3)`` float64 link model-frame origins (segment midpoints).
        link_rotations: ``(T, K, 3, 3)`` float64 model frame -> world rotations (columns x, y, z;
            see the module docstring).
        lengths: ``(K,)`` float64 segment lengths (joint to joint), world units.
        radii: ``(K,)`` float64 capsule radii, world units.
        joint_angles: ``(T, K-1)`` float64 relative joint angles, radians (0 = straight).
        base_angle: ``(T,)`` float64 direction of the first link in the plane, radians.
        camera: the :class:`PerspectiveCamera` (float64, unbatched).
        tilt: angle between the optical axis and the hinge axes, radians.
        name: short description; info: render parameters.
    """

    frames: Tensor
    labels: Tensor
    visible: Tensor
    coverage: Tensor
    vertices: Tensor
    joints: Tensor
    joints_px: Tensor
    link_centres: Tensor
    link_rotations: Tensor
    lengths: Tensor
    radii: Tensor
    joint_angles: Tensor
    base_angle: Tensor
    camera: PerspectiveCamera
    tilt: float
    name: str
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.labels.shape[0])

    @property
    def n_links(self) -> int:
        """Number of links ``K``."""
        return int(self.lengths.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels."""
        return int(self.labels.shape[2]), int(self.labels.shape[1])

    def link_part_params(self, *, eps: tuple[float, float] = (1.0, 0.3)) -> PartParams:
        """Ground-truth superquadric parameters of every link in every frame.

        Args:
            eps: keyword-only squareness ``(e1, e2)`` to report (a capsule is not a
                superquadric; default ``(1.0, 0.3)``: round cross-section, flat sides).

        Returns:
            :class:`PartParams` (dim 3) with batch ``T K``, frame-major (item ``t K + k`` is
            link ``k`` at frame ``t``): translation = link centre, rotation = the model
            frame's wxyz quaternion, ``a0 = 1``, ``a1 = a3 = radius``, ``a2 = length/2 + radius``,
            straight (``b0 = 0``), bending zone ``[-a2/3, a2/3]``, no local deformation.
        """
        T, K = self.n_frames, self.n_links
        c = self.link_centres.reshape(T * K, 3)
        q = matrix_to_quaternion(self.link_rotations.reshape(T * K, 3, 3))
        r = self.radii.repeat(T)
        a2 = (0.5 * self.lengths + self.radii).repeat(T)
        one = torch.ones_like(r)
        e = torch.tensor(eps, dtype=r.dtype, device=r.device).expand(T * K, 2).clone()
        zero = torch.zeros_like(r)
        return PartParams(Pose(c, q), Shape(one, r.clone(), a2, r.clone(), e),
                          GlobalDeformation(zero, zero.clone(), -a2 / 3, a2 / 3), None)


# --------------------------------------------------------------------------- #
# Geometry
# --------------------------------------------------------------------------- #
def _rodrigues(axis: Tensor, angle: float) -> Tensor:
    a = axis / axis.norm()
    Kx = torch.zeros(3, 3, dtype=axis.dtype, device=axis.device)
    Kx[0, 1], Kx[0, 2], Kx[1, 0], Kx[1, 2], Kx[2, 0], Kx[2, 1] = -a[2], a[1], a[2], -a[0], -a[1], a[0]
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    return eye + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * (Kx @ Kx)


def _check_finite_number(x: object, name: str, *, lo: float | None = None, lo_open: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"{name}: expected a real number, got {type(x).__name__}")
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite value, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name}: expected a value {'>' if lo_open else '>='} {lo}, got {v}")
    return v


def _check_image_size(image_size: object) -> tuple[int, int]:
    try:
        W, H = image_size  # type: ignore[misc]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"image_size: expected (W, H), got {image_size!r}") from exc
    for v in (W, H):
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"image_size: expected two ints (W, H), got {image_size!r}")
    if W < 8 or H < 8:
        raise ValueError(f"image_size: expected W, H >= 8, got {image_size!r}")
    return int(W), int(H)


def tilted_camera(target: Sequence[float] | Tensor = (0.0, 0.0, 0.0), *, tilt: float = 0.0,
                  distance: float = 250.0, focal: float = 400.0, image_size: tuple[int, int] = (320, 240),
                  tilt_axis: float = 0.0, dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> PerspectiveCamera:
    """A pinhole camera looking at ``target``, its optical axis ``tilt`` away from world ``z``.

    Args:
        target: ``(3,)`` world point on the optical axis (projects to the principal point).
        tilt: keyword-only, angle between the optical axis and the hinge axes (world ``z``),
            radians, in ``[0, pi/2)``; default 0 (looking along ``+z``).
        distance: camera centre to ``target``, world units, > 0 (default 250).
        focal: ``fx = fy`` in pixels, > 0 (default 400).
        image_size: ``(W, H)``; the principal point is the image centre
            ``((W - 1)/2, (H - 1)/2)``. Default ``(320, 240)``.
        tilt_axis: direction in the plane ``z = 0`` of the axis the camera is tilted about,
            radians from ``+x`` (default 0: tilting about world ``x``, which foreshortens
            the image ``y`` direction).
        dtype, device: of the camera tensors (default float64, CPU).

    Returns:
        :class:`PerspectiveCamera` with ``K``, ``rotation`` and ``translation`` (unbatched).
    """
    tilt = _check_finite_number(tilt, "tilt", lo=0.0)
    if tilt >= math.pi / 2:
        raise ValueError(f"tilt: expected a value in [0, pi/2), got {tilt}")
    distance = _check_finite_number(distance, "distance", lo=0.0, lo_open=True)
    focal = _check_finite_number(focal, "focal", lo=0.0, lo_open=True)
    tilt_axis = _check_finite_number(tilt_axis, "tilt_axis")
    W, H = _check_image_size(image_size)
    kw = dict(dtype=dtype, device=device)
    tgt = torch.as_tensor(target, **kw).reshape(3) if not isinstance(target, Tensor) else target.to(**kw).reshape(3)
    axis = torch.tensor([math.cos(tilt_axis), math.sin(tilt_axis), 0.0], **kw)
    Rt = _rodrigues(axis, tilt)
    eye = tgt + Rt @ torch.tensor([0.0, 0.0, -distance], **kw)
    up = Rt @ torch.tensor([0.0, -1.0, 0.0], **kw)
    ext = look_at(eye, tgt, up)
    K = torch.tensor([[focal, 0.0, (W - 1) / 2.0], [0.0, focal, (H - 1) / 2.0], [0.0, 0.0, 1.0]], **kw)
    return PerspectiveCamera(K, ext.rotation, ext.translation)


def chain_vertices_3d(lengths: Tensor, joint_angles: Tensor, base_xy: Tensor, base_angle: Tensor) -> Tensor:
    """Chain vertices in the plane ``z = 0``.

    Args:
        lengths: ``(K,)`` link lengths, world units.
        joint_angles: ``(T, K-1)`` relative angles, radians (link ``j+1`` relative to link ``j``).
        base_xy: ``(T, 2)`` base vertex in the plane.
        base_angle: ``(T,)`` direction of link 0, radians from ``+x`` towards ``+y``.

    Returns:
        ``(T, K+1, 3)`` vertices (``z = 0``).
    """
    K = lengths.shape[0]
    T = base_xy.shape[0]
    if joint_angles.shape != (T, K - 1):
        raise ValueError(f"joint_angles: expected shape ({T}, {K - 1}), got {tuple(joint_angles.shape)}")
    if base_angle.shape != (T,):
        raise ValueError(f"base_angle: expected shape ({T},), got {tuple(base_angle.shape)}")
    rel = torch.cat([base_angle[:, None], joint_angles], 1)
    phi = torch.cumsum(rel, 1)  # (T, K)
    steps = torch.stack([torch.cos(phi), torch.sin(phi)], -1) * lengths[None, :, None]
    xy = torch.cat([base_xy[:, None], base_xy[:, None] + torch.cumsum(steps, 1)], 1)
    return torch.cat([xy, torch.zeros_like(xy[..., :1])], -1)


def link_frames(vertices: Tensor) -> tuple[Tensor, Tensor]:
    """Model frames of the links of planar chains (see the module docstring).

    Args:
        vertices: ``(..., K+1, 3)`` chain vertices in the plane ``z = 0``.

    Returns:
        ``(centres (..., K, 3), rotations (..., K, 3, 3))``: segment midpoints and the model ->
        world rotations with columns ``x = y cross z``, ``y`` (along the link), ``z = (0, 0, 1)``.
    """
    a, b = vertices[..., :-1, :], vertices[..., 1:, :]
    y = b - a
    y = y / y.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(y.dtype).tiny)
    z = torch.zeros_like(y)
    z[..., 2] = 1.0
    x = torch.linalg.cross(y, z, dim=-1)
    return 0.5 * (a + b), torch.stack([x, y, z], -1)


def ray_capsule(origins: Tensor, dirs: Tensor, a: Tensor, b: Tensor, radius: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Analytic first intersection of rays with capsules (segment ``[a, b]``, ``radius``).

    Args:
        origins: ``(..., 3)`` ray origins; dirs: ``(..., 3)`` unit ray directions.
        a, b: ``(..., 3)`` segment ends; radius: ``(...)`` > 0. All broadcast.

    Returns:
        ``(t, dist, t_closest)``: ``t (...)`` distance along the ray to the first hit in front
        of the origin (``inf`` on a miss); ``dist (...)`` the shortest distance between the
        ray's line and the segment (the ray meets the capsule iff ``dist <= radius``);
        ``t_closest (...)`` the ray parameter of that closest approach.
    """
    inf = torch.full_like(radius * origins[..., 0], float("inf"))
    ba = b - a
    oa = origins - a
    baba = (ba * ba).sum(-1)
    bard = (ba * dirs).sum(-1)
    baoa = (ba * oa).sum(-1)
    rdoa = (dirs * oa).sum(-1)
    oaoa = (oa * oa).sum(-1)
    r2 = radius * radius
    # cylinder body
    A = baba - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - r2 * baba
    h = B * B - A * C
    ok = (h >= 0) & (A > 0)
    t_cyl = (-B - torch.sqrt(h.clamp_min(0.0))) / torch.where(A > 0, A, torch.ones_like(A))
    yy = baoa + t_cyl * bard
    t_cyl = torch.where(ok & (yy > 0) & (yy < baba) & (t_cyl > 0), t_cyl, inf)
    # caps
    ts = [t_cyl]
    for c in (a, b):
        oc = origins - c
        Bs = (dirs * oc).sum(-1)
        Cs = (oc * oc).sum(-1) - r2
        hs = Bs * Bs - Cs
        t_s = -Bs - torch.sqrt(hs.clamp_min(0.0))
        ts.append(torch.where((hs >= 0) & (t_s > 0), t_s, inf))
    t = torch.stack(ts, 0).amin(0)
    # closest approach between the ray's line and the segment
    w = a - origins
    w_p = w - (w * dirs).sum(-1, keepdim=True) * dirs
    ba_p = ba - (ba * dirs).sum(-1, keepdim=True) * dirs
    den = (ba_p * ba_p).sum(-1)
    s = torch.where(den > 0, -(w_p * ba_p).sum(-1) / torch.where(den > 0, den, torch.ones_like(den)),
                    torch.full_like(den, 0.5)).clamp(0.0, 1.0)
    q = a + s[..., None] * ba
    dist = (w_p + s[..., None] * ba_p).norm(dim=-1)
    t_closest = ((q - origins) * dirs).sum(-1)
    return t, dist, t_closest


def _gaussian_blur(img: Tensor, sigma: float) -> Tensor:
    """Separable Gaussian blur of ``(C, H, W)`` with edge replication."""
    if sigma <= 0:
        return img
    r = max(1, math.ceil(3 * sigma))
    x = torch.arange(-r, r + 1, dtype=img.dtype, device=img.device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    C = img.shape[0]
    out = torch.nn.functional.pad(img[None], (r, r, 0, 0), mode="replicate")
    out = torch.nn.functional.conv2d(out, k.reshape(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    out = torch.nn.functional.pad(out, (0, 0, r, r), mode="replicate")
    out = torch.nn.functional.conv2d(out, k.reshape(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
    return out[0]


def _make_generator(seed: object) -> torch.Generator:
    if isinstance(seed, torch.Generator):
        return seed
    g = torch.Generator()
    if seed is None:
        g.seed()
    elif isinstance(seed, int) and not isinstance(seed, bool):
        g.manual_seed(int(seed))
    else:
        raise TypeError(f"seed: expected None, an int or a torch.Generator, got {type(seed).__name__}")
    return g


def _check_rgb(rgb: object, name: str, n: int | None = None) -> Tensor:
    t = torch.as_tensor(rgb, dtype=torch.float64)
    if t.dim() == 1:
        t = t[None]
    if t.dim() != 2 or t.shape[1] != 3 or (n is not None and t.shape[0] not in (1, n)):
        raise ValueError(f"{name}: expected (3,) or ({n}, 3) colours, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()) or float(t.min()) < 0 or float(t.max()) > 1:
        raise ValueError(f"{name}: expected values in [0, 1], got {t.tolist()}")
    return t


def render_chain_3d(vertices: Tensor, radii: Tensor, camera: PerspectiveCamera, *,
                    image_size: tuple[int, int] = (320, 240),
                    object_rgb: Sequence[float] | Tensor = (0.85, 0.62, 0.52),
                    background_rgb: Sequence[float] = (0.22, 0.23, 0.26),
                    background_gradient: float = 0.15,
                    light_direction: Sequence[float] = (-0.4, -0.5, -0.77),
                    ambient: float = 0.3, diffuse: float = 0.7, specular: float = 0.08,
                    shininess: float = 20.0, blur_sigma: float = 0.5,
                    noise_sigma: float = 4.0 / 255.0, rgb: bool = True,
                    seed: int | torch.Generator | None = 0) -> tuple[Tensor, Tensor, Tensor]:
    """Ray-cast ``T`` frames of a chain of capsules.

    Args:
        vertices: ``(T, K+1, 3)`` chain vertices, world units (any positions, not only planar).
        radii: ``(K,)`` capsule radii, > 0.
        camera: :class:`PerspectiveCamera` (unbatched); every capsule must be in front of it.
        image_size: keyword-only ``(W, H)``, default ``(320, 240)``.
        object_rgb: albedo, ``(3,)`` or ``(K, 3)`` per link, in ``[0, 1]``.
        background_rgb: background colour; background_gradient: peak-to-peak relative
            brightness change from left to right (default 0.15).
        light_direction: direction *towards* the light in the camera frame (x right, y down,
            z forward), default from the upper left, on the camera side.
        ambient, diffuse, specular, shininess: Lambert + Blinn-Phong weights.
        blur_sigma: Gaussian blur in pixels (default 0.5); noise_sigma: sensor noise standard
            deviation in ``[0, 1]`` intensity units (default 4/255).
        rgb: uint8 RGB frames (default) or grayscale (luma).
        seed: noise generator (int, None or :class:`torch.Generator`).

    Returns:
        ``(frames (T, H, W, 3) or (T, H, W) uint8, labels (T, H, W) uint8,
        coverage (T, H, W) float32, visible (T, H, W) uint8)``: ``labels`` gives each object
        pixel the link its ray passes deepest into (smallest ray-to-axis distance minus radius;
        in the overlap at a joint the boundary runs through the joint, like the 2D renderer's
        partition by signed distance); ``visible`` the link the ray hits first.
    """
    if not isinstance(camera, PerspectiveCamera):
        raise TypeError(f"camera: expected a PerspectiveCamera, got {type(camera).__name__}")
    if camera.K.dim() != 2:
        raise ValueError(f"camera: expected an unbatched camera, got K of shape {tuple(camera.K.shape)}")
    if not isinstance(vertices, Tensor) or vertices.dim() != 3 or vertices.shape[-1] != 3 or vertices.shape[1] < 2:
        raise ValueError(f"vertices: expected a (T, K+1, 3) tensor with K >= 1, got "
                         f"{tuple(vertices.shape) if isinstance(vertices, Tensor) else type(vertices).__name__}")
    T, K = vertices.shape[0], vertices.shape[1] - 1
    if not isinstance(radii, Tensor) or radii.shape != (K,):
        raise ValueError(f"radii: expected a ({K},) tensor, got {getattr(radii, 'shape', type(radii).__name__)}")
    if not bool(torch.isfinite(vertices).all()) or not bool(torch.isfinite(radii).all()):
        raise ValueError("vertices, radii: expected finite values")
    if bool((radii <= 0).any()):
        raise ValueError(f"radii: expected values > 0, got {radii.tolist()}")
    W, H = _check_image_size(image_size)
    for nm, v in (("background_gradient", background_gradient), ("ambient", ambient), ("diffuse", diffuse),
                  ("specular", specular), ("blur_sigma", blur_sigma), ("noise_sigma", noise_sigma)):
        _check_finite_number(v, nm, lo=0.0)
    _check_finite_number(shininess, "shininess", lo=0.0, lo_open=True)
    albedo = _check_rgb(object_rgb, "object_rgb", K).expand(K, 3)
    bg_rgb = _check_rgb(background_rgb, "background_rgb")[0]
    gen = _make_generator(seed)

    # computed in float64 on the vertices' device
    dt, dev = torch.float64, vertices.device
    kw = dict(dtype=dt, device=dev)
    Kc = camera.K.to(**kw)
    R = (camera.rotation if camera.rotation is not None else torch.eye(3)).to(**kw)
    C = camera.center.to(**kw)
    verts = vertices.to(**kw)
    rad = radii.to(**kw)
    albedo = albedo.to(**kw)
    bg_rgb = bg_rgb.to(**kw)
    zc = (verts @ R.T + (camera.translation.to(**kw) if camera.translation is not None else 0.0))[..., 2]
    if bool((zc - rad.max() <= 0).any()):
        raise ValueError("vertices: expected every capsule in front of the camera (camera-frame z > radius)")

    # pixel rays (world), shared by all frames
    ys, xs = torch.meshgrid(torch.arange(H, **kw), torch.arange(W, **kw), indexing="ij")
    fx, fy, s, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 1], Kc[0, 2], Kc[1, 2]
    yn = (ys - cy) / fy
    xn = (xs - cx - s * yn) / fx
    d_cam = torch.stack([xn, yn, torch.ones_like(xn)], -1)
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    dirs = d_cam @ R  # (H, W, 3) world directions (R^T d)
    focal = float(torch.sqrt(fx * fy))

    lc = torch.tensor(light_direction, **kw)
    if lc.shape != (3,) or float(lc.norm()) < 1e-9:
        raise ValueError(f"light_direction: expected 3 values, not all zero, got {light_direction!r}")
    light = (lc / lc.norm()) @ R  # world
    xg = (xs - (W - 1) / 2.0) / max(W - 1, 1)
    bg = bg_rgb[:, None, None] * (1.0 + background_gradient * xg)[None]  # (3, H, W)

    frames, labels, covs, visible = [], [], [], []
    o = C.expand(H, W, 3)
    for t in range(T):
        t_hit, cov, t_cl, sd = [], [], [], []
        for k in range(K):
            a, b = verts[t, k], verts[t, k + 1]
            th, dist, tc = ray_capsule(o, dirs, a, b, rad[k].expand(H, W))
            # signed distance of the ray to the silhouette, in pixels, for anti-aliasing
            sd_px = (dist - rad[k]) * focal / tc.clamp_min(1e-9)
            ck = (0.5 - sd_px).clamp(0.0, 1.0)
            inside = dist <= rad[k]
            # rounding: a ray inside by distance but missed by the quadratic grazes the surface
            th = torch.where(inside & ~torch.isfinite(th), tc, th)
            th = torch.where(inside, th, torch.full_like(th, float("inf")))
            t_hit.append(th)
            sd.append(dist - rad[k])
            cov.append(ck)
            t_cl.append(tc)
        t_hit_s = torch.stack(t_hit, 0)  # (K, H, W)
        cov_s = torch.stack(cov, 0)
        depth_in = torch.stack(sd, 0)  # (K, H, W) ray-to-axis distance minus radius
        front = t_hit_s.argmin(0)
        hit_any = torch.isfinite(t_hit_s).any(0)
        link = torch.where(hit_any, front, cov_s.argmax(0))
        alpha = cov_s.amax(0)
        lab = torch.where(hit_any, front + 1, torch.zeros_like(front)).to(torch.uint8)
        deep = torch.where(hit_any, depth_in.argmin(0) + 1, torch.zeros_like(front)).to(torch.uint8)
        # shading point: the hit, or (edge band outside) the grazing point at closest approach
        tsel = torch.gather(torch.where(torch.isfinite(t_hit_s), t_hit_s, torch.stack(t_cl, 0)), 0,
                            link[None])[0]
        p = o + tsel[..., None] * dirs
        a = verts[t, :-1][link]
        b = verts[t, 1:][link]
        ba = b - a
        hh = (((p - a) * ba).sum(-1) / (ba * ba).sum(-1).clamp_min(1e-30)).clamp(0.0, 1.0)
        n = p - (a + hh[..., None] * ba)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        ndl = (n * light).sum(-1).clamp_min(0.0)
        hv = light - dirs
        hv = hv / hv.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        ndh = (n * hv).sum(-1).clamp_min(0.0)
        col = albedo[link].permute(2, 0, 1) * (ambient + diffuse * ndl)[None] + (specular * ndh ** shininess)[None]
        img = bg * (1.0 - alpha[None]) + col * alpha[None]
        img = _gaussian_blur(img, float(blur_sigma))
        if noise_sigma > 0:
            img = img + float(noise_sigma) * torch.randn(img.shape, generator=gen, dtype=dt).to(dev)
        img = (img * 255.0).round().clamp(0, 255).to(torch.uint8)
        if not rgb:
            luma = torch.tensor(_LUMA, **kw)
            img = (img.to(dt) * luma[:, None, None]).sum(0).round().clamp(0, 255).to(torch.uint8)[None]
        frames.append(img.permute(1, 2, 0) if rgb else img[0])
        labels.append(deep)
        visible.append(lab)
        covs.append(alpha.to(torch.float32))
    return torch.stack(frames), torch.stack(labels), torch.stack(covs), torch.stack(visible)


# --------------------------------------------------------------------------- #
# Presets
# --------------------------------------------------------------------------- #
def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=gen, dtype=torch.float64))


def _ramp(T: int, onset: int, duration: float) -> Tensor:
    u = ((torch.arange(T, dtype=torch.float64) - onset) / max(duration, 1.0)).clamp(0.0, 1.0)
    return u * u * (3 - 2 * u)


def _schedule(gen: torch.Generator, T: int, n_joints: int, amp_deg: tuple[float, float]) -> tuple[Tensor, int]:
    straight = int(min(max(1, T // 5), 8))
    sign = 1.0 if _uniform(gen, 0, 1) < 0.5 else -1.0
    q = torch.zeros(T, n_joints, dtype=torch.float64)
    for j in range(n_joints):
        onset = straight + int(_uniform(gen, 0.0, 0.2) * (T - straight))
        dur = _uniform(gen, 0.55, 0.85) * max(2.0, T - 1 - onset)
        q[:, j] = sign * math.radians(_uniform(gen, *amp_deg)) * _ramp(T, onset, dur)
    return q, straight


def _preset(name: str, lengths_rng: Sequence[tuple[float, float]], radii_rng: Sequence[tuple[float, float]], *,
            frames: int, tilt: float, seed: int | torch.Generator | None, image_size: tuple[int, int],
            focal: float, distance: float, noise_sigma: float, rgb: bool,
            amp_deg: tuple[float, float], margin: float = 8.0) -> Sequence3D:
    if isinstance(frames, bool) or not isinstance(frames, int):
        raise TypeError(f"frames: expected an int, got {type(frames).__name__}")
    if frames < 2:
        raise ValueError(f"frames: expected >= 2, got {frames}")
    W, H = _check_image_size(image_size)
    gen = _make_generator(seed)
    camera = tilted_camera(tilt=tilt, distance=distance, focal=focal, image_size=(W, H))
    for _ in range(100):
        lengths = torch.tensor([_uniform(gen, *r) for r in lengths_rng], dtype=torch.float64)
        radii = torch.tensor([_uniform(gen, *r) for r in radii_rng], dtype=torch.float64)
        K = lengths.shape[0]
        q, straight = _schedule(gen, frames, K - 1, amp_deg)
        ramp = _ramp(frames, 0, frames - 1)
        base_angle = (_uniform(gen, -0.3, 0.3) + (math.pi if _uniform(gen, 0, 1) < 0.5 else 0.0)
                      + ramp * math.radians(_uniform(gen, -8.0, 8.0)))
        drift = ramp[:, None] * torch.tensor([_uniform(gen, -4, 4), _uniform(gen, -4, 4)], dtype=torch.float64)
        v = chain_vertices_3d(lengths, q, drift, base_angle)
        lo = (v[..., :2] - radii.max()).reshape(-1, 2).amin(0)
        hi = (v[..., :2] + radii.max()).reshape(-1, 2).amax(0)
        shift = -0.5 * (lo + hi)
        v = chain_vertices_3d(lengths, q, drift + shift, base_angle)
        px = camera.project(v.reshape(1, -1, 3))[0]
        zc = camera.to_camera(v.reshape(1, -1, 3))[0, :, 2]
        r_px = radii.max() * focal / zc.amin()
        if (float(px[:, 0].amin() - r_px) < margin or float(px[:, 0].amax() + r_px) > W - 1 - margin
                or float(px[:, 1].amin() - r_px) < margin or float(px[:, 1].amax() + r_px) > H - 1 - margin):
            continue
        hue = _uniform(gen, -0.05, 0.05)
        albedo = torch.tensor([0.85 + hue, 0.62, 0.52 - hue], dtype=torch.float64)
        albedo = (albedo[None] * (1.0 + 0.05 * torch.linspace(-1, 1, K, dtype=torch.float64))[:, None]).clamp(0, 1)
        frames_t, labels, cov, visible = render_chain_3d(v, radii, camera, image_size=(W, H), object_rgb=albedo,
                                                noise_sigma=noise_sigma, rgb=rgb, seed=gen)
        centres, rots = link_frames(v)
        joints = v[:, 1:-1].clone()
        joints_px = camera.project(joints) if K > 1 else joints[..., :2].clone()
        return Sequence3D(frames_t, labels, visible, cov, v, joints, joints_px, centres, rots, lengths, radii, q,
                          base_angle.clone(), camera, float(tilt), name,
                          dict(straight_frames=straight, focal=focal, distance=distance, noise_sigma=noise_sigma))
    raise ValueError(f"{name}: could not keep the chain inside image_size={image_size} with a {margin:g} px "
                     f"margin at distance {distance}; increase distance or image_size")


def finger_3link_3d(*, frames: int = 40, tilt: float = 0.0, seed: int | torch.Generator | None = 0,
                    image_size: tuple[int, int] = (320, 240), focal: float = 400.0, distance: float = 250.0,
                    noise_sigma: float = 4.0 / 255.0, rgb: bool = True) -> Sequence3D:
    """A 3-link finger (millimetres) flexing in the plane ``z = 0``, seen by a tilted camera.

    Phalanges 40-48, 26-32 and 20-26 mm long, radii 9.5-10.5, 8-9 and 6.8-7.8 mm (unequal
    widths); the finger points roughly along world ``+x`` or ``-x``, starts straight for a
    few frames, then both joints flex the same way by 40-80 degrees each with their own
    timing, while the base drifts a little (a few mm, up to 8 degrees).

    Args:
        frames: ``T >= 2`` (default 40).
        tilt: camera tilt from the hinge axes, radians (0 = looking along them; see
            :func:`tilted_camera`, which tilts about world ``x``).
        seed: int, None or :class:`torch.Generator` (shape, motion, colour and noise).
        image_size, focal, distance: camera (default 320 x 240 px, fx = fy = 400 px, 250 mm).
        noise_sigma: sensor noise (default 4/255); rgb: RGB (default) or grayscale frames.

    Returns:
        :class:`Sequence3D` with ``K = 3``.
    """
    return _preset("finger_3link_3d", [(40.0, 48.0), (26.0, 32.0), (20.0, 26.0)],
                   [(9.5, 10.5), (8.0, 9.0), (6.8, 7.8)], frames=frames, tilt=tilt, seed=seed,
                   image_size=image_size, focal=focal, distance=distance, noise_sigma=noise_sigma, rgb=rgb,
                   amp_deg=(40.0, 80.0))


def chain_3d(n_links: int, *, frames: int = 40, tilt: float = 0.0, seed: int | torch.Generator | None = 0,
             image_size: tuple[int, int] = (320, 240), focal: float = 400.0, distance: float = 250.0,
             noise_sigma: float = 4.0 / 255.0, rgb: bool = True) -> Sequence3D:
    """A chain of ``n_links`` capsules (lengths 30-45 mm, radii 6.5-10 mm, decreasing).

    Same motion, camera and arguments as :func:`finger_3link_3d`; joints bend by 45-80
    degrees. ``n_links = 1`` gives a single rigid capsule drifting in the plane.

    Returns:
        :class:`Sequence3D` with ``K = n_links``.
    """
    if isinstance(n_links, bool) or not isinstance(n_links, int):
        raise TypeError(f"n_links: expected an int, got {type(n_links).__name__}")
    if n_links < 1:
        raise ValueError(f"n_links: expected >= 1, got {n_links}")
    lengths = [(30.0 + 8.0 / n_links, 45.0 + 10.0 / n_links)] * n_links
    radii = [(9.0 - 1.2 * k, 10.0 - 1.2 * k) for k in range(n_links)]
    return _preset(f"chain_{n_links}link_3d", lengths, radii, frames=frames, tilt=tilt, seed=seed,
                   image_size=image_size, focal=focal, distance=distance, noise_sigma=noise_sigma, rgb=rgb,
                   amp_deg=(45.0, 80.0))
