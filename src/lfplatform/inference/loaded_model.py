"""A trained model for use in Python: :func:`load_model` and detection from raw point arrays.

    model = lfplatform.load_model("outputs/<run>/checkpoints/last.ckpt", device="cuda")
    frame = model.detect(points, poses)    # the last S+1 sweeps, oldest first
    frame["boxes"], frame["trajectory"], frame["scale"], frame["class_names"]

    stream = model.stream()                # sweep by sweep: each sweep's features are computed once
    for points, pose in sweeps:
        frame = stream.step(points, pose)

A sweep is an (N, >=4) array of x, y, z, intensity in its sensor frame at the start of the sweep, with its
(4, 4) ``sensor_to_world`` pose; optionally its (N,) ring index (0 = lowest beam) and, for a network trained
with map channels, the per-point ``height_above_ground`` and ``on_road`` fields. Detections are in the current
(newest) sweep's sensor frame.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lfplatform.data.range_image import BASE_CHANNELS, build_range_image
from lfplatform.data.sensor import SensorSpec
from lfplatform.decode.postprocess import detect_objects
from lfplatform.errors import UserError
from lfplatform.inference.streaming import StreamingPredictor, SweepInput
from lfplatform.model.network import LaserFlowNet
from lfplatform.model.outputs import HeadOutput

ArrayLike = np.ndarray | torch.Tensor


class InferenceInputError(UserError, ValueError):
    """Sweeps handed to a loaded model that it cannot use; the message says the fix."""


def sweep_input_from_points(
    points: ArrayLike,
    sensor_to_world: ArrayLike,
    sensor: SensorSpec,
    channel_names: Sequence[str],
    ring: ArrayLike | None = None,
    fields: Mapping[str, ArrayLike] | None = None,
) -> SweepInput:
    """The range image of one raw sweep, with the channels ``channel_names`` (range, intensity, valid, then
    per-point ``fields`` by name).

    Args:
        points: (N, >=4) x, y, z, intensity in the sweep's sensor frame.
        sensor_to_world: (4, 4) pose of the sensor at the start of the sweep.
        ring: optional (N,) beam index per point, 0 = lowest beam.
        fields: per-point (N,) arrays of the channels after range, intensity, valid.
    """
    extra_names = tuple(channel_names)[len(BASE_CHANNELS):]
    fields = dict(fields or {})
    missing = [name for name in extra_names if name not in fields]
    if missing:
        raise InferenceInputError(
            f"the network takes the per-point channels {list(extra_names)}; pass fields={{{', '.join(repr(m) + ': (N,) array' for m in missing)}}}"
        )
    image = build_range_image(points, sensor, ring=ring)
    images = image.channels({name: torch.as_tensor(fields[name]) for name in extra_names})
    return SweepInput(images, image.xyz, image.valid, torch.as_tensor(np.asarray(sensor_to_world, dtype=np.float64)))


@dataclass
class LoadedModel:
    """A trained network ready for inference, with the settings its inputs and outputs need.

    Attributes:
        network: the LaserFlowNet in eval mode, on ``device``.
        sensor: the LiDAR it was trained for (beam table, columns, range limits).
        num_sweeps: S+1, sweeps per frame including the current one.
        channel_names: its C input channels.
        classes: the head's classes, background first (a detection's ``labels`` index into them).
        postprocess: :func:`~lfplatform.decode.postprocess.detect_objects` options (score_threshold, bandwidth,
            nms_iou, max_objects) of its run.
        time_step: seconds between forecast steps.
        config: the resolved run config stored in the checkpoint.
    """

    network: LaserFlowNet
    sensor: SensorSpec
    num_sweeps: int
    channel_names: tuple[str, ...]
    classes: tuple[str, ...]
    postprocess: dict[str, Any]
    time_step: float
    config: dict[str, Any]

    @property
    def device(self) -> torch.device:
        return next(self.network.parameters()).device

    def sweep_input(self, points: ArrayLike, sensor_to_world: ArrayLike, ring: ArrayLike | None = None,
                    fields: Mapping[str, ArrayLike] | None = None) -> SweepInput:
        """One raw sweep as the network sees it (see :func:`sweep_input_from_points`)."""
        return sweep_input_from_points(points, sensor_to_world, self.sensor, self.channel_names, ring, fields)

    def decode(self, out: HeadOutput, sweep: SweepInput) -> dict[str, Any]:
        """Objects of one frame from its head outputs and its current sweep: boxes (N, 5) x, y, l, w, yaw at
        t = 0, scores (N,), labels (N,), class_names (N names), trajectory (N, T+1, 2) centres, yaw (N, T+1),
        scale (N, T+1, 2) Laplace scales along and across track (metres), dims (N, 2), times (T+1,) seconds
        after the current sweep, and for a head with ``motion_state`` moving (N,), each object's probability that
        it moves; tensors on the CPU, in the current sweep's sensor frame."""
        device = out.logits.device
        detection = detect_objects(out, sweep.xyz.unsqueeze(0).to(device), sweep.valid.unsqueeze(0).to(device),
                                   **self.postprocess)[0]
        frame: dict[str, Any] = {key: value.cpu() for key, value in detection.items()}
        frame["class_names"] = [self.classes[int(label)] for label in frame["labels"]]
        frame["times"] = torch.arange(out.displacement.shape[1], dtype=torch.float32) * self.time_step
        return frame

    def stream(self) -> "SweepStream":
        """A streaming session: :meth:`SweepStream.step` takes one sweep at a time (see the module docstring)."""
        return SweepStream(self)

    def detect(
        self,
        points: Sequence[ArrayLike],
        poses: Sequence[ArrayLike],
        rings: Sequence[ArrayLike | None] | None = None,
        fields: Sequence[Mapping[str, ArrayLike] | None] | None = None,
    ) -> dict[str, Any]:
        """Detections and forecasts of the frame that the newest of ``points`` completes.

        Args:
            points: the last S+1 sweeps (fewer pad by repeating the oldest), in time order: oldest first, the
                current sweep last; each (N_i, >=4) x, y, z, intensity in its own sensor frame.
            poses: one (4, 4) sensor_to_world pose per sweep, in the same order.
            rings, fields: per sweep, optional ring indices and per-point map fields (see the module docstring).

        Returns:
            The frame's objects as :meth:`decode` gives them.
        """
        count = len(points)
        if count == 0 or count > self.num_sweeps:
            raise InferenceInputError(
                f"got {count} sweeps; pass 1 to {self.num_sweeps} (the network fuses {self.num_sweeps}), oldest first"
            )
        rings = list(rings) if rings is not None else [None] * count
        fields = list(fields) if fields is not None else [None] * count
        if not len(poses) == len(rings) == len(fields) == count:
            raise InferenceInputError(
                f"got {count} point arrays but {len(poses)} poses, {len(rings)} rings and {len(fields)} field sets; "
                "pass one of each per sweep"
            )
        stream = self.stream()
        for sweep in zip(points, poses, rings, fields):
            frame = stream.step(*sweep)
        return frame


class SweepStream:
    """Sweep-by-sweep inference of a :class:`LoadedModel` (a :class:`StreamingPredictor` underneath: each
    sweep's feature maps are computed once and reused over the next S frames)."""

    def __init__(self, model: LoadedModel) -> None:
        self.model = model
        self.predictor = StreamingPredictor(model.network, model.sensor, model.num_sweeps, model.channel_names)

    @property
    def ready(self) -> bool:
        """True once S+1 sweeps have been seen (earlier frames pad the history with the oldest sweep)."""
        return self.predictor.ready

    def step(self, points: ArrayLike, sensor_to_world: ArrayLike, ring: ArrayLike | None = None,
             fields: Mapping[str, ArrayLike] | None = None) -> dict[str, Any]:
        """Add the newest sweep; the detections of the frame it completes (:meth:`LoadedModel.decode`)."""
        sweep = self.model.sweep_input(points, sensor_to_world, ring, fields)
        return self.model.decode(self.predictor.step(sweep), sweep)

    def reset(self) -> None:
        """Forget the sweeps seen (a new sequence)."""
        self.predictor.reset()


def load_model(checkpoint: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedModel:
    """The trained model of a checkpoint that ``lfplatform fit`` wrote, on ``device``, in eval mode.

    The checkpoint is read with ``torch.load(weights_only=True)`` (tensors and plain containers only) and the
    network rebuilt from the run config stored in it; no data source is opened. A file that is not such a
    checkpoint raises :class:`~lfplatform.errors.CheckpointError` with a one-line reason.
    """
    from lfplatform.training.restore import layout_from_config, module_from_checkpoint

    module = module_from_checkpoint(checkpoint, map_location=device)
    fusion = module.network.fusion
    return LoadedModel(
        network=module.network.eval(),
        sensor=fusion.sensor,
        num_sweeps=fusion.num_sweeps,
        channel_names=layout_from_config(module.hparams["config"]["data"]).channel_names,
        classes=module.classes,
        postprocess=dict(module.postprocess_cfg),
        time_step=module.future_interval,
        config=module.hparams["config"],
    )
