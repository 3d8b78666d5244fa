"""Active part decomposition: split criteria, splitting, joints."""

from .joints import JointSolution, joint_residuals, solve_joint

__all__ = ["JointSolution", "solve_joint", "joint_residuals"]
