"""The training section's data side: the default config's train loader throughput, the collate step's share of
a batch, and what pinned memory does to the host-to-device copy (a CUDA matter; skipped on CPU)."""

from __future__ import annotations

import time
from typing import Any

import torch

from lfplatform.bench.configs import composed
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.timing import time_in_turn


def default_data_config(settings: BenchSettings) -> dict[str, Any]:
    """The default data config (sim_small) with a smaller simulated train split in ``settings.data_cache``."""
    config = composed("data")
    config["source"]["cache_dir"] = str(settings.data_cache)
    config["source"]["num_scenes"] = {"train": settings.data_scenes, "val": 1, "test": 1}
    config["source"]["sim"] = {**(config["source"].get("sim") or {}), "num_sweeps": settings.data_sweeps}
    if settings.loader_workers is not None:
        config["num_workers"] = settings.loader_workers
    if settings.data_sensor is not None:
        config["sensor"] = settings.data_sensor.to_dict()
    return config


def loader_throughput(data_config: dict[str, Any], settings: BenchSettings) -> tuple[float, Any, Any]:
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


def collate_share(datamodule: Any, settings: BenchSettings) -> dict[str, Any]:
    """Building one batch's samples against collating them (the loader's ``collate_fn``), in this process.

    The datamodule's loader should have no range-image cache, so that building is what a worker does for
    samples it has not seen."""
    loader = datamodule.train_dataloader()
    indices = range(min(datamodule.batch_size, len(loader.dataset)))
    samples = [loader.dataset[i] for i in indices]
    ms = time_in_turn({"build_ms": lambda: [loader.dataset[i] for i in indices],
                       "collate_ms": lambda: loader.collate_fn(samples)},
                      max(settings.runs, 3), 1, torch.device("cpu"))  # fmt: skip
    return {"batch_size": len(samples), "build_batch_ms": ms["build_ms"], "collate_ms": ms["collate_ms"],
            "collate_share": ms["collate_ms"] / (ms["build_ms"] + ms["collate_ms"])}  # fmt: skip


def pinned_transfer(batch: Any, device: torch.device, runs: int) -> dict[str, Any]:
    """A collated batch copied to ``device`` from pageable memory against pinning it first and copying it
    asynchronously (what the DataLoader's ``pin_memory`` does in its pinning thread), in turn."""
    if device.type != "cuda":
        return {"skipped": "pinned (page-locked) memory needs a CUDA device: torch refuses to pin without one, "
                           "and the data module pins only when CUDA is available"}  # fmt: skip
    pinned = batch.pin_memory()
    ms = time_in_turn({"pageable_copy_ms": lambda: batch.to(device),
                       "pin_ms": lambda: batch.pin_memory(),
                       "pinned_copy_ms": lambda: pinned.to(device, non_blocking=True)},
                      runs, 1, device)  # fmt: skip
    return {**ms, "pinned_speedup": ms["pageable_copy_ms"] / ms["pinned_copy_ms"]}
