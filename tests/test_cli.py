"""The `lfplatform` command in a subprocess, as a user runs it."""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import TINY_RUN, run_cli
from lfplatform.evaluation.prediction_log import read_prediction_log
from lfplatform.study.curves import read_series


def _one_line_error(result) -> str:
    """The error is one line, the last of stderr (log lines such as Lightning's may come before it)."""
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    errors = [line for line in lines if "error" in line.lower()]
    assert len(errors) == 1 and errors[0] == lines[-1], result.stderr
    return lines[-1]


def test_help_lists_commands(tmp_path, dataset_cache):
    result = run_cli(["--help"], tmp_path, dataset_cache)
    assert result.returncode == 0
    for command in ("fit", "validate", "test", "predict", "data generate", "plugins list", "bench"):
        assert command in result.stdout


def test_fit_help_shows_groups(tmp_path, dataset_cache):
    result = run_cli(["fit", "--help"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr
    for group in ("data", "model", "trainer", "logger", "experiment", "fusion", "curriculum", "head"):
        assert group in result.stdout


def test_unknown_command(tmp_path, dataset_cache):
    line = _one_line_error(run_cli(["train"], tmp_path, dataset_cache))
    assert "unknown command 'train'" in line and "fit" in line


def test_unknown_fusion_names_the_choices(tmp_path, dataset_cache):
    line = _one_line_error(run_cli(["fit", "+fusion=transformerzz"], tmp_path, dataset_cache))
    assert "unknown fusion 'transformerzz'" in line
    assert "early" in line and "late" in line and "proposed" in line


def test_unknown_registry_name_in_config(tmp_path, dataset_cache):
    line = _one_line_error(run_cli(["fit", *TINY_RUN, "fusion.name=nope"], tmp_path, dataset_cache))
    assert "unknown fusion 'nope'" in line and "proposed" in line


def test_invalid_config_value(tmp_path, dataset_cache):
    line = _one_line_error(run_cli(["fit", *TINY_RUN, "trainer.precision=banana"], tmp_path, dataset_cache))
    assert "precision" in line


def test_fusion_without_plus_and_bare_defaults(tmp_path, dataset_cache):
    result = run_cli(["fit", "fusion=early", "--cfg", "job"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr
    assert "name: early" in result.stdout
    result = run_cli(["fit", "--cfg", "job"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr
    for expected in ("name: proposed", "name: uncertainty", "name: vehicle"):
        assert expected in result.stdout
    result = run_cli(["fit", "+fusion=proposed", "+curriculum=uncertainty", "--cfg", "job"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr


def test_plugins_list(tmp_path, dataset_cache):
    result = run_cli(["plugins", "list"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr
    for name in ("proposed", "early", "late", "uncertainty", "weight", "vehicle", "multiclass", "simulator", "mcap"):
        assert name in result.stdout
    assert "builtin" in result.stdout


@pytest.mark.slow
def test_fit_resume_validate_test_predict(tmp_path, dataset_cache):
    fit = run_cli(["fit", *TINY_RUN, "logger=wandb", "run_name=first"], tmp_path, dataset_cache,
                  env={"WANDB_MODE": "offline"})
    assert fit.returncode == 0, fit.stdout[-3000:] + fit.stderr[-3000:]
    output = fit.stdout + fit.stderr
    assert "network: fusion=proposed curriculum=uncertainty head=vehicle" in output
    run_dir = tmp_path / "outputs" / "first"
    assert f"run directory: {run_dir.resolve()}" in fit.stdout.replace("\n", "")
    assert (run_dir / ".hydra" / "config.yaml").is_file()
    assert (run_dir / "checkpoints" / "last.ckpt").is_file()
    assert list((run_dir / "checkpoints").glob("best-*.ckpt"))
    metrics = json.loads((run_dir / "metrics_val.json").read_text())
    assert "AP/vehicle" in metrics and "vehicle/l2@3.0s" in metrics
    assert all(math.isfinite(metrics[f"pixels/centre_offset_slope_{axis}"]) for axis in ("radial", "tangential"))
    assert (run_dir / "results_val.md").is_file() and (run_dir / "results_val.json").is_file()
    assert "| AP" in fit.stdout or "AP (" in fit.stdout
    assert list((run_dir / "wandb").glob("offline-run-*")), "wandb offline run directory missing"
    assert torch.load(run_dir / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 4

    before = read_series(run_dir / "csv" / "metrics.csv")
    # resumed into its own directory, as the study runner resumes a row: the CSV log keeps the first steps' rows
    resumed = run_cli(["fit", *TINY_RUN, "ckpt_path=last", "trainer.max_steps=6", "run_name=first"], tmp_path,
                      dataset_cache)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from" in resumed.stdout + resumed.stderr
    second = run_dir / "checkpoints" / "last.ckpt"
    assert torch.load(second, weights_only=True)["global_step"] == 6
    after = read_series(run_dir / "csv" / "metrics.csv")
    assert [point for point in after["train/loss"] if point[0] < 4] == before["train/loss"]
    assert max(step for step, _ in after["train/loss"]) >= 4

    for command, stage in (("validate", "val"), ("test", "test")):
        result = run_cli([command, *TINY_RUN, f"ckpt_path={second}", f"run_name={command}"], tmp_path, dataset_cache)
        assert result.returncode == 0, result.stderr[-3000:]
        assert (tmp_path / "outputs" / command / f"metrics_{stage}.json").is_file()

    out = tmp_path / "preds.mcap"
    result = run_cli(["predict", *TINY_RUN, "ckpt_path=last", f"output={out}", "run_name=predict"], tmp_path,
                     dataset_cache)
    assert result.returncode == 0, result.stderr[-3000:]
    frames = read_prediction_log(out)
    assert frames, "no frames in the predictions log"


@pytest.mark.slow
def test_ddp_cpu_same_global_step_on_both_ranks(tmp_path, dataset_cache):
    result = run_cli(["fit", *TINY_RUN, "trainer=ddp_cpu", "trainer.max_steps=3", "trainer.val_check_interval=3",
                      "run_name=ddp"], tmp_path, dataset_cache)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-4000:]
    assert "rank 0: training finished at global step 3" in output
    assert "rank 1: training finished at global step 3" in output


@pytest.mark.slow
def test_submitit_local_launcher(tmp_path, dataset_cache):
    result = run_cli(["fit", "-m", "hydra/launcher=local", *TINY_RUN, "trainer.max_steps=2",
                      "trainer.val_check_interval=2"], tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    assert list((tmp_path / "outputs" / "multirun").glob("*/0/checkpoints/last.ckpt"))


def test_bench_help(tmp_path, dataset_cache):
    result = run_cli(["bench", "--help"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr
    assert "--quick" in result.stdout and "--sensors" in result.stdout


def test_data_generate_writes_a_readable_dataset(tmp_path, dataset_cache):
    out = tmp_path / "generated"
    result = run_cli(["data", "generate", "data.source.num_scenes.train=1", "data.source.num_scenes.val=1",
                      "data.source.num_scenes.test=1", "data.source.sim.num_sweeps=6", "data.source.workers=1",
                      f"out={out}"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr[-3000:]
    from lfplatform.data.mcap import read_scene

    files = sorted(out.rglob("*.mcap"))
    assert len(files) == 3
    assert len(read_scene(files[0]).sweeps) == 6
    line = _one_line_error(run_cli(["data", "generate"], tmp_path, dataset_cache))
    assert "out=DIR" in line
