"""The dashboard figures of validation and test as a Lightning callback.

``lfplatform fit|validate|test`` add :class:`DashboardFigures` with ``evaluation.log_images``: on the first that
many batches of every validation / test epoch (the sanity check included) the range-image and BEV figures of the
batch's first frame, and after the epoch the calibration curves, go to every logger that takes images
(:func:`lfplatform.evaluation.figures.log_validation_figures`, ``log_calibration_figure``); the first batch's
first frame also goes as a 3D view (points, predicted and true boxes) to W&B and TensorBoard
(:func:`lfplatform.evaluation.frame_3d.log_frame_3d`).
"""

from __future__ import annotations

from typing import Any, Mapping

import lightning as L

from lfplatform.evaluation.figures import log_calibration_figure, log_validation_figures
from lfplatform.evaluation.frame_3d import log_frame_3d


class DashboardFigures(L.Callback):
    """Range-image, BEV, 3D-view and calibration figures of each validation / test epoch.

    Reads what the module's ``validation_step`` / ``test_step`` return ({"head_output", "detections",
    "targets"}) and, after the epoch, ``pl_module.evaluation_results.calibration``; does nothing with
    ``batches=0`` (``evaluation.log_images=0``).

    Args:
        batches: how many batches per epoch get range-image and BEV figures (>= 0).
    """

    def __init__(self, batches: int) -> None:
        if isinstance(batches, bool) or not isinstance(batches, int) or batches < 0:
            raise ValueError(f"batches must be an integer >= 0 (evaluation.log_images), got {batches!r}")
        self.batches = batches

    def _batch_figures(self, pl_module: Any, outputs: Any, batch: Any, batch_idx: int, stage: str) -> None:
        if batch_idx < self.batches and isinstance(outputs, Mapping):
            log_validation_figures(pl_module, batch, outputs["head_output"], outputs["detections"], outputs["targets"],
                                   stage=stage)
            if batch_idx == 0:
                log_frame_3d(pl_module, batch, outputs["detections"], outputs["targets"], stage=stage)

    def _calibration_figure(self, pl_module: Any, stage: str) -> None:
        results = getattr(pl_module, "evaluation_results", None)
        if self.batches > 0 and results is not None and results.stage == stage:
            log_calibration_figure(pl_module, results.calibration, stage=stage)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._batch_figures(pl_module, outputs, batch, batch_idx, "val")

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._batch_figures(pl_module, outputs, batch, batch_idx, "test")

    def on_validation_end(self, trainer, pl_module) -> None:
        self._calibration_figure(pl_module, "val")

    def on_test_end(self, trainer, pl_module) -> None:
        self._calibration_figure(pl_module, "test")
