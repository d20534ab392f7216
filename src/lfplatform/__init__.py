"""lfplatform: range-view LiDAR detection and motion forecasting (LaserFlow)."""

__version__ = "0.1.0"
