"""The reproduction study: its definition composes into the paper's rows, the zero-motion reference, the report's
numbers and verdicts, the lock, and (slow) a tiny study run end to end, resumed and rerun."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from lfplatform import configs_dir
from lfplatform.cli import hydra_overrides
from lfplatform.decode.zero_motion import apply_forecast, hold_still
from lfplatform.evaluation.tables import write_results
from lfplatform.metrics import ForecastL2AtRecall
from lfplatform.study.definition import StudyDefinitionError, load_study
from lfplatform.study.report import BEGIN, END, collect, ordering_verdict, table_markdown, write_report
from lfplatform.study.runner import (StudyBusyError, StudyLock, lock_holder, row_state, run_order, seed_directory,
                                     study_status)

from conftest import LFPLATFORM, TINY_RUN, run_cli

PAPER_ROWS = {
    "Early Fusion", "No Transformer Network", "Global Ego-Motion Feature", "Proposed Method", "No Uncertainty",
    "No Learning Curriculum", "Weight-based Curriculum", "Multi-Class",
}


def _compose(overrides: list[str]):
    GlobalHydra.instance().clear()
    normalised = hydra_overrides(overrides)  # study rows are CLI overrides (+fusion=early)
    with initialize_config_dir(config_dir=configs_dir(), version_base="1.3"):
        return compose(config_name="lfplatform", overrides=normalised)


@pytest.mark.parametrize("name, data_seed, loss, mean_gradient", [
    ("simbench", 2027, "foreground", "equalised"), ("simbench-2026-12-17", 2027, "foreground", "equalised"),
    ("simbench-v1", 2026, "valid", "kl"), ("simbench-full", 2026, "valid", "kl")])
def test_shipped_study_rows_compose_into_the_paper_ablations(name, data_seed, loss, mean_gradient):
    study = load_study(name)
    ours = {"No Range Change"} if name == "simbench" else set()  # the current study also measures the range change
    assert {row.label for row in study.rows.values() if row.trained} == PAPER_ROWS | ours
    assert len(study.seeds) >= (2 if name == "simbench-v1" else 3)
    configs = {key: _compose([*study.common, *row.overrides]) for key, row in study.rows.items()}
    proposed = configs["proposed"]
    assert proposed.data.source.name == "simulator" and proposed.data.source.seed == data_seed
    # the current study trains with the CPU recipe, the first one and the paper-size one with the paper's loss
    assert proposed.model.loss.cls_normalizer == loss
    assert proposed.model.loss.mean_gradient == mean_gradient
    if name == "simbench":  # the current study runs the default recipe of `lfplatform fit`
        default = _compose(["data=simbench", "model=small"])
        assert proposed.model == default.model and proposed.fusion == default.fusion
        assert proposed.fusion.range_change is True and proposed.model.backbone.num_stages == 5
        assert configs["no_range_change"].fusion.range_change is False
    elif name != "simbench-full":  # the recorded CPU studies keep the recipe their documented tables were run with
        assert proposed.model.backbone.num_stages == 3 and proposed.model.loss.heading_weight == 0.0
        assert proposed.fusion.range_change is False
    assert (proposed.fusion.name, proposed.curriculum.name, proposed.head.name) == ("proposed", "uncertainty", "vehicle")
    assert proposed.fusion.ego_motion_frame == "local" and proposed.model.loss.uncertainty is True
    assert configs["early_fusion"].fusion.name == "early"
    assert configs["no_transformer"].fusion.name == "late"
    assert configs["global_ego_motion"].fusion.ego_motion_frame == "global"
    assert configs["no_uncertainty"].model.loss.uncertainty is False
    assert configs["no_curriculum"].curriculum.name == "none"
    assert configs["weight_curriculum"].curriculum.name == "weight"
    assert configs["multiclass"].head.name == "multiclass"
    assert study.rows["zero_motion"].evaluate == "proposed"
    assert configs["zero_motion"].evaluation.forecast == "zero_motion"
    if name in ("simbench", "simbench-2026-12-17"):  # the paper's ranking on the proposed checkpoint, beside No Uncertainty
        assert study.rows["proposed_probability"].evaluate == "proposed"
        assert configs["proposed_probability"].model.postprocess.score == "probability"
        assert configs["no_uncertainty"].model.postprocess.score == "auto"  # = probability without scales
    # Each ablation changes one thing: every other row composes to the proposed config but for its own change.
    base = OmegaConf.to_container(proposed, resolve=False)
    for key, cfg in configs.items():
        differing = {k for k, v in OmegaConf.to_container(cfg, resolve=False).items() if v != base[k]}
        assert len(differing) <= 1, (key, differing)


@pytest.mark.parametrize("data, sensor, sweeps", [("simbench", "hdl64e384", 160), ("simbench-v1", "small256", 50)])
def test_simbench_splits_are_disjoint_scenes_with_a_fixed_seed(data, sensor, sweeps):
    from lfplatform.sources.simulator import scene_seed

    cfg = _compose([f"data={data}"])
    counts = cfg.data.source.num_scenes
    seeds = [scene_seed(cfg.data.source.seed, split, i) for split in ("train", "val", "test") for i in range(counts[split])]
    assert len(set(seeds)) == len(seeds) == counts.train + counts.val + counts.test
    assert cfg.data.sensor == sensor and cfg.data.source.sim.num_sweeps == sweeps


def test_simbench_scenes_give_the_full_horizon_to_most_samples():
    """The benchmark's design rule: >= 80 % of samples have the 3 s target (5 input sweeps, 30 future sweeps)."""
    cfg = _compose(["data=simbench"])
    sweeps, history = cfg.data.source.sim.num_sweeps, cfg.data.num_sweeps - 1
    horizon = round(cfg.data.future_steps * cfg.data.future_interval * 10)  # 10 Hz sensor
    assert (sweeps - history - horizon) / (sweeps - history) >= 0.8


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, message",
    [
        ("rows: {a: {label: A}}\ntables: [{title: T, rows: [b], classes: [vehicle]}]\n", "unknown row 'b'"),
        ("rows: {a: {label: A}, z: {evaluate: y}}\n", "evaluates 'y', which is not a trained row"),
        ("seeds: []\nrows: {a: {}}\n", "seeds must be a non-empty list"),
        ("rows: {a: {label: A, override: [x]}}\n", "may have label, overrides and evaluate"),
        ("rows: {a: {}}\nsteps: 3\n", "unknown keys ['steps']"),
        ("rows: {'a/b': {}}\n", "must be letters, digits"),
        ("seeds: [0, 0]\nrows: {a: {}}\n", "distinct integers"),
        ("rows: {a: {}, b: {}}\norderings: [{better: a, worse: b, metric: vehicle/l2@3s}]\n", "is not [LEVEL/]AP/<class> or"),
        ("rows: {a: {}, z: {evaluate: [a]}}\n", "evaluate names one trained row"),
        ("rows: {a: {}}\ntables: [{title: T, rows: [{a: A, b: B}]}]\n", "a table row is a row key or"),
    ],
)
def test_bad_study_files_name_the_problem(tmp_path, text, message):
    with pytest.raises(StudyDefinitionError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_study(str(_write(tmp_path, text)))


def test_unknown_study_lists_the_shipped_ones():
    with pytest.raises(StudyDefinitionError, match="available: simbench, simbench-2026-12-17, simbench-full, simbench-v1"):
        load_study("nope")


def test_zero_motion_holds_the_t0_box_and_scores_the_ground_truth_motion():
    steps = 7
    times = torch.arange(steps, dtype=torch.float32) * 0.5
    start = torch.tensor([[10.0, 5.0]])
    velocity = torch.tensor([[2.0, -1.0]])
    trajectory = start.unsqueeze(1) + velocity.unsqueeze(1) * times.view(1, steps, 1)  # (1, T+1, 2)
    box = torch.tensor([[10.0, 5.0, 4.0, 2.0, 0.3]])
    frame = {"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([1]), "trajectory": trajectory,
             "yaw": torch.linspace(0.3, 0.9, steps).view(1, steps), "scale": torch.ones(1, steps, 2)}
    held = hold_still(frame)
    assert torch.equal(held["trajectory"], start.unsqueeze(1).expand(1, steps, 2))
    assert torch.allclose(held["yaw"], torch.full((1, steps), 0.3))
    assert frame["trajectory"] is trajectory and not torch.equal(frame["trajectory"], held["trajectory"])
    assert apply_forecast([frame], "model")[0] is frame
    with pytest.raises(ValueError, match="evaluation.forecast must be one of model, zero_motion"):
        apply_forecast([frame], "constant_velocity")

    metric = ForecastL2AtRecall(recall=1.0, times=(0.0, 1.0, 3.0))
    target = {"boxes": box, "labels": torch.tensor([1]), "trajectory": trajectory, "valid": torch.ones(1, steps, dtype=torch.bool)}
    metric.update([held], [target])
    result = metric.compute()
    speed = math.hypot(2.0, -1.0)
    for t in (0.0, 1.0, 3.0):
        assert result[f"vehicle/l2@{t}s"].item() == pytest.approx(speed * t, abs=1e-5)


# ------------------------------------------------------------------------------------------------ report

STUDY_TEXT = """\
name: fake
seeds: [0, 1, 2]
rows:
  good: {label: Good}
  bad: {label: Bad}
  ref: {label: Reference, evaluate: good, overrides: [evaluation.forecast=zero_motion]}
tables:
  - {title: Table A, rows: [bad, {good: Good Method}, ref], classes: [vehicle]}
calibration: [good]
orderings:
  - {better: good, worse: bad, metric: vehicle/l2@3.0s}
  - {better: bad, worse: good, metric: vehicle/l2@3.0s}
  - {better: good, worse: ref, metric: AP/vehicle}
  - {better: good, worse: bad, metric: AP/vehicle}
"""

# (AP, L2 at 0/1/3 s in metres) per row and seed
FAKE = {
    "good": {0: (0.50, 0.20, 0.40, 1.00), 1: (0.60, 0.22, 0.42, 1.10), 2: (0.55, 0.18, 0.38, 0.90)},
    "bad": {0: (0.40, 0.25, 0.50, 1.20), 1: (0.45, 0.24, 0.55, 1.30), 2: (0.60, 0.23, 0.45, 1.40)},
    "ref": {0: (0.50, 0.20, 0.60, 1.50), 1: (0.70, 0.22, 0.65, 1.60)},
}


def _fake_study(tmp_path: Path):
    study = load_study(str(_write(tmp_path, STUDY_TEXT)))
    root = tmp_path / "out"
    for key, seeds in FAKE.items():
        for seed, (ap, l0, l1, l3) in seeds.items():
            metrics = {"AP/vehicle": ap, "vehicle/l2@0.0s": l0, "vehicle/l2@1.0s": l1, "vehicle/l2@3.0s": l3,
                       "vehicle/recall": 0.8, "model/parameters": 1234.0}
            test_dir = seed_directory(root, key, seed) / "test"
            write_results(test_dir, "test", metrics, ["vehicle"])
            (seed_directory(root, key, seed) / "timing.json").write_text(json.dumps({"fit_seconds": 60.0 * (seed + 1)}))
            if key == "good":
                from lfplatform.evaluation.calibration_file import write_calibration

                levels = torch.linspace(0.05, 0.95, 10)
                write_calibration(test_dir / "calibration_test.json",
                                  {"expected": levels, "observed": levels.expand(2, 7, 10), "num_samples": torch.full((7,), 5),
                                   "miscalibration": torch.tensor(0.0)}, 0.5)
    return study, root


def test_report_tables_are_mean_and_sample_std_over_seeds(tmp_path):
    study, root = _fake_study(tmp_path)
    results = collect(study, root)
    assert [e["seed"] for e in results["ref"]] == [0, 1]
    table = table_markdown(study.tables[0], results, (0.0, 1.0, 3.0))
    good = np.array(list(FAKE["good"].values()))
    mean, std = good.mean(0), good.std(0, ddof=1)
    expected = (f"| Good Method | {100 * mean[0]:.1f} ± {100 * std[0]:.1f} | {100 * mean[1]:.0f} ± {100 * std[1]:.0f} | "
                f"{100 * mean[2]:.0f} ± {100 * std[2]:.0f} | {100 * mean[3]:.0f} ± {100 * std[3]:.0f} | 3 |")
    assert expected in table
    lines = table.splitlines()
    assert [line.split("|")[1].strip() for line in lines[4:]] == ["Bad", "Good Method", "Reference"]


def test_ordering_verdicts_pair_seeds(tmp_path):
    study, root = _fake_study(tmp_path)
    results = collect(study, root)
    holds, reversed_claim, tie_and_loss, mixed = (ordering_verdict(o, results) for o in study.orderings)
    assert holds[0] == "holds" and "per seed: +20.0, +20.0, +50.0" in holds[1]
    assert reversed_claim[0] == "does not hold"
    # AP good - ref on the shared seeds: 0.0 and -0.1: no seed supports the claim
    assert tie_and_loss[0] == "does not hold" and "per seed: +0.0, -10.0" in tie_and_loss[1]
    # AP good - bad: +10, +15, -5 points
    assert mixed[0] == "mixed across seeds"


def test_report_keeps_text_outside_the_markers_and_writes_the_calibration_png(tmp_path):
    study, root = _fake_study(tmp_path)
    target = tmp_path / "docs" / "results.md"
    target.parent.mkdir()
    target.write_text(f"# Mine\n\nintro\n\n{BEGIN}\nold numbers\n{END}\n\n## Discussion\nkept\n")
    assert write_report(study, root, target, logger="csv") == (target, 0)
    text = target.read_text()
    assert text.startswith("# Mine\n\nintro\n\n") and text.endswith("## Discussion\nkept\n")
    assert "old numbers" not in text and "### Table A" in text and "**holds**" in text
    png = tmp_path / "docs" / "results_calibration_good.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "](results_calibration_good.png)" in text
    write_report(study, root, target, logger="csv")
    assert target.read_text() == text


def test_report_tables_reach_the_dashboard(tmp_path):
    study, root = _fake_study(tmp_path)
    assert write_report(study, root, tmp_path / "r.md", logger="tensorboard")[1] == 1
    events = list((root / "report" / "tensorboard").glob("events.out.tfevents.*"))
    assert events
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(events[0]), size_guidance={"tensors": 0, "images": 0})
    accumulator.Reload()
    assert "study_table1/results/text_summary" in accumulator.Tags()["tensors"]
    assert "study/calibration_good" in accumulator.Tags()["images"]


def _level_metrics(ap1, ap2, l2_1, l2_2, moving, zero_moving):
    metrics = {}
    for prefix, ap, l2 in (("", ap1, l2_1), ("LEVEL_1/", ap1, l2_1), ("LEVEL_2/", ap2, l2_2)):
        metrics.update({f"{prefix}AP/vehicle": ap, f"{prefix}vehicle/l2@3.0s": l2, f"{prefix}vehicle/recall": 0.8})
    for prefix in ("", "LEVEL_1/"):  # no motion split on LEVEL_2 here
        metrics.update({f"{prefix}vehicle/l2@3.0s/moving": moving, f"{prefix}vehicle/l2@3.0s/zero_motion_moving": zero_moving,
                        f"{prefix}vehicle/l2@3.0s/static": 0.5, f"{prefix}vehicle/displacement@3.0s/moving_pred": 4.0,
                        f"{prefix}vehicle/displacement@3.0s/moving_true": 10.0})
    return metrics


def test_orderings_are_checked_on_each_level_and_moving_vehicles_against_their_zero_motion(tmp_path):
    from lfplatform.study.report import motion_markdown, orderings_markdown, with_zero_motion_ratios

    study = load_study(str(_write(tmp_path, """\
seeds: [0, 1]
rows: {good: {label: Good}, bad: {label: Bad}}
orderings:
  - {better: good, worse: bad, metric: vehicle/l2@3.0s}
  - {better: good, worse: bad, metric: LEVEL_2/AP/vehicle}
  - {better: good, worse: bad, metric: vehicle/l2@3.0s/moving_vs_zero_motion}
""")))
    assert [(o.level, o.at_level("LEVEL_2").metric) for o in study.orderings] == [
        (None, "LEVEL_2/vehicle/l2@3.0s"), ("LEVEL_2", "LEVEL_2/AP/vehicle"),
        (None, "LEVEL_2/vehicle/l2@3.0s/moving_vs_zero_motion")]
    # LEVEL_1: good has the lower L2 on both seeds; LEVEL_2: the higher L2 on both; AP LEVEL_2 good > bad
    metrics = {("good", 0): _level_metrics(0.5, 0.4, 1.0, 2.0, 6.0, 12.0), ("good", 1): _level_metrics(0.5, 0.4, 1.2, 2.2, 9.0, 10.0),
               ("bad", 0): _level_metrics(0.3, 0.2, 1.5, 1.5, 8.0, 10.0), ("bad", 1): _level_metrics(0.3, 0.2, 1.4, 1.6, 8.0, 8.0)}
    results = {key: [{"seed": seed, "metrics": with_zero_motion_ratios(metrics[key, seed]), "timing": {}} for seed in (0, 1)]
               for key in ("good", "bad")}
    assert results["good"][1]["metrics"]["vehicle/l2@3.0s/moving_vs_zero_motion"] == pytest.approx(0.9)
    assert "LEVEL_2/vehicle/l2@3.0s/moving_vs_zero_motion" not in results["good"][1]["metrics"]  # no reference there
    table = orderings_markdown(study, results)
    assert "| Claim | Metric | LEVEL_1 | LEVEL_2 |" in table
    assert ("| Good beats Bad | vehicle/l2@3.0s | **holds**: margin 35.0 ± 21.2 cm (per seed: +50.0, +20.0) | "
            "**does not hold**: margin -55.0 ± 7.1 cm (per seed: -50.0, -60.0) |") in table
    assert "| Good beats Bad | AP/vehicle | - | **holds**: margin 20.0 ± 0.0 pp (per seed: +20.0, +20.0) |" in table
    # moving / zero motion: good 0.5, 0.9; bad 0.8, 1.0 -> margins +30 and +10 points; LEVEL_2 has no motion split
    assert ("| Good beats Bad | vehicle/l2@3.0s/moving_vs_zero_motion | **holds**: margin 20.0 ± 14.1 % of zero motion "
            "(per seed: +30.0, +10.0) | **not measured** |") in table
    assert "Claims per verdict: LEVEL_1: holds 2; LEVEL_2: holds 1, does not hold 1, not measured 1." in table

    motion = motion_markdown(study, results, 3.0)
    good_row = next(line for line in motion.splitlines() if line.startswith("| Good |"))
    # moving L2 (6, 9) m, zero motion (12, 10) m: ratios 0.5 and 0.9 per seed
    assert good_row.startswith("| Good | 750 ± 212 | 1100 ± 141 | 0.70 ± 0.28 | 4.0 ± 0.0 / 10.0 ± 0.0 | 50 ± 0 |")
    assert good_row.endswith("| 50.0 ± 0.0 | 80 ± 0 | 110 ± 14 | 40.0 ± 0.0 | 80 ± 0 | 210 ± 14 |")
    assert motion_markdown(study, {"good": [{"seed": 0, "metrics": {"AP/vehicle": 0.5}}]}, 3.0) == ""


def test_background_runner_gets_each_option_once(tmp_path, monkeypatch, capsys):
    from lfplatform.study import runner
    from lfplatform.study.command import main as ablate_main

    started = []
    monkeypatch.setattr(runner, "start_in_background", lambda arguments, root: started.append(arguments) or 4242)
    monkeypatch.chdir(tmp_path)
    assert ablate_main(["--output", "study", "--background", "--jobs", "2", "--rows", "proposed", "logger=csv"]) == 0
    assert "(pid 4242)" in capsys.readouterr().out
    assert started == [["--study", "simbench", "--output", str(tmp_path / "study"), "--report-to",
                        str(tmp_path / "study" / "results.md"), "--jobs", "2", "--rows", "proposed", "logger=csv"]]


def test_status_shows_the_fit_logs_last_progress_line(tmp_path, capsys):
    from lfplatform.study.command import main as ablate_main
    from lfplatform.study.runner import fit_progress

    study, root = _fake_study(tmp_path)
    (seed_directory(root, "bad", 2) / "test" / "results_test.json").unlink()
    log = seed_directory(root, "bad", 2) / "fit.log"
    assert fit_progress(root, "bad", 2) is None  # no log yet
    log.write_text("\n$ lfplatform fit ...\n[2026-12-16 10:00:00,000][lfplatform][INFO] - network: fusion=proposed\n")
    assert fit_progress(root, "bad", 2) is None  # a log without progress lines
    log.write_text(log.read_text() + "x" * 20000 + "\n"  # older than the tail that is read
                   "[2026-12-16 10:00:05,000][lfplatform][INFO] - step 10/600 (epoch 0): train/loss 6.1, 0.30 steps/s, elapsed 0:00:33, left 0:32:10\n"
                   "[2026-12-16 10:00:38,000][lfplatform][INFO] - step 20/600 (epoch 0): train/loss 5.9, 0.31 steps/s, elapsed 0:01:05, left 0:31:11\n"
                   "Validation DataLoader 0: 100%\n")
    assert fit_progress(root, "bad", 2) == "step 20/600, about 0:31:11 left"
    assert ablate_main(["--study", str(tmp_path / "study.yaml"), "--output", str(root), "--status"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "bad/seed2: pending (fit log: step 20/600, about 0:31:11 left)" in lines
    assert "good/seed0: done" in lines  # finished runs show no progress


def test_status_ends_with_the_work_left_and_its_time_at_the_finished_runs_pace(tmp_path, capsys):
    from lfplatform.study.command import main as ablate_main
    from lfplatform.study.runner import recorded_jobs, work_left

    study, root = _fake_study(tmp_path)
    for seed, key in run_order(study):
        timing = seed_directory(root, key, seed) / "timing.json"
        if timing.is_file():
            timing.write_text(json.dumps({**json.loads(timing.read_text()), "test_seconds": 30.0}))
    (seed_directory(root, "bad", 2) / "test" / "results_test.json").unlink()
    (seed_directory(root, "bad", 2) / "fit.log").write_text(
        "[2026-12-16 10:00:05,000][lfplatform][INFO] - step 150/600 (epoch 0): train/loss 6.1, 0.30 steps/s\n")
    # finished fits: good 60/120/180 s, bad 60/120 s (mean 108 s); bad/seed2 has 3/4 of its steps left;
    # tests left: bad/seed2 and ref/seed2, at the finished tests' 30 s
    left = work_left(study, root)
    assert (left.fits, left.tests) == (0.75, 2) and left.seconds == pytest.approx(0.75 * 108 + 2 * 30)
    assert recorded_jobs(root) == 1
    (root / "study.json").write_text(json.dumps({"invocations": [{"command": ["lfplatform", "ablate", "--jobs", "2"]}]}))
    assert recorded_jobs(root) == 2
    assert ablate_main(["--study", str(tmp_path / "study.yaml"), "--output", str(root), "--status"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == (
        "left: 0.8 fits and 2 tests, about 2 min of run time at the finished runs' mean (about 1 min with --jobs 2, as last run)")


def test_status_into_a_closed_pipe_stops_quietly(tmp_path):
    """`lfplatform ablate --status | head`: the reader closes the pipe before the output ends."""
    study, root = _fake_study(tmp_path)
    env = {**os.environ, "WANDB_MODE": "disabled"}
    env.pop("LFPLATFORM_COMMAND", None)
    process = subprocess.Popen([LFPLATFORM, "ablate", "--study", str(tmp_path / "study.yaml"), "--output", str(root),
                                "--status"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    process.stdout.close()  # before the command has written anything (its imports take longer)
    stderr = process.communicate(timeout=120)[1].decode()
    assert process.returncode == 1
    assert stderr == ""  # no "error: [Errno 32] Broken pipe", no traceback


def test_status_states_and_the_lock(tmp_path):
    study, root = _fake_study(tmp_path)
    (seed_directory(root, "bad", 2) / "test" / "results_test.json").unlink()
    assert row_state(root, study.rows["bad"], 2) == "pending"
    checkpoint = seed_directory(root, "bad", 2) / "fit" / "checkpoints" / "last.ckpt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"x")
    assert row_state(root, study.rows["bad"], 2) == "partial"
    (checkpoint.parent.parent / "results_val.json").write_text("{}")
    assert row_state(root, study.rows["bad"], 2) == "trained"
    assert ("ref", 2, "pending") in study_status(study, root)

    holder_code = (
        "import fcntl, os, sys, time\n"
        "fd = os.open(sys.argv[1], os.O_CREAT | os.O_RDWR); fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "os.write(fd, b'4242\\n'); print('locked', flush=True); time.sleep(60)\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", holder_code, str(root / "ablate.lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert lock_holder(root) == 4242
        with pytest.raises(StudyBusyError, match=r"another `lfplatform ablate` \(pid 4242\) or a run it started"):
            StudyLock(root)
    finally:
        holder.kill()
        holder.wait()
    assert lock_holder(root) is None  # the holder died: the kernel released its lock
    lock = StudyLock(root)
    with pytest.raises(StudyBusyError, match=f"pid {os.getpid()}"):
        StudyLock(root)  # flock is per open file: a second lock fails even within one process
    lock.release()
    assert lock_holder(root) is None


STUB_CLI = """\
import json, os, sys, time
from pathlib import Path
command, arguments = sys.argv[1], sys.argv[2:]
run_dir = Path(next(a.split("=", 1)[1] for a in arguments if a.startswith("hydra.run.dir=")))
print("args:", " ".join(arguments))
started = time.time()
time.sleep(float(os.environ.get("STUB_SECONDS", "0")))
print("span:", started, time.time(), flush=True)
if command == "fit":
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run_dir / "checkpoints" / "last.ckpt").write_text("weights")
    if (run_dir.parent.parent.name in os.environ.get("STUB_FAIL_FIT", "").split(",")):
        sys.exit(1)
    (run_dir / "results_val.json").write_text(json.dumps({"metrics": {}}))
else:
    run_dir.mkdir(parents=True, exist_ok=True)
    forecast = "zero" if "evaluation.forecast=zero_motion" in arguments else "model"
    (run_dir / "results_test.json").write_text(json.dumps({"metrics": {"AP/vehicle": 0.5, "forecast": forecast}}))
"""

RUNNER_STUDY = """\
name: stub
seeds: [0, 1]
common: [data=simbench]
rows:
  a: {label: A}
  b: {label: B, overrides: [+fusion=early]}
  z: {label: Z, evaluate: b, overrides: [evaluation.forecast=zero_motion]}
"""


def test_runner_skips_finished_steps_resumes_fits_and_gates_evaluation_rows(tmp_path, monkeypatch):
    from lfplatform.study import runner

    stub = tmp_path / "stub_cli.py"
    stub.write_text(STUB_CLI)
    monkeypatch.setattr(runner, "PYTHON_CLI", [sys.executable, str(stub)])
    study = load_study(str(_write(tmp_path, RUNNER_STUDY)))
    root = tmp_path / "out"
    messages: list[str] = []

    monkeypatch.setenv("STUB_FAIL_FIT", "b")
    failures = runner.run_study(study, root, ["logger=csv"], seeds=[0], echo=messages.append)
    assert [f.split(" (")[0] for f in failures] == ["b/seed0 fit", "z/seed0 test"]
    assert "the fit of b/seed0 has not finished" in failures[1]
    assert messages[:2] == [f"[1/3] a/seed0: training (log {root / 'a' / 'seed0' / 'fit.log'})",
                            f"[1/3] a/seed0: testing (log {root / 'a' / 'seed0' / 'test.log'})"]
    assert row_state(root, study.rows["a"], 0) == "done" and row_state(root, study.rows["b"], 0) == "partial"
    assert not (seed_directory(root, "z", 0) / "test.log").exists()

    monkeypatch.setenv("STUB_FAIL_FIT", "")
    messages.clear()
    assert runner.run_study(study, root, ["logger=csv"], seeds=[0], echo=messages.append) == []
    assert messages[0] == "[1/3] a/seed0: done, skipped"
    assert messages[1].startswith("[2/3] b/seed0: resuming")
    fit_log = (seed_directory(root, "b", 0) / "fit.log").read_text()
    resumed = [line for line in fit_log.splitlines() if line.startswith("args:")][-1]
    assert resumed.endswith(f"ckpt_path={seed_directory(root, 'b', 0) / 'fit' / 'checkpoints' / 'last.ckpt'}")
    assert "+fusion=early logger=csv seed=0" in resumed
    # The evaluation row tests b's checkpoint with b's overrides, then its own.
    test_log = (seed_directory(root, "z", 0) / "test.log").read_text()
    assert "data=simbench +fusion=early evaluation.forecast=zero_motion logger=csv seed=0" in test_log
    assert f"ckpt_path={seed_directory(root, 'b', 0) / 'fit' / 'checkpoints' / 'last.ckpt'}" in test_log
    timing = json.loads((seed_directory(root, "b", 0) / "timing.json").read_text())
    assert timing["fit_seconds"] > 0 and timing["test_seconds"] > 0
    assert [state for _, seed, state in study_status(study, root) if seed == 1] == ["pending"] * 3
    assert lock_holder(root) is None


def _spans(log: Path) -> list[tuple[float, float]]:
    return [tuple(map(float, line.split()[1:])) for line in log.read_text().splitlines() if line.startswith("span:")]


def test_runner_runs_jobs_side_by_side_and_an_evaluation_row_after_its_fit(tmp_path, monkeypatch):
    from lfplatform.study import runner

    stub = tmp_path / "stub_cli.py"
    stub.write_text(STUB_CLI)
    monkeypatch.setattr(runner, "PYTHON_CLI", [sys.executable, str(stub)])
    monkeypatch.setenv("STUB_SECONDS", "1.0")
    monkeypatch.setenv("STUB_FAIL_FIT", "")
    study = load_study(str(_write(tmp_path, RUNNER_STUDY)))
    root = tmp_path / "out"
    messages: list[str] = []
    assert runner.run_study(study, root, ["logger=csv"], seeds=[0], jobs=2, echo=messages.append) == []
    assert sorted(m.split(": ", 1)[1] for m in messages if m.endswith("done")) == ["done"] * 3

    (a_fit,), (b_fit,) = (_spans(seed_directory(root, key, 0) / "fit.log") for key in ("a", "b"))
    assert a_fit[0] < b_fit[1] and b_fit[0] < a_fit[1]  # the two fits overlapped
    (z_test,) = _spans(seed_directory(root, "z", 0) / "test.log")
    assert z_test[0] >= b_fit[1]  # z tests b's checkpoint: it waited for b's fit
    threads = max(1, (os.cpu_count() or 1) // 2)
    fit_command = (seed_directory(root, "a", 0) / "fit.log").read_text()
    assert f"trainer.runtime.intra_op_threads={threads} logger=csv seed=0" in fit_command  # the user's override wins

    with pytest.raises(ValueError, match="jobs must be >= 1, got 0"):
        runner.run_study(study, root, seeds=[0], jobs=0)


KILLED_RUNNER = """\
import sys, time
from pathlib import Path
from lfplatform.study import runner
runner.PYTHON_CLI = [sys.executable, "-c", "import time; time.sleep(60)"]
runner.TIMING_FLUSH_SECONDS = 0.2
root = Path(sys.argv[1])
step = runner.RunningStep([], root, "fit", runner.StudyLock(root))
while step.poll() is None:
    time.sleep(0.05)
"""


def test_a_runner_killed_outright_leaves_the_fit_time_spent_so_far(tmp_path):
    script = tmp_path / "killed_runner.py"
    script.write_text(KILLED_RUNNER)
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path)], start_new_session=True)
    timing = tmp_path / "timing.json"
    try:
        deadline = time.time() + 60
        while time.time() < deadline and not (timing.is_file() and json.loads(timing.read_text())["fit_seconds"] > 1.0):
            time.sleep(0.1)
    finally:
        os.killpg(process.pid, 9)  # SIGKILL: no handler, no finally clause runs
        process.wait()
    seconds = json.loads(timing.read_text())["fit_seconds"]
    assert 1.0 < seconds < 60.0
    assert (tmp_path / "fit.log").read_text().startswith("\n$ lfplatform")


# ------------------------------------------------------------------------------------------------ end to end

TINY_STUDY = """\
name: tiny
seeds: [0]
common: [{common}, data.sensor=small256, +trainer.limit_test_batches=2, trainer.val_check_interval=2]
rows:
  proposed: {{label: Proposed Method}}
  early_fusion: {{label: Early Fusion, overrides: [+fusion=early]}}
  zero_motion: {{label: Zero-Motion, evaluate: proposed, overrides: [evaluation.forecast=zero_motion]}}
tables:
  - {{title: Fusion, rows: [early_fusion, proposed, zero_motion], classes: [vehicle]}}
calibration: [proposed]
orderings:
  - {{better: proposed, worse: zero_motion, metric: vehicle/l2@3.0s}}
"""


@pytest.mark.slow
def test_ablate_runs_resumes_and_skips_finished_rows(tmp_path, dataset_cache):
    common = ", ".join(o for o in TINY_RUN if not o.startswith("trainer.val_check_interval"))
    study_file = _write(tmp_path, TINY_STUDY.format(common=common))
    out, report = tmp_path / "study", tmp_path / "results.md"
    args = ["ablate", "--study", str(study_file), "--output", str(out), "--report-to", str(report)]

    started = run_cli([*args, "--background"], tmp_path, dataset_cache)
    assert started.returncode == 0, started.stderr
    assert "started in the background (pid " in started.stdout
    deadline = time.time() + 300
    while time.time() < deadline and not report.is_file():
        time.sleep(1)
    while time.time() < deadline and lock_holder(out) is not None:
        time.sleep(1)
    log = (out / "ablate.log").read_text()
    assert "[3/3] zero_motion/seed0: done" in log, log

    text = report.read_text()
    assert "| Early Fusion |" in text and "| Proposed Method |" in text and "| Zero-Motion |" in text
    assert (tmp_path / "results_calibration_proposed.png").is_file()
    provenance = json.loads((out / "study.json").read_text())
    assert provenance["invocations"][-1]["command"][:2] == ["lfplatform", "ablate"]
    zero = json.loads((seed_directory(out, "zero_motion", 0) / "test" / "results_test.json").read_text())["metrics"]
    model = json.loads((seed_directory(out, "proposed", 0) / "test" / "results_test.json").read_text())["metrics"]
    assert zero["AP/vehicle"] == model["AP/vehicle"]  # same detector, same boxes at t = 0

    # A fit that stopped after its checkpoint resumes from it; finished runs are skipped.
    fit_dir = seed_directory(out, "early_fusion", 0) / "fit"
    (fit_dir / "results_val.json").unlink()
    (seed_directory(out, "early_fusion", 0) / "test" / "results_test.json").unlink()
    proposed_log = seed_directory(out, "proposed", 0) / "fit.log"
    before = proposed_log.stat().st_mtime_ns
    rerun = run_cli(args, tmp_path, dataset_cache)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert "proposed/seed0: done, skipped" in rerun.stdout and "early_fusion/seed0: resuming" in rerun.stdout
    assert f"ckpt_path={fit_dir / 'checkpoints' / 'last.ckpt'}" in (fit_dir.parent / "fit.log").read_text()
    assert proposed_log.stat().st_mtime_ns == before
    assert (seed_directory(out, "early_fusion", 0) / "test" / "results_test.json").is_file()


def test_ablate_rejects_bad_options_in_one_line(tmp_path, dataset_cache):
    for args, message in [
        (["ablate", "--study", "nope"], "unknown study 'nope'"),
        (["ablate", "--seeds", "7"], "--seeds: [7] not in the study"),
        (["ablate", "--rows", "zero_motion"], "'zero_motion' tests the checkpoint of 'proposed'; include it too"),
        (["ablate", "--jobs", "0"], "--jobs must be a whole number >= 1, got 0"),
    ]:
        result = run_cli(args + ["--output", str(tmp_path / "o")], tmp_path, dataset_cache)
        assert result.returncode == 2
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert result.stderr.startswith("lfplatform ablate: error: ") and message in result.stderr


def test_unknown_forecast_is_a_one_line_error(tmp_path, dataset_cache):
    result = run_cli(["test", "evaluation.forecast=constant_velocity", "ckpt_path=none.ckpt", *TINY_RUN], tmp_path, dataset_cache)
    assert result.returncode == 2
    assert result.stderr.strip() == (
        "lfplatform test: error: evaluation.forecast=constant_velocity is not a forecast; use one of model, zero_motion"
    )
