"""Tracking: extended Kalman filter over part parameters and chi-square gating (seed §3.3)."""

from torch_artseg.tracking.ekf import (
    ExtendedKalmanFilter,
    GaussianState,
    UpdateResult,
    constant_velocity,
    ekf_predict,
    ekf_update,
)
from torch_artseg.tracking.gating import GateResult, chi2_gate, chi2_quantile, gate_points

__all__ = [
    "GaussianState",
    "UpdateResult",
    "ekf_predict",
    "ekf_update",
    "ExtendedKalmanFilter",
    "constant_velocity",
    "GateResult",
    "chi2_quantile",
    "chi2_gate",
    "gate_points",
]
