"""Writing detections and forecasts to disk."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

import torch


def frame_to_json(frame: dict) -> dict:
    """One frame's detections as plain JSON: lists of floats per field, frame id kept."""
    return {k: v.detach().cpu().tolist() if torch.is_tensor(v) else v for k, v in frame.items()}


def write_predictions(frames: Iterable[dict], path: Path) -> int:
    """Write one JSON object per frame (boxes, scores, labels, trajectory, yaw, scale, frame_id) atomically.
    Returns the number of frames."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    count = 0
    with tmp.open("w") as f:
        for frame in frames:
            f.write(json.dumps(frame_to_json(frame)) + "\n")
            count += 1
    os.replace(tmp, path)
    return count
