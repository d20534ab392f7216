"""Learning curves from a run's CSV metrics (lfplatform.study.curves)."""

from __future__ import annotations

import json

import pytest

from lfplatform.study.curves import CurvesError, main, read_series

CSV = """\
epoch,step,train/loss_cls,train/grad_norm_shared_cls,val/AP/vehicle,val/vehicle/l2@3.0s/moving
0,9,0.5,,,
0,49,0.3,1.5,,
0,224,,,0.25,3.1
0,224,0.2,,,
0,449,,,nan,2.0
"""


def test_series_skip_empty_and_non_finite_values_and_plot(tmp_path):
    run = tmp_path / "run"
    (run / "csv").mkdir(parents=True)
    (run / "csv" / "metrics.csv").write_text(CSV)
    series = read_series(run / "csv" / "metrics.csv")
    assert series["train/loss_cls"] == [(9, 0.5), (49, 0.3), (224, 0.2)]
    assert series["val/AP/vehicle"] == [(224, 0.25)]
    assert series["val/vehicle/l2@3.0s/moving"] == [(224, 3.1), (449, 2.0)]
    assert main([str(run), "--json", str(tmp_path / "c.json")]) == 0
    assert (run / "curves.png").stat().st_size > 5000
    assert json.loads((tmp_path / "c.json").read_text())["val/AP/vehicle"] == [[224, 0.25]]
    with pytest.raises(CurvesError, match="not found; pass a run directory"):
        read_series(tmp_path / "nope" / "metrics.csv")


def test_several_runs_make_one_comparison_figure(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name / "csv").mkdir(parents=True)
        (tmp_path / name / "csv" / "metrics.csv").write_text(CSV)
    out = tmp_path / "compare.png"
    args = [str(tmp_path / "a"), str(tmp_path / "b"), "--labels", "kl,equalised", "--out", str(out)]
    assert main([*args, "--json", str(tmp_path / "c.json")]) == 0
    assert out.stat().st_size > 5000
    assert set(json.loads((tmp_path / "c.json").read_text())) == {"kl", "equalised"}
    with pytest.raises(SystemExit):
        main([str(tmp_path / "a"), str(tmp_path / "b")])  # no --out
    with pytest.raises(SystemExit):
        main([str(tmp_path / "a"), str(tmp_path / "b"), "--labels", "one", "--out", str(out)])
