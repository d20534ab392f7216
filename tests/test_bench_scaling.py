"""The range-scaling section's BEV resolution: the standard grid where it fits, the flagged fallback elsewhere."""

from __future__ import annotations

import json

from lfplatform.bench import scaling
from lfplatform.bench.bev import BEVGrid
from lfplatform.bench.run import main

from conftest import group_config

ARGS = ["--sensors", "8x128", "--num-sweeps", "3", "--sections", "scaling", "--model", "small", "--ranges", "10,20",
        "--bev-resolution", "0.5", "--bev-fallback-resolution", "2.0", "--scaling-runs", "1"]  # fmt: skip


def test_bev_bytes_counts_the_input_and_eight_full_resolution_maps():
    grid = BEVGrid(range_m=10.0, resolution_m=0.5, height_slices=10, stride=8)
    assert grid.cells == 40
    assert scaling.bev_bytes(grid, channels=32, num_sweeps=3) == 40 * 40 * 4 * (3 * 10 + 8 * 32)


def test_a_range_that_does_not_fit_falls_back_to_the_coarse_grid_flagged(tmp_path, monkeypatch, capsys):
    backbone = group_config("model", "small")["backbone"]
    stride = 2 ** backbone["num_stages"]  # the BEV U-Net pads its grid to the RV backbone's total stride
    fits, too_big, coarse = (BEVGrid(range_m, resolution, height_slices=10, stride=stride)
                             for range_m, resolution in ((10.0, 0.5), (20.0, 0.5), (20.0, 2.0)))  # fmt: skip
    need_fits, need_too_big, need_coarse = (scaling.bev_bytes(grid, backbone["channels"], num_sweeps=3)
                                            for grid in (fits, too_big, coarse))  # fmt: skip
    assert need_coarse < need_fits < need_too_big
    # 60 % of the free memory lies between what 0.5 m needs at 10 m and at 20 m
    free = (need_fits + need_too_big) / 2 / 0.6
    monkeypatch.setattr(scaling, "_available_bytes", lambda device: free)
    assert main(ARGS + ["--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "bench.json").read_text())["scaling"]["rows"]
    assert [r["bev_resolution_m"] for r in rows] == [0.5, 2.0]
    assert [r["bev_cells"][0] for r in rows] == [fits.cells, coarse.cells]
    assert [r["bev_coarse"] for r in rows] == [True, True]  # both coarser than the standard 0.2 m
    assert "bev_fallback" not in rows[0] and "0.5 m needs more memory" in rows[1]["bev_fallback"]
    assert all(r["bev_ms"] > 0 and r["bev_over_rv"] > 0 for r in rows)
    assert rows[0]["bev_ratio"] == 1.0 and "bev_ratio" not in rows[1]  # no ratio across cell sizes
    assert f"| 2 (coarse) | {coarse.cells}x{coarse.cells} |" in (tmp_path / "bench.md").read_text()


def test_a_range_that_fits_nowhere_is_skipped_with_the_memory_it_needs(tmp_path, monkeypatch):
    monkeypatch.setattr(scaling, "_available_bytes", lambda device: 1_000_000)
    assert main(ARGS + ["--ranges", "20", "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "bench.json").read_text())["scaling"]["rows"]
    assert "bev_ms" not in row and "GiB" in row["bev_skipped"] and row["bev_resolution_m"] == 2.0
