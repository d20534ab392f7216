"""Data: scenes and sweeps, the sensor model, range images, multi-sweep samples and the Lightning DataModule.

``LaserFlowDataModule`` is imported on first access, so that ``import lfplatform.data`` stays light (no
Lightning) and the submodules that the sources import do not form an import cycle.
"""

from typing import Any

from lfplatform.data.batch import Batch
from lfplatform.data.range_image import RangeImage, build_range_image
from lfplatform.data.sensor import SENSOR_PRESETS, SensorSpec
from lfplatform.data.structures import BoxLabels, Scene, Sweep

__all__ = [
    "Batch",
    "BoxLabels",
    "LaserFlowDataModule",
    "RangeImage",
    "SENSOR_PRESETS",
    "Scene",
    "SensorSpec",
    "Sweep",
    "build_range_image",
]


def __getattr__(name: str) -> Any:
    if name == "LaserFlowDataModule":
        from lfplatform.data.datamodule import LaserFlowDataModule

        return LaserFlowDataModule
    raise AttributeError(f"module 'lfplatform.data' has no attribute '{name}'")
