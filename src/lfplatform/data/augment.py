"""Training-time augmentation: random translation, rotation about z and dilation (the paper's nuScenes runs).

How one random transform is applied consistently to a multi-sweep sample
-------------------------------------------------------------------------
A sample holds sweeps s in their own sensor frames, labels in those frames, and relative poses
M_s = P_0 P_s^-1 (sweep s frame -> current frame). Let A be a similarity x -> c R x + t (scale c, rotation
R about z, translation t). The augmented sample is:

- every sweep's points and labels transformed by the same A *in their own frame*: x_s' = A x_s, and
- every relative pose conjugated: M_s' = A M_s A^-1.

Then M_s' x_s' = A M_s x_s: warping an augmented previous sweep into the augmented current frame gives
exactly the augmented current-frame geometry, so ego-motion, feature warping and future labels stay
consistent. M_s' is rigid (a similarity conjugating a rigid motion is rigid, its rotation R Q R^T and its
translation c R d + t - R Q R^T t for M_s = [Q d]), and the ego-motion scales with the dilation as it should.
Equivalently the whole world is mapped by a similarity and every sensor pose moves with it.

Rotation about z and dilation keep each point's elevation, so ring-based rows stay exact; a translation moves
points relative to the sensor, as augmenting a point cloud does in the paper, and range images are rebuilt
from the augmented points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np

from lfplatform.data.structures import BoxLabels, Sweep
from lfplatform.errors import UserError
from lfplatform.geometry.se3 import rotation_z


class AugmentConfigError(UserError, ValueError):
    """An augmentation setting is out of range or unknown."""


@dataclass(frozen=True)
class Similarity:
    """x -> scale * R_z(yaw) x + translation, acting on points of one sensor frame."""

    scale: float = 1.0
    yaw: float = 0.0
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix of the similarity."""
        out = np.eye(4)
        out[:3, :3] = self.scale * rotation_z(self.yaw)
        out[:3, 3] = self.translation
        return out

    def inverse_matrix(self) -> np.ndarray:
        """(4, 4) float64 exact inverse: x -> R^T (x - t) / scale."""
        out = np.eye(4)
        rotation_t = rotation_z(-self.yaw) / self.scale
        out[:3, :3] = rotation_t
        out[:3, 3] = -rotation_t @ np.asarray(self.translation)
        return out

    def conjugate(self, relative_pose: np.ndarray) -> np.ndarray:
        """(4, 4) A M A^-1 for a rigid relative pose M (sweep frame -> current frame); the result is rigid."""
        return self.matrix() @ relative_pose @ self.inverse_matrix()

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """(N, >=3) -> a copy with x, y, z transformed (further columns such as intensity unchanged)."""
        out = np.array(points, copy=True)
        matrix = self.matrix()
        out[:, :3] = points[:, :3].astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
        return out

    def apply_boxes(self, boxes: np.ndarray) -> np.ndarray:
        """(M, 7) boxes x, y, z, l, w, h, yaw -> transformed copy (centre moved, sizes scaled, yaw rotated)."""
        out = self.apply_points(boxes)
        out[:, 3:6] = boxes[:, 3:6] * self.scale
        out[:, 6] = np.remainder(boxes[:, 6] + self.yaw + math.pi, 2.0 * math.pi) - math.pi
        return out

    def apply_velocity(self, velocity: np.ndarray) -> np.ndarray:
        """(M, 2) velocities -> scale * R velocities."""
        rotation = self.scale * rotation_z(self.yaw)[:2, :2]
        return (velocity.astype(np.float64) @ rotation.T).astype(velocity.dtype)

    def apply_sweep(self, sweep: Sweep) -> Sweep:
        """The sweep with its points (and the metric map field ``height_above_ground``) transformed.

        ``sensor_to_world`` is left as is; relative poses are conjugated by the caller (:meth:`conjugate`).
        """
        fields = dict(sweep.fields)
        if "height_above_ground" in fields:
            fields["height_above_ground"] = (fields["height_above_ground"] * self.scale).astype(np.float32)
        return replace(sweep, points=self.apply_points(sweep.points), fields=fields)

    def apply_labels(self, labels: BoxLabels) -> BoxLabels:
        return replace(labels, boxes=self.apply_boxes(labels.boxes), velocity=self.apply_velocity(labels.velocity))


@dataclass(frozen=True)
class AugmentConfig:
    """Random similarity per training sample.

    Attributes:
        enabled: draw a transform at all (off: the identity).
        translation_std: (3,) standard deviations of the normal x, y, z translation, metres.
        rotation_deg: yaw drawn uniformly from [-rotation_deg, rotation_deg].
        scale_range: (low, high) dilation drawn uniformly.
    """

    enabled: bool = False
    translation_std: tuple[float, float, float] = (1.0, 1.0, 0.2)
    rotation_deg: float = 180.0
    scale_range: tuple[float, float] = (0.95, 1.05)

    def __post_init__(self) -> None:
        if len(self.translation_std) != 3 or any(s < 0 for s in self.translation_std):
            raise AugmentConfigError("augment.translation_std must be three non-negative numbers (x, y, z metres)")
        if not 0 <= self.rotation_deg <= 180:
            raise AugmentConfigError("augment.rotation_deg must lie in [0, 180] (half-width of the yaw range)")
        if len(self.scale_range) != 2 or not 0 < self.scale_range[0] <= self.scale_range[1]:
            raise AugmentConfigError("augment.scale_range must be [low, high] with 0 < low <= high")
        object.__setattr__(self, "translation_std", tuple(float(s) for s in self.translation_std))
        object.__setattr__(self, "scale_range", tuple(float(s) for s in self.scale_range))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> "AugmentConfig":
        d = dict(d or {})
        known = {"enabled", "translation_std", "rotation_deg", "scale_range"}
        unknown = set(d) - known
        if unknown:
            raise AugmentConfigError(f"unknown augment settings {sorted(unknown)}; expected a subset of {sorted(known)}")
        for key in ("translation_std", "scale_range"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)

    def sample(self, rng: np.random.Generator) -> Similarity:
        """One random transform (the identity when disabled)."""
        if not self.enabled:
            return Similarity()
        translation = rng.normal(0.0, 1.0, size=3) * np.asarray(self.translation_std)
        yaw = math.radians(float(rng.uniform(-self.rotation_deg, self.rotation_deg)))
        scale = float(rng.uniform(*self.scale_range))
        return Similarity(scale=scale, yaw=yaw, translation=tuple(float(v) for v in translation))
