"""``calibration_<stage>.json``: a run's trajectory-calibration curves, kept so that studies can plot them."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import torch

from lfplatform.atomic_files import write_text_atomic
from lfplatform.json_values import strict_json


def _restore(value: Any) -> Any:
    if isinstance(value, list):
        return [_restore(item) for item in value]
    return math.nan if value is None else value


def write_calibration(path: str | os.PathLike, calibration: Mapping[str, Any], time_step: float) -> Path:
    """Write ``TrajectoryCalibration.compute()`` ("expected" (K,), "observed" (2, S, K), "num_samples" (S,),
    "miscalibration") and the seconds per step, atomically; NaN is stored as null."""
    payload = {**calibration, "time_step": float(time_step)}
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, strict_json(payload) + "\n")
    return target


def read_calibration(path: str | os.PathLike) -> dict[str, Any]:
    """A file of :func:`write_calibration`: lists back as float64 tensors (null as NaN), time_step a float."""
    source = Path(path)
    try:
        payload = json.loads(source.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read calibration from {source} ({err}); it is written by `lfplatform test`") from None
    if not isinstance(payload, dict) or "expected" not in payload or "observed" not in payload:
        raise ValueError(f"{source} holds no 'expected'/'observed' calibration curves")
    result: dict[str, Any] = {"time_step": float(payload.get("time_step", 1.0))}
    for key, value in payload.items():
        if key != "time_step":
            result[key] = torch.tensor(_restore(value), dtype=torch.float64) if isinstance(value, list) else value
    return result
