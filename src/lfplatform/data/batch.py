"""The batch the network consumes: multi-sweep range images plus per-pixel and per-object targets."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import torch


@dataclass
class Batch:
    """A collated batch of B samples with S+1 sweeps each (sweep 0 is the current one, sweep s the one
    s revolutions earlier), range images of H x W pixels, K objects (padded) and T+1 time steps.

    Attributes:
        images: (B, S+1, C, H, W) float32 input channels of each sweep in its own image frame; channel
            order range, intensity, valid [, height above ground, on-road] (``channel_names``).
        xyz: (B, S+1, H, W, 3) float32 point of each pixel in its own sweep's sensor frame (0 if empty).
        valid: (B, S+1, H, W) bool pixel holds a point.
        sweep_to_current: (B, S+1, 4, 4) float32 the paper's P_0 P_s^-1 (sweep s frame -> current frame).
        cls: (B, H, W) int64 global class id of each current-sweep pixel (0 background or empty).
        obj_index: (B, H, W) int64 index of the pixel's object along K, -1 for none.
        boxes: (B, K, T+1, 5) float32 object boxes x, y, l, w, yaw at t = 0..T in the current frame.
        box_valid: (B, K, T+1) bool the object exists (is labelled) at step t.
        box_class: (B, K) int64 global class id, 0 for padding.
        frame_id: B strings naming scene and sweep.
        channel_names: names of the C input channels.
        box_points: (B, K) int64 LiDAR points on each object in the current sweep (the difficulty levels of
            evaluation: LEVEL_1 > 5, LEVEL_2 >= 1), 0 for padding; None when the batch's maker does not know them.
    """

    images: torch.Tensor
    xyz: torch.Tensor
    valid: torch.Tensor
    sweep_to_current: torch.Tensor
    cls: torch.Tensor
    obj_index: torch.Tensor
    boxes: torch.Tensor
    box_valid: torch.Tensor
    box_class: torch.Tensor
    frame_id: list[str] = field(default_factory=list)
    channel_names: tuple[str, ...] = ("range", "intensity", "valid")
    box_points: torch.Tensor | None = None

    @classmethod
    def from_samples(
        cls, samples: Sequence[Mapping[str, Any]], channel_names: Sequence[str], time_steps: int
    ) -> "Batch":
        """Stack B samples into a Batch, padding objects to the largest K (padding: box_class 0, invalid).

        Args:
            samples: dicts of one sample each (:meth:`lfplatform.data.samples.SampleBuilder.build`): images
                (S+1, C, H, W), xyz (S+1, H, W, 3), valid (S+1, H, W), sweep_to_current (S+1, 4, 4), cls and
                obj_index (H, W), boxes (K, T+1, 5), box_valid (K, T+1), box_class (K,), box_points (K,), frame_id.
            channel_names: names of the C input channels.
            time_steps: T+1 (the padded boxes' second dimension).
        """
        max_objects = max(int(sample["box_class"].shape[0]) for sample in samples)
        batch_size = len(samples)
        boxes = torch.zeros(batch_size, max_objects, time_steps, 5, dtype=torch.float32)
        box_valid = torch.zeros(batch_size, max_objects, time_steps, dtype=torch.bool)
        box_class = torch.zeros(batch_size, max_objects, dtype=torch.int64)
        box_points = torch.zeros(batch_size, max_objects, dtype=torch.int64)
        for b, sample in enumerate(samples):
            k = int(sample["box_class"].shape[0])
            boxes[b, :k] = sample["boxes"]
            box_valid[b, :k] = sample["box_valid"]
            box_class[b, :k] = sample["box_class"]
            box_points[b, :k] = sample["box_points"]
        return cls(
            images=torch.stack([s["images"] for s in samples]),
            xyz=torch.stack([s["xyz"] for s in samples]),
            valid=torch.stack([s["valid"] for s in samples]),
            sweep_to_current=torch.stack([s["sweep_to_current"] for s in samples]),
            cls=torch.stack([s["cls"] for s in samples]),
            obj_index=torch.stack([s["obj_index"] for s in samples]),
            boxes=boxes,
            box_valid=box_valid,
            box_class=box_class,
            frame_id=[s["frame_id"] for s in samples],
            channel_names=tuple(channel_names),
            box_points=box_points,
        )

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def num_sweeps(self) -> int:
        return int(self.images.shape[1])

    def previous_geometry(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The previous sweeps' geometry flattened over samples, sample by sample (sweep 1 first in each).

        Returns:
            xyz (B S, H, W, 3), valid (B S, H, W), sweep_to_current (B S, 4, 4).
        """
        b, s1, h, w, _ = self.xyz.shape
        n = b * (s1 - 1)
        return (
            self.xyz[:, 1:].reshape(n, h, w, 3),
            self.valid[:, 1:].reshape(n, h, w),
            self.sweep_to_current[:, 1:].reshape(n, 4, 4),
        )

    def _map_tensors(self, fn) -> "Batch":
        return Batch(**{
            f.name: fn(getattr(self, f.name)) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name)
            for f in fields(self)
        })

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        return self._map_tensors(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "Batch":
        return self._map_tensors(lambda t: t.pin_memory())
