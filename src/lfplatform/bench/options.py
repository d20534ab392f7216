"""Options of ``lfplatform bench``: the argument parser and the resolved settings every section reads."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from lfplatform.bench.variants import BF16, LEVERS_OFF, NO_RANGE_CHANGE, TRAIN_VARIANTS
from lfplatform.data.sensor import SENSOR_PRESETS, SensorSpec
from lfplatform.errors import UserError

SECTIONS = ("latency", "streaming", "training", "compute", "cuda", "scaling", "fit")
DEFAULT_SECTIONS = SECTIONS[:-1]  # fit (two real `lfplatform fit` runs) only when asked for
FUSIONS = ("proposed", "late", "early")
# --quick replaces the defaults of the options it names (explicit options still win)
FULL_DEFAULTS = {
    "model": "paper", "runs": 20, "warmup": 3, "scaling_runs": 5,
    "train_steps": 20, "train_warmup": 5, "train_rounds": 3, "loader_batches": 40, "data_scenes": 4,
    "data_sweeps": 40,
}  # fmt: skip
QUICK_DEFAULTS = {
    "model": "small", "runs": 5, "warmup": 1, "scaling_runs": 3,
    "train_steps": 8, "train_warmup": 2, "train_rounds": 2, "loader_batches": 10, "data_scenes": 3,
    "data_sweeps": 24,
}  # fmt: skip


class BenchConfigError(UserError, ValueError):
    """A benchmark option is malformed or out of range; the message names it and the fix."""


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
        help="short run that fits a small CPU machine: the small model, fewer runs, fewer training steps and "
             "loader batches (each can still be set explicitly)")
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
    add("--bev-resolution", type=float, default=0.2,
        help="BEV cell size in metres; cells coarser than the standard 0.2 m are flagged (default: 0.2)")
    add("--bev-fallback-resolution", type=float, default=0.8,
        help="BEV cell size of a range whose --bev-resolution grid would not fit in free memory (used only when "
             "coarser than --bev-resolution), flagged in the "
             "table (default: 0.8)")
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
             "levers off: %s), passive_omp (LFPLATFORM_OMP_PASSIVE=1: OpenMP threads sleep at barriers), "
             "one_thread (trainer.runtime.intra_op_threads=1), loader_nice (trainer.runtime.loader_nice=10), "
             "compile (trainer.runtime.compile=true), bf16 (%s), no_range_change (%s: what the fusion's range-change "
             "channels cost), baseline (the checkout given by --baseline) "
             "(default: current,levers_off,baseline)"
             % (" ".join(LEVERS_OFF), " ".join(BF16), " ".join(NO_RANGE_CHANGE)))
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
    bev_fallback_resolution: float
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
    resolution, fallback = args.bev_resolution, args.bev_fallback_resolution
    if not resolution > 0 or not fallback > 0 or args.bev_height_slices < 1:
        raise BenchConfigError("--bev-resolution and --bev-fallback-resolution must be > 0 and "
                               "--bev-height-slices >= 1")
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
        ranges=_positive_list(args.ranges, "--ranges"), bev_resolution=args.bev_resolution,
        bev_fallback_resolution=args.bev_fallback_resolution,
        bev_height_slices=args.bev_height_slices, scaling_sensor=scaling_sensor, scaling_runs=value["scaling_runs"],
        train_steps=value["train_steps"], train_warmup=value["train_warmup"], train_rounds=value["train_rounds"],
        train_variants=variants, baseline=baseline, fit_steps=fit_steps,
        loader_batches=value["loader_batches"], loader_workers=args.loader_workers,
        data_sensor=parse_sensor(args.data_sensor) if args.data_sensor else None,
        data_scenes=value["data_scenes"], data_sweeps=value["data_sweeps"],
        data_cache=Path(args.data_cache).expanduser() if args.data_cache else out / "data_cache",
        device=device, seed=args.seed,
    )  # fmt: skip

