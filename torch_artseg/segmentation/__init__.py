"""Active part decomposition: split criteria, splitting, joints."""

from .joints import (AxesCrossing, JointEstimate, JointSolution, RobustJointEstimate, axes_crossing, crossing_update,
                     joint_residuals, link_point_noise, solve_joint, solve_joint_map, solve_joint_robust)

__all__ = ["JointSolution", "solve_joint", "joint_residuals", "JointEstimate", "solve_joint_map",
           "RobustJointEstimate", "solve_joint_robust", "link_point_noise", "AxesCrossing", "axes_crossing",
           "crossing_update"]
