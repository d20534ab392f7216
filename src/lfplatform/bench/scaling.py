"""Section ``scaling``: forward cost of the range-view network and of a BEV network of the same depth and width
(:mod:`lfplatform.bench.bev`) at several ranges, as ratios to the first range and BEV / RV per range.

The BEV grid uses the standard 0.2 m cells (``--bev-resolution``); a range whose grid would not fit in free
memory falls back to ``--bev-fallback-resolution`` (0.8 m), flagged per row, and is skipped if that does not
fit either.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from lfplatform.bench.bev import BEVGrid, BEVNet, voxelize_sweeps
from lfplatform.bench.configs import model_config
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.pipeline import inference_network, simulate_inputs
from lfplatform.bench.timing import median_ms, time_calls
from lfplatform.data.structures import Scene
from lfplatform.inference.streaming import batch_from_sweeps, sweep_input_from_scene

STANDARD_BEV_RESOLUTION = 0.2  # metres per cell (FaF, PIXOR, the paper's BEV comparisons)


def bev_bytes(grid: BEVGrid, channels: int, num_sweeps: int) -> int:
    """Bytes of the forward's widest moment: the occupancy input plus a skip map, the upsampled map and their
    concatenation at full resolution (8 maps of ``channels`` float32 channels)."""
    return grid.cells**2 * 4 * (num_sweeps * grid.height_slices + 8 * channels)


def within_range(scene: Scene, range_m: float) -> Scene:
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
    network = inference_network(settings.model, settings.fusion, builder, settings.seed).to(device)
    backbone = model_config(settings.model)["backbone"]
    torch.manual_seed(settings.seed)
    bev_network = BEVNet(
        settings.num_sweeps, builder.time_steps, settings.bev_height_slices, channels=backbone["channels"],
        num_stages=backbone["num_stages"], blocks_per_stage=backbone["blocks_per_stage"],
    ).eval().to(device)  # fmt: skip
    index = len(scene.sweeps) - 1
    rows: list[dict[str, Any]] = []
    measurements: list[tuple[dict[str, Any], dict[str, Callable[[], Any]]]] = []
    for range_m in settings.ranges:
        limited = within_range(scene, range_m)
        sweeps = [sweep_input_from_scene(limited, index - s, builder) for s in range(settings.num_sweeps)]
        points = [torch.from_numpy(limited.sweeps[index - s].points).to(device) for s in range(settings.num_sweeps)]
        poses = batch_from_sweeps(sweeps, settings.num_sweeps, builder.channel_names, device).sweep_to_current[0]
        row: dict[str, Any] = {
            "range_m": range_m,
            "rv_points": int(sum(len(limited.sweeps[index - s]) for s in range(settings.num_sweeps))),
        }
        grid = None
        fallback = [settings.bev_fallback_resolution] if settings.bev_fallback_resolution > settings.bev_resolution else []
        for resolution in [settings.bev_resolution, *fallback]:
            candidate = BEVGrid(range_m, resolution, height_slices=settings.bev_height_slices,
                                stride=bev_network.total_stride)  # fmt: skip
            needed = bev_bytes(candidate, backbone["channels"], settings.num_sweeps)
            row.update(bev_resolution_m=resolution, bev_cells=[candidate.cells, candidate.cells],
                       bev_coarse=resolution > STANDARD_BEV_RESOLUTION + 1e-9, bev_needed_gib=needed / 2**30)
            if needed <= 0.6 * _available_bytes(device):
                grid = candidate
                break
        if resolution != settings.bev_resolution:
            row["bev_fallback"] = f"{settings.bev_resolution:g} m needs more memory than this machine has free"

        def range_view(limited: Scene = limited) -> Any:
            images = [sweep_input_from_scene(limited, index - s, builder) for s in range(settings.num_sweeps)]
            return network(batch_from_sweeps(images, settings.num_sweeps, builder.channel_names, device))

        def birds_eye_view(points: list[torch.Tensor] = points, poses: torch.Tensor = poses,
                           grid: BEVGrid | None = grid) -> Any:  # fmt: skip
            return bev_network(voxelize_sweeps(points, poses, grid))

        calls = {"rv": range_view}
        if grid is None:
            row["bev_skipped"] = f"needs about {row['bev_needed_gib']:.1f} GiB, more than this machine has free"
        else:
            calls["bev"] = birds_eye_view
        rows.append(row)
        measurements.append((row, calls))
    for row, calls in measurements:
        log(f"scaling: {row['range_m']:g} m")
        for name, call in calls.items():
            # the RV input has the same size at every range: the first range's warm-up serves them all
            warmup = 1 if name == "bev" or row is rows[0] else 0
            row[f"{name}_ms"] = median_ms(time_calls(call, settings.scaling_runs, warmup, device))
    first = rows[0]
    for row in rows:
        row["rv_ratio"] = row["rv_ms"] / first["rv_ms"]
        if "bev_ms" in row:
            row["bev_over_rv"] = row["bev_ms"] / row["rv_ms"]
            if "bev_ms" in first and row["bev_resolution_m"] == first["bev_resolution_m"]:  # like with like
                row["bev_ratio"] = row["bev_ms"] / first["bev_ms"]
    return {
        "sensor": sensor.name,
        "shape": [sensor.height, sensor.width],
        "model": settings.model,
        "forward_only": True,
        "measures": "RV: S+1 range images + network forward; BEV: voxelisation + network forward; no decoding",
        "bev_resolution_m": settings.bev_resolution,
        "bev_fallback_resolution_m": settings.bev_fallback_resolution,
        "bev_resolution_coarse": any(row["bev_coarse"] for row in rows),
        "bev_height_slices": settings.bev_height_slices,
        "bev_backbone": backbone,
        "runs": settings.scaling_runs,
        "rows": rows,
    }

