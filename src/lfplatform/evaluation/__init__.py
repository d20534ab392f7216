"""Evaluation outputs: dashboard figures, predictions as MCAP for Foxglove, the paper-style results tables.

- :mod:`lfplatform.evaluation.figures`: range-image, BEV and calibration figures as (H, W, 3) uint8 RGB arrays,
  and the logger plumbing (:func:`log_validation_figures`, :func:`log_calibration_figure`).
- :mod:`lfplatform.evaluation.prediction_log`: :func:`write_prediction_log` / :func:`read_prediction_log`.
- :mod:`lfplatform.evaluation.tables`: :func:`write_results`, :func:`log_results_table`.

The public names of the submodules are importable from here; a submodule (and matplotlib, for the figures) is
imported on first use of one of its names. This module itself holds the class colours shared by the figures
and the Foxglove markers.
"""

from __future__ import annotations

import importlib
from typing import Any, Sequence

import numpy as np

# RGB in [0, 1] per class name; classes not listed take the fallback colours in order of appearance.
CLASS_RGB: dict[str, tuple[float, float, float]] = {
    "background": (0.22, 0.22, 0.22),
    "vehicle": (0.20, 0.60, 1.00),
    "pedestrian": (1.00, 0.30, 0.30),
    "bicycle": (0.30, 0.90, 0.30),
}
FALLBACK_RGB: tuple[tuple[float, float, float], ...] = (
    (1.00, 0.50, 0.05),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
)


def class_colors(class_names: Sequence[str]) -> np.ndarray:
    """(K, 3) float64 RGB in [0, 1] for K class names: known names in ``CLASS_RGB``, others cycling
    through ``FALLBACK_RGB``."""
    unknown = [name for name in class_names if name not in CLASS_RGB]
    fallback = {name: FALLBACK_RGB[i % len(FALLBACK_RGB)] for i, name in enumerate(dict.fromkeys(unknown))}
    return np.array([CLASS_RGB.get(name, fallback.get(name)) for name in class_names], dtype=np.float64).reshape(-1, 3)


_EXPORTS = {
    "lfplatform.evaluation.figures": (
        "FigureInputError", "bev_figure", "calibration_figure", "log_calibration_figure", "log_validation_figures",
        "range_image_figure", "send_image",
    ),
    "lfplatform.evaluation.prediction_log": (
        "PredictionLogError", "PredictionTopics", "read_prediction_log", "write_prediction_log",
    ),
    "lfplatform.evaluation.tables": (
        "ResultsInputError", "log_results_table", "read_results", "results_markdown", "write_results",
    ),
}
_OWNER = {name: module for module, names in _EXPORTS.items() for name in names}


def __getattr__(name: str) -> Any:
    if name not in _OWNER:
        raise AttributeError(f"module 'lfplatform.evaluation' has no attribute '{name}'")
    return getattr(importlib.import_module(_OWNER[name]), name)


__all__ = ["CLASS_RGB", "FALLBACK_RGB", "class_colors", *sorted(_OWNER)]
