"""Bad inputs, as a careless or hostile user gives them (issue 15): every mistake in what the user typed or
handed in ends in one line ``lfplatform <command>: error: ...`` and exit code 2, no traceback (``--verbose``
adds it); a checkpoint carrying a pickled payload is refused before any of it runs; ``last.ckpt`` is the latest
state; bad scenes, foreign dataset folders and damaged caches are named, refused or repaired.

The CLI cases run ``lfplatform.cli.main`` in this process (a few seconds each would add up to minutes as
subprocesses); one case runs the installed command. docs/reliability.md lists the cases and their outcomes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import sys
from pathlib import Path

import lightning  # noqa: F401  (imported here: its log handler binds the stream of the first capture)
import numpy as np
import pytest
import torch

from conftest import TINY_RUN, run_cli
from lfplatform.cli import main
from lfplatform.errors import CheckpointError, UserError, one_line

# A planted checkpoint's payload would create this file when unpickled.
PAYLOAD_MARKER = "payload-ran"


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def write_payload_checkpoint(path: Path, marker: Path) -> Path:
    """A checkpoint that looks like lfplatform's but runs `touch marker` when loaded with weights_only=False."""
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": {}, "loops": {}, "hyper_parameters": {"config": {"payload": _Payload(marker)}}}, path)
    return path


# ---------------------------------------------------------------------------------------------- the CLI, in process
@dataclasses.dataclass
class Result:
    code: int
    out: str
    err: str

    def one_line_error(self) -> str:
        """The error is one line, the last of stderr (log lines may come before it), and there is no traceback."""
        assert self.code == 2, (self.code, self.err[-3000:])
        assert "Traceback" not in self.err, self.err[-3000:]
        lines = [line for line in self.err.strip().splitlines() if line.strip()]
        errors = [line for line in lines if "error" in line.lower()]
        assert len(errors) == 1 and errors[0] == lines[-1], self.err[-3000:]
        return lines[-1]


@pytest.fixture
def cli(tmp_path, monkeypatch, capfd, dataset_cache):
    """``cli(args) -> Result``: ``lfplatform ARGS`` run in this process, in tmp_path."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("LFPLATFORM_CACHE", str(dataset_cache))
    monkeypatch.setenv("WANDB_MODE", "disabled")
    for name in ("HYDRA_FULL_ERROR", "LFPLATFORM_VERBOSE", "LFPLATFORM_COMMAND"):
        monkeypatch.setenv(name, "")  # so that what main() sets is undone after the test
        monkeypatch.delenv(name)
    monkeypatch.setattr(sys, "argv", ["lfplatform"])

    def run(args: list[str]) -> Result:
        for name in ("LFPLATFORM_COMMAND", "LFPLATFORM_VERBOSE"):
            os.environ.pop(name, None)
        capfd.readouterr()
        code, handlers = 0, logging.root.handlers[:]
        try:
            main(list(args))
        except SystemExit as exit_request:
            code = exit_request.code if isinstance(exit_request.code, int) else 1
        finally:
            logging.root.handlers = handlers  # Hydra's handlers write to this run's captured streams
        captured = capfd.readouterr()
        return Result(code, captured.out, captured.err)

    return run


FIT = ["fit", *TINY_RUN, "trainer.max_steps=1"]
MCAP = ["data.num_workers=0", "logger=csv", "trainer.max_steps=1"]

# (case id, arguments, what the one line must say). Each would otherwise train, evaluate or generate data.
CONFIG_CASES = [
    ("fusion.channels=0", [*FIT, "fusion.channels=0"], ["channels must be an integer >= 1, got 0"]),
    ("fusion.name=nope", [*FIT, "fusion.name=nope"], ["unknown fusion 'nope'", "proposed"]),
    ("+fusion=nope", ["fit", "+fusion=nope"], ["unknown fusion 'nope'", "early"]),
    ("+curriculum=nope", ["fit", "+curriculum=nope"], ["unknown curriculum 'nope'", "uncertainty"]),
    ("+head=nope", ["fit", "+head=nope"], ["unknown head 'nope'", "multiclass"]),
    ("data=nope", ["fit", "data=nope"], ["unknown data 'nope'", "sim_small"]),
    ("model=nope", ["fit", "model=nope"], ["unknown model 'nope'", "small"]),
    ("trainer=nope", ["fit", "trainer=nope"], ["unknown trainer 'nope'", "cpu"]),
    ("logger=nope", ["fit", "logger=nope"], ["unknown logger 'nope'", "csv"]),
    ("experiment=nope", ["fit", "experiment=nope"], ["unknown experiment 'nope'", "paper_atg4d"]),
    ("data.batch_size=0", [*FIT, "data.batch_size=0"], ["batch_size >= 1", "got 0"]),
    ("data.num_workers=-1", [*FIT, "data.num_workers=-1"], ["num_workers >= 0"]),
    ("data.num_sweeps=0", [*FIT, "data.num_sweeps=0"], ["num_sweeps >= 1"]),
    ("data.future_interval=0", [*FIT, "data.future_interval=0"], ["future_interval > 0"]),
    ("data.sensor=nosuch", [*FIT, "data.sensor=nosuch"], ["data.sensor", "unknown sensor preset 'nosuch'", "hdl32e"]),
    ("data.sensor.width=0", [*FIT, "data.sensor={name:x,elevations_deg:[1,0],width:0}"], ["data.sensor", "width >= 1"]),
    ("data.sensor unknown field", [*FIT, "data.sensor={name:x,elevations_deg:[1,0],width:8,beams:2}"],
     ["data.sensor", "unknown sensor fields ['beams']"]),
    ("data.augment.rotation_deg=500", [*FIT, "data.augment.rotation_deg=500"], ["rotation_deg must lie in [0, 180]"]),
    ("data.source.num_scenes.train=0", [*FIT, "data.source.num_scenes.train=0"], ["num_scenes"]),
    ("data.source.seed=-1", [*FIT, "data.source.seed=-1"], ["seed >= 0"]),
    ("data.source.workers=0", [*FIT, "data.source.workers=0"], ["workers >= 1"]),
    ("data=mcap without a root", ["fit", *MCAP, "data=mcap"], ["mcap source needs data.source.root"]),
    ("data=mcap, root missing", ["fit", *MCAP, "data=mcap", "data.source.root=/nonexistent/logs"],
     ["/nonexistent/logs is not a folder"]),
    ("data=nuscenes, root missing", ["fit", "data=nuscenes", "data.root=/nonexistent/nuscenes", "logger=csv"],
     ["/nonexistent/nuscenes", "not a folder"]),
    ("model.backbone.channels=0", [*FIT, "model.backbone.channels=0"], ["RangeUNet: channels must be an integer >= 1"]),
    ("curriculum.epsilon=0", [*FIT, "curriculum.epsilon=0"], ["epsilon must be a finite scale > 0"]),
    ("evaluation.roi=moon", [*FIT, "evaluation.roi=moon"], ["unknown RoI preset 'moon'", "atg4d"]),
    ("model.loss.cls_normalizer=all", [*FIT, "model.loss.cls_normalizer=all"],
     ["model.loss.cls_normalizer must be one of valid, foreground"]),
    ("model.loss.object_weight=points", [*FIT, "model.loss.object_weight=points"],
     ["model.loss.object_weight must be one of object, capped, pixel"]),
    ("model.loss.mean_gradient=beta", [*FIT, "model.loss.mean_gradient=beta"],
     ["model.loss.mean_gradient must be one of kl, equalised"]),
    ("model.loss.box_gradient=monodis", [*FIT, "model.loss.box_gradient=monodis"],
     ["model.loss.box_gradient must be one of joint, disentangled"]),
    ("model.loss.heading_weight=-1", [*FIT, "model.loss.heading_weight=-1"],
     ["model.loss.heading_weight must be a finite weight >= 0"]),
    ("head.rotation_init=random", [*FIT, "head.rotation_init=random"],
     ["rotation_init must be one of azimuth, zero"]),
    ("head.initial_offset=-1", [*FIT, "head.initial_offset=-1"], ["initial_offset must be a finite number of metres >= 0"]),
    ("model.loss.lambda_reg=abc", [*FIT, "model.loss.lambda_reg=abc"],
     ["model.loss.lambda_reg must be a finite number >= 0, got 'abc'"]),
    ("head.motion_scale=abc", [*FIT, "head.motion_scale=abc"], ["motion_scale must be a finite number of metres > 0"]),
    ("head.motion_branch=own", [*FIT, "head.motion_branch=own"], ["motion_branch must be one of shared, separate"]),
    ("motion_state_weight without the logit", [*FIT, "model.loss.motion_state_weight=1"],
     ["model.loss.motion_state_weight > 0 needs a head with a moving logit; set head.motion_state=true"]),
    ("head.motion_state=maybe", [*FIT, "head.motion_state=maybe"], ["motion_state must be true or false, got 'maybe'"]),
    ("fusion.range_change=maybe", [*FIT, "fusion.range_change=maybe"], ["range_change must be true or false, got 'maybe'"]),
    ("range_change with one sweep", [*FIT, "fusion.range_change=true", "data.num_sweeps=1"],
     ["range_change compares previous sweeps with the current one; it needs num_sweeps >= 2, got 1"]),
    ("motion_gate without the logit", [*FIT, "model.postprocess.motion_gate=0.5"],
     ["model.postprocess.motion_gate > 0 needs the head's moving logit; set head.motion_state=true or the gate to 0"]),
    ("motion_gate out of range", [*FIT, "head.motion_state=true", "model.postprocess.motion_gate=2"],
     ["model.postprocess.motion_gate must lie in [0, 1], got 2"]),
    ("centre_gradient_weight with joint",
     [*FIT, "model.loss.box_gradient=joint", "model.loss.centre_gradient_weight=2"],
     ["model.loss.centre_gradient_weight needs model.loss.box_gradient=disentangled"]),
    ("model/loss=nope", [*FIT, "model/loss=nope"], ["unknown model/loss 'nope'", "cpu"]),
    ("evaluation.headline_level=LEVEL_3", [*FIT, "evaluation.headline_level=LEVEL_3"],
     ["evaluation.headline_level must name one of evaluation.levels"]),
    ("curriculum.anneal_fraction=0", [*FIT, "curriculum.anneal_fraction=0"], ["anneal_fraction must lie in (0, 1]"]),
    ("data.val_sample_stride=0", [*FIT, "data.val_sample_stride=0"], ["data.val_sample_stride must be >= 1"]),
    ("evaluation.forecast=nope", [*FIT, "evaluation.forecast=nope"], ["evaluation.forecast=nope is not a forecast"]),
    ("trainer.precision=banana", [*FIT, "trainer.precision=banana"], ["invalid trainer config", "banana"]),
    ("trainer.max_steps=abc", [*FIT, "trainer.max_steps=abc"], ["trainer.max_steps must be an integer", "'abc'"]),
    ("trainer.log_every_n_steps=1.5", [*FIT, "trainer.log_every_n_steps=1.5"], ["trainer.log_every_n_steps must be an integer"]),
    ("trainer.accelerator=tpu9", [*FIT, "trainer.accelerator=tpu9"], ["invalid trainer config", "tpu9"]),
    ("seed=abc", [*FIT, "seed=abc"], ["seed must be an integer, got 'abc'"]),
    ("seed=-5", [*FIT, "seed=-5"], ["seed must lie in [0, 4.29497e+09], got -5"]),
    ("model.optimizer.name=sgdx", [*FIT, "model.optimizer.name=sgdx"], ["unknown optimizer 'sgdx'", "adamw"]),
    ("model.optimizer.lr=-1", [*FIT, "model.optimizer.lr=-1"], ["model.optimizer.lr must lie in (0, inf), got -1"]),
    ("model.optimizer.weight_decay=abc", [*FIT, "model.optimizer.weight_decay=abc"], ["model.optimizer.weight_decay must be a number"]),
    ("model.scheduler.decay=nope", [*FIT, "model.scheduler.decay=nope"], ["unknown lr decay 'nope'", "cosine"]),
    ("model.scheduler.warmup_steps=-3", [*FIT, "model.scheduler.warmup_steps=-3"], ["model.scheduler.warmup_steps must lie in [0, inf)"]),
    ("model.scheduler.gamma=0", [*FIT, "model.scheduler.gamma=0"], ["model.scheduler.gamma must lie in (0, 1]"]),
    ("model.postprocess.score_threshold=abc", [*FIT, "model.postprocess.score_threshold=abc"], ["model.postprocess.score_threshold must be a number"]),
    ("model.postprocess.nms_iou=5", [*FIT, "model.postprocess.nms_iou=5"], ["model.postprocess.nms_iou must lie in [0, 1], got 5"]),
    ("model.postprocess.max_objects=0", [*FIT, "model.postprocess.max_objects=0"], ["model.postprocess.max_objects must lie in [1, inf)"]),
    ("model.postprocess.score=best", [*FIT, "model.postprocess.score=best"], ["model.postprocess.score=best: use auto", "probability or localised"]),
    ("model.postprocess.localisation_tolerance=0", [*FIT, "model.postprocess.localisation_tolerance=0"], ["model.postprocess.localisation_tolerance must lie in (0, inf)"]),
    ("evaluation.forecast_times=abc", [*FIT, "evaluation.forecast_times=abc"], ["evaluation.forecast_times must be a non-empty list"]),
    ("evaluation.forecast_times=[9.0]", [*FIT, "evaluation.forecast_times=[9.0]"], ["9 s, beyond the 3 s the model forecasts"]),
    ("evaluation.ap_iou.vehicle=2", [*FIT, "evaluation.ap_iou.vehicle=2"], ["evaluation.ap_iou.vehicle must lie in (0, 1], got 2"]),
    ("evaluation.forecast_recall.vehicle=abc", [*FIT, "evaluation.forecast_recall.vehicle=abc"], ["evaluation.forecast_recall.vehicle must be a number"]),
    ("evaluation.forecast_iou=0", [*FIT, "evaluation.forecast_iou=0"], ["evaluation.forecast_iou must lie in (0, 1]"]),
    ("evaluation.log_images=-1", [*FIT, "evaluation.log_images=-1"], ["evaluation.log_images must lie in [0, inf)"]),
    ("checkpoint_every_n_steps=-1", [*FIT, "checkpoint_every_n_steps=-1"], ["checkpoint_every_n_steps must be an integer >= 0"]),
    ("Hydra: could not override", [*FIT, "fusion.chanels=3"],
     ["Could not override 'fusion.chanels': fusion has no 'chanels' (did you mean fusion.channels?)"]),
    ("Hydra: could not override a top key", [*FIT, "chkpt_path=x"],
     ["Could not override 'chkpt_path': the config has no 'chkpt_path' (did you mean ckpt_path?)"]),
    ("Hydra: could not override, no near key", [*FIT, "evaluation.zzz=1"], ["evaluation has no 'zzz' (its keys are", "roi"]),
    ("Hydra: could not override in a sweep", ["fit", "-m", *TINY_RUN, "evaluation.rooi=a,b"], ["Could not override 'evaluation.rooi'"]),
    ("Hydra: override syntax", [*FIT, "foo==bar"], ["Error parsing override 'foo==bar'"]),
    ("Hydra: unknown interpolation", [*FIT, "seed=${nosuch}"], ["Interpolation key 'nosuch' not found"]),
    ("Hydra: delete a missing key", [*FIT, "~data.nosuch"], ["Could not delete", "data.nosuch"]),
    ("+foo=1", [*FIT, "+foo=1"], ["+foo=1 adds a key that nothing reads", "the config has no 'foo'"]),
    ("+evaluation.rooi=atg4d", [*FIT, "+evaluation.rooi=atg4d"], ["evaluation has no 'rooi'", "did you mean evaluation.roi?"]),
    ("+fusion.chanels=3", [*FIT, "+fusion.chanels=3"], ["fusion has no 'chanels'", "fusion.channels"]),
    ("+data.sensor.width=3", [*FIT, "+data.sensor.width=3"], ["data.sensor is a value, not a section"]),
    ("+seed.x=1", [*FIT, "+model.nosuch.deep=1"], ["model has no 'nosuch'"]),
    ("run_name=../..", [*FIT, "run_name=../.."], ["run_name=../..: a run name is one folder name under output_root"]),
    ("run_name=/tmp/x", [*FIT, "run_name=/tmp/x"], ["a run name is one folder name"]),
    ("run_name=ok,..", ["fit", "-m", *TINY_RUN, "run_name=ok,.."], ["a run name is one folder name"]),
    ("ckpt_path missing", [*FIT, "ckpt_path=/nonexistent/x.ckpt"], ["ckpt_path=/nonexistent/x.ckpt: no such checkpoint file"]),
    ("validate without ckpt_path", ["validate", *TINY_RUN], ["validate needs a checkpoint"]),
    ("test ckpt_path=last, no runs", ["test", *TINY_RUN, "ckpt_path=last"], ["no run with checkpoints/last.ckpt"]),
    ("predict without ckpt_path", ["predict", *TINY_RUN], ["predict needs a checkpoint"]),
    ("data generate: unknown preset", ["data", "generate", "data=nosuch", "out=gen"], ["unknown data 'nosuch'", "sim_small"]),
    ("data generate: no out", ["data", "generate"], ["out=DIR"]),
    ("data generate: not simulated", ["data", "generate", "data=mcap", "out=gen"], ["not simulated"]),
    ("data generate: bad option", ["data", "generate", "data.source.num_scenes.val=0", "out=gen"], ["num_scenes"]),
    ("data generate: no subcommand", ["data", "make"], ["lfplatform data generate", "lfplatform data export"]),
    ("data export: no out", ["data", "export"], ["lfplatform data export: error", "out=DIR"]),
    ("data export: not a split", ["data", "export", "input=valid", "out=logs"], ["input=valid", "train, val, test"]),
    ("unknown command", ["train"], ["unknown command 'train'", "fit"]),
    ("plugins: unknown subcommand", ["plugins", "remove"], ["lfplatform plugins list"]),
]


@pytest.mark.parametrize("args,expected", [case[1:] for case in CONFIG_CASES], ids=[case[0] for case in CONFIG_CASES])
def test_config_mistake_is_one_line_exit_2(cli, tmp_path, args, expected):
    line = cli(args).one_line_error()
    for text in expected:
        assert text in line, line
    assert not list(tmp_path.glob("outputs/*/checkpoints/*.ckpt"))  # nothing trained


def test_added_keys_that_are_read_are_accepted(cli):
    # +trainer.* goes to Lightning (which checks it), ++ forces an addition, group choices are not keys
    # (validate without a checkpoint fails only after the config, data, model and trainer are built)
    line = cli(["validate", *TINY_RUN, "+trainer.limit_test_batches=2", "++extra_note=x", "+fusion=early"]).one_line_error()
    assert "validate needs a checkpoint" in line


def test_verbose_adds_the_traceback_and_keeps_the_line_and_code(cli):
    for args in ([*FIT, "data.batch_size=0", "--verbose"], ["fit", "+fusion=nope", "--verbose"],
                 [*FIT, "fusion.chanels=3", "--verbose"], ["ablate", "--jobs", "0", "--verbose"],
                 ["bench", "--sensors", "hdl99", "--verbose"],
                 ["export", "ckpt_path=last", "format=onnx", "output_root=nowhere", "--verbose"]):
        result = cli(args)
        assert result.code == 2 and "Traceback" in result.err, (args, result.err[-2000:])
        assert result.err.strip().splitlines()[-1].startswith(f"lfplatform {args[0]}: error: ")
        without = cli(args[:-1])
        assert without.code == 2 and len(without.err.strip().splitlines()) == 1, (args, without.err[-2000:])


def test_a_bug_is_not_reported_as_a_user_error(cli, monkeypatch):
    from lfplatform.training import commands

    def broken(command, cfg):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(commands, "run", broken)
    with pytest.raises(ZeroDivisionError):
        cli([*FIT])


@pytest.mark.parametrize("code,text", [(28, "No space left on device"), (13, "Permission denied"), (30, "Read-only file system")])
def test_a_full_disk_or_forbidden_folder_is_one_line(cli, monkeypatch, code, text):
    from lfplatform.training import commands

    def full(command, cfg):
        raise OSError(code, os.strerror(code), "/data/run/checkpoints/last.ckpt")

    monkeypatch.setattr(commands, "run", full)
    line = cli([*FIT]).one_line_error()
    assert text in line and "/data/run/checkpoints/last.ckpt" in line and "output_root" in line


def test_one_line_collapses_worker_tracebacks_and_omegaconf_detail():
    worker = ("Caught DataConfigError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
              '  File "x.py", line 1, in f\n    raise DataConfigError("a.mcap was recorded with sensor x")\n'
              "lfplatform.data.datamodule.DataConfigError: a.mcap was recorded with sensor x\n")
    assert one_line(worker) == "a.mcap was recorded with sensor x"
    assert one_line("Key 'x' is not in struct\n    full_key: a.x\n    object_type=dict") == "Key 'x' is not in struct"


# ---------------------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("command", ["validate", "test", "predict", "fit"])
def test_a_payload_checkpoint_is_refused_and_runs_nothing(cli, tmp_path, command):
    marker = tmp_path / PAYLOAD_MARKER
    planted = write_payload_checkpoint(tmp_path / "evil.ckpt", marker)
    before = planted.read_bytes()
    line = cli([command, *TINY_RUN, f"ckpt_path={planted}"]).one_line_error()
    assert "refused" in line and "posix.system" in line and str(planted) in line
    assert not marker.exists()
    assert planted.read_bytes() == before
    # the payload is real: an unsafe load runs it
    torch.load(planted, weights_only=False)
    assert marker.exists()


def test_a_payload_planted_as_the_newest_last_ckpt_is_refused(cli, tmp_path):
    marker = tmp_path / PAYLOAD_MARKER
    write_payload_checkpoint(tmp_path / "outputs" / "planted" / "checkpoints" / "last.ckpt", marker)
    for command in ("fit", "validate"):
        line = cli([command, *TINY_RUN, "ckpt_path=last"]).one_line_error()
        assert "refused" in line and "planted" in line
    assert not marker.exists()


def test_a_payload_checkpoint_is_refused_by_the_installed_command(tmp_path, dataset_cache):
    marker = tmp_path / PAYLOAD_MARKER
    planted = write_payload_checkpoint(tmp_path / "evil.ckpt", marker)
    result = run_cli(["validate", *TINY_RUN, f"ckpt_path={planted}"], tmp_path, dataset_cache)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert "refused" in result.stderr.strip().splitlines()[-1]
    assert not marker.exists()


def _not_checkpoints(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    import zipfile

    files = {}
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    files["a text file"] = (text, "is not a readable PyTorch checkpoint")
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    files["an empty file"] = (empty, "is not a readable PyTorch checkpoint")
    archive = tmp_path / "archive.ckpt"
    with zipfile.ZipFile(archive, "w") as stream:
        stream.writestr("a", "b")
    files["a zip of something else"] = (archive, "is not a readable PyTorch checkpoint")
    plain = tmp_path / "list.ckpt"
    torch.save([1, 2, 3], plain)
    files["a tensor file that is no checkpoint"] = (plain, "is not an lfplatform checkpoint (no state_dict)")
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, foreign)
    files["another program's checkpoint"] = (foreign, "is not an lfplatform checkpoint (no run config)")
    return files


def test_files_that_are_no_checkpoint_are_refused(cli, tmp_path):
    for what, (path, expected) in _not_checkpoints(tmp_path).items():
        line = cli(["validate", *TINY_RUN, f"ckpt_path={path}"]).one_line_error()
        assert expected in line and str(path) in line, (what, line)


def test_weights_without_training_state_cannot_be_resumed(cli, tmp_path):
    path = tmp_path / "weights.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"config": {}}}, path)
    line = cli([*FIT, f"ckpt_path={path}"]).one_line_error()
    assert "no training state to resume" in line


def test_load_checkpoint_reads_plain_containers_only(tmp_path):
    from lfplatform.training.commands import load_checkpoint

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "hyper_parameters": {"config": {"data": {"sensor": "small"}}}}, good)
    assert load_checkpoint(good)["hyper_parameters"]["config"]["data"]["sensor"] == "small"
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(write_payload_checkpoint(tmp_path / "bad.ckpt", tmp_path / PAYLOAD_MARKER))
    assert issubclass(CheckpointError, UserError)
    assert not (tmp_path / PAYLOAD_MARKER).exists()


# ---------------------------------------------------------------------------------------------- last.ckpt
class _WorseningModel:
    """A BoringModel whose val/loss rises at every validation (so the best checkpoint stays the first)."""

    @staticmethod
    def make():
        from lightning.pytorch.demos.boring_classes import BoringModel

        class Worsening(BoringModel):
            validations = 0

            def on_validation_epoch_end(self) -> None:
                type(self).validations += 1
                self.log("val/loss", float(self.validations))

        return Worsening()


class _KillAtStep:
    """Stands for kill -9: raises at the start of optimiser step ``step``."""

    def __new__(cls, step: int):
        from lightning.pytorch.callbacks import Callback

        class Kill(Callback):
            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
                if trainer.global_step == step:
                    raise RuntimeError("killed")

        return Kill()


def _fit_until_killed(tmp_path: Path, kill_at: int, val_every: int, every_n_steps: int | None) -> dict:
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint

    from lfplatform.training.checkpointing import LastCheckpoint

    checkpoints = tmp_path / "checkpoints"
    trainer = L.Trainer(
        default_root_dir=str(tmp_path), max_steps=20, val_check_interval=val_every, check_val_every_n_epoch=None,
        limit_val_batches=1, num_sanity_val_steps=0, logger=False, enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[ModelCheckpoint(dirpath=str(checkpoints), filename="best-{step}", monitor="val/loss", mode="min",
                                   save_top_k=1, save_last=False),
                   LastCheckpoint(checkpoints, every_n_steps=every_n_steps), _KillAtStep(kill_at)],
    )
    with pytest.raises(RuntimeError, match="killed"):
        trainer.fit(_WorseningModel.make())
    assert not list(checkpoints.glob(".*.partial"))
    return torch.load(checkpoints / "last.ckpt", weights_only=True)


def test_last_ckpt_is_the_latest_validation_even_when_val_loss_got_worse(tmp_path):
    # validations at 3, 6, 9 (val/loss 1, 2, 3), killed at step 10: resume from 9, not from 3
    assert _fit_until_killed(tmp_path, kill_at=10, val_every=3, every_n_steps=None)["global_step"] == 9


def test_last_ckpt_every_n_steps(tmp_path):
    assert _fit_until_killed(tmp_path, kill_at=5, val_every=100, every_n_steps=2)["global_step"] == 4


def test_checkpoint_every_n_steps_must_be_a_count():
    from lfplatform.training.checkpointing import LastCheckpoint

    with pytest.raises(ValueError, match="checkpoint_every_n_steps"):
        LastCheckpoint("x", every_n_steps=-2)


# ---------------------------------------------------------------------------------------------- scenes and logs
def _logs_config(root: Path, sensor, **overrides) -> dict:
    cfg = {"sensor": sensor.to_dict(), "num_sweeps": 3, "future_steps": 2, "future_interval": 0.3, "batch_size": 64,
           "num_workers": 0, "augment": {"enabled": False},
           "source": {"name": "mcap", "root": str(root), "splits": {s: f"{s}/*.mcap" for s in ("train", "val", "test")}}}
    cfg.update(overrides)
    return cfg


def _write(root: Path, split: str, name: str, scene) -> Path:
    from lfplatform.data.mcap import write_scene

    (root / split).mkdir(parents=True, exist_ok=True)
    return write_scene(scene, root / split / name)


def test_a_log_recorded_with_another_sensor_is_refused_naming_both(tmp_path):
    from lfplatform.data import LaserFlowDataModule
    from lfplatform.data.datamodule import DataConfigError
    from test_samples import SENSOR, make_scene

    narrow = make_scene("narrow")
    narrow.sensor = dataclasses.replace(SENSOR, name="narrow", width=360)
    path = _write(tmp_path, "val", "narrow.mcap", narrow)
    for split in ("val", "train"):  # refused in training too: every range image would be wrong
        if split == "train":
            _write(tmp_path, "train", "narrow.mcap", narrow)
        with pytest.raises(DataConfigError) as caught:
            LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))._dataset(split)
        message = str(caught.value)
        assert "360 columns" in message and "720 columns" in message and "lfplatform.sensor" in message
        assert "narrow" in message and "data.sensor=" in message
    assert path.name in message
    # the log's own sensor as data.sensor is accepted
    assert len(LaserFlowDataModule.from_config(_logs_config(tmp_path, narrow.sensor))._dataset("val")) > 0


def test_a_log_of_a_preset_sensor_names_the_preset(tmp_path):
    from lfplatform.data import LaserFlowDataModule
    from lfplatform.data.datamodule import DataConfigError
    from lfplatform.data.sensor import SensorSpec
    from test_samples import SENSOR, make_scene

    scene = make_scene("as_hdl32e")
    scene.sensor = SensorSpec.preset("hdl32e")
    _write(tmp_path, "val", "a.mcap", scene)
    with pytest.raises(DataConfigError, match="set data.sensor=hdl32e"):
        LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))._dataset("val")


def _scene_with_ring(name: str, ring_value: int):
    from test_samples import make_scene

    scene = make_scene(name)
    for sweep in scene.sweeps:
        sweep.ring = np.full(len(sweep.points), ring_value, dtype=np.int16)
    return scene


def test_an_out_of_range_ring_skips_the_scene_in_training_and_fails_evaluation(tmp_path, caplog):
    from lfplatform.data import LaserFlowDataModule
    from lfplatform.data.datamodule import SceneLoadError
    from test_samples import SENSOR

    _write(tmp_path, "train", "good.mcap", _scene_with_ring("good", 3))
    bad = _write(tmp_path, "train", "bad.mcap", _scene_with_ring("bad", SENSOR.height + 4))
    _write(tmp_path, "val", "bad.mcap", _scene_with_ring("bad", SENSOR.height + 4))
    dm = LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))
    with caplog.at_level(logging.WARNING):
        train = dm._dataset("train")
    assert train.skipped == 1 and str(bad) in caplog.text and f"ring index {SENSOR.height + 4}" in caplog.text
    assert {train.paths[i].name for i in train.scene_ids} == {"good.mcap"}
    batch = next(iter(dm.train_dataloader()))  # trains on the rest
    assert batch.batch_size == len(train)
    with pytest.raises(SceneLoadError, match=r"ring index 25 outside \[0, 21\)"):
        dm._dataset("val")


def test_two_logs_with_one_scene_name_are_an_error_not_a_merge(tmp_path):
    from lfplatform.data import LaserFlowDataModule
    from lfplatform.data.datamodule import DataConfigError
    from test_samples import SENSOR, make_scene

    first = _write(tmp_path, "val", "a.mcap", make_scene("drive"))
    second = _write(tmp_path, "val", "b.mcap", make_scene("drive"))
    with pytest.raises(DataConfigError) as caught:
        LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))._dataset("val")
    assert str(first) in str(caught.value) and str(second) in str(caught.value) and "'drive'" in str(caught.value)
    # predict over the split too
    dm = LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))
    dm.predict_split = "val"
    with pytest.raises(DataConfigError, match="share frame ids"):
        list(dm.predict_scenes())


def test_two_lazily_indexed_scenes_with_one_name_are_an_error(tmp_path):
    from lfplatform.data.datamodule import DataConfigError, SceneSampleDataset
    from lfplatform.data.mcap import read_scene
    from lfplatform.data.samples import SampleBuilder
    from test_samples import SENSOR, make_scene

    paths = [_write(tmp_path, "val", f"{i}.mcap", make_scene("same")) for i in range(2)]
    builder = SampleBuilder(SENSOR, num_sweeps=3, future_steps=2, future_interval=0.3)
    dataset = SceneSampleDataset(paths, read_scene, builder, num_sweeps=lambda path: 12)
    dataset[0]
    with pytest.raises(DataConfigError, match="both hold scene 'same'"):
        dataset[len(dataset) - 1]


def test_no_samples_because_every_scene_failed_names_the_cause(tmp_path):
    from lfplatform.data import LaserFlowDataModule
    from lfplatform.data.datamodule import DataConfigError
    from test_samples import SENSOR

    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "0.mcap").write_bytes(b"\x89MCAP0\r\n truncated")
    (tmp_path / "train" / "1.mcap").write_bytes(b"not an mcap")
    with pytest.raises(DataConfigError) as caught:
        LaserFlowDataModule.from_config(_logs_config(tmp_path, SENSOR))._dataset("train")
    message = str(caught.value)
    assert "2 of 2 scene(s) failed to load" in message and "0.mcap" in message and "longer scenes" not in message


# ---------------------------------------------------------------------------------------------- generated datasets
TINY_SIM = {"num_sweeps": 4, "warmup_s": 0.5, "num_vehicles": 3, "num_parked": 2, "num_pedestrians": 2,
            "num_bicycles": 1, "num_buildings": 4, "num_walls": 1, "num_poles": 2}


def _sim_options(seed: int = 3, **overrides) -> dict:
    return {"seed": seed, "workers": 1, "num_scenes": {"train": 2, "val": 1, "test": 1}, "sim": dict(TINY_SIM),
            **overrides}


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_generate_into_a_folder_made_with_other_options_is_refused_and_leaves_it_intact(tmp_path):
    from lfplatform.data.datamodule import resolve_sensor
    from lfplatform.sources.mcap import SourceConfigError
    from lfplatform.sources.simulator import generate_dataset

    out, sensor = tmp_path / "dataset", resolve_sensor("small")
    stats: dict = {}
    generate_dataset(_sim_options(seed=0), sensor, out, stats=stats)
    assert stats == {"simulated": 4, "scenes": 4}
    before = _tree(out)
    with pytest.raises(SourceConfigError, match=r"other options \(seed: 0 in the folder, 1 asked for\)"):
        generate_dataset(_sim_options(seed=1), sensor, out)
    with pytest.raises(SourceConfigError, match="num_scenes.train: 2 in the folder, 3 asked for"):
        generate_dataset(_sim_options(seed=0, num_scenes={"train": 3, "val": 1, "test": 1}), sensor, out)
    with pytest.raises(SourceConfigError, match="sensor"):
        generate_dataset(_sim_options(seed=0), resolve_sensor("small256"), out)
    assert _tree(out) == before
    # the same options again: nothing simulated, nothing changed
    stats.clear()
    generate_dataset(_sim_options(seed=0), sensor, out, stats=stats)
    assert stats["simulated"] == 0 and _tree(out) == before


def test_a_killed_generation_with_other_options_is_not_mixed_in(tmp_path, monkeypatch):
    import lfplatform.sources.simulator as simulator
    from lfplatform.data.datamodule import resolve_sensor
    from lfplatform.sources.mcap import SourceConfigError

    out, sensor = tmp_path / "dataset", resolve_sensor("small")
    real_write = simulator.write_scene
    written = []

    def killed_after_one(scene, path, **kwargs):
        if written:
            raise KeyboardInterrupt  # stands for kill -9 after the first scene
        written.append(path)
        return real_write(scene, path, **kwargs)

    monkeypatch.setattr(simulator, "write_scene", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        simulator.generate_dataset(_sim_options(seed=0), sensor, out)
    monkeypatch.setattr(simulator, "write_scene", real_write)
    assert len(list(out.rglob("*.mcap"))) == 1 and (out / "config.json").is_file()
    with pytest.raises(SourceConfigError, match="seed: 0 in the folder, 1 asked for"):
        simulator.generate_dataset(_sim_options(seed=1), sensor, out)
    stats: dict = {}
    simulator.generate_dataset(_sim_options(seed=0), sensor, out, stats=stats)  # the same options resume it
    assert stats["simulated"] == 3 and len(list(out.rglob("*.mcap"))) == 4


def test_generate_into_a_folder_of_other_files_is_refused(tmp_path):
    from lfplatform.data.datamodule import resolve_sensor
    from lfplatform.sources.mcap import SourceConfigError
    from lfplatform.sources.simulator import generate_dataset

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep me")
    with pytest.raises(SourceConfigError, match=r"not empty and holds no lfplatform dataset .*thesis.tex"):
        generate_dataset(_sim_options(), resolve_sensor("small"), tmp_path / "mine")
    assert _tree(tmp_path / "mine") == {"thesis.tex": b"keep me"}


def test_data_generate_command_refuses_other_options_in_one_line(cli, tmp_path):
    out = tmp_path / "gen"
    args = ["data", "generate", "data.source.num_scenes.train=1", "data.source.num_scenes.val=1",
            "data.source.num_scenes.test=1", "data.source.sim.num_sweeps=4", "data.source.workers=1", f"out={out}"]
    first = cli(args)
    assert first.code == 0 and "3 of 3 scenes simulated" in first.out, first.err[-2000:]
    again = cli(args)
    assert again.code == 0 and "already complete" in again.out
    line = cli([*args, "data.source.seed=7"]).one_line_error()
    assert "other options" in line and "seed" in line


def _cached_source(cache: Path):
    from lfplatform.data.datamodule import resolve_sensor
    from lfplatform.registry import SOURCE

    return SOURCE.get("simulator")(**_sim_options(), cache_dir=str(cache), sensor=resolve_sensor("small"))


def test_a_truncated_cached_scene_is_named_and_simulated_again(tmp_path, caplog):
    from lfplatform.data.mcap import read_scene

    source = _cached_source(tmp_path)
    paths = source.scenes("val") + source.scenes("train")
    intact = {p: p.read_bytes() for p in paths}
    victim = paths[1]
    victim.write_bytes(intact[victim][: len(intact[victim]) // 2])  # a truncated file, size now wrong
    with caplog.at_level(logging.WARNING):
        again = _cached_source(tmp_path).scenes("train")
    assert str(victim) in caplog.text and "simulating it again" in caplog.text
    assert [p.read_bytes() for p in again] == [intact[p] for p in again]  # deterministic: the same scene back
    assert len(read_scene(victim, sensor=source.sensor).sweeps) == 4


def test_a_corrupt_cached_scene_of_the_recorded_size_is_repaired_when_loaded(tmp_path, caplog):
    source = _cached_source(tmp_path)
    (path,) = source.scenes("val")
    intact = path.read_bytes()
    path.write_bytes(b"\0" * len(intact))  # same size, unreadable
    with caplog.at_level(logging.WARNING):
        scene = _cached_source(tmp_path).load(path)
    assert str(path) in caplog.text and "damaged" in caplog.text
    assert len(scene.sweeps) == 4 and path.read_bytes() == intact
    manifest = json.loads((path.parent / "manifest.json").read_text())
    assert manifest["sizes"] == [len(intact)]


def test_a_deleted_cached_scene_is_simulated_again(tmp_path):
    source = _cached_source(tmp_path)
    paths = source.scenes("train")
    intact = paths[0].read_bytes()
    paths[0].unlink()
    assert _cached_source(tmp_path).scenes("train") == paths and paths[0].read_bytes() == intact


# ---------------------------------------------------------------------------------------------- a trained run
@pytest.mark.slow
def test_a_trained_run_loads_safely_and_refuses_damaged_or_mismatched_checkpoints(cli, tmp_path):
    fit = cli(["fit", *TINY_RUN, "trainer.max_steps=4", "trainer.val_check_interval=2", "checkpoint_every_n_steps=1",
               "run_name=run"])
    assert fit.code == 0, fit.err[-3000:]
    last = tmp_path / "outputs" / "run" / "checkpoints" / "last.ckpt"
    checkpoint = torch.load(last, weights_only=True)  # the project's own checkpoints hold plain containers only
    assert checkpoint["global_step"] == 4 and isinstance(checkpoint["hyper_parameters"]["config"], dict)
    assert not list(last.parent.glob(".*.partial"))
    metrics = (tmp_path / "outputs" / "run" / "metrics_val.json").read_text()
    json.loads(metrics, parse_constant=lambda name: pytest.fail(f"bare {name} in metrics_val.json"))

    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    line = cli(["validate", *TINY_RUN, f"ckpt_path={truncated}"]).one_line_error()
    assert "is not a readable PyTorch checkpoint" in line and "truncated" in line

    line = cli(["validate", *TINY_RUN, "+fusion=early", f"ckpt_path={last}"]).one_line_error()
    assert "weights do not fit the model" in line
    line = cli(["predict", *TINY_RUN, "+fusion=early", f"ckpt_path={last}", "output=p.mcap"]).one_line_error()
    assert "weights do not fit the model" in line
    line = cli(["predict", *TINY_RUN, f"ckpt_path={last}", "output=p.txt"]).one_line_error()
    assert "name the file *.mcap" in line
    line = cli(["predict", *TINY_RUN, f"ckpt_path={last}", "input=nowhere.mcap", "output=p.mcap"]).one_line_error()
    assert "'nowhere.mcap' is neither a split" in line
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    line = cli(["predict", *TINY_RUN, f"ckpt_path={last}", f"input={broken}", "output=p.mcap"]).one_line_error()
    assert str(broken) in line and not (tmp_path / "p.mcap").exists()
    assert torch.load(last, weights_only=True)["global_step"] == 4  # untouched by the failed commands

    # no data on the command line: the checkpoint's (tiny) dataset is evaluated, and the log says so
    no_data = [item for item in TINY_RUN if not item.startswith("data.")]
    validated = cli(["validate", *no_data, f"ckpt_path={last}", "run_name=validated"])
    assert validated.code == 0, validated.err[-3000:]
    assert "evaluating on the checkpoint's data: simulator (seed 0, 2/1/1 scenes)" in validated.out + validated.err

    resumed = cli(["fit", *TINY_RUN, "trainer.max_steps=5", f"ckpt_path={last}", "run_name=resumed"])
    assert resumed.code == 0, resumed.err[-3000:]
    assert torch.load(tmp_path / "outputs" / "resumed" / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 5


def test_metrics_files_are_strict_json():
    from lfplatform.json_values import strict_json

    text = strict_json({"AP/vehicle": float("nan"), "l2": float("inf"), "n": 3, "t": torch.tensor(0.5), "x": [float("-inf")]})
    assert json.loads(text, parse_constant=lambda name: pytest.fail(f"bare {name}")) == {
        "AP/vehicle": None, "l2": None, "n": 3, "t": 0.5, "x": [None]}
    with pytest.raises(TypeError, match="cannot write a object to JSON"):
        strict_json({"x": object()})


# ---------------------------------------------------------------------------------------------- paths that escape
@pytest.mark.parametrize("filename", ["../outside.pcd.bin", "/etc/passwd", "sweeps/../../outside.pcd.bin"])
def test_nuscenes_filenames_outside_the_root_are_refused(tmp_path, filename):
    pytest.importorskip("nuscenes")
    from lfplatform.sources.nuscenes import NuScenesSource, NuScenesSourceError
    from test_nuscenes import SENSOR, VERSION, write_dataset

    root = write_dataset(tmp_path / "nuscenes")
    table = root / VERSION / "sample_data.json"
    records = json.loads(table.read_text())
    lidar = next(r for r in records if "LIDAR_TOP" in r["filename"])
    lidar["filename"] = filename
    table.write_text(json.dumps(records))
    (tmp_path / "outside.pcd.bin").write_bytes(np.zeros(5 * 4, np.float32).tobytes())
    with pytest.raises(NuScenesSourceError, match="points outside the dataset root"):
        NuScenesSource(SENSOR, root, version=VERSION).load("scene-0061")


def test_temporaries_left_by_a_killed_write_are_removed_when_the_split_is_generated(tmp_path):
    source = _cached_source(tmp_path)
    (path,) = source.scenes("val")
    orphan = path.parent / f".{path.name}.0123456789ab.partial"
    orphan.write_bytes(b"half a scene")
    (path.parent / "manifest.json").unlink()  # the split is generated (resumed) again
    assert _cached_source(tmp_path).scenes("val") == [path]
    assert not orphan.exists() and path.is_file()


def test_evaluation_uses_the_checkpoints_data_unless_the_command_line_chooses_data(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from lfplatform import configs_dir
    from lfplatform.training.commands import data_chosen, model_config_for

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        cfg = compose(config_name="lfplatform")
    GlobalHydra.instance().clear()
    trained = OmegaConf.to_container(cfg, resolve=True)
    trained["data"]["source"].update(seed=99, cache_dir="/the/training/machine")
    trained["data"].update(sensor="small256", num_workers=7)
    checkpoint = {"state_dict": {}, "hyper_parameters": {"config": trained}}

    evaluated = model_config_for(cfg, checkpoint, "test", overrides=["trainer.max_steps=1"])
    assert evaluated.data.source.seed == 99 and evaluated.data.sensor == "small256"
    assert evaluated.data.source.cache_dir == cfg.data.source.cache_dir and evaluated.data.num_workers == cfg.data.num_workers
    chosen = model_config_for(cfg, checkpoint, "test", overrides=["data.batch_size=3"])
    assert chosen.data.source.seed == cfg.data.source.seed and chosen.data.sensor == "small256"
    assert data_chosen(["data=nuscenes"]) and data_chosen(["+data.x=1"]) and data_chosen(["experiment=paper_atg4d"])
    assert not data_chosen(["database=1", "model.data=2"])


def test_evaluation_takes_the_command_lines_decoding_over_the_checkpoints(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from lfplatform import configs_dir
    from lfplatform.training.commands import model_config_for

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        cfg = compose(config_name="lfplatform", overrides=["model.postprocess.score=localised",
                                                           "model.postprocess.nms_iou=0.5", "model.backbone.channels=8"])
    GlobalHydra.instance().clear()
    trained = OmegaConf.to_container(cfg, resolve=True)
    trained["model"]["backbone"]["channels"] = 32
    trained["model"]["postprocess"] = {"score_threshold": 0.2, "bandwidth": 1.0, "nms_iou": 0.3, "max_objects": 200}
    checkpoint = {"state_dict": {}, "hyper_parameters": {"config": trained}}

    evaluated = model_config_for(cfg, checkpoint, "validate", overrides=[
        "model.postprocess.score=localised", "model.postprocess.nms_iou=0.5", "model.backbone.channels=8"])
    assert evaluated.model.postprocess.score == "localised" and evaluated.model.postprocess.nms_iou == 0.5
    assert evaluated.model.postprocess.score_threshold == 0.2  # not on the command line: the checkpoint's
    assert evaluated.model.backbone.channels == 32  # the architecture is the checkpoint's
    unchanged = model_config_for(cfg, checkpoint, "validate", overrides=["trainer.max_steps=1"])
    assert unchanged.model.postprocess == OmegaConf.create(trained["model"]["postprocess"])
    whole = model_config_for(cfg, checkpoint, "test", overrides=["model.postprocess={score: localised}"])
    assert whole.model.postprocess.score == "localised" and whole.model.postprocess.nms_iou == 0.5


# ---------------------------------------------------------------------------------------------- logs through the CLI
def _good_log(root: Path, split: str, name: str, scene_name: str | None = None) -> Path:
    from lfplatform.data.sensor import SensorSpec
    from test_samples import make_scene

    scene = make_scene(scene_name or f"{split}-{name}")
    scene.sensor = SensorSpec.preset("small")
    return _write(root, split, name, scene)


def _corrupt(kind: str, good: bytes) -> bytes:
    return {
        "empty": b"",
        "text": b"these are not the logs you are looking for\n",
        "random bytes": np.random.default_rng(0).bytes(4096),
        "first half": good[: len(good) // 2],
        "last byte missing": good[:-1],
        "magic only": good[:8],
        "garbage after the header": good[:8] + b"\0" * (len(good) - 8),
        "footer zeroed": good[:-40] + b"\0" * 40,
    }[kind]


MCAP_CLI = ["data=mcap", "data.sensor=small", "data.num_sweeps=3", "data.future_steps=2", "data.future_interval=0.5",
            "evaluation.forecast_times=[0.0,1.0]", "data.num_workers=0",
            "data.batch_size=2", "model.backbone.channels=8", "model.backbone.num_stages=2", "trainer.max_steps=1",
            "logger=csv"]


@pytest.mark.parametrize("kind", ["empty", "text", "random bytes", "first half", "last byte missing", "magic only",
                                  "garbage after the header", "footer zeroed"])
def test_a_corrupt_validation_log_is_one_line_naming_it(cli, tmp_path, kind):
    root = tmp_path / "logs"
    good = _good_log(root, "train", "0.mcap")
    _good_log(root, "train", "1.mcap")
    bad = root / "val" / "bad.mcap"
    bad.parent.mkdir()
    bad.write_bytes(_corrupt(kind, good.read_bytes()))
    before = _tree(root)
    line = cli(["fit", *MCAP_CLI, f"data.source.root={root}"]).one_line_error()
    assert str(bad) in line, line
    assert _tree(root) == before  # logs are read, never written


def test_log_problems_through_the_cli(cli, tmp_path):
    from lfplatform.data.sensor import SensorSpec
    from test_samples import make_scene

    root = tmp_path / "logs"
    _good_log(root, "train", "0.mcap")
    _good_log(root, "val", "a.mcap", scene_name="drive")
    _good_log(root, "val", "b.mcap", scene_name="drive")
    line = cli(["fit", *MCAP_CLI, f"data.source.root={root}"]).one_line_error()
    assert "both hold scene 'drive'" in line
    (root / "val" / "b.mcap").unlink()
    wide = make_scene("wide")
    wide.sensor = SensorSpec.preset("hdl32e")
    _write(root, "val", "wide.mcap", wide)
    line = cli(["fit", *MCAP_CLI, f"data.source.root={root}"]).one_line_error()
    assert "wide.mcap was recorded with sensor 'hdl32e'" in line and "set data.sensor=hdl32e" in line
    line = cli(["fit", *MCAP_CLI, f"data.source.root={root}", "data.source.splits.val=nothing/*.mcap"]).one_line_error()
    assert "no files match 'nothing/*.mcap'" in line
    line = cli(["fit", *MCAP_CLI, f"data.source.root={root}", "data.source.topics={lidar: /nope}"]).one_line_error()
    assert "/nope" in line


def test_a_kill_while_last_ckpt_is_written_leaves_the_previous_one(tmp_path, monkeypatch):
    import lightning as L

    from lfplatform.training.checkpointing import LAST, save_last_checkpoint

    trainer = L.Trainer(default_root_dir=str(tmp_path), max_steps=2, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False, limit_val_batches=0)
    trainer.fit(_WorseningModel.make())
    folder = tmp_path / "checkpoints"
    save_last_checkpoint(trainer, folder)
    before = (folder / LAST).read_bytes()

    def killed_mid_write(path, *args, **kwargs):
        Path(path).write_bytes(before[: len(before) // 3])
        raise KeyboardInterrupt  # stands for kill -9 during the write

    monkeypatch.setattr(trainer, "save_checkpoint", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        save_last_checkpoint(trainer, folder)
    assert (folder / LAST).read_bytes() == before
    assert torch.load(folder / LAST, weights_only=True)["global_step"] == 2


def test_sensors_equal_to_rounding_are_the_same_sensor():
    from lfplatform.data.datamodule import same_sensor
    from lfplatform.data.sensor import SensorSpec

    small = SensorSpec.preset("small")
    assert same_sensor(small, dataclasses.replace(small, name="renamed"))
    assert same_sensor(small, dataclasses.replace(small, elevations_deg=tuple(e + 1e-9 for e in small.elevations_deg)))
    assert not same_sensor(small, dataclasses.replace(small, width=256))
    assert not same_sensor(small, dataclasses.replace(small, max_range=small.max_range + 1))
    assert not same_sensor(small, SensorSpec.preset("hdl64e"))


def test_the_non_finite_loss_counter_survives_a_resume(tmp_path):
    import lightning as L

    from lfplatform.training.checkpointing import LAST, LastCheckpoint, TrainingCounters

    class Counting(type(_WorseningModel.make())):
        skipped_steps = 0

        def training_step(self, batch, batch_idx):
            self.skipped_steps += 1  # stands for a step skipped for a non-finite loss
            return super().training_step(batch, batch_idx)

    def trainer(max_steps: int) -> L.Trainer:
        return L.Trainer(default_root_dir=str(tmp_path), max_steps=max_steps, val_check_interval=2,
                         check_val_every_n_epoch=None, limit_val_batches=1, num_sanity_val_steps=0, logger=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[LastCheckpoint(tmp_path / "checkpoints"), TrainingCounters()])

    first = Counting()
    trainer(4).fit(first)
    assert torch.load(tmp_path / "checkpoints" / LAST, weights_only=True)[TrainingCounters.KEY] == {"skipped_steps": 4}
    resumed = Counting()
    trainer(6).fit(resumed, ckpt_path=str(tmp_path / "checkpoints" / LAST), weights_only=True)
    assert resumed.skipped_steps == 6  # 4 restored + 2 new, not 2


def test_an_error_in_a_loader_worker_keeps_its_class_and_one_line(tmp_path):
    from torch.utils.data import DataLoader

    from lfplatform.data.datamodule import DataConfigError, SampleCollator, SceneSampleDataset
    from lfplatform.data.mcap import read_scene
    from lfplatform.data.samples import SampleBuilder
    from test_samples import SENSOR, make_scene

    paths = [_write(tmp_path, "val", f"{i}.mcap", make_scene("same")) for i in range(2)]
    builder = SampleBuilder(SENSOR, num_sweeps=3, future_steps=2, future_interval=0.3)
    dataset = SceneSampleDataset(paths, read_scene, builder, num_sweeps=lambda path: 12)
    loader = DataLoader(dataset, batch_size=len(dataset), num_workers=1, collate_fn=SampleCollator(builder))
    with pytest.raises(DataConfigError) as caught:
        next(iter(loader))
    assert "Original Traceback" in str(caught.value)  # what torch hands back from the worker
    line = one_line(str(caught.value))
    assert "\n" not in line and line.startswith(str(paths[0])) and "both hold scene 'same'" in line


@pytest.mark.slow
def test_data_generate_killed_with_sigkill_then_rerun(tmp_path, dataset_cache):
    import signal
    import subprocess
    import time

    from conftest import LFPLATFORM

    out = tmp_path / "gen"
    args = ["data", "generate", "data.source.num_scenes.train=30", "data.source.num_scenes.val=1",
            "data.source.num_scenes.test=1", "data.source.sim.num_sweeps=4", "data.source.workers=1", f"out={out}"]
    env = {**os.environ, "WANDB_MODE": "disabled", "LFPLATFORM_CACHE": str(dataset_cache)}
    env.pop("LFPLATFORM_COMMAND", None)
    process = subprocess.Popen([LFPLATFORM, *args], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list((out / "train").glob("*.mcap"))) < 2:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    written = len(list((out / "train").glob("*.mcap")))
    assert 2 <= written < 30 and not (out / "train" / "manifest.json").exists()

    other = run_cli([*args, "data.source.seed=5"], tmp_path, dataset_cache)
    assert other.returncode == 2 and "other options" in other.stderr.strip().splitlines()[-1]
    assert len(list((out / "train").glob("*.mcap"))) == written  # nothing mixed in
    again = run_cli(args, tmp_path, dataset_cache)
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"{32 - written} of 32 scenes simulated" in again.stdout
    assert len(list(out.rglob("*.mcap"))) == 32 and not list(out.rglob(".*.partial"))
    from lfplatform.data.mcap import read_scene

    for path in sorted(out.rglob("*.mcap")):
        assert len(read_scene(path).sweeps) == 4


@pytest.mark.slow
def test_fit_killed_with_sigkill_resumes_from_its_latest_validation(tmp_path, dataset_cache):
    import signal
    import subprocess
    import time

    from conftest import LFPLATFORM

    args = ["fit", *TINY_RUN, "trainer.max_steps=400", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
            "run_name=killed"]
    env = {**os.environ, "WANDB_MODE": "disabled", "LFPLATFORM_CACHE": str(dataset_cache)}
    env.pop("LFPLATFORM_COMMAND", None)
    last = tmp_path / "outputs" / "killed" / "checkpoints" / "last.ckpt"
    process = subprocess.Popen([LFPLATFORM, *args], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    deadline, step = time.monotonic() + 400, -1
    while time.monotonic() < deadline and step < 6 and process.poll() is None:
        if last.is_file():
            step = torch.load(last, weights_only=True)["global_step"]  # whole at every moment (renamed into place)
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    saved = torch.load(last, weights_only=True)["global_step"]
    assert saved >= 6 and saved % 2 == 0  # a validation step: rewritten at each one, whatever val/loss did
    resumed = run_cli(["fit", *TINY_RUN, "ckpt_path=last", f"trainer.max_steps={saved + 2}",
                       "trainer.val_check_interval=2", "run_name=resumed"], tmp_path, dataset_cache)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming from outputs/killed/checkpoints/last.ckpt" in resumed.stdout + resumed.stderr
    final = tmp_path / "outputs" / "resumed" / "checkpoints" / "last.ckpt"
    assert torch.load(final, weights_only=True)["global_step"] == saved + 2
