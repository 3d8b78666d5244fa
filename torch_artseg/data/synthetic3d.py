"""Synthetic 3D point-cloud sequences of articulated chains, with ground truth.

The 3D counterpart of :mod:`torch_artseg.data.synthetic`: instead of rendered images,
each frame is a set of points sampled on the surface of the object, as a depth sensor
or a multi-view reconstruction would give it.

* :func:`render_chain_cloud` -- a chain of ``K`` capsule links (cylinders with
  hemispherical caps, one radius per link) joined end to end by hinges. Each hinge
  turns about its own axis, fixed in the frame of the link before it and
  perpendicular to that link; the axes of a chain need not be parallel, so the
  chain leaves any plane.
* :func:`render_rod_cloud` -- a single tube whose centreline bends smoothly into a
  circular arc (no kink): the negative control, which must never be split.
* Presets drawing lengths, radii, hinge axes and motion from a ``seed``:
  :func:`chain_2link_cloud`, :func:`chain_3link_cloud`, :func:`elastic_rod_cloud`.
  Each starts straight for a few frames, then bends its joints smoothly while the
  whole object drifts and turns slowly.

Conventions
-----------
* Units are arbitrary lengths (a link is about 1 long); angles are radians.
* Each link has a frame (rotation ``link_rotations[t, k]``: link frame -> world)
  whose ``y`` axis (second column) points along the link from its start to its end,
  as the major axis of a :class:`~torch_artseg.models.part.PartModel`.
* ``joint_angles[t, j]`` is the rotation of link ``j + 1`` relative to link ``j``
  about the hinge axis ``hinge_axes[t, j]`` (world, unit), 0 = straight.
* Points are sampled uniformly on the surface of the *union* of the links (points of
  one link inside another are dropped; the rod: uniformly in arc length and angle
  around its centreline, which neglects the area difference between the inner and the
  outer side of the bend), then perturbed by isotropic Gaussian noise of
  standard deviation ``noise * size`` per coordinate, where ``size`` is the object's
  straight end-to-end extent (sum of the link lengths plus the radii of the two end
  caps; the rod: its length plus its diameter).
* With ``view`` set, only points whose true surface normal faces the viewer
  (``n . view > 0``) are kept (a one-sided, view-dependent scan; back-face culling
  only, without self-occlusion).
* Part labels: ``1..K`` along the chain from the base (the link a point was sampled
  on). Randomness only comes from the ``seed`` argument (``None``, an ``int`` or a
  :class:`numpy.random.Generator`); no global RNG is touched.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = [
    "PointCloudSequence",
    "axis_angle_matrix",
    "render_chain_cloud",
    "render_rod_cloud",
    "chain_2link_cloud",
    "chain_3link_cloud",
    "elastic_rod_cloud",
]

_EPS = 1e-12


@dataclass(frozen=True, eq=False)
class PointCloudSequence:
    """A sequence of surface point clouds with its ground truth (``T`` frames, ``K`` links).

    Attributes:
        points: ``(T, N, 3)`` float64 noisy surface points.
        labels: ``(T, N)`` uint8 part id of each point (``1..K`` from the base).
        normals: ``(T, N, 3)`` float64 true outward unit normals (before the noise).
        joints: ``(T, K-1, 3)`` float64 joint centres (on the links' axes).
        joint_angles: ``(T, K-1)`` float64 relative joint angles, radians.
        hinge_axes: ``(T, K-1, 3)`` float64 world unit hinge axes.
        link_axes: ``(T, K+1, 3)`` float64 chain vertices (base end, joints, tip); the
            rod: its two ends.
        link_rotations: ``(T, K, 3, 3)`` float64 link frame -> world (``y`` along the
            link); the rod: its base frame.
        link_centres: ``(T, K, 3)`` float64 midpoint of each link's axis segment.
        centreline: ``(T, M, 3)`` float64 medial axis from base to tip.
        lengths: ``(K,)`` float64 link lengths (axis segment, caps excluded); the rod:
            its arc length.
        radii: ``(K,)`` float64 link radii.
        size: the object's straight end-to-end extent (see the module docstring).
        noise: standard deviation of the point noise per coordinate (absolute units).
        name: short description, e.g. ``"chain_3link"``.
        info: generation parameters (motion schedule, view, hinge axes in link frames...).
    """

    points: np.ndarray
    labels: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    joint_angles: np.ndarray
    hinge_axes: np.ndarray
    link_axes: np.ndarray
    link_rotations: np.ndarray
    link_centres: np.ndarray
    centreline: np.ndarray
    lengths: np.ndarray
    radii: np.ndarray
    size: float
    noise: float
    name: str
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.points.shape[0])

    @property
    def n_points(self) -> int:
        """Points per frame ``N``."""
        return int(self.points.shape[1])

    @property
    def n_links(self) -> int:
        """Number of links ``K`` (1 for the rod)."""
        return int(self.lengths.shape[0])

    def frames(self) -> list[np.ndarray]:
        """The clouds as a list of ``(N, 3)`` float64 arrays (one per frame)."""
        return [self.points[t] for t in range(self.n_frames)]


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def _make_rng(seed: object) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        return np.random.default_rng(seed)
    raise TypeError(f"seed: expected None, an int or a numpy.random.Generator, got {type(seed).__name__}")


def _positive(x: object, name: str, *, allow_zero: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a real number, got {type(x).__name__}")
    v = float(x)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        rel = ">=" if allow_zero else ">"
        raise ValueError(f"{name}: expected a finite value {rel} 0, got {v}")
    return v


def _count(x: object, name: str, lo: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(x).__name__}")
    if int(x) < lo:
        raise ValueError(f"{name}: expected an int >= {lo}, got {int(x)}")
    return int(x)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def axis_angle_matrix(axis: object, angle: object) -> np.ndarray:
    """Rotation matrices (Rodrigues) about unit ``axis (..., 3)`` by ``angle (...)`` radians.

    Returns:
        ``(..., 3, 3)`` float64; the axis is normalised first (it must be non-zero).
    """
    a = np.asarray(axis, dtype=np.float64)
    th = np.asarray(angle, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"axis: expected shape (..., 3), got {a.shape}")
    if np.any(np.linalg.norm(a, axis=-1) < 1e-12):
        raise ValueError("axis: expected non-zero axes")
    a = _unit(a)
    a, th = np.broadcast_arrays(a, th[..., None])
    th = th[..., 0]
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    c, s = np.cos(th), np.sin(th)
    C = 1.0 - c
    R = np.stack([
        np.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s], -1),
        np.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s], -1),
        np.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C], -1),
    ], -2)
    return R


def _perp_basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit ``u (3,)`` to a right-handed orthonormal frame."""
    tmp = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = _unit(np.cross(u, tmp))
    return e1, np.cross(u, e1)


def _capsule_samples(a: np.ndarray, b: np.ndarray, r: float, n: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform on the surface of the capsule ``[a, b]`` of radius ``r``, with normals."""
    L = float(np.linalg.norm(b - a))
    u = (b - a) / max(L, _EPS)
    e1, e2 = _perp_basis(u)
    area_cyl, area_caps = 2 * math.pi * r * L, 4 * math.pi * r * r
    on_cyl = rng.random(n) < area_cyl / (area_cyl + area_caps)
    s = rng.random(n) * L
    phi = rng.random(n) * 2 * math.pi
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    d = _unit(rng.normal(size=(n, 3)))
    along = d @ u
    at_end = along >= 0  # hemisphere around b (outward along +u), else around a
    cap_pts = np.where(at_end[:, None], b, a) + r * d
    pts = np.where(on_cyl[:, None], a + s[:, None] * u + r * radial, cap_pts)
    nrm = np.where(on_cyl[:, None], radial, d)
    return pts, nrm


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), _EPS), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=-1)


def _finish_cloud(cand: np.ndarray, nrm: np.ndarray, lab: np.ndarray, keep: np.ndarray, n_points: int,
                  view: np.ndarray | None, rng: np.random.Generator) -> tuple[np.ndarray, ...] | None:
    if view is not None:
        keep = keep & (nrm @ view > 0.0)
    idx = np.flatnonzero(keep)
    if idx.size < n_points:
        return None
    pick = rng.choice(idx, size=n_points, replace=False)
    return cand[pick], nrm[pick], lab[pick]


def _check_view(view: object) -> np.ndarray | None:
    if view is None:
        return None
    v = np.asarray(view, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-12:
        raise ValueError(f"view: expected None or 3 finite values, not all zero, got {view!r}")
    return _unit(v)


def _check_frames(x: object, name: str, T: int, tail: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (T, *tail):
        raise ValueError(f"{name}: expected shape {(T, *tail)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def _check_rotations(x: object, T: int) -> np.ndarray:
    R = _check_frames(x, "base_rotations", T, (3, 3))
    err = np.abs(np.einsum("tji,tjk->tik", R, R) - np.eye(3)).max()
    if err > 1e-6 or np.any(np.linalg.det(R) <= 0):
        raise ValueError(f"base_rotations: expected rotation matrices (R^T R = I, det +1), got error {err:.3g}")
    return R


# --------------------------------------------------------------------------- #
# renderers
# --------------------------------------------------------------------------- #
def render_chain_cloud(
    *,
    lengths: object,
    radii: object,
    hinge_axes: object,
    joint_angles: object,
    base_rotations: object,
    base_positions: object,
    n_points: int = 2000,
    noise: float = 0.01,
    view: object = None,
    seed: int | np.random.Generator | None = None,
    name: str = "chain",
) -> PointCloudSequence:
    """Sample a capsule chain's surface at every frame.

    Args:
        lengths: ``(K,)`` link lengths (> 0), the distance between consecutive joints.
        radii: ``(K,)`` link radii (> 0), each below half its link's length.
        hinge_axes: ``(K-1, 3)`` hinge axis of joint ``j`` in the frame of link ``j``
            (its ``y`` component is removed, so it is perpendicular to the link; the rest
            must be non-zero).
        joint_angles: ``(T, K-1)`` relative joint angles, radians.
        base_rotations: ``(T, 3, 3)`` frame of the first link (link -> world, ``y`` along
            the link).
        base_positions: ``(T, 3)`` start of the first link's axis.
        n_points: points per frame ``N`` (>= 16), default 2000.
        noise: point noise per coordinate relative to the object's size (>= 0), default
            0.01.
        view: ``None`` (whole surface, default) or a direction ``(3,)`` towards the viewer:
            only surface facing it is sampled.
        seed: seed or Generator of the sampling and the noise.
        name: stored in the result.

    Returns:
        :class:`PointCloudSequence`.
    """
    rng = _make_rng(seed)
    L = np.asarray(lengths, dtype=np.float64).reshape(-1)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    K = L.shape[0]
    if K < 1 or r.shape != (K,):
        raise ValueError(f"lengths, radii: expected equal shapes (K,) with K >= 1, got {L.shape}, {r.shape}")
    if not (np.all(np.isfinite(L)) and np.all(L > 0) and np.all(np.isfinite(r)) and np.all(r > 0)):
        raise ValueError("lengths, radii: expected finite values > 0")
    if np.any(2 * r >= L):
        raise ValueError(f"radii: expected each radius below half its link's length, got {r} for {L}")
    ja = np.asarray(joint_angles, dtype=np.float64)
    if ja.ndim != 2 or ja.shape[1] != K - 1 or ja.shape[0] < 1:
        raise ValueError(f"joint_angles: expected shape (T, {K - 1}) with T >= 1, got {ja.shape}")
    T = ja.shape[0]
    if not np.all(np.isfinite(ja)):
        raise ValueError("joint_angles: expected finite values")
    h = np.asarray(hinge_axes, dtype=np.float64).reshape(K - 1, 3) if K > 1 else np.zeros((0, 3))
    h = h.copy()
    h[:, 1] = 0.0
    if np.any(np.linalg.norm(h, axis=-1) < 1e-9):
        raise ValueError("hinge_axes: expected axes with a non-zero component perpendicular to the link")
    h = _unit(h)
    Rb = _check_rotations(base_rotations, T)
    pb = _check_frames(base_positions, "base_positions", T, (3,))
    n_points = _count(n_points, "n_points", 16)
    noise = _positive(noise, "noise", allow_zero=True)
    view_dir = _check_view(view)
    size = float(L.sum() + r[0] + r[-1])
    sigma = noise * size

    P = np.empty((T, n_points, 3))
    Nn = np.empty((T, n_points, 3))
    lab = np.empty((T, n_points), dtype=np.uint8)
    verts = np.empty((T, K + 1, 3))
    rots = np.empty((T, K, 3, 3))
    axes_w = np.empty((T, K - 1, 3))
    cl_step = float(r.min()) / 2.0
    centre_lines = []
    areas = 2 * math.pi * r * L + 4 * math.pi * r * r
    for t in range(T):
        R = Rb[t].copy()
        v = pb[t].copy()
        verts[t, 0] = v
        for k in range(K):
            rots[t, k] = R
            v = v + L[k] * R[:, 1]
            verts[t, k + 1] = v
            if k < K - 1:
                axes_w[t, k] = R @ h[k]
                R = axis_angle_matrix(R @ h[k], ja[t, k]) @ R
        factor = 1.6 if view_dir is None else 3.6
        out = None
        while out is None:
            n_cand = (factor * n_points * areas / areas.sum()).astype(int) + 8
            cand, nrm, cl = [], [], []
            for k in range(K):
                c, nk = _capsule_samples(verts[t, k], verts[t, k + 1], float(r[k]), int(n_cand[k]), rng)
                cand.append(c)
                nrm.append(nk)
                cl.append(np.full(len(c), k + 1, dtype=np.uint8))
            cand, nrm, cl = np.concatenate(cand), np.concatenate(nrm), np.concatenate(cl)
            keep = np.ones(len(cand), dtype=bool)
            for k in range(K):
                inside = _segment_distance(cand, verts[t, k], verts[t, k + 1]) < r[k] * (1.0 - 1e-9)
                keep &= ~(inside & (cl != k + 1))
            out = _finish_cloud(cand, nrm, cl, keep, n_points, view_dir, rng)
            factor *= 2.0
        P[t], Nn[t], lab[t] = out
        dense = []
        for k in range(K):
            m = max(2, int(math.ceil(L[k] / cl_step)) + 1)
            s = np.linspace(0.0, 1.0, m)[:-1] if k < K - 1 else np.linspace(0.0, 1.0, m)
            dense.append(verts[t, k] + s[:, None] * (verts[t, k + 1] - verts[t, k]))
        centre_lines.append(np.concatenate(dense))
    if sigma > 0:
        P = P + rng.normal(scale=sigma, size=P.shape)
    return PointCloudSequence(
        points=P, labels=lab, normals=Nn, joints=verts[:, 1:K].copy(), joint_angles=ja.copy(),
        hinge_axes=axes_w, link_axes=verts, link_rotations=rots,
        link_centres=0.5 * (verts[:, :-1] + verts[:, 1:]), centreline=np.stack(centre_lines),
        lengths=L.copy(), radii=r.copy(), size=size, noise=sigma, name=name,
        info={"hinge_axes_link": h, "view": None if view_dir is None else view_dir.tolist(),
              "noise_relative": noise},
    )


def render_rod_cloud(
    *,
    length: float,
    radius: float,
    bend_angles: object,
    base_rotations: object,
    base_positions: object,
    n_points: int = 2000,
    noise: float = 0.01,
    view: object = None,
    seed: int | np.random.Generator | None = None,
    name: str = "elastic_rod",
) -> PointCloudSequence:
    """Sample an elastic rod bending smoothly (constant curvature, no kink).

    The rod's centreline leaves its base along the base frame's ``y`` axis and bends
    towards the base frame's ``x`` axis into a circular arc of arc length ``length`` and
    total turning ``bend_angles[t]`` (radians), i.e. curvature ``bend_angles[t] / length``.

    Args:
        length: arc length of the centreline (> 0); radius: tube radius (> 0, below
            ``length / 2``).
        bend_angles: ``(T,)`` total bending angle per frame, radians.
        base_rotations, base_positions, n_points, noise, view, seed, name: as in
            :func:`render_chain_cloud` (``base_positions`` is the rod's start).

    Returns:
        :class:`PointCloudSequence` with ``K = 1`` and no joints.
    """
    rng = _make_rng(seed)
    Lr = _positive(length, "length")
    r = _positive(radius, "radius")
    if 2 * r >= Lr:
        raise ValueError(f"radius: expected a value below length / 2 = {Lr / 2}, got {r}")
    th = np.asarray(bend_angles, dtype=np.float64).reshape(-1)
    T = th.shape[0]
    if T < 1 or not np.all(np.isfinite(th)):
        raise ValueError("bend_angles: expected T >= 1 finite values")
    Rb = _check_rotations(base_rotations, T)
    pb = _check_frames(base_positions, "base_positions", T, (3,))
    n_points = _count(n_points, "n_points", 16)
    noise = _positive(noise, "noise", allow_zero=True)
    view_dir = _check_view(view)
    size = Lr + 2 * r
    sigma = noise * size

    def arc(kappa: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local centreline ``(n, 3)``, tangent and in-plane normal at arc length ``s``."""
        a = kappa * s
        if abs(kappa) < 1e-9:
            x, y = 0.5 * kappa * s * s, s
        else:
            x, y = (1 - np.cos(a)) / kappa, np.sin(a) / kappa
        c = np.stack([x, y, np.zeros_like(s)], -1)
        tan = np.stack([np.sin(a), np.cos(a), np.zeros_like(s)], -1)
        nor = np.stack([np.cos(a), -np.sin(a), np.zeros_like(s)], -1)
        return c, tan, nor

    P = np.empty((T, n_points, 3))
    Nn = np.empty((T, n_points, 3))
    ends = np.empty((T, 2, 3))
    m = int(math.ceil(Lr / (r / 2))) + 1
    cls = []
    area_tube, area_caps = 2 * math.pi * r * Lr, 4 * math.pi * r * r
    for t in range(T):
        kappa = th[t] / Lr
        factor = 1.3 if view_dir is None else 3.0
        out = None
        while out is None:
            n = int(factor * n_points) + 8
            on_tube = rng.random(n) < area_tube / (area_tube + area_caps)
            s = rng.random(n) * Lr
            phi = rng.random(n) * 2 * math.pi
            c, _, nor = arc(kappa, s)
            ez = np.array([0.0, 0.0, 1.0])
            radial = np.cos(phi)[:, None] * nor + np.sin(phi)[:, None] * ez
            d = _unit(rng.normal(size=(n, 3)))
            (c0,), (t0,), _ = arc(kappa, np.zeros(1))
            (c1,), (t1,), _ = arc(kappa, np.full(1, Lr))
            # a cap sample lies on the hemisphere at the start (d . t0 <= 0) or at the end
            # (d . t1 >= 0), each with probability 1/2
            use_end = rng.random(n) < 0.5
            toward = np.where(use_end[:, None], t1, -t0)
            d = np.where(((d * toward).sum(-1) < 0)[:, None], -d, d)
            cap_pts = np.where(use_end[:, None], c1, c0) + r * d
            pts = np.where(on_tube[:, None], c + r * radial, cap_pts)
            nrm = np.where(on_tube[:, None], radial, d)
            keep = np.ones(n, dtype=bool)
            out = _finish_cloud(pts @ Rb[t].T + pb[t], nrm @ Rb[t].T, np.ones(n, dtype=np.uint8), keep,
                                n_points, view_dir, rng)
            factor *= 2.0
        P[t], Nn[t], _ = out
        cl, _, _ = arc(kappa, np.linspace(0.0, Lr, m))
        cls.append(cl @ Rb[t].T + pb[t])
        ends[t] = cls[-1][[0, -1]]
    if sigma > 0:
        P = P + rng.normal(scale=sigma, size=P.shape)
    return PointCloudSequence(
        points=P, labels=np.ones((T, n_points), dtype=np.uint8), normals=Nn, joints=np.zeros((T, 0, 3)),
        joint_angles=np.zeros((T, 0)), hinge_axes=np.zeros((T, 0, 3)), link_axes=ends,
        link_rotations=Rb[:, None].copy(), link_centres=np.stack(cls)[:, m // 2][:, None].copy(),
        centreline=np.stack(cls), lengths=np.array([Lr]), radii=np.array([r]), size=size, noise=sigma,
        name=name, info={"bend_angles": th.copy(), "view": None if view_dir is None else view_dir.tolist(),
                         "noise_relative": noise},
    )


# --------------------------------------------------------------------------- #
# presets
# --------------------------------------------------------------------------- #
def _smooth_ramp(frames: int, onset: int, duration: int) -> np.ndarray:
    """``(frames,)`` 0 before ``onset``, rising smoothly ((1 - cos) / 2) to 1 over ``duration``."""
    t = (np.arange(frames) - onset) / max(duration, 1)
    t = np.clip(t, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(math.pi * t))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = _unit(rng.normal(size=4))
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _base_motion(rng: np.random.Generator, frames: int, size: float) -> tuple[np.ndarray, np.ndarray]:
    """A slow drift and turn of the whole object: ``(T, 3, 3)`` rotations, ``(T, 3)`` positions."""
    R0 = _random_rotation(rng)
    axis = _unit(rng.normal(size=3))
    total = math.radians(rng.uniform(5.0, 20.0))
    s = np.linspace(0.0, 1.0, frames)
    Rt = axis_angle_matrix(np.broadcast_to(axis, (frames, 3)), total * s) @ R0
    drift = _unit(rng.normal(size=3)) * rng.uniform(0.05, 0.2) * size
    # the base end starts so that the object is roughly centred at the origin
    p0 = -0.5 * size * R0[:, 1]
    return Rt, p0 + s[:, None] * drift


def _check_preset(frames: object, n_points: object, noise: object) -> tuple[int, int, float]:
    return (_count(frames, "frames", 2), _count(n_points, "n_points", 16),
            _positive(noise, "noise", allow_zero=True))


def _chain_preset(rng: np.random.Generator, *, K: int, frames: int, n_points: int, noise: float,
                  view: object, parallel: bool, name: str) -> PointCloudSequence:
    lengths = rng.uniform(0.85, 1.25, K)
    radii = rng.uniform(0.12, 0.18, K) * lengths.mean()
    psi = rng.uniform(-math.pi, math.pi)
    hinges = []
    for j in range(K - 1):
        a = psi if parallel else psi + (0.0 if j == 0 else rng.uniform(math.radians(35), math.radians(90))
                                        * rng.choice([-1.0, 1.0]))
        hinges.append([math.sin(a), 0.0, math.cos(a)])
    straight = int(rng.integers(4, 7))
    ja = np.zeros((frames, K - 1))
    for j in range(K - 1):
        onset = straight + (0 if j == 0 else int(rng.integers(0, 5)))
        dur = max(4, frames - onset - int(rng.integers(2, 5)))
        amp = math.radians(rng.uniform(55.0, 85.0)) * rng.choice([-1.0, 1.0])
        ja[:, j] = amp * _smooth_ramp(frames, onset, dur)
    size = float(lengths.sum() + radii[0] + radii[-1])
    Rb, pb = _base_motion(rng, frames, size)
    seq = render_chain_cloud(lengths=lengths, radii=radii, hinge_axes=np.array(hinges), joint_angles=ja,
                             base_rotations=Rb, base_positions=pb, n_points=n_points, noise=noise,
                             view=view, seed=rng, name=name)
    seq.info["straight_frames"] = straight
    return seq


def chain_2link_cloud(*, frames: int = 40, seed: int | np.random.Generator | None = 0, n_points: int = 2000,
                      noise: float = 0.01, view: object = None) -> PointCloudSequence:
    """A 2-link capsule chain (lengths 0.85-1.25, radii 12-18 % of the mean length).

    Straight for 4-6 frames, then the joint bends smoothly to 55-85 degrees (random
    sign) by the end, while the whole chain turns by 5-20 degrees and drifts by 5-20 %
    of its size.

    Args:
        frames: number of frames (>= 2), default 40.
        seed: seed or Generator for every random choice (shape, motion, sampling, noise).
        n_points: points per frame, default 2000.
        noise: noise per coordinate relative to the size, default 0.01 (1 %).
        view: None (whole surface) or a direction towards the viewer (partial scan).

    Returns:
        :class:`PointCloudSequence` named ``"chain_2link"``.
    """
    frames, n_points, noise = _check_preset(frames, n_points, noise)
    return _chain_preset(_make_rng(seed), K=2, frames=frames, n_points=n_points, noise=noise, view=view,
                         parallel=True, name="chain_2link")


def chain_3link_cloud(*, frames: int = 40, seed: int | np.random.Generator | None = 0, n_points: int = 2000,
                      noise: float = 0.01, view: object = None, parallel: bool = False) -> PointCloudSequence:
    """A 3-link capsule chain; the two hinge axes differ by 35-90 degrees unless ``parallel``.

    The second joint starts bending 0-4 frames after the first; both reach 55-85
    degrees (random signs) by the end. Other arguments as :func:`chain_2link_cloud`.

    Returns:
        :class:`PointCloudSequence` named ``"chain_3link"``.
    """
    frames, n_points, noise = _check_preset(frames, n_points, noise)
    return _chain_preset(_make_rng(seed), K=3, frames=frames, n_points=n_points, noise=noise, view=view,
                         parallel=bool(parallel), name="chain_3link")


def elastic_rod_cloud(*, frames: int = 40, seed: int | np.random.Generator | None = 0, n_points: int = 2000,
                      noise: float = 0.01, view: object = None) -> PointCloudSequence:
    """An elastic rod (length 2-3, radius 12-18 % of 1) bending smoothly to 70-110 degrees.

    The negative control: no joint, a constant-curvature bend that grows smoothly after
    4-6 straight frames, with the same slow drift as the chains. Arguments as
    :func:`chain_2link_cloud`.

    Returns:
        :class:`PointCloudSequence` named ``"elastic_rod"``.
    """
    frames, n_points, noise = _check_preset(frames, n_points, noise)
    rng = _make_rng(seed)
    length = rng.uniform(2.0, 3.0)
    radius = rng.uniform(0.12, 0.18)
    straight = int(rng.integers(4, 7))
    amp = math.radians(rng.uniform(70.0, 110.0)) * rng.choice([-1.0, 1.0])
    bend = amp * _smooth_ramp(frames, straight, max(4, frames - straight - 3))
    Rb, pb = _base_motion(rng, frames, length + 2 * radius)
    seq = render_rod_cloud(length=length, radius=radius, bend_angles=bend, base_rotations=Rb,
                           base_positions=pb, n_points=n_points, noise=noise, view=view, seed=rng,
                           name="elastic_rod")
    seq.info["straight_frames"] = straight
    return seq
