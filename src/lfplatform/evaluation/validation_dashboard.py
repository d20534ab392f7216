"""Dashboard views of each validation: precision-recall curves per class and TensorBoard's ``hp_metric``.

After every validation (not the sanity check), :class:`ValidationDashboard` sends, for each head class, the
precision-recall curve behind its AP (the headline difficulty level's matches, the ones ``val/AP/<class>``
is computed from) to the dashboards: TensorBoard's PR-curves tab (``val/pr_curve/<class>``,
``add_pr_curve_raw``) and a W&B line plot (``val/pr_curve/<class>``, recall against precision). TensorBoard's
``hp_metric`` (HPARAMS tab; Lightning writes -1 there at the start) becomes the headline AP: the AP of the
head's first class, ``val/AP/<class>``, the metric the best checkpoint is chosen by.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import numpy as np
import torch

# Curves are thinned to at most this many operating points (TensorBoard draws one point per threshold).
MAX_CURVE_POINTS = 200


def precision_recall_curve(scores: torch.Tensor, true_positive: torch.Tensor, num_ground_truth: int) -> dict[str, np.ndarray]:
    """Operating points of one class, highest score first.

    Args:
        scores: (D,) detection scores; true_positive: (D,) 0/1 matched a ground truth.
        num_ground_truth: ground truths of the class.

    Returns:
        tp, fp, fn (D',) counts and precision, recall (D',) at each score threshold, D' <= MAX_CURVE_POINTS
        (thinned evenly, the last point kept); empty arrays without detections.
    """
    order = torch.argsort(scores.detach().double().cpu(), descending=True, stable=True)
    hits = true_positive.detach().cpu()[order].double()
    tp = torch.cumsum(hits, 0).numpy()
    fp = torch.cumsum(1.0 - hits, 0).numpy()
    if len(tp) > MAX_CURVE_POINTS:
        keep = np.unique(np.linspace(0, len(tp) - 1, MAX_CURVE_POINTS).round().astype(np.int64))
        tp, fp = tp[keep], fp[keep]
    precision = tp / np.maximum(tp + fp, 1.0)
    recall = tp / num_ground_truth if num_ground_truth else np.zeros_like(tp)
    return {"tp": tp, "fp": fp, "fn": num_ground_truth - tp, "precision": precision, "recall": recall}


def class_curves(metric: Any) -> dict[str, dict[str, np.ndarray]]:
    """The curve of every class of a BEVAveragePrecision metric from its (synchronised) states; classes without
    ground truth are left out."""
    states = metric.deduplicated_states()
    scores, hits, labels = states["det_score"], states["det_tp"], states["det_class"]
    gt_count = states["frame_gt_count"].sum(0)
    curves = {}
    for index, name in enumerate(metric.class_names):
        if int(gt_count[index]) > 0:
            chosen = labels == index
            curves[name] = precision_recall_curve(scores[chosen], hits[chosen], int(gt_count[index]))
    return curves


def send_curves(loggers: list[Any], stage: str, curves: dict[str, dict[str, np.ndarray]], step: int) -> int:
    """Curves to the TensorBoard and W&B loggers among ``loggers``; returns how many were sent."""
    from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

    sent = 0
    for name, curve in curves.items():
        if not len(curve["tp"]):
            continue
        tag = f"{stage}/pr_curve/{name}"
        for logger in loggers:
            if isinstance(logger, TensorBoardLogger):
                ascending = slice(None, None, -1)  # TensorBoard orders points by rising threshold
                logger.experiment.add_pr_curve_raw(
                    tag, curve["tp"][ascending], curve["fp"][ascending], np.zeros(len(curve["tp"])),
                    curve["fn"][ascending], curve["precision"][ascending], curve["recall"][ascending],
                    global_step=step, num_thresholds=len(curve["tp"]),
                )
                sent += 1
            elif isinstance(logger, WandbLogger):
                import wandb

                table = wandb.Table(data=np.stack([curve["recall"], curve["precision"]], 1).tolist(),
                                    columns=["recall", "precision"])
                logger.log_metrics({tag: wandb.plot.line(table, "recall", "precision", title=tag)}, step=step)
                sent += 1
    return sent


class ValidationDashboard(L.Callback):
    """Precision-recall curves per class and the ``hp_metric`` after every validation (see the module)."""

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Runs before the module's own epoch end, which computes the APs and resets the metric states.
        if trainer.sanity_checking:
            return
        metric = pl_module.ap_metrics[pl_module.headline_level]
        with metric.sync_context(should_sync=trainer.world_size > 1):  # every rank takes part
            curves = class_curves(metric)
        if trainer.is_global_zero:
            send_curves(trainer.loggers, "val", curves, trainer.global_step)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger

        results = getattr(pl_module, "evaluation_results", None)
        headline = results.metrics.get(f"AP/{pl_module.classes[1]}", math.nan) if results is not None else math.nan
        if trainer.sanity_checking or not trainer.is_global_zero or not math.isfinite(headline):
            return
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.log_metrics({"hp_metric": headline}, step=trainer.global_step)
