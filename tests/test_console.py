"""What a run prints when its output is not a terminal: every line once, no tips or placeholders, progress
as lines (``fit``, ``data generate``)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections import Counter

import pytest

from conftest import REPO, TINY_RUN

HYDRA_PREFIX = re.compile(r"^\[[^\]]+\]\[[^\]]+\]\[[A-Z]+\] - ")
NOISE = ("Epoch 0/-2", "litlogger", "Total FLOPs", "FLOPs", "anonymous setting", "LeafSpec")


def _run(args: list[str], cwd, cache) -> str:
    env = {**os.environ, "WANDB_MODE": "disabled", "LFPLATFORM_CACHE": str(cache), "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")])}
    for name in ("LFPLATFORM_COMMAND", "LFPLATFORM_FILLED_DEFAULTS"):
        env.pop(name, None)
    done = subprocess.run([sys.executable, "-m", "lfplatform", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout + done.stderr


def _messages(output: str) -> list[str]:
    """Log and print lines without Hydra's date/logger prefix (tables and blank lines left out)."""
    lines = [HYDRA_PREFIX.sub("", line).strip() for line in output.splitlines()]
    return [line for line in lines if line and not line.startswith(("|", "┃", "│", "┏", "┡", "└", "#"))]


def _assert_clean(output: str) -> None:
    messages = _messages(output)
    repeated = [line for line, count in Counter(messages).items() if count > 1]
    assert not repeated, repeated
    assert not [line for line in messages if line.startswith("INFO: ")], "Lightning's own handler printed"
    for noise in NOISE:
        assert noise not in output, noise


@pytest.mark.slow
def test_fit_prints_each_line_once_and_progress_as_lines(tmp_path, dataset_cache):
    overrides = [item for item in TINY_RUN if not item.startswith(("trainer.max_steps", "trainer.val_check",
                                                                    "trainer.log_every"))]
    output = _run(["fit", *overrides, "trainer.max_steps=2", "trainer.val_check_interval=2",
                   "trainer.log_every_n_steps=1", "trainer.limit_val_batches=1", "run_name=console"],
                  tmp_path, dataset_cache)
    _assert_clean(output)
    messages = _messages(output)
    assert any(re.match(r"step 1/2 \(epoch 0\): train/loss [\d.]+, [\d.]+ steps/s", m) for m in messages), messages
    assert any(m.startswith("step 2/2") for m in messages)
    assert any(re.match(r"validation at step 2: 1 batch in \d:\d\d:\d\d", m) for m in messages)
    assert "Seed set to 42" in messages  # Lightning's info lines still come, once
    assert "parameters: " in output and "trainable" in output


@pytest.mark.slow
def test_data_generate_shows_progress_per_scene(tmp_path, dataset_cache):
    output = _run(["data", "generate", "data=sim_small", "data.source.num_scenes.train=2", "data.source.num_scenes.val=1",
                   "data.source.num_scenes.test=1", "data.source.sim.num_sweeps=6", "data.source.workers=1",
                   f"out={tmp_path / 'sim'}"], tmp_path, dataset_cache)
    _assert_clean(output)
    messages = _messages(output)
    assert "simulating train: 1/2 scenes" in messages and "simulating train: 2/2 scenes" in messages, messages
    assert "simulating test: 1/1 scenes" in messages


def test_a_step_limited_run_shows_its_epoch_without_a_negative_total():
    from types import SimpleNamespace

    from lfplatform.training.console import TerminalProgressBar

    bar = TerminalProgressBar()
    bar._trainer = SimpleNamespace(max_epochs=-1)
    assert bar._get_train_description(0).strip() == "Epoch 0"
    bar._trainer = SimpleNamespace(max_epochs=3)
    assert bar._get_train_description(1).strip() == "Epoch 1/2"
