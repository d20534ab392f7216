"""Training objectives of LaserFlow (paper Section III-C)."""

from lfplatform.losses.focal import focal_loss
from lfplatform.losses.heading import heading_vector_loss
from lfplatform.losses.laplace import LossInputError, laplace_kl, laplace_kl_from_log_scales
from lfplatform.losses.laserflow import LaserFlowLoss
from lfplatform.losses.trajectory import trajectory_loss

__all__ = [
    "LaserFlowLoss",
    "LossInputError",
    "focal_loss",
    "heading_vector_loss",
    "laplace_kl",
    "laplace_kl_from_log_scales",
    "trajectory_loss",
]
