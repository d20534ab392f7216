"""Benchmark statistics: what a data config's ground truth looks like, before any model is compared on it.

    python -m lfplatform.study.statistics data=simbench [--split train] [--scenes 16] [--stride 10] [--plot out.png]

For the vehicles of every ``stride``-th sample of the first ``scenes`` scenes of a split it reports (JSON on
stdout) the LiDAR points in the box at t = 0 (median, quartiles, the share in each difficulty level and a
histogram), their range, the share of samples whose scene still runs the full forecast horizon after them, and
the share of vehicles that move at least ``moving_threshold`` m over that horizon. The benchmark design in
docs/results.md was fixed from these numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

import numpy as np

from lfplatform.data.structures import CLASS_IDS, Scene

POINT_BINS = (1, 2, 6, 10, 20, 30, 50, 100, 200, 500, 10**9)


def scene_vehicle_rows(
    scene: Scene, sample_indices: Sequence[int], horizon_sweeps: int, moving_threshold: float
) -> dict[str, np.ndarray]:
    """Per labelled vehicle with >= 1 point at each sample: points (V,), range (V,) m, has_horizon (V,) bool (the
    track is labelled ``horizon_sweeps`` sweeps later) and moving (V,) bool (world displacement over the horizon
    >= ``moving_threshold``, False without a horizon). Also "sample_has_horizon" (S,) per sample."""
    rows: dict[str, list[np.ndarray]] = {"points": [], "range": [], "has_horizon": [], "moving": []}
    sample_has_horizon = []
    for index in sample_indices:
        labels = scene.labels[index]
        future_index = index + horizon_sweeps
        sample_has_horizon.append(future_index < len(scene.sweeps))
        vehicle = (labels.class_id == CLASS_IDS["vehicle"]) & (labels.num_points >= 1)
        centres = labels.boxes[vehicle, :3].astype(np.float64)
        rows["points"].append(labels.num_points[vehicle])
        rows["range"].append(np.linalg.norm(centres[:, :2], axis=1))
        has_horizon = np.zeros(int(vehicle.sum()), dtype=bool)
        moving = np.zeros_like(has_horizon)
        if future_index < len(scene.sweeps) and scene.labels[future_index] is not None:
            future = scene.labels[future_index]
            lookup = {int(t): k for k, t in enumerate(future.track_id)}
            rows_future = np.array([lookup.get(int(t), -1) for t in labels.track_id[vehicle]], dtype=np.int64)
            has_horizon = rows_future >= 0
            now_world = _to_world(centres, scene.sweeps[index].sensor_to_world)
            later = future.boxes[np.maximum(rows_future, 0), :3].astype(np.float64)
            later_world = _to_world(later, scene.sweeps[future_index].sensor_to_world)
            travelled = np.linalg.norm((later_world - now_world)[:, :2], axis=1)
            moving = has_horizon & (travelled >= moving_threshold)
        rows["has_horizon"].append(has_horizon)
        rows["moving"].append(moving)
    out = {name: np.concatenate(parts) if parts else np.zeros(0) for name, parts in rows.items()}
    out["sample_has_horizon"] = np.asarray(sample_has_horizon, dtype=bool)
    return out


def _to_world(points: np.ndarray, sensor_to_world: np.ndarray) -> np.ndarray:
    return points @ sensor_to_world[:3, :3].T + sensor_to_world[:3, 3]


def summarise(rows: dict[str, np.ndarray], levels: dict[str, int]) -> dict[str, Any]:
    """The JSON summary of :func:`scene_vehicle_rows` rows pooled over scenes."""
    points, ranges = rows["points"].astype(np.int64), rows["range"]
    summary: dict[str, Any] = {
        "samples": int(rows["sample_has_horizon"].size),
        "samples_with_full_horizon": float(rows["sample_has_horizon"].mean()) if rows["sample_has_horizon"].size else None,
        "vehicles": int(points.size),
        "points_median": float(np.median(points)) if points.size else None,
        "points_quartiles": [float(q) for q in np.percentile(points, [25, 75])] if points.size else None,
        "range_median_m": float(np.median(ranges)) if ranges.size else None,
        "points_histogram": {
            f"{lo}-{hi - 1}" if hi < 10**9 else f">={lo}": int(((points >= lo) & (points < hi)).sum())
            for lo, hi in zip(POINT_BINS[:-1], POINT_BINS[1:])
        },
    }
    for name, fewest in levels.items():
        member = points >= fewest
        summary[name] = {
            "share": float(member.mean()) if points.size else None,
            "points_median": float(np.median(points[member])) if member.any() else None,
            "range_median_m": float(np.median(ranges[member])) if member.any() else None,
            "with_horizon": int((member & rows["has_horizon"]).sum()),
            "moving_share_of_with_horizon": float(rows["moving"][member & rows["has_horizon"]].mean())
            if (member & rows["has_horizon"]).any() else None,
        }  # fmt: skip
    return summary


def plot_histogram(points: np.ndarray, path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    bins = np.unique(np.geomspace(1, max(int(points.max()), 2) + 1, 40).astype(int))
    ax.hist(points, bins=bins, color="#4477aa")
    ax.set_xscale("log")
    ax.axvline(5.5, color="k", ls="--", lw=1, label="LEVEL_1: > 5 points")
    level_1 = points[points > 5]
    if level_1.size:
        ax.axvline(float(np.median(level_1)), color="#cc6677", lw=1.5, label=f"LEVEL_1 median {np.median(level_1):.0f}")
    ax.set_xlabel("LiDAR points in the vehicle's box at t = 0")
    ax.set_ylabel("vehicles")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lfplatform.study.statistics", description=__doc__.split("\n")[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the lfplatform config, e.g. data=simbench")
    parser.add_argument("--split", default="train")
    parser.add_argument("--scenes", type=int, default=16, help="first N scenes of the split")
    parser.add_argument("--stride", type=int, default=10, help="every n-th sample of a scene")
    parser.add_argument("--horizon", type=float, default=3.0, help="forecast horizon, seconds")
    parser.add_argument("--moving-threshold", type=float, default=1.0, help="metres over the horizon")
    parser.add_argument("--plot", help="write the points histogram to this PNG")
    args = parser.parse_args(argv)

    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from lfplatform.data.datamodule import LaserFlowDataModule

    with initialize_config_module("lfplatform.configs", version_base=None):
        cfg = compose("lfplatform", overrides=list(args.overrides))
    datamodule = LaserFlowDataModule.from_config(OmegaConf.to_container(cfg.data, resolve=True))
    source, builder = datamodule.source, datamodule.builder
    horizon_sweeps = int(round(args.horizon * datamodule.sensor.rotation_hz))
    pooled: dict[str, list[np.ndarray]] = {}
    for path in source.scenes(args.split)[: args.scenes]:
        scene = source.load(path)
        rows = scene_vehicle_rows(scene, builder.sample_indices(scene)[:: args.stride], horizon_sweeps,
                                  args.moving_threshold)
        for name, value in rows.items():
            pooled.setdefault(name, []).append(value)
    rows = {name: np.concatenate(parts) for name, parts in pooled.items()}
    levels = {str(k): int(v) for k, v in (cfg.evaluation.get("levels") or {"all": 1}).items()}
    summary = {"data": OmegaConf.select(cfg, "data.sensor"), "split": args.split, **summarise(rows, levels)}
    if args.plot and rows["points"].size:
        plot_histogram(rows["points"], args.plot, f"{' '.join(args.overrides) or 'default data'}: {args.split} split")
    json.dump(summary, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
