"""The benchmark statistics that fixed the design of data=simbench (lfplatform.study.statistics)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lfplatform.study.statistics import main, scene_vehicle_rows, summarise
from test_samples import NUM_SWEEPS_IN_SCENE, make_scene


def test_vehicle_rows_use_world_motion_and_the_horizon():
    """The hand-made scene's one visible car (75 points) is parked while the ego drives and turns: it moves in
    the sensor frame but not in the world, so it is not 'moving'. The hidden car has no points and is left out."""
    scene = make_scene()
    indices = list(range(2, NUM_SWEEPS_IN_SCENE))
    rows = scene_vehicle_rows(scene, indices, horizon_sweeps=3, moving_threshold=0.5)
    assert rows["points"].tolist() == [75] * len(indices)
    assert rows["has_horizon"].tolist() == [i + 3 < NUM_SWEEPS_IN_SCENE for i in indices]
    assert not rows["moving"].any()
    assert rows["sample_has_horizon"].tolist() == rows["has_horizon"].tolist()
    # the car sits at (22, 6) in the world; its range from the moving sensor changes, its points do not
    assert np.ptp(rows["range"]) > 0.1

    rows["moving"][:] = rows["has_horizon"]  # pretend it drove: the shares follow
    summary = summarise(rows, {"LEVEL_1": 6, "LEVEL_2": 1})
    assert summary["LEVEL_1"]["share"] == 1.0 and summary["LEVEL_1"]["points_median"] == 75
    assert summary["LEVEL_1"]["moving_share_of_with_horizon"] == 1.0
    assert summary["points_histogram"]["50-99"] == len(indices)
    assert summary["samples_with_full_horizon"] == pytest.approx(np.mean(rows["has_horizon"]))


def test_levels_split_sparse_vehicles():
    rows = {
        "points": np.array([1, 3, 5, 6, 40, 100]),
        "range": np.array([60.0, 50, 45, 30, 20, 10]),
        "has_horizon": np.array([True, True, False, True, True, True]),
        "moving": np.array([False, True, False, True, False, True]),
        "sample_has_horizon": np.array([True, False]),
    }
    summary = summarise(rows, {"LEVEL_1": 6, "LEVEL_2": 1})
    assert summary["LEVEL_1"]["share"] == pytest.approx(0.5)
    assert summary["LEVEL_1"]["points_median"] == 40
    assert summary["LEVEL_1"]["moving_share_of_with_horizon"] == pytest.approx(2 / 3)
    assert summary["LEVEL_2"]["with_horizon"] == 5
    assert summary["points_histogram"]["2-5"] == 2 and summary["points_histogram"]["1-1"] == 1


@pytest.mark.slow
def test_statistics_command_on_a_tiny_simulated_benchmark(tmp_path, dataset_cache, monkeypatch, capsys):
    monkeypatch.setenv("LFPLATFORM_CACHE", str(dataset_cache))
    overrides = ["data=simbench", "data.source.num_scenes.train=1", "data.source.sim.num_sweeps=40", "data.source.workers=1"]
    plot = tmp_path / "points.png"
    assert main([*overrides, "--scenes", "1", "--stride", "5", "--plot", str(plot)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["data"] == "hdl64e384" and summary["samples"] == 8  # samples 4..39, every 5th
    assert summary["samples_with_full_horizon"] == pytest.approx(2 / 8)  # index + 30 < 40: 4 and 9
    assert summary["vehicles"] > 0 and 0 < summary["LEVEL_1"]["share"] <= 1
    assert plot.stat().st_size > 1000
