"""Joint location from the relative motion of two parts (seed §3.2, eq. 6-8).

A point rigidly attached to part ``k`` has world position ``x_k(t) = c_k(t) + R_k(t) p_k``
(eq. 6-7), with ``c_k`` the part's centre, ``R_k`` its rotation (model frame -> world) and
``p_k`` the point in the part's model frame. The joint is the point that both parts share
at every frame, ``x_0(t) = x_1(t)``, so for every frame ``t``

    R_0(t) p_0 - R_1(t) p_1 = c_1(t) - c_0(t)                                  (eq. 8)

Stacking all ``T`` frames gives ``T d`` equations in the ``2 d`` unknowns ``(p_0, p_1)``,
solved here in (weighted, optionally Tikhonov-regularised) least squares. This is the
symmetric centre-of-rotation estimate (SCoRE, Ehrig et al. 2006); the seed stacks two
frames, this stacks any number.

What the data determine
-----------------------
Write ``Q(t) = R_0(t)^T R_1(t)`` for the relative rotation of part 1 seen from part 0.
The homogeneous system ``R_0 p_0 = R_1 p_1`` for all ``t`` means ``p_0 = Q(t) p_1`` for all
``t``, so the null space of the stacked system is ``{(Q p_1, p_1) : Q(t) p_1 the same for all
t}``:

- **No relative rotation** (``Q`` constant): the null space is ``d``-dimensional. Only the
  combination ``p_0 - Q p_1`` (the offset between the two frames) is observable; every point
  rigidly attached to both parts satisfies eq. 8 equally well.
- **2D, any change of relative rotation**: a planar rotation fixes only the origin, so the
  system is full rank as soon as two frames differ in relative angle.
- **3D hinge** (all relative rotations about one axis ``a`` of part 1): ``p_1`` is determined
  only up to a shift along ``a`` (one-dimensional null space); use ``ridge`` with a prior to
  pin the position along the axis.
- **3D ball joint** with relative rotations about at least two distinct axes: full rank.

The normalised normal matrix is ``[[I, -M], [-M^T, I]]`` with ``M`` the weighted mean of
``Q(t)``; its eigenvalues are ``1 +- sigma_i(M)``, so the stacked system's conditioning (smallest
over largest singular value) is ``sqrt((1 - sigma_max(M)) / (1 + sigma_max(M)))``: 0 without
relative rotation, growing with the spread of the relative rotations; e.g. for two frames in 2D
whose relative angles differ by ``theta`` it is ``tan(theta / 4)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from torch_artseg._checks import (
    broadcast_shapes,
    check_finite,
    check_floating,
    check_positive,
    check_same_device_dtype,
    check_shape,
    check_tensor,
)
from torch_artseg._ops import dot
from torch_artseg.tracking.ekf import GaussianState, ekf_update

__all__ = ["JointSolution", "solve_joint", "joint_residuals", "JointEstimate", "solve_joint_map", "link_point_noise",
           "RobustJointEstimate", "solve_joint_robust", "AxesCrossing", "axes_crossing", "crossing_update"]


class JointSolution(NamedTuple):
    """Result of :func:`solve_joint`.

    Attributes:
        p0: ``(..., d)`` joint in part 0's model frame (world units).
        p1: ``(..., d)`` joint in part 1's model frame (world units).
        points: ``(..., T, d)`` world joint per frame: the midpoint of ``c0 + R0 p0`` and
            ``c1 + R1 p1``.
        residual: ``(...,)`` weighted rms over frames of the gap ``|x0(t) - x1(t)|`` between the
            two parts' copies of the joint, in world units (0 for a perfect articulation).
        conditioning: ``(...,)`` smallest over largest singular value of the (weighted,
            unregularised) stacked system, in ``[0, 1]``; near 0 means the relative motion does
            not yet determine the joint (see the module docstring). Detached: a diagnostic,
            not a differentiable output.
    """

    p0: Tensor
    p1: Tensor
    points: Tensor
    residual: Tensor
    conditioning: Tensor


def _rotation_tol(dtype: torch.dtype) -> float:
    return 10.0 * float(torch.finfo(dtype).eps) ** 0.5


def _check_inputs(R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor) -> tuple[int, int]:
    for name, x in (("R0", R0), ("c0", c0), ("R1", R1), ("c1", c1)):
        check_tensor(x, name)
        check_floating(x, name)
    check_same_device_dtype(R0, {"c0": c0, "R1": R1, "c1": c1}, "R0")
    check_shape(R0, ("*", "T", (2, 3), (2, 3)), "R0")
    T, d = R0.shape[-3], R0.shape[-1]
    check_shape(R0, ("*", T, d, d), "R0")
    check_shape(R1, ("*", T, d, d), "R1")
    check_shape(c0, ("*", T, d), "c0")
    check_shape(c1, ("*", T, d), "c1")
    if T < 2:
        raise ValueError(f"R0: expected at least T = 2 frames, got T = {T}")
    try:
        broadcast_shapes(R0.shape[:-3], R1.shape[:-3], c0.shape[:-2], c1.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            "R0, c0, R1, c1: batch dimensions do not broadcast: "
            f"{tuple(R0.shape[:-3])}, {tuple(c0.shape[:-2])}, "
            f"{tuple(R1.shape[:-3])}, {tuple(c1.shape[:-2])}"
        ) from err
    for name, x in (("R0", R0), ("c0", c0), ("R1", R1), ("c1", c1)):
        check_finite(x, name)
    tol = _rotation_tol(R0.dtype)
    eye = torch.eye(d, dtype=R0.dtype, device=R0.device)
    for name, R in (("R0", R0), ("R1", R1)):
        with torch.no_grad():
            err = (R.transpose(-1, -2) @ R - eye).abs().amax() if R.numel() else R.new_zeros(())
            if float(err) > tol:
                raise ValueError(
                    f"{name}: expected rotation matrices (R^T R = I within {tol:.2g}), "
                    f"got max |R^T R - I| = {float(err):.3g}"
                )
            if R.numel() and bool((torch.linalg.det(R) <= 0).any()):
                raise ValueError(f"{name}: expected rotations with det = +1, got a reflection")
    return T, d


def joint_residuals(
    R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor, p0: Tensor, p1: Tensor
) -> Tensor:
    """Per-frame gap between the two parts' copies of a joint.

    Args:
        R0, R1: ``(..., T, d, d)`` rotations (model frame -> world) of parts 0 and 1, d = 2 or 3.
        c0, c1: ``(..., T, d)`` part centres in world units.
        p0, p1: ``(..., d)`` the joint in part 0's and part 1's model frames.

    Returns:
        ``(..., T, d)`` residual ``(c0 + R0 p0) - (c1 + R1 p1)``, which equals
        ``R0 p0 - R1 p1 - (c1 - c0)``, the residual of seed eq. 8, in world units.
    """
    T, d = _check_inputs(R0, c0, R1, c1)
    for name, p in (("p0", p0), ("p1", p1)):
        check_tensor(p, name)
        check_floating(p, name)
        check_shape(p, ("*", d), name)
        check_finite(p, name)
    check_same_device_dtype(R0, {"p0": p0, "p1": p1}, "R0")
    x0 = c0 + (R0 @ p0[..., None, :, None])[..., 0]
    x1 = c1 + (R1 @ p1[..., None, :, None])[..., 0]
    return x0 - x1


def solve_joint(
    R0: Tensor,
    c0: Tensor,
    R1: Tensor,
    c1: Tensor,
    *,
    weights: Tensor | None = None,
    ridge: float = 0.0,
    prior: tuple[Tensor, Tensor] | None = None,
) -> JointSolution:
    """Locate the joint of two parts from their motion over ``T >= 2`` frames (seed eq. 8).

    Minimises over ``(p0, p1)``

        sum_t w_t |R0(t) p0 - R1(t) p1 - (c1(t) - c0(t))|^2 / sum_t w_t
            + ridge * (|p0 - q0|^2 + |p1 - q1|^2)

    with ``(q0, q1)`` the ``prior`` (zeros by default). The data term is a weighted *mean*, so
    ``ridge`` is dimensionless relative to it: ``ridge = 1e-3`` shifts a well-determined joint
    by about 0.1 % of its distance from the prior, while it pins the undetermined directions
    (see the module docstring) to the prior. The stacked, row-weighted system is solved with
    an SVD-based pseudo-inverse (no squared condition number; differentiable; the same on
    CPU and CUDA). Without ridge, a rank-deficient system gets its minimum-norm solution
    (``|p0|^2 + |p1|^2`` smallest); with no relative rotation and ``R0 = R1`` that places the
    joint at the midpoint of the two centres. Check ``conditioning`` before trusting the
    result.

    Args:
        R0, R1: ``(..., T, d, d)`` rotations (model frame -> world) of parts 0 and 1 per frame,
            ``d`` = 2 or 3; orthonormal with det +1 within ``10 sqrt(eps)`` of the dtype.
        c0, c1: ``(..., T, d)`` part centres per frame, world units. Leading batch dimensions of
            all four broadcast.
        weights: optional ``(..., T)`` non-negative per-frame weights (e.g. inverse variances
            of the fits); their scale does not matter, their sum must be > 0. Default: uniform.
        ridge: Tikhonov weight ``>= 0`` toward ``prior``, default 0 (plain least squares).
        prior: optional ``(q0, q1)``, each ``(..., d)``, the joint in each part's frame that the
            ridge pulls toward (e.g. the previous estimate). Default zeros (the part centres).

    Returns:
        :class:`JointSolution` ``(p0 (..., d), p1 (..., d), points (..., T, d),
        residual (...,), conditioning (...,))``.

    Raises:
        TypeError: non-tensor or non-floating inputs, or mixed dtype/device.
        ValueError: wrong shapes (T < 2, d not 2 or 3, mismatched T or d), non-finite values,
            matrices that are not rotations, negative weights or a zero weight sum, negative ridge.
    """
    T, d = _check_inputs(R0, c0, R1, c1)
    ridge = float(ridge)
    if not (math.isfinite(ridge) and ridge >= 0.0):
        raise ValueError(f"ridge: expected a finite value >= 0, got {ridge}")
    dtype, device = R0.dtype, R0.device
    batch = broadcast_shapes(R0.shape[:-3], R1.shape[:-3], c0.shape[:-2], c1.shape[:-2])

    if weights is None:
        w = torch.ones((*batch, T), dtype=dtype, device=device)
    else:
        check_tensor(weights, "weights")
        check_floating(weights, "weights")
        check_same_device_dtype(R0, {"weights": weights}, "R0")
        check_shape(weights, ("*", T), "weights")
        check_finite(weights, "weights")
        check_positive(weights, "weights", allow_zero=True)
        try:
            batch = broadcast_shapes(batch, weights.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"weights: batch dimensions {tuple(weights.shape[:-1])} do not broadcast "
                f"with the poses' {tuple(batch)}"
            ) from err
        w = weights.expand(*batch, T)
        if bool((w.sum(-1) <= 0).any()):
            raise ValueError("weights: expected a positive sum over frames, got 0")

    if prior is not None:
        if not isinstance(prior, (tuple, list)) or len(prior) != 2:
            raise TypeError(f"prior: expected a pair (q0, q1) of tensors, got {type(prior).__name__}")
        q0, q1 = prior
        for name, q in (("prior[0]", q0), ("prior[1]", q1)):
            check_tensor(q, name)
            check_floating(q, name)
            check_shape(q, ("*", d), name)
            check_finite(q, name)
        check_same_device_dtype(R0, {"prior[0]": q0, "prior[1]": q1}, "R0")
        try:
            batch = broadcast_shapes(batch, q0.shape[:-1], q1.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"prior: batch dimensions {tuple(q0.shape[:-1])}, {tuple(q1.shape[:-1])} do not "
                f"broadcast with the poses' {tuple(batch)}"
            ) from err
        q = torch.cat([q0.expand(*batch, d), q1.expand(*batch, d)], dim=-1)
    else:
        q = torch.zeros((*batch, 2 * d), dtype=dtype, device=device)
    w = w.expand(*batch, T)

    R0b = R0.expand(*batch, T, d, d)
    R1b = R1.expand(*batch, T, d, d)
    dc = (c1 - c0).expand(*batch, T, d)

    # Row weights sqrt(w_t / sum w): the data term becomes a plain sum of squares.
    sw = (w / w.sum(-1, keepdim=True)).sqrt()[..., None, None]  # (..., T, 1, 1)
    A = torch.cat([R0b, -R1b], dim=-1) * sw  # (..., T, d, 2d)
    A = A.reshape(*batch, T * d, 2 * d)
    b = (dc[..., None] * sw).reshape(*batch, T * d, 1)

    with torch.no_grad():
        s = torch.linalg.svdvals(A)
        conditioning = s[..., -1] / s[..., 0].clamp_min(torch.finfo(dtype).tiny)

    if ridge > 0.0:
        sr = ridge**0.5
        eye = torch.eye(2 * d, dtype=dtype, device=device).expand(*batch, 2 * d, 2 * d)
        A = torch.cat([A, sr * eye], dim=-2)
        b = torch.cat([b, sr * q[..., None]], dim=-2)

    x = (torch.linalg.pinv(A) @ b)[..., 0]  # (..., 2d)
    p0, p1 = x[..., :d], x[..., d:]

    x0 = c0 + (R0 @ p0[..., None, :, None])[..., 0]
    x1 = c1 + (R1 @ p1[..., None, :, None])[..., 0]
    points = 0.5 * (x0 + x1)
    gap2 = ((x0 - x1) ** 2).sum(-1)  # (..., T)
    msq = (w * gap2).sum(-1) / w.sum(-1)
    # sqrt with a zero (not infinite) gradient at an exact fit.
    pos = msq > 0
    residual = torch.where(pos, torch.where(pos, msq, torch.ones_like(msq)).sqrt(), torch.zeros_like(msq))
    return JointSolution(p0, p1, points, residual, conditioning)


class JointEstimate(NamedTuple):
    """Result of :func:`solve_joint_map`.

    Attributes:
        p0, p1: ``(..., d)`` the joint in part 0's and part 1's model frames (world units).
        points: ``(..., T, d)`` world joint per frame (midpoint of the two parts' copies).
        residual: ``(...,)`` weighted rms over frames of the gap ``|x0(t) - x1(t)|``, world
            units (as :attr:`JointSolution.residual`).
        covariance: ``(..., 2d, 2d)`` posterior covariance of ``[p0; p1]`` (the inverse of the
            normal matrix, prior included): the Kalman filter's initial state covariance.
        mahalanobis: ``(..., T)`` per-frame whitened residual ``sqrt(r^T N^-1 r)`` (in units
            of the frame's noise; about ``sqrt(d)`` for a frame that fits as expected). Detached.
    """

    p0: Tensor
    p1: Tensor
    points: Tensor
    residual: Tensor
    covariance: Tensor
    mahalanobis: Tensor


def link_point_noise(R: Tensor, lateral: Tensor | float, axial: Tensor | float) -> Tensor:
    """Covariance of a point carried by a part whose position is uncertain by ``lateral``
    across its axis and ``axial`` along it (standard deviations, world units).

    The part's axis is its model ``y`` axis, ``R[..., :, 1]``: a link whose both ends are
    joints is located along its axis only by those joints, so its ``axial`` uncertainty is
    much larger than its ``lateral`` one (its sides fix it across).

    Args:
        R: ``(..., d, d)`` rotations (model frame -> world), d = 2 or 3.
        lateral, axial: standard deviations (scalars or tensors broadcasting with ``R[..., 0, 0]``).

    Returns:
        ``(..., d, d)``: ``lateral^2 I + (axial^2 - lateral^2) u u^T`` with ``u = R[..., :, 1]``.
    """
    check_tensor(R, "R")
    check_floating(R, "R")
    check_shape(R, ("*", (2, 3), (2, 3)), "R")
    d = R.shape[-1]
    if R.shape[-2] != d:
        raise ValueError(f"R: expected square (..., d, d) rotations, got {tuple(R.shape)}")
    lat = torch.as_tensor(lateral, dtype=R.dtype, device=R.device)
    ax = torch.as_tensor(axial, dtype=R.dtype, device=R.device)
    if bool((lat <= 0).any()) or bool((ax <= 0).any()):
        raise ValueError("lateral, axial: expected positive standard deviations")
    u = R[..., :, 1]
    eye = torch.eye(d, dtype=R.dtype, device=R.device)
    return (lat.square()[..., None, None] * eye
            + (ax.square() - lat.square())[..., None, None] * u[..., :, None] * u[..., None, :])


def solve_joint_map(
    R0: Tensor,
    c0: Tensor,
    R1: Tensor,
    c1: Tensor,
    *,
    noise: Tensor,
    weights: Tensor | None = None,
    prior_mean: Tensor | None = None,
    prior_precision: Tensor | None = None,
) -> JointEstimate:
    """The joint of two parts from their motion (seed eq. 8) with per-frame noise and a
    Gaussian prior: the maximum a posteriori estimate.

    Minimises over ``x = [p0; p1]``

        sum_t w_t r_t^T N_t^-1 r_t + (x - q)^T L (x - q),   r_t = R0(t) p0 - R1(t) p1 - (c1(t) - c0(t))

    with ``N_t`` the covariance of frame ``t``'s residual (e.g. :func:`link_point_noise` of
    each part, summed) and ``(q, L)`` the prior's mean and precision. Unlike
    :func:`solve_joint`, the data term is a *sum*: each frame adds its information, so the
    prior matters only in the directions the motion does not determine yet (no relative
    rotation; a 3D hinge's axis), and less as frames accumulate. With ``N_t = s^2 I`` and no
    prior it gives :func:`solve_joint`'s solution. Solved by Cholesky on the normal
    equations (a ``2d x 2d`` system); differentiable.

    Args:
        R0, R1: ``(..., T, d, d)`` rotations (model frame -> world), d = 2 or 3.
        c0, c1: ``(..., T, d)`` part centres, world units.
        noise: ``(..., T, d, d)`` (or broadcasting, e.g. ``(d, d)``) symmetric positive
            definite covariance of each frame's residual, world units squared.
        weights: optional ``(..., T)`` weights in ``[0, 1]`` (robust down-weighting; 0 drops a
            frame). Default 1.
        prior_mean: optional ``(..., 2d)`` prior mean of ``[p0; p1]``; default zeros.
        prior_precision: optional ``(..., 2d, 2d)`` symmetric positive semi-definite prior
            precision; default none (0).

    Returns:
        :class:`JointEstimate`.

    Raises:
        TypeError: non-tensor or non-floating inputs, or mixed dtype/device.
        ValueError: wrong shapes, non-finite values, non-rotations, negative weights, a
            ``noise`` that is not positive definite, or a problem the motion and the prior
            do not determine (no relative rotation and no prior).
    """
    T, d = _check_inputs(R0, c0, R1, c1)
    dtype, device = R0.dtype, R0.device
    check_tensor(noise, "noise")
    check_floating(noise, "noise")
    check_same_device_dtype(R0, {"noise": noise}, "R0")
    check_shape(noise, ("*", d, d), "noise")
    check_finite(noise, "noise")
    N = noise if noise.ndim >= 3 else noise.expand(T, d, d)
    if N.shape[-3] != T:
        raise ValueError(f"noise: expected (..., {T}, {d}, {d}) or ({d}, {d}), got {tuple(noise.shape)}")
    L, info = torch.linalg.cholesky_ex(0.5 * (N + N.transpose(-1, -2)))
    if bool((info != 0).any()):
        raise ValueError("noise: expected symmetric positive definite covariances")
    if weights is None:
        w = torch.ones(T, dtype=dtype, device=device)
    else:
        check_tensor(weights, "weights")
        check_floating(weights, "weights")
        check_same_device_dtype(R0, {"weights": weights}, "R0")
        check_shape(weights, ("*", T), "weights")
        check_finite(weights, "weights")
        check_positive(weights, "weights", allow_zero=True)
        w = weights
    A = torch.cat([R0, -R1], dim=-1)  # (..., T, d, 2d)
    b = (c1 - c0)[..., None]  # (..., T, d, 1)
    # whiten: L^-1 A, L^-1 b
    Aw = torch.linalg.solve_triangular(L, A.expand(*broadcast_shapes(A.shape[:-2], L.shape[:-2]), d, 2 * d),
                                       upper=False)
    bw = torch.linalg.solve_triangular(L, b.expand(*broadcast_shapes(b.shape[:-2], L.shape[:-2]), d, 1),
                                       upper=False)
    wt = w[..., None, None]
    H = (wt * Aw.transpose(-1, -2) @ Aw).sum(-3)  # (..., 2d, 2d)
    g = (wt * Aw.transpose(-1, -2) @ bw).sum(-3)  # (..., 2d, 1)
    if prior_precision is not None:
        check_tensor(prior_precision, "prior_precision")
        check_floating(prior_precision, "prior_precision")
        check_same_device_dtype(R0, {"prior_precision": prior_precision}, "R0")
        check_shape(prior_precision, ("*", 2 * d, 2 * d), "prior_precision")
        check_finite(prior_precision, "prior_precision")
        Lp = 0.5 * (prior_precision + prior_precision.transpose(-1, -2))
        if prior_mean is None:
            q = torch.zeros(2 * d, dtype=dtype, device=device)
        else:
            check_tensor(prior_mean, "prior_mean")
            check_floating(prior_mean, "prior_mean")
            check_same_device_dtype(R0, {"prior_mean": prior_mean}, "R0")
            check_shape(prior_mean, ("*", 2 * d), "prior_mean")
            check_finite(prior_mean, "prior_mean")
            q = prior_mean
        H = H + Lp
        g = g + Lp @ q[..., None]
    elif prior_mean is not None:
        raise ValueError("prior_mean: given without prior_precision")
    Hc, info = torch.linalg.cholesky_ex(0.5 * (H + H.transpose(-1, -2)))
    if bool((info != 0).any()):
        raise ValueError("the parts' relative motion does not determine the joint (no relative "
                         "rotation) and no prior pins it: give prior_precision, or more frames")
    x = torch.cholesky_solve(g, Hc)[..., 0]  # (..., 2d)
    cov = torch.cholesky_inverse(Hc)
    p0, p1 = x[..., :d], x[..., d:]
    x0 = c0 + (R0 @ p0[..., None, :, None])[..., 0]
    x1 = c1 + (R1 @ p1[..., None, :, None])[..., 0]
    rw = (Aw @ x[..., None, :, None] - bw)[..., 0]  # (..., T, d) whitened residuals
    maha = rw.detach().square().sum(-1).sqrt()
    wb = w.expand(*maha.shape)
    gap2 = ((x0 - x1) ** 2).sum(-1)
    msq = (wb * gap2).sum(-1) / wb.sum(-1).clamp_min(torch.finfo(dtype).tiny)
    pos = msq > 0
    residual = torch.where(pos, torch.where(pos, msq, torch.ones_like(msq)).sqrt(), torch.zeros_like(msq))
    return JointEstimate(p0, p1, 0.5 * (x0 + x1), residual, cov, maha)


class RobustJointEstimate(NamedTuple):
    """Result of :func:`solve_joint_robust`.

    Attributes:
        estimate: the :class:`JointEstimate` of the last reweighting round (its ``residual``
            weighted by ``weights``).
        weights: ``(..., T)`` final frame weights in ``[0, 1]`` (0: left out).
        whitened: ``(...,)`` weighted rms of the frames' Mahalanobis residuals: about
            ``sqrt(d)`` when the frames scatter as their ``noise`` says.
    """

    estimate: JointEstimate
    weights: Tensor
    whitened: Tensor


def solve_joint_robust(
    R0: Tensor,
    c0: Tensor,
    R1: Tensor,
    c1: Tensor,
    *,
    noise: Tensor,
    mask: Tensor | None = None,
    prior_mean: Tensor | None = None,
    prior_precision: Tensor | None = None,
    rounds: int = 3,
    cauchy: float = 2.5,
    min_scale: float = 0.25,
) -> RobustJointEstimate:
    """:func:`solve_joint_map` with frames far off the rest down-weighted.

    Iteratively reweighted: each round solves with the current weights, then gives frame
    ``t`` the weight ``m_t / (1 + (r_t / (cauchy s))^2)`` (Cauchy), with ``r_t`` its
    Mahalanobis residual, ``s = max(1.4826 median(r), min_scale)`` over the frames in
    ``mask`` and ``m_t`` the mask. Frames badly fitted (a part settling after a split, half
    hidden) lose weight; frames that scatter as the rest keep about their full weight.

    Args:
        R0, c0, R1, c1, noise, prior_mean, prior_precision: as in :func:`solve_joint_map`.
        mask: optional ``(..., T)`` bool, the frames to use (e.g. not those where a part
            coasted on its prediction). If fewer than 3 frames are left, all are used.
        rounds: reweighting rounds, >= 1 (default 3).
        cauchy: the Cauchy weight's scale in units of ``s`` (default 2.5).
        min_scale: lower bound of ``s`` (Mahalanobis units, default 0.25): a near-perfect set
            of frames does not turn its smallest scatter into outliers.

    Returns:
        :class:`RobustJointEstimate`.

    Raises:
        ValueError: as :func:`solve_joint_map`; a mask of the wrong shape; rounds < 1.
    """
    T, _ = _check_inputs(R0, c0, R1, c1)
    if int(rounds) < 1:
        raise ValueError(f"rounds: expected >= 1, got {rounds}")
    dtype, device = R0.dtype, R0.device
    if mask is None:
        m0 = torch.ones(T, dtype=dtype, device=device)
    else:
        check_tensor(mask, "mask")
        if mask.dtype != torch.bool:
            raise TypeError(f"mask: expected a bool tensor, got {mask.dtype}")
        check_shape(mask, ("*", T), "mask")
        m0 = mask.to(device=device, dtype=dtype)
        few = m0.sum(-1, keepdim=True) < 3
        m0 = torch.where(few, torch.ones_like(m0), m0)
    w = m0
    for _ in range(int(rounds)):
        est = solve_joint_map(R0, c0, R1, c1, noise=noise, weights=w, prior_mean=prior_mean,
                              prior_precision=prior_precision)
        r = est.mahalanobis
        m0b = m0.expand_as(r)
        med = torch.nanmedian(torch.where(m0b > 0, r, torch.full_like(r, float("nan"))), dim=-1).values
        scale = (1.4826 * med).clamp_min(min_scale)
        w = m0b / (1.0 + (r / (cauchy * scale[..., None])).square())
    ws = w.sum(-1).clamp_min(torch.finfo(dtype).tiny)
    gap2 = joint_residuals(R0, c0, R1, c1, est.p0, est.p1).square().sum(-1)
    msq = (w * gap2).sum(-1) / ws
    pos = msq > 0
    residual = torch.where(pos, torch.where(pos, msq, torch.ones_like(msq)).sqrt(), torch.zeros_like(msq))
    whitened = ((w * est.mahalanobis.square()).sum(-1) / ws).sqrt()
    return RobustJointEstimate(est._replace(residual=residual), w, whitened)


class AxesCrossing(NamedTuple):
    """Result of :func:`axes_crossing`.

    Attributes:
        y0, y1: ``(...,)`` the crossing's coordinate along each part's axis (model ``y``)
            from its frame's origin (world units).
        covariance: ``(..., 2, 2)`` covariance of ``(y0, y1)`` for axes uncertain by
            ``lateral`` across themselves.
        sin_angle: ``(...,)`` sine of the angle between the axes, in ``[0, 1]``.
        point: ``(..., d)`` world crossing point (in 3D the midpoint of the closest approach).
    """

    y0: Tensor
    y1: Tensor
    covariance: Tensor
    sin_angle: Tensor
    point: Tensor


def axes_crossing(R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor, *, lateral: Tensor | float,
                  min_sin: float = 1e-3) -> AxesCrossing:
    """Where two parts' axes cross: a joint between elongated parts lies on both axes.

    Each part's axis is the line ``c + y R[:, 1]`` (model ``y``). In 2D two axes that are not
    parallel cross at one point; in 3D this is their closest approach (for a hinge whose
    axis meets both links' axes, a crossing). The crossing does not move when a part's
    fitted frame slides along its own axis, which eq. 8 reads as the joint moving with it.
    Its coordinates along the axes are uncertain by about ``lateral / sin(angle)``: the
    covariance propagates ``lateral`` (isotropic, across each axis) through the
    least-squares crossing, so it grows without bound as the axes become parallel.

    Args:
        R0, R1: ``(..., d, d)`` rotations (model frame -> world), d = 2 or 3.
        c0, c1: ``(..., d)`` the frames' origins (world), on the axes.
        lateral: standard deviation of each axis' position across itself (world units, > 0).
        min_sin: keyword-only; below this sine of the angle the axes count as parallel and
            the covariance is computed at ``min_sin`` (its coordinates are then meaningless:
            test ``sin_angle``).

    Returns:
        :class:`AxesCrossing`.
    """
    for name, R in (("R0", R0), ("R1", R1)):
        check_tensor(R, name)
        check_floating(R, name)
        check_shape(R, ("*", (2, 3), (2, 3)), name)
    d = R0.shape[-1]
    if R0.shape[-2] != d or R1.shape[-2:] != R0.shape[-2:]:
        raise ValueError(f"R0, R1: expected square (..., d, d) rotations of one d, got {tuple(R0.shape)}, "
                         f"{tuple(R1.shape)}")
    check_shape(c0, ("*", d), "c0")
    check_shape(c1, ("*", d), "c1")
    check_same_device_dtype(R0, {"c0": c0, "R1": R1, "c1": c1}, "R0")
    lat = torch.as_tensor(lateral, dtype=R0.dtype, device=R0.device)
    if bool((lat <= 0).any()):
        raise ValueError("lateral: expected a positive standard deviation")
    u0, u1 = R0[..., :, 1], R1[..., :, 1]
    b = dot(u0, u1)
    sin = (1.0 - b.square()).clamp_min(0.0).sqrt()
    den = torch.maximum(sin, torch.full_like(sin, min_sin)).square()
    w = c0 - c1
    e0, e1 = dot(u0, w), dot(u1, w)
    # minimise |c0 + y0 u0 - c1 - y1 u1|^2: [[1, -b], [-b, 1]] (y0, y1) = (-e0, e1)
    y0 = (b * e1 - e0) / den
    y1 = (e1 - b * e0) / den
    point = 0.5 * (c0 + y0.unsqueeze(-1) * u0 + c1 + y1.unsqueeze(-1) * u1)
    # d(y0, y1)/d(c0, c1) = G^-1 A^T [-I, I] with A = [u0, -u1]; the lateral noise of each
    # axis is lat^2 (I - u u^T): cov = lat^2 G^-1 A^T (P0 + P1) A G^-1
    eye = torch.eye(d, dtype=R0.dtype, device=R0.device)
    P = 2.0 * eye - u0.unsqueeze(-1) * u0.unsqueeze(-2) - u1.unsqueeze(-1) * u1.unsqueeze(-2)
    A = torch.stack([u0, -u1], -1)  # (..., d, 2)
    one = torch.ones_like(b)
    Ginv = torch.stack([torch.stack([one, b], -1), torch.stack([b, one], -1)], -2) / den[..., None, None]
    J = Ginv @ A.transpose(-1, -2)
    cov = lat.square()[..., None, None] * (J @ P @ J.transpose(-1, -2))
    return AxesCrossing(y0, y1, 0.5 * (cov + cov.transpose(-1, -2)), sin, point)


def crossing_update(state: GaussianState, R0: Tensor, c0: Tensor, R1: Tensor, c1: Tensor, *,
                    lateral: float, slide: float, min_sin: float = 0.25) -> GaussianState:
    """One Kalman update of a joint ``x = (p0, p1)`` (each in its part's frame, model ``y``
    along the part's axis) with where the two parts' axes cross in this frame.

    The measurement is ``(p0[1], p1[1]) = (y0, y1)`` of :func:`axes_crossing` with its
    covariance; before it, ``p0[1]`` and ``p1[1]`` take a random walk of standard deviation
    ``slide``: a part's fitted frame slides along its axis (the data at its end change as
    its neighbour hides and shows it), which eq. 8 reads as the joint moving with it,
    while the crossing does not move with a slide. The coordinates across the axes are not
    measured. Frames whose axes make an angle of sine below ``min_sin`` leave the state
    unchanged (the crossing is then barely determined).

    Args:
        state: ``GaussianState(x (2 d,), P (2 d, 2 d))``.
        R0, R1: ``(d, d)`` rotations (model frame -> world) of the two parts' frames.
        c0, c1: ``(d,)`` their origins (world), on the parts' axes.
        lateral: keyword-only standard deviation of each axis across itself (world units, > 0).
        slide: keyword-only standard deviation of the random walk along the axes (>= 0).
        min_sin: keyword-only, default 0.25 (about 14 degrees).

    Returns:
        The updated :class:`~torch_artseg.tracking.ekf.GaussianState`.
    """
    if not slide >= 0:
        raise ValueError(f"slide: expected >= 0, got {slide}")
    d = R0.shape[-1]
    check_shape(R0, (d, d), "R0")
    check_shape(state.x, (2 * d,), "state.x")
    cr = axes_crossing(R0, c0, R1, c1, lateral=lateral)
    if float(cr.sin_angle) < min_sin:
        return state
    H = torch.zeros(2, 2 * d, dtype=c0.dtype, device=c0.device)
    H[0, 1] = H[1, d + 1] = 1.0
    P = state.P + torch.diag(H.sum(0)) * slide ** 2
    return ekf_update(GaussianState(state.x, P), torch.stack([cr.y0, cr.y1]), None, cr.covariance, H=H).state
