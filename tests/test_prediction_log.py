"""Prediction logs: read back with the plain mcap reader, markers decode as foxglove.SceneUpdate, atomic writes."""

from __future__ import annotations

import json
import math

import pytest
import torch
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from lfplatform.evaluation import CLASS_RGB
from lfplatform.evaluation.prediction_log import (
    PREDICTION_METADATA,
    PredictionLogError,
    read_prediction_log,
    write_prediction_log,
)

CLASSES = ("background", "vehicle", "pedestrian")
STEPS = 5
TIME_STEP = 0.5


def detection_frame(count: int, frame_id: str | None, seed: int) -> dict:
    """A detect_objects-style frame of ``count`` objects with forecasts whose scales grow with the horizon."""
    generator = torch.Generator().manual_seed(seed)
    start = torch.rand(count, 2, generator=generator) * 40 - 20
    velocity = torch.rand(count, 2, generator=generator) * 4 - 2
    trajectory = start.unsqueeze(1) + velocity.unsqueeze(1) * TIME_STEP * torch.arange(STEPS).float().view(1, -1, 1)
    yaw = torch.atan2(velocity[:, 1], velocity[:, 0]).unsqueeze(1).expand(count, STEPS).contiguous()
    scale = 0.2 * (1.0 + torch.arange(STEPS).float()).view(1, -1, 1) * torch.tensor([1.0, 0.4]).expand(count, STEPS, 2)
    dims = torch.tensor([[4.5, 1.9]]).expand(count, 2)
    return {
        "boxes": torch.cat([start, dims, yaw[:, :1]], dim=1),
        "scores": torch.sort(torch.rand(count, generator=generator), descending=True).values,
        "labels": torch.randint(1, len(CLASSES), (count,), generator=generator),
        "trajectory": trajectory,
        "yaw": yaw,
        "scale": scale,
        "dims": dims,
        "frame_id": frame_id,
    }


FRAMES = [detection_frame(3, "scene-a:0", 0), detection_frame(0, "scene-a:1", 1), detection_frame(2, "scene-a:2", 2)]
STAMPS = {"scene-a:0": 1700000000.05, "scene-a:1": 1700000000.15, "scene-a:2": 1700000000.25}


def read_raw(path):
    """Schema name, channel encoding, log time and payload of every message, with the plain mcap reader."""
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        messages = [
            (channel.topic, schema.name, schema.encoding, channel.message_encoding, message.log_time,
             message.publish_time, message.data)
            for schema, channel, message in reader.iter_messages(log_time_order=True)
        ]
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
        chunks = reader.get_summary().chunk_indexes
    return messages, metadata, chunks


def test_round_trip_topics_schemas_log_times_and_objects(tmp_path):
    path = tmp_path / "predictions.mcap"
    count = write_prediction_log(path, iter(FRAMES), class_names=CLASSES, time_step=TIME_STEP, frame_timestamps=STAMPS)
    assert count == 3
    messages, metadata, chunks = read_raw(path)
    assert chunks and {chunk.compression for chunk in chunks} == {"zstd"}

    markers = [m for m in messages if m[0] == "/predictions/markers"]
    objects = [m for m in messages if m[0] == "/predictions/objects"]
    assert len(markers) == len(objects) == 3 and len(messages) == 6
    assert {m[1:4] for m in markers} == {("foxglove.SceneUpdate", "protobuf", "protobuf")}
    assert {m[1:4] for m in objects} == {("lfplatform.PredictedObjects", "jsonschema", "json")}
    expected_ns = [round(STAMPS[f["frame_id"]] * 1e9) for f in FRAMES]
    assert [m[4] for m in objects] == [m[4] for m in markers] == expected_ns
    assert all(m[4] == m[5] for m in messages)
    assert json.loads(metadata[PREDICTION_METADATA]["class_names"]) == list(CLASSES)

    decoded = [json.loads(m[6]) for m in objects]
    assert decoded == read_prediction_log(path)
    for frame, message, stamp in zip(FRAMES, decoded, expected_ns):
        assert message["timestamp_ns"] == stamp and message["sample_id"] == frame["frame_id"]
        assert message["frame_id"] == "lidar" and message["time_step"] == TIME_STEP
        assert len(message["objects"]) == len(frame["boxes"])
        for i, item in enumerate(message["objects"]):
            assert item["box"] == frame["boxes"][i].tolist()  # float32 values survive JSON exactly
            assert item["score"] == frame["scores"][i].item()
            assert item["label"] == CLASSES[frame["labels"][i]] and item["label_index"] == frame["labels"][i].item()
            assert item["trajectory"] == frame["trajectory"][i].tolist()
            assert item["yaw"] == frame["yaw"][i].tolist()
            assert item["scale"] == frame["scale"][i].tolist()


def test_markers_decode_as_scene_updates_with_boxes_forecasts_and_growing_uncertainty(tmp_path):
    path = tmp_path / "predictions.mcap"
    write_prediction_log(path, FRAMES, class_names=CLASSES, time_step=TIME_STEP, frame_timestamps=STAMPS,
                         frame_id="lidar_top", box_z=-1.0)
    messages, _, _ = read_raw(path)
    updates = [SceneUpdate.FromString(m[6]) for m in messages if m[0] == "/predictions/markers"]
    for frame, update, (_, _, _, _, log_time, _, _) in zip(FRAMES, updates, [m for m in messages if m[0] == "/predictions/markers"]):
        entities = {entity.id: entity for entity in update.entities}
        assert set(entities) == {"predictions/boxes", "predictions/forecasts", "predictions/uncertainty"}
        for entity in entities.values():
            assert entity.frame_id == "lidar_top"
            assert entity.timestamp.seconds * 10**9 + entity.timestamp.nanos == log_time
        count = len(frame["boxes"])
        cubes, lines = entities["predictions/boxes"].cubes, entities["predictions/forecasts"].lines
        cylinders = entities["predictions/uncertainty"].cylinders
        assert len(cubes) == len(entities["predictions/boxes"].texts) == len(lines) == count
        assert len(cylinders) == count * STEPS
        for i in range(count):
            box, label = frame["boxes"][i], int(frame["labels"][i])
            cube = cubes[i]
            assert (cube.pose.position.x, cube.pose.position.y, cube.pose.position.z) == pytest.approx(
                (box[0].item(), box[1].item(), -1.0), abs=1e-6
            )
            assert (cube.size.x, cube.size.y) == pytest.approx((box[2].item(), box[3].item()), abs=1e-6)
            heading = 2.0 * math.atan2(cube.pose.orientation.z, cube.pose.orientation.w)
            assert heading == pytest.approx(box[4].item(), abs=1e-6)
            assert (cube.color.r, cube.color.g, cube.color.b) == pytest.approx(CLASS_RGB[CLASSES[label]])
            assert lines[i].type == LinePrimitive.Type.LINE_STRIP
            line_points = torch.tensor([(p.x, p.y) for p in lines[i].points], dtype=torch.float64)
            assert torch.allclose(line_points, frame["trajectory"][i].double(), atol=1e-6)
            discs = cylinders[i * STEPS:(i + 1) * STEPS]
            diameters = torch.tensor([(disc.size.x, disc.size.y) for disc in discs], dtype=torch.float64)
            assert torch.allclose(diameters, 2 * frame["scale"][i].double(), atol=1e-6)
            assert bool((diameters[1:] > diameters[:-1]).all())  # grows with the horizon
            assert all(b.color.a < a.color.a for a, b in zip(discs, discs[1:]))  # and fades


def test_default_timestamps_and_missing_frame_ids(tmp_path):
    path = tmp_path / "predictions.mcap"
    anonymous = [detection_frame(1, None, 4), detection_frame(1, None, 5)]
    write_prediction_log(path, anonymous, class_names=CLASSES, time_step=TIME_STEP)
    read_back = read_prediction_log(path)
    assert [m["timestamp_ns"] for m in read_back] == [0, 500_000_000]
    assert [m["sample_id"] for m in read_back] == [None, None]


def test_failed_write_leaves_no_file_and_keeps_an_older_one(tmp_path):
    path = tmp_path / "predictions.mcap"
    with pytest.raises(PredictionLogError, match="frame_timestamps lacks"):
        write_prediction_log(path, FRAMES, class_names=CLASSES, time_step=TIME_STEP, frame_timestamps={"scene-a:0": 1.0})
    assert list(tmp_path.iterdir()) == []

    write_prediction_log(path, FRAMES[:1], class_names=CLASSES, time_step=TIME_STEP)
    before = path.read_bytes()

    def frames_then_crash():
        yield FRAMES[0]
        raise RuntimeError("upstream failed")

    with pytest.raises(RuntimeError, match="upstream failed"):
        write_prediction_log(path, frames_then_crash(), class_names=CLASSES, time_step=TIME_STEP)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["predictions.mcap"]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.pop("scale"), "lacks scale"),
        (lambda f: f.update(yaw=f["yaw"][:, :2]), "yaw must be"),
        (lambda f: f.update(labels=torch.tensor([1, 1, 9])), "labels must be indices"),
        (lambda f: f.update(scale=-f["scale"]), "positive Laplace scales"),
        (lambda f: f["trajectory"].__setitem__((0, 1, 0), float("nan")), "NaN/inf"),
    ],
)
def test_bad_frames_raise_one_line_errors(tmp_path, change, message):
    frame = detection_frame(3, "scene-a:0", 0)
    change(frame)
    with pytest.raises(PredictionLogError, match=message) as error:
        write_prediction_log(tmp_path / "p.mcap", [frame], class_names=CLASSES, time_step=TIME_STEP)
    assert "\n" not in str(error.value)
    assert not (tmp_path / "p.mcap").exists()


def test_bad_arguments_and_unreadable_files(tmp_path):
    with pytest.raises(PredictionLogError, match="time_step must be positive"):
        write_prediction_log(tmp_path / "p.mcap", FRAMES, class_names=CLASSES, time_step=0.0)
    with pytest.raises(PredictionLogError, match="no prediction log"):
        read_prediction_log(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(PredictionLogError, match="not a readable prediction log"):
        read_prediction_log(junk)
    path = tmp_path / "p.mcap"
    write_prediction_log(path, FRAMES, class_names=CLASSES, time_step=TIME_STEP)
    with pytest.raises(PredictionLogError, match="has no topic /other"):
        read_prediction_log(path, topic="/other")
