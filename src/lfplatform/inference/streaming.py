"""Streaming inference over a sweep sequence, reusing each sweep's feature-CNN output across frames.

What is legitimately reusable from one frame to the next (``proposed`` and ``late`` fusion; any
:class:`~lfplatform.model.fusion.base.SweepFusion` has the same three steps):

- **Feature CNN output of every sweep: reusable.** The shared feature CNN sees only that sweep's own range
  image, in that sweep's own image frame; nothing about the current pose enters it. In eval mode its
  BatchNorm layers use the running statistics, so the output of a sweep does not depend on which other sweeps
  share its batch either. (In train mode BatchNorm normalises with the statistics of the batch, so a cached
  map would differ from a recomputed one: :meth:`StreamingPredictor.step` refuses a network in train mode.)
- **Transformer CNN: recomputed for every previous sweep, every frame.** Its input is the feature map
  concatenated with the ego-motion features delta = R_theta^T [Delta^x_s, Delta^y_s], and Delta_s is the
  translation of P_0 P_s^-1, which depends on the *current* pose P_0. A sweep that was one frame old last
  frame is two frames old now, with a different Delta, so its transformer output changes.
- **Warp: recomputed for every previous sweep, every frame.** Where a previous sweep's points land in the
  current image frame depends on P_0 P_s^-1 as well.
- Backbone and heads run on the fused map of the current frame: recomputed.

Per frame the streaming path therefore runs the feature CNN once (on the new sweep) instead of S+1 times;
the transformer (S maps), the warp (S maps), the backbone and the heads cost the same as a full recompute.

``early`` fusion renders the previous sweeps' *raw* points into the current image frame and feeds one CNN
with them: there is no per-sweep feature to keep, so :class:`StreamingPredictor` keeps the raw sweeps and
recomputes the whole network every frame (``mode == "recompute"``); so does any fusion whose
``supports_streaming`` is False. A streaming fusion's steps (``encode``, ``transform_previous``,
``warp_and_concatenate``) are the ones its ``forward`` composes, so the two paths compute the same thing.

Until S+1 sweeps have been seen, the missing oldest sweeps are filled in by repeating the oldest sweep seen
so far, with its own pose (so the warp of the repeated sweep is still geometrically exact);
:attr:`StreamingPredictor.ready` says whether the history is full. :func:`batch_from_sweeps` applies the same
padding, so the full path over the same sweeps gives the same outputs on every frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lfplatform.data.batch import Batch
from lfplatform.data.range_image import BASE_CHANNELS, MAP_CHANNELS
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import Scene
from lfplatform.decode.postprocess import detect_objects
from lfplatform.geometry.se3 import relative_pose
from lfplatform.model.fold import fold_batchnorm as fold_batchnorm_into_convolutions
from lfplatform.model.fusion.base import SweepFusion
from lfplatform.model.network import LaserFlowNet
from lfplatform.model.outputs import HeadOutput


class StreamingError(ValueError):
    """A sweep, network or option handed to the streaming predictor does not fit; the message says the fix."""


@dataclass
class SweepInput:
    """One sweep as the network sees it, in that sweep's own sensor frame.

    Attributes:
        images: (C, H, W) float32 input channels (the order of the network's ``channel_names``).
        xyz: (H, W, 3) float32 point of each pixel (0 where empty).
        valid: (H, W) bool pixel holds a point.
        sensor_to_world: (4, 4) float64 pose of the sensor at the start of the sweep.
    """

    images: torch.Tensor
    xyz: torch.Tensor
    valid: torch.Tensor
    sensor_to_world: torch.Tensor

    def __post_init__(self) -> None:
        pose = self.sensor_to_world
        pose = pose.detach().cpu() if isinstance(pose, torch.Tensor) else torch.from_numpy(np.asarray(pose))
        self.sensor_to_world = pose.to(torch.float64)
        if self.images.ndim != 3:
            raise StreamingError(f"SweepInput.images must be (C, H, W), got shape {tuple(self.images.shape)}")
        _, h, w = self.images.shape
        if tuple(self.xyz.shape) != (h, w, 3):
            raise StreamingError(f"SweepInput.xyz must be (H, W, 3) = {(h, w, 3)}, got {tuple(self.xyz.shape)}")
        if tuple(self.valid.shape) != (h, w) or self.valid.dtype != torch.bool:
            raise StreamingError(f"SweepInput.valid must be a bool (H, W) = {(h, w)} mask")
        if tuple(self.sensor_to_world.shape) != (4, 4):
            raise StreamingError(
                f"SweepInput.sensor_to_world must be a (4, 4) pose, got {tuple(self.sensor_to_world.shape)}"
            )


def sweep_input_from_scene(scene: Scene, index: int, builder: SampleBuilder) -> SweepInput:
    """The range image of ``scene.sweeps[index]`` with the builder's sensor and channels (no augmentation).

    Gives the same images, xyz and valid as ``builder.build(scene, index)`` does for its current sweep.
    """
    if not 0 <= index < len(scene.sweeps):
        raise StreamingError(f"sweep index {index} is outside scene '{scene.name}' ({len(scene.sweeps)} sweeps)")
    images, xyz, valid, _ = builder.sweep_image(scene, index)
    return SweepInput(images, xyz, valid, torch.from_numpy(scene.sweeps[index].sensor_to_world))


def _padded_history(sweeps: Sequence[Any], num_sweeps: int) -> list[Any]:
    """``sweeps`` (current first, then older) padded to ``num_sweeps`` by repeating the oldest one."""
    return list(sweeps) + [sweeps[-1]] * (num_sweeps - len(sweeps))


def sweep_to_current_poses(poses: Sequence[torch.Tensor]) -> torch.Tensor:
    """(S+1, 4, 4) float32 P_0 P_s^-1 of (4, 4) float64 sensor_to_world poses, current first.

    Computed in float64 and rounded once, as :class:`SampleBuilder` does.
    """
    current = poses[0]
    return torch.stack([relative_pose(current, pose) for pose in poses]).to(torch.float32)


def batch_from_sweeps(
    sweeps: Sequence[SweepInput], num_sweeps: int, channel_names: Sequence[str], device: torch.device | str = "cpu"
) -> Batch:
    """A one-sample inference Batch (no objects) of ``sweeps`` (current first, then older), padded to
    ``num_sweeps`` by repeating the oldest sweep.

    Shapes: images (1, S+1, C, H, W), xyz (1, S+1, H, W, 3), valid (1, S+1, H, W), sweep_to_current
    (1, S+1, 4, 4); targets are empty (cls 0, obj_index -1, K = 0 objects, one time step), frame_id "".
    Collated by :meth:`Batch.from_samples`, as training batches are.
    """
    if not sweeps:
        raise StreamingError("batch_from_sweeps needs at least the current sweep")
    if len(sweeps) > num_sweeps:
        raise StreamingError(f"got {len(sweeps)} sweeps for num_sweeps={num_sweeps}; pass the newest {num_sweeps}")
    history = _padded_history(sweeps, num_sweeps)
    _, h, w = history[0].images.shape
    sample = {
        "images": torch.stack([s.images for s in history]),
        "xyz": torch.stack([s.xyz for s in history]),
        "valid": torch.stack([s.valid for s in history]),
        "sweep_to_current": sweep_to_current_poses([s.sensor_to_world for s in history]),
        "cls": torch.zeros(h, w, dtype=torch.int64),
        "obj_index": torch.full((h, w), -1, dtype=torch.int64),
        "boxes": torch.zeros(0, 1, 5),
        "box_valid": torch.zeros(0, 1, dtype=torch.bool),
        "box_class": torch.zeros(0, dtype=torch.int64),
        "box_points": torch.zeros(0, dtype=torch.int64),
        "frame_id": "",
    }
    return Batch.from_samples([sample], channel_names, time_steps=1).to(device)


def _default_channel_names(in_channels: int) -> tuple[str, ...]:
    for names in (BASE_CHANNELS, BASE_CHANNELS + MAP_CHANNELS):
        if len(names) == in_channels:
            return names
    raise StreamingError(
        f"the network takes {in_channels} input channels, which matches neither {BASE_CHANNELS} nor "
        f"{BASE_CHANNELS + MAP_CHANNELS}; pass channel_names"
    )


@dataclass
class _CachedSweep:
    """One sweep of the history: its feature map (cached mode) or its raw input (recompute mode)."""

    sweep: SweepInput
    features: torch.Tensor | None  # (F, H, W) feature-CNN output on the network's device


class StreamingPredictor:
    """Per-frame head outputs over a sequence of sweeps, keeping the last S+1 sweeps' feature maps.

    Args:
        network: a LaserFlowNet in eval mode (BatchNorm running statistics; see the module docstring).
        sensor: the LiDAR of the sweeps; its beam count and column count fix H and W.
        num_sweeps: S+1, sweeps per frame including the current one; must equal the network's.
        channel_names: names of the C input channels (needed by ``early`` fusion); by default range,
            intensity, valid [, height_above_ground, on_road] as the network's channel count says.

    Attributes:
        mode: ``cached`` (feature maps kept: fusions whose ``supports_streaming`` is True, e.g. ``proposed``,
            ``late``) or ``recompute`` (raw sweeps kept, every frame runs the whole network, e.g. ``early``).
    """

    def __init__(
        self,
        network: LaserFlowNet,
        sensor: SensorSpec,
        num_sweeps: int,
        channel_names: Sequence[str] | None = None,
    ) -> None:
        if not isinstance(network, LaserFlowNet):
            raise StreamingError(f"network must be a LaserFlowNet, got {type(network).__name__}")
        fusion = network.fusion
        if num_sweeps != fusion.num_sweeps:
            raise StreamingError(
                f"num_sweeps={num_sweeps} but the network was built for {fusion.num_sweeps} sweeps; pass "
                f"num_sweeps={fusion.num_sweeps}"
            )
        if tuple(sensor.elevations_deg) != tuple(fusion.sensor.elevations_deg):
            raise StreamingError(
                f"sensor '{sensor.name}' has a different beam table than the network's sensor "
                f"'{fusion.sensor.name}'; use the sensor the network was built for"
            )
        self.network = network
        self.sensor = sensor
        self.num_sweeps = int(num_sweeps)
        self.channel_names = (
            tuple(channel_names) if channel_names is not None else _default_channel_names(fusion.in_channels)
        )
        if len(self.channel_names) != fusion.in_channels:
            raise StreamingError(
                f"{len(self.channel_names)} channel_names for a network with {fusion.in_channels} input channels"
            )
        self.mode = "cached" if fusion.supports_streaming else "recompute"
        self._history: deque[_CachedSweep] = deque(maxlen=self.num_sweeps)

    @property
    def history_length(self) -> int:
        """Sweeps seen and kept, at most num_sweeps."""
        return len(self._history)

    @property
    def ready(self) -> bool:
        """True once num_sweeps sweeps have been seen (no padding in the frame)."""
        return len(self._history) == self.num_sweeps

    def reset(self) -> None:
        """Forget the history (a new sequence, or the network's weights changed)."""
        self._history.clear()

    @property
    def _device(self) -> torch.device:
        return next(self.network.parameters()).device

    def _check(self, sweep: SweepInput) -> None:
        c, h, w = sweep.images.shape
        if self.network.training:
            raise StreamingError(
                "the network is in train mode: BatchNorm would use batch statistics and cached features would "
                "not match a recompute; call network.eval() first"
            )
        if c != len(self.channel_names):
            raise StreamingError(f"sweep has {c} channels but the network takes {len(self.channel_names)}")
        if (h, w) != (self.sensor.height, self.sensor.width):
            raise StreamingError(
                f"sweep image is {h} x {w} but sensor '{self.sensor.name}' gives {self.sensor.height} x "
                f"{self.sensor.width}; build the range image with this sensor"
            )

    @torch.no_grad()
    def step(self, sweep: SweepInput) -> HeadOutput:
        """Add the newest sweep and return the head outputs of the frame it completes.

        Returns:
            HeadOutput over the current sweep's H x W pixels (batch of 1), equal to ``network(batch)`` of
            :func:`batch_from_sweeps` over the same history.
        """
        self._check(sweep)
        device = self._device
        features = None
        if self.mode == "cached":
            features = self.network.fusion.encode(sweep.images.unsqueeze(0).to(device))[0]
        self._history.appendleft(_CachedSweep(sweep, features))
        history = list(self._history)
        if self.mode == "recompute":
            batch = batch_from_sweeps([h.sweep for h in history], self.num_sweeps, self.channel_names, device)
            return self.network(batch)
        return self._fuse_cached(_padded_history(history, self.num_sweeps), device)

    def _fuse_cached(self, history: list[_CachedSweep], device: torch.device) -> HeadOutput:
        """Head outputs from the num_sweeps cached feature maps (current first) and their geometry."""
        fusion: SweepFusion = self.network.fusion
        features = torch.stack([h.features for h in history])  # (S+1, F, H, W)
        fused = features[:1]
        if len(history) > 1:
            poses = sweep_to_current_poses([h.sweep.sensor_to_world for h in history])[1:].to(device)
            xyz = torch.stack([h.sweep.xyz for h in history[1:]]).to(device)
            valid = torch.stack([h.sweep.valid for h in history[1:]]).to(device)
            previous = fusion.transform_previous(features[1:], xyz, valid, poses)
            fused = fusion.warp_and_concatenate(fused, previous, xyz, valid, poses)
        return self.network.head(self.network.backbone(fused))

def predict_sequence(
    network: LaserFlowNet,
    scene: Scene,
    builder: SampleBuilder,
    postprocess: Mapping[str, Any] | None = None,
    *,
    include_warmup: bool = False,
    fold_batchnorm: bool = True,
) -> list[dict[str, Any]]:
    """Detections and forecasts of every frame of a scene, run sweep by sweep with :class:`StreamingPredictor`.

    Args:
        network: in eval mode, built for ``builder``'s sensor, channels and sweep count.
        scene: sweeps in time order (labels are not needed).
        builder: gives the sensor, channels and sweep count (its range images are used, without augmentation).
        postprocess: keyword arguments of :func:`~lfplatform.decode.postprocess.detect_objects`
            (score_threshold, bandwidth, nms_iou, max_objects).
        include_warmup: also return the first S frames, whose missing history is padded (see the module
            docstring); by default frames start at ``builder.sample_indices(scene)[0]`` as ``lfplatform predict``.
        fold_batchnorm: run a copy of ``network`` with its BatchNorms folded into the convolutions
            (:func:`lfplatform.model.fold.fold_batchnorm`: the same outputs to 1e-5, one pass less per layer).

    Returns:
        One dict per frame as :func:`detect_objects` gives (boxes, scores, labels, trajectory, yaw, scale, dims),
        tensors on the CPU, plus ``frame_id`` = ``"<scene name>:<sweep index>"``.
    """
    if network.training:
        raise StreamingError(
            "the network is in train mode: BatchNorm would use batch statistics and cached features would "
            "not match a recompute; call network.eval() first"
        )
    if fold_batchnorm:
        network = fold_batchnorm_into_convolutions(network)
    predictor = StreamingPredictor(network, builder.sensor, builder.num_sweeps, builder.channel_names)
    options = dict(postprocess or {})
    frames = []
    for index in range(len(scene.sweeps)):
        sweep = sweep_input_from_scene(scene, index, builder)
        out = predictor.step(sweep)
        if not (include_warmup or predictor.ready):
            continue
        device = out.logits.device
        xyz, valid = sweep.xyz.unsqueeze(0).to(device), sweep.valid.unsqueeze(0).to(device)
        detection = detect_objects(out, xyz, valid, **options)[0]
        frame = {key: value.cpu() for key, value in detection.items()}
        frame["frame_id"] = f"{scene.name}:{index}"
        frames.append(frame)
    return frames
