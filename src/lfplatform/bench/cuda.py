"""Section ``cuda``: the network forward in fp32, under bf16 autocast and through ``torch.compile`` on a CUDA
device, and the staged end-to-end latency (fp32) beside the paper's 60 ms (skipped without CUDA)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

from lfplatform.bench.options import BenchSettings
from lfplatform.bench.pipeline import pipeline_for
from lfplatform.bench.timing import median_ms, synchronize, time_calls

PAPER_END_TO_END_MS = 60.0  # LaserFlow's reported end-to-end latency (paper Sec. IV, Runtime), 64 x 2048, 5 sweeps


@torch.no_grad()
def cuda_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    if settings.device.type != "cuda":
        return {"skipped": "no CUDA device: the bf16 autocast and torch.compile variants need one"}
    results: dict[str, Any] = {"device_name": torch.cuda.get_device_name(settings.device),
                               "paper_end_to_end_ms": PAPER_END_TO_END_MS}  # fmt: skip
    for sensor in settings.sensors:
        log(f"cuda variants: {sensor.name}")
        pipeline = pipeline_for(sensor, settings, frames=1)
        state: dict[str, Any] = {}
        pipeline.run(state)
        batch, network = state["batch"], pipeline.network
        for _ in range(settings.warmup):
            pipeline.run()
        entry: dict[str, Any] = {
            "shape": [sensor.height, sensor.width],
            "end_to_end_ms": median_ms([sum(pipeline.run().values()) for _ in range(settings.runs)]),
            "fp32_ms": median_ms(time_calls(lambda: network(batch), settings.runs, settings.warmup, settings.device)),
        }

        def bf16() -> Any:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return network(batch)

        entry["bf16_autocast_ms"] = median_ms(time_calls(bf16, settings.runs, settings.warmup, settings.device))
        try:
            compiled = torch.compile(network)
            start = time.perf_counter()
            compiled(batch)
            synchronize(settings.device)
            entry["compile_time_s"] = time.perf_counter() - start
            entry["compile_ms"] = median_ms(
                time_calls(lambda: compiled(batch), settings.runs, settings.warmup, settings.device)
            )
        except Exception as error:  # a compiler failure is a result of the benchmark, not a crash of it
            entry["compile_error"] = f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        results[sensor.name] = entry
    return results

