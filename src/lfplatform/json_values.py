"""The one way lfplatform writes numbers to JSON that any parser reads: NaN and infinities (a metric with nothing
to score) become null, tensors and numpy values plain numbers or nested lists."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch


def finite_or_null(value: Any) -> Any:
    """``value`` with tensors / numpy arrays as numbers or nested lists, mapping keys as strings, and every
    non-finite float as None; strings, bools, None and other JSON values are kept.

    Raises:
        TypeError: a value JSON has no type for (e.g. an object), naming its type.
    """
    if isinstance(value, Mapping):
        return {str(key): finite_or_null(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(item) for item in value]
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return finite_or_null(value.tolist()) if value.ndim else finite_or_null(value.item())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"cannot write a {type(value).__name__} to JSON")


def strict_json(value: Any, **options: Any) -> str:
    """``json.dumps`` of :func:`finite_or_null` (``value``) with ``allow_nan=False``; ``options`` go to dumps."""
    return json.dumps(finite_or_null(value), allow_nan=False, **options)
