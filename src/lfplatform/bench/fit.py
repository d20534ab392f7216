"""Section ``fit``: ``lfplatform fit`` itself at two step counts, the check that the training section's figure
agrees with what a real run does."""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lfplatform.bench.configs import compose_config
from lfplatform.bench.options import BenchSettings
from lfplatform.bench.training import THIS_TREE, data_overrides, run_train_probe


def _timed_fit(steps: int, settings: BenchSettings, folder: Path) -> float:
    """Wall seconds of ``lfplatform fit trainer.max_steps=steps`` on the benchmark's data, in a fresh process."""
    overrides = [
        f"trainer.max_steps={steps}", f"output_root={folder}", f"run_name=fit{steps}", "logger=csv",
        f"seed={settings.seed}", f"data.source.cache_dir={settings.data_cache.resolve()}",
        f"data.source.num_scenes={{train: {settings.data_scenes}, val: 1, test: 1}}",
        f"data.source.sim.num_sweeps={settings.data_sweeps}", *data_overrides(settings),
    ]  # fmt: skip
    command = [sys.executable, "-c", "import sys; from lfplatform.cli import main; main(sys.argv[1:])", "fit",
               *overrides]  # fmt: skip
    start = time.perf_counter()
    completed = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if completed.returncode != 0:
        tail = (completed.stderr or completed.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"lfplatform fit trainer.max_steps={steps} failed ({completed.returncode}): {tail[0]}")
    return seconds


def fit_section(settings: BenchSettings, log: Callable[[str], None]) -> dict[str, Any]:
    """``lfplatform fit`` itself at two step counts; samples/s from the difference (start-up and the final
    validation cancel). The training probe of this checkout runs right before and right after, so that the
    two figures it is checked against see the same load."""
    low, high = settings.fit_steps
    with tempfile.TemporaryDirectory(prefix="lfbench-fit-") as folder:
        log("fit: training probe before the fits")
        before = run_train_probe(THIS_TREE, settings, (), Path(folder) / "before.json")["samples_per_s"]
        log(f"fit: lfplatform fit at {low} and {high} steps")
        seconds = {low: _timed_fit(low, settings, Path(folder)), high: _timed_fit(high, settings, Path(folder))}
        log("fit: training probe after the fits")
        after = run_train_probe(THIS_TREE, settings, (), Path(folder) / "after.json")["samples_per_s"]
    batch_size = int(compose_config().data.batch_size)
    samples_per_s = (high - low) * batch_size / (seconds[high] - seconds[low])
    probe = statistics.mean([before, after])
    return {"steps": [low, high], "seconds": [seconds[low], seconds[high]], "batch_size": batch_size,
            "samples_per_s": samples_per_s, "probe_samples_per_s": [before, after],
            "probe_over_fit": probe / samples_per_s}  # fmt: skip

