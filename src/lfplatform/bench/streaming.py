"""Section ``streaming``: :class:`~lfplatform.inference.StreamingPredictor` against a full recompute over the same
frames, network only and with range-image building (1 new sweep against S+1)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

from lfplatform.bench.options import BenchSettings
from lfplatform.bench.pipeline import inference_network, simulate_inputs
from lfplatform.bench.timing import median_ms, synchronize
from lfplatform.inference.streaming import StreamingPredictor, batch_from_sweeps, sweep_input_from_scene


@torch.no_grad()
def streaming_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    results = {}
    for sensor in settings.sensors:
        log(f"streaming: {sensor.name}")
        frames = settings.warmup + settings.runs
        scene, builder = simulate_inputs(sensor, settings.num_sweeps, frames, settings.seed)
        network = inference_network(settings.model, settings.fusion, builder, settings.seed).to(settings.device)
        predictor = StreamingPredictor(network, sensor, settings.num_sweeps, builder.channel_names)
        for index in range(settings.num_sweeps - 1):
            predictor.step(sweep_input_from_scene(scene, index, builder))
        timings: dict[str, list[float]] = {"one_image": [], "streaming": [], "all_images": [], "full": []}

        def timed(name: str, fn: Callable[[], Any], record: bool) -> Any:
            start = time.perf_counter()
            value = fn()
            synchronize(settings.device)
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
        streaming_ms, full_ms = median_ms(timings["streaming"]), median_ms(timings["full"])
        streaming_total = [a + b for a, b in zip(timings["one_image"], timings["streaming"])]
        full_total = [a + b for a, b in zip(timings["all_images"], timings["full"])]
        results[sensor.name] = {
            "mode": predictor.mode,
            "frames": settings.runs,
            "streaming_ms": streaming_ms,
            "full_ms": full_ms,
            "speedup": full_ms / streaming_ms,
            "streaming_with_range_images_ms": median_ms(streaming_total),
            "full_with_range_images_ms": median_ms(full_total),
            "speedup_with_range_images": median_ms(full_total) / median_ms(streaming_total),
        }
    return results

