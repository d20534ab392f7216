"""Class colours of every picture lfplatform makes: dashboard figures, prediction-log and scene-log markers."""

from __future__ import annotations

from typing import Sequence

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
