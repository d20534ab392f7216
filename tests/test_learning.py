"""End-to-end learning checks: the real network, loss, decoding and metrics on simulated data."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lfplatform.curriculum import build_curriculum
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scene
from lfplatform.geometry.iou import bev_iou
from lfplatform.losses import LaserFlowLoss
from lfplatform.metrics import BEVAveragePrecision
from lfplatform.model.network import build_network

TINY_SENSOR = dataclasses.replace(SensorSpec.preset("small"), name="tiny", width=256, max_range=40.0)


@pytest.fixture(scope="module")
def one_sample_batch():
    scene = simulate_scene(
        SimConfig(num_sweeps=9, num_blocks=2, num_vehicles=20, num_parked=30, num_pedestrians=0, num_bicycles=0),
        TINY_SENSOR,
        0,
    )
    builder = SampleBuilder(TINY_SENSOR, num_sweeps=3, future_steps=2, future_interval=0.2, min_points=15)
    batch = builder.collate([builder.build(scene, 3)])
    assert int((batch.box_class == 1).sum()) >= 3, "the sample needs a few well-observed vehicles"
    # No object may straddle the image seam (column 0 / W-1): its two sides are captured a whole revolution
    # apart, so a moving one has two inconsistent appearances for a single label and cannot be fitted exactly.
    columns = (batch.obj_index[0].unsqueeze(0) == torch.arange(batch.boxes.shape[1]).view(-1, 1, 1)).any(dim=1)
    assert not (columns[:, 0] & columns[:, -1]).any()
    return builder, batch


def _network(fusion: str, builder: SampleBuilder):
    torch.manual_seed(0)
    return build_network(
        {"name": fusion},
        {"channels": 16, "num_stages": 2, "blocks_per_stage": 1},
        {"name": "vehicle", "hidden_channels": 32},
        in_channels=builder.in_channels,
        num_sweeps=builder.num_sweeps,
        num_time_steps=builder.time_steps,
        sensor=TINY_SENSOR,
    )


@pytest.mark.slow
@pytest.mark.parametrize("fusion", ["early", "late", "proposed"])
def test_small_model_overfits_one_sample(fusion, one_sample_batch):
    from lfplatform.decode.postprocess import detect_objects

    builder, batch = one_sample_batch
    network = _network(fusion, builder)
    loss_fn = LaserFlowLoss()
    curriculum = build_curriculum("none", builder.time_steps)
    cls_target = (batch.cls == 1).long()  # vehicle head: vehicles are class 1, everything else background
    optimizer = torch.optim.Adam(network.parameters(), lr=3e-3)
    losses = []
    for _ in range(300):
        total = loss_fn(network(batch), batch, cls_target, curriculum)["total"]
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        losses.append(float(total))
    assert losses[-1] < 0.1 * losses[0], (losses[0], losses[-1])

    network.eval()
    with torch.no_grad():
        detections = detect_objects(network(batch), batch.xyz[:, 0], batch.valid[:, 0], score_threshold=0.5)
    keep = (batch.box_class[0] == 1) & batch.box_valid[0, :, 0]
    target = {"boxes": batch.boxes[0, keep, 0], "labels": torch.ones(int(keep.sum()), dtype=torch.long)}
    # Every vehicle is found at 0.7 IoU. AP may lose a little to one duplicate cluster ranked among the true
    # boxes: whether a few pixels of one car are still off after 300 steps depends on the float reduction order
    # (with late fusion and one intra-op thread a 0.2-IoU fragment scored 0.82 gives AP 0.88).
    frame = detections[0]
    assert bool((bev_iou(frame["boxes"], target["boxes"]).max(dim=0).values >= 0.7).all())
    ap = BEVAveragePrecision(iou_threshold={"vehicle": 0.7}, classes=("vehicle",))
    ap.update(detections, [target])
    assert float(ap.compute()["AP/vehicle"]) >= 0.85

    # The decoded forecasts follow the motion: on the moving vehicles they beat holding the t = 0 box still.
    best, match = bev_iou(frame["boxes"], target["boxes"]).max(dim=1)
    future = batch.boxes[0, keep][match[best >= 0.7], -1, :2]
    predicted = frame["trajectory"][best >= 0.7]
    moving = (future - predicted[:, 0]).norm(dim=-1) > 1.0
    assert int(moving.sum()) >= 2, "the sample needs moving vehicles"
    model_error = (predicted[moving, -1] - future[moving]).norm(dim=-1).mean()
    zero_motion_error = (predicted[moving, 0] - future[moving]).norm(dim=-1).mean()
    assert model_error < 0.25 * zero_motion_error, (float(model_error), float(zero_motion_error))
