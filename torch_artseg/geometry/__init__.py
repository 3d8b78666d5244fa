"""Geometry: primitives, global deformations, rotations and cameras."""

from .deformations import (BENDING, FIXED, RELOCATION, barr_bend, bending_zone, piecewise_bend, safe_sinc,
                           safe_versinc, taper)
from .primitives import signed_power, superellipse, superellipse_tangent, superquadric
from .projection import (Camera, Extrinsics, OccludingContour, OrthographicCamera, PerspectiveCamera,
                         load_intrinsics, look_at, occluding_contour, occluding_contour_mask)
from .rotations import (angle_to_matrix, matrix_to_angle, matrix_to_quaternion, normalize_quaternion,
                        quaternion_to_matrix, wrap_angle)

__all__ = [
    "signed_power", "superellipse", "superellipse_tangent", "superquadric",
    "taper", "barr_bend", "piecewise_bend", "bending_zone", "safe_sinc", "safe_versinc",
    "FIXED", "BENDING", "RELOCATION",
    "angle_to_matrix", "matrix_to_angle", "quaternion_to_matrix", "matrix_to_quaternion",
    "normalize_quaternion", "wrap_angle",
    "Camera", "Extrinsics", "OrthographicCamera", "PerspectiveCamera", "OccludingContour",
    "look_at", "occluding_contour", "occluding_contour_mask", "load_intrinsics",
]
