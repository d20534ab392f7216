"""``lfplatform predict``: detections and forecasts of a split or an MCAP log, written as an MCAP log."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from lfplatform.errors import CheckpointError
from lfplatform.training.commands import ConfigValueError, one_line_reason


def predict(cfg, trainer, module, datamodule, checkpoint: dict[str, Any] | None, run_dir: Path) -> None:
    """Detections and forecasts of every frame of ``input`` (a split name or an .mcap log), run sweep by sweep
    with the streaming predictor (each sweep's features are computed once), written as an MCAP log:
    foxglove.SceneUpdate markers and machine-readable objects at the input point clouds' timestamps."""
    from lfplatform.evaluation.prediction_log import write_prediction_log
    from lfplatform.inference.streaming import predict_sequence

    if checkpoint is None:
        raise ConfigValueError("predict needs a checkpoint: ckpt_path=PATH or ckpt_path=last")
    output = Path(cfg.output) if cfg.output else run_dir / "predictions.mcap"
    if output.suffix != ".mcap":
        raise ConfigValueError(f"output={output}: predictions are written as MCAP; name the file *.mcap")
    try:
        module.load_state_dict(checkpoint["state_dict"])
    except RuntimeError as exc:  # missing / unexpected keys or shapes: another architecture
        raise CheckpointError(f"ckpt_path={cfg.ckpt_path}: its weights do not fit the model ({one_line_reason(exc)})") from exc
    use_cuda = cfg.trainer.accelerator in ("gpu", "cuda", "auto") and torch.cuda.is_available()
    network = module.network.to("cuda" if use_cuda else "cpu").eval()
    datamodule.predict_split = str(cfg.input)
    builder = datamodule.predict_builder()
    from lfplatform.training.console import ItemProgress

    frames, timestamps, coordinate_frames = [], {}, set()
    with torch.no_grad(), ItemProgress() as progress:
        for count, scene in enumerate(datamodule.predict_scenes(), start=1):
            coordinate_frames.add(scene.frame_id)
            for frame in predict_sequence(network, scene, builder, module.postprocess_cfg):
                sweep_index = int(frame["frame_id"].rsplit(":", 1)[1])
                timestamps[frame["frame_id"]] = float(scene.sweeps[sweep_index].timestamp)
                frames.append(frame)
            progress.update(f"predict {datamodule.predict_split}", count, None, f"scenes, {len(frames)} frames")
    if len(coordinate_frames) > 1:
        raise ConfigValueError(
            f"input={cfg.input}: its point clouds lie in several frames ({', '.join(sorted(coordinate_frames))}); "
            "predict one log (or one sensor's logs) at a time"
        )
    # the markers are drawn in the input clouds' frame, at their stamps, so Foxglove places them over the input
    count = write_prediction_log(
        output, frames, class_names=module.classes, time_step=module.future_interval, frame_timestamps=timestamps,
        frame_id=coordinate_frames.pop() if coordinate_frames else "lidar",
    )
    print(f"wrote {count} frames of predictions to {output.resolve()}", flush=True)
