"""Study rows and multirun jobs reach the W&B dashboard grouped, tagged and titled (compose level)."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from lfplatform import configs_dir
from lfplatform.cli import hydra_overrides
from lfplatform.study import runner
from lfplatform.study.definition import load_study
from lfplatform.training.commands import with_sweep_job_identity

STUDY = """\
name: grouped
seeds: [0, 3]
common: [data=simbench]
rows:
  base: {label: Base}
  early: {label: Early, overrides: [+fusion=early]}
  z: {label: Z, evaluate: early, overrides: [evaluation.forecast=zero_motion]}
"""


def _compose(overrides: list[str], **kwargs):
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
            return compose(config_name="lfplatform", overrides=overrides, **kwargs)
    finally:
        GlobalHydra.instance().clear()


def test_study_commands_group_and_tag_each_row_and_seed_on_wandb(tmp_path):
    path = tmp_path / "study.yaml"
    path.write_text(STUDY)
    study = load_study(str(path))
    fit = runner.fit_arguments(study, study.rows["early"], 3, tmp_path, ["logger=wandb"])
    test = runner.test_arguments(study, study.rows["z"], 3, tmp_path, ["logger=wandb"])
    assert "run_tags=['study:grouped','row:early','seed:3','stage:fit']" in fit
    assert "run_group='grouped/z'" in test
    for arguments, row, stage in ((fit, "early", "fit"), (test, "z", "test")):
        cfg = _compose(hydra_overrides(arguments[1:]))
        logger = OmegaConf.to_container(cfg.logger, resolve=True)
        assert logger["group"] == f"grouped/{row}"
        assert logger["tags"] == ["study:grouped", f"row:{row}", "seed:3", f"stage:{stage}"]
        assert logger["name"] == f"grouped/{row}/seed3/{stage}"
    # TensorBoard takes none of them (its run directories already separate the rows)
    cfg = _compose(hydra_overrides(runner.fit_arguments(study, study.rows["base"], 0, tmp_path, ["logger=tensorboard"])[1:]))
    assert set(OmegaConf.to_container(cfg.logger)) == {"_target_", "name", "version"}


def test_a_plain_wandb_run_has_no_group_or_tags():
    logger = OmegaConf.to_container(_compose(["logger=wandb"]).logger, resolve=True)
    assert (logger["group"], logger["tags"], logger["name"]) == (None, [], None)


def test_multirun_jobs_are_titled_and_tagged_by_their_overrides(tmp_path):
    cfg = _compose(["logger=wandb", "fusion=early", "seed=1", f"hydra.run.dir={tmp_path}", "hydra.mode=MULTIRUN"],
                   return_hydra_config=True)
    assert cfg.hydra.job.override_dirname == "fusion=early,logger=wandb,seed=1"
    options = with_sweep_job_identity(OmegaConf.to_container(cfg.logger, resolve=True), cfg.hydra)
    assert options["name"] == "fusion=early,logger=wandb,seed=1"
    assert options["tags"] == ["fusion=early,logger=wandb,seed=1"]
    named = with_sweep_job_identity({"name": "mine", "tags": ["a"]}, cfg.hydra)
    assert named == {"name": "mine", "tags": ["a", "fusion=early,logger=wandb,seed=1"]}
    single = _compose(["logger=wandb", "seed=1"], return_hydra_config=True)
    assert with_sweep_job_identity({"name": None, "tags": []}, single.hydra) == {"name": None, "tags": []}
    assert with_sweep_job_identity({"name": None}, None) == {"name": None}
