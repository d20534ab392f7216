"""The one results-table builder: cells, the paper's columns, mean ± std over seeds, markdown and dashboard forms."""

from __future__ import annotations

import math

import pytest
import torch

from lfplatform.metrics import MetricInputError
from lfplatform.metrics.results_table import Cell, markdown_table, mean_and_std, measurement, results_table


def test_measurement_prints_mean_and_std_scaled_and_missing_as_dash():
    assert measurement(0.8531, math.nan, 100.0, 1) == Cell("85.3", 85.3)
    assert measurement(0.55, 0.05, 100.0, 0) == Cell("55 ± 5", 55.0)
    assert measurement(math.inf, 0.1, 100.0, 1) == Cell("-", None)


def test_mean_and_std_skip_missing_seeds():
    mean, std, count = mean_and_std([0.5, None, math.nan, 0.7])
    assert (round(mean, 6), count) == (0.6, 2) and std == pytest.approx(math.sqrt(0.02))
    assert math.isnan(mean_and_std([0.5])[1]) and mean_and_std([])[2] == 0


def test_rows_of_one_value_and_of_seed_values_give_the_paper_columns():
    rows = [("single", {"AP/vehicle": torch.tensor(0.8531), "vehicle/l2@0.25s": 0.123}),
            ("seeds", {"AP/vehicle": [0.5, 0.6, math.nan], "vehicle/l2@0.25s": [0.2, 0.4]})]
    table = results_table(rows, ("vehicle",), (0.25, 1.0), label="Experiment")
    assert table.header == ("Experiment", "AP (%) 0.7 IoU", "L2 (cm) 0.25 s", "L2 (cm) 1.0 s")
    assert [cell.text for cell in table.rows[0]] == ["single", "85.3", "12", "-"]
    assert [cell.text for cell in table.rows[1]] == ["seeds", "55.0 ± 7.1", "30 ± 14", "-"]
    columns, data = table.with_column("seeds", [Cell("1", 1.0), Cell("3", 3.0)]).dashboard()
    assert columns[-1] == "seeds" and data == [["single", 85.3, 12.0, None, 1.0], ["seeds", 55.0, 30.0, None, 3.0]]
    lines = table.markdown(numbers_right=True).splitlines()
    assert lines[1] == "|---|---:|---:|---:|" and lines[3] == "| seeds | 55.0 ± 7.1 | 30 ± 14 | - |"


def test_several_classes_prefix_headers_as_asked():
    rows = [("m", {"AP/pedestrian": 0.5})]
    assert results_table(rows, ("vehicle", "pedestrian"), (1.0,)).header[3] == "Pedestrian AP (%) 0.5 IoU"
    assert results_table(rows, ("vehicle", "truck"), (1.0,), class_label=str).header[3] == "truck AP (%)"


def test_bad_tables_raise_clear_errors():
    with pytest.raises(MetricInputError, match="at least one class"):
        results_table([("m", {})], (), (1.0,))
    with pytest.raises(MetricInputError, match="scalars"):
        results_table([("m", {"AP/vehicle": torch.ones(3)})], ("vehicle",), (1.0,))
    with pytest.raises(MetricInputError, match="2 cells for 1 rows"):
        results_table([("m", {})], ("vehicle",), (1.0,)).with_column("x", [Cell("a"), Cell("b")])
    assert markdown_table(("a", "b"), [("1", "2")]) == "| a | b |\n|---|---|\n| 1 | 2 |\n"
