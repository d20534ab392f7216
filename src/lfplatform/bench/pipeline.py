"""One frame's inference split into timed stages (:class:`StagedPipeline`), and the inputs it runs on."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from lfplatform.bench.configs import build_rv_network, composed, model_config
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.timing import synchronize
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scene
from lfplatform.data.structures import CLASS_NAMES, Scene
from lfplatform.decode.postprocess import detect_objects, resolve_postprocess
from lfplatform.inference.streaming import batch_from_sweeps, sweep_input_from_scene
from lfplatform.model.fusion.base import SweepFusion
from lfplatform.model.network import LaserFlowNet
from lfplatform.model.runtime import set_memory_format

FUTURE_STEPS = 6  # the shipped data configs' future_steps


def simulate_inputs(sensor: SensorSpec, num_sweeps: int, frames: int, seed: int) -> tuple[Scene, SampleBuilder]:
    """A simulated scene with ``frames`` full-history frames (num_sweeps - 1 + frames sweeps) and its builder."""
    config = SimConfig(num_sweeps=num_sweeps - 1 + frames, warmup_s=1.0)
    scene = simulate_scene(config, sensor, seed)
    return scene, SampleBuilder(sensor, num_sweeps=num_sweeps, future_steps=FUTURE_STEPS, map_channels=True)


def inference_network(model: str, fusion: str, builder: SampleBuilder, seed: int) -> LaserFlowNet:
    """:func:`build_rv_network` in eval mode, stored in the memory format the shipped trainer config gives it
    (``trainer.runtime.channels_last``), as ``lfplatform fit`` / ``predict`` build it."""
    network = build_rv_network(model, fusion, builder, seed).eval()
    return set_memory_format(network, bool(composed("trainer")["runtime"]["channels_last"]))


class StagedPipeline:
    """One frame's inference split into timed stages, batch 1.

    Stages of a :class:`SweepFusion` network (its named steps encode, transform_previous, warp_and_concatenate):
    range_images, feature_cnn, transformer, warp, backbone, heads, decode; other fusions have one ``fusion``
    stage instead of feature_cnn, transformer and warp. Each stage
    reads and writes ``state``; :meth:`run` executes them in order and returns seconds per stage.
    """

    def __init__(self, network: LaserFlowNet, scene: Scene, builder: SampleBuilder, index: int,
                 postprocess: Mapping[str, Any], device: torch.device) -> None:
        self.network, self.scene, self.builder, self.index = network, scene, builder, index
        self.postprocess, self.device = dict(postprocess), device
        self.oracle_logits = self._ground_truth_logits()
        fusion = network.fusion
        stages: list[tuple[str, Callable[[dict[str, Any]], None]]] = [("range_images", self._range_images)]
        if isinstance(fusion, SweepFusion):
            stages += [("feature_cnn", self._feature_cnn), ("transformer", self._transformer), ("warp", self._warp)]
        else:
            stages += [("fusion", self._fusion)]
        stages += [("backbone", self._backbone), ("heads", self._heads), ("decode", self._decode)]
        self.stages = stages

    @property
    def stage_names(self) -> list[str]:
        return [name for name, _ in self.stages]

    def _ground_truth_logits(self) -> torch.Tensor:
        """(1, C, H, W) logits that classify every pixel as its ground-truth class in the head's classes."""
        classes = self.network.classes
        lookup = torch.tensor([classes.index(n) if n in classes else 0 for n in CLASS_NAMES])
        pixel_class = lookup[self.builder.build(self.scene, self.index)["cls"]]  # (H, W)
        logits = torch.nn.functional.one_hot(pixel_class, len(classes)).permute(2, 0, 1).float() * 20.0 - 10.0
        return logits.unsqueeze(0).to(self.device)

    def _range_images(self, state: dict[str, Any]) -> None:
        builder = self.builder
        sweeps = [sweep_input_from_scene(self.scene, self.index - s, builder) for s in range(builder.num_sweeps)]
        state["batch"] = batch_from_sweeps(sweeps, builder.num_sweeps, builder.channel_names, self.device)

    def _feature_cnn(self, state: dict[str, Any]) -> None:
        state["features"] = self.network.fusion.encode(state["batch"].images[0])

    def _transformer(self, state: dict[str, Any]) -> None:
        state["previous"] = self.network.fusion.transform_previous(
            state["features"][1:], *state["batch"].previous_geometry()
        )

    def _warp(self, state: dict[str, Any]) -> None:
        state["fused"] = self.network.fusion.warp_and_concatenate(
            state["features"][:1], state["previous"], *state["batch"].previous_geometry()
        )

    def _fusion(self, state: dict[str, Any]) -> None:
        state["fused"] = self.network.fusion(state["batch"])

    def _backbone(self, state: dict[str, Any]) -> None:
        state["backbone"] = self.network.backbone(state["fused"])

    def _heads(self, state: dict[str, Any]) -> None:
        state["head"] = self.network.head(state["backbone"])

    def _decode(self, state: dict[str, Any]) -> None:
        head = dataclasses.replace(state["head"], logits=self.oracle_logits)
        batch = state["batch"]
        state["detections"] = detect_objects(head, batch.xyz[:, 0], batch.valid[:, 0], **self.postprocess)

    @torch.no_grad()
    def run(self, state: dict[str, Any] | None = None) -> dict[str, float]:
        """Run every stage once; seconds per stage (synchronised after each on CUDA)."""
        state = {} if state is None else state
        seconds = {}
        for name, stage in self.stages:
            start = time.perf_counter()
            stage(state)
            synchronize(self.device)
            seconds[name] = time.perf_counter() - start
        return seconds

    @torch.no_grad()
    def count_flops(self) -> dict[str, int]:
        """FLOPs of each stage (FlopCounterMode counts matmuls and convolutions)."""
        state: dict[str, Any] = {}
        flops = {}
        for name, stage in self.stages:
            with FlopCounterMode(display=False) as counter:
                stage(state)
            flops[name] = int(counter.get_total_flops())
        return flops


def pipeline_for(sensor: SensorSpec, settings: BenchSettings, frames: int) -> StagedPipeline:
    """The staged pipeline of ``settings``' network on a scene simulated for ``sensor``, its last frame."""
    scene, builder = simulate_inputs(sensor, settings.num_sweeps, frames, settings.seed)
    network = inference_network(settings.model, settings.fusion, builder, settings.seed).to(settings.device)
    model = model_config(settings.model)
    postprocess = resolve_postprocess(model["postprocess"], uncertainty=bool(model.get("loss", {}).get("uncertainty", True)))
    return StagedPipeline(network, scene, builder, len(scene.sweeps) - 1, postprocess, settings.device)

