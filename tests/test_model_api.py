"""Using a trained model from Python: lfplatform.load_model and LaserFlowModule.load_from_checkpoint give the
trained module's outputs, from batches and from raw point arrays."""

from __future__ import annotations

import pytest
import torch

import lfplatform
from lfplatform.errors import CheckpointError
from lfplatform.inference import batch_from_sweeps, predict_sequence
from lfplatform.inference.loaded_model import InferenceInputError
from lfplatform.training.module import LaserFlowModule

OUTPUTS = ("logits", "log_dims", "displacement", "rotation", "log_scale")


@pytest.fixture(scope="module")
def scene(trained_checkpoint):
    _, _, datamodule = trained_checkpoint
    source = datamodule.source
    return source.load(source.scenes("test")[0])


def _batch(datamodule):
    datamodule.setup("validate")
    return next(iter(datamodule.val_dataloader()))


def test_load_from_checkpoint_gives_the_trained_modules_outputs(trained_checkpoint):
    path, module, datamodule = trained_checkpoint
    loaded = LaserFlowModule.load_from_checkpoint(path)
    assert isinstance(loaded, LaserFlowModule) and not loaded.training
    assert loaded.classes == module.classes and loaded.postprocess_cfg == module.postprocess_cfg
    batch = _batch(datamodule)
    with torch.no_grad():
        expected, got = module.network(batch), loaded.network(batch)
    for name in OUTPUTS:
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), rtol=0, atol=1e-6)
    with torch.no_grad():
        detections = loaded.detect(got, batch)
        reference = module.detect(expected, batch)
    for frame, ref in zip(detections, reference):
        torch.testing.assert_close(frame["boxes"], ref["boxes"])


def test_load_model_detects_from_raw_points_as_the_trained_network(trained_checkpoint, scene):
    path, module, datamodule = trained_checkpoint
    model = lfplatform.load_model(path, device="cpu")
    assert model.sensor == datamodule.sensor and model.num_sweeps == datamodule.num_sweeps
    assert model.channel_names == datamodule.channel_names and model.classes == module.classes
    assert model.postprocess == module.postprocess_cfg and model.time_step == module.future_interval

    builder = datamodule.predict_builder()
    last = len(scene.sweeps) - 1
    window = scene.sweeps[last - model.num_sweeps + 1:]
    # two training steps leave every probability under the run's threshold: decode the most confident pixels
    with torch.no_grad():
        probability = torch.softmax(module.network(batch_from_sweeps(
            [model.sweep_input(s.points, s.sensor_to_world, s.ring, dict(s.fields)) for s in window[::-1]],
            model.num_sweeps, model.channel_names)).logits, dim=1)[:, 1:].amax(dim=1)
    model.postprocess["score_threshold"] = float(torch.quantile(probability.flatten(), 0.99))
    reference = predict_sequence(module.network, scene, builder, model.postprocess, fold_batchnorm=False)
    frame = model.detect(
        [s.points for s in window], [s.sensor_to_world for s in window], rings=[s.ring for s in window],
        fields=[{name: s.fields[name] for name in ("height_above_ground", "on_road")} for s in window],
    )
    expected = reference[-1]
    assert expected["frame_id"].endswith(f":{last}") and len(expected["boxes"]) > 0
    for key in ("boxes", "scores", "labels", "trajectory", "yaw", "scale", "dims"):
        torch.testing.assert_close(frame[key], expected[key], rtol=0, atol=1e-5)
    assert frame["class_names"] == [module.classes[int(i)] for i in expected["labels"]]
    steps = module.network.head.num_time_steps
    assert frame["trajectory"].shape[1:] == (steps, 2) and frame["scale"].shape[1:] == (steps, 2)
    torch.testing.assert_close(frame["times"], torch.arange(steps, dtype=torch.float32) * module.future_interval)

    # the head outputs behind it equal the trained network's on the same sweeps
    sweeps = [model.sweep_input(s.points, s.sensor_to_world, s.ring, dict(s.fields)) for s in window]
    batch = batch_from_sweeps(sweeps[::-1], model.num_sweeps, model.channel_names)
    stream = model.stream()
    for sweep in sweeps:
        out = stream.predictor.step(sweep)
    assert stream.ready
    with torch.no_grad():
        full = module.network(batch)
    for name in OUTPUTS:
        torch.testing.assert_close(getattr(out, name), getattr(full, name), rtol=0, atol=1e-5)


def test_load_model_refuses_bad_inputs_with_the_fix(trained_checkpoint, scene, tmp_path):
    path, _, _ = trained_checkpoint
    model = lfplatform.load_model(path)
    sweep = scene.sweeps[0]
    with pytest.raises(InferenceInputError, match="fields="):
        model.detect([sweep.points], [sweep.sensor_to_world])
    with pytest.raises(InferenceInputError, match="pass 1 to"):
        model.detect([sweep.points] * (model.num_sweeps + 1), [sweep.sensor_to_world] * (model.num_sweeps + 1))
    with pytest.raises(InferenceInputError, match="one of each per sweep"):
        model.detect([sweep.points], [], fields=[dict(sweep.fields)])
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        lfplatform.load_model(tmp_path / "missing.ckpt")
    pickled = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"config": {}}, "code": CheckpointError("x")}, pickled)
    with pytest.raises(CheckpointError, match="refused"):
        lfplatform.load_model(pickled)
