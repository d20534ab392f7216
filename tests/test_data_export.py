"""lfplatform data export: a split of a source written as MCAP logs that read back as the same scenes."""

from __future__ import annotations

import numpy as np
import pytest

from lfplatform.data.mcap import read_scene
from test_console import _run


@pytest.mark.slow
def test_data_export_writes_a_split_as_logs_that_read_back(tmp_path):
    cache = tmp_path / "cache"  # its own: the session's cache holds other tiny datasets
    overrides = ["data=sim_small", "data.source.num_scenes.train=1", "data.source.num_scenes.val=1",
                 "data.source.num_scenes.test=1", "data.source.sim.num_sweeps=6", "data.source.workers=1"]
    output = _run(["data", "export", *overrides, "input=val", f"out={tmp_path / 'logs'}"], tmp_path, cache)
    assert "wrote 1 scenes of val" in output and "exporting val: 1/1 scenes" in output
    [log_file] = sorted((tmp_path / "logs").glob("*.mcap"))
    exported = read_scene(log_file)
    [original_file] = cache.glob("*/val/*.mcap")
    original = read_scene(original_file)
    assert exported.name == original.name and len(exported.sweeps) == len(original.sweeps) == 6
    assert exported.labels is not None and exported.frame_id == "lidar"
    for a, b in zip(exported.sweeps, original.sweeps):
        assert np.array_equal(a.points, b.points) and np.allclose(a.sensor_to_world, b.sensor_to_world)
