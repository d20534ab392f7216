"""Evaluation regions of interest (paper Section IV): which objects count, by BEV centre in the sensor frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch

from lfplatform.errors import UserError


class RegionOfInterestError(UserError, ValueError):
    """A region of interest was configured wrongly."""


@dataclass(frozen=True)
class RegionOfInterest:
    """An ego-centred BEV region: a rectangle (length along x, width along y) or a circle.

    Use the constructors :meth:`rectangle`, :meth:`circle` or :meth:`from_config`. Presets:
    ``"atg4d"`` 144 x 80 m rectangle, ``"nuscenes"`` 100 x 100 m rectangle, ``"full"`` circle of 240 m
    diameter (the sensor's full range). Points on the boundary are inside.

    Attributes:
        kind: ``"rectangle"`` or ``"circle"``.
        length: extent along x in metres (the circle's diameter for a circle).
        width: extent along y in metres (the circle's diameter for a circle).
    """

    kind: str
    length: float
    width: float

    PRESETS = {
        "atg4d": ("rectangle", 144.0, 80.0),
        "nuscenes": ("rectangle", 100.0, 100.0),
        "full": ("circle", 240.0, 240.0),
    }

    def __post_init__(self) -> None:
        if self.kind not in ("rectangle", "circle"):
            raise RegionOfInterestError(f"RoI kind must be 'rectangle' or 'circle', got {self.kind!r}")
        if not (self.length > 0 and self.width > 0):
            raise RegionOfInterestError(
                f"RoI extents must be positive metres, got length={self.length}, width={self.width}"
            )
        if self.kind == "circle" and self.length != self.width:
            raise RegionOfInterestError("a circular RoI has one diameter; build it with RegionOfInterest.circle(d)")

    @classmethod
    def rectangle(cls, length: float, width: float) -> "RegionOfInterest":
        """|x| <= length / 2 and |y| <= width / 2 around the sensor."""
        return cls("rectangle", float(length), float(width))

    @classmethod
    def circle(cls, diameter: float) -> "RegionOfInterest":
        """x^2 + y^2 <= (diameter / 2)^2 around the sensor."""
        return cls("circle", float(diameter), float(diameter))

    @classmethod
    def from_config(cls, config: "str | Mapping[str, Any] | RegionOfInterest") -> "RegionOfInterest":
        """Build from a preset name or a mapping.

        Accepted: ``"atg4d"``, ``"nuscenes"``, ``"full"``; ``{"preset": "atg4d"}``;
        ``{"kind": "rectangle", "length": 144, "width": 80}``; ``{"kind": "circle", "diameter": 240}``.
        """
        if isinstance(config, RegionOfInterest):
            return config
        if isinstance(config, str):
            key = config.lower()
            if key not in cls.PRESETS:
                raise RegionOfInterestError(
                    f"unknown RoI preset {config!r}; use one of {sorted(cls.PRESETS)} or a dict with 'kind'"
                )
            kind, length, width = cls.PRESETS[key]
            return cls(kind, length, width)
        if isinstance(config, Mapping):
            if "preset" in config:
                return cls.from_config(str(config["preset"]))
            kind = config.get("kind")
            if kind == "rectangle":
                missing = [k for k in ("length", "width") if k not in config]
                if missing:
                    raise RegionOfInterestError(f"rectangular RoI config lacks {missing}; give length and width in m")
                return cls.rectangle(config["length"], config["width"])
            if kind == "circle":
                if "diameter" not in config:
                    raise RegionOfInterestError("circular RoI config lacks 'diameter' (metres)")
                return cls.circle(config["diameter"])
            raise RegionOfInterestError(
                f"RoI config needs 'preset' or 'kind' in ('rectangle', 'circle'), got keys {sorted(config)}"
            )
        raise RegionOfInterestError(f"RoI config must be a preset name or a mapping, got {type(config).__name__}")

    def contains(self, xy: torch.Tensor) -> torch.Tensor:
        """Which BEV positions lie inside: (N, 2) -> (N,) bool."""
        if xy.ndim != 2 or xy.shape[-1] != 2:
            raise RegionOfInterestError(f"RoI.contains expects (N, 2) BEV positions, got shape {tuple(xy.shape)}")
        if self.kind == "circle":
            radius = 0.5 * self.length
            return (xy * xy).sum(-1) <= radius * radius
        return (xy[:, 0].abs() <= 0.5 * self.length) & (xy[:, 1].abs() <= 0.5 * self.width)
