"""The CSV log every run writes (``<run_dir>/csv/metrics.csv``), kept whole across resumes.

Lightning's CSVLogger deletes an existing metrics.csv when its writer starts, so a fit resumed into its own run
directory (``ckpt_path=.../last.ckpt``, or the study runner resuming a row) would keep only the rows logged after
the resume, and the learning curves read from the file (``lfplatform.study.curves``) would lose everything
before it. :class:`ResumableCSVLogger` reads the old rows first and writes back those of steps before the
checkpoint's; rows of later steps were logged after that checkpoint was saved and are logged again by the
resumed run.
"""

from __future__ import annotations

import csv
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.utilities import rank_zero_only


def rows_before_step(metrics_csv: Path, step: int) -> list[dict[str, str]]:
    """The rows of a CSVLogger file whose ``step`` is below ``step``, with their empty cells left out."""
    if not metrics_csv.is_file():
        return []
    with open(metrics_csv, newline="") as stream:
        rows = list(csv.DictReader(stream))
    kept = []
    for row in rows:
        try:
            row_step = int(float(row.get("step") or 0))
        except ValueError:  # a row cut off by a killed run
            continue
        if row_step < step:
            kept.append({key: value for key, value in row.items() if key is not None and value not in ("", None)})
    return kept


class ResumableCSVLogger(CSVLogger):
    """A CSVLogger that, given ``resume_step`` (the global step of the checkpoint a fit resumes from), starts from
    the existing file's rows of earlier steps instead of an empty file. Without it, a CSVLogger."""

    def __init__(self, *args: Any, resume_step: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._resume_step = resume_step

    @property
    def experiment(self):
        if self._experiment is not None:
            return self._experiment
        keep = self._resume_step is not None and rank_zero_only.rank == 0  # other ranks get a dummy writer
        earlier = rows_before_step(Path(self.log_dir) / "metrics.csv", self._resume_step) if keep else []
        with warnings.catch_warnings():
            if keep:  # Lightning's "previous log files ... will be deleted" is not true of a resumed log
                warnings.filterwarnings("ignore", message="Experiment logs directory")
            experiment = CSVLogger.experiment.fget(self)
        if earlier:
            experiment.metrics[:0] = earlier
        return experiment
