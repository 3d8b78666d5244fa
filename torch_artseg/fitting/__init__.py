"""Fitting: correspondences, fuzzy weights, data forces, physics optimizer, fit_part."""

from .correspondence import Correspondence, closest_points
from .fit import FitHistory, FitOptions, FitResult, fit_model, fit_part, init_from_moments
from .forces import DataForceLoss, data_energy, robust_rho, weighted_data_energy
from .fuzzy import FuzzyWeights, fuzzy_weights
from .optimizer import PhysicsOptimizer, max_stable_dt
from .projected import (MotionPlane, ProjectedContour, ProjectedFitOptions, ProjectedFitResult, backproject,
                        fit_part_projected, init_projected, projected_contour, surface_grid)

__all__ = [
    "Correspondence", "closest_points", "fuzzy_weights", "FuzzyWeights",
    "DataForceLoss", "data_energy", "weighted_data_energy", "robust_rho", "PhysicsOptimizer", "max_stable_dt",
    "FitHistory", "FitOptions", "FitResult", "fit_part", "fit_model", "init_from_moments",
    "MotionPlane", "ProjectedContour", "ProjectedFitOptions", "ProjectedFitResult", "surface_grid",
    "backproject", "projected_contour", "init_projected", "fit_part_projected",
]
