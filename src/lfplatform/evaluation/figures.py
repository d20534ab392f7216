"""Dashboard figures as RGB images: range-image inputs and class maps, bird's-eye view, calibration curves.

Every figure is rendered off-screen with matplotlib's Agg canvas (no pyplot, no global backend change) and
returned as a numpy (H, W, 3) uint8 RGB array, which W&B, TensorBoard and image files all accept.

Conventions of the bird's-eye view: sensor frame, x forward to the right of the image, y left towards the top.
The forecast uncertainty at step t is the ellipse with semi-axes (b^x_t, b^y_t), the predicted Laplace scales
along- and cross-track, rotated by the predicted heading phi_t: each axis of a Laplace(0, b) holds the error
within one scale with probability 1 - 1/e (63 %).

:func:`log_validation_figures` and :func:`log_calibration_figure` send the images to every logger of
``module.loggers`` that takes images; :class:`lfplatform.evaluation.dashboard_figures.DashboardFigures` calls them
during validation and test.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from lfplatform.evaluation import class_colors
from lfplatform.geometry.boxes import box_corners


class FigureInputError(ValueError):
    """Inputs of a figure function that do not fit together."""


_EMPTY_PIXEL_RGB = (0.0, 0.0, 0.0)
_DPI = 100


def _numpy(value: Any, name: str, dtype: Any = np.float64) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise FigureInputError(f"{name} must be a tensor or array of numbers ({err})") from None


def _render(figure: Figure) -> np.ndarray:
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])


# --------------------------------------------------------------------------------------------- range image


def _normalised(channel: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W) values scaled to [0, 1] by the 1st-99th percentile of the valid pixels, NaN where empty."""
    shown = np.where(valid, channel, np.nan)
    if not valid.any():
        return shown
    low, high = np.percentile(channel[valid], [1.0, 99.0])
    return np.clip((shown - low) / max(high - low, 1e-12), 0.0, 1.0)


def range_image_figure(
    images: torch.Tensor | np.ndarray,
    channel_names: Sequence[str],
    class_probs: torch.Tensor | np.ndarray,
    class_names: Sequence[str],
    gt_cls: torch.Tensor | np.ndarray | None = None,
    *,
    valid: torch.Tensor | np.ndarray | None = None,
    width_inches: float = 12.0,
) -> np.ndarray:
    """The input channels of one range image stacked, then the predicted class map and the ground-truth one.

    Args:
        images: (C, H, W) input channels (range, intensity, valid, ...).
        channel_names: the C channel names.
        class_probs: (K, H, W) class probabilities (or logits: only the argmax is drawn), class 0 background.
        class_names: the K class names.
        gt_cls: optional (H, W) ground-truth class index in [0, K) per pixel.
        valid: optional (H, W) bool pixels holding a return; defaults to the "valid" channel when present.
            Empty pixels are drawn black.
        width_inches: figure width (at 100 dpi).

    Returns:
        (height, width, 3) uint8 RGB image.
    """
    channels = _numpy(images, "images")
    probabilities = _numpy(class_probs, "class_probs")
    if channels.ndim != 3:
        raise FigureInputError(f"images must be (C, H, W), got shape {channels.shape}")
    num_channels, height, width = channels.shape
    if len(channel_names) != num_channels:
        raise FigureInputError(f"{len(channel_names)} channel_names for {num_channels} image channels; give one per channel")
    if probabilities.shape != (len(class_names), height, width):
        raise FigureInputError(
            f"class_probs must be (K, H, W) = ({len(class_names)}, {height}, {width}) for the class_names and images, "
            f"got {probabilities.shape}"
        )
    if valid is None:
        valid_mask = (
            channels[list(channel_names).index("valid")] > 0.5
            if "valid" in channel_names
            else np.ones((height, width), dtype=bool)
        )
    else:
        valid_mask = _numpy(valid, "valid", bool)
        if valid_mask.shape != (height, width):
            raise FigureInputError(f"valid must be (H, W) = ({height}, {width}), got {valid_mask.shape}")
    class_maps = [("predicted class (argmax)", probabilities.argmax(axis=0))]
    if gt_cls is not None:
        truth = _numpy(gt_cls, "gt_cls", np.int64)
        if truth.shape != (height, width):
            raise FigureInputError(f"gt_cls must be (H, W) = ({height}, {width}), got {truth.shape}")
        if truth.size and (truth.min() < 0 or truth.max() >= len(class_names)):
            raise FigureInputError(f"gt_cls values must be class indices in [0, {len(class_names)}); map global ids first")
        class_maps.append(("ground-truth class", truth))

    palette = class_colors(class_names)
    rows = num_channels + len(class_maps)
    row_inches = float(np.clip(width_inches * height / width, 0.6, 3.0)) + 0.35
    figure = Figure(figsize=(width_inches, rows * row_inches), dpi=_DPI)
    axes = figure.subplots(rows, 1, squeeze=False)[:, 0]
    for ax, name, channel in zip(axes, channel_names, channels):
        shown = np.clip(channel, 0.0, 1.0) if name == "valid" else _normalised(channel, valid_mask)
        ax.imshow(np.ma.masked_invalid(shown), cmap="viridis", vmin=0.0, vmax=1.0, aspect="auto", interpolation="nearest")
        ax.set_facecolor(_EMPTY_PIXEL_RGB)
        ax.set_title(name, fontsize=9, loc="left")
    for ax, (title, index_map) in zip(axes[num_channels:], class_maps):
        rgb = np.where(valid_mask[..., None], palette[index_map], _EMPTY_PIXEL_RGB)
        ax.imshow(rgb, aspect="auto", interpolation="nearest")
        ax.set_title(title, fontsize=9, loc="left")
    present = np.unique(np.concatenate([index_map[valid_mask] for _, index_map in class_maps]))
    if len(present):
        axes[num_channels].legend(
            handles=[Patch(color=palette[index], label=class_names[index]) for index in present],
            loc="upper right", fontsize=7, ncol=len(present), framealpha=0.8,
        )
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    figure.tight_layout(pad=0.4)
    return _render(figure)


# --------------------------------------------------------------------------------------------- bird's-eye view


def _objects(frame: Mapping[str, Any] | None, side: str, num_classes: int, min_score: float) -> dict[str, np.ndarray]:
    """The numpy arrays of one frame's objects (boxes (N, 5), labels (N,), optional trajectory/yaw/scale/valid)."""
    if frame is None:
        return {"boxes": np.zeros((0, 5)), "labels": np.zeros(0, dtype=np.int64)}
    for key in ("boxes", "labels"):
        if key not in frame:
            raise FigureInputError(f"{side} must hold '{key}'; pass detect_objects / frame_targets dicts")
    objects = {"boxes": _numpy(frame["boxes"], f"{side} boxes").reshape(-1, 5)}
    count = len(objects["boxes"])
    objects["labels"] = _numpy(frame["labels"], f"{side} labels", np.int64).reshape(-1)
    if objects["labels"].shape != (count,):
        raise FigureInputError(f"{side} labels must be ({count},) like its boxes, got {objects['labels'].shape}")
    if count and (objects["labels"].min() < 0 or objects["labels"].max() >= num_classes):
        raise FigureInputError(f"{side} labels must be class indices in [0, {num_classes}) of class_names")
    for key in ("scores", "trajectory", "yaw", "scale", "valid"):
        if frame.get(key) is not None:
            objects[key] = _numpy(frame[key], f"{side} {key}", bool if key == "valid" else np.float64)
            if objects[key].shape[:1] != (count,):
                raise FigureInputError(f"{side} {key} must have {count} rows like its boxes, got {objects[key].shape}")
    if "trajectory" in objects and (objects["trajectory"].ndim != 3 or objects["trajectory"].shape[2] != 2):
        raise FigureInputError(f"{side} trajectory must be (N, T+1, 2), got {objects['trajectory'].shape}")
    steps = objects["trajectory"].shape[1] if "trajectory" in objects else None
    for key, trailing in (("yaw", ()), ("scale", (2,)), ("valid", ())):
        if key in objects and steps is not None and objects[key].shape[1:] != (steps, *trailing):
            raise FigureInputError(
                f"{side} {key} must be (N, {', '.join(map(str, (steps, *trailing)))}) like the trajectory, "
                f"got {objects[key].shape}"
            )
    if "scores" in objects:
        keep = objects["scores"] >= min_score
        objects = {key: value[keep] for key, value in objects.items()}
    return objects


def _auto_extent(points_xy: np.ndarray, boxes: np.ndarray) -> tuple[float, float, float, float]:
    """A square around the sensor covering every box and 98 % of the points, rounded up to 10 m."""
    reach = [10.0]
    if len(points_xy):
        reach.append(float(np.percentile(np.abs(points_xy).max(axis=1), 98.0)))
    if len(boxes):
        reach.append(float((np.abs(boxes[:, :2]) + 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])[:, None]).max()))
    half = 10.0 * math.ceil(max(reach) / 10.0)
    return (-half, half, -half, half)


def _trajectory_segments(trajectory: np.ndarray, valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(N, T+1, 2) centres -> (S, 2, 2) segments between consecutive steps (both valid) and their (S,) rows."""
    segments = np.stack([trajectory[:, :-1], trajectory[:, 1:]], axis=2)  # (N, T, 2, 2)
    keep = np.ones(segments.shape[:2], dtype=bool) if valid is None else valid[:, :-1] & valid[:, 1:]
    rows = np.broadcast_to(np.arange(len(trajectory))[:, None], keep.shape)
    return segments[keep], rows[keep]


def bev_figure(
    points_xy: torch.Tensor | np.ndarray,
    gt: Mapping[str, Any] | None,
    pred: Mapping[str, Any] | None,
    class_names: Sequence[str],
    extent: tuple[float, float, float, float] | None = None,
    *,
    min_score: float = 0.0,
    max_points: int = 30000,
    size_inches: float = 8.0,
) -> np.ndarray:
    """Bird's-eye view of one frame: points, ground-truth and predicted boxes, forecasts and their uncertainty.

    Args:
        points_xy: (N, 2) point x, y in the sensor frame (metres).
        gt: ground truth as from ``LaserFlowModule.frame_targets``: boxes (M, 5) x, y, l, w, yaw, labels (M,)
            class indices of ``class_names``; optional trajectory (M, T+1, 2) with valid (M, T+1). None: none drawn.
        pred: detections as from ``detect_objects``: boxes (D, 5), labels (D,), scores (D,); optional
            trajectory (D, T+1, 2), yaw (D, T+1), scale (D, T+1, 2) along/cross-track Laplace scales.
        class_names: names of the class indices (0 background).
        extent: (x_min, x_max, y_min, y_max) metres; None picks a square around the sensor covering the boxes
            and 98 % of the points.
        min_score: predictions scoring below this are not drawn.
        max_points: at most this many points are drawn (an evenly strided subset).
        size_inches: figure side (at 100 dpi).

    Returns:
        (height, width, 3) uint8 RGB image. Ground truth: dashed filled boxes and dotted trajectories;
        predictions: solid boxes with a heading tick, forecast polylines, one-scale uncertainty ellipses per step.
    """
    points = _numpy(points_xy, "points_xy")
    if points.ndim != 2 or points.shape[1] != 2:
        raise FigureInputError(f"points_xy must be (N, 2) x, y, got shape {points.shape}")
    if max_points < 1:
        raise FigureInputError(f"max_points must be >= 1, got {max_points}")
    truth = _objects(gt, "gt", len(class_names), -math.inf)
    detected = _objects(pred, "pred", len(class_names), min_score)
    if extent is None:
        extent = _auto_extent(points, np.concatenate([truth["boxes"], detected["boxes"]]))
    if len(extent) != 4 or not (extent[0] < extent[1] and extent[2] < extent[3]):
        raise FigureInputError(f"extent must be (x_min, x_max, y_min, y_max) with min < max, got {extent}")
    if len(points) > max_points:
        points = points[np.linspace(0, len(points) - 1, max_points).astype(np.int64)]
    palette = class_colors(class_names)

    figure = Figure(figsize=(size_inches, size_inches), dpi=_DPI)
    ax = figure.subplots()
    ax.scatter(points[:, 0], points[:, 1], s=0.3, c="0.45", linewidths=0, rasterized=True)

    def corners(boxes: np.ndarray) -> np.ndarray:
        box = torch.from_numpy(boxes)
        return box_corners(box[:, :2], box[:, 2:4], box[:, 4]).numpy()

    if len(truth["boxes"]):
        colors = palette[truth["labels"]]
        ax.add_collection(
            PolyCollection(
                corners(truth["boxes"]), facecolors=np.c_[colors, np.full(len(colors), 0.18)],
                edgecolors=colors, linewidths=1.4, linestyles="--",
            )
        )
        if "trajectory" in truth:
            segments, rows = _trajectory_segments(truth["trajectory"], truth.get("valid"))
            ax.add_collection(LineCollection(segments, colors=palette[truth["labels"][rows]], linewidths=1.2, linestyles=":"))
    if len(detected["boxes"]):
        colors = palette[detected["labels"]]
        boxes = detected["boxes"]
        ax.add_collection(PolyCollection(corners(boxes), facecolors="none", edgecolors=colors, linewidths=1.3))
        heading = boxes[:, :2] + 0.5 * boxes[:, 2:3] * np.stack([np.cos(boxes[:, 4]), np.sin(boxes[:, 4])], axis=1)
        ax.add_collection(LineCollection(np.stack([boxes[:, :2], heading], axis=1), colors=colors, linewidths=1.3))
        if "trajectory" in detected:
            trajectory = detected["trajectory"]
            steps = trajectory.shape[1]
            if "scale" in detected:
                yaw = detected.get("yaw", np.broadcast_to(boxes[:, 4:5], trajectory.shape[:2]))
                # Fainter with the horizon, so the growing far ellipses do not hide the near ones.
                alpha = np.broadcast_to(np.linspace(0.35, 0.12, steps), trajectory.shape[:2]).reshape(-1)
                step_colors = np.repeat(colors, steps, axis=0)
                ax.add_collection(
                    EllipseCollection(
                        widths=2.0 * detected["scale"][..., 0].reshape(-1),
                        heights=2.0 * detected["scale"][..., 1].reshape(-1),
                        angles=np.degrees(yaw).reshape(-1),
                        units="xy",
                        offsets=trajectory.reshape(-1, 2),
                        offset_transform=ax.transData,
                        facecolors=np.c_[step_colors, 0.35 * alpha],
                        edgecolors=np.c_[step_colors, alpha + 0.3],
                        linewidths=0.6,
                    )
                )
            segments, rows = _trajectory_segments(trajectory, None)
            ax.add_collection(LineCollection(segments, colors=colors[rows], linewidths=1.4))
            ax.scatter(trajectory[..., 0].reshape(-1), trajectory[..., 1].reshape(-1), s=3,
                       c=np.repeat(colors, steps, axis=0), linewidths=0)

    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.set_title(f"BEV: {len(points)} points, {len(truth['boxes'])} ground truth, {len(detected['boxes'])} predicted",
                 fontsize=10)
    shown = sorted(set(truth["labels"].tolist()) | set(detected["labels"].tolist()))
    handles = [
        Line2D([], [], color="black", linestyle="--", label="ground truth"),
        Line2D([], [], color="black", linestyle="-", label="prediction"),
        *[Patch(color=palette[index], label=class_names[index]) for index in shown],
    ]
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.8)
    figure.tight_layout(pad=0.5)
    return _render(figure)


# --------------------------------------------------------------------------------------------- calibration


def calibration_figure(
    calibration: Mapping[str, Any], *, time_step: float | None = None, size_inches: tuple[float, float] = (10.0, 4.6)
) -> np.ndarray:
    """Observed vs expected CDF of the ground truth under the predicted Laplace, along- and cross-track
    (the paper's Fig. 4), one curve per forecast step, with the diagonal of perfect calibration.

    Args:
        calibration: ``TrajectoryCalibration.compute()``: "expected" (K,), "observed" (2, S, K) (axis 0
            along-track, NaN at steps without samples), optionally "num_samples" (S,) and "miscalibration".
        time_step: seconds per step, to label the curves in seconds (else by step index).
        size_inches: figure (width, height) at 100 dpi.

    Returns:
        (height, width, 3) uint8 RGB image.
    """
    for key in ("expected", "observed"):
        if key not in calibration:
            raise FigureInputError(f"calibration must hold '{key}'; pass TrajectoryCalibration.compute()")
    expected = _numpy(calibration["expected"], "calibration expected").reshape(-1)
    observed = _numpy(calibration["observed"], "calibration observed")
    if observed.ndim != 3 or observed.shape[0] != 2 or observed.shape[2] != len(expected):
        raise FigureInputError(
            f"calibration observed must be (2, S, K) with K = {len(expected)} levels, got {observed.shape}"
        )
    steps = observed.shape[1]
    counts = (
        _numpy(calibration["num_samples"], "calibration num_samples", np.int64).reshape(-1)
        if calibration.get("num_samples") is not None
        else None
    )
    if counts is not None and counts.shape != (steps,):
        raise FigureInputError(f"calibration num_samples must be ({steps},), got {counts.shape}")
    colors = colormaps["viridis"](np.linspace(0.0, 0.9, max(steps, 1)))[:, :3]
    figure = Figure(figsize=size_inches, dpi=_DPI)
    axes = figure.subplots(1, 2, sharey=True)
    has_curve = ~np.isnan(observed).all(axis=2)  # (2, S)
    for axis, (ax, title) in enumerate(zip(axes, ("along-track", "cross-track"))):
        ax.plot([0.0, 1.0], [0.0, 1.0], color="black", linestyle="--", linewidth=1.0, label="ideal")
        for step in np.flatnonzero(has_curve[axis]):
            label = f"{step * time_step:g} s" if time_step is not None else f"t={step}"
            if counts is not None:
                label += f" (n={counts[step]})"
            ax.plot(expected, observed[axis, step], color=colors[step], linewidth=1.3, marker=".", markersize=3,
                    label=label)
        if not has_curve[axis].any():
            ax.text(0.5, 0.5, "no matched detections", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlim(0.0, 1.0)
        ax.set_ylim(0.0, 1.0)
        ax.set_aspect("equal")
        ax.set_xlabel("expected CDF")
        ax.set_title(title, fontsize=10)
        ax.grid(True, linewidth=0.3, alpha=0.5)
        ax.legend(loc="upper left", fontsize=6, framealpha=0.8)
    axes[0].set_ylabel("observed fraction")
    if calibration.get("miscalibration") is not None:
        value = float(_numpy(calibration["miscalibration"], "calibration miscalibration").reshape(-1)[0])
        figure.suptitle(f"trajectory calibration (mean |observed - expected| = {value:.3f})", fontsize=10)
    figure.tight_layout(pad=0.5)
    return _render(figure)


# --------------------------------------------------------------------------------------------- loggers


def send_image(loggers: Sequence[Any], key: str, image: np.ndarray, step: int, caption: str | None = None) -> int:
    """Send one (H, W, 3) uint8 image to every logger that takes images; returns how many took it.

    W&B-style loggers (a ``log_image`` method) get ``log_image(key, [image], step=step)``; TensorBoard-style
    loggers (``experiment.add_image``) get ``add_image(key, image, step, dataformats="HWC")``; others (CSV) are
    skipped.
    """
    sent = 0
    for logger in loggers:
        if callable(getattr(logger, "log_image", None)):
            extra = {"caption": [caption]} if caption is not None else {}
            logger.log_image(key, [image], step=step, **extra)
            sent += 1
        elif callable(getattr(getattr(logger, "experiment", None), "add_image", None)):
            logger.experiment.add_image(key, image, step, dataformats="HWC")
            sent += 1
    return sent


def _is_global_zero(module: Any) -> bool:
    return int(getattr(module, "global_rank", 0)) == 0


def log_validation_figures(
    module: Any, batch: Any, head_output: Any, detections: list[dict], targets: list[dict], *, stage: str = "val"
) -> None:
    """Range-image and BEV figures of the batch's first frame (``DashboardFigures``, per evaluation batch),
    sent as f"{stage}/range_image" and f"{stage}/bev" to every image-taking logger of ``module.loggers``.

    Uses ``module.classes`` (head classes, background first), ``module.class_lookup`` (global -> head class),
    ``module.global_step``; on ranks other than 0 it does nothing.
    """
    if not _is_global_zero(module):
        return
    loggers = list(getattr(module, "loggers", None) or [])
    if not loggers or batch.batch_size == 0:
        return
    class_names = tuple(module.classes)
    step = int(getattr(module, "global_step", 0))
    caption = batch.frame_id[0] if batch.frame_id else None
    valid = batch.valid[0, 0]
    gt_cls = module.class_lookup[batch.cls[0]]
    probabilities = torch.softmax(head_output.logits[0].detach().float(), dim=0)
    range_image = range_image_figure(
        batch.images[0, 0], batch.channel_names, probabilities, class_names, gt_cls, valid=valid
    )
    send_image(loggers, f"{stage}/range_image", range_image, step, caption)
    points_xy = batch.xyz[0, 0][valid][:, :2]
    bev = bev_figure(points_xy, targets[0] if targets else None, detections[0] if detections else None, class_names)
    send_image(loggers, f"{stage}/bev", bev, step, caption)


def log_calibration_figure(module: Any, calibration: Mapping[str, Any], *, stage: str = "val") -> None:
    """Epoch-end calibration figure (``module.evaluation_results.calibration``) as f"{stage}/calibration" to every
    image-taking logger of ``module.loggers``; labels the curves in seconds when ``module.future_interval`` is set."""
    if not _is_global_zero(module):
        return
    loggers = list(getattr(module, "loggers", None) or [])
    if not loggers:
        return
    image = calibration_figure(calibration, time_step=getattr(module, "future_interval", None))
    send_image(loggers, f"{stage}/calibration", image, int(getattr(module, "global_step", 0)))
