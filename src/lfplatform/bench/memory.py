"""Peak memory of one inference: CUDA's allocator peak, or on CPU the resident set's high-water mark."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from typing import Any

import torch

from lfplatform.bench.options import BenchSettings
from lfplatform.bench.pipeline import FUTURE_STEPS, StagedPipeline, inference_network
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec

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
    network = inference_network(payload["model"], payload["fusion"], builder, payload["seed"])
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


