"""Section ``latency``: per-stage and end-to-end latency, FLOPs, peak memory, the network forward's variants
(memory format, BatchNorm folded, bf16 autocast) and the range-image build against a numpy reference."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch

from lfplatform.bench.memory import peak_memory_mib
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.pipeline import StagedPipeline, pipeline_for
from lfplatform.bench.reference import numpy_range_image
from lfplatform.bench.timing import matmul_call, median_ms, time_in_turn
from lfplatform.data.range_image import build_range_image
from lfplatform.model.fold import fold_batchnorm
from lfplatform.model.runtime import memory_format_of, set_memory_format

HEAD_FIELDS = ("logits", "log_dims", "displacement", "rotation", "log_scale")


def bf16_support(device: torch.device) -> str | None:
    """None where ``device`` runs bf16 convolutions natively, else why not (a CPU needs AVX512-BF16 or AMX)."""
    if device.type == "cuda":
        return None if torch.cuda.is_bf16_supported() else "this CUDA device has no bf16 support"
    if torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return None
    return "this CPU has no native bf16 (oneDNN reports no AVX512-BF16 / AMX support)"


def _max_abs_difference(a: Any, b: Any) -> float:
    fields = HEAD_FIELDS + (("moving_logit",) if getattr(a, "moving_logit", None) is not None else ())
    return max(float((getattr(a, f).float() - getattr(b, f).float()).abs().max()) for f in fields)


@torch.no_grad()
def forward_variants(pipeline: StagedPipeline, batch: Any, settings: BenchSettings) -> dict[str, Any]:
    """The network forward as built (the shipped memory format), in the other memory format, with BatchNorm
    folded into the convolutions and under bf16 autocast (where the device supports bf16), timed in turn with
    the reference fp32 matmul (TF32 is off by default)."""
    network, device = pipeline.network, settings.device
    shipped_nhwc = memory_format_of(network) == torch.channels_last
    other_format = set_memory_format(copy.deepcopy(network), not shipped_nhwc)
    folded = fold_batchnorm(network)

    def bf16() -> Any:
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return network(batch)

    calls = {"forward_ms": lambda: network(batch), "forward_other_format_ms": lambda: other_format(batch),
             "forward_folded_ms": lambda: folded(batch)}  # fmt: skip
    no_bf16 = bf16_support(device)
    if no_bf16 is None:
        calls["forward_bf16_autocast_ms"] = bf16
    # the reference rate, measured in the same turns: on a shared machine a matmul timed at another moment
    # sees another load, and the forward's share of it would be a ratio of two different machines
    calls["matmul_ms"], matmul_flops = matmul_call(device)
    reference = network(batch)
    result: dict[str, Any] = {
        "memory_format": "channels_last" if shipped_nhwc else "contiguous",
        "other_format": "contiguous" if shipped_nhwc else "channels_last",
        "folded_max_abs_difference": _max_abs_difference(reference, folded(batch)),
        "other_format_max_abs_difference": _max_abs_difference(reference, other_format(batch)),
        **time_in_turn(calls, settings.runs, settings.warmup, device),
    }
    result["matmul_in_turn_gflops_per_s"] = matmul_flops / 1e9 / (result.pop("matmul_ms") / 1000.0)
    if no_bf16 is None:
        result["bf16_max_abs_difference"] = _max_abs_difference(reference, bf16())
        result["bf16_speedup"] = result["forward_ms"] / result["forward_bf16_autocast_ms"]
    else:
        result["bf16_skipped"] = no_bf16
    return result


def _range_image_vs_numpy(pipeline: StagedPipeline, settings: BenchSettings) -> dict[str, Any]:
    """build_range_image of the current sweep against the numpy lexsort reference, timed in turn."""
    sweep = pipeline.scene.sweeps[pipeline.index]
    sensor = pipeline.builder.sensor
    ours = build_range_image(sweep.points, sensor)
    # float32 rounding of the two formula sets moves the odd point across a pixel border or flips a range tie
    differing = int((ours.point_index.numpy() != numpy_range_image(sweep.points, sensor)).sum())
    ms = time_in_turn({"build_ms": lambda: build_range_image(sweep.points, sensor),
                       "numpy_lexsort_ms": lambda: numpy_range_image(sweep.points, sensor)},
                      max(settings.runs, 5), settings.warmup, torch.device("cpu"))  # fmt: skip
    return {"points": int(len(sweep.points)), **ms, "ratio": ms["build_ms"] / ms["numpy_lexsort_ms"],
            "differing_pixels": differing,
            "filled_pixels": int(ours.valid.sum())}  # fmt: skip


def latency_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    results = {}
    for sensor in settings.sensors:
        log(f"latency: {sensor.name}")
        pipeline = pipeline_for(sensor, settings, frames=1)
        for _ in range(settings.warmup):
            pipeline.run()
        per_run = [pipeline.run() for _ in range(settings.runs)]
        state: dict[str, Any] = {}
        pipeline.run(state)
        stages_ms = {name: median_ms([run[name] for run in per_run]) for name in pipeline.stage_names}
        end_to_end_ms = median_ms([sum(run.values()) for run in per_run])
        flops = pipeline.count_flops()
        network_stages = [n for n in pipeline.stage_names if n not in ("range_images", "decode")]
        network_ms = median_ms([sum(run[n] for n in network_stages) for run in per_run])
        network_flops = sum(flops[n] for n in network_stages)
        memory, method = peak_memory_mib(pipeline, settings)
        forward = forward_variants(pipeline, state["batch"], settings)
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
            **forward,
            "forward_gflops_per_s": network_flops / 1e9 / (forward["forward_ms"] / 1000.0),
            "forward_matmul_share": network_flops / 1e9 / (forward["forward_ms"] / 1000.0)
            / forward["matmul_in_turn_gflops_per_s"],
            "forward_folded_matmul_share": network_flops / 1e9 / (forward["forward_folded_ms"] / 1000.0)
            / forward["matmul_in_turn_gflops_per_s"],
            "detections": int(state["detections"][0]["boxes"].shape[0]),
        }
    return results

