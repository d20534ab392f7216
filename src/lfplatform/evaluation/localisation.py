"""Where a detector's AP at a strict IoU goes: found but misplaced, or not found, and for which objects.

    python -m lfplatform.evaluation.localisation CKPT [--split val] [--bandwidths 0.5,1,1.5,2]
        [--scores probability,localised] [--json F]

For one class and difficulty level (LEVEL_1: more than 5 points by default), over a split's frames:

- AP at IoU 0.3 / 0.5 / 0.7 with the reachable recall at each (the share of objects that have any detection at
  that IoU: an upper bound on AP however the detections are ranked);
- for every object, its best detection (highest IoU, not the matched one) and that detection's errors: centre
  distance (and its parts along and across the object's heading), heading modulo 180 degrees, signed length and
  width;
- the same, binned by LiDAR points in the box at t = 0, which separates sparse far objects from dense near ones;
- the t = 0 heading that each of the objects' pixels decodes, its error binned by the true heading relative to
  the pixel's ray (what the head predicts, modulo a half turn): end-on cars (0 degrees) against side-on ones (90);
- the t = 0 centre offset that each of the objects' pixels predicts (d^x_0, d^y_0: from the pixel's point to the
  box centre, radial and tangential to its ray), against the true offset, binned by points: the median error and
  the least-squares slope of the predicted on the true offset (1: each pixel knows where on the object it lies;
  0: every pixel predicts the same offset, and the cluster's centre is the visible points' centroid shifted by it);
- AP at the strictest IoU with one part of every detection (centre, heading, dimensions, or centre and heading)
  set to that of the object it overlaps most (IoU > 0.3): which error the strict-IoU AP is lost to, in AP points;
- optionally AP at the strictest IoU for other decoder settings, every combination of the mean-shift bandwidths
  and the ranking scores given (``model.postprocess.bandwidth`` / ``score``), the network run once.

It reads the checkpoint with ``weights_only=True`` and the split of the checkpoint's own data config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import torch

from lfplatform.decode.postprocess import SCORES
from lfplatform.geometry.boxes import rotation_2d
from lfplatform.geometry.iou import bev_iou
from lfplatform.metrics.ap import BEVAveragePrecision
from lfplatform.metrics.centre_offsets import object_pixels, offset_slope, pixel_centre_offsets

IOU_THRESHOLDS = (0.3, 0.5, 0.7)
ORACLE_PARTS = {"centre": (0, 1), "heading": (4,), "dims": (2, 3), "centre+heading": (0, 1, 4)}  # box columns
ORACLE_OVERLAP = 0.3
POINT_BINS = (6, 30, 100, 300)
RELATIVE_HEADING_BINS_DEG = (0, 15, 30, 45, 60, 75, 90)


def best_detection_errors(
    detections: Sequence[dict[str, torch.Tensor]], targets: Sequence[dict[str, torch.Tensor]], label: int, min_points: int
) -> dict[str, torch.Tensor]:
    """Each kept object's best detection of the same label, over all frames.

    Args:
        detections: per frame boxes (N, 5) (x, y, l, w, yaw), labels (N,).
        targets: per frame boxes (M, 5), labels (M,), num_points (M,) points in the box at t = 0.
        label: the class label id to look at.
        min_points: objects with fewer points are left out.

    Returns:
        (K,) float64 tensors over the K kept objects: iou (0 without any detection), centre (m), heading (radians,
        modulo pi, in [0, pi/2]), length and width (predicted - true, m; NaN without a detection), centre_along and
        centre_across (absolute centre error along and across the object's heading, m), points, range (m).
    """
    rows: list[torch.Tensor] = []
    for detection, target in zip(detections, targets):
        keep = (target["labels"] == label) & (target["num_points"] >= min_points)
        truth = target["boxes"][keep].to(torch.float64)
        if truth.shape[0] == 0:
            continue
        boxes = detection["boxes"][detection["labels"] == label].to(torch.float64)
        row = torch.full((truth.shape[0], 9), math.nan, dtype=torch.float64)
        row[:, 0] = 0.0
        row[:, 5] = target["num_points"][keep].to(torch.float64)
        row[:, 6] = torch.linalg.vector_norm(truth[:, :2], dim=1)
        if boxes.shape[0]:
            iou = bev_iou(boxes, truth)  # (N, M)
            best_iou, best = iou.max(dim=0)
            found = best_iou > 0
            nearest = boxes[best]
            heading = torch.remainder(nearest[:, 4] - truth[:, 4] + math.pi / 2, math.pi) - math.pi / 2
            offset = nearest[:, :2] - truth[:, :2]
            in_box_frame = (rotation_2d(truth[:, 4]).transpose(-1, -2) @ offset.unsqueeze(-1)).squeeze(-1)
            errors = torch.stack([
                best_iou, torch.linalg.vector_norm(offset, dim=1), heading.abs(),
                nearest[:, 2] - truth[:, 2], nearest[:, 3] - truth[:, 3],
                in_box_frame[:, 0].abs(), in_box_frame[:, 1].abs(),
            ], dim=1)  # fmt: skip
            row[found, :5] = errors[found, :5]
            row[found, 7:] = errors[found, 5:]
        rows.append(row)
    table = torch.cat(rows) if rows else torch.zeros(0, 9, dtype=torch.float64)
    names = ("iou", "centre", "heading", "length", "width", "points", "range", "centre_along", "centre_across")
    return {name: table[:, column] for column, name in enumerate(names)}


def _median(values: torch.Tensor) -> float:
    finite = values[torch.isfinite(values)]
    return float(finite.median()) if finite.numel() else math.nan


def summarise(errors: dict[str, torch.Tensor], bins: Sequence[int] = POINT_BINS) -> list[dict[str, float]]:
    """Rows of the report per point bin [bins[i], bins[i+1]) (the last one open), then one for all objects."""
    edges = [*bins, math.inf]
    groups = [(f"{lo}-{hi - 1}" if hi != math.inf else f"{lo}+", (errors["points"] >= lo) & (errors["points"] < hi))
              for lo, hi in zip(edges[:-1], edges[1:])]
    groups.append(("all", torch.ones_like(errors["iou"], dtype=torch.bool)))
    rows = []
    for name, mine in groups:
        if not bool(mine.any()):
            continue
        iou = errors["iou"][mine]
        rows.append({
            "points": name, "objects": int(mine.sum()), "median_range": _median(errors["range"][mine]),
            "median_best_iou": _median(iou), "share_iou_0.5": float((iou >= 0.5).double().mean()),
            "share_iou_0.7": float((iou >= 0.7).double().mean()), "median_centre": _median(errors["centre"][mine]),
            "median_centre_along": _median(errors["centre_along"][mine]),
            "median_centre_across": _median(errors["centre_across"][mine]),
            "median_heading_deg": math.degrees(_median(errors["heading"][mine])),
            "median_length": _median(errors["length"][mine]), "median_width": _median(errors["width"][mine]),
        })  # fmt: skip
    return rows


def pixel_heading_errors(out: Any, batch: Any, pixel_label: torch.Tensor, label: int, min_points: int
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """The t = 0 heading each pixel of a kept object decodes, against its object's box.

    Args:
        out: the network's HeadOutput for the batch.
        batch: its Batch (xyz, valid, obj_index (B, H, W), boxes, box_valid, box_points).
        pixel_label: (B, H, W) head-class index of each pixel (``module.class_lookup[batch.cls]``).
        label, min_points: the class and the fewest points in the box at t = 0.

    Returns:
        relative (P,): the true heading relative to the pixel's ray, modulo a half turn, in [0, pi/2];
        error (P,): the decoded heading's error, modulo a half turn, in [0, pi/2]. Radians, float64.
    """
    from lfplatform.geometry.projection import spherical_coordinates
    from lfplatform.geometry.trajectories import decode_trajectories, wrap_half_turn

    b, row, col, obj = object_pixels(batch, pixel_label, min_points, label)
    xyz = batch.xyz[b, 0, row, col].to(torch.float64)
    _, azimuth, _ = spherical_coordinates(xyz)
    outputs = {name: value.to(torch.float64) for name, value in out.at_pixels(b, row, col).items()}
    decoded = decode_trajectories(xyz[:, :2], azimuth, outputs["log_dims"], outputs["displacement"],
                                  outputs["rotation"], outputs["log_scale"])
    truth = batch.boxes[b, obj, 0, 4].to(torch.float64)
    return wrap_half_turn(truth - azimuth).abs(), wrap_half_turn(decoded.yaw[:, 0] - truth).abs()


def summarise_pixel_headings(relative: torch.Tensor, error: torch.Tensor,
                             edges_deg: Sequence[float] = RELATIVE_HEADING_BINS_DEG) -> list[dict[str, Any]]:
    """Rows per bin [edges[i], edges[i+1]) of the relative heading (the last one closed), then one for all
    pixels: pixel count, share, median / 75th / 90th percentile error (degrees) and the share beyond 30."""
    relative_deg, error_deg = torch.rad2deg(relative), torch.rad2deg(error)
    groups = []
    for i, (lo, hi) in enumerate(zip(edges_deg[:-1], edges_deg[1:])):
        upper = relative_deg <= hi if i == len(edges_deg) - 2 else relative_deg < hi
        groups.append((f"{lo:g}-{hi:g}", (relative_deg >= lo) & upper))
    groups.append(("all", torch.ones_like(relative_deg, dtype=torch.bool)))
    rows = []
    for name, mine in groups:
        if not bool(mine.any()):
            continue
        mine_error = error_deg[mine]
        rows.append({
            "relative_heading_deg": name, "pixels": int(mine.sum()), "share": float(mine.double().mean()),
            "median_error_deg": float(mine_error.median()), "q75_error_deg": float(mine_error.quantile(0.75)),
            "q90_error_deg": float(mine_error.quantile(0.9)), "share_over_30deg": float((mine_error > 30).double().mean()),
        })  # fmt: skip
    return rows


def summarise_pixel_offsets(points: torch.Tensor, true: torch.Tensor, predicted: torch.Tensor,
                            bins: Sequence[int] = POINT_BINS) -> list[dict[str, Any]]:
    """Rows per point bin (as :func:`summarise`), then one for all pixels of :func:`pixel_centre_offsets`: pixel
    count, the median true radial offset, the median absolute radial and tangential errors (m) and the slopes of
    predicted on true (:mod:`lfplatform.metrics.centre_offsets`)."""
    edges = [*bins, math.inf]
    groups = [(f"{lo}-{hi - 1}" if hi != math.inf else f"{lo}+", (points >= lo) & (points < hi))
              for lo, hi in zip(edges[:-1], edges[1:])]
    groups.append(("all", torch.ones_like(points, dtype=torch.bool)))
    rows = []
    for name, mine in groups:
        if not bool(mine.any()):
            continue
        t, p = true[mine], predicted[mine]
        error, slope = (p - t).abs(), offset_slope(p, t)
        rows.append({
            "points": name, "pixels": int(mine.sum()), "median_true_radial": float(t[:, 0].median()),
            "median_error_radial": float(error[:, 0].median()), "median_error_tangential": float(error[:, 1].median()),
            "slope_radial": float(slope[0]), "slope_tangential": float(slope[1]),
        })  # fmt: skip
    return rows


def average_precisions(
    detections: Sequence[dict[str, torch.Tensor]], targets: Sequence[dict[str, torch.Tensor]], class_name: str,
    classes: Sequence[str], min_points: int, thresholds: Sequence[float] = IOU_THRESHOLDS,
) -> dict[float, float]:
    """The platform's AP (BEVAveragePrecision, same level convention) of one class at each IoU threshold."""
    result = {}
    for threshold in thresholds:
        metric = BEVAveragePrecision(iou_threshold=float(threshold), classes=classes, min_points=min_points)
        metric.update(list(detections), list(targets))
        result[float(threshold)] = float(metric.compute()[f"AP/{class_name}"])
    return result


def with_true_parts(
    detections: Sequence[dict[str, torch.Tensor]], targets: Sequence[dict[str, torch.Tensor]], label: int,
    columns: Sequence[int], overlap: float = ORACLE_OVERLAP,
) -> list[dict[str, torch.Tensor]]:
    """Copies of the detections in which every detection of ``label`` that overlaps an object of that label by
    more than ``overlap`` BEV IoU takes the box ``columns`` (of x, y, l, w, yaw) of the object it overlaps most;
    scores and all other detections unchanged. What AP would be if that part were predicted perfectly."""
    replaced = []
    for detection, target in zip(detections, targets):
        boxes = detection["boxes"].clone()
        mine = torch.nonzero(detection["labels"] == label).squeeze(1)
        truth = target["boxes"][target["labels"] == label].to(boxes.dtype)
        if mine.numel() and truth.shape[0]:
            best_iou, best = bev_iou(boxes[mine].to(torch.float64), truth.to(torch.float64)).max(dim=1)
            overlapping = best_iou > overlap
            parts = torch.tensor(list(columns), dtype=torch.int64, device=boxes.device)
            boxes[mine[overlapping].unsqueeze(1), parts] = truth[best[overlapping].unsqueeze(1), parts]
        replaced.append({**detection, "boxes": boxes})
    return replaced


def oracle_average_precisions(
    detections: Sequence[dict[str, torch.Tensor]], targets: Sequence[dict[str, torch.Tensor]], class_name: str,
    classes: Sequence[str], min_points: int, threshold: float = max(IOU_THRESHOLDS),
) -> dict[str, float]:
    """AP at ``threshold`` with each part of ORACLE_PARTS taken from the truth (:func:`with_true_parts`)."""
    label = list(classes).index(class_name) + 1
    return {
        part: average_precisions(with_true_parts(detections, targets, label, columns), targets, class_name, classes,
                                 min_points, thresholds=(threshold,))[threshold]
        for part, columns in ORACLE_PARTS.items()
    }


def format_report(report: dict[str, Any]) -> str:
    lines = [f"{report['checkpoint']} (step {report['step']}), {report['split']} split, {report['frames']} frames, "
             f"{report['class']} with >= {report['min_points']} points"]
    lines.append("IoU  AP %  reachable recall")
    for threshold, ap in report["ap"].items():
        lines.append(f"{float(threshold):.1f}  {100 * ap:5.1f}  {report['reachable_recall'][threshold]:.2f}")
    header = ("points", "objects", "median_range", "median_best_iou", "share_iou_0.5", "share_iou_0.7",
              "median_centre", "median_centre_along", "median_centre_across", "median_heading_deg", "median_length",
              "median_width")
    lines.append("best detection of each object, medians (centre, its absolute parts along / across the object's "
                 "heading, length, width in m):")
    lines.append(" ".join(f"{name:>13}" for name in header))
    for row in report["bins"]:
        lines.append(" ".join(f"{row[name]:>13}" if isinstance(row[name], (int, str)) else f"{row[name]:13.3f}"
                              for name in header))
    lines.append("t = 0 heading of each object pixel, by the true heading relative to its ray (degrees):")
    header = ("relative_heading_deg", "pixels", "share", "median_error_deg", "q75_error_deg", "q90_error_deg",
              "share_over_30deg")
    lines.append(" ".join(f"{name:>20}" for name in header))
    for row in report["pixel_heading"]:
        lines.append(" ".join(f"{row[name]:>20}" if isinstance(row[name], (int, str)) else f"{row[name]:20.3f}"
                              for name in header))
    lines.append("t = 0 centre offset of each object pixel (point to box centre, radial / tangential to its ray, m), "
                 "predicted against true; slope 1: learned, 0: the same offset for every pixel:")
    header = ("points", "pixels", "median_true_radial", "median_error_radial", "median_error_tangential",
              "slope_radial", "slope_tangential")
    lines.append(" ".join(f"{name:>23}" for name in header))
    for row in report["pixel_offset"]:
        lines.append(" ".join(f"{row[name]:>23}" if isinstance(row[name], (int, str)) else f"{row[name]:23.3f}"
                              for name in header))
    lines.append(f"AP at {max(IOU_THRESHOLDS):.1f} with one part of each detection set to the truth of the object it "
                 f"overlaps most (IoU > {ORACLE_OVERLAP}): " + ", ".join(
                     f"{part} {100 * ap:.1f} %" for part, ap in report["oracle"].items()))
    for variant in report.get("variants", []):
        lines.append(f"bandwidth {variant['bandwidth']:g} m, score {variant['score']}: AP at "
                     f"{max(IOU_THRESHOLDS):.1f} {100 * variant['ap']:.1f} %")
    return "\n".join(lines)


def localisation_report(
    checkpoint: Path, split: str = "val", class_name: str = "vehicle", min_points: int = 6,
    bandwidths: Sequence[float] = (), scores: Sequence[str] = (),
) -> dict[str, Any]:
    """Run a checkpoint over a split of its own data config and report where its AP goes (see the module doc)."""
    from lfplatform.data.datamodule import LaserFlowDataModule
    from lfplatform.errors import UserError
    from lfplatform.training.commands import load_checkpoint
    from lfplatform.training.restore import module_from_checkpoint

    module = module_from_checkpoint(checkpoint)
    stored = load_checkpoint(checkpoint)
    classes = list(module.classes[1:])
    if class_name not in classes:
        raise UserError(f"--class {class_name}: the checkpoint's head has {', '.join(classes)}; pick one of them")
    label = classes.index(class_name) + 1
    datamodule = LaserFlowDataModule.from_config(stored["hyper_parameters"]["config"]["data"])
    if split not in ("val", "test"):
        raise UserError(f"--split {split}: use val (for choosing anything) or test")
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    outputs, targets, relative, heading_error, offsets = [], [], [], [], []
    with torch.no_grad():
        for batch in loader:
            out = module.network(batch)
            outputs.append((out, batch))
            targets += module.frame_targets(batch)
            pixel_relative, pixel_error = pixel_heading_errors(out, batch, module.class_lookup[batch.cls], label,
                                                               min_points)
            relative.append(pixel_relative)
            heading_error.append(pixel_error)
            offsets.append(pixel_centre_offsets(out, batch, module.class_lookup[batch.cls], min_points, label))
    detections = [frame for out, batch in outputs for frame in module.detect(out, batch)]
    errors = best_detection_errors(detections, targets, label, min_points)
    ap = average_precisions(detections, targets, class_name, classes, min_points)
    report = {
        "checkpoint": str(checkpoint), "step": int(stored.get("global_step", -1)), "split": split,
        "frames": len(targets), "class": class_name, "min_points": min_points, "ap": ap,
        "reachable_recall": {t: float((errors["iou"] >= t).double().mean()) if errors["iou"].numel() else math.nan
                             for t in ap},
        "bins": summarise(errors), "decoder": dict(module.postprocess_cfg),
        "pixel_heading": summarise_pixel_headings(torch.cat(relative), torch.cat(heading_error)),
        "pixel_offset": summarise_pixel_offsets(*(torch.cat(parts) for parts in zip(*offsets))),
        "oracle": oracle_average_precisions(detections, targets, class_name, classes, min_points),
    }  # fmt: skip
    if bandwidths or scores:
        chosen = dict(module.postprocess_cfg)
        report["variants"] = []
        for bandwidth in bandwidths or [chosen.get("bandwidth", 1.0)]:
            for score in scores or [chosen.get("score", "probability")]:
                module.postprocess_cfg.update(bandwidth=float(bandwidth), score=score)
                varied = [frame for out, batch in outputs for frame in module.detect(out, batch)]
                ap_strict = average_precisions(varied, targets, class_name, classes, min_points,
                                               thresholds=(max(IOU_THRESHOLDS),))[max(IOU_THRESHOLDS)]
                report["variants"].append({"bandwidth": float(bandwidth), "score": score, "ap": ap_strict})
        module.postprocess_cfg.clear()
        module.postprocess_cfg.update(chosen)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    from lfplatform.errors import UserError

    parser = argparse.ArgumentParser(prog="python -m lfplatform.evaluation.localisation",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a checkpoint that lfplatform fit wrote")
    parser.add_argument("--split", default="val", choices=("val", "test"), help="val (default) or test")
    parser.add_argument("--class", dest="class_name", default="vehicle", help="class name of the head (vehicle)")
    parser.add_argument("--min-points", type=int, default=6, help="fewest points in the box at t = 0 (6: LEVEL_1)")
    parser.add_argument("--bandwidths", default="", help="comma-separated mean-shift bandwidths (m) to compare")
    parser.add_argument("--scores", default="", help=f"comma-separated ranking scores to compare ({', '.join(SCORES)})")
    parser.add_argument("--json", type=Path, help="also write the report as JSON")
    parser.add_argument("--verbose", action="store_true", help="tracebacks on errors")
    args = parser.parse_args(argv)
    try:
        bandwidths = [float(b) for b in args.bandwidths.split(",") if b.strip()]
        if any(not b > 0 for b in bandwidths):
            raise ValueError
    except ValueError:
        parser.error(f"--bandwidths {args.bandwidths}: give positive metres separated by commas, e.g. 0.5,1,1.5")
    scores = [name.strip() for name in args.scores.split(",") if name.strip()]
    unknown = [name for name in scores if name not in SCORES]
    if unknown:
        parser.error(f"--scores {args.scores}: unknown {', '.join(unknown)}; use {', '.join(SCORES)}")
    if args.min_points < 0:
        parser.error(f"--min-points {args.min_points}: give a point count >= 0")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    try:
        report = localisation_report(args.checkpoint, args.split, args.class_name, args.min_points, bandwidths, scores)
    except UserError as err:
        if args.verbose:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json:
        from lfplatform.json_values import strict_json

        args.json.write_text(strict_json(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
