"""torch_artseg: physics-based active part-decomposition, shape and motion estimation
of articulated objects (Kakadiaris, Metaxas & Bajcsy 1994) in PyTorch.

Conventions (written once, used everywhere):

- Points carry any leading batch dimensions: ``points (..., N, 2)`` or ``(..., N, 3)``.
- Angles are radians. 3D rotations are unit quaternions in wxyz order (Hamilton).
- Image coordinates are (x = column, y = row), origin at the centre of the
  top-left pixel (OpenCV's); y points down.
- A part model's major (bending) axis is the second coordinate ``y`` of its
  model frame; the model frame maps to the world by ``x = c + R p``.
"""

from .fitting import DataForceLoss, FitResult, PhysicsOptimizer, fit_part, fuzzy_weights
from .geometry import piecewise_bend
from .models import PartModel, PartParams
from .segmentation import JointSolution, solve_joint

__version__ = "0.1.0"

__all__ = [
    "piecewise_bend", "PartModel", "PartParams", "fuzzy_weights", "DataForceLoss",
    "PhysicsOptimizer", "fit_part", "FitResult", "solve_joint", "JointSolution",
    "run_sequence_camera", "CameraOptions",
]


def __getattr__(name: str):
    # the perspective-camera runner pulls in the image I/O (OpenCV): imported on first use
    if name in ("run_sequence_camera", "CameraOptions"):
        from . import pipeline_camera

        return getattr(pipeline_camera, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
