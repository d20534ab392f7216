"""The markdown report of a ``bench.json`` dict: one table per section."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lfplatform.bench.variants import VARIANT_LABELS


def fmt(value: Any, digits: int = 1) -> str:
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
    lines += [_row(stage, *(fmt(latency[n]["stages_ms"][stage]) for n in names)) for stage in stages]
    lines += [
        _row("**end to end**", *(f"**{fmt(latency[n]['end_to_end_ms'])}**" for n in names)),
        _row("network (fusion to heads)", *(fmt(latency[n]["network_ms"]) for n in names)),
        _row("peak memory (MiB)", *(fmt(latency[n]["peak_memory_mib"]) for n in names)),
        _row("detections (decode input: ground-truth classes)", *(latency[n]["detections"] for n in names)),
        _row("range image per sweep (of the S+1 in range_images)",
             *(fmt(latency[n]["range_images_per_sweep_ms"]) for n in names)),
        _row(f"network forward ({latency[names[0]]['memory_format']}, as shipped)",
             *(fmt(latency[n]["forward_ms"]) for n in names)),
        _row(f"network forward, {latency[names[0]]['other_format']}",
             *(fmt(latency[n]["forward_other_format_ms"]) for n in names)),
        _row("network forward, BatchNorm folded", *(fmt(latency[n]["forward_folded_ms"]) for n in names)),
        _row("folded - unfolded outputs, max abs", *(f"{latency[n]['folded_max_abs_difference']:.1e}" for n in names)),
        _row("network forward, bf16 autocast", *(fmt(latency[n].get("forward_bf16_autocast_ms")) for n in names)),
        _row("fp32 / bf16 autocast", *(f"{fmt(latency[n]['bf16_speedup'], 2)}x" if "bf16_speedup" in latency[n]
                                       else "-" for n in names)),
        _row("bf16 - fp32 outputs, max abs", *(f"{latency[n]['bf16_max_abs_difference']:.1e}"
                                               if "bf16_max_abs_difference" in latency[n] else "-" for n in names)),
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
            cells += [fmt(latency[n]["gflop"][stage], 2), fmt(rate), share(rate), time_share]
        lines.append(_row(stage, *cells))
    totals = []
    for n in names:
        totals += [fmt(latency[n]["network_gflop"], 2), fmt(latency[n]["network_gflops_per_s"]),
                   share(latency[n]["network_gflops_per_s"]),
                   f"{100 * latency[n]['network_ms'] / latency[n]['end_to_end_ms']:.0f}%"]  # fmt: skip
    lines.append(_row("**network**", *totals))
    lines += ["", _row("sensor", "points", "build_range_image (ms)", "numpy lexsort reference (ms)", "ratio",
                       "target", "pixels differing / filled"), "|---|---:|---:|---:|---:|---|---:|"]  # fmt: skip
    for n in names:
        r = latency[n]["range_image"]
        lines.append(_row(n, r["points"], fmt(r["build_ms"]), fmt(r["numpy_lexsort_ms"]), f"{r['ratio']:.2f}x",
                          "<= 1.2x: " + ("met" if r["ratio"] <= 1.2 else "NOT met"),
                          f"{r['differing_pixels']} / {r['filled_pixels']}"))
    skipped = {latency[n]["bf16_skipped"] for n in names if "bf16_skipped" in latency[n]}
    if skipped:
        lines += ["", f"bf16 autocast not measured: {'; '.join(sorted(skipped))}."]
    if compute:
        reference = compute["gflops_per_s"]
        staged = ", ".join(f"{n} {100 * latency[n]['network_gflops_per_s'] / reference:.0f}%" for n in names)
        lines += ["", f"Large fp32 matmul ({compute['size']}x{compute['size']}) on the same device: "
                  f"{fmt(reference)} GFLOP/s (the compute section); the network reaches, stage by stage, {staged} "
                  "of it."]  # fmt: skip
    whole = ", ".join(f"{n} {fmt(latency[n]['forward_gflops_per_s'])} GFLOP/s against "
                      f"{fmt(latency[n]['matmul_in_turn_gflops_per_s'])}, "
                      f"{100 * latency[n]['forward_matmul_share']:.0f}%" for n in names)  # fmt: skip
    folded = ", ".join(f"{n} {100 * latency[n]['forward_folded_matmul_share']:.0f}%" for n in names)
    lines += ["", f"Network forward (one call, the *network forward* row) against the fp32 matmul timed in the same "
              f"turns: {whole}; with BatchNorm folded (the same FLOPs): {folded} (target >= 50%)."]  # fmt: skip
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
            name, row["mode"], fmt(row["full_ms"]), fmt(row["streaming_ms"]), f"{fmt(row['speedup'], 2)}x",
            fmt(row["full_with_range_images_ms"]), fmt(row["streaming_with_range_images_ms"]),
            f"{fmt(row['speedup_with_range_images'], 2)}x",
        ))  # fmt: skip
    return lines + [""]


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
        lines.append(_row(label, fmt(row["samples_per_s"], 2), fmt(row["seconds_per_step"], 2),
                          ", ".join(fmt(v, 2) for v in row["per_round_samples_per_s"]),
                          f"{fmt(row['current_over_this'], 2)}x", row["torch_threads"]))  # fmt: skip
    for name, error in training.get("variant_errors", {}).items():
        lines.append(_row(VARIANT_LABELS.get(name, name), "failed", "-", error, "-", "-"))
    lines += [
        "",
        f"Each run is a fresh process running `lightning.Trainer.fit` as `lfplatform fit` does (loader workers, "
        f"gradient clipping, scheduler, callbacks, CSV logging; no validation): {training['train_steps']} timed "
        f"optimiser steps after {training['train_warmup_steps']} untimed ones; {training['train_rounds']} rounds, "
        "each running every variant once in turn, median reported; *current / this* is the median of the "
        "per-round ratios. "
        f"A training step (forward + backward, batch {training['batch_size']}) is {fmt(training['train_step_gflop'], 1)} "
        f"GFLOP: {fmt(training['train_step_gflops_per_s'], 1)} GFLOP/s at the current rate, "
        f"{100 * training['train_step_matmul_share']:.0f}% of this run's {fmt(training['matmul_gflops_per_s'])} "
        "GFLOP/s fp32 matmul.",
        "",
        _row("training (samples/s)", "loader, no image cache (samples/s)", "loader / training", "target",
             f"loader, {training['image_cache_sweeps']}-image cache (samples/s)"),
        "|---:|---:|---:|---|---:|",
        _row(fmt(training["train_samples_per_s"], 2), fmt(training["loader_samples_per_s"], 2),
             f"{fmt(training['loader_to_train_ratio'], 2)}x", f">= 2x: {target}",
             fmt(training["loader_samples_per_s_with_image_cache"], 2)),
        "",
        f"Data `{training['data_config']}` ({training['sensor']}), batch {training['batch_size']}, "
        f"{training['num_workers']} loader workers, {training['train_scenes']} scenes of "
        f"{training['sweeps_per_scene']} sweeps; {training['loader_batches']} loader batches. The ratio uses the "
        "loader without the range-image cache: the default train split (24 scenes x 50 sweeps) is far larger "
        "than the cache, which holds all of this small split.",
        "",
    ]  # fmt: skip
    collate, pinning = training.get("collate"), training.get("pinned_memory")
    if collate:
        lines += [
            f"Collate (`SampleCollator`, batch {collate['batch_size']}): {fmt(collate['collate_ms'], 2)} ms per batch "
            f"against {fmt(collate['build_batch_ms'])} ms to build its samples ({100 * collate['collate_share']:.1f}% "
            f"of a batch's loader work, {100 * collate['train_step_share']:.2f}% of a training step).", ""]  # fmt: skip
    if pinning:
        if "skipped" in pinning:
            lines += [f"Pinned memory: not measured: {pinning['skipped']}.", ""]
        else:
            lines += [
                f"Pinned memory (one batch to the device): pageable copy {fmt(pinning['pageable_copy_ms'], 2)} ms, "
                f"pinning {fmt(pinning['pin_ms'], 2)} ms, pinned asynchronous copy "
                f"{fmt(pinning['pinned_copy_ms'], 2)} ms ({fmt(pinning['pinned_speedup'], 2)}x).", ""]  # fmt: skip
    return lines


def _fit_markdown(fit: Mapping[str, Any], training: Mapping[str, Any] | None) -> list[str]:
    low, high = fit["steps"]
    before, after = fit["probe_samples_per_s"]
    lines = [
        "## End to end: `lfplatform fit`",
        "",
        f"`lfplatform fit trainer.max_steps={low}` took {fmt(fit['seconds'][0])} s and `max_steps={high}` "
        f"{fmt(fit['seconds'][1])} s: **{fmt(fit['samples_per_s'], 2)} samples/s** over the {high - low} steps in "
        f"between (batch {fit['batch_size']}; start-up and the final validation cancel). The training probe "
        f"(the training section's `current` variant) right before and after: {fmt(before, 2)} and "
        f"{fmt(after, 2)} samples/s, their mean {fit['probe_over_fit']:.2f}x the fit figure.",
    ]
    if training:
        lines[-1] += f" The training section's own figure: {fmt(training['train_samples_per_s'], 2)} samples/s."
    return lines + [""]


def _cuda_markdown(cuda: Mapping[str, Any]) -> list[str]:
    lines = ["## CUDA variants (network forward)", ""]
    if "skipped" in cuda:
        return lines + [f"Skipped: {cuda['skipped']}.", ""]
    lines += [f"Device: {cuda['device_name']}.", "",
              _row("sensor", "end to end, fp32 (ms)", "paper (ms)", "forward fp32 (ms)", "forward bf16 autocast (ms)",
                   "forward torch.compile fp32 (ms)", "compile time (s)"),
              "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for name, row in cuda.items():
        if isinstance(row, dict):
            compiled = fmt(row["compile_ms"]) if "compile_ms" in row else row.get("compile_error", "-")
            lines.append(_row(name, fmt(row.get("end_to_end_ms")), fmt(cuda.get("paper_end_to_end_ms")),
                              fmt(row["fp32_ms"]), fmt(row["bf16_autocast_ms"]), compiled,
                              fmt(row.get("compile_time_s"))))  # fmt: skip
    lines += ["", "The paper's 60 ms is LaserFlow end to end on a GPU (64 x 2048, 5 sweeps); compare the hdl64e row "
              "with `--model paper` (the default without --quick)."]  # fmt: skip
    return lines + [""]


def _scaling_markdown(scaling: Mapping[str, Any]) -> list[str]:
    first = f"{scaling['rows'][0]['range_m']:g} m"
    backbone = scaling["bev_backbone"]
    lines = [
        "## Range scaling: range view vs BEV (forward cost only)",
        "",
        f"Sensor {scaling['sensor']} ({scaling['shape'][0]}x{scaling['shape'][1]}); BEV grid side = 2 x range at "
        f"{scaling['bev_resolution_m']:g} m cells (where that does not fit in free memory: "
        f"{scaling['bev_fallback_resolution_m']:g} m, flagged *coarse*), {scaling['bev_height_slices']} height slices "
        f"per sweep; both backbones `{scaling['model']}` ({backbone['channels']} channels, {backbone['num_stages']} "
        f"stages, {backbone['blocks_per_stage']} blocks per stage). {scaling['measures']}. Median of "
        f"{scaling['runs']} runs.",
        "",
        _row("range (m)", "RV points", "RV (ms)", f"RV / {first}", "BEV cell (m)", "BEV grid", "BEV (ms)",
             f"BEV / {first}", "BEV / RV"),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]  # fmt: skip
    for row in scaling["rows"]:
        bev = fmt(row["bev_ms"]) if "bev_ms" in row else f"skipped ({row['bev_skipped']})"
        bev_ratio = f"{fmt(row['bev_ratio'], 2)}x" if "bev_ratio" in row else "-"
        bev_over_rv = f"{fmt(row['bev_over_rv'], 2)}x" if "bev_over_rv" in row else "-"
        cell = f"{row['bev_resolution_m']:g}" + (" (coarse)" if row["bev_coarse"] else "")
        lines.append(_row(f"{row['range_m']:g}", row["rv_points"], fmt(row["rv_ms"]), f"{fmt(row['rv_ratio'], 2)}x",
                          cell, f"{row['bev_cells'][0]}x{row['bev_cells'][1]}", bev, bev_ratio,
                          bev_over_rv))  # fmt: skip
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
        lines += [f"Large fp32 matmul ({size}x{size}): {fmt(compute['gflops_per_s'])} GFLOP/s.", ""]
    for name, render in (("streaming", _streaming_markdown), ("training", _training_markdown),
                         ("cuda", _cuda_markdown), ("scaling", _scaling_markdown)):  # fmt: skip
        if results.get(name):
            lines += render(results[name])
    if results.get("fit"):
        lines += _fit_markdown(results["fit"], results.get("training"))
    return "\n".join(lines)
