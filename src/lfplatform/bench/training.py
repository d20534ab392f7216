"""Section ``training``: samples/s of the default config trained the way ``lfplatform fit`` trains
(:mod:`lfplatform.bench.train_probe` in a fresh process per run), its variants in turn, against the loader."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import OmegaConf
from torch.utils.flop_counter import FlopCounterMode

from lfplatform.bench.configs import compose_config
from lfplatform.bench.loader import collate_share, default_data_config, loader_throughput, pinned_transfer
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.timing import matmul_gflops
from lfplatform.bench.variants import TREE_VARIANTS
from lfplatform.data.structures import CLASS_NAMES
from lfplatform.model.network import build_network

THIS_TREE = Path(__file__).resolve().parents[3]  # the checkout this module belongs to


def data_overrides(settings: BenchSettings) -> list[str]:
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
    command = [
        sys.executable, str(Path(__file__).with_name("train_probe.py")), "--tree", str(tree),
        "--steps", str(settings.train_warmup + settings.train_steps), "--warmup-steps", str(settings.train_warmup),
        "--cache", str(settings.data_cache.resolve()), "--scenes", str(settings.data_scenes),
        "--sweeps", str(settings.data_sweeps), "--seed", str(settings.seed), "--out", str(out),
    ]  # fmt: skip
    for override in [*data_overrides(settings), *overrides]:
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


def train_step_flops(datamodule: Any, batch: Any, settings: BenchSettings) -> int:
    """FLOPs (convolutions and matmuls) of one forward + backward of the default config on ``batch``."""
    from lfplatform.losses import LaserFlowLoss
    from lfplatform.registry import CURRICULUM

    cfg = compose_config(["fusion=proposed", "head=vehicle", "curriculum=uncertainty"])
    model = OmegaConf.to_container(cfg.model, resolve=True)
    curriculum_options = OmegaConf.to_container(cfg.curriculum, resolve=True)
    torch.manual_seed(settings.seed)
    network = build_network(
        OmegaConf.to_container(cfg.fusion, resolve=True), model["backbone"],
        OmegaConf.to_container(cfg.head, resolve=True),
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
    uncached_sps, first_batch, datamodule = loader_throughput({**data_config, "cache_sweeps": 0}, settings)
    cached_sps, _, _ = loader_throughput(data_config, settings)
    collate = collate_share(datamodule, settings)
    pinning = pinned_transfer(first_batch, settings.device, max(settings.runs, 3))
    step_flops = train_step_flops(datamodule, first_batch, settings)

    variants: dict[str, tuple[Path, tuple[str, ...], dict[str, str]]] = {"current": (THIS_TREE, (), {})}
    for name in settings.train_variants:
        if name in TREE_VARIANTS:
            variants[name] = (THIS_TREE, *TREE_VARIANTS[name])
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
    if "current" not in rows:
        raise RuntimeError(f"the training probe of this checkout failed: {errors.get('current', 'no result')}")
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
        "collate": {**collate, "train_step_share": collate["collate_ms"] / 1000.0 * current / collate["batch_size"]},
        "pinned_memory": pinning,
        "target_ratio": 2.0,
        "meets_target": bool(uncached_sps >= 2.0 * current),
    }

