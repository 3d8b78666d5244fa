"""torch_artseg: physics-based active part-decomposition of articulated objects."""
__version__ = "0.1.0"
