"""The localisation report: each object's best detection and its errors, against constructed frames."""

from __future__ import annotations

import json
import math

import pytest
import torch

from lfplatform.data.batch import Batch
from lfplatform.evaluation.localisation import (
    average_precisions, best_detection_errors, localisation_report, main, oracle_average_precisions,
    pixel_heading_errors, summarise, summarise_pixel_headings, summarise_pixel_offsets, with_true_parts,
)
from lfplatform.metrics.centre_offsets import pixel_centre_offsets
from lfplatform.model.outputs import HeadOutput


def frame():
    """Three cars: one detected 0.5 m ahead, 10 degrees off and 0.4 m short; one with a detection turned a half
    turn (same box); one far away with no detection. A pedestrian detection on top of car 3 is of another label."""
    targets = {
        "boxes": torch.tensor([[10.0, 0.0, 4.5, 1.9, 0.0], [0.0, 20.0, 4.5, 1.9, 0.3], [50.0, 0.0, 4.5, 1.9, 0.0],
                               [0.0, -8.0, 4.0, 1.8, 0.0]]),
        "labels": torch.tensor([1, 1, 1, 1]),
        "num_points": torch.tensor([400, 50, 8, 3]),  # the last is below LEVEL_1
    }
    detections = {
        "boxes": torch.tensor([[10.5, 0.0, 4.1, 1.9, math.radians(10.0)], [0.0, 20.0, 4.5, 1.9, 0.3 + math.pi],
                               [50.0, 0.0, 4.5, 1.9, 0.0], [0.0, -8.0, 4.0, 1.8, 0.0]]),
        "labels": torch.tensor([1, 1, 2, 1]),
        "scores": torch.tensor([0.9, 0.8, 0.7, 0.6]),
    }
    return detections, targets


def test_best_detection_errors_per_object():
    detections, targets = frame()
    errors = best_detection_errors([detections], [targets], label=1, min_points=6)
    assert errors["points"].tolist() == [400, 50, 8]  # the 3-point car is left out
    assert errors["centre"][0].item() == pytest.approx(0.5)
    assert math.degrees(errors["heading"][0].item()) == pytest.approx(10.0, abs=1e-6)
    assert errors["length"][0].item() == pytest.approx(-0.4) and errors["width"][0].item() == pytest.approx(0.0)
    assert errors["iou"][1].item() == pytest.approx(1.0) and errors["heading"][1].item() == pytest.approx(0.0, abs=1e-6)
    assert errors["iou"][2].item() == 0.0 and math.isnan(errors["centre"][2].item())  # only a pedestrian there
    assert 0.6 < errors["iou"][0].item() < 0.8
    assert errors["range"][2].item() == pytest.approx(50.0)


def test_centre_error_splits_along_and_across_the_heading():
    targets = {"boxes": torch.tensor([[10.0, 0.0, 4.5, 1.9, math.pi / 2]]), "labels": torch.tensor([1]),
               "num_points": torch.tensor([40])}
    detections = {"boxes": torch.tensor([[10.3, 0.4, 4.5, 1.9, math.pi / 2]]), "labels": torch.tensor([1]),
                  "scores": torch.tensor([0.9])}
    errors = best_detection_errors([detections], [targets], label=1, min_points=6)
    # the car points along +y: 0.4 m of the 0.5 m offset lie along its heading, 0.3 m across it
    assert errors["centre_along"][0].item() == pytest.approx(0.4, abs=1e-6)
    assert errors["centre_across"][0].item() == pytest.approx(0.3, abs=1e-6)
    assert errors["centre"][0].item() == pytest.approx(0.5, abs=1e-6)
    row = summarise(errors)[-1]
    assert row["median_centre_along"] == pytest.approx(0.4, abs=1e-6)


def oracle_frame():
    """Car A detected 0.9 m ahead (BEV IoU 0.67), car B detected 20 degrees off, both under 0.7 IoU; a false
    positive far from both, ranked last; a pedestrian detection (another label) on top of car A."""
    targets = {
        "boxes": torch.tensor([[10.0, 0.0, 4.5, 1.9, 0.0], [0.0, 20.0, 4.5, 1.9, 0.3]]),
        "labels": torch.tensor([1, 1]),
        "num_points": torch.tensor([400, 50]),
    }
    detections = {
        "boxes": torch.tensor([[10.9, 0.0, 4.5, 1.9, 0.0], [0.0, 20.0, 4.5, 1.9, 0.3 + math.radians(20.0)],
                               [40.0, 40.0, 4.5, 1.9, 0.0], [10.0, 0.0, 0.8, 0.8, 1.0]]),
        "labels": torch.tensor([1, 1, 1, 2]),
        "scores": torch.tensor([0.9, 0.8, 0.3, 0.95]),
    }
    return detections, targets


def test_true_parts_replace_only_the_overlapping_detections_of_the_label():
    detections, targets = oracle_frame()
    original = detections["boxes"].clone()
    replaced = with_true_parts([detections], [targets], label=1, columns=(0, 1))[0]["boxes"]
    assert torch.equal(detections["boxes"], original)  # the input is not changed
    assert replaced[0].tolist() == pytest.approx([10.0, 0.0, 4.5, 1.9, 0.0])  # takes car A's centre
    assert torch.equal(replaced[1], original[1])  # already at car B's centre
    assert torch.equal(replaced[2], original[2]) and torch.equal(replaced[3], original[3])  # no overlap; pedestrian
    turned = with_true_parts([detections], [targets], label=1, columns=(4,))[0]["boxes"]
    assert turned[1, 4].item() == pytest.approx(0.3) and turned[0, 4].item() == 0.0


def test_oracle_ap_says_which_part_the_strict_iou_is_lost_to():
    detections, targets = oracle_frame()
    classes = ["vehicle", "bicycle"]
    baseline = average_precisions([detections], [targets], "vehicle", classes, 6, thresholds=(0.7,))[0.7]
    oracle = oracle_average_precisions([detections], [targets], "vehicle", classes, min_points=6)
    assert baseline == 0.0 and oracle["dims"] == 0.0  # both cars misplaced; their sizes are right
    assert 0.0 < oracle["centre"] < 1.0 and 0.0 < oracle["heading"] < 1.0  # each fixes one of the two cars
    assert oracle["centre"] > oracle["heading"]  # car A, the fixed one with the centre, ranks first
    assert oracle["centre+heading"] == pytest.approx(1.0)  # the false positive ranks below both


def test_summary_bins_by_points():
    detections, targets = frame()
    rows = {row["points"]: row for row in summarise(best_detection_errors([detections], [targets], 1, 6))}
    assert set(rows) == {"6-29", "30-99", "300+", "all"}  # no object with 100-299 points: no row
    assert rows["300+"]["objects"] == 1 and rows["300+"]["median_centre"] == pytest.approx(0.5)
    assert rows["all"]["objects"] == 3
    assert rows["all"]["share_iou_0.7"] == pytest.approx(1 / 3)  # only the half-turned one reaches 0.7
    assert rows["6-29"]["share_iou_0.5"] == 0.0 and math.isnan(rows["6-29"]["median_heading_deg"])


def test_pixel_heading_errors_bin_by_the_heading_relative_to_the_ray():
    """Pixel 0 on a car seen end-on decodes 5 degrees off, pixel 1 on a car seen side-on 40 degrees off; pixel 2
    is on a 3-point car (below LEVEL_1), pixel 3 is background."""
    boxes = torch.zeros(1, 3, 2, 5)
    boxes[0, :, :, 2:4] = torch.tensor([4.5, 1.9])
    boxes[0, 0, :, :2] = torch.tensor([10.0, 0.0])  # heading 0 at azimuth 0: end-on
    boxes[0, 1, :, :2] = torch.tensor([0.0, 12.0])  # heading 0 at azimuth 90 degrees: side-on
    boxes[0, 2, :, :2] = torch.tensor([-20.0, 0.0])
    points = torch.tensor([[9.0, 0.3, 0.0], [0.8, 11.0, 0.0], [-19.0, 0.2, 0.0], [5.0, -5.0, 0.0]])
    xyz = torch.zeros(1, 1, 1, 4, 3)
    xyz[0, 0, 0] = points
    errors_deg = (5.0, 40.0, 0.0, 0.0)
    rotation = torch.zeros(1, 2, 2, 1, 4)
    rotation[:, 1, 0] = 1.0
    for k, (point, error) in enumerate(zip(points, errors_deg)):
        relative = float(boxes[0, min(k, 2), 0, 4]) - math.atan2(float(point[1]), float(point[0])) + math.radians(error)
        rotation[0, 0, :, 0, k] = torch.tensor([math.cos(2 * relative), math.sin(2 * relative)])
    batch = Batch(images=torch.zeros(1, 1, 3, 1, 4), xyz=xyz, valid=torch.ones(1, 1, 1, 4, dtype=torch.bool),
                  sweep_to_current=torch.eye(4).expand(1, 1, 4, 4).clone(), cls=torch.tensor([[[1, 1, 1, 0]]]),
                  obj_index=torch.tensor([[[0, 1, 2, -1]]]), boxes=boxes, box_valid=torch.ones(1, 3, 2, dtype=torch.bool),
                  box_class=torch.ones(1, 3, dtype=torch.long), box_points=torch.tensor([[40, 40, 3]]))
    out = HeadOutput(logits=torch.zeros(1, 2, 1, 4), log_dims=torch.zeros(1, 2, 1, 4),
                     displacement=torch.zeros(1, 2, 2, 1, 4), rotation=rotation, log_scale=torch.zeros(1, 2, 2, 1, 4))
    relative, error = pixel_heading_errors(out, batch, batch.cls, label=1, min_points=6)
    expected_relative = [abs(math.atan2(0.3, 9.0)), math.pi / 2 - abs(math.atan2(0.8, 11.0))]
    assert relative.tolist() == pytest.approx(expected_relative, abs=1e-6)
    assert torch.rad2deg(error).tolist() == pytest.approx([5.0, 40.0], abs=1e-4)
    rows = {row["relative_heading_deg"]: row for row in summarise_pixel_headings(relative, error)}
    assert set(rows) == {"0-15", "75-90", "all"}
    assert rows["75-90"]["median_error_deg"] == pytest.approx(40.0, abs=1e-4) and rows["75-90"]["share"] == 0.5
    assert rows["all"]["pixels"] == 2 and rows["all"]["share_over_30deg"] == 0.5


def test_pixel_heading_summary_closes_the_last_bin():
    relative = torch.deg2rad(torch.tensor([5.0, 20.0, 89.0, 90.0], dtype=torch.float64))
    error = torch.deg2rad(torch.tensor([1.0, 2.0, 3.0, 50.0], dtype=torch.float64))
    rows = {row["relative_heading_deg"]: row for row in summarise_pixel_headings(relative, error)}
    assert [rows[name]["pixels"] for name in ("0-15", "15-30", "75-90", "all")] == [1, 1, 2, 4]
    assert rows["75-90"]["median_error_deg"] == pytest.approx(3.0)  # torch's median: the lower middle value
    assert rows["75-90"]["share_over_30deg"] == 0.5 and rows["all"]["share_over_30deg"] == 0.25


def offset_batch():
    """Two pixels on a 40-point car at (10, 0), one on a 400-point car at (0, 12), one on a 3-point car (below
    LEVEL_1) and one background pixel; and each kept pixel's true (radial, tangential) offset to its centre."""
    boxes = torch.zeros(1, 3, 2, 5)
    boxes[0, :, :, 2:4] = torch.tensor([4.5, 1.9])
    boxes[0, 0, :, :2] = torch.tensor([10.0, 0.0])
    boxes[0, 1, :, :2] = torch.tensor([0.0, 12.0])
    boxes[0, 2, :, :2] = torch.tensor([-20.0, 0.0])
    points = [(8.0, 0.5), (8.5, -0.6), (0.8, 11.0), (-19.0, 0.2), (5.0, -5.0)]
    xyz = torch.zeros(1, 1, 1, 5, 3)
    xyz[0, 0, 0, :, :2] = torch.tensor(points)
    batch = Batch(images=torch.zeros(1, 1, 3, 1, 5), xyz=xyz, valid=torch.ones(1, 1, 1, 5, dtype=torch.bool),
                  sweep_to_current=torch.eye(4).expand(1, 1, 4, 4).clone(), cls=torch.tensor([[[1, 1, 1, 1, 0]]]),
                  obj_index=torch.tensor([[[0, 0, 1, 2, -1]]]), boxes=boxes,
                  box_valid=torch.ones(1, 3, 2, dtype=torch.bool), box_class=torch.ones(1, 3, dtype=torch.long),
                  box_points=torch.tensor([[40, 400, 3]]))
    true = []
    for (x, y), (cx, cy) in zip(points[:3], [(10.0, 0.0), (10.0, 0.0), (0.0, 12.0)]):
        azimuth = math.atan2(y, x)
        true.append(((cx - x) * math.cos(azimuth) + (cy - y) * math.sin(azimuth),
                     -(cx - x) * math.sin(azimuth) + (cy - y) * math.cos(azimuth)))
    return batch, true


def head_with_offsets(offsets):
    """A HeadOutput over 1 x 5 pixels whose t = 0 displacement is ``offsets`` (5 x (radial, tangential))."""
    displacement = torch.zeros(1, 2, 2, 1, 5)
    displacement[0, 0, :, 0] = torch.tensor(offsets, dtype=torch.float32).T
    return HeadOutput(logits=torch.zeros(1, 2, 1, 5), log_dims=torch.zeros(1, 2, 1, 5), displacement=displacement,
                      rotation=torch.zeros(1, 2, 2, 1, 5), log_scale=torch.zeros(1, 2, 2, 1, 5))


def test_pixel_centre_offsets_in_the_ray_frame_of_the_kept_pixels():
    batch, true = offset_batch()
    learned = head_with_offsets([*true, (0.0, 0.0), (0.0, 0.0)])
    points, got_true, predicted = pixel_centre_offsets(learned, batch, batch.cls, min_points=6, label=1)
    assert points.tolist() == [40, 40, 400]
    expected = torch.tensor(true, dtype=torch.float64)
    torch.testing.assert_close(got_true, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(predicted, expected, atol=1e-6, rtol=0)
    rows = {row["points"]: row for row in summarise_pixel_offsets(points, got_true, predicted)}
    assert set(rows) == {"30-99", "300+", "all"} and rows["all"]["pixels"] == 3
    assert rows["all"]["slope_radial"] == pytest.approx(1.0) and rows["all"]["slope_tangential"] == pytest.approx(1.0)
    assert rows["all"]["median_error_radial"] == pytest.approx(0.0, abs=1e-6)
    assert math.isnan(rows["300+"]["slope_radial"])  # one pixel: no spread to fit a slope to


def test_the_same_offset_for_every_pixel_has_slope_zero():
    batch, true = offset_batch()
    constant = head_with_offsets([(1.5, 0.2)] * 5)
    points, got_true, predicted = pixel_centre_offsets(constant, batch, batch.cls, min_points=6, label=1)
    rows = {row["points"]: row for row in summarise_pixel_offsets(points, got_true, predicted)}
    assert rows["all"]["slope_radial"] == pytest.approx(0.0, abs=1e-9)
    assert rows["all"]["slope_tangential"] == pytest.approx(0.0, abs=1e-9)
    errors = sorted(abs(1.5 - radial) for radial, _ in true)
    assert rows["all"]["median_error_radial"] == pytest.approx(errors[1], abs=1e-6)
    assert rows["all"]["median_true_radial"] == pytest.approx(sorted(r for r, _ in true)[1], abs=1e-6)


def test_report_of_a_trained_checkpoint(trained_checkpoint, tmp_path, capsys):
    path, module, _ = trained_checkpoint
    report = localisation_report(path, bandwidths=(1.0, 2.0), scores=("probability", "localised"))
    assert report["step"] == 2 and report["frames"] > 0 and set(report["ap"]) == {0.3, 0.5, 0.7}
    for threshold, ap in report["ap"].items():
        assert 0.0 <= ap <= report["reachable_recall"][threshold] + 1e-9  # AP cannot beat the reachable recall
    assert report["ap"][0.3] >= report["ap"][0.5] >= report["ap"][0.7]
    assert [(v["bandwidth"], v["score"]) for v in report["variants"]] == [
        (1.0, "probability"), (1.0, "localised"), (2.0, "probability"), (2.0, "localised")]
    assert module.postprocess_cfg["score"] == "localised"  # auto, with the uncertainty trained
    out = tmp_path / "report.json"
    assert main([str(path), "--json", str(out)]) == 0
    assert json.loads(out.read_text())["class"] == "vehicle"
    printed = capsys.readouterr().out
    assert "reachable recall" in printed and "relative to its ray" in printed
    assert report["pixel_heading"][-1]["relative_heading_deg"] == "all" and report["pixel_heading"][-1]["pixels"] > 0
    assert report["pixel_offset"][-1]["points"] == "all"
    assert report["pixel_offset"][-1]["pixels"] == report["pixel_heading"][-1]["pixels"]
    assert "slope 1: learned" in printed
    assert set(report["oracle"]) == {"centre", "heading", "dims", "centre+heading"}
    assert all(0.0 <= ap <= 1.0 for ap in report["oracle"].values()) and "set to the truth" in printed


def test_bad_arguments_get_one_line_errors(tmp_path, trained_checkpoint, capsys):
    assert main([str(tmp_path / "missing.ckpt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main([str(trained_checkpoint[0]), "--class", "pedestrian"]) == 2
    assert "pick one of them" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([str(trained_checkpoint[0]), "--bandwidths", "1,-2"])
    assert exit_info.value.code == 2
    with pytest.raises(SystemExit):
        main([str(trained_checkpoint[0]), "--scores", "probability,best"])
    assert "unknown best" in capsys.readouterr().err


@pytest.mark.parametrize("overrides, expected", [
    ([], "localised"),  # auto, the uncertainty trained
    (["model.loss.uncertainty=false"], "probability"),  # No Uncertainty: no scales to rank by
    (["model=paper"], "probability"),  # the paper's ranking
    (["model.postprocess.score=probability"], "probability"),
])
def test_the_ranking_score_follows_the_loss(overrides, expected):
    from omegaconf import OmegaConf

    from lfplatform.bench.configs import compose_config
    from lfplatform.training.restore import layout_from_config, module_from_config

    config = OmegaConf.to_container(compose_config(overrides), resolve=True)
    module = module_from_config(config, layout_from_config(config["data"]))
    assert module.postprocess_cfg["score"] == expected
