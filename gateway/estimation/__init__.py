"""Estimation: the gateway's own APU model (f, h, Jacobians), its calibration, and the EKF."""

from gateway.estimation.ekf import Ekf
from gateway.estimation.model import HEALTH_NAMES, STATE_NAMES, ApuModel, ModelParams

__all__ = ["Ekf", "ApuModel", "ModelParams", "STATE_NAMES", "HEALTH_NAMES"]
