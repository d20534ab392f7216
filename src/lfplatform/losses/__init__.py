"""Training objectives of LaserFlow (paper Section III-C)."""

from lfplatform.losses.focal import focal_loss
from lfplatform.losses.heading import heading_vector_loss
from lfplatform.losses.laplace import LossInputError, laplace_kl, laplace_kl_from_log_scales
from lfplatform.losses.laserflow import LaserFlowLoss
from lfplatform.losses.motion_state import motion_state_loss, moving_targets
from lfplatform.losses.trajectory import trajectory_loss

__all__ = [
    "LaserFlowLoss",
    "LossInputError",
    "focal_loss",
    "heading_vector_loss",
    "laplace_kl",
    "laplace_kl_from_log_scales",
    "motion_state_loss",
    "moving_targets",
    "trajectory_loss",
]
