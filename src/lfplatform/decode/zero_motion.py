"""The zero-motion forecast: every detection's t = 0 box held still for the whole horizon.

A reference, not a model: evaluated with the detector's own t = 0 boxes, its L2 error at t > 0 is what a
forecaster that predicts no motion at all would score, so the gap to the model's L2 is the motion it learned.
"""

from __future__ import annotations

from typing import Any

FORECASTS = ("model", "zero_motion")


def hold_still(frame: dict[str, Any]) -> dict[str, Any]:
    """A copy of one frame's objects (see :func:`lfplatform.decode.postprocess.detect_objects`) whose
    trajectory (N, T+1, 2) and yaw (N, T+1) repeat their t = 0 values at every step. Scores, boxes, dims and the
    predicted scales are unchanged."""
    held = dict(frame)
    trajectory, yaw = frame["trajectory"], frame["yaw"]
    held["trajectory"] = trajectory[:, :1].expand_as(trajectory).clone()
    held["yaw"] = yaw[:, :1].expand_as(yaw).clone()
    return held


def check_forecast(forecast: str) -> str:
    """``forecast`` if it is one of :data:`FORECASTS`, else a ValueError naming the choices."""
    if forecast not in FORECASTS:
        raise ValueError(f"evaluation.forecast must be one of {', '.join(FORECASTS)}, got {forecast!r}")
    return forecast


def apply_forecast(frames: list[dict[str, Any]], forecast: str) -> list[dict[str, Any]]:
    """``model``: the frames as decoded; ``zero_motion``: :func:`hold_still` on each."""
    return frames if check_forecast(forecast) == "model" else [hold_still(frame) for frame in frames]


__all__ = ["FORECASTS", "apply_forecast", "check_forecast", "hold_still"]
