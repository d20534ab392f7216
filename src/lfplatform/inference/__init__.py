"""Inference over sweep sequences: the streaming predictor that reuses per-sweep feature maps."""

from lfplatform.inference.streaming import (
    StreamingError,
    StreamingPredictor,
    SweepInput,
    batch_from_sweeps,
    predict_sequence,
    sweep_input_from_scene,
    sweep_to_current_poses,
)

__all__ = [
    "StreamingError",
    "StreamingPredictor",
    "SweepInput",
    "batch_from_sweeps",
    "predict_sequence",
    "sweep_input_from_scene",
    "sweep_to_current_poses",
]
