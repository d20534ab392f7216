"""What a run prints: each log line once, no tips or placeholders, progress in a terminal and in a log file.

- :func:`configure_console_logging`: Lightning's ``lightning`` logger has its own console handler
  (``INFO: ...``) and also propagates to the root logger, where Hydra's handler prints the same record again
  (``[date][lightning...][INFO] - ...``). Inside a Hydra job Lightning's handlers are removed, so Hydra's
  handler prints each record once (and its file handler keeps it in the run's log). Lightning's tips about its
  cloud products are dropped, and so are the warnings that torch's and Lightning's own internals emit about each
  other (nothing a user can act on).
- :class:`TerminalProgressBar`: Rich's bar, without the ``Epoch 0/-2`` it shows for a step-limited run.
- :class:`LineProgress`: when the output is not a terminal (SLURM, ``nohup``, ``ablate --background``) a bar
  would print nothing until it ends; this prints one line every ``log_every_n_steps`` optimiser steps, one per
  validation and one at the end of test and predict.
- :class:`ModelSummaryTable`: Rich's model summary without the FLOPs column and "Total FLOPs: 0" (the
  FLOPs are counted only when the module has an ``example_input_array``, which a Batch-taking module has not).
- :class:`ItemProgress`: progress of ``data generate`` and ``predict``: Rich bars in a terminal, else lines.
"""

from __future__ import annotations

import logging
import sys
import time
import warnings
from collections.abc import Mapping
from typing import Any, TextIO

import lightning as L
from lightning.pytorch.callbacks import RichModelSummary, RichProgressBar
from lightning.pytorch.callbacks.progress import ProgressBar

log = logging.getLogger("lfplatform")

# Messages of Lightning and torch about their own internals: a user of lfplatform cannot act on them.
_INTERNAL_WARNINGS = (r"`isinstance\(treespec, LeafSpec\)` is deprecated",)


class _DropTips(logging.Filter):
    """Drops Lightning's "💡 Tip: ..." advertisements (litlogger, litmodels)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("💡 Tip:")


def configure_console_logging() -> None:
    """Call inside a Hydra job (Hydra's handlers are on the root logger): see the module docstring."""
    root = logging.getLogger()
    if root.handlers:
        for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
            logger = logging.getLogger(name)
            for handler in list(logger.handlers):
                logger.removeHandler(handler)
            logger.propagate = True
    tips = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not any(isinstance(f, _DropTips) for f in tips.filters):
        tips.addFilter(_DropTips())
    for message in _INTERNAL_WARNINGS:
        warnings.filterwarnings("ignore", message=message)


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default stdout) is an interactive terminal."""
    stream = sys.stdout if stream is None else stream
    return bool(getattr(stream, "isatty", lambda: False)())


class TerminalProgressBar(RichProgressBar):
    """Rich's progress bar; a run limited by steps (max_epochs -1) shows ``Epoch N`` instead of ``Epoch N/-2``."""

    def _get_train_description(self, current_epoch: int) -> str:
        description = f"Epoch {current_epoch}"
        if self.trainer.max_epochs is not None and self.trainer.max_epochs > 0:
            description += f"/{self.trainer.max_epochs - 1}"
        if len(self.validation_description) > len(description):
            description = f"{description:{len(self.validation_description)}}"
        return description


def _metric_text(metrics: Mapping[str, Any]) -> str:
    parts = []
    for name, value in metrics.items():
        if isinstance(value, float):
            parts.append(f"{name} {value:.4g}")
        elif isinstance(value, (int, str)):
            parts.append(f"{name} {value}")
    return ", ".join(parts)


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


class LineProgress(ProgressBar):
    """Progress as log lines, for output that is not a terminal.

    ``step 50/900 (epoch 0): train/loss 3.21, 1.9 steps/s, elapsed 0:00:26, left 0:07:27``; after each
    validation ``validation at step 50: 12 batches in 0:00:04``; at the end of test and predict one line with
    the batch count. ``every_n_steps`` lines apart (the trainer's ``log_every_n_steps``).
    """

    def __init__(self, every_n_steps: int) -> None:
        super().__init__()
        self.every_n_steps = max(1, int(every_n_steps))
        self._enabled = True
        self._started = 0.0
        self._first_step = 0
        self._stage_started = 0.0
        self._batches = 0

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._started, self._first_step = time.perf_counter(), trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx) -> None:
        step, total = trainer.global_step, trainer.max_steps
        if not self._enabled or not trainer.is_global_zero or step == 0:
            return
        if step % self.every_n_steps and step != total:
            return
        elapsed = time.perf_counter() - self._started
        rate = (step - self._first_step) / elapsed if elapsed > 0 else 0.0
        line = f"step {step}/{total} (epoch {trainer.current_epoch})" if total and total > 0 else f"step {step}"
        metrics = _metric_text({k: v for k, v in self.get_metrics(trainer, pl_module).items() if k != "v_num"})
        if metrics:
            line += f": {metrics}"
        line += f", {rate:.2f} steps/s, elapsed {_duration(elapsed)}"
        if total and total > 0 and rate > 0:
            line += f", left {_duration((total - step) / rate)}"
        log.info(line)

    def _start_stage(self, *_: Any) -> None:
        self._stage_started, self._batches = time.perf_counter(), 0

    def _count_batch(self, *_: Any, **__: Any) -> None:
        self._batches += 1

    def _end_stage(self, trainer: L.Trainer, what: str) -> None:
        if self._enabled and trainer.is_global_zero:
            batches = f"{self._batches} batch{'' if self._batches == 1 else 'es'}"
            log.info("%s: %s in %s", what, batches, _duration(time.perf_counter() - self._stage_started))

    on_validation_start = on_test_start = on_predict_start = _start_stage
    on_validation_batch_end = on_test_batch_end = on_predict_batch_end = _count_batch

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking:
            self._end_stage(trainer, f"validation at step {trainer.global_step}")

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._end_stage(trainer, "test")

    def on_predict_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._end_stage(trainer, "predict")


def progress_callback(every_n_steps: int, stream: TextIO | None = None) -> ProgressBar:
    """:class:`TerminalProgressBar` when ``stream`` (stdout) is a terminal, else :class:`LineProgress`."""
    return TerminalProgressBar(leave=True) if is_terminal(stream) else LineProgress(every_n_steps)


class ModelSummaryTable(RichModelSummary):
    """Rich's model summary: layer name, type and parameters, and the parameter totals (no FLOPs, no mode)."""

    @staticmethod
    def summarize(summary_data, total_parameters: int, trainable_parameters: int, model_size: float,
                  total_training_modes: dict[str, int], total_flops: int, **summarize_kwargs: Any) -> None:
        from lightning.pytorch.utilities.model_summary import get_formatted_model_size, get_human_readable_count
        from rich import get_console
        from rich.table import Table

        columns = dict(summary_data)
        table = Table(header_style=summarize_kwargs.get("header_style", "bold magenta"))
        shown = [name for name in ("Name", "Type", "Params") if name in columns]
        table.add_column(" ", style="dim")
        for name in shown:
            table.add_column(name, justify="right" if name == "Params" else "left", no_wrap=name == "Name")
        for index, row in enumerate(zip(*(columns[name] for name in shown))):
            table.add_row(str(index), *row)
        console = get_console()
        console.print(table)
        trainable = get_human_readable_count(int(trainable_parameters)).strip()
        frozen = get_human_readable_count(int(total_parameters - trainable_parameters)).strip()
        console.print(f"parameters: {trainable} trainable, {frozen} non-trainable, {get_formatted_model_size(model_size)} MB")


class ItemProgress:
    """Progress over named tasks (``update(task, done, total)``): Rich bars in a terminal, else one log line per
    update. Use as a context manager."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.terminal = is_terminal(stream)
        self._progress = None
        self._tasks: dict[str, Any] = {}

    def __enter__(self) -> "ItemProgress":
        if self.terminal:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn())
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def update(self, task: str, done: int, total: int | None, unit: str = "") -> None:
        if self._progress is None:
            of_total = f"/{total}" if total is not None else ""
            log.info("%s: %d%s%s", task, done, of_total, f" {unit}" if unit else "")
            return
        if task not in self._tasks:
            self._tasks[task] = self._progress.add_task(task, total=total)
        self._progress.update(self._tasks[task], completed=done, total=total)
