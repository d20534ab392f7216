"""``lfplatform bench``: latency, memory, streaming, training/loader throughput, FLOP/s and range scaling.

Everything is measured side by side in one run on the current machine and written to ``<out>/bench.json``
and ``<out>/bench.md`` (the markdown table is also printed). Inputs come from the simulator
(:func:`lfplatform.data.sim.simulate_scene`), batch 1, S+1 sweeps.

Sections (``--sections``):

- ``latency``: per stage (range-image build of the S+1 sweeps, feature CNN, transformer, warp, backbone,
  heads, decode + clustering + NMS) and end to end (the per-run sum of the stages, which run back to back,
  synchronised after each on CUDA), median of ``--runs`` runs after ``--warmup``; FLOPs per stage
  (:class:`torch.utils.flop_counter.FlopCounterMode`) and the achieved GFLOP/s; peak memory
  (``torch.cuda.max_memory_allocated`` on CUDA; on CPU the rise of the resident set's high-water mark,
  /proc/self/status VmHWM, over the first inference in a fresh process). The decode stage gets the
  network's regression outputs with the class logits set from the ground-truth pixel classes: an untrained
  network finds no object, a trained one about as many foreground points as the ground truth has.
- ``streaming``: :class:`~lfplatform.inference.StreamingPredictor` against a full recompute over the same
  frames, network only and with range-image building (1 new sweep against S+1).
- ``training``: samples/s of a training step (forward, backward, gradient clipping, optimiser step) of the
  default config (model ``small``, ``proposed`` fusion, ``vehicle`` head, ``uncertainty`` curriculum, data
  ``sim_small``) against the samples/s of that config's train DataLoader, measured one after the other. The
  ratio uses the loader with the per-sweep range-image cache off (``cache_sweeps: 0``, every sample builds
  its S+1 range images): the default split's 800 sweeps dwarf the 64-image cache, whereas the benchmark's
  small split would fit in it; the loader with the config's cache is reported too.
- ``compute``: a large fp32 matmul's GFLOP/s on the same device, the reference for the network's GFLOP/s.
- ``cuda``: bf16 autocast and ``torch.compile`` variants of the network forward (skipped without CUDA).
- ``scaling``: forward cost of the range-view network and of a BEV network of the same depth and width
  (:mod:`lfplatform.bench.bev`) at several ranges, as ratios to the first range.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torch.utils.flop_counter import FlopCounterMode

from lfplatform.bench.bev import BEVGrid, BEVNet, voxelize_sweeps
from lfplatform.bench.reference import numpy_range_image
from lfplatform.data.range_image import build_range_image
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SENSOR_PRESETS, SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scene
from lfplatform.data.structures import CLASS_NAMES, Scene
from lfplatform.decode.postprocess import detect_objects
from lfplatform.inference.streaming import (
    StreamingPredictor,
    batch_from_sweeps,
    sweep_input_from_scene,
    transform_previous_features,
    warp_and_concatenate,
)
from lfplatform.model.fold import fold_batchnorm
from lfplatform.model.fusion.proposed import SweepFeatureFusion
from lfplatform.model.network import LaserFlowNet, build_network

SECTIONS = ("latency", "streaming", "training", "compute", "cuda", "scaling", "fit")
DEFAULT_SECTIONS = SECTIONS[:-1]  # fit (two real `lfplatform fit` runs) only when asked for
FUSIONS = ("proposed", "late", "early")
FUTURE_STEPS = 6  # the shipped data configs' future_steps
# --quick replaces the defaults of the options it names (explicit options still win)
FULL_DEFAULTS = {
    "model": "paper", "runs": 20, "warmup": 3, "bev_resolution": 0.2, "scaling_runs": 5,
    "train_steps": 20, "train_warmup": 5, "train_rounds": 3, "loader_batches": 40, "data_scenes": 4,
    "data_sweeps": 40,
}  # fmt: skip
QUICK_DEFAULTS = {
    "model": "small", "runs": 5, "warmup": 1, "bev_resolution": 0.8, "scaling_runs": 3,
    "train_steps": 8, "train_warmup": 2, "train_rounds": 2, "loader_batches": 10, "data_scenes": 3,
    "data_sweeps": 24,
}  # fmt: skip


class BenchConfigError(ValueError):
    """A benchmark option is malformed or out of range; the message names it and the fix."""


# ------------------------------------------------------------------------------------------ options
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lfplatform bench",
        description="Measure LaserFlow's latency, memory, streaming speed-up, training vs data-loader throughput, "
        "achieved FLOP/s and range scaling against a BEV network, side by side on this machine. Writes "
        "bench.json and bench.md into --out and prints the markdown table.",
    )
    add = parser.add_argument
    add("--sensors", default="hdl32e,hdl64e",
        help="comma-separated sensors: preset names (%s) or BEAMSxCOLUMNS such as 16x256 (the HDL-32E "
             "elevation span split into BEAMS beams) (default: hdl32e,hdl64e)" % ", ".join(sorted(SENSOR_PRESETS)))
    add("--num-sweeps", type=int, default=5, help="sweeps per frame including the current one (default: 5)")
    add("--runs", type=int, default=None, help="timed runs per measurement, the median is reported "
        f"(default: {FULL_DEFAULTS['runs']}, --quick: {QUICK_DEFAULTS['runs']})")
    add("--warmup", type=int, default=None, help="untimed runs before each measurement "
        f"(default: {FULL_DEFAULTS['warmup']}, --quick: {QUICK_DEFAULTS['warmup']})")
    add("--out", default="bench", help="folder for bench.json and bench.md (default: ./bench)")
    add("--quick", action="store_true",
        help="short run that fits a small CPU machine: the small model, fewer runs, a coarse BEV grid, "
             "fewer training steps and loader batches (each can still be set explicitly)")
    add("--model", choices=("paper", "small"), default=None,
        help="network size for latency, streaming and scaling: paper (configs/model/paper.yaml, 64-channel "
             "backbone) or small (configs/model/small.yaml) (default: paper, --quick: small); the training "
             "section always uses the default config (small)")
    add("--fusion", choices=FUSIONS, default="proposed", help="fusion of the measured network (default: proposed)")
    add("--sections", default=",".join(DEFAULT_SECTIONS),
        help=f"comma-separated sections to run, from {', '.join(SECTIONS)} (default: all but fit, which "
             "times two real `lfplatform fit` runs)")
    add("--ranges", default="60,120,240",
        help="comma-separated ranges in metres for the scaling section; the BEV grid side is 2 x range and "
             "ratios are to the first range (default: 60,120,240)")
    add("--bev-resolution", type=float, default=None, help="BEV cell size in metres "
        f"(default: {FULL_DEFAULTS['bev_resolution']}, --quick: {QUICK_DEFAULTS['bev_resolution']}, flagged as coarse)")
    add("--bev-height-slices", type=int, default=10,
        help="height slices per sweep of the BEV occupancy grid over z in [-2.5, 2.5) m (default: 10)")
    add("--scaling-sensor", default=None,
        help="sensor of the scaling section (default: the largest of --sensors)")
    add("--scaling-runs", type=int, default=None, help="timed runs per range in the scaling section "
        f"(default: {FULL_DEFAULTS['scaling_runs']}, --quick: {QUICK_DEFAULTS['scaling_runs']})")
    add("--train-steps", type=int, default=None, help="timed optimiser steps of each training run, after "
        f"--train-warmup untimed ones (default: {FULL_DEFAULTS['train_steps']}, --quick: {QUICK_DEFAULTS['train_steps']})")
    add("--train-warmup", type=int, default=None, help="untimed first optimiser steps of each training run "
        f"(default: {FULL_DEFAULTS['train_warmup']}, --quick: {QUICK_DEFAULTS['train_warmup']})")
    add("--train-rounds", type=int, default=None, help="training rounds; each round runs every variant once, in "
        f"turn, and the median is reported (default: {FULL_DEFAULTS['train_rounds']}, --quick: "
        f"{QUICK_DEFAULTS['train_rounds']})")
    add("--train-variants", default="current,levers_off,baseline",
        help="training variants besides current (this checkout as configured), from: levers_off (the speed "
             "levers off: %s and LFPLATFORM_OMP_PASSIVE=0), nhwc_off (only the first), spinning_omp (only the "
             "second), one_thread (trainer.runtime.intra_op_threads=1), loader_nice (trainer.runtime.loader_nice=10), "
             "compile (trainer.runtime.compile=true), baseline (the checkout given by --baseline) "
             "(default: current,levers_off,baseline)" % " ".join(LEVERS_OFF))
    add("--baseline", default=None,
        help="another checkout of lfplatform (e.g. `git worktree add /tmp/lf-old <commit>`) whose training "
             "throughput is measured in turn with this one's, each run in its own process")
    add("--fit-steps", default="10,50",
        help="fit section: the two max_steps of the timed `lfplatform fit` runs (default: 10,50)")
    add("--loader-batches", type=int, default=None, help="timed train-loader batches after the first one "
        f"(default: {FULL_DEFAULTS['loader_batches']}, --quick: {QUICK_DEFAULTS['loader_batches']})")
    add("--loader-workers", type=int, default=None,
        help="DataLoader workers (default: the default data config's num_workers)")
    add("--data-scenes", type=int, default=None, help="simulated train scenes for the loader "
        f"(default: {FULL_DEFAULTS['data_scenes']}, --quick: {QUICK_DEFAULTS['data_scenes']})")
    add("--data-sweeps", type=int, default=None, help="sweeps per simulated train scene "
        f"(default: {FULL_DEFAULTS['data_sweeps']}, --quick: {QUICK_DEFAULTS['data_sweeps']})")
    add("--data-sensor", default=None,
        help="sensor of the training section's data: a preset or BEAMSxCOLUMNS (default: the default data "
             "config's sensor, small)")
    add("--data-cache", default=None,
        help="folder for the loader's simulated scenes, reused across runs (default: <out>/data_cache)")
    add("--device", choices=("auto", "cpu", "cuda"), default="auto",
        help="where to run: auto picks CUDA when available (default: auto)")
    add("--seed", type=int, default=0, help="seed of the simulated scenes and the network weights (default: 0)")
    return parser


@dataclasses.dataclass
class BenchSettings:
    """Resolved options (see :func:`build_parser`)."""

    sensors: list[SensorSpec]
    num_sweeps: int
    runs: int
    warmup: int
    out: Path
    quick: bool
    model: str
    fusion: str
    sections: tuple[str, ...]
    ranges: list[float]
    bev_resolution: float
    bev_height_slices: int
    scaling_sensor: SensorSpec
    scaling_runs: int
    train_steps: int
    train_warmup: int
    train_rounds: int
    train_variants: tuple[str, ...]
    baseline: Path | None
    fit_steps: tuple[int, int]
    loader_batches: int
    loader_workers: int | None
    data_sensor: SensorSpec | None
    data_scenes: int
    data_sweeps: int
    data_cache: Path
    device: torch.device
    seed: int


def parse_sensor(text: str) -> SensorSpec:
    """A preset name, or ``BEAMSxCOLUMNS``: the HDL-32E elevation span (+10.67 .. -30.67 deg) in BEAMS beams."""
    text = text.strip()
    if text in SENSOR_PRESETS:
        return SENSOR_PRESETS[text]
    beams, sep, columns = text.lower().partition("x")
    if sep and beams.isdigit() and columns.isdigit() and int(beams) >= 2 and int(columns) >= 8:
        elevations = tuple(float(e) for e in np.linspace(10.667, -30.667, int(beams)))
        return SensorSpec(text, elevations, int(columns), max_range=100.0)
    raise BenchConfigError(
        f"unknown sensor '{text}'; use a preset ({', '.join(sorted(SENSOR_PRESETS))}) or BEAMSxCOLUMNS, e.g. 16x256"
    )


def _positive_list(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or min(values) <= 0:
        raise BenchConfigError(f"{option} must be comma-separated positive numbers, got '{text}'")
    return values


def resolve_settings(args: argparse.Namespace) -> BenchSettings:
    defaults = QUICK_DEFAULTS if args.quick else FULL_DEFAULTS
    value = {name: getattr(args, name) if getattr(args, name) is not None else default
             for name, default in defaults.items()}  # fmt: skip
    for name in ("runs", "scaling_runs", "train_steps", "train_warmup", "train_rounds", "loader_batches",
                 "data_scenes", "num_sweeps"):
        number = value[name] if name in value else getattr(args, name)
        if number < 1:
            raise BenchConfigError(f"--{name.replace('_', '-')} must be >= 1, got {number}")
    if value["warmup"] < 0:
        raise BenchConfigError(f"--warmup must be >= 0, got {value['warmup']}")
    if value["data_sweeps"] < args.num_sweeps + 1:
        raise BenchConfigError(f"--data-sweeps must be at least --num-sweeps + 1 = {args.num_sweeps + 1}")
    if not value["bev_resolution"] > 0 or args.bev_height_slices < 1:
        raise BenchConfigError("--bev-resolution must be > 0 and --bev-height-slices >= 1")
    sections = tuple(s.strip() for s in args.sections.split(",") if s.strip())
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown or not sections:
        raise BenchConfigError(f"unknown sections {unknown}; choose from {', '.join(SECTIONS)}")
    variants = tuple(v.strip() for v in args.train_variants.split(",") if v.strip())
    if not variants or set(variants) - set(TRAIN_VARIANTS):
        raise BenchConfigError(f"--train-variants must name some of {', '.join(TRAIN_VARIANTS)}, got '{args.train_variants}'")
    baseline = Path(args.baseline).expanduser().resolve() if args.baseline else None
    if baseline is not None and not ((baseline / "src" / "lfplatform").is_dir() and (baseline / "configs").is_dir()):
        raise BenchConfigError(f"--baseline {args.baseline}: not a checkout of lfplatform (needs src/lfplatform and configs/)")
    try:
        fit_steps = tuple(int(v) for v in args.fit_steps.split(","))
    except ValueError:
        fit_steps = ()
    if len(fit_steps) != 2 or not 1 <= fit_steps[0] < fit_steps[1]:
        raise BenchConfigError(f"--fit-steps must be two step counts LOW,HIGH with 1 <= LOW < HIGH, got '{args.fit_steps}'")
    sensors = [parse_sensor(name) for name in args.sensors.split(",") if name.strip()]
    if not sensors:
        raise BenchConfigError("--sensors needs at least one sensor")
    if args.scaling_sensor is not None:
        scaling_sensor = parse_sensor(args.scaling_sensor)
    else:
        scaling_sensor = max(sensors, key=lambda s: s.height * s.width)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise BenchConfigError("--device cuda but no CUDA device is available; use --device cpu or auto")
    device = torch.device("cuda" if args.device != "cpu" and torch.cuda.is_available() else "cpu")
    out = Path(args.out).expanduser()
    return BenchSettings(
        sensors=sensors, num_sweeps=args.num_sweeps, runs=value["runs"], warmup=value["warmup"], out=out,
        quick=args.quick, model=value["model"], fusion=args.fusion, sections=sections,
        ranges=_positive_list(args.ranges, "--ranges"), bev_resolution=value["bev_resolution"],
        bev_height_slices=args.bev_height_slices, scaling_sensor=scaling_sensor, scaling_runs=value["scaling_runs"],
        train_steps=value["train_steps"], train_warmup=value["train_warmup"], train_rounds=value["train_rounds"],
        train_variants=variants, baseline=baseline, fit_steps=fit_steps,
        loader_batches=value["loader_batches"], loader_workers=args.loader_workers,
        data_sensor=parse_sensor(args.data_sensor) if args.data_sensor else None,
        data_scenes=value["data_scenes"], data_sweeps=value["data_sweeps"],
        data_cache=Path(args.data_cache).expanduser() if args.data_cache else out / "data_cache",
        device=device, seed=args.seed,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------ configs
def _config_dir() -> Path:
    import lfplatform.configs

    return Path(lfplatform.configs.__file__).resolve().parent


def _load(group: str, name: str) -> dict[str, Any]:
    node = OmegaConf.load(_config_dir() / group / f"{name}.yaml")
    return OmegaConf.to_container(node, resolve=False)


def compose_config(overrides: Sequence[str] = ()) -> Any:
    """The primary config (configs/lfplatform.yaml) as ``lfplatform fit`` composes it, with ``overrides``."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(_config_dir()), version_base=None):
        return compose(config_name="lfplatform", overrides=list(overrides))


def model_config(name: str) -> dict[str, Any]:
    """configs/model/<name>.yaml as Hydra composes it (its defaults list merged in: paper extends small,
    the model/loss group)."""
    return OmegaConf.to_container(compose_config([f"model={name}"]).model, resolve=True)


def build_rv_network(model: str, fusion: str, builder: SampleBuilder, seed: int) -> LaserFlowNet:
    """The range-view network of ``configs/model/<model>.yaml`` with the shipped fusion and vehicle head."""
    torch.manual_seed(seed)
    return build_network(
        _load("fusion", fusion), model_config(model)["backbone"], _load("head", "vehicle"),
        in_channels=builder.in_channels, num_sweeps=builder.num_sweeps, num_time_steps=builder.time_steps,
        sensor=builder.sensor,
    )


# ------------------------------------------------------------------------------------------ timing
def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_calls(fn: Callable[[], Any], runs: int, warmup: int, device: torch.device) -> list[float]:
    """Seconds of ``runs`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    _synchronize(device)
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        _synchronize(device)
        seconds.append(time.perf_counter() - start)
    return seconds


def _ms(seconds: Sequence[float]) -> float:
    return 1000.0 * statistics.median(seconds)


def simulate_inputs(sensor: SensorSpec, num_sweeps: int, frames: int, seed: int) -> tuple[Scene, SampleBuilder]:
    """A simulated scene with ``frames`` full-history frames (num_sweeps - 1 + frames sweeps) and its builder."""
    config = SimConfig(num_sweeps=num_sweeps - 1 + frames, warmup_s=1.0)
    scene = simulate_scene(config, sensor, seed)
    return scene, SampleBuilder(sensor, num_sweeps=num_sweeps, future_steps=FUTURE_STEPS, map_channels=True)


# ------------------------------------------------------------------------------------------ staged pipeline
class StagedPipeline:
    """One frame's inference split into timed stages, batch 1.

    Stages of a SweepFeatureFusion network: range_images, feature_cnn, transformer, warp, backbone, heads,
    decode; other fusions have one ``fusion`` stage instead of feature_cnn, transformer and warp. Each stage
    reads and writes ``state``; :meth:`run` executes them in order and returns seconds per stage.
    """

    def __init__(self, network: LaserFlowNet, scene: Scene, builder: SampleBuilder, index: int,
                 postprocess: Mapping[str, Any], device: torch.device) -> None:
        self.network, self.scene, self.builder, self.index = network, scene, builder, index
        self.postprocess, self.device = dict(postprocess), device
        self.oracle_logits = self._ground_truth_logits()
        fusion = network.fusion
        stages: list[tuple[str, Callable[[dict[str, Any]], None]]] = [("range_images", self._range_images)]
        if isinstance(fusion, SweepFeatureFusion):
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
        state["features"] = self.network.fusion.feature_net(state["batch"].images[0])

    def _previous_geometry(self, state: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        batch = state["batch"]
        return batch.xyz[0, 1:], batch.valid[0, 1:], batch.sweep_to_current[0, 1:]

    def _transformer(self, state: dict[str, Any]) -> None:
        state["previous"] = transform_previous_features(
            self.network.fusion, state["features"][1:], *self._previous_geometry(state)
        )

    def _warp(self, state: dict[str, Any]) -> None:
        state["fused"] = warp_and_concatenate(
            self.network.fusion, state["features"][:1], state["previous"], *self._previous_geometry(state)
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
            _synchronize(self.device)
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


def _pipeline_for(sensor: SensorSpec, settings: BenchSettings, frames: int) -> StagedPipeline:
    scene, builder = simulate_inputs(sensor, settings.num_sweeps, frames, settings.seed)
    network = build_rv_network(settings.model, settings.fusion, builder, settings.seed).eval().to(settings.device)
    postprocess = model_config(settings.model)["postprocess"]
    return StagedPipeline(network, scene, builder, len(scene.sweeps) - 1, postprocess, settings.device)


def _status_mib(field: str) -> float:
    """A memory field (VmRSS, VmHWM) of /proc/self/status in MiB."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0  # kB
    raise OSError(f"/proc/self/status has no {field}")


def _cpu_peak_memory_child(payload: dict[str, Any]) -> float:
    """In a fresh process: MiB by which the resident set's high-water mark rises over one inference.

    The high-water mark (VmHWM) is reset to the current resident set through /proc/self/clear_refs after the
    set-up, so imports and unpickling do not count; ru_maxrss cannot be used here because a spawned process
    inherits its parent's ru_maxrss across exec.
    """
    sensor = SensorSpec.from_dict(payload["sensor"])
    builder = SampleBuilder(sensor, num_sweeps=payload["num_sweeps"], future_steps=FUTURE_STEPS, map_channels=True)
    network = build_rv_network(payload["model"], payload["fusion"], builder, payload["seed"]).eval()
    pipeline = StagedPipeline(network, payload["scene"], builder, payload["index"], payload["postprocess"],
                              torch.device("cpu"))
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")
    before = _status_mib("VmRSS")
    pipeline.run()
    return _status_mib("VmHWM") - before


CPU_MEMORY_METHOD = (
    "CPU: rise of the resident set's high-water mark (/proc/self/status VmHWM, reset via /proc/self/clear_refs) "
    "over the first inference in a fresh process"
)


def peak_memory_mib(pipeline: StagedPipeline, settings: BenchSettings) -> tuple[float | None, str]:
    """(MiB or None where it cannot be measured, method) of one inference of ``pipeline``."""
    if settings.device.type == "cuda":
        torch.cuda.synchronize(settings.device)
        torch.cuda.reset_peak_memory_stats(settings.device)
        baseline = torch.cuda.memory_allocated(settings.device)
        pipeline.run()
        peak = torch.cuda.max_memory_allocated(settings.device) - baseline
        return peak / 2**20, "CUDA: torch.cuda.max_memory_allocated above the allocation before the frame"
    if not (os.path.exists("/proc/self/clear_refs") and os.path.exists("/proc/self/status")):
        return None, "CPU: not measured (needs Linux /proc/self/status and /proc/self/clear_refs)"
    payload = {
        "sensor": pipeline.builder.sensor.to_dict(), "num_sweeps": settings.num_sweeps, "model": settings.model,
        "fusion": settings.fusion, "seed": settings.seed, "scene": pipeline.scene, "index": pipeline.index,
        "postprocess": pipeline.postprocess,
    }  # fmt: skip
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        mib = pool.submit(_cpu_peak_memory_child, payload).result()
    return mib, CPU_MEMORY_METHOD


@torch.no_grad()
def _folded_forward(pipeline: StagedPipeline, batch: Any, settings: BenchSettings) -> dict[str, Any]:
    """Network forward with and without BatchNorm folded into the convolutions, timed in turn."""
    network = pipeline.network
    folded = fold_batchnorm(network)
    plain_out, folded_out = network(batch), folded(batch)
    difference = max(float((getattr(plain_out, f) - getattr(folded_out, f)).abs().max())
                     for f in ("logits", "log_dims", "displacement", "rotation", "log_scale"))  # fmt: skip
    plain_s, folded_s = [], []
    for _ in range(settings.warmup):
        network(batch), folded(batch)
    for _ in range(settings.runs):
        plain_s += time_calls(lambda: network(batch), 1, 0, settings.device)
        folded_s += time_calls(lambda: folded(batch), 1, 0, settings.device)
    return {"forward_ms": _ms(plain_s), "forward_folded_ms": _ms(folded_s),
            "folded_max_abs_difference": difference}  # fmt: skip


def _range_image_vs_numpy(pipeline: StagedPipeline, settings: BenchSettings) -> dict[str, Any]:
    """build_range_image of the current sweep against the numpy lexsort reference, timed in turn."""
    sweep = pipeline.scene.sweeps[pipeline.index]
    sensor = pipeline.builder.sensor
    ours = build_range_image(sweep.points, sensor)
    # float32 rounding of the two formula sets moves the odd point across a pixel border or flips a range tie
    differing = int((ours.point_index.numpy() != numpy_range_image(sweep.points, sensor)).sum())
    ours_s, numpy_s = [], []
    for _ in range(settings.warmup):
        build_range_image(sweep.points, sensor), numpy_range_image(sweep.points, sensor)
    for _ in range(max(settings.runs, 5)):
        ours_s += time_calls(lambda: build_range_image(sweep.points, sensor), 1, 0, torch.device("cpu"))
        numpy_s += time_calls(lambda: numpy_range_image(sweep.points, sensor), 1, 0, torch.device("cpu"))
    return {"points": int(len(sweep.points)), "build_ms": _ms(ours_s), "numpy_lexsort_ms": _ms(numpy_s),
            "ratio": _ms(ours_s) / _ms(numpy_s), "differing_pixels": differing,
            "filled_pixels": int(ours.valid.sum())}  # fmt: skip


def latency_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    results = {}
    for sensor in settings.sensors:
        log(f"latency: {sensor.name}")
        pipeline = _pipeline_for(sensor, settings, frames=1)
        for _ in range(settings.warmup):
            pipeline.run()
        per_run = [pipeline.run() for _ in range(settings.runs)]
        state: dict[str, Any] = {}
        pipeline.run(state)
        stages_ms = {name: _ms([run[name] for run in per_run]) for name in pipeline.stage_names}
        end_to_end_ms = _ms([sum(run.values()) for run in per_run])
        flops = pipeline.count_flops()
        network_stages = [n for n in pipeline.stage_names if n not in ("range_images", "decode")]
        network_ms = _ms([sum(run[n] for n in network_stages) for run in per_run])
        network_flops = sum(flops[n] for n in network_stages)
        memory, method = peak_memory_mib(pipeline, settings)
        folded = _folded_forward(pipeline, state["batch"], settings)
        range_image = _range_image_vs_numpy(pipeline, settings)
        results[sensor.name] = {
            "shape": [sensor.height, sensor.width],
            "num_sweeps": settings.num_sweeps,
            "runs": settings.runs,
            "stages_ms": stages_ms,
            "end_to_end_ms": end_to_end_ms,
            "network_ms": network_ms,
            "gflop": {name: flops[name] / 1e9 for name in pipeline.stage_names},
            "network_gflop": network_flops / 1e9,
            "gflops_per_s": {
                name: flops[name] / 1e9 / (stages_ms[name] / 1000.0) for name in pipeline.stage_names if flops[name]
            },
            "network_gflops_per_s": network_flops / 1e9 / (network_ms / 1000.0),
            "peak_memory_mib": memory,
            "peak_memory_method": method,
            "range_images_per_sweep_ms": stages_ms["range_images"] / settings.num_sweeps,
            "range_image": range_image,
            **folded,
            "detections": int(state["detections"][0]["boxes"].shape[0]),
        }
    return results


# ------------------------------------------------------------------------------------------ streaming
@torch.no_grad()
def streaming_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    results = {}
    for sensor in settings.sensors:
        log(f"streaming: {sensor.name}")
        frames = settings.warmup + settings.runs
        scene, builder = simulate_inputs(sensor, settings.num_sweeps, frames, settings.seed)
        network = build_rv_network(settings.model, settings.fusion, builder, settings.seed).eval().to(settings.device)
        predictor = StreamingPredictor(network, sensor, settings.num_sweeps, builder.channel_names)
        for index in range(settings.num_sweeps - 1):
            predictor.step(sweep_input_from_scene(scene, index, builder))
        timings: dict[str, list[float]] = {"one_image": [], "streaming": [], "all_images": [], "full": []}

        def timed(name: str, fn: Callable[[], Any], record: bool) -> Any:
            start = time.perf_counter()
            value = fn()
            _synchronize(settings.device)
            if record:
                timings[name].append(time.perf_counter() - start)
            return value

        for frame, index in enumerate(range(settings.num_sweeps - 1, len(scene.sweeps))):
            record = frame >= settings.warmup
            sweep = timed("one_image", lambda: sweep_input_from_scene(scene, index, builder), record)
            timed("streaming", lambda: predictor.step(sweep), record)
            batch = timed("all_images", lambda: batch_from_sweeps(
                [sweep_input_from_scene(scene, index - s, builder) for s in range(settings.num_sweeps)],
                settings.num_sweeps, builder.channel_names, settings.device), record)
            timed("full", lambda: network(batch), record)
        streaming_ms, full_ms = _ms(timings["streaming"]), _ms(timings["full"])
        streaming_total = [a + b for a, b in zip(timings["one_image"], timings["streaming"])]
        full_total = [a + b for a, b in zip(timings["all_images"], timings["full"])]
        results[sensor.name] = {
            "mode": predictor.mode,
            "frames": settings.runs,
            "streaming_ms": streaming_ms,
            "full_ms": full_ms,
            "speedup": full_ms / streaming_ms,
            "streaming_with_range_images_ms": _ms(streaming_total),
            "full_with_range_images_ms": _ms(full_total),
            "speedup_with_range_images": _ms(full_total) / _ms(streaming_total),
        }
    return results


# ------------------------------------------------------------------------------------------ training
def default_data_config(settings: BenchSettings) -> dict[str, Any]:
    """configs/data/sim_small.yaml with a smaller simulated train split in ``settings.data_cache``."""
    config = _load("data", "sim_small")
    config["source"]["cache_dir"] = str(settings.data_cache)
    config["source"]["num_scenes"] = {"train": settings.data_scenes, "val": 1, "test": 1}
    config["source"]["sim"] = {**(config["source"].get("sim") or {}), "num_sweeps": settings.data_sweeps}
    if settings.loader_workers is not None:
        config["num_workers"] = settings.loader_workers
    if settings.data_sensor is not None:
        config["sensor"] = settings.data_sensor.to_dict()
    return OmegaConf.to_container(OmegaConf.create(config), resolve=True)


def _loader_throughput(data_config: dict[str, Any], settings: BenchSettings) -> tuple[float, Any, Any]:
    """(samples/s of the train loader after its first batch, its first batch, the data module)."""
    from lfplatform.data.datamodule import LaserFlowDataModule

    datamodule = LaserFlowDataModule.from_config(data_config)
    loader = datamodule.train_dataloader()
    iterator = iter(loader)
    first = next(iterator)  # worker start-up is not timed
    samples = 0
    start = time.perf_counter()
    for _ in range(settings.loader_batches):
        try:
            batch = next(iterator)
        except StopIteration:
            iterator = iter(loader)
            batch = next(iterator)
        samples += batch.batch_size
    seconds = time.perf_counter() - start
    del iterator, loader  # stop the workers before anything else is timed
    return samples / seconds, first, datamodule


# The in-tree switch back to the code paths before the speed work (issue 14): NCHW convolutions and OpenMP's
# own wait policy (lfplatform/__init__.py sets OMP_WAIT_POLICY=PASSIVE otherwise).
LEVERS_OFF = ("trainer.runtime.channels_last=false",)
LEVERS_OFF_ENV = {"LFPLATFORM_OMP_PASSIVE": "0"}
# name -> (Hydra overrides, environment) of the variants run on this checkout
TREE_VARIANTS: dict[str, tuple[tuple[str, ...], dict[str, str]]] = {
    "current": ((), {}),
    "levers_off": (LEVERS_OFF, LEVERS_OFF_ENV),
    "one_thread": (("trainer.runtime.intra_op_threads=1",), {}),
    "spinning_omp": ((), LEVERS_OFF_ENV),
    "nhwc_off": (LEVERS_OFF, {}),
    "loader_nice": (("trainer.runtime.loader_nice=10",), {}),
    "compile": (("trainer.runtime.compile=true",), {}),
}
TRAIN_VARIANTS = (*TREE_VARIANTS, "baseline")


def _data_overrides(settings: BenchSettings) -> list[str]:
    """Hydra overrides that point the default data config at the benchmark's simulated split."""
    overrides: list[str] = []
    if settings.loader_workers is not None:
        overrides.append(f"data.num_workers={settings.loader_workers}")
    if settings.data_sensor is not None:
        sensor = settings.data_sensor
        elevations = ",".join(repr(float(e)) for e in sensor.elevations_deg)
        overrides.append(f"data.sensor={{name:'{sensor.name}',elevations_deg:[{elevations}],width:{sensor.width},"
                         f"max_range:{float(sensor.max_range)}}}")  # fmt: skip
    return overrides


def run_train_probe(tree: Path, settings: BenchSettings, overrides: Sequence[str], out: Path,
                    env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Training throughput of the source tree ``tree`` (:mod:`lfplatform.bench.train_probe`), in a fresh process."""
    import subprocess

    command = [
        sys.executable, str(Path(__file__).with_name("train_probe.py")), "--tree", str(tree),
        "--steps", str(settings.train_warmup + settings.train_steps), "--warmup-steps", str(settings.train_warmup),
        "--cache", str(settings.data_cache.resolve()), "--scenes", str(settings.data_scenes),
        "--sweeps", str(settings.data_sweeps), "--seed", str(settings.seed), "--out", str(out),
    ]  # fmt: skip
    for override in [*_data_overrides(settings), *overrides]:
        command += ["--override", override]
    import lfplatform

    base = dict(os.environ)
    if lfplatform.OMP_WAIT_POLICY_SET:  # set by this process's import of lfplatform: the child decides anew
        base.pop("OMP_WAIT_POLICY", None)
    completed = subprocess.run(command, capture_output=True, text=True, env={**base, **(env or {})})
    if completed.returncode != 0:
        tail = (completed.stderr or completed.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"training probe of {tree} failed ({completed.returncode}): {tail[0]}")
    return json.loads(out.read_text())


def _train_step_flops(datamodule: Any, batch: Any, settings: BenchSettings) -> int:
    """FLOPs (convolutions and matmuls) of one forward + backward of the default config on ``batch``."""
    from lfplatform.losses import LaserFlowLoss
    from lfplatform.registry import CURRICULUM

    model = model_config("small")
    curriculum_options = _load("curriculum", "uncertainty")
    torch.manual_seed(settings.seed)
    network = build_network(
        _load("fusion", "proposed"), model["backbone"], _load("head", "vehicle"),
        in_channels=datamodule.in_channels, num_sweeps=datamodule.num_sweeps,
        num_time_steps=datamodule.time_steps, sensor=datamodule.sensor,
    ).train()  # fmt: skip
    curriculum = CURRICULUM.get(curriculum_options.pop("name"))(num_time_steps=datamodule.time_steps,
                                                                 **curriculum_options)  # fmt: skip
    classes = network.classes
    lookup = torch.tensor([classes.index(n) if n in classes else 0 for n in CLASS_NAMES])
    with FlopCounterMode(display=False) as counter:
        losses = LaserFlowLoss(**model["loss"])(network(batch), batch, lookup[batch.cls], curriculum)
        losses["total"].backward()
    return int(counter.get_total_flops())


def training_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    log("training: simulating the loader's scenes (cached in %s)" % settings.data_cache)
    data_config = default_data_config(settings)
    uncached_sps, first_batch, datamodule = _loader_throughput({**data_config, "cache_sweeps": 0}, settings)
    cached_sps, _, _ = _loader_throughput(data_config, settings)
    step_flops = _train_step_flops(datamodule, first_batch, settings)

    this_tree = Path(__file__).resolve().parents[3]
    variants: dict[str, tuple[Path, tuple[str, ...], dict[str, str]]] = {"current": (this_tree, (), {})}
    for name in settings.train_variants:
        if name in TREE_VARIANTS:
            variants[name] = (this_tree, *TREE_VARIANTS[name])
        elif name == "baseline" and settings.baseline is not None:
            variants[name] = (settings.baseline, (), {})
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in variants}
    errors: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="lfbench-probe-") as folder:
        for round_index in range(settings.train_rounds):  # interleaved: every round runs every variant once
            for name, (tree, overrides, env) in variants.items():
                if name in errors:
                    continue
                log(f"training: round {round_index + 1}/{settings.train_rounds}, {name} ({tree})")
                try:
                    runs[name].append(run_train_probe(tree, settings, overrides, Path(folder) / f"{name}.json", env))
                except RuntimeError as error:  # e.g. torch.compile without a working compiler: a result, not a crash
                    errors[name] = str(error)
    rows = {}
    for name, results in runs.items():
        if not results:
            continue
        per_round = [r["samples_per_s"] for r in results]
        tree, overrides, env = variants[name]
        rows[name] = {
            "tree": str(tree), "overrides": list(overrides), "env": env, "samples_per_s": statistics.median(per_round),
            "per_round_samples_per_s": per_round, "seconds_per_step": statistics.median(r["seconds_per_step"]
                                                                                      for r in results),
            "torch_threads": results[0]["torch_threads"], "runtime": results[0]["runtime"],
            "omp_wait_policy": results[0].get("omp_wait_policy"),
        }  # fmt: skip
    current = rows["current"]["samples_per_s"]
    for name, row in rows.items():  # current / variant, per round (the rounds ran back to back)
        ratios = [a / b for a, b in zip(rows["current"]["per_round_samples_per_s"], row["per_round_samples_per_s"])]
        row["current_over_this"] = statistics.median(ratios)
        row["per_round_current_over_this"] = ratios
    matmul = matmul_gflops(torch.device("cpu") if settings.device.type == "cpu" else settings.device)
    step_gflops = step_flops / 1e9 * current / datamodule.batch_size
    return {
        "data_config": "sim_small",
        "sensor": datamodule.sensor.name,
        "batch_size": datamodule.batch_size,
        "num_workers": datamodule.num_workers,
        "train_scenes": settings.data_scenes,
        "sweeps_per_scene": settings.data_sweeps,
        "train_steps": settings.train_steps,
        "train_warmup_steps": settings.train_warmup,
        "train_rounds": settings.train_rounds,
        "loader_batches": settings.loader_batches,
        "variants": rows,
        "variant_errors": errors,
        "train_samples_per_s": current,
        "train_step_gflop": step_flops / 1e9,
        "train_step_gflops_per_s": step_gflops,
        "matmul_gflops_per_s": matmul["gflops_per_s"],
        "train_step_matmul_share": step_gflops / matmul["gflops_per_s"],
        "loader_samples_per_s": uncached_sps,
        "loader_samples_per_s_with_image_cache": cached_sps,
        "image_cache_sweeps": int(data_config["cache_sweeps"]),
        "loader_to_train_ratio": uncached_sps / current,
        "target_ratio": 2.0,
        "meets_target": bool(uncached_sps >= 2.0 * current),
    }


# ------------------------------------------------------------------------------------------ end to end
def _timed_fit(steps: int, settings: BenchSettings, folder: Path) -> float:
    """Wall seconds of ``lfplatform fit trainer.max_steps=steps`` on the benchmark's data, in a fresh process."""
    import subprocess

    overrides = [
        f"trainer.max_steps={steps}", f"output_root={folder}", f"run_name=fit{steps}", "logger=csv",
        f"seed={settings.seed}", f"data.source.cache_dir={settings.data_cache.resolve()}",
        f"data.source.num_scenes={{train: {settings.data_scenes}, val: 1, test: 1}}",
        f"data.source.sim.num_sweeps={settings.data_sweeps}", *_data_overrides(settings),
    ]  # fmt: skip
    command = [sys.executable, "-c", "import sys; from lfplatform.cli import main; main(sys.argv[1:])", "fit",
               *overrides]  # fmt: skip
    start = time.perf_counter()
    completed = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if completed.returncode != 0:
        tail = (completed.stderr or completed.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"lfplatform fit trainer.max_steps={steps} failed ({completed.returncode}): {tail[0]}")
    return seconds


def fit_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    """``lfplatform fit`` itself at two step counts; samples/s from the difference (start-up and the final
    validation cancel). The training probe of this checkout runs right before and right after, so that the
    two figures it is checked against see the same load."""
    low, high = settings.fit_steps
    this_tree = Path(__file__).resolve().parents[3]
    with tempfile.TemporaryDirectory(prefix="lfbench-fit-") as folder:
        log("fit: training probe before the fits")
        before = run_train_probe(this_tree, settings, (), Path(folder) / "before.json")["samples_per_s"]
        log(f"fit: lfplatform fit at {low} and {high} steps")
        seconds = {low: _timed_fit(low, settings, Path(folder)), high: _timed_fit(high, settings, Path(folder))}
        log("fit: training probe after the fits")
        after = run_train_probe(this_tree, settings, (), Path(folder) / "after.json")["samples_per_s"]
    batch_size = int(compose_config().data.batch_size)
    samples_per_s = (high - low) * batch_size / (seconds[high] - seconds[low])
    probe = statistics.mean([before, after])
    return {"steps": [low, high], "seconds": [seconds[low], seconds[high]], "batch_size": batch_size,
            "samples_per_s": samples_per_s, "probe_samples_per_s": [before, after],
            "probe_over_fit": probe / samples_per_s}  # fmt: skip


# ------------------------------------------------------------------------------------------ compute
def matmul_gflops(device: torch.device, runs: int = 5) -> dict[str, Any]:
    """fp32 GFLOP/s of a large square matmul (TF32 off) on ``device``."""
    size = 8192 if device.type == "cuda" else 2048
    previous_tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        a = torch.randn(size, size, device=device)
        b = torch.randn(size, size, device=device)
        seconds = time_calls(lambda: a @ b, runs, 1, device)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous_tf32
    return {"size": size, "runs": runs, "gflops_per_s": 2.0 * size**3 / statistics.median(seconds) / 1e9}


# ------------------------------------------------------------------------------------------ cuda variants
@torch.no_grad()
def cuda_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    if settings.device.type != "cuda":
        return {"skipped": "no CUDA device: the bf16 autocast and torch.compile variants need one"}
    results: dict[str, Any] = {"device_name": torch.cuda.get_device_name(settings.device)}
    for sensor in settings.sensors:
        log(f"cuda variants: {sensor.name}")
        pipeline = _pipeline_for(sensor, settings, frames=1)
        state: dict[str, Any] = {}
        pipeline.run(state)
        batch, network = state["batch"], pipeline.network
        entry: dict[str, Any] = {
            "fp32_ms": _ms(time_calls(lambda: network(batch), settings.runs, settings.warmup, settings.device))
        }

        def bf16() -> Any:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return network(batch)

        entry["bf16_autocast_ms"] = _ms(time_calls(bf16, settings.runs, settings.warmup, settings.device))
        try:
            compiled = torch.compile(network)
            start = time.perf_counter()
            compiled(batch)
            _synchronize(settings.device)
            entry["compile_time_s"] = time.perf_counter() - start
            entry["compile_ms"] = _ms(
                time_calls(lambda: compiled(batch), settings.runs, settings.warmup, settings.device)
            )
        except Exception as error:  # a compiler failure is a result of the benchmark, not a crash of it
            entry["compile_error"] = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        results[sensor.name] = entry
    return results


# ------------------------------------------------------------------------------------------ range scaling
def _within_range(scene: Scene, range_m: float) -> Scene:
    """The scene with every point farther than ``range_m`` horizontally from its sensor dropped."""
    sweeps = []
    for sweep in scene.sweeps:
        keep = np.hypot(sweep.points[:, 0], sweep.points[:, 1]) <= range_m
        sweeps.append(dataclasses.replace(
            sweep, points=sweep.points[keep], ring=None if sweep.ring is None else sweep.ring[keep],
            time=sweep.time[keep], fields={name: values[keep] for name, values in sweep.fields.items()},
        ))  # fmt: skip
    return dataclasses.replace(scene, sweeps=sweeps, labels=None)


def _available_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


@torch.no_grad()
def scaling_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    sensor = settings.scaling_sensor
    scene, builder = simulate_inputs(sensor, settings.num_sweeps, 1, settings.seed)
    device = settings.device
    network = build_rv_network(settings.model, settings.fusion, builder, settings.seed).eval().to(device)
    backbone = model_config(settings.model)["backbone"]
    torch.manual_seed(settings.seed)
    bev_network = BEVNet(
        settings.num_sweeps, builder.time_steps, settings.bev_height_slices, channels=backbone["channels"],
        num_stages=backbone["num_stages"], blocks_per_stage=backbone["blocks_per_stage"],
    ).eval().to(device)  # fmt: skip
    index = len(scene.sweeps) - 1
    coarse = settings.bev_resolution > 0.2 + 1e-9
    rows: list[dict[str, Any]] = []
    measurements: list[tuple[dict[str, Any], dict[str, Callable[[], Any]]]] = []
    for range_m in settings.ranges:
        limited = _within_range(scene, range_m)
        sweeps = [sweep_input_from_scene(limited, index - s, builder) for s in range(settings.num_sweeps)]
        grid = BEVGrid(range_m, settings.bev_resolution, height_slices=settings.bev_height_slices,
                       stride=bev_network.total_stride)  # fmt: skip
        points = [torch.from_numpy(limited.sweeps[index - s].points).to(device) for s in range(settings.num_sweeps)]
        poses = batch_from_sweeps(sweeps, settings.num_sweeps, builder.channel_names, device).sweep_to_current[0]

        def range_view(limited: Scene = limited) -> Any:
            images = [sweep_input_from_scene(limited, index - s, builder) for s in range(settings.num_sweeps)]
            return network(batch_from_sweeps(images, settings.num_sweeps, builder.channel_names, device))

        def birds_eye_view(points: list[torch.Tensor] = points, poses: torch.Tensor = poses,
                           grid: BEVGrid = grid) -> Any:  # fmt: skip
            return bev_network(voxelize_sweeps(points, poses, grid))

        row: dict[str, Any] = {
            "range_m": range_m,
            "rv_points": int(sum(len(limited.sweeps[index - s]) for s in range(settings.num_sweeps))),
            "bev_cells": [grid.cells, grid.cells],
        }
        # widest activations: a skip map, the upsampled map and their concatenation at full resolution
        needed = grid.cells**2 * backbone["channels"] * 4 * 8
        calls = {"rv": range_view}
        if needed > 0.6 * _available_bytes(device):
            row["bev_skipped"] = f"needs about {needed / 2**30:.1f} GiB, more than this machine has free"
        else:
            calls["bev"] = birds_eye_view
        rows.append(row)
        measurements.append((row, calls))
    for row, calls in measurements:
        log(f"scaling: {row['range_m']:g} m")
        for name, call in calls.items():
            # the RV input has the same size at every range: the first range's warm-up serves them all
            warmup = 1 if name == "bev" or row is rows[0] else 0
            row[f"{name}_ms"] = _ms(time_calls(call, settings.scaling_runs, warmup, device))
    first = rows[0]
    for row in rows:
        row["rv_ratio"] = row["rv_ms"] / first["rv_ms"]
        if "bev_ms" in row and "bev_ms" in first:
            row["bev_ratio"] = row["bev_ms"] / first["bev_ms"]
    return {
        "sensor": sensor.name,
        "shape": [sensor.height, sensor.width],
        "model": settings.model,
        "forward_only": True,
        "measures": "RV: S+1 range images + network forward; BEV: voxelisation + network forward; no decoding",
        "bev_resolution_m": settings.bev_resolution,
        "bev_resolution_coarse": coarse,
        "bev_height_slices": settings.bev_height_slices,
        "bev_backbone": backbone,
        "runs": settings.scaling_runs,
        "rows": rows,
    }


# ------------------------------------------------------------------------------------------ report
def _fmt(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _row(*cells: Any) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def _latency_markdown(latency: Mapping[str, Any], compute: Mapping[str, Any] | None) -> list[str]:
    names = list(latency)
    stages = list(latency[names[0]]["stages_ms"])
    shapes = [f"{n} ({latency[n]['shape'][0]}x{latency[n]['shape'][1]})" for n in names]
    lines = ["## Latency per stage (ms)", "", _row("stage", *shapes), "|---|" + "---:|" * len(names)]
    lines += [_row(stage, *(_fmt(latency[n]["stages_ms"][stage]) for n in names)) for stage in stages]
    lines += [
        _row("**end to end**", *(f"**{_fmt(latency[n]['end_to_end_ms'])}**" for n in names)),
        _row("network (fusion to heads)", *(_fmt(latency[n]["network_ms"]) for n in names)),
        _row("peak memory (MiB)", *(_fmt(latency[n]["peak_memory_mib"]) for n in names)),
        _row("detections (decode input: ground-truth classes)", *(latency[n]["detections"] for n in names)),
        _row("range image per sweep (of the S+1 in range_images)",
             *(_fmt(latency[n]["range_images_per_sweep_ms"]) for n in names)),
        _row("network forward", *(_fmt(latency[n]["forward_ms"]) for n in names)),
        _row("network forward, BatchNorm folded", *(_fmt(latency[n]["forward_folded_ms"]) for n in names)),
        _row("folded - unfolded outputs, max abs", *(f"{latency[n]['folded_max_abs_difference']:.1e}" for n in names)),
        "",
        f"Peak memory: {latency[names[0]]['peak_memory_method']}.",
        "",
        "## FLOPs and achieved throughput",
        "",
        _row("stage", *(f"{n} {unit}" for n in names for unit in ("GFLOP", "GFLOP/s", "% of matmul",
                                                                     "% of time"))),
        "|---|" + "---:|" * (4 * len(names)),
    ]
    reference = compute["gflops_per_s"] if compute else None

    def share(rate: float | None) -> str:
        return f"{100 * rate / reference:.0f}%" if rate is not None and reference else "-"

    for stage in stages:
        cells = []
        for n in names:
            rate = latency[n]["gflops_per_s"].get(stage)
            time_share = f"{100 * latency[n]['stages_ms'][stage] / latency[n]['end_to_end_ms']:.0f}%"
            cells += [_fmt(latency[n]["gflop"][stage], 2), _fmt(rate), share(rate), time_share]
        lines.append(_row(stage, *cells))
    totals = []
    for n in names:
        totals += [_fmt(latency[n]["network_gflop"], 2), _fmt(latency[n]["network_gflops_per_s"]),
                   share(latency[n]["network_gflops_per_s"]),
                   f"{100 * latency[n]['network_ms'] / latency[n]['end_to_end_ms']:.0f}%"]  # fmt: skip
    lines.append(_row("**network**", *totals))
    lines += ["", _row("sensor", "points", "build_range_image (ms)", "numpy lexsort reference (ms)", "ratio",
                       "target", "pixels differing / filled"), "|---|---:|---:|---:|---:|---|---:|"]  # fmt: skip
    for n in names:
        r = latency[n]["range_image"]
        lines.append(_row(n, r["points"], _fmt(r["build_ms"]), _fmt(r["numpy_lexsort_ms"]), f"{r['ratio']:.2f}x",
                          "<= 1.2x: " + ("met" if r["ratio"] <= 1.2 else "NOT met"),
                          f"{r['differing_pixels']} / {r['filled_pixels']}"))
    if compute:
        shares = ", ".join(
            f"{n} {100 * latency[n]['network_gflops_per_s'] / compute['gflops_per_s']:.0f}%" for n in names
        )
        lines += ["", f"Large fp32 matmul ({compute['size']}x{compute['size']}) on the same device: "
                  f"{_fmt(compute['gflops_per_s'])} GFLOP/s; the network reaches {shares} of it."]  # fmt: skip
    return lines + [""]


def _streaming_markdown(streaming: Mapping[str, Any]) -> list[str]:
    lines = [
        "## Streaming (cached feature maps) vs full recompute",
        "",
        _row("sensor", "mode", "full (ms)", "streaming (ms)", "speed-up", "full + S+1 range images (ms)",
             "streaming + 1 range image (ms)", "speed-up"),
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for name, row in streaming.items():
        lines.append(_row(
            name, row["mode"], _fmt(row["full_ms"]), _fmt(row["streaming_ms"]), f"{_fmt(row['speedup'], 2)}x",
            _fmt(row["full_with_range_images_ms"]), _fmt(row["streaming_with_range_images_ms"]),
            f"{_fmt(row['speedup_with_range_images'], 2)}x",
        ))  # fmt: skip
    return lines + [""]


VARIANT_LABELS = {
    "current": "this checkout, as configured",
    "levers_off": "this checkout, speed levers off (%s, LFPLATFORM_OMP_PASSIVE=0)" % " ".join(LEVERS_OFF),
    "nhwc_off": "this checkout, %s" % " ".join(LEVERS_OFF),
    "spinning_omp": "this checkout, LFPLATFORM_OMP_PASSIVE=0 (OpenMP's default wait policy)",
    "one_thread": "this checkout, trainer.runtime.intra_op_threads=1",
    "loader_nice": "this checkout, trainer.runtime.loader_nice=10",
    "compile": "this checkout, trainer.runtime.compile=true",
    "baseline": "baseline checkout",
}


def _training_markdown(training: Mapping[str, Any]) -> list[str]:
    target = "met" if training["meets_target"] else "NOT met"
    lines = [
        "## Training throughput (default config, `lfplatform fit`'s loop)",
        "",
        _row("variant", "samples/s", "s per step", "per round (samples/s)", "current / this", "torch threads"),
        "|---|---:|---:|---|---:|---:|",
    ]
    for name, row in training["variants"].items():
        label = VARIANT_LABELS.get(name, name) + (f": `{row['tree']}`" if name == "baseline" else "")
        lines.append(_row(label, _fmt(row["samples_per_s"], 2), _fmt(row["seconds_per_step"], 2),
                          ", ".join(_fmt(v, 2) for v in row["per_round_samples_per_s"]),
                          f"{_fmt(row['current_over_this'], 2)}x", row["torch_threads"]))  # fmt: skip
    for name, error in training.get("variant_errors", {}).items():
        lines.append(_row(VARIANT_LABELS.get(name, name), "failed", "-", error, "-", "-"))
    lines += [
        "",
        f"Each run is a fresh process running `lightning.Trainer.fit` as `lfplatform fit` does (loader workers, "
        f"gradient clipping, scheduler, callbacks, CSV logging; no validation): {training['train_steps']} timed "
        f"optimiser steps after {training['train_warmup_steps']} untimed ones; {training['train_rounds']} rounds, "
        "each running every variant once in turn, median reported; *current / this* is the median of the "
        "per-round ratios. "
        f"A training step (forward + backward, batch {training['batch_size']}) is {_fmt(training['train_step_gflop'], 1)} "
        f"GFLOP: {_fmt(training['train_step_gflops_per_s'], 1)} GFLOP/s at the current rate, "
        f"{100 * training['train_step_matmul_share']:.0f}% of this run's {_fmt(training['matmul_gflops_per_s'])} "
        "GFLOP/s fp32 matmul.",
        "",
        _row("training (samples/s)", "loader, no image cache (samples/s)", "loader / training", "target",
             f"loader, {training['image_cache_sweeps']}-image cache (samples/s)"),
        "|---:|---:|---:|---|---:|",
        _row(_fmt(training["train_samples_per_s"], 2), _fmt(training["loader_samples_per_s"], 2),
             f"{_fmt(training['loader_to_train_ratio'], 2)}x", f">= 2x: {target}",
             _fmt(training["loader_samples_per_s_with_image_cache"], 2)),
        "",
        f"Data `{training['data_config']}` ({training['sensor']}), batch {training['batch_size']}, "
        f"{training['num_workers']} loader workers, {training['train_scenes']} scenes of "
        f"{training['sweeps_per_scene']} sweeps; {training['loader_batches']} loader batches. The ratio uses the "
        "loader without the range-image cache: the default train split (24 scenes x 50 sweeps) is far larger "
        "than the cache, which holds all of this small split.",
        "",
    ]  # fmt: skip
    return lines


def _fit_markdown(fit: Mapping[str, Any], training: Mapping[str, Any] | None) -> list[str]:
    low, high = fit["steps"]
    before, after = fit["probe_samples_per_s"]
    lines = [
        "## End to end: `lfplatform fit`",
        "",
        f"`lfplatform fit trainer.max_steps={low}` took {_fmt(fit['seconds'][0])} s and `max_steps={high}` "
        f"{_fmt(fit['seconds'][1])} s: **{_fmt(fit['samples_per_s'], 2)} samples/s** over the {high - low} steps in "
        f"between (batch {fit['batch_size']}; start-up and the final validation cancel). The training probe "
        f"(the training section's `current` variant) right before and after: {_fmt(before, 2)} and "
        f"{_fmt(after, 2)} samples/s, their mean {fit['probe_over_fit']:.2f}x the fit figure.",
    ]
    if training:
        lines[-1] += f" The training section's own figure: {_fmt(training['train_samples_per_s'], 2)} samples/s."
    return lines + [""]


def _cuda_markdown(cuda: Mapping[str, Any]) -> list[str]:
    lines = ["## CUDA variants (network forward)", ""]
    if "skipped" in cuda:
        return lines + [f"Skipped: {cuda['skipped']}.", ""]
    lines += [f"Device: {cuda['device_name']}.", "",
              _row("sensor", "fp32 (ms)", "bf16 autocast (ms)", "torch.compile fp32 (ms)", "compile time (s)"),
              "|---|---:|---:|---:|---:|"]  # fmt: skip
    for name, row in cuda.items():
        if name != "device_name":
            compiled = _fmt(row["compile_ms"]) if "compile_ms" in row else row.get("compile_error", "-")
            lines.append(_row(name, _fmt(row["fp32_ms"]), _fmt(row["bf16_autocast_ms"]), compiled,
                              _fmt(row.get("compile_time_s"))))  # fmt: skip
    return lines + [""]


def _scaling_markdown(scaling: Mapping[str, Any]) -> list[str]:
    first = f"{scaling['rows'][0]['range_m']:g} m"
    backbone = scaling["bev_backbone"]
    coarse = " (coarse: the standard 0.2 m grid has (res / 0.2)^2 times more cells)" if scaling[
        "bev_resolution_coarse"] else ""
    lines = [
        "## Range scaling: range view vs BEV (forward cost only)",
        "",
        f"Sensor {scaling['sensor']} ({scaling['shape'][0]}x{scaling['shape'][1]}); BEV grid side = 2 x range at "
        f"{scaling['bev_resolution_m']:g} m cells{coarse}, {scaling['bev_height_slices']} height slices per sweep; "
        f"both backbones `{scaling['model']}` ({backbone['channels']} channels, {backbone['num_stages']} stages, "
        f"{backbone['blocks_per_stage']} blocks per stage). {scaling['measures']}. Median of {scaling['runs']} runs.",
        "",
        _row("range (m)", "RV points", "RV (ms)", f"RV / {first}", "BEV grid", "BEV (ms)", f"BEV / {first}"),
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in scaling["rows"]:
        bev = _fmt(row["bev_ms"]) if "bev_ms" in row else f"skipped ({row['bev_skipped']})"
        bev_ratio = f"{_fmt(row['bev_ratio'], 2)}x" if "bev_ratio" in row else "-"
        lines.append(_row(f"{row['range_m']:g}", row["rv_points"], _fmt(row["rv_ms"]), f"{_fmt(row['rv_ratio'], 2)}x",
                          f"{row['bev_cells'][0]}x{row['bev_cells'][1]}", bev, bev_ratio))  # fmt: skip
    return lines + [""]


def to_markdown(results: Mapping[str, Any]) -> str:
    """The report tables of a bench.json dict."""
    machine, settings = results["machine"], results["settings"]
    lines = [
        "# lfplatform bench",
        "",
        f"`{results['command']}`",
        "",
        f"Device: {machine['device']} ({machine['device_name']}), {machine['cpu_count']} CPU cores, "
        f"{machine['torch_threads']} torch threads, torch {machine['torch_version']}. Model `{settings['model']}`, "
        f"fusion `{settings['fusion']}`, {settings['num_sweeps']} sweeps, batch 1, median of {settings['runs']} "
        f"runs after {settings['warmup']} warm-up.",
        "",
    ]
    compute = results.get("compute")
    if results.get("latency"):
        lines += _latency_markdown(results["latency"], compute)
    elif compute:
        size = compute["size"]
        lines += [f"Large fp32 matmul ({size}x{size}): {_fmt(compute['gflops_per_s'])} GFLOP/s.", ""]
    for name, render in (("streaming", _streaming_markdown), ("training", _training_markdown),
                         ("cuda", _cuda_markdown), ("scaling", _scaling_markdown)):  # fmt: skip
        if results.get(name):
            lines += render(results[name])
    if results.get("fit"):
        lines += _fit_markdown(results["fit"], results.get("training"))
    return "\n".join(lines)


def machine_info(device: torch.device) -> dict[str, Any]:
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
    else:
        name = platform.processor() or platform.machine()
    return {
        "device": device.type,
        "device_name": name,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
    }


def run_benchmark(settings: BenchSettings, command: str, log: Callable[[str], None]) -> dict[str, Any]:
    """Every selected section; the bench.json dict."""
    results: dict[str, Any] = {
        "command": command,
        "machine": machine_info(settings.device),
        "settings": {
            "sensors": [s.name for s in settings.sensors], "num_sweeps": settings.num_sweeps, "runs": settings.runs,
            "warmup": settings.warmup, "quick": settings.quick, "model": settings.model, "fusion": settings.fusion,
            "sections": list(settings.sections), "seed": settings.seed,
        },
    }  # fmt: skip
    started = time.perf_counter()
    sections: dict[str, Callable[[BenchSettings, Callable[[str], None]], Any]] = {
        "latency": latency_section,
        "streaming": streaming_section,
        "training": training_section,
        "compute": lambda s, _: matmul_gflops(s.device),
        "cuda": cuda_section,
        "scaling": scaling_section,
        "fit": fit_section,
    }
    for name in SECTIONS:
        if name in settings.sections:
            results[name] = sections[name](settings, log)
    results["wall_time_s"] = time.perf_counter() - started
    return results


def main(argv: list[str]) -> int:
    """``lfplatform bench [options]``; returns the exit code (2 for a bad option)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_request:  # --help, or argparse's own usage error (already printed)
        return int(exit_request.code or 0)
    try:
        settings = resolve_settings(args)
    except (BenchConfigError, ValueError) as error:
        print(f"lfplatform bench: error: {error}", file=sys.stderr)
        return 2

    def log(message: str) -> None:
        print(f"[bench] {message}", file=sys.stderr, flush=True)

    results = run_benchmark(settings, "lfplatform bench " + " ".join(argv), log)
    settings.out.mkdir(parents=True, exist_ok=True)
    markdown = to_markdown(results)
    for name, text in (("bench.json", json.dumps(results, indent=1)), ("bench.md", markdown + "\n")):
        with tempfile.NamedTemporaryFile("w", dir=settings.out, prefix=f".{name}.", delete=False) as stream:
            stream.write(text)
        os.replace(stream.name, settings.out / name)
    print(markdown)
    return 0
