"""The nuScenes devkit's detection evaluation (mAP, NDS, TP errors) of a ``results_nusc.json``.

Runs the devkit's own steps (``nuscenes.eval.detection``: ``add_center_dist``, ``filter_eval_boxes``,
``accumulate``, ``calc_ap``, ``calc_tp``, ``DetectionMetrics``) with the ``detection_cvpr_2019`` config, on the
samples that were predicted (any set of keyframes, not only the devkit's named splits) and over the head's
classes only. Ground truth comes from the version's annotations: each category goes to an lfplatform class by
the source's ``category_mapping`` (:func:`lfplatform.sources.nuscenes.category_class_id`) and is named as that
class is submitted (:data:`~lfplatform.evaluation.nuscenes_export.DETECTION_NAMES`): with the ``devkit``
mapping, ``car`` in the summary is the vehicle class (cars, trucks, buses, trailers, construction vehicles)
and ``bicycle`` is bicycles and motorcycles; ``pedestrian`` is the devkit's. mAP and NDS average over those
classes, so they compare with published per-class numbers, not with a 10-class mAP.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from lfplatform.atomic_files import write_text_atomic
from lfplatform.data.structures import CLASS_NAMES
from lfplatform.evaluation.nuscenes_export import DETECTION_NAMES
from lfplatform.sources.nuscenes import NuScenesSourceError, category_class_id

CONFIG_NAME = "detection_cvpr_2019"
# metrics_summary.json key -> logged name (test/nusc/<name>)
TP_ERROR_NAMES = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}


def ground_truth_boxes(nusc: Any, sample_tokens: list[str], head_classes: list[str], mapping: str) -> Any:
    """EvalBoxes of the samples' annotations of the head's classes (as the devkit's ``load_gt`` builds them,
    with this mapping's class names)."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox

    boxes = EvalBoxes()
    for sample_token in sample_tokens:
        sample_boxes = []
        for token in nusc.get("sample", sample_token)["anns"]:
            annotation = nusc.get("sample_annotation", token)
            class_name = CLASS_NAMES[category_class_id(annotation["category_name"], mapping)]
            if class_name not in head_classes or class_name not in DETECTION_NAMES:
                continue
            attributes = annotation["attribute_tokens"]
            if len(attributes) > 1:
                raise NuScenesSourceError(
                    f"sample_annotation {token} has {len(attributes)} attributes where nuScenes gives at most one; "
                    "the tables are damaged or not from nuScenes"
                )
            sample_boxes.append(DetectionBox(
                sample_token=sample_token,
                translation=annotation["translation"],
                size=annotation["size"],
                rotation=annotation["rotation"],
                velocity=nusc.box_velocity(token)[:2],
                num_pts=annotation["num_lidar_pts"] + annotation["num_radar_pts"],
                detection_name=DETECTION_NAMES[class_name],
                detection_score=-1.0,
                attribute_name=nusc.get("attribute", attributes[0])["name"] if attributes else "",
            ))
        boxes.add_boxes(sample_token, sample_boxes)
    return boxes


def _filtered(nusc: Any, boxes: Any, class_range: dict[str, float]) -> Any:
    """The devkit's ``add_center_dist`` + ``filter_eval_boxes`` (range, bike racks, empty boxes); boxes with no
    box at all stay as they are (the devkit's filter refuses them: a model that detects nothing scores 0)."""
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes

    if not any(len(boxes[token]) for token in boxes.sample_tokens):
        return boxes
    return filter_eval_boxes(nusc, add_center_dist(nusc, boxes), class_range)


def evaluate_submission(
    nusc: Any, result_path: Path, head_classes: list[str], mapping: str, output_dir: Path | None = None
) -> dict[str, Any]:
    """The devkit's metrics summary of a ``results_nusc.json`` over its samples (``mean_ap``, ``nd_score``,
    ``tp_errors``, ``label_aps``, ...), also written to ``output_dir/metrics_summary.json`` when given."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.constants import TP_METRICS
    from nuscenes.eval.detection.data_classes import DetectionBox, DetectionMetricDataList, DetectionMetrics

    started = time.time()
    config = config_factory(CONFIG_NAME)
    eval_names = [DETECTION_NAMES[name] for name in head_classes if name in DETECTION_NAMES]
    config.class_names = eval_names  # mAP, NDS and the mean TP errors over the head's classes
    predictions, meta = load_prediction(str(result_path), config.max_boxes_per_sample, DetectionBox)
    sample_tokens = list(predictions.sample_tokens)
    ground_truth = ground_truth_boxes(nusc, sample_tokens, head_classes, mapping)
    predictions = _filtered(nusc, predictions, config.class_range)
    ground_truth = _filtered(nusc, ground_truth, config.class_range)

    curves = DetectionMetricDataList()
    metrics = DetectionMetrics(config)
    for name in eval_names:
        for threshold in config.dist_ths:
            curve = accumulate(ground_truth, predictions, name, config.dist_fcn_callable, threshold)
            curves.set(name, threshold, curve)
            metrics.add_label_ap(name, threshold, calc_ap(curve, config.min_recall, config.min_precision))
        for metric in TP_METRICS:
            metrics.add_label_tp(name, metric, calc_tp(curves[(name, config.dist_th_tp)], config.min_recall, metric))
    metrics.add_runtime(time.time() - started)
    summary = metrics.serialize()
    summary["meta"] = meta
    summary["eval_samples"] = len(sample_tokens)
    if output_dir is not None:
        write_text_atomic(Path(output_dir) / "metrics_summary.json", json.dumps(summary, indent=2))
    return summary


def logged_metrics(summary: dict[str, Any]) -> dict[str, float]:
    """``nusc/mAP``, ``nusc/NDS``, ``nusc/mATE`` ... ``nusc/mAAE`` and ``nusc/AP/<name>`` of a metrics summary."""
    values = {"nusc/mAP": float(summary["mean_ap"]), "nusc/NDS": float(summary["nd_score"])}
    values.update({f"nusc/{TP_ERROR_NAMES[key]}": float(value) for key, value in summary["tp_errors"].items()})
    values.update({f"nusc/AP/{name}": float(value) for name, value in summary["mean_dist_aps"].items()})
    return values
