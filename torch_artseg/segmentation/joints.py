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

__all__ = ["JointSolution", "solve_joint", "joint_residuals"]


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
