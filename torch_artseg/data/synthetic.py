"""Synthetic image sequences of articulated planar chains, with ground truth.

The seed paper's experiments (§4) use image sequences of a robot arm, a human arm
under occlusion and a bending human finger, plus the argument that a bending
*elastic* object must not be split into parts. This module renders such sequences
with NumPy only, together with the ground truth an evaluation needs:

* :func:`render_chain` -- a planar chain of ``K`` capsule links (each possibly
  tapered: the radius varies linearly from the link's start to its end) joined
  end to end by hinges whose axes point at the camera; or, with
  ``link_shape="box"``, of flat rounded-corner bars overlapping at the joints,
  with a hub disc at each joint (robot arms).
* :func:`render_elastic_rod` -- a single tube bending smoothly with constant
  curvature (a circular arc, no kink): the negative control.
* Presets that draw shapes, widths, colours, lighting, shadows and motion from a
  ``seed``: :func:`robot_arm_2link`, :func:`finger_3link`, :func:`elastic_rod`,
  :func:`random_chain`, :func:`box_arm` (box links). Each starts straight for 5-15 frames, then bends, and
  keeps the whole object inside the image with a margin.

Conventions
-----------
* Image coordinates ``(x, y)`` = (column, row) in pixels, origin at the centre of
  the top-left pixel, ``y`` pointing down. Images are ``(H, W)``; ``image_size``
  arguments are ``(W, H)``.
* Angles are in radians, measured from the ``+x`` axis towards ``+y`` (so a
  positive angle turns *clockwise on screen*). ``base_angle`` is the direction of
  the first link; ``joint_angles[:, j]`` is the angle of link ``j + 1`` relative
  to link ``j`` (0 = straight).
* 3D directions (light, surface normals) use ``(x right, y down, z towards the
  camera)``.
* Colours are floats in ``[0, 1]``; rendered frames are ``uint8`` RGB.
* Part ids: 0 is background, ``1..K`` the links counted from the base.
  A pixel belongs to the object when its centre lies inside the union of the
  link capsules (or boxes and hubs); its id is the link whose capsule (box) signed
  distance is smallest (so the overlap at a joint is shared out by distance to
  each link's surface).
* Randomness only comes from the ``seed`` argument (``None``, an ``int`` or a
  :class:`numpy.random.Generator`); no global RNG is touched.

The renderer: a shaded background (colour, linear gradient, vignette, smooth
texture), an optional soft drop shadow of the object (and occluders) on the
background, Lambert + Blinn-Phong shading of the links as cylinders with
spherical caps (box links: bevelled slabs), a ~1 px anti-aliased edge from the signed distance, optional
occluders drawn in front, a slight Gaussian blur, a per-frame gain jitter and
Gaussian sensor noise, then rounding to ``uint8``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

__all__ = [
    "cut_at_base",
    "SyntheticSequence",
    "Background",
    "Lighting",
    "Shadow",
    "Occluder",
    "chain_vertices",
    "capsule_signed_distance",
    "box_signed_distance",
    "render_chain",
    "render_elastic_rod",
    "robot_arm_2link",
    "finger_3link",
    "elastic_rod",
    "random_chain",
    "box_arm",
]

_EPS = 1e-12
_MARGIN = 10.0  # px kept free around the object in the presets
_LUMA = np.array([0.299, 0.587, 0.114])


# --------------------------------------------------------------------------- #
# Containers
# --------------------------------------------------------------------------- #
@dataclass(frozen=True, eq=False)
class SyntheticSequence:
    """A rendered sequence with its ground truth (``T`` frames, ``K`` links).

    Attributes:
        frames: ``(T, H, W, 3)`` uint8 RGB images.
        labels: ``(T, H, W)`` uint8 visible part id (0 background, ``1..K`` along the
            chain from the base; 0 where an occluder covers the object).
        labels_full: ``(T, H, W)`` uint8 part id ignoring occluders.
        occluder: ``(T, H, W)`` bool, True where an occluder covers the pixel centre.
        joints: ``(T, K-1, 2)`` float64 internal joint positions ``(x, y)`` in px.
        joint_angles: ``(T, K-1)`` float64 relative joint angles, radians.
        link_axes: ``(T, K+1, 2)`` float64 chain vertices (base end, joints, tip), px.
            For the elastic rod: its two ends.
        lengths: ``(K,)`` float64 link lengths in px (the rod: its arc length).
        radii: ``(K, 2)`` float64 radius at the start and at the end of each link, px.
        centreline: ``(T, M, 2)`` float64 medial axis sampled about every pixel from
            the base to the tip (the polyline through ``link_axes`` for a chain; the
            arc for the rod).
        name: short description, e.g. ``"robot_arm_2link"``.
        info: render parameters (colours, lighting, background, motion schedule...).
    """

    frames: np.ndarray
    labels: np.ndarray
    labels_full: np.ndarray
    occluder: np.ndarray
    joints: np.ndarray
    joint_angles: np.ndarray
    link_axes: np.ndarray
    lengths: np.ndarray
    radii: np.ndarray
    centreline: np.ndarray
    name: str
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Number of frames ``T``."""
        return int(self.frames.shape[0])

    @property
    def n_links(self) -> int:
        """Number of links ``K`` (1 for the elastic rod)."""
        return int(self.lengths.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(W, H)`` in pixels."""
        return int(self.frames.shape[2]), int(self.frames.shape[1])

    def bend_frame(self, threshold_rad: float = math.radians(15.0)) -> np.ndarray:
        """First frame index at which each joint's ``|angle| >= threshold_rad``.

        Args:
            threshold_rad: bend threshold in radians (default 15 degrees), > 0.

        Returns:
            ``(K-1,)`` int64 array; -1 for a joint that never reaches the threshold.
        """
        thr = float(threshold_rad)
        if not math.isfinite(thr) or thr <= 0:
            raise ValueError(f"threshold_rad: expected a finite value > 0, got {threshold_rad!r}")
        over = np.abs(self.joint_angles) >= thr
        first = np.argmax(over, axis=0).astype(np.int64)
        return np.where(over.any(axis=0), first, -1).astype(np.int64)


def _check_rgb(rgb: object, name: str) -> tuple[float, float, float]:
    arr = np.asarray(rgb, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected 3 values (r, g, b), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
        raise ValueError(f"{name}: expected values in [0, 1], got {arr.tolist()}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _check_scalar(x: object, name: str, *, lo: float | None = None, lo_open: bool = False,
                  hi: float | None = None) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a real number, got {type(x).__name__}")
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite value, got {v}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        rel = ">" if lo_open else ">="
        raise ValueError(f"{name}: expected a value {rel} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name}: expected a value <= {hi}, got {v}")
    return v


@dataclass(frozen=True)
class Background:
    """Static background: ``rgb * gradient * vignette + texture``.

    Attributes:
        rgb: base colour in ``[0, 1]`` (default dark grey).
        gradient: peak-to-peak relative brightness change across the image along
            ``gradient_angle`` (0 = none; 0.2 means from 0.9x to 1.1x).
        gradient_angle: direction of increasing brightness, radians from ``+x``.
        vignette: relative darkening at the image corners (0 = none), quadratic in
            the distance from the image centre.
        texture: amplitude (absolute, in colour units) of a smooth random pattern
            added to every channel (0 = none). Drawn from the renderer's ``seed``.
        texture_scale: feature size of the pattern in px, > 0.
    """

    rgb: tuple[float, float, float] = (0.2, 0.2, 0.2)
    gradient: float = 0.0
    gradient_angle: float = 0.0
    vignette: float = 0.0
    texture: float = 0.0
    texture_scale: float = 40.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rgb", _check_rgb(self.rgb, "Background.rgb"))
        _check_scalar(self.gradient, "Background.gradient", lo=0.0, hi=2.0)
        _check_scalar(self.gradient_angle, "Background.gradient_angle")
        _check_scalar(self.vignette, "Background.vignette", lo=0.0, hi=1.0)
        _check_scalar(self.texture, "Background.texture", lo=0.0, hi=1.0)
        _check_scalar(self.texture_scale, "Background.texture_scale", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Lighting:
    """One directional light, Lambert diffuse plus Blinn-Phong specular.

    ``colour = albedo * (ambient + diffuse * max(n.l, 0)) + specular * max(n.h, 0)^shininess``
    with the view direction ``(0, 0, 1)``.

    Attributes:
        direction: direction *towards* the light, ``(x right, y down, z towards the
            camera)``; normalised internally; must be non-zero. Default: from the
            upper left, in front.
        ambient: ambient term, >= 0.
        diffuse: diffuse weight, >= 0.
        specular: specular weight (white highlight), >= 0.
        shininess: Blinn-Phong exponent, > 0.
    """

    direction: tuple[float, float, float] = (-0.4, -0.5, 0.77)
    ambient: float = 0.3
    diffuse: float = 0.7
    specular: float = 0.0
    shininess: float = 20.0

    def __post_init__(self) -> None:
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise ValueError(
                f"Lighting.direction: expected 3 finite values, not all zero, got {self.direction!r}")
        object.__setattr__(self, "direction", tuple(float(v) for v in d / np.linalg.norm(d)))
        _check_scalar(self.ambient, "Lighting.ambient", lo=0.0)
        _check_scalar(self.diffuse, "Lighting.diffuse", lo=0.0)
        _check_scalar(self.specular, "Lighting.specular", lo=0.0)
        _check_scalar(self.shininess, "Lighting.shininess", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class Shadow:
    """Soft drop shadow cast by the object (and occluders) on the background.

    Attributes:
        offset: ``(dx, dy)`` shift of the shadow from the object, px.
        blur_sigma: Gaussian softness of the shadow edge, px, >= 0.
        strength: fraction of the background light removed under full shadow, in [0, 1].
    """

    offset: tuple[float, float] = (6.0, 8.0)
    blur_sigma: float = 4.0
    strength: float = 0.35

    def __post_init__(self) -> None:
        off = np.asarray(self.offset, dtype=np.float64)
        if off.shape != (2,) or not np.all(np.isfinite(off)):
            raise ValueError(f"Shadow.offset: expected 2 finite values (dx, dy), got {self.offset!r}")
        object.__setattr__(self, "offset", (float(off[0]), float(off[1])))
        _check_scalar(self.blur_sigma, "Shadow.blur_sigma", lo=0.0)
        _check_scalar(self.strength, "Shadow.strength", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class Occluder:
    """A flat-coloured object moving in front of everything for a range of frames.

    It is present in frames ``start_frame <= t < end_frame`` and moves linearly from
    ``start_xy`` (at ``start_frame``) to ``end_xy`` (at ``end_frame - 1``).

    Attributes:
        start_frame: first frame (inclusive), >= 0.
        end_frame: last frame (exclusive), > ``start_frame``.
        start_xy: centre ``(x, y)`` at the first frame, px.
        end_xy: centre ``(x, y)`` at the last frame, px.
        size: semi-axes (``'ellipse'``) or half side lengths (``'rectangle'``), px, > 0.
        shape: ``'ellipse'`` (shaded as a flattened ellipsoid) or ``'rectangle'``
            (a flat plate facing the camera).
        rgb: albedo in ``[0, 1]``; choose it distinct from the object's.
        angle: orientation of the first ``size`` axis, radians from ``+x``.
    """

    start_frame: int
    end_frame: int
    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    size: tuple[float, float] = (22.0, 14.0)
    shape: str = "ellipse"
    rgb: tuple[float, float, float] = (0.15, 0.75, 0.3)
    angle: float = 0.0

    def __post_init__(self) -> None:
        for nm in ("start_frame", "end_frame"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"Occluder.{nm}: expected an int, got {type(v).__name__}")
        if self.start_frame < 0 or self.end_frame <= self.start_frame:
            raise ValueError(
                "Occluder: expected 0 <= start_frame < end_frame, got "
                f"start_frame={self.start_frame}, end_frame={self.end_frame}")
        object.__setattr__(self, "start_frame", int(self.start_frame))
        object.__setattr__(self, "end_frame", int(self.end_frame))
        for nm in ("start_xy", "end_xy", "size"):
            arr = np.asarray(getattr(self, nm), dtype=np.float64)
            if arr.shape != (2,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"Occluder.{nm}: expected 2 finite values, got {getattr(self, nm)!r}")
            if nm == "size" and arr.min() <= 0:
                raise ValueError(f"Occluder.size: expected values > 0, got {arr.tolist()}")
            object.__setattr__(self, nm, (float(arr[0]), float(arr[1])))
        if self.shape not in ("ellipse", "rectangle"):
            raise ValueError(f"Occluder.shape: expected 'ellipse' or 'rectangle', got {self.shape!r}")
        object.__setattr__(self, "rgb", _check_rgb(self.rgb, "Occluder.rgb"))
        object.__setattr__(self, "angle", _check_scalar(self.angle, "Occluder.angle"))

    def position(self, t: int) -> tuple[float, float] | None:
        """Centre ``(x, y)`` at frame ``t``, or None when absent from that frame."""
        if not self.start_frame <= t < self.end_frame:
            return None
        n = self.end_frame - self.start_frame
        f = 0.0 if n == 1 else (t - self.start_frame) / (n - 1)
        return (self.start_xy[0] + f * (self.end_xy[0] - self.start_xy[0]),
                self.start_xy[1] + f * (self.end_xy[1] - self.start_xy[1]))


# --------------------------------------------------------------------------- #
# Geometry
# --------------------------------------------------------------------------- #
def _as_array(x: object, name: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected an array of real numbers, got {type(x).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, got {int((~np.isfinite(arr)).sum())} NaN/inf entries")
    return arr


def _per_frame(x: object, name: str, T: int, tail: tuple[int, ...]) -> np.ndarray:
    """Broadcast ``x`` of shape ``tail`` or ``(T, *tail)`` to ``(T, *tail)``."""
    arr = _as_array(x, name)
    if arr.shape == tail:
        return np.broadcast_to(arr, (T, *tail)).copy()
    if arr.shape == (T, *tail):
        return arr.copy()
    want = " or ".join(str(s) for s in (tail, (T, *tail)))
    raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")


def chain_vertices(lengths: object, joint_angles: object, base_xy: object,
                   base_angle: object) -> np.ndarray:
    """Planar forward kinematics of a chain of ``K`` links.

    Link ``k`` points along ``base_angle + sum_{j<k} joint_angles[..., j]`` and runs
    from vertex ``k`` to vertex ``k + 1``.

    Args:
        lengths: ``(K,)`` link lengths, px, > 0.
        joint_angles: ``(T, K-1)`` relative joint angles, radians.
        base_xy: ``(2,)`` or ``(T, 2)`` position ``(x, y)`` of the chain's base end, px.
        base_angle: scalar or ``(T,)`` direction of the first link, radians from ``+x``
            towards ``+y``.

    Returns:
        ``(T, K+1, 2)`` float64 vertices: base end, the ``K-1`` joints, the tip.
    """
    L = _as_array(lengths, "lengths")
    if L.ndim != 1 or L.shape[0] < 1:
        raise ValueError(f"lengths: expected shape (K,) with K >= 1, got {L.shape}")
    if L.min() <= 0:
        raise ValueError(f"lengths: expected values > 0, got minimum {L.min():.6g}")
    K = L.shape[0]
    q = _as_array(joint_angles, "joint_angles")
    if q.ndim != 2 or q.shape[1] != K - 1 or q.shape[0] < 1:
        raise ValueError(f"joint_angles: expected shape (T, {K - 1}) with T >= 1 for K={K} links, got {q.shape}")
    T = q.shape[0]
    base = _per_frame(base_xy, "base_xy", T, (2,))
    theta0 = _per_frame(base_angle, "base_angle", T, ())
    theta = theta0[:, None] + np.concatenate([np.zeros((T, 1)), np.cumsum(q, axis=1)], axis=1)
    steps = L[None, :, None] * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return np.concatenate([base[:, None, :], base[:, None, :] + np.cumsum(steps, axis=1)], axis=1)


def _axis(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """A link's length ``L`` and unit axis ``(ux, uy)`` from ``a`` to ``b``."""
    ex, ey = b[0] - a[0], b[1] - a[1]
    L = math.hypot(ex, ey)
    return L, ex / L, ey / L


def _link_frame(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray):
    """A link's frame: its length ``L``, unit axis ``(ux, uy)`` from ``a`` to ``b`` and the
    points' coordinates ``u`` along it (from ``a``) and ``v`` across it."""
    L, ux, uy = _axis(a, b)
    qx, qy = px - a[0], py - a[1]
    return L, ux, uy, qx * ux + qy * uy, -qx * uy + qy * ux


def _capsule_sdf_parts(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray,
                       ra: float, rb: float):
    """Signed distance to a tapered capsule, its unit gradient and the local radius.

    The shape is the convex hull of the discs ``(a, ra)`` and ``(b, rb)``. In the
    link frame (``u`` along ``a -> b``, ``w = |v|`` across), the two outer tangent
    lines have unit normal ``(s, c)`` with ``s = (ra - rb) / L``; the tangent points
    split each side into the cap of ``a``, the straight flank and the cap of ``b``.
    """
    L, ux, uy, u, v = _link_frame(px, py, a, b)
    w = np.abs(v)
    s = (ra - rb) / L
    c = math.sqrt(max(1.0 - s * s, 0.0))
    along = u * c - w * s  # coordinate along the tangent line; 0 and L*c at the tangent points
    da = np.hypot(u, v)
    db = np.hypot(u - L, v)
    flank = u * s + w * c - ra
    in_a = along < 0
    in_b = along > L * c
    d = np.where(in_a, da - ra, np.where(in_b, db - rb, flank))
    # unit gradient in the link frame, then rotated to the image
    sv = np.where(v >= 0, 1.0, -1.0)
    gu = np.where(in_a, u / np.maximum(da, _EPS), np.where(in_b, (u - L) / np.maximum(db, _EPS), s))
    gv = np.where(in_a, v / np.maximum(da, _EPS), np.where(in_b, v / np.maximum(db, _EPS), c * sv))
    gx = gu * ux - gv * uy
    gy = gu * uy + gv * ux
    r_loc = ra + (rb - ra) * np.clip(u / L, 0.0, 1.0)
    return d, gx, gy, r_loc


def _check_capsule_radii(L: float, ra: float, rb: float, name: str) -> None:
    if not (ra > 0 and rb > 0):
        raise ValueError(f"{name}: expected radii > 0, got ({ra:.6g}, {rb:.6g})")
    if abs(ra - rb) >= L:
        raise ValueError(
            f"{name}: expected |start radius - end radius| < length (one end disc would contain the "
            f"other), got radii ({ra:.6g}, {rb:.6g}) for length {L:.6g}")


def _check_axis_args(points: object, a: object, b: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Query points ``(..., 2)`` and a link's axis ``a, b (2,)`` as arrays, and its length."""
    p = _as_array(points, "points")
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"points: expected shape (..., 2), got {p.shape}")
    a_ = _as_array(a, "a")
    b_ = _as_array(b, "b")
    if a_.shape != (2,) or b_.shape != (2,):
        raise ValueError(f"a, b: expected shape (2,) each, got {a_.shape} and {b_.shape}")
    L = float(np.hypot(*(b_ - a_)))
    if L <= 0:
        raise ValueError("a, b: expected distinct end points, got a == b")
    return p, a_, b_, L


def capsule_signed_distance(points: object, a: object, b: object, radius_a: float,
                            radius_b: float | None = None) -> np.ndarray:
    """Exact signed distance to a (tapered) capsule.

    The capsule is the convex hull of the disc of radius ``radius_a`` centred at ``a``
    and the disc of radius ``radius_b`` centred at ``b`` (a round cone; a plain
    capsule when the radii are equal).

    Args:
        points: ``(..., 2)`` query points ``(x, y)``.
        a: ``(2,)`` start of the axis.
        b: ``(2,)`` end of the axis, different from ``a``.
        radius_a: radius at ``a``, > 0.
        radius_b: radius at ``b``, > 0, ``|radius_a - radius_b| < |b - a|``;
            default ``radius_a``.

    Returns:
        ``(...)`` float64 distance, negative inside, in the units of ``points``.
    """
    p, a_, b_, L = _check_axis_args(points, a, b)
    ra = _check_scalar(radius_a, "radius_a")
    rb = ra if radius_b is None else _check_scalar(radius_b, "radius_b")
    _check_capsule_radii(L, ra, rb, "capsule")
    d, _, _, _ = _capsule_sdf_parts(p[..., 0], p[..., 1], a_, b_, ra, rb)
    return d


def _box_outline(a: np.ndarray, b: np.ndarray, ha: float, hb: float) -> np.ndarray:
    """The 4 corners ``(4, 2)`` of a box link before rounding (see :func:`box_signed_distance`)."""
    L, ux, uy = _axis(a, b)
    uv = np.array([[-ha, -ha], [-ha, ha], [L + hb, hb], [L + hb, -hb]])
    return np.stack([a[0] + uv[:, 0] * ux - uv[:, 1] * uy, a[1] + uv[:, 0] * uy + uv[:, 1] * ux], axis=1)


def _box_sdf_parts(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray,
                   ha: float, hb: float, corner: float):
    """Signed distance to a rounded (tapered) box link and its unit gradient.

    In the link frame (``u`` along ``a -> b``, ``w = |v|`` across) the unrounded
    shape is the isosceles trapezoid with ends ``u = -ha`` (half-width ``ha``) and
    ``u = L + hb`` (half-width ``hb``). Rounding its corners with radius
    ``c = corner * min(ha, hb)`` gives the set of points within ``c`` of the
    trapezoid shrunk by ``c`` (the "inner" trapezoid: ends moved in by ``c``, flanks
    by ``c`` along their normal), so the exact signed distance is the inner
    trapezoid's minus ``c``. The inner half-widths stay >= 0 for ``corner <= 1``
    (0 at ``corner = 1`` with equal widths: a capsule).
    """
    L, ux, uy, u, v = _link_frame(px, py, a, b)
    w = np.abs(v)
    m = (hb - ha) / (L + ha + hb)  # flank slope dw/du, |m| < 1
    s = math.sqrt(1.0 + m * m)
    c = corner * min(ha, hb)
    u0, u1 = -ha + c, L + hb - c
    wa = max(ha + c * (m - s), 0.0)
    wb = max(hb - c * (m + s), 0.0)
    # inside the inner trapezoid: the largest signed distance to its edge lines
    la = u0 - u
    lb = u - u1
    lf = (w - wa - m * (u - u0)) / s
    d_in = np.maximum(np.maximum(la, lb), lf)
    inside = d_in <= 0
    # outside: the nearest of its three edges in the half w >= 0
    ca = np.clip(w, 0.0, wa)
    da = np.hypot(u - u0, w - ca)
    cb = np.clip(w, 0.0, wb)
    db = np.hypot(u - u1, w - cb)
    du, dw = u1 - u0, wb - wa
    tf = np.clip(((u - u0) * du + (w - wa) * dw) / max(du * du + dw * dw, _EPS), 0.0, 1.0)
    cfu, cfw = u0 + tf * du, wa + tf * dw
    dfl = np.hypot(u - cfu, w - cfw)
    use_a = (da <= db) & (da <= dfl)
    use_b = ~use_a & (db <= dfl)
    d_out = np.where(use_a, da, np.where(use_b, db, dfl))
    near_u = np.where(use_a, u0, np.where(use_b, u1, cfu))
    near_w = np.where(use_a, ca, np.where(use_b, cb, cfw))
    safe = np.maximum(d_out, _EPS)
    gu_out, gw_out = (u - near_u) / safe, (w - near_w) / safe
    edge_a = (la >= lb) & (la >= lf)
    edge_b = ~edge_a & (lb >= lf)
    gu_in = np.where(edge_a, -1.0, np.where(edge_b, 1.0, -m / s))
    gw_in = np.where(edge_a | edge_b, 0.0, 1.0 / s)
    d = np.where(inside, d_in, d_out) - c
    gu = np.where(inside, gu_in, gu_out)
    gv = np.where(inside, gw_in, gw_out) * np.where(v >= 0, 1.0, -1.0)
    gx = gu * ux - gv * uy
    gy = gu * uy + gv * ux
    return d, gx, gy


def box_signed_distance(points: object, a: object, b: object, half_width_a: float,
                        half_width_b: float | None = None, *, corner: float = 0.3) -> np.ndarray:
    """Exact signed distance to a rounded box link (``render_chain(link_shape="box")``).

    Before rounding, the link is the isosceles trapezoid symmetric about the axis
    ``a -> b`` whose two ends are perpendicular to the axis, ``half_width_a`` before
    ``a`` (half-width ``half_width_a``) and ``half_width_b`` past ``b`` (half-width
    ``half_width_b``): with equal half-widths ``h``, the rectangle from ``h`` before
    ``a`` to ``h`` past ``b``, ``2 h`` wide. Its corners are then rounded with radius
    ``corner * min(half_width_a, half_width_b)``.

    Args:
        points: ``(..., 2)`` query points ``(x, y)``.
        a: ``(2,)`` start of the axis.
        b: ``(2,)`` end of the axis, different from ``a``.
        half_width_a: half-width at the ``a`` end, > 0.
        half_width_b: half-width at the ``b`` end, > 0; default ``half_width_a``.
        corner: corner radius as a fraction of the smaller half-width, in ``(0, 1]``
            (1 with equal half-widths gives a capsule). Default 0.3.

    Returns:
        ``(...)`` float64 distance, negative inside, in the units of ``points``.
    """
    p, a_, b_, _ = _check_axis_args(points, a, b)
    ha = _check_scalar(half_width_a, "half_width_a", lo=0.0, lo_open=True)
    hb = ha if half_width_b is None else _check_scalar(half_width_b, "half_width_b", lo=0.0, lo_open=True)
    c = _check_scalar(corner, "corner", lo=0.0, lo_open=True, hi=1.0)
    d, _, _ = _box_sdf_parts(p[..., 0], p[..., 1], a_, b_, ha, hb, c)
    return d


def _polyline_dense(verts: np.ndarray, lengths: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Sample chains ``(T, K+1, 2)`` about every ``step`` px, keeping the vertices.

    The number of samples per link comes from ``lengths`` so that it is the same in
    every frame. Returns ``(T, M, 2)``.
    """
    out = [verts[:, :1]]
    for k, L in enumerate(lengths):
        n = max(1, int(math.ceil(L / step - 1e-9)))
        t = (np.arange(1, n + 1) / n)[None, :, None]
        out.append(verts[:, k, None] + t * (verts[:, k + 1] - verts[:, k])[:, None])
    return np.concatenate(out, axis=1)


def _arc_points(p0: np.ndarray, phi0: float, kappa: float, s: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s`` on a circle arc (constant curvature ``kappa``)."""
    half = 0.5 * kappa * s
    chord = s * np.sinc(half / np.pi)  # = s * sin(half) / half
    ang = phi0 + half
    return np.stack([p0[0] + chord * np.cos(ang), p0[1] + chord * np.sin(ang)], axis=-1)


def _arc_distance(px: np.ndarray, py: np.ndarray, p0: np.ndarray, phi0: float, kappa: float,
                  length: float):
    """Distance from pixels to an arc and the closest arc point."""
    p1 = _arc_points(p0, phi0, kappa, np.array([length]))[0]

    def to_ends():
        d0 = np.hypot(px - p0[0], py - p0[1])
        d1 = np.hypot(px - p1[0], py - p1[1])
        use0 = d0 <= d1
        return (np.where(use0, d0, d1), np.where(use0, p0[0], p1[0]), np.where(use0, p0[1], p1[1]))

    if abs(kappa) * length < 1e-6:  # straight segment
        tx, ty = math.cos(phi0), math.sin(phi0)
        u = np.clip((px - p0[0]) * tx + (py - p0[1]) * ty, 0.0, length)
        cx, cy = p0[0] + u * tx, p0[1] + u * ty
        return np.hypot(px - cx, py - cy), cx, cy
    R = 1.0 / abs(kappa)
    cxc = p0[0] - math.sin(phi0) / kappa
    cyc = p0[1] + math.cos(phi0) / kappa
    ex, ey = px - cxc, py - cyc
    rho = np.hypot(ex, ey)
    alpha = np.arctan2(ey, ex)
    if kappa > 0:
        s = np.mod(alpha + math.pi / 2 - phi0, 2 * math.pi) / kappa
    else:
        s = np.mod(phi0 - (alpha - math.pi / 2), 2 * math.pi) / -kappa
    inside = (s <= length) & (rho > _EPS)
    dr = np.abs(rho - R)
    safe = np.maximum(rho, _EPS)
    ax_, ay_ = cxc + R * ex / safe, cyc + R * ey / safe
    de, ex_, ey_ = to_ends()
    return (np.where(inside, dr, de), np.where(inside, ax_, ex_), np.where(inside, ay_, ey_))


# --------------------------------------------------------------------------- #
# Image helpers
# --------------------------------------------------------------------------- #
def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur over the first two axes ``(H, W, ...)``, edge-replicated."""
    if sigma <= 0:
        return img
    r = max(1, int(math.ceil(3.0 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    H, W = img.shape[:2]
    rest = [(0, 0)] * (img.ndim - 2)
    p = np.pad(img, [(r, r), (0, 0)] + rest, mode="edge")
    out = k[0] * p[0:H]
    for i in range(1, k.size):
        out += k[i] * p[i:i + H]
    p = np.pad(out, [(0, 0), (r, r)] + rest, mode="edge")
    out = k[0] * p[:, 0:W]
    for i in range(1, k.size):
        out += k[i] * p[:, i:i + W]
    return out


def _soft_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Approximate Gaussian blur of a 2D ``(H, W)`` image by three box filters.

    Zero outside the image; cost independent of ``sigma``. Used for soft shadows.
    """
    if sigma <= 0:
        return img
    half = max(1, int(round(0.5 * (math.sqrt(12.0 * sigma * sigma / 3.0 + 1.0) - 1.0))))
    w = 2 * half + 1
    out = img.astype(np.float64, copy=True)
    for axis in (0, 1):
        for _ in range(3):
            p = np.pad(out, [(half + 1, half) if a == axis else (0, 0) for a in range(2)])
            c = np.cumsum(p, axis=axis)
            n = out.shape[axis]
            hi = np.take(c, np.arange(w, w + n), axis=axis)
            lo = np.take(c, np.arange(0, n), axis=axis)
            out = (hi - lo) / w
    return out


def _box(lo_x: float, lo_y: float, hi_x: float, hi_y: float, W: int, H: int):
    """Pixel slices ``(rows, cols)`` covering ``[lo, hi]``, clipped; None if empty."""
    x0, x1 = max(0, int(math.floor(lo_x))), min(W, int(math.ceil(hi_x)) + 1)
    y0, y1 = max(0, int(math.floor(lo_y))), min(H, int(math.ceil(hi_y)) + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return slice(y0, y1), slice(x0, x1)


def _shift(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """``out[y, x] = img[y - dy, x - dx]``, zero outside."""
    H, W = img.shape[:2]
    out = np.zeros_like(img)
    ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
    xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
    if abs(dx) < W and abs(dy) < H:
        out[yd, xd] = img[ys, xs]
    return out


def _smooth_noise(rng: np.random.Generator, H: int, W: int, scale: float) -> np.ndarray:
    """Smooth random field in about ``[-1, 1]`` with features of ``scale`` px."""
    gh = int(math.ceil(H / scale)) + 2
    gw = int(math.ceil(W / scale)) + 2
    grid = rng.uniform(-1.0, 1.0, size=(gh, gw))
    gy = np.arange(H) / scale
    gx = np.arange(W) / scale
    iy, ix = np.floor(gy).astype(int), np.floor(gx).astype(int)
    fy, fx = gy - iy, gx - ix
    fy, fx = fy * fy * (3 - 2 * fy), fx * fx * (3 - 2 * fx)
    top = grid[iy][:, ix] * (1 - fx) + grid[iy][:, ix + 1] * fx
    bot = grid[iy + 1][:, ix] * (1 - fx) + grid[iy + 1][:, ix + 1] * fx
    field_ = top * (1 - fy)[:, None] + bot * fy[:, None]
    m = np.abs(field_).max()
    return field_ / m if m > 0 else field_


def _background_image(bg: Background, W: int, H: int, rng: np.random.Generator) -> np.ndarray:
    x = np.arange(W) - (W - 1) / 2.0
    y = np.arange(H) - (H - 1) / 2.0
    X, Y = np.meshgrid(x, y)
    factor = np.ones((H, W))
    if bg.gradient > 0:
        ca, sa = math.cos(bg.gradient_angle), math.sin(bg.gradient_angle)
        extent = abs(W * ca) + abs(H * sa)
        factor *= 1.0 + bg.gradient * (X * ca + Y * sa) / extent
    if bg.vignette > 0:
        r2 = (X ** 2 + Y ** 2) / ((W / 2.0) ** 2 + (H / 2.0) ** 2)
        factor *= 1.0 - bg.vignette * r2
    img = factor[..., None] * np.asarray(bg.rgb)[None, None, :]
    if bg.texture > 0:
        img = img + bg.texture * _smooth_noise(rng, H, W, bg.texture_scale)[..., None]
    return np.clip(img, 0.0, 1.0)


def _shade(albedo: np.ndarray, gx: np.ndarray, gy: np.ndarray, rho: np.ndarray,
           light: Lighting) -> np.ndarray:
    """Colour of a surface whose normal is ``(rho * g, sqrt(1 - rho^2))``."""
    lx, ly, lz = light.direction
    nz = np.sqrt(np.clip(1.0 - rho * rho, 0.0, 1.0))
    nx, ny = rho * gx, rho * gy
    ndl = np.maximum(nx * lx + ny * ly + nz * lz, 0.0)
    out = albedo * (light.ambient + light.diffuse * ndl)[..., None]
    if light.specular > 0:
        h = np.array([lx, ly, lz + 1.0])
        h /= np.linalg.norm(h)
        ndh = np.maximum(nx * h[0] + ny * h[1] + nz * h[2], 0.0)
        out = out + (light.specular * ndh ** light.shininess)[..., None]
    return out


def _occluder_layer(occ: Occluder, t: int, px: np.ndarray, py: np.ndarray, light: Lighting):
    """``(slices, d, colour)`` of an occluder at frame ``t`` on its bounding box, or None."""
    c = occ.position(t)
    if c is None:
        return None
    a, b = occ.size
    ext = math.hypot(a, b) + 2.0
    H, W = px.shape
    box = _box(c[0] - ext, c[1] - ext, c[0] + ext, c[1] + ext, W, H)
    if box is None:
        return None
    px, py = px[box], py[box]
    ca, sa = math.cos(occ.angle), math.sin(occ.angle)
    qx, qy = px - c[0], py - c[1]
    lx_, ly_ = qx * ca + qy * sa, -qx * sa + qy * ca
    if occ.shape == "rectangle":
        dx, dy = np.abs(lx_) - a, np.abs(ly_) - b
        d = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)) + np.minimum(np.maximum(dx, dy), 0)
        zero = np.zeros_like(d)
        colour = _shade(np.asarray(occ.rgb), zero, zero, zero, light)
    else:
        f = np.hypot(lx_ / a, ly_ / b)
        gxl, gyl = lx_ / (a * a), ly_ / (b * b)
        gn = np.hypot(gxl, gyl)
        # first-order distance to the ellipse (exact sign, accurate near the boundary)
        d = np.where(gn > _EPS, f * (f - 1.0) / np.maximum(gn, _EPS), -min(a, b))
        d = np.maximum(d, -max(a, b))
        ux, uy = gxl / np.maximum(gn, _EPS), gyl / np.maximum(gn, _EPS)
        gx, gy = ux * ca - uy * sa, ux * sa + uy * ca
        colour = _shade(np.asarray(occ.rgb), gx, gy, np.clip(f, 0.0, 1.0), light)
    return box, d, colour


def _make_rng(seed: object) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        return np.random.default_rng(seed)
    raise TypeError(f"seed: expected None, an int or a numpy.random.Generator, got {type(seed).__name__}")


def _check_image_size(image_size: object) -> tuple[int, int]:
    try:
        W, H = image_size  # type: ignore[misc]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"image_size: expected (W, H), got {image_size!r}") from exc
    for v in (W, H):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"image_size: expected two ints (W, H), got {image_size!r}")
    if W < 8 or H < 8:
        raise ValueError(f"image_size: expected W, H >= 8, got {image_size!r}")
    return int(W), int(H)


def _check_occluders(occluder: object) -> list[Occluder]:
    if occluder is None:
        return []
    occs = [occluder] if isinstance(occluder, Occluder) else list(occluder)  # type: ignore[arg-type]
    for o in occs:
        if not isinstance(o, Occluder):
            raise TypeError(f"occluder: expected None, an Occluder or a sequence of them, got {type(o).__name__}")
    return occs


_GeomFn = Callable[[int, np.ndarray, np.ndarray], tuple]


def _render(T: int, W: int, H: int, geometry: _GeomFn, albedo: np.ndarray, *,
            background: Background, lighting: Lighting, shadow: Shadow | None,
            noise_sigma: float, blur_sigma: float, gain_jitter: float,
            occluders: list[Occluder], rng: np.random.Generator):
    """Shared compositing loop.

    ``geometry(t, px, py) -> (d, link_index, gx, gy, rho)`` on the full pixel grid:
    signed distance to the object (``inf`` far from it), nearest link (0-based),
    in-plane unit normal and normalised depth ``rho`` in [0, 1] (0 on the axis, 1
    on the silhouette).
    """
    py, px = np.mgrid[0:H, 0:W].astype(np.float64)
    bg = _background_image(background, W, H, rng)
    frames = np.empty((T, H, W, 3), dtype=np.uint8)
    labels_full = np.zeros((T, H, W), dtype=np.uint8)
    occ_mask = np.zeros((T, H, W), dtype=bool)
    for t in range(T):
        d, idx, gx, gy, rho = geometry(t, px, py)
        labels_full[t] = np.where(d < 0, idx + 1, 0).astype(np.uint8)
        m = d < 0.5  # pixels with some coverage
        alpha = np.clip(0.5 - d, 0.0, 1.0)
        a_m = alpha[m][:, None]
        colour = _shade(albedo[idx[m]], gx[m], gy[m], rho[m], lighting)
        layers = [lay for lay in (_occluder_layer(o, t, px, py, lighting) for o in occluders)
                  if lay is not None]
        img = bg.copy()
        if shadow is not None and shadow.strength > 0:
            caster = alpha.copy()
            for box, od, _ in layers:
                caster[box] = np.maximum(caster[box], np.clip(0.5 - od, 0.0, 1.0))
            sh = _shift(caster, int(round(shadow.offset[0])), int(round(shadow.offset[1])))
            sh = _soft_blur(sh, shadow.blur_sigma)
            img *= (1.0 - shadow.strength * sh)[..., None]
        img[m] = img[m] * (1.0 - a_m) + colour * a_m
        for box, od, ocol in layers:
            oa = np.clip(0.5 - od, 0.0, 1.0)[..., None]
            img[box] = img[box] * (1.0 - oa) + ocol * oa
            occ_mask[t][box] |= od < 0
        img = _gaussian_blur(img, blur_sigma)
        if gain_jitter > 0:
            img *= 1.0 + gain_jitter * rng.standard_normal()
        if noise_sigma > 0:
            img += rng.normal(0.0, noise_sigma, size=img.shape)
        frames[t] = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    labels = np.where(occ_mask, 0, labels_full).astype(np.uint8)
    return frames, labels, labels_full, occ_mask


def _empty_geometry(H: int, W: int):
    return (np.full((H, W), np.inf), np.zeros((H, W), dtype=np.intp), np.zeros((H, W)),
            np.zeros((H, W)), np.zeros((H, W)))


def _check_render_options(background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, seed):
    if background is None:
        background = Background()
    elif not isinstance(background, Background):
        background = Background(rgb=background)  # a plain colour
    if lighting is None:
        lighting = Lighting()
    elif not isinstance(lighting, Lighting):
        raise TypeError(f"lighting: expected a Lighting or None, got {type(lighting).__name__}")
    if shadow is not None and not isinstance(shadow, Shadow):
        raise TypeError(f"shadow: expected a Shadow or None, got {type(shadow).__name__}")
    noise_sigma = _check_scalar(noise_sigma, "noise_sigma", lo=0.0)
    blur_sigma = _check_scalar(blur_sigma, "blur_sigma", lo=0.0)
    gain_jitter = _check_scalar(gain_jitter, "gain_jitter", lo=0.0)
    return background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, _make_rng(seed)


# --------------------------------------------------------------------------- #
# Renderers
# --------------------------------------------------------------------------- #
def render_chain(
    *,
    lengths: object,
    radii: object,
    joint_angles: object,
    base_xy: object,
    base_angle: object = 0.0,
    image_size: tuple[int, int] = (320, 240),
    object_rgb: object = (0.85, 0.55, 0.3),
    background: Background | tuple[float, float, float] | None = None,
    lighting: Lighting | None = None,
    shadow: Shadow | None = None,
    noise_sigma: float = 4.0 / 255.0,
    blur_sigma: float = 0.5,
    gain_jitter: float = 0.0,
    occluder: Occluder | Sequence[Occluder] | None = None,
    seed: int | np.random.Generator | None = None,
    name: str = "chain",
    link_shape: str = "capsule",
    corner: float = 0.3,
    bevel: float = 0.4,
    hub: float = 1.0,
) -> SyntheticSequence:
    """Render a planar articulated chain of ``K`` (tapered) capsule or box links.

    With ``link_shape="capsule"`` (the default), link ``k`` is the convex hull of a
    disc of radius ``radii[k, 0]`` at vertex ``k`` and a disc of radius
    ``radii[k, 1]`` at vertex ``k + 1`` (see :func:`chain_vertices` for the
    vertices), shaded as a cylinder with spherical caps.

    With ``link_shape="box"``, link ``k`` is a flat bar with rounded corners, as on a
    robot arm (see :func:`box_signed_distance`): with equal half-widths
    ``h = radii[k, 0] = radii[k, 1]`` the ``2 h`` wide rectangle from vertex ``k`` to
    vertex ``k + 1``, extended by ``h`` past each vertex (so consecutive links
    overlap around their joint); a taper makes it the isosceles trapezoid whose ends
    lie ``radii[k, 0]`` before vertex ``k`` (half-width ``radii[k, 0]``) and
    ``radii[k, 1]`` past vertex ``k + 1`` (half-width ``radii[k, 1]``). The corners
    are rounded with radius ``corner * min(radii[k])``. Every internal joint also
    gets a disc "hub" of radius ``hub * max(radii[k, 1], radii[k + 1, 0])``; a hub
    pixel belongs, like every pixel, to the link whose box signed distance is
    smallest. (With ``hub <= 1`` the hub lies inside the wider link's end square for
    untapered links, so it changes nothing there; ``hub > 1`` draws a visible round
    joint housing.) The links are shaded as bevelled slabs: flat facing the camera,
    the normal tilting outwards over the outer ``bevel * min(radii[k])`` px (hubs:
    ``bevel`` times their radius) up to horizontal on the silhouette.

    The camera looks along the hinge axes.

    Args:
        lengths: ``(K,)`` link lengths in px, > 0, ``K >= 1``.
        radii: ``(K,)`` (uniform links) or ``(K, 2)`` (start, end) radii in px, > 0,
            with ``|start - end| < length`` per link.
        joint_angles: ``(T, K-1)`` relative joint angles in radians (``(T, 0)`` for K=1).
        base_xy: ``(2,)`` or ``(T, 2)`` base end position ``(x, y)``, px.
        base_angle: scalar or ``(T,)`` first-link direction, radians from ``+x``
            towards ``+y``. Default 0.
        image_size: ``(W, H)`` in px. Default ``(320, 240)``.
        object_rgb: ``(3,)`` or ``(K, 3)`` albedo in ``[0, 1]`` (one per link allowed).
        background: a :class:`Background`, an RGB triple (flat background) or None
            (default flat dark grey).
        lighting: a :class:`Lighting` or None (default).
        shadow: a :class:`Shadow` or None (no shadow, the default).
        noise_sigma: std of the i.i.d. Gaussian sensor noise per channel, in colour
            units (1 = full scale). Default ``4/255``.
        blur_sigma: std in px of the Gaussian optical blur applied before the noise.
            Default 0.5.
        gain_jitter: relative std of a per-frame global brightness gain. Default 0.
        occluder: an :class:`Occluder`, a sequence of them, or None.
        seed: seed or Generator for the noise, gain jitter and background texture.
        name: stored in the result.
        link_shape: ``"capsule"`` (default) or ``"box"``.
        corner: box corner radius as a fraction of the link's smaller half-width, in
            ``(0, 1]``. Default 0.3. Ignored for capsules.
        bevel: width of the shaded box edge as a fraction of the link's smaller
            half-width, in ``(0, 1]``. Default 0.4. Ignored for capsules.
        hub: joint hub radius as a multiple of the larger adjacent half-width, in
            ``[0, 3]`` (0: no hub). Default 1. Ignored for capsules.

    Returns:
        A :class:`SyntheticSequence` with ``T`` frames; ``info['link_shape']`` holds
        ``link_shape`` (and, for boxes, ``corner``, ``bevel``, ``hub``).

    Raises:
        ValueError: wrong shapes, non-finite values, non-positive lengths or radii,
            taper too steep for its link (capsules), bad image size, unknown
            ``link_shape``, ``corner``/``bevel``/``hub`` out of range.
        TypeError: wrong argument types.
    """
    L = _as_array(lengths, "lengths")
    if L.ndim != 1 or L.shape[0] < 1:
        raise ValueError(f"lengths: expected shape (K,) with K >= 1, got {L.shape}")
    if L.min() <= 0:
        raise ValueError(f"lengths: expected values > 0, got minimum {L.min():.6g}")
    K = L.shape[0]
    r = _as_array(radii, "radii")
    if r.shape == (K,):
        r = np.stack([r, r], axis=1)
    if r.shape != (K, 2):
        raise ValueError(f"radii: expected shape ({K},) or ({K}, 2) for K={K} links, got {r.shape}")
    if r.min() <= 0:
        raise ValueError(f"radii: expected values > 0, got minimum {r.min():.6g}")
    if not isinstance(link_shape, str):
        raise TypeError(f"link_shape: expected a str ('capsule' or 'box'), got {type(link_shape).__name__}")
    if link_shape not in ("capsule", "box"):
        raise ValueError(f"link_shape: expected 'capsule' or 'box', got {link_shape!r}")
    corner = _check_scalar(corner, "corner", lo=0.0, lo_open=True, hi=1.0)
    bevel = _check_scalar(bevel, "bevel", lo=0.0, lo_open=True, hi=1.0)
    hub = _check_scalar(hub, "hub", lo=0.0, hi=3.0)
    if link_shape == "capsule":
        for k in range(K):
            _check_capsule_radii(L[k], r[k, 0], r[k, 1], f"radii[{k}]")
    verts = chain_vertices(L, joint_angles, base_xy, base_angle)
    q = np.asarray(joint_angles, dtype=np.float64).copy()
    T = verts.shape[0]
    W, H = _check_image_size(image_size)
    alb = _as_array(object_rgb, "object_rgb")
    if alb.shape == (3,):
        alb = np.broadcast_to(alb, (K, 3)).copy()
    if alb.shape != (K, 3):
        raise ValueError(f"object_rgb: expected shape (3,) or ({K}, 3), got {alb.shape}")
    if alb.min() < 0 or alb.max() > 1:
        raise ValueError("object_rgb: expected values in [0, 1]")
    background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, rng = _check_render_options(
        background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, seed)
    occs = _check_occluders(occluder)

    def geometry(t, px, py):
        H_, W_ = px.shape
        d, idx, gx, gy, rho = _empty_geometry(H_, W_)
        for k in range(K):
            a, b = verts[t, k], verts[t, k + 1]
            ext = r[k].max() + 2.0
            box = _box(min(a[0], b[0]) - ext, min(a[1], b[1]) - ext,
                       max(a[0], b[0]) + ext, max(a[1], b[1]) + ext, W_, H_)
            if box is None:
                continue
            dk, gxk, gyk, rl = _capsule_sdf_parts(px[box], py[box], a, b, r[k, 0], r[k, 1])
            better = dk < d[box]
            d[box][better] = dk[better]
            idx[box][better] = k
            gx[box][better] = gxk[better]
            gy[box][better] = gyk[better]
            rho[box][better] = np.clip(1.0 + dk[better] / rl[better], 0.0, 1.0)
        return d, idx, gx, gy, rho

    hub_r = hub * np.maximum(r[:-1, 1], r[1:, 0])  # (K-1,) hub radii at the internal joints

    def box_geometry(t, px, py):
        H_, W_ = px.shape
        d, idx, gx, gy, rho = _empty_geometry(H_, W_)
        d_link = np.full((H_, W_), np.inf)  # box signed distance of the nearest link (labels)
        for k in range(K):
            a, b = verts[t, k], verts[t, k + 1]
            pts = [_box_outline(a, b, r[k, 0], r[k, 1])]
            # cover this link's hubs too, so that every hub pixel gets a nearest link
            if k > 0 and hub_r[k - 1] > 0:
                pts.append(a[None] + hub_r[k - 1] * np.array([[-1.0, -1.0], [1.0, 1.0]]))
            if k < K - 1 and hub_r[k] > 0:
                pts.append(b[None] + hub_r[k] * np.array([[-1.0, -1.0], [1.0, 1.0]]))
            pts = np.concatenate(pts)
            lo, hi = pts.min(axis=0) - 2.0, pts.max(axis=0) + 2.0
            box = _box(lo[0], lo[1], hi[0], hi[1], W_, H_)
            if box is None:
                continue
            dk, gxk, gyk = _box_sdf_parts(px[box], py[box], a, b, r[k, 0], r[k, 1], corner)
            nearer = dk < d_link[box]
            d_link[box][nearer] = dk[nearer]
            idx[box][nearer] = k
            outer = dk < d[box]  # the surface seen: the one with the smallest distance
            d[box][outer] = dk[outer]
            gx[box][outer] = gxk[outer]
            gy[box][outer] = gyk[outer]
            rho[box][outer] = np.clip(1.0 + dk[outer] / (bevel * r[k].min()), 0.0, 1.0)
        for j in range(K - 1):
            R = hub_r[j]
            if R <= 0:
                continue
            c = verts[t, j + 1]
            box = _box(c[0] - R - 2.0, c[1] - R - 2.0, c[0] + R + 2.0, c[1] + R + 2.0, W_, H_)
            if box is None:
                continue
            vx, vy = px[box] - c[0], py[box] - c[1]
            dist = np.hypot(vx, vy)
            dj = dist - R
            outer = dj < d[box]
            safe = np.maximum(dist, _EPS)
            d[box][outer] = dj[outer]
            gx[box][outer] = (vx / safe)[outer]
            gy[box][outer] = (vy / safe)[outer]
            rho[box][outer] = np.clip(1.0 + dj[outer] / (bevel * R), 0.0, 1.0)
        return d, idx, gx, gy, rho

    frames, labels, labels_full, occ_mask = _render(
        T, W, H, geometry if link_shape == "capsule" else box_geometry, alb, background=background, lighting=lighting, shadow=shadow,
        noise_sigma=noise_sigma, blur_sigma=blur_sigma, gain_jitter=gain_jitter,
        occluders=occs, rng=rng)
    centre = _polyline_dense(verts, L)
    info = dict(object_rgb=alb, background=background, lighting=lighting, shadow=shadow,
                noise_sigma=noise_sigma, blur_sigma=blur_sigma, gain_jitter=gain_jitter,
                occluders=tuple(occs),
                base_xy=verts[:, 0].copy(),
                base_angle=_per_frame(base_angle, "base_angle", T, ()), link_shape=link_shape)
    if link_shape == "box":
        info.update(corner=corner, bevel=bevel, hub=hub)
    return SyntheticSequence(
        frames=frames, labels=labels, labels_full=labels_full, occluder=occ_mask,
        joints=verts[:, 1:-1].copy(), joint_angles=q, link_axes=verts, lengths=L.copy(),
        radii=r.copy(), centreline=centre, name=str(name), info=info)


def render_elastic_rod(
    *,
    length: float,
    radius: float,
    curvature: object,
    base_xy: object,
    base_angle: object = 0.0,
    image_size: tuple[int, int] = (320, 240),
    object_rgb: object = (0.85, 0.55, 0.3),
    background: Background | tuple[float, float, float] | None = None,
    lighting: Lighting | None = None,
    shadow: Shadow | None = None,
    noise_sigma: float = 4.0 / 255.0,
    blur_sigma: float = 0.5,
    gain_jitter: float = 0.0,
    occluder: Occluder | Sequence[Occluder] | None = None,
    seed: int | np.random.Generator | None = None,
    name: str = "elastic_rod",
) -> SyntheticSequence:
    """Render a tube of constant radius whose centreline is a circular arc.

    The centreline starts at ``base_xy`` with tangent direction ``base_angle`` and has
    the same curvature everywhere along it in each frame (no kink), so the tangent
    angle at arc length ``s`` is ``base_angle + curvature * s``. The ends are round.
    All object pixels have label 1; there are no joints.

    Args:
        length: arc length of the centreline, px, > 0.
        radius: tube radius, px, > 0.
        curvature: ``(T,)`` signed curvature per frame, 1/px (positive turns towards
            ``+angle``, i.e. clockwise on screen); ``|curvature| * length < 2 pi``.
        base_xy, base_angle, image_size, object_rgb, background, lighting, shadow,
        noise_sigma, blur_sigma, gain_jitter, occluder, seed, name: as in
            :func:`render_chain` (``object_rgb`` is ``(3,)``).

    Returns:
        A :class:`SyntheticSequence` with ``K = 1``: ``joints`` ``(T, 0, 2)``,
        ``joint_angles`` ``(T, 0)``, ``link_axes`` ``(T, 2, 2)`` (both ends),
        ``centreline`` the sampled arc, ``info['curvature']`` the curvature.
    """
    Ls = _check_scalar(length, "length", lo=0.0, lo_open=True)
    rad = _check_scalar(radius, "radius", lo=0.0, lo_open=True)
    kap = _as_array(curvature, "curvature")
    if kap.ndim != 1 or kap.shape[0] < 1:
        raise ValueError(f"curvature: expected shape (T,) with T >= 1, got {kap.shape}")
    if np.abs(kap).max() * Ls >= 2 * math.pi:
        raise ValueError(f"curvature: expected |curvature| * length < 2 pi, got {np.abs(kap).max() * Ls:.6g}")
    T = kap.shape[0]
    base = _per_frame(base_xy, "base_xy", T, (2,))
    phi0 = _per_frame(base_angle, "base_angle", T, ())
    W, H = _check_image_size(image_size)
    alb = _as_array(object_rgb, "object_rgb")
    if alb.shape != (3,) or alb.min() < 0 or alb.max() > 1:
        raise ValueError(f"object_rgb: expected 3 values in [0, 1], got {alb.tolist()}")
    background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, rng = _check_render_options(
        background, lighting, shadow, noise_sigma, blur_sigma, gain_jitter, seed)
    occs = _check_occluders(occluder)

    probe = np.linspace(0.0, Ls, 65)

    def geometry(t, px, py):
        H_, W_ = px.shape
        d, idx, gx, gy, rho = _empty_geometry(H_, W_)
        pts = _arc_points(base[t], float(phi0[t]), float(kap[t]), probe)
        ext = rad + 2.0 + Ls / 64.0  # the arc bulges at most one chord spacing between probes
        box = _box(pts[:, 0].min() - ext, pts[:, 1].min() - ext, pts[:, 0].max() + ext,
                   pts[:, 1].max() + ext, W_, H_)
        if box is None:
            return d, idx, gx, gy, rho
        bx, by = px[box], py[box]
        dist, cx, cy = _arc_distance(bx, by, base[t], float(phi0[t]), float(kap[t]), Ls)
        vx, vy = bx - cx, by - cy
        n = np.maximum(np.hypot(vx, vy), _EPS)
        d[box] = dist - rad
        gx[box] = vx / n
        gy[box] = vy / n
        rho[box] = np.clip(dist / rad, 0.0, 1.0)
        return d, idx, gx, gy, rho

    frames, labels, labels_full, occ_mask = _render(
        T, W, H, geometry, alb[None, :], background=background, lighting=lighting, shadow=shadow,
        noise_sigma=noise_sigma, blur_sigma=blur_sigma, gain_jitter=gain_jitter,
        occluders=occs, rng=rng)
    s = np.linspace(0.0, Ls, max(2, int(math.ceil(Ls)) + 1))
    centre = np.stack([_arc_points(base[t], float(phi0[t]), float(kap[t]), s) for t in range(T)])
    ends = centre[:, [0, -1]].copy()
    info = dict(object_rgb=alb, background=background, lighting=lighting, shadow=shadow,
                noise_sigma=noise_sigma, blur_sigma=blur_sigma, gain_jitter=gain_jitter,
                occluders=tuple(occs), curvature=kap.copy(), base_xy=base, base_angle=phi0)
    return SyntheticSequence(
        frames=frames, labels=labels, labels_full=labels_full, occluder=occ_mask,
        joints=np.zeros((T, 0, 2)), joint_angles=np.zeros((T, 0)), link_axes=ends,
        lengths=np.array([Ls]), radii=np.array([[rad, rad]]), centreline=centre,
        name=str(name), info=info)


# --------------------------------------------------------------------------- #
# Random scene parameters for the presets
# --------------------------------------------------------------------------- #
def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    h6 = (h % 1.0) * 6.0
    i = int(h6) % 6
    f = h6 - math.floor(h6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _colour_with_luma(rng: np.random.Generator, luma: float, *, hue=None, sat=None) -> np.ndarray:
    h = rng.uniform(0, 1) if hue is None else hue
    s = rng.uniform(0.0, 0.8) if sat is None else sat
    rgb = _hsv_to_rgb(h, s, 1.0)
    rgb = np.clip(rgb * luma / max(float(_LUMA @ rgb), 1e-6), 0, 1)
    for _ in range(50):  # saturated dark hues cannot get bright: move towards white
        if _LUMA @ rgb >= luma - 0.01:
            break
        rgb = rgb + 0.1 * (1 - rgb)
    return np.clip(rgb, 0.0, 1.0)


def _random_scene(rng: np.random.Generator, *, object_hue=None, object_sat=None,
                  specular=(0.0, 0.25)):
    """Object albedo, background, lighting, shadow, blur and gain jitter."""
    bright = bool(rng.uniform() < 0.5)
    if bright:
        obj_l, bg_l = rng.uniform(0.6, 0.92), rng.uniform(0.03, 0.25)
    else:
        obj_l, bg_l = rng.uniform(0.05, 0.25), rng.uniform(0.55, 0.9)
    obj = _colour_with_luma(rng, obj_l, hue=object_hue, sat=object_sat)
    bgc = _colour_with_luma(rng, bg_l, sat=rng.uniform(0.0, 0.5))
    background = Background(
        rgb=tuple(bgc), gradient=rng.uniform(0.0, 0.25), gradient_angle=rng.uniform(0, 2 * math.pi),
        vignette=rng.uniform(0.0, 0.25), texture=rng.uniform(0.0, 0.05),
        texture_scale=rng.uniform(25.0, 80.0))
    lz = rng.uniform(0.5, 0.9)
    az = rng.uniform(0, 2 * math.pi)
    lxy = math.sqrt(1 - lz * lz)
    lighting = Lighting(direction=(lxy * math.cos(az), lxy * math.sin(az), lz),
                        ambient=rng.uniform(0.2, 0.4), diffuse=rng.uniform(0.6, 0.85),
                        specular=rng.uniform(*specular), shininess=rng.uniform(10.0, 40.0))
    shadow = None
    if rng.uniform() < 0.6:
        dist = rng.uniform(3.0, 10.0)
        shadow = Shadow(offset=(-dist * math.cos(az), -dist * math.sin(az)),
                        blur_sigma=rng.uniform(2.0, 6.0), strength=rng.uniform(0.15, 0.45))
    return dict(object_rgb=obj, background=background, lighting=lighting, shadow=shadow,
                blur_sigma=rng.uniform(0.3, 0.9), gain_jitter=rng.uniform(0.0, 0.015),
                object_brighter=bright)


def cut_at_base(seq: SyntheticSequence, fraction: float = 0.3) -> SyntheticSequence:
    """The sequence cropped so that its base link runs out of the image.

    The crop line runs across the image's longer extent of the base link: along x when the
    base link points mostly along x (on average over the frames), else along y, at
    ``fraction`` of the way from the base end to the first joint (the end vertex for a rod)
    in the frame where that lies farthest into the chain's side; the frames keep the
    side the chain extends to. So in every frame at least ``fraction`` of the base link
    is outside the picture, as an arm whose shoulder is out of view.

    Args:
        seq: a :class:`SyntheticSequence`.
        fraction: in ``(0, 1)`` (default 0.3).

    Returns:
        A new :class:`SyntheticSequence`: images and label maps cropped, coordinates
        (``joints``, ``link_axes``, ``centreline``) shifted to the crop's pixel grid;
        ``info["crop"] = (x0, x1, y0, y1)`` (the kept columns ``x0 .. x1 - 1`` and rows).

    Raises:
        ValueError: ``fraction`` outside ``(0, 1)``, or a crop that leaves no pixel.
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction: expected a value in (0, 1), got {fraction}")
    T, H, W = seq.frames.shape[:3]
    base, first = seq.link_axes[:, 0], seq.link_axes[:, 1]
    cut = base + fraction * (first - base)  # (T, 2)
    d = (first - base).mean(0)
    x0, x1, y0, y1 = 0, W, 0, H
    if abs(d[0]) >= abs(d[1]):
        if d[0] > 0:
            x0 = int(math.ceil(cut[:, 0].max()))
        else:
            x1 = int(math.floor(cut[:, 0].min())) + 1
    elif d[1] > 0:
        y0 = int(math.ceil(cut[:, 1].max()))
    else:
        y1 = int(math.floor(cut[:, 1].min())) + 1
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, W), min(y1, H)
    if x1 - x0 < 2 or y1 - y0 < 2:
        raise ValueError(f"the crop ({x0}, {x1}, {y0}, {y1}) of a {W}x{H} sequence leaves no image")
    shift = np.array([x0, y0], dtype=np.float64)

    def crop(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a[:, y0:y1, x0:x1])

    return replace(
        seq, frames=crop(seq.frames), labels=crop(seq.labels), labels_full=crop(seq.labels_full),
        occluder=crop(seq.occluder), joints=seq.joints - shift, link_axes=seq.link_axes - shift,
        centreline=seq.centreline - shift, info={**dict(seq.info), "crop": (x0, x1, y0, y1)})


def _ramp(frames: int, onset: int, duration: float) -> np.ndarray:
    u = np.clip((np.arange(frames) - onset) / max(duration, 1.0), 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _straight_frames(rng: np.random.Generator, frames: int) -> int:
    hi = min(15, max(1, frames // 3))
    lo = min(5, hi)
    return int(rng.integers(lo, hi + 1))


def _bend_schedule(rng: np.random.Generator, frames: int, n_joints: int, *, same_sign: bool,
                   amp_deg=(40.0, 80.0)):
    """Joint angles ``(T, n_joints)``: 0 for the first frames, then smooth ramps."""
    s = _straight_frames(rng, frames)
    q = np.zeros((frames, n_joints))
    onsets = []
    sign0 = 1.0 if rng.uniform() < 0.5 else -1.0
    for j in range(n_joints):
        span = max(1, frames - s)
        onset = s if j == 0 else s + int(rng.integers(0, max(1, int(0.3 * span)) + 1))
        onset = min(onset, frames - 1)
        if n_joints > 1 and j > 0 and rng.uniform() < 0.3:
            onset = s  # sometimes joints start together
        remaining = max(2.0, frames - 1 - onset)
        dur = rng.uniform(0.5, 0.85) * remaining
        sign = sign0 if same_sign else (1.0 if rng.uniform() < 0.5 else -1.0)
        amp = sign * math.radians(rng.uniform(*amp_deg))
        q[:, j] = amp * _ramp(frames, onset, dur)
        onsets.append(onset)
    if n_joints and frames > s:
        q[:s] = 0.0
    return q, s, onsets


def _base_drift(rng: np.random.Generator, frames: int):
    """Slight smooth base translation (up to 8 px) and rotation (up to 8 deg)."""
    ramp = _ramp(frames, 0, frames - 1) if frames > 1 else np.zeros(1)
    mag = rng.uniform(0.0, 8.0)
    ang = rng.uniform(0, 2 * math.pi)
    shift = ramp[:, None] * (mag * np.array([math.cos(ang), math.sin(ang)]))[None, :]
    rot = ramp * math.radians(rng.uniform(-8.0, 8.0))
    return shift, rot


def _place(points: np.ndarray, radii: np.ndarray, W: int, H: int, rng: np.random.Generator,
           margin: float = _MARGIN):
    """Random translation putting every disc ``(points, radii)`` inside the image.

    ``points`` ``(T, M, 2)``, ``radii`` ``(M,)``. Returns the ``(2,)`` offset or None.
    """
    lo = (points - radii[None, :, None]).reshape(-1, 2).min(axis=0)
    hi = (points + radii[None, :, None]).reshape(-1, 2).max(axis=0)
    slack = np.array([W - 1 - 2 * margin, H - 1 - 2 * margin]) - (hi - lo)
    if np.any(slack < 0):
        return None
    return margin - lo + rng.uniform(0, 1, size=2) * slack


def _segments_clear(verts: np.ndarray, r: np.ndarray, gap: float = 2.0) -> bool:
    """True when no two non-adjacent links of any frame come closer than ``gap``."""
    K = r.shape[0]
    if K < 3:
        return True
    s = np.linspace(0, 1, 25)
    for i in range(K):
        for j in range(i + 2, K):
            a = verts[:, j, None, :] + s[None, :, None] * (verts[:, j + 1] - verts[:, j])[:, None, :]
            ai, bi = verts[:, i], verts[:, i + 1]
            e = bi - ai
            u = np.clip(np.einsum("tmk,tk->tm", a - ai[:, None], e) / np.einsum("tk,tk->t", e, e)[:, None], 0, 1)
            dmin = np.linalg.norm(a - (ai[:, None] + u[..., None] * e[:, None]), axis=-1).min()
            if dmin < r[i].max() + r[j].max() + gap:
                return False
    return True


def _random_occluder(rng: np.random.Generator, seq_axes: np.ndarray, radii: np.ndarray,
                     frames: int, straight: int, object_rgb: np.ndarray,
                     bg_rgb: np.ndarray) -> Occluder:
    """An occluder crossing a random point of the chain for 10-25 frames."""
    n = int(min(frames, rng.integers(10, 26)))
    lo = min(straight, max(0, frames - n))
    start = int(rng.integers(lo, max(lo, frames - n) + 1))
    tm = start + n // 2
    K = radii.shape[0]
    k = int(rng.integers(0, K))
    f = rng.uniform(0.25, 0.9)
    a, b = seq_axes[tm, k], seq_axes[tm, k + 1]
    target = a + f * (b - a)
    axis_ang = math.atan2(b[1] - a[1], b[0] - a[0])
    move = axis_ang + math.pi / 2 + rng.uniform(-0.5, 0.5) + (math.pi if rng.uniform() < 0.5 else 0.0)
    size = (float(rng.uniform(14.0, 30.0)), float(rng.uniform(9.0, 22.0)))
    travel = 2.0 * (max(size) + radii.max() + 6.0)
    dvec = 0.5 * travel * np.array([math.cos(move), math.sin(move)])
    for _ in range(200):  # a colour far from both the object and the background
        rgb = rng.uniform(0, 1, size=3)
        if np.linalg.norm(rgb - object_rgb) > 0.45 and np.linalg.norm(rgb - bg_rgb) > 0.3:
            break
    return Occluder(start_frame=start, end_frame=start + n, start_xy=tuple(target - dvec),
                    end_xy=tuple(target + dvec), size=size,
                    shape="ellipse" if rng.uniform() < 0.5 else "rectangle",
                    rgb=tuple(float(v) for v in rgb), angle=float(rng.uniform(0, math.pi)))


def _check_preset_args(frames: object, noise_sigma: object, image_size: object):
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)):
        raise TypeError(f"frames: expected an int, got {type(frames).__name__}")
    if frames < 2:
        raise ValueError(f"frames: expected >= 2, got {frames}")
    _check_scalar(noise_sigma, "noise_sigma", lo=0.0)
    return int(frames), _check_image_size(image_size)


def _chain_preset(rng: np.random.Generator, *, frames: int, image_size: tuple[int, int],
                  sample_shape: Callable[[], tuple[np.ndarray, np.ndarray]], same_sign: bool,
                  scene: dict, occluder: bool, noise_sigma: float, name: str,
                  object_rgb_per_link: np.ndarray | None = None, link_shape: str = "capsule",
                  corner: float = 0.3) -> SyntheticSequence:
    W, H = image_size
    # a box link reaches sqrt(2) times its half-width from its end vertices (capsule: 1x)
    reach = math.sqrt(2.0) if link_shape == "box" else 1.0
    for _ in range(400):
        lengths, radii = sample_shape()
        K = lengths.shape[0]
        q, straight, onsets = _bend_schedule(rng, frames, K - 1, same_sign=same_sign)
        shift, rot = _base_drift(rng, frames)
        theta0 = rng.uniform(0, 2 * math.pi)
        local = chain_vertices(lengths, q, shift, theta0 + rot)
        vr = reach * np.maximum(np.concatenate([radii[:, 0], [0.0]]), np.concatenate([[0.0], radii[:, 1]]))
        if not _segments_clear(local, reach * radii):  # (x 1.0 leaves capsule radii exact)
            continue
        off = _place(local, vr, W, H, rng)
        if off is None:
            continue
        base_xy = shift + off[None, :]
        axes = chain_vertices(lengths, q, base_xy, theta0 + rot)
        occ = None
        if occluder:
            occ = _random_occluder(rng, axes, radii, frames, straight, scene["object_rgb"],
                                   np.asarray(scene["background"].rgb))
        seq = render_chain(
            lengths=lengths, radii=radii, joint_angles=q, base_xy=base_xy, base_angle=theta0 + rot,
            image_size=image_size,
            object_rgb=scene["object_rgb"] if object_rgb_per_link is None else object_rgb_per_link,
            background=scene["background"], lighting=scene["lighting"], shadow=scene["shadow"],
            noise_sigma=noise_sigma, blur_sigma=scene["blur_sigma"],
            gain_jitter=scene["gain_jitter"], occluder=occ, seed=rng, name=name,
            link_shape=link_shape, corner=corner)
        seq.info.update(straight_frames=straight, bend_onsets=tuple(onsets),
                        object_brighter=scene["object_brighter"])
        return seq
    raise ValueError(f"{name}: could not fit the chain's motion inside image_size={image_size} "
                     f"with a {_MARGIN:g} px margin; use a larger image")


# --------------------------------------------------------------------------- #
# Presets
# --------------------------------------------------------------------------- #
def robot_arm_2link(*, frames: int = 60, seed: int | np.random.Generator | None = 0,
                    occluder: bool = False, image_size: tuple[int, int] = (320, 240),
                    noise_sigma: float = 4.0 / 255.0) -> SyntheticSequence:
    """A 2-link robot arm: straight cylindrical links, the second one thinner.

    Lengths 60-100 px, radii 9-15 px (link 2 at most link 1's), uniform or slightly
    different colours per link, shinier than skin. The arm starts straight for
    5-15 frames, then the elbow bends by 40-80 degrees (either sign); the base drifts
    slightly. With ``occluder=True`` a differently coloured ellipse or rectangle
    crosses in front of it for 10-25 frames.

    Args:
        frames: number of frames ``T`` >= 2. Default 60.
        seed: seed or Generator for every random choice (shape, scene, motion, noise).
        occluder: add one occluder.
        image_size: ``(W, H)`` px. Default ``(320, 240)``.
        noise_sigma: sensor noise std in colour units. Default ``4/255``.

    Returns:
        A :class:`SyntheticSequence` with ``K = 2``; ``info`` holds the scene and the
        motion schedule (``straight_frames``, ``bend_onsets``).
    """
    frames, image_size = _check_preset_args(frames, noise_sigma, image_size)
    rng = _make_rng(seed)
    scene = _random_scene(rng, specular=(0.15, 0.5))

    def shape():
        r1 = rng.uniform(10.0, 15.0)
        r2 = rng.uniform(9.0, r1)
        return np.array([rng.uniform(60.0, 100.0), rng.uniform(60.0, 100.0)]), np.array([[r1, r1], [r2, r2]])

    per_link = None
    if rng.uniform() < 0.5:
        tint = np.clip(scene["object_rgb"] * rng.uniform(0.8, 1.2, size=3), 0, 1)
        per_link = np.stack([scene["object_rgb"], tint])
    return _chain_preset(rng, frames=frames, image_size=image_size, sample_shape=shape,
                         same_sign=False, scene=scene, occluder=occluder, noise_sigma=noise_sigma,
                         name="robot_arm_2link", object_rgb_per_link=per_link)


def finger_3link(*, frames: int = 60, seed: int | np.random.Generator | None = 0,
                 occluder: bool = False, image_size: tuple[int, int] = (320, 240),
                 noise_sigma: float = 4.0 / 255.0) -> SyntheticSequence:
    """A 3-link finger: fleshy tapered phalanges of decreasing length and width.

    Proximal 75-100 px, middle 55-75 px, distal 50-62 px long; each link tapers
    (radius from about 15 px at the knuckle down to about 7 px at the tip) and the
    next link starts slightly wider or narrower than the previous one ended, so the
    widths are unequal. Skin-like colour most of the time (otherwise a 'glove' of
    any colour), low specular. Starts straight for 5-15 frames, then both joints
    flex the same way by 40-80 degrees each, with their own timing.

    Args:
        frames, seed, occluder, image_size, noise_sigma: as in :func:`robot_arm_2link`.

    Returns:
        A :class:`SyntheticSequence` with ``K = 3``.
    """
    frames, image_size = _check_preset_args(frames, noise_sigma, image_size)
    rng = _make_rng(seed)
    skin = rng.uniform() < 0.7
    scene = _random_scene(rng, object_hue=rng.uniform(0.0, 0.1) if skin else None,
                          object_sat=rng.uniform(0.25, 0.6) if skin else None, specular=(0.0, 0.12))

    def shape():
        lengths = np.array([rng.uniform(75.0, 100.0), rng.uniform(55.0, 75.0), rng.uniform(50.0, 62.0)])
        r0 = rng.uniform(12.5, 15.0)
        r1e = r0 * rng.uniform(0.8, 0.95)
        r2s = np.clip(r1e * rng.uniform(0.9, 1.08), 9.0, 14.0)
        r2e = r2s * rng.uniform(0.8, 0.95)
        r3s = np.clip(r2e * rng.uniform(0.9, 1.08), 8.0, 12.0)
        r3e = rng.uniform(7.0, min(9.5, r3s))
        return lengths, np.array([[r0, r1e], [r2s, r2e], [r3s, r3e]])

    return _chain_preset(rng, frames=frames, image_size=image_size, sample_shape=shape,
                         same_sign=True, scene=scene, occluder=occluder, noise_sigma=noise_sigma,
                         name="finger_3link")


def random_chain(n_links: int, *, frames: int = 60, seed: int | np.random.Generator | None = 0,
                 occluder: bool = False, image_size: tuple[int, int] = (320, 240),
                 noise_sigma: float = 4.0 / 255.0) -> SyntheticSequence:
    """A random ``n_links`` chain: lengths 50-100 px, radii 7-15 px, random scene.

    Links are uniform or tapered (half the time), joints bend by 40-80 degrees with
    random signs and staggered onsets after 5-15 straight frames; the motion fits
    inside the image with a margin and non-adjacent links never touch.

    Args:
        n_links: number of links ``K >= 1`` (1 gives a rigid moving capsule).
        frames, seed, occluder, image_size, noise_sigma: as in :func:`robot_arm_2link`.

    Returns:
        A :class:`SyntheticSequence` with ``K = n_links``.
    """
    if isinstance(n_links, bool) or not isinstance(n_links, (int, np.integer)):
        raise TypeError(f"n_links: expected an int, got {type(n_links).__name__}")
    if n_links < 1:
        raise ValueError(f"n_links: expected >= 1, got {n_links}")
    frames, image_size = _check_preset_args(frames, noise_sigma, image_size)
    rng = _make_rng(seed)
    scene = _random_scene(rng, specular=(0.0, 0.4))
    tapered = rng.uniform() < 0.5

    def shape():
        lengths = rng.uniform(50.0, 100.0, size=n_links)
        if tapered:
            radii = rng.uniform(7.0, 15.0, size=(n_links, 2))
        else:
            radii = np.repeat(rng.uniform(7.0, 15.0, size=(n_links, 1)), 2, axis=1)
        return lengths, radii

    return _chain_preset(rng, frames=frames, image_size=image_size, sample_shape=shape,
                         same_sign=rng.uniform() < 0.5, scene=scene, occluder=occluder,
                         noise_sigma=noise_sigma, name=f"random_chain_{n_links}link")


def box_arm(n_links: int = 2, *, frames: int = 60, seed: int | np.random.Generator | None = 0,
            occluder: bool = False, image_size: tuple[int, int] = (320, 240),
            noise_sigma: float = 4.0 / 255.0) -> SyntheticSequence:
    """A robot arm of ``n_links`` flat rectangular links with rounded corners.

    The links are boxes (``render_chain(link_shape="box")``): each one extends past
    its joints by its half-width, so consecutive links overlap around the joint,
    with a hub disc at every joint. Lengths 60-100 px, half-widths 7-15 px (each
    link at most as wide as the previous one, untapered), corner radius 0.1-0.6 of
    the half-width. Brushed-metal greys (higher specular) or painted colours, half
    the time with slightly different colours per link. Starts straight for 5-15
    frames, then every joint bends by 40-80 degrees (random signs, staggered
    onsets); the base drifts slightly; the motion fits inside the image with a
    margin and non-adjacent links never touch. With ``occluder=True`` a differently
    coloured ellipse or rectangle crosses in front of it for 10-25 frames.

    Args:
        n_links: number of links ``K >= 1``. Default 2.
        frames, seed, occluder, image_size, noise_sigma: as in :func:`robot_arm_2link`.

    Returns:
        A :class:`SyntheticSequence` with ``K = n_links``; ``info`` also holds
        ``link_shape='box'``, ``corner`` and ``metallic``.
    """
    if isinstance(n_links, bool) or not isinstance(n_links, (int, np.integer)):
        raise TypeError(f"n_links: expected an int, got {type(n_links).__name__}")
    if n_links < 1:
        raise ValueError(f"n_links: expected >= 1, got {n_links}")
    n_links = int(n_links)
    frames, image_size = _check_preset_args(frames, noise_sigma, image_size)
    rng = _make_rng(seed)
    metallic = bool(rng.uniform() < 0.5)
    if metallic:
        scene = _random_scene(rng, object_sat=rng.uniform(0.0, 0.08), specular=(0.3, 0.7))
    else:
        scene = _random_scene(rng, object_sat=rng.uniform(0.45, 0.9), specular=(0.05, 0.35))
    corner = float(rng.uniform(0.1, 0.6))

    def shape():
        lengths = rng.uniform(60.0, 100.0, size=n_links)
        h = np.empty(n_links)
        h[0] = rng.uniform(10.0, 15.0)
        for k in range(1, n_links):
            h[k] = rng.uniform(max(7.0, 0.7 * h[k - 1]), h[k - 1])
        return lengths, np.stack([h, h], axis=1)

    per_link = None
    if n_links > 1 and rng.uniform() < 0.5:
        tint = np.clip(scene["object_rgb"] * rng.uniform(0.8, 1.2, size=3), 0, 1)
        per_link = np.stack([scene["object_rgb"] if k % 2 == 0 else tint for k in range(n_links)])
    seq = _chain_preset(rng, frames=frames, image_size=image_size, sample_shape=shape,
                        same_sign=False, scene=scene, occluder=occluder, noise_sigma=noise_sigma,
                        name=f"box_arm_{n_links}link", object_rgb_per_link=per_link,
                        link_shape="box", corner=corner)
    seq.info.update(metallic=metallic)
    return seq


def elastic_rod(*, frames: int = 60, seed: int | np.random.Generator | None = 0,
                occluder: bool = False, image_size: tuple[int, int] = (320, 240),
                noise_sigma: float = 4.0 / 255.0) -> SyntheticSequence:
    """The negative control: an elastic rod bending smoothly, never kinking.

    Arc length 150-240 px, radius 8-14 px; straight for 5-15 frames, then the
    (uniform) curvature grows smoothly until the rod's total turning angle reaches
    70-150 degrees (either sign); the base drifts slightly. Same scene variety as the
    chains.

    Args:
        frames, seed, occluder, image_size, noise_sigma: as in :func:`robot_arm_2link`.

    Returns:
        A :class:`SyntheticSequence` with ``K = 1`` (see :func:`render_elastic_rod`).
    """
    frames, image_size = _check_preset_args(frames, noise_sigma, image_size)
    W, H = image_size
    rng = _make_rng(seed)
    scene = _random_scene(rng)
    for _ in range(400):
        length = rng.uniform(150.0, 240.0)
        radius = rng.uniform(8.0, 14.0)
        straight = _straight_frames(rng, frames)
        total = math.radians(rng.uniform(70.0, 150.0)) * (1.0 if rng.uniform() < 0.5 else -1.0)
        dur = rng.uniform(0.5, 0.85) * max(2.0, frames - 1 - straight)
        kappa = total / length * _ramp(frames, straight, dur)
        shift, rot = _base_drift(rng, frames)
        theta0 = rng.uniform(0, 2 * math.pi)
        s = np.linspace(0.0, length, 33)
        local = np.stack([_arc_points(shift[t], theta0 + rot[t], kappa[t], s) for t in range(frames)])
        off = _place(local, np.full(s.shape, radius), W, H, rng)
        if off is None:
            continue
        base_xy = shift + off[None, :]
        occ = None
        if occluder:
            axes = np.stack([_arc_points(base_xy[t], theta0 + rot[t], kappa[t], s[[0, 16, 32]])
                             for t in range(frames)])
            occ = _random_occluder(rng, axes, np.array([[radius, radius]] * 2), frames, straight,
                                   scene["object_rgb"], np.asarray(scene["background"].rgb))
        seq = render_elastic_rod(
            length=length, radius=radius, curvature=kappa, base_xy=base_xy, base_angle=theta0 + rot,
            image_size=image_size, object_rgb=scene["object_rgb"], background=scene["background"],
            lighting=scene["lighting"], shadow=scene["shadow"], noise_sigma=noise_sigma,
            blur_sigma=scene["blur_sigma"], gain_jitter=scene["gain_jitter"], occluder=occ,
            seed=rng, name="elastic_rod")
        seq.info.update(straight_frames=straight, total_bend=total,
                        object_brighter=scene["object_brighter"])
        return seq
    raise ValueError(f"elastic_rod: could not fit the rod's motion inside image_size={image_size} "
                     f"with a {_MARGIN:g} px margin; use a larger image")
