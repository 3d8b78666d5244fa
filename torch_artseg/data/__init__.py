"""Data sources: synthetic articulated-chain sequences with ground truth."""

from .synthetic import (
    Background,
    Lighting,
    Occluder,
    Shadow,
    SyntheticSequence,
    box_arm,
    capsule_signed_distance,
    chain_vertices,
    cut_at_base,
    elastic_rod,
    finger_3link,
    random_chain,
    render_chain,
    render_elastic_rod,
    robot_arm_2link,
)

__all__ = [
    "SyntheticSequence",
    "Background",
    "Lighting",
    "Shadow",
    "Occluder",
    "chain_vertices",
    "capsule_signed_distance",
    "render_chain",
    "render_elastic_rod",
    "robot_arm_2link",
    "finger_3link",
    "elastic_rod",
    "random_chain",
    "box_arm",
    "cut_at_base",
]
