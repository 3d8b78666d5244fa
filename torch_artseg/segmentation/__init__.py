"""Active part decomposition: split criteria, splitting, joints."""

from .joints import (JointEstimate, JointSolution, RobustJointEstimate, joint_residuals, link_point_noise,
                     solve_joint, solve_joint_map, solve_joint_robust)

__all__ = ["JointSolution", "solve_joint", "joint_residuals", "JointEstimate", "solve_joint_map",
           "RobustJointEstimate", "solve_joint_robust", "link_point_noise"]
