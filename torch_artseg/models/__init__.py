"""Part models: the deformable part model and its finite elements."""

from .fem import ContourFEM, GridFEM, element_stiffness_1d, hermite_basis
from .part import (GlobalDeformation, PartModel, PartParams, Pose, SampledModel, Shape, cat_params, contour_u,
                   part_points, part_primitive, validate_params)

__all__ = [
    "hermite_basis", "element_stiffness_1d", "ContourFEM", "GridFEM",
    "Pose", "Shape", "GlobalDeformation", "PartParams", "SampledModel", "PartModel",
    "part_points", "part_primitive", "validate_params", "contour_u", "cat_params",
]
