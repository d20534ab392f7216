"""lfplatform export: ONNX (run with onnxruntime) and torch.export files of a trained network give eager
PyTorch's head outputs within 1e-4 at batch sizes other than the traced one."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch

import lfplatform
from lfplatform.data.sensor import SensorSpec
from lfplatform.errors import UserError
from lfplatform.export import OUTPUT_NAMES, ExportError, TensorNetwork, export_program, load_runner
from lfplatform.export.command import main as export_main
from lfplatform.export.exporters import eager_runner, example_inputs, max_difference, write
from lfplatform.inference import batch_from_sweeps
from lfplatform.model.network import build_network


@pytest.mark.parametrize("fmt,suffix", [("onnx", ".onnx"), ("torch_export", ".pt2")])
def test_export_matches_eager_at_any_batch_size(trained_checkpoint, tmp_path, capsys, fmt, suffix):
    path, module, datamodule = trained_checkpoint
    out = tmp_path / f"model{suffix}"
    assert export_main([f"ckpt_path={path}", f"format={fmt}", f"out={out}", "latency_runs=2"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out.resolve()}" in printed and f"{fmt} " in printed and "eager" in printed
    wrapper = TensorNetwork(module.network, datamodule.channel_names).eval()
    run = load_runner(fmt, out)
    shape = (datamodule.num_sweeps, datamodule.in_channels, datamodule.sensor.height, datamodule.sensor.width)
    for size in (1, 3):
        inputs = example_inputs(shape, size, seed=10 + size)
        got = run(inputs)
        assert got[0].shape[0] == size
        assert max_difference(got, eager_runner(wrapper)(inputs)) <= 1e-4

    # real sweeps: the outputs of the network on the batch the streaming predictor would build
    model = lfplatform.load_model(path)
    scene = datamodule.source.load(datamodule.source.scenes("test")[0])
    window = scene.sweeps[-model.num_sweeps:][::-1]
    batch = batch_from_sweeps([model.sweep_input(s.points, s.sensor_to_world, s.ring, dict(s.fields)) for s in window],
                              model.num_sweeps, model.channel_names)
    with torch.no_grad():
        expected = module.network(batch)
    got = run((batch.images, batch.xyz, batch.valid, batch.sweep_to_current))
    for name, value in zip(OUTPUT_NAMES, got):
        np.testing.assert_allclose(value, getattr(expected, name).numpy(), rtol=0, atol=1e-4)


@pytest.mark.parametrize("motion_state", [False, True])
def test_a_fusion_without_precomputed_elevation_limits_exports(motion_state):
    """The warp called without limits (as a plugin may) computes them as tensors: no data-dependent float(). A
    head with a moving logit exports it as a sixth output."""
    sensor = SensorSpec("tiny8", tuple(np.linspace(5.0, -20.0, 8)), 64, max_range=40.0)
    network = build_network({"name": "gated", "channels": 16}, {"channels": 16, "num_stages": 2, "blocks_per_stage": 1},
                            {"name": "vehicle", "motion_state": motion_state}, in_channels=3, num_sweeps=3,
                            num_time_steps=2, sensor=sensor).eval()
    wrapper = TensorNetwork(network, ("range", "intensity", "valid")).eval()
    assert wrapper.output_names == OUTPUT_NAMES + (("moving_logit",) if motion_state else ())
    program = export_program(wrapper, example_inputs((3, 3, 8, 64), 2))
    inputs = example_inputs((3, 3, 8, 64), 3, seed=1)
    with torch.no_grad():
        got = tuple(t.numpy() for t in program.module()(*inputs))
    assert len(got) == len(wrapper.output_names) and got[-1].shape == ((3, 8, 64) if motion_state else (3, 2, 2, 8, 64))
    assert max_difference(got, eager_runner(wrapper)(inputs)) <= 1e-5
    with pytest.raises(AssertionError, match="gives 5 outputs, eager PyTorch 6"):
        max_difference(got[:5], got[:5] + (got[0],))


def test_bad_export_arguments_are_one_line_errors(trained_checkpoint, tmp_path):
    path, _, _ = trained_checkpoint
    with pytest.raises(ExportError, match="format=onnx or format=torch_export"):
        export_main([f"ckpt_path={path}", "format=tflite"])
    with pytest.raises(ExportError, match=r"\*\.onnx"):
        export_main([f"ckpt_path={path}", "format=onnx", f"out={tmp_path / 'model.pt2'}"])
    with pytest.raises(ExportError, match="unknown argument 'device=cuda'"):
        export_main([f"ckpt_path={path}", "format=onnx", "device=cuda"])
    with pytest.raises(ExportError, match="needs a checkpoint"):
        export_main(["format=onnx"])


def test_ckpt_path_last_exports_the_newest_run_below_output_root(trained_checkpoint, tmp_path, capsys):
    path, _, _ = trained_checkpoint
    with pytest.raises(UserError, match="no run with checkpoints/last.ckpt under"):
        export_main(["ckpt_path=last", "format=torch_export", f"output_root={tmp_path / 'runs'}"])
    older, newer = (tmp_path / "runs" / name / "checkpoints" / "last.ckpt" for name in ("a", "b"))
    for target in (older, newer):
        target.parent.mkdir(parents=True)
    older.write_bytes(b"not a checkpoint")  # picked instead of the newest, it would fail to load
    shutil.copyfile(path, newer)
    os.utime(older, (1e9, 1e9))
    out = tmp_path / "model.pt2"
    assert export_main(["ckpt_path=last", "format=torch_export", f"out={out}",
                        f"output_root={tmp_path / 'runs'}"]) == 0
    assert f"wrote {out.resolve()}" in capsys.readouterr().out
    assert out.stat().st_size > 0


@pytest.mark.parametrize("fmt,suffix", [("onnx", ".onnx"), ("torch_export", ".pt2")])
def test_a_fusion_with_range_change_exports_at_any_batch_size(tmp_path, fmt, suffix):
    sensor = SensorSpec("tiny8", tuple(np.linspace(5.0, -20.0, 8)), 64, max_range=40.0)
    torch.manual_seed(0)
    network = build_network({"name": "proposed", "channels": 8, "range_change": True},
                            {"channels": 16, "num_stages": 2, "blocks_per_stage": 1}, {"name": "vehicle"},
                            in_channels=3, num_sweeps=3, num_time_steps=2, sensor=sensor).eval()
    wrapper = TensorNetwork(network, ("range", "intensity", "valid")).eval()
    path = write(wrapper, example_inputs((3, 3, 8, 64), 2), fmt, tmp_path / f"model{suffix}")
    run = load_runner(fmt, path)
    for size in (1, 3):
        inputs = example_inputs((3, 3, 8, 64), size, seed=size)
        assert max_difference(run(inputs), eager_runner(wrapper)(inputs)) <= 1e-4
