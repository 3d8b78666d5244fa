"""Rotations: 2D angles and 3D unit quaternions (wxyz, Hamilton, via kornia)."""

from __future__ import annotations

import torch
from kornia.geometry.conversions import (
    quaternion_to_rotation_matrix as _k_quat_to_R,
    rotation_matrix_to_quaternion as _k_R_to_quat,
)
from torch import Tensor

from .._checks import check_floating, check_shape

__all__ = ["angle_to_matrix", "matrix_to_angle", "quaternion_to_matrix", "matrix_to_quaternion",
           "normalize_quaternion", "wrap_angle"]


def angle_to_matrix(angle: Tensor) -> Tensor:
    """2D rotation matrices ``[[cos, -sin], [sin, cos]]`` from angles ``(...)`` in radians -> ``(..., 2, 2)``."""
    check_floating(angle, "angle")
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def matrix_to_angle(R: Tensor) -> Tensor:
    """Angle ``(...)`` in ``(-pi, pi]`` of 2D rotation matrices ``(..., 2, 2)``."""
    check_shape(R, ("*", 2, 2), "R")
    check_floating(R, "R")
    return torch.atan2(R[..., 1, 0], R[..., 0, 0])


def wrap_angle(angle: Tensor) -> Tensor:
    """Wrap angles (radians) to ``[-pi, pi)``."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def normalize_quaternion(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` wxyz with non-negative w."""
    check_shape(q, ("*", 4), "q")
    check_floating(q, "q")
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(q.dtype).tiny)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` wxyz (normalised first)."""
    check_shape(q, ("*", 4), "q")
    check_floating(q, "q")
    return _k_quat_to_R(q)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` wxyz from rotation matrices ``(..., 3, 3)``."""
    check_shape(R, ("*", 3, 3), "R")
    check_floating(R, "R")
    return normalize_quaternion(_k_R_to_quat(R))
