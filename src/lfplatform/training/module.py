"""The LaserFlow LightningModule: the paper's Figure 3 end to end, trained with Section III-C's objective.

    sweeps --fusion--> per-sweep features -> transformer -> warp --backbone--> features --head--> HeadOutput
    HeadOutput --loss (focal + lambda * Laplace KL, curriculum b~_t)--> training signal
    HeadOutput --decode + cluster + NMS--> objects --metrics--> AP, L2 at a fixed recall, calibration
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import lightning as L
import torch
from torch import nn
from torchmetrics.classification import BinaryAUROC, BinaryPrecision, BinaryRecall

from lfplatform.data.batch import Batch
from lfplatform.data.structures import CLASS_NAMES
from lfplatform.decode.postprocess import detect_objects, resolve_postprocess
from lfplatform.decode.zero_motion import apply_forecast, check_forecast
from lfplatform.errors import UserError
from lfplatform.losses import LaserFlowLoss
from lfplatform.losses.motion_state import moving_targets
from lfplatform.metrics import (
    BEVAveragePrecision, CentreOffsetSlope, ForecastL2AtRecall, RegionOfInterest, TrajectoryCalibration,
    pixel_centre_offsets,
)
from lfplatform.model.network import LaserFlowNet
from lfplatform.training.optim import build_optimizer, lr_factor

log = logging.getLogger(__name__)


class EvaluationConfigError(UserError, ValueError):
    """An evaluation config the metrics cannot use; the message names the key and the fix."""


# The one level of a run without difficulty levels (evaluation.levels empty): every ground truth counts.
ALL_LEVELS = "all"



@dataclass(frozen=True)
class EvaluationResults:
    """What one validation / test epoch measured, as ``LaserFlowModule.evaluation_results`` holds it after the
    epoch: the metrics (AP as a fraction, L2 in metres, NaN for a class absent from the split; names as in
    :mod:`lfplatform.evaluation.tables`) and ``TrajectoryCalibration.compute()``'s curves (CPU tensors)."""

    stage: str
    step: int
    metrics: dict[str, float]
    calibration: dict[str, Any]


class LaserFlowModule(L.LightningModule):
    """Composes the registry-selected network parts, the loss and the curriculum.

    Args:
        network: fusion -> backbone -> head.
        curriculum: supplies the ground-truth scales b~_t and per-step weights; its alpha is set by the
            AlphaAnnealing callback.
        loss: focal + lambda * trajectory loss.
        classes: the head's classes, background first.
        future_interval: seconds between forecast steps.
        optimizer, scheduler, postprocess, evaluation: config dicts (see configs/model and configs/lfplatform.yaml).
        config: the resolved run config, stored in checkpoints so `validate`/`test`/`predict` rebuild the model.
    """

    def __init__(
        self,
        network: LaserFlowNet,
        curriculum: Any,
        loss: LaserFlowLoss,
        classes: tuple[str, ...],
        *,
        future_interval: float,
        optimizer: dict[str, Any],
        scheduler: dict[str, Any],
        postprocess: dict[str, Any],
        evaluation: dict[str, Any],
        config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters({"config": config or {}})
        self.network = network
        self.curriculum = curriculum
        self.loss = loss
        self.classes = tuple(classes)
        self.optimizer_cfg, self.scheduler_cfg = dict(optimizer), dict(scheduler)
        self.postprocess_cfg = resolve_postprocess(postprocess, uncertainty=getattr(loss, "uncertainty", True))
        self.evaluation_cfg = dict(evaluation)
        self.forecast = check_forecast(str(self.evaluation_cfg.get("forecast", "model")))
        self.future_interval = float(future_interval)
        lookup = [self.classes.index(name) if name in self.classes else 0 for name in CLASS_NAMES]
        self.register_buffer("class_lookup", torch.tensor(lookup, dtype=torch.long), persistent=False)
        self.skipped_steps = 0
        self.evaluation_results: EvaluationResults | None = None  # of the latest validation / test epoch
        self._forward_seconds, self._forward_samples = 0.0, 0
        diagnostics = dict((config or {}).get("diagnostics") or {})
        self.grad_norm_every = int(diagnostics.get("grad_norm_every", 0))
        if self.grad_norm_every < 0:
            raise EvaluationConfigError(f"diagnostics.grad_norm_every must be >= 0 (0: off), got {self.grad_norm_every}")
        self._build_metrics()

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path, map_location=None, strict: bool = True) -> "LaserFlowModule":
        """The module of a checkpoint that ``lfplatform fit`` wrote, rebuilt from the run config stored in it, with
        its weights, in eval mode (read with ``torch.load(weights_only=True)``; see
        :func:`lfplatform.training.restore.module_from_checkpoint`). Replaces Lightning's version, which would
        call the constructor with the stored hyperparameters (the network, loss and curriculum are not among them).
        """
        from lfplatform.training.restore import module_from_checkpoint

        return module_from_checkpoint(checkpoint_path, map_location=map_location, strict=strict)

    # ------------------------------------------------------------------ metrics
    def _build_metrics(self) -> None:
        """One AP and one forecast metric per difficulty level (``evaluation.levels``: name -> fewest points at
        t = 0; empty for one unfiltered level); calibration on the headline level; the pixel classifier's precision
        and recall over every valid pixel."""
        names = self.classes[1:]
        ev = self.evaluation_cfg
        roi = RegionOfInterest.from_config(ev.get("roi", "full"))
        ap_iou = {n: float(ev.get("ap_iou", {}).get(n, 0.5)) for n in names}
        recall = {n: float(ev.get("forecast_recall", {}).get(n, 0.8)) for n in names}
        levels = {str(k): int(v) for k, v in (ev.get("levels") or {}).items()}
        headline = ev.get("headline_level")
        if levels and headline not in levels:
            raise EvaluationConfigError(
                f"evaluation.headline_level must name one of evaluation.levels ({', '.join(levels)}), got {headline!r}"
            )
        self.levels: dict[str, int | None] = levels or {ALL_LEVELS: None}
        self.headline_level = headline if levels else ALL_LEVELS
        self.ap_metrics = nn.ModuleDict({
            level: BEVAveragePrecision(iou_threshold=ap_iou, classes=names, roi=roi, min_points=points)
            for level, points in self.levels.items()
        })  # fmt: skip
        self.forecast_metrics = nn.ModuleDict({
            level: ForecastL2AtRecall(
                recall=recall,
                iou_threshold=float(ev.get("forecast_iou", 0.5)),
                times=tuple(float(t) for t in ev.get("forecast_times", (0.0, 1.0, 3.0))),
                time_step=self.future_interval,
                classes=names,
                roi=roi,
                moving_threshold=float(ev.get("moving_threshold", 1.0)),
                min_points=points,
            )
            for level, points in self.levels.items()
        })  # fmt: skip
        self.calibration_metric = TrajectoryCalibration(
            time_steps=self.network.head.num_time_steps,
            iou_threshold=float(ev.get("forecast_iou", 0.5)),
            classes=names,
            points=str(ev.get("calibration_points", "corners")),
            min_points=self.levels[self.headline_level],
        )
        self.pixel_precision = BinaryPrecision()
        self.pixel_recall = BinaryRecall()
        self.centre_offset_slope = CentreOffsetSlope()
        # how well the head's moving logit (head.motion_state) tells moving from parked objects, per pixel
        self.moving_auroc = BinaryAUROC(thresholds=200) if getattr(self.network.head, "motion_state", False) else None

    def frame_targets(self, batch: Batch) -> list[dict[str, torch.Tensor]]:
        """Ground truth per frame in head class indices: boxes (M, 5) at t=0, labels (M,), trajectory
        (M, T+1, 2), valid (M, T+1), yaw (M, T+1), num_points (M,) LiDAR points at t = 0 (the difficulty levels)."""
        labels = self.class_lookup[batch.box_class]
        keep = (labels > 0) & batch.box_valid[..., 0]
        if batch.box_points is None:
            if any(points is not None for points in self.levels.values()):
                raise EvaluationConfigError(
                    "evaluation.levels needs the points per object (Batch.box_points), which this batch lacks; "
                    "build batches with SampleBuilder.collate or set evaluation.levels={}"
                )
            points = torch.zeros_like(batch.box_class)
        else:
            points = batch.box_points
        return [
            {
                "boxes": batch.boxes[b, keep[b], 0],
                "labels": labels[b, keep[b]],
                "trajectory": batch.boxes[b, keep[b], :, :2],
                "yaw": batch.boxes[b, keep[b], :, 4],
                "valid": batch.box_valid[b, keep[b]],
                "num_points": points[b, keep[b]],
                "frame_id": batch.frame_id[b] if batch.frame_id else None,
            }
            for b in range(batch.batch_size)
        ]

    # ------------------------------------------------------------------ steps
    def forward(self, batch: Batch):
        return self.network(batch)

    def _losses(self, batch: Batch) -> tuple[Any, dict[str, torch.Tensor]]:
        out = self.network(batch)
        return out, self.loss(out, batch, self.class_lookup[batch.cls], self.curriculum)

    def _log_losses(self, stage: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        on_step = stage == "train"
        kwargs = {"batch_size": batch_size, "on_step": on_step, "on_epoch": not on_step, "sync_dist": not on_step}
        self.log(f"{stage}/loss", losses["total"], prog_bar=True, **kwargs)
        self.log(f"{stage}/loss_cls", losses["cls"], **kwargs)
        self.log(f"{stage}/loss_reg", losses["reg"], **kwargs)
        self.log(f"{stage}/loss_heading", losses["heading"], **kwargs)
        if "motion_state" in losses:
            self.log(f"{stage}/loss_motion_state", losses["motion_state"], **kwargs)
        for t, value in enumerate(losses["reg_t"]):
            self.log(f"{stage}/loss_reg_t{t}", value, **kwargs)

    def training_step(self, batch: Batch, batch_idx: int):
        _, losses = self._losses(batch)
        total = losses["total"]
        nonfinite = (~torch.isfinite(total.detach())).float()
        if self.trainer.world_size > 1:  # every rank must skip together or DDP's all-reduce hangs
            nonfinite = self.trainer.strategy.reduce(nonfinite, reduce_op="max")
        if nonfinite.item() > 0:
            self.skipped_steps += 1
            log.warning("non-finite loss at step %d: step skipped (%d so far)", self.global_step, self.skipped_steps)
            self.log("train/skipped_nonfinite_steps", float(self.skipped_steps), on_step=True)
            return None
        self._log_losses("train", losses, batch.batch_size)
        if self.grad_norm_every and self.global_step % self.grad_norm_every == 0:
            self._log_shared_gradient_norms(losses)
        return total

    def _log_shared_gradient_norms(self, losses: dict[str, torch.Tensor]) -> None:
        """L2 norm of the gradient that each loss term (L_cls, lambda L_reg and, when they are on, the heading and
        motion-state terms, as weighted in the total) sends to the shared layers (fusion and backbone): which term
        drives the features. One extra backward pass per term through the shared layers, every
        ``diagnostics.grad_norm_every`` steps."""
        shared = [p for module in (self.network.fusion, self.network.backbone) for p in module.parameters() if p.requires_grad]
        terms = {"cls": losses["cls"], "reg": self.loss.lambda_reg * losses["reg"]}
        if self.loss.heading_weight > 0:
            terms["heading"] = self.loss.heading_weight * losses["heading"]
        if self.loss.motion_state_weight > 0:
            terms["motion_state"] = self.loss.motion_state_weight * losses["motion_state"]
        for name, term in terms.items():
            grads = torch.autograd.grad(term, shared, retain_graph=True, allow_unused=True)
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads if g is not None]))
            self.log(f"train/grad_norm_shared_{name}", norm, on_step=True, on_epoch=False, batch_size=1)

    def validation_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        return self._evaluate_batch("val", batch)

    def test_step(self, batch: Batch, batch_idx: int) -> dict[str, Any]:
        return self._evaluate_batch("test", batch)

    def _evaluate_batch(self, stage: str, batch: Batch) -> dict[str, Any]:
        """Updates the metrics; returns what callbacks get as ``outputs`` (the dashboard figures draw it):
        {"head_output": HeadOutput, "detections": per-frame objects, "targets": per-frame ground truth}."""
        started = time.perf_counter()
        out = self.network(batch)
        if out.logits.is_cuda:
            torch.cuda.synchronize(out.logits.device)
        self._forward_seconds += time.perf_counter() - started
        self._forward_samples += batch.batch_size
        losses = self.loss(out, batch, self.class_lookup[batch.cls], self.curriculum)
        self._log_losses(stage, losses, batch.batch_size)
        detections = self.detect(out, batch)
        targets = self.frame_targets(batch)
        for level in self.levels:
            self.ap_metrics[level].update(detections, targets)
            self.forecast_metrics[level].update(detections, targets)
        self.calibration_metric.update(detections, targets)
        self._update_pixel_scores(out, batch)
        return {"head_output": out, "detections": detections, "targets": targets}

    def _update_pixel_scores(self, out, batch: Batch) -> None:
        """Classifier precision / recall over the current sweep's valid pixels: object (any foreground class)
        at probability >= 0.5 against the target class; and the slope of the predicted on the true t = 0 centre
        offsets of the headline level's objects' pixels (lfplatform.metrics.centre_offsets)."""
        valid = batch.valid[:, 0]
        foreground_probability = 1.0 - torch.softmax(out.logits.float(), dim=1)[:, 0]
        pixel_label = self.class_lookup[batch.cls]
        target = pixel_label > 0
        self.pixel_precision.update(foreground_probability[valid], target[valid].long())
        self.pixel_recall.update(foreground_probability[valid], target[valid].long())
        _, true, predicted = pixel_centre_offsets(out, batch, pixel_label, self.levels[self.headline_level])
        self.centre_offset_slope.update(true, predicted)
        if self.moving_auroc is not None:
            self._update_moving_auroc(out, batch, target & (batch.obj_index >= 0) & valid)

    def _update_moving_auroc(self, out, batch: Batch, foreground: torch.Tensor) -> None:
        """The moving logit's ROC over the pixels of the headline level's objects whose motion is known (a box at
        t = 0 and at the last step), moving as ``model.loss.motion_state_threshold`` defines it."""
        b, row, col = torch.nonzero(foreground, as_tuple=True)
        obj = batch.obj_index[b, row, col]
        moving, known = moving_targets(batch.boxes[b, obj].float(), batch.box_valid[b, obj],
                                       getattr(self.loss, "motion_state_threshold", 1.0))
        min_points = self.levels[self.headline_level]
        if min_points is not None and batch.box_points is not None:
            known = known & (batch.box_points[b, obj] >= min_points)
        self.moving_auroc.update(torch.sigmoid(out.moving_logit[b, row, col][known].float()), moving[known].long())

    def detect(self, out, batch: Batch) -> list[dict[str, torch.Tensor]]:
        """Objects per frame (see lfplatform.decode.postprocess.detect_objects), with frame ids; with
        ``evaluation.forecast=zero_motion`` their t = 0 boxes held still (the zero-motion reference)."""
        detections = detect_objects(out, batch.xyz[:, 0], batch.valid[:, 0], **self.postprocess_cfg)
        detections = apply_forecast(detections, self.forecast)
        for b, frame in enumerate(detections):
            frame["frame_id"] = batch.frame_id[b] if batch.frame_id else None
        return detections

    def predict_step(self, batch: Batch, batch_idx: int) -> list[dict[str, torch.Tensor]]:
        return self.detect(self.network(batch), batch)

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    def _log_metrics(self, stage: str) -> None:
        results: dict[str, float] = {}
        for level in self.levels:
            level_results = {key: float(value) for key, value in self.ap_metrics[level].compute().items()}
            level_results.update({name: float(value) for name, value in self.forecast_metrics[level].compute().items()})
            if level == self.headline_level:
                results.update(level_results)
            if level != ALL_LEVELS:
                results.update({f"{level}/{name}": value for name, value in level_results.items()})
        calibration = self.calibration_metric.compute()
        results["calibration/miscalibration"] = float(calibration["miscalibration"])
        for axis in ("along", "cross"):
            per_step = [v for k, v in calibration.items() if k.startswith(f"miscalibration/{axis}/")]
            results[f"calibration/miscalibration_{axis}"] = float(torch.nanmean(torch.stack(per_step)))
        results["pixels/precision"] = float(self.pixel_precision.compute())
        results["pixels/recall"] = float(self.pixel_recall.compute())
        for axis, slope in self.centre_offset_slope.compute().items():
            results[f"pixels/centre_offset_slope_{axis}"] = float(slope)
        if self.moving_auroc is not None:
            results["pixels/moving_auc"] = float(self.moving_auroc.compute())
            self.moving_auroc.reset()
        if self._forward_samples:
            results["runtime/forward_ms_per_sample"] = 1000.0 * self._forward_seconds / self._forward_samples
        results["model/parameters"] = float(sum(p.numel() for p in self.network.parameters()))
        self._forward_seconds, self._forward_samples = 0.0, 0
        curves = {k: v.detach().cpu() if torch.is_tensor(v) else v for k, v in calibration.items()}
        for metric in (*self.ap_metrics.values(), *self.forecast_metrics.values(), self.calibration_metric,
                       self.pixel_precision, self.pixel_recall, self.centre_offset_slope):
            metric.reset()
        self.evaluation_results = EvaluationResults(stage, self.global_step, results, curves)
        finite = {f"{stage}/{k}": v for k, v in results.items() if v == v}  # NaN: class absent from this split
        if finite:
            self.log_dict(finite, sync_dist=False)

    # ------------------------------------------------------------------ optimisation
    def configure_optimizers(self):
        optimizer = build_optimizer(self.parameters(), self.optimizer_cfg)
        total = int(self.trainer.estimated_stepping_batches) if self.trainer is not None else 1
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: lr_factor(step, total, self.scheduler_cfg)
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
