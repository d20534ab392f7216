"""Streaming inference: cached per-sweep features give the same outputs as the full recompute, frame by frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scene
from lfplatform.inference import (
    StreamingError,
    StreamingPredictor,
    SweepInput,
    batch_from_sweeps,
    predict_sequence,
    sweep_input_from_scene,
)
from lfplatform.model.network import build_network
from lfplatform.registry import FUSION

from conftest import group_config

SENSOR = SensorSpec("tiny16", tuple(np.linspace(10.0, -25.0, 16)), 128, max_range=60.0)
NUM_SWEEPS = 3
FRAMES = 7  # frames with a full history
SIM = SimConfig(num_sweeps=NUM_SWEEPS - 1 + FRAMES, warmup_s=0.5, ego_speed_min=6.0, ego_speed_max=10.0)


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(SIM, SENSOR, seed=3)


@pytest.fixture(scope="module")
def builder():
    return SampleBuilder(SENSOR, num_sweeps=NUM_SWEEPS, future_steps=2, map_channels=True)


def _fusion_options(fusion: str, **overrides) -> dict:
    """The shipped config of a registered fusion, with 8 channels where it has a channel option."""
    options = {**group_config("fusion", fusion), **overrides}
    return {**options, "channels": 8} if "channels" in options else options


def _network(fusion: str, builder: SampleBuilder, **fusion_overrides):
    torch.manual_seed(0)
    net = build_network(
        _fusion_options(fusion, **fusion_overrides), {"channels": 8, "num_stages": 2, "blocks_per_stage": 1}, {"name": "vehicle"},
        in_channels=builder.in_channels, num_sweeps=NUM_SWEEPS, num_time_steps=builder.time_steps, sensor=SENSOR,
    )
    # non-trivial running statistics, so that eval-mode BatchNorm is not the identity
    gen = torch.Generator().manual_seed(1)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(0.2 * torch.randn(module.num_features, generator=gen))
            module.running_var.copy_(0.5 + torch.rand(module.num_features, generator=gen))
    return net.eval()


def _max_difference(a, b) -> float:
    return max(
        float((getattr(a, name) - getattr(b, name)).abs().max())
        for name in ("logits", "log_dims", "displacement", "rotation", "log_scale")
    )


@pytest.mark.parametrize(
    ("fusion", "overrides"), [(name, {}) for name in FUSION.names()] + [("proposed", {"range_change": False})]
)
def test_streaming_equals_full_recompute_over_a_moving_sequence(fusion, overrides, scene, builder):
    net = _network(fusion, builder, **overrides)
    predictor = StreamingPredictor(net, SENSOR, NUM_SWEEPS, builder.channel_names)
    assert predictor.mode == ("cached" if net.fusion.supports_streaming else "recompute")
    if fusion in ("proposed", "late", "early"):
        assert predictor.mode == ("recompute" if fusion == "early" else "cached")
    poses = np.stack([s.sensor_to_world for s in scene.sweeps])
    assert np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3]) > 3.0  # the ego really moves

    checked = 0
    with torch.no_grad():
        for index in range(len(scene.sweeps)):
            out = predictor.step(sweep_input_from_scene(scene, index, builder))
            assert predictor.ready == (index >= NUM_SWEEPS - 1)
            if not predictor.ready:
                continue
            full = net(builder.collate([builder.build(scene, index)]))  # the training/eval data path
            assert _max_difference(out, full) <= 1e-5
            checked += 1
    assert checked == FRAMES


def test_warmup_frames_match_a_batch_padded_with_the_oldest_sweep(scene, builder):
    net = _network("proposed", builder)
    predictor = StreamingPredictor(net, SENSOR, NUM_SWEEPS)
    sweeps = [sweep_input_from_scene(scene, i, builder) for i in range(2)]
    with torch.no_grad():
        first = predictor.step(sweeps[0])
        second = predictor.step(sweeps[1])
        padded_first = net(batch_from_sweeps(sweeps[:1], NUM_SWEEPS, builder.channel_names))
        padded_second = net(batch_from_sweeps(sweeps[::-1], NUM_SWEEPS, builder.channel_names))
    assert predictor.history_length == 2 and not predictor.ready
    assert _max_difference(first, padded_first) <= 1e-5
    assert _max_difference(second, padded_second) <= 1e-5


def test_sweep_input_matches_the_sample_builder(scene, builder):
    sample = builder.build(scene, 4)
    sweep = sweep_input_from_scene(scene, 4, builder)
    assert torch.equal(sweep.images, sample["images"][0])
    assert torch.equal(sweep.xyz, sample["xyz"][0])
    assert torch.equal(sweep.valid, sample["valid"][0])
    batch = batch_from_sweeps([sweep_input_from_scene(scene, 4 - s, builder) for s in range(NUM_SWEEPS)],
                              NUM_SWEEPS, builder.channel_names)
    assert torch.allclose(batch.sweep_to_current[0], sample["sweep_to_current"], atol=1e-6)


def test_predict_sequence_gives_one_frame_per_sample(scene, builder):
    net = _network("proposed", builder)
    short = dataclasses.replace(scene, sweeps=scene.sweeps[:NUM_SWEEPS + 1], labels=None)
    frames = predict_sequence(net, short, builder, {"score_threshold": 0.0, "max_objects": 5})
    assert [f["frame_id"] for f in frames] == [f"{scene.name}:{i}" for i in builder.sample_indices(short)]
    assert all(f["boxes"].shape[1] == 5 and 1 <= f["boxes"].shape[0] <= 5 for f in frames)
    assert len(predict_sequence(net, short, builder, include_warmup=True)) == len(short.sweeps)


def test_predict_sequence_with_folded_batchnorm_gives_the_unfolded_detections(scene, builder):
    net = _network("proposed", builder)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():  # running statistics that are not the identity, so folding changes the weights
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.copy_(0.1 * torch.randn(module.num_features, generator=gen))
                module.running_var.copy_(0.5 + torch.rand(module.num_features, generator=gen))
    short = dataclasses.replace(scene, sweeps=scene.sweeps[:NUM_SWEEPS + 2], labels=None)
    options = {"score_threshold": 0.0, "max_objects": 5}
    folded = predict_sequence(net, short, builder, options)
    plain = predict_sequence(net, short, builder, options, fold_batchnorm=False)
    assert len(folded) == len(plain) > 0
    for a, b in zip(folded, plain):
        torch.testing.assert_close(a["scores"], b["scores"], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(a["boxes"], b["boxes"], rtol=1e-4, atol=1e-4)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # the caller's network is unchanged
    with pytest.raises(StreamingError, match="train mode"):
        predict_sequence(net.train(), short, builder, options)


def test_bad_inputs_are_refused_with_the_fix(scene, builder):
    net = _network("proposed", builder)
    with pytest.raises(StreamingError, match="num_sweeps=3"):
        StreamingPredictor(net, SENSOR, 4)
    other = dataclasses.replace(SENSOR, elevations_deg=tuple(np.linspace(9.0, -25.0, 16)))
    with pytest.raises(StreamingError, match="beam table"):
        StreamingPredictor(net, other, NUM_SWEEPS)
    predictor = StreamingPredictor(net, SENSOR, NUM_SWEEPS)
    sweep = sweep_input_from_scene(scene, 0, builder)
    with pytest.raises(StreamingError, match="channels"):
        predictor.step(SweepInput(sweep.images[:3], sweep.xyz, sweep.valid, sweep.sensor_to_world))
    with pytest.raises(StreamingError, match=r"\(H, W, 3\)"):
        SweepInput(sweep.images, sweep.xyz[:, :5], sweep.valid, sweep.sensor_to_world)
    net.train()
    with pytest.raises(StreamingError, match="network.eval"):
        predictor.step(sweep)
    assert predictor.history_length == 0
