"""The shipped Foxglove layout shows what lfplatform writes: the input log's cloud and boxes and the
prediction log's boxes, forecasts and uncertainty, followed in the input cloud's frame."""

from __future__ import annotations

import json
from importlib import resources

from lfplatform.data.mcap import LIDAR_FRAME, McapTopics
from lfplatform.evaluation.prediction_log import PredictionTopics


def test_the_layout_names_the_topics_and_frame_that_are_written():
    layout = json.loads((resources.files("lfplatform.evaluation") / "foxglove" / "laserflow_layout.json").read_text())
    panels = layout["configById"]
    scene = panels["3D!laserflow"]
    assert set(scene["topics"]) == {McapTopics().lidar, McapTopics().markers, PredictionTopics().markers}
    assert all(topic["visible"] for topic in scene["topics"].values())
    assert scene["followTf"] == LIDAR_FRAME
    assert panels["RawMessages!objects"]["topicPath"] == PredictionTopics().objects
    assert {layout["layout"]["first"], layout["layout"]["second"]} == set(panels)
