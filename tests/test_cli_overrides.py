"""The CLI's rewriting of the command line for Hydra, and the loggers and callbacks built from their configs."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from lfplatform.cli import hydra_overrides
from lfplatform.training.commands import ConfigValueError, build_callbacks, build_loggers

from conftest import run_cli


def test_a_plus_on_a_defaults_list_group_is_dropped_sweeps_included():
    assert hydra_overrides(["+fusion=early", "+head=multiclass", "+curriculum=none", "+data=sim_small"]) == [
        "fusion=early", "head=multiclass", "curriculum=none", "data=sim_small"]
    assert hydra_overrides(["-m", "+fusion=choice(early,late)", "fusion=glob(*)"]) == [
        "-m", "fusion=choice(early,late)", "fusion=glob(*)"]
    # not a group choice: kept as typed (Hydra or check_added_keys judge it)
    assert hydra_overrides(["+fusion.channels=8", "++fusion=early", "+foo=1", "~fusion"]) == [
        "+fusion.channels=8", "++fusion=early", "+foo=1", "~fusion"]


def test_any_trainer_argument_is_set_or_added():
    assert hydra_overrides(["trainer.fast_dev_run=true", "trainer.max_steps=3", "trainer.runtime.compile=true"]) == [
        "++trainer.fast_dev_run=true", "++trainer.max_steps=3", "trainer.runtime.compile=true"]
    assert hydra_overrides(["trainer.not_an_argument=1"]) == ["trainer.not_an_argument=1"]
    assert hydra_overrides(["trainer=gpu", "--cfg", "job"]) == ["trainer=gpu", "--cfg", "job"]


def test_loggers_from_target_configs(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    assert [type(x).__name__ for x in build_loggers(OmegaConf.create({"logger": None}), tmp_path)] == ["ResumableCSVLogger"]
    tensorboard = OmegaConf.create(
        {"logger": {"_target_": "lightning.pytorch.loggers.TensorBoardLogger", "name": "tensorboard", "version": ""}})
    loggers = build_loggers(tensorboard, tmp_path)
    assert [type(x).__name__ for x in loggers] == ["ResumableCSVLogger", "TensorBoardLogger"]
    assert Path(loggers[1].log_dir) == tmp_path / "tensorboard"
    disabled = {"logger": {"_target_": "lightning.pytorch.loggers.WandbLogger", "mode": "disabled"}}
    assert len(build_loggers(OmegaConf.create(disabled), tmp_path)) == 1
    with pytest.raises(ConfigValueError, match="logger._target_=nope.Logger"):
        build_loggers(OmegaConf.create({"logger": {"_target_": "nope.Logger"}}), tmp_path)


def test_callbacks_from_target_configs(tmp_path):
    from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

    cfg = OmegaConf.create({"callbacks": {
        "best": {"_target_": "lightning.pytorch.callbacks.ModelCheckpoint", "monitor": "val/AP/vehicle", "mode": "max"},
        "stop": {"_target_": "lightning.pytorch.callbacks.EarlyStopping", "monitor": "val/loss", "patience": 2},
        "dropped": None,
    }})
    best, stop = build_callbacks(cfg, tmp_path)
    assert isinstance(best, ModelCheckpoint) and best.dirpath == str(tmp_path / "checkpoints")
    assert (best.monitor, best.mode) == ("val/AP/vehicle", "max")
    assert isinstance(stop, EarlyStopping) and stop.patience == 2
    with pytest.raises(ConfigValueError, match="callbacks.bad needs a _target_"):
        build_callbacks(OmegaConf.create({"callbacks": {"bad": {"monitor": "x"}}}), tmp_path)
    with pytest.raises(ConfigValueError, match="callbacks.bad: torch.nn.Identity is not a Lightning Callback"):
        build_callbacks(OmegaConf.create({"callbacks": {"bad": {"_target_": "torch.nn.Identity"}}}), tmp_path)


def test_fast_dev_run_and_logger_arguments_without_plus(tmp_path, dataset_cache):
    result = run_cli(["fit", "trainer.fast_dev_run=true", "logger.entity=team", "logger.tags=[a,b]",
                      "+fusion=early", "--cfg", "job"], tmp_path, dataset_cache)
    assert result.returncode == 0, result.stderr[-3000:]
    job = OmegaConf.create(result.stdout)
    assert job.trainer.fast_dev_run is True and job.logger.entity == "team" and job.fusion.name == "early"


@pytest.mark.slow
def test_sweeps_with_choice_glob_and_range(tmp_path, dataset_cache):
    """`-m` with Hydra's sweep syntax, the network groups included (it used to fail: "unknown fusion 'choice(early'")."""
    fast = ["debug=fdr", "logger=csv", "data.source.workers=1"]
    result = run_cli(["fit", "-m", "+fusion=choice(early,late)", *fast, "run_name=choice"], tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    result = run_cli(["fit", "-m", "fusion=glob(la*)", "seed=range(1,3)", *fast, "run_name=globrange"],
                     tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    jobs = {}
    for run in ("choice", "globrange"):
        for overrides in sorted((tmp_path / "outputs" / "multirun" / run).glob("*/.hydra/overrides.yaml")):
            jobs.setdefault(run, []).append(sorted(o for o in OmegaConf.load(overrides) if o.split("=")[0] in
                                                   ("fusion", "seed")))
            assert (overrides.parents[1] / "metrics_val.json").is_file()
            # a fast_dev_run leaves no checkpoint for a later ckpt_path=last to pick
            assert not list(overrides.parents[1].glob("checkpoints/*.ckpt"))
    assert jobs == {"choice": [["fusion=early"], ["fusion=late"]],
                    "globrange": [["fusion=late", "seed=1"], ["fusion=late", "seed=2"]]}
