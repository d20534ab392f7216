"""Results tables: AP in percent and L2 in centimetres from the module's metric names, JSON round trip, loggers."""

from __future__ import annotations

import math

import pytest
import torch
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from lfplatform.evaluation.tables import (
    ResultsInputError,
    log_results_table,
    read_results,
    results_markdown,
    write_results,
)

# As LaserFlowModule.evaluation_results.metrics holds them: AP as a fraction, L2 in metres.
METRICS = {
    "AP/vehicle": 0.8531,
    "AP/pedestrian": float("nan"),
    "vehicle/l2@0.0s": 0.1234,
    "vehicle/l2@1.0s": 0.416,
    "vehicle/l2@3.0s": 1.2349,
    "vehicle/recall": 0.8,
    "vehicle/score_threshold": 0.42,
    "pedestrian/l2@0.0s": 0.05,
    "calibration/miscalibration": 0.031,
}
CLASSES = ("background", "vehicle", "pedestrian")
IOU = {"vehicle": 0.7, "pedestrian": 0.5}


def table_row(markdown: str, label: str) -> list[str]:
    (line,) = [line for line in markdown.splitlines() if line.startswith(f"| {label} |")]
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_markdown_has_ap_and_l2_columns_in_percent_and_centimetres():
    markdown = results_markdown(METRICS, CLASSES, stage="val", iou_thresholds=IOU)
    header = table_row(markdown, "Method")
    assert header == [
        "Method",
        "Vehicle AP (%) 0.7 IoU", "Vehicle L2 (cm) 0.0 s", "Vehicle L2 (cm) 1.0 s", "Vehicle L2 (cm) 3.0 s",
        "Pedestrian AP (%) 0.5 IoU", "Pedestrian L2 (cm) 0.0 s", "Pedestrian L2 (cm) 1.0 s", "Pedestrian L2 (cm) 3.0 s",
    ]
    assert table_row(markdown, "LaserFlow") == ["LaserFlow", "85.3", "12", "42", "123", "-", "5", "-", "-"]
    assert markdown.startswith("# Results (val)\n")
    # The metrics the paper table does not show follow as name / value rows.
    assert table_row(markdown, "vehicle/recall") == ["vehicle/recall", "0.8000"]
    assert table_row(markdown, "calibration/miscalibration") == ["calibration/miscalibration", "0.0310"]
    assert "AP/vehicle" not in markdown and "vehicle/l2@1.0s" not in markdown


def test_logged_names_with_stage_prefix_and_tensor_values_give_the_same_table():
    logged = {f"test/{key}": torch.tensor(value) for key, value in METRICS.items()}
    assert results_markdown(logged, CLASSES, stage="test") == results_markdown(METRICS, CLASSES, stage="test")


def test_one_row_per_method():
    markdown = results_markdown({"early": {"AP/vehicle": 0.5}, "proposed": {"AP/vehicle": 0.6}}, ("vehicle",))
    assert table_row(markdown, "early")[1] == "50.0" and table_row(markdown, "proposed")[1] == "60.0"


def test_write_results_files_and_json_round_trip(tmp_path):
    run_dir = tmp_path / "run"
    md_path, json_path = write_results(run_dir, "val", METRICS, CLASSES, iou_thresholds=IOU)
    assert (md_path.name, json_path.name) == ("results_val.md", "results_val.json")
    assert md_path.read_text() == results_markdown(METRICS, CLASSES, stage="val", iou_thresholds=IOU)
    saved = read_results(json_path)
    assert saved["stage"] == "val" and saved["classes"] == ["vehicle", "pedestrian"]
    assert saved["times"] == [0.0, 1.0, 3.0] and saved["method"] == "LaserFlow"
    assert set(saved["metrics"]) == set(METRICS)
    for key, value in METRICS.items():
        assert saved["metrics"][key] == value or (math.isnan(value) and math.isnan(saved["metrics"][key]))
    assert sorted(p.name for p in run_dir.iterdir()) == ["results_val.json", "results_val.md"]  # no temporaries


def test_bad_inputs_raise_clear_errors(tmp_path):
    with pytest.raises(ResultsInputError, match="no object class"):
        write_results(tmp_path, "val", METRICS, ("background",))
    with pytest.raises(ResultsInputError, match="stage must be a plain name"):
        write_results(tmp_path, "../val", METRICS, CLASSES)
    with pytest.raises(ResultsInputError, match="is not a number"):
        results_markdown({**METRICS, "note": "text"}, CLASSES)
    with pytest.raises(ResultsInputError, match="scalars"):
        results_markdown({"AP/vehicle": torch.ones(3)}, CLASSES)
    with pytest.raises(ResultsInputError, match="cannot read results"):
        read_results(tmp_path / "missing.json")
    assert not list(tmp_path.glob("results_*"))


class TableRecorder:
    """A logger with WandbLogger's table interface."""

    def __init__(self) -> None:
        self.tables: list[dict] = []

    def log_table(self, key, columns=None, data=None, dataframe=None, step=None):
        self.tables.append({"key": key, "columns": columns, "data": data, "step": step})


def test_log_results_table_to_wandb_style_and_tensorboard_and_skips_csv(tmp_path):
    recorder = TableRecorder()
    tensorboard = TensorBoardLogger(tmp_path / "tb", name="run")
    sent = log_results_table([recorder, CSVLogger(tmp_path / "csv"), tensorboard], "test", METRICS, CLASSES, step=12,
                             iou_thresholds=IOU)
    assert sent == 2
    (table,) = recorder.tables
    assert table["key"] == "test/results" and table["step"] == 12
    assert table["columns"][:2] == ["Method", "Vehicle AP (%) 0.7 IoU"]
    assert table["data"] == [["LaserFlow", 85.3, 12.0, 42.0, 123.0, None, 5.0, None, None]]

    tensorboard.experiment.flush()
    events = EventAccumulator(tensorboard.log_dir, size_guidance={"tensors": 0})
    events.Reload()
    (event,) = events.Tensors("test/results/text_summary")
    assert event.step == 12
    text = event.tensor_proto.string_val[0].decode()
    assert text == results_markdown(METRICS, CLASSES, stage="test", iou_thresholds=IOU)
