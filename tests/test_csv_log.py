"""The CSV log of a resumed fit keeps the rows logged before its checkpoint."""

from __future__ import annotations

import csv

from lfplatform.training.csv_log import ResumableCSVLogger, rows_before_step


def write_log(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = sorted({key for row in rows for key in row})
    with open(path, "w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def read_log(path):
    with open(path, newline="") as stream:
        return list(csv.DictReader(stream))


def test_resumed_logger_keeps_earlier_steps_and_drops_the_ones_it_will_log_again(tmp_path):
    metrics = tmp_path / "csv" / "metrics.csv"
    write_log(metrics, [{"step": s, "train/loss": 10 - s} for s in range(8)] + [{"step": 3, "val/AP": 0.25}])
    logger = ResumableCSVLogger(save_dir=str(tmp_path), name="csv", version="", resume_step=5)
    logger.log_metrics({"train/loss": 4.5, "train/new_term": 1.0}, step=5)
    logger.save()
    rows = read_log(metrics)
    assert [(int(r["step"]), r["train/loss"]) for r in rows if r["train/loss"]] == [
        (0, "10"), (1, "9"), (2, "8"), (3, "7"), (4, "6"), (5, "4.5")
    ]  # steps 5-7 of the killed run are gone: the resumed run logs them again
    assert [r["val/AP"] for r in rows if r["val/AP"]] == ["0.25"]
    assert set(rows[0]) == {"step", "train/loss", "val/AP", "train/new_term"}
    logger.log_metrics({"train/loss": 4.0}, step=6)
    logger.save()
    assert [int(r["step"]) for r in read_log(metrics)][-2:] == [5, 6]


def test_fresh_logger_starts_a_new_file(tmp_path):
    metrics = tmp_path / "csv" / "metrics.csv"
    write_log(metrics, [{"step": s, "train/loss": s} for s in range(3)])
    logger = ResumableCSVLogger(save_dir=str(tmp_path), name="csv", version="")
    logger.log_metrics({"train/loss": 1.0}, step=0)
    logger.save()
    assert [(r["step"], r["train/loss"]) for r in read_log(metrics)] == [("0", "1.0")]


def test_rows_before_step_skips_a_row_cut_off_mid_write(tmp_path):
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("step,train/loss\n0,1.0\n1,0.9\n2,")
    assert rows_before_step(metrics, 10) == [{"step": "0", "train/loss": "1.0"}, {"step": "1", "train/loss": "0.9"},
                                             {"step": "2"}]
    metrics.write_text("step,train/loss\n0,1.0\nx")
    assert rows_before_step(metrics, 10) == [{"step": "0", "train/loss": "1.0"}]
    assert rows_before_step(tmp_path / "missing.csv", 3) == []
