"""The LiDAR sensor model: beam table, resolution, spin rate, range limits and mount pose."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch


def _linspace(top: float, bottom: float, count: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.linspace(top, bottom, count))


# HDL-64E: upper block +2.0 .. -8.33 deg in 1/3 deg steps (32 beams), lower block -8.83 .. -24.33 deg in
# 1/2 deg steps (32 beams). HDL-32E: +10.67 .. -30.67 deg in 4/3 deg steps.
_HDL64E = _linspace(2.0, -8.333, 32) + _linspace(-8.833, -24.333, 32)
_HDL32E = _linspace(10.667, -30.667, 32)


@dataclass(frozen=True)
class SensorSpec:
    """A spinning LiDAR.

    Attributes:
        name: preset or user name.
        elevations_deg: H beam elevations in degrees in *row order*: row 0 is the highest beam, strictly
            decreasing. (A ring index r, counted from the lowest beam, lives in row H - 1 - r.)
        width: W columns per revolution.
        rotation_hz: revolutions per second (a sweep lasts 1 / rotation_hz seconds).
        max_range: farthest return, metres.
        min_range: nearest return, metres (closer points are dropped as self-hits).
        mount: 16 floats, row-major 4x4 SE(3) sensor -> vehicle pose.
    """

    name: str
    elevations_deg: tuple[float, ...]
    width: int
    rotation_hz: float = 10.0
    max_range: float = 120.0
    min_range: float = 1.0
    mount: tuple[float, ...] = field(
        default=(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.8, 0.0, 0.0, 0.0, 1.0)
    )

    def __post_init__(self) -> None:
        elev = np.asarray(self.elevations_deg, dtype=np.float64)
        if elev.ndim != 1 or elev.size < 1:
            raise ValueError(f"sensor '{self.name}': elevations_deg must be a non-empty list of degrees")
        if elev.size > 1 and not np.all(np.diff(elev) < 0):
            raise ValueError(
                f"sensor '{self.name}': elevations_deg must be strictly decreasing (row 0 = highest beam)"
            )
        if self.width < 1 or self.rotation_hz <= 0 or not 0 <= self.min_range < self.max_range:
            raise ValueError(
                f"sensor '{self.name}': need width >= 1, rotation_hz > 0 and 0 <= min_range < max_range"
            )
        if len(self.mount) != 16:
            raise ValueError(f"sensor '{self.name}': mount must be 16 numbers (a row-major 4x4 matrix)")
        object.__setattr__(self, "elevations_deg", tuple(float(e) for e in elev))
        object.__setattr__(self, "mount", tuple(float(m) for m in self.mount))

    @property
    def height(self) -> int:
        """H, the number of beams (image rows)."""
        return len(self.elevations_deg)

    @property
    def sweep_duration(self) -> float:
        return 1.0 / self.rotation_hz

    @property
    def mount_matrix(self) -> np.ndarray:
        return np.asarray(self.mount, dtype=np.float64).reshape(4, 4)

    def elevations(self) -> torch.Tensor:
        """(H,) float32 beam elevations in radians, row order."""
        return torch.deg2rad(torch.tensor(self.elevations_deg, dtype=torch.float32))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["elevations_deg"] = list(self.elevations_deg)
        d["mount"] = list(self.mount)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SensorSpec":
        known = {"name", "elevations_deg", "width", "rotation_hz", "max_range", "min_range", "mount"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown sensor fields {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**{k: tuple(v) if k in ("elevations_deg", "mount") else v for k, v in d.items()})

    @classmethod
    def preset(cls, name: str) -> "SensorSpec":
        """One of :data:`SENSOR_PRESETS`: ``hdl64e`` (64 x 2048, ATG4D-like), ``hdl32e`` (32 x 1024,
        nuScenes-like, 20 Hz) ``small`` (the HDL-32E beams at 512 columns, for CPU training) or ``small256`` (the same at 256 columns:
        the first CPU reproduction study, ``data=simbench-v1``) or ``hdl64e384`` (the HDL-64E beams at 384 columns,
        10 Hz, 70 m: the CPU benchmark ``data=simbench``, where the median LEVEL_1 vehicle has about 35 points)."""
        if name not in SENSOR_PRESETS:
            raise ValueError(f"unknown sensor preset '{name}'; available: {', '.join(sorted(SENSOR_PRESETS))}")
        return SENSOR_PRESETS[name]


SENSOR_PRESETS: dict[str, SensorSpec] = {
    "hdl64e": SensorSpec("hdl64e", _HDL64E, 2048, rotation_hz=10.0, max_range=120.0),
    "hdl32e": SensorSpec("hdl32e", _HDL32E, 1024, rotation_hz=20.0, max_range=100.0),
    "small": SensorSpec("small", _HDL32E, 512, rotation_hz=10.0, max_range=70.0),
    "small256": SensorSpec("small256", _HDL32E, 256, rotation_hz=10.0, max_range=70.0),
    "hdl64e384": SensorSpec("hdl64e384", _HDL64E, 384, rotation_hz=10.0, max_range=70.0),
}
