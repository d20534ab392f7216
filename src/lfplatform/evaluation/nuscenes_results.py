"""``lfplatform test`` on nuScenes: the submission file and the devkit's metrics next to the paper's.

:class:`NuScenesResults` collects the test detections of every keyframe, writes ``<run_dir>/results_nusc.json``
(:mod:`lfplatform.evaluation.nuscenes_export`) and, when the version has annotations, runs the devkit's
evaluation (:mod:`lfplatform.evaluation.nuscenes_eval`): ``<run_dir>/metrics_summary.json``, the metrics
``test/nusc/mAP``, ``test/nusc/NDS``, ``test/nusc/mATE`` ... ``test/nusc/mAAE``, ``test/nusc/AP/<name>`` on the
loggers and in ``metrics_test.json``, and one printed line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch

from lfplatform.evaluation.nuscenes_eval import evaluate_submission, logged_metrics
from lfplatform.evaluation.nuscenes_export import detection_submission, write_submission


class NuScenesResults(L.Callback):
    """Writes the nuScenes submission of a test run and evaluates it with the devkit (rank 0, after the
    detections of every rank are gathered).

    Args:
        run_dir: where ``results_nusc.json`` and ``metrics_summary.json`` go.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.results: dict[str, list[dict[str, Any]]] = {}

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.results = {}

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        source = trainer.datamodule.source
        for b, detection in enumerate(outputs["detections"]):  # LaserFlowModule.test_step's outputs
            scene_name, index = batch.frame_id[b].rsplit(":", 1)
            record = source.sweep_record(scene_name, int(index))
            self.results[record["sample_token"]] = detection_submission(
                detection, list(pl_module.classes), batch.xyz[b, 0], batch.valid[b, 0], pl_module.future_interval,
                record["sample_token"], source.sensor_to_world(record),
            )

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        results = self.results
        if trainer.world_size > 1 and torch.distributed.is_initialized():
            gathered: list[Any] = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, results)
            results = {token: boxes for part in gathered for token, boxes in part.items()}
        if not trainer.is_global_zero:
            return
        path = self.run_dir / "results_nusc.json"
        write_submission(path, results)
        print(f"nuScenes submission ({len(results)} samples): {path.resolve()}", flush=True)
        source = trainer.datamodule.source
        if not results or not source.has_annotations:
            return
        summary = evaluate_submission(source.nusc, path, list(pl_module.classes[1:]), source.category_mapping,
                                      self.run_dir)
        values = logged_metrics(summary)
        if getattr(pl_module, "evaluation_results", None) is not None:  # into metrics_test.json and the table
            pl_module.evaluation_results.metrics.update(values)
        for logger in trainer.loggers:
            logger.log_metrics({f"test/{key}": value for key, value in values.items()}, step=trainer.global_step)
        aps = ", ".join(f"{k.rsplit('/', 1)[1]} {v:.3f}" for k, v in values.items() if k.startswith("nusc/AP/"))
        print(f"nuScenes devkit ({summary['eval_samples']} samples, classes {aps}): mAP {values['nusc/mAP']:.4f}, "
              f"NDS {values['nusc/NDS']:.4f}, " + ", ".join(
                  f"{name} {values[f'nusc/{name}']:.3f}" for name in ("mATE", "mASE", "mAOE", "mAVE", "mAAE")) +
              f" (details: {(self.run_dir / 'metrics_summary.json').resolve()})", flush=True)


def nuscenes_callbacks(cfg: Any, run_dir: Path) -> list[L.Callback]:
    """[NuScenesResults] for a run on the nuscenes source (it acts in ``test`` only), else []."""
    return [NuScenesResults(run_dir)] if cfg.data.source.get("name") == "nuscenes" else []
