"""Up-front checks of the config values that are otherwise read late: the seed, the optimiser and learning-rate
schedule (read at the first step, the decay only after the warm-up), the post-processing and the evaluation
protocol (read at the first validation, after training). A wrong value fails before anything runs, in one line
that names the key."""

from __future__ import annotations

import inspect
import math
import numbers
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

from lfplatform.errors import UserError, finite_real, near_keys

OPTIMIZERS = ("adamw", "adam")
DECAYS = ("cosine", "exponential", "constant")


class ConfigCheckError(UserError, ValueError):
    """A config value out of its range or of the wrong type."""


def _number(key: str, value: Any, low: float | None = None, high: float | None = None, *, low_open: bool = False,
            integer: bool = False) -> float:
    kind = "an integer" if integer else "a number"
    number = finite_real(value)
    if math.isnan(number) or (integer and not isinstance(value, numbers.Integral)):
        raise ConfigCheckError(f"{key} must be {kind}, got {value!r}")
    value = number
    too_low = low is not None and (value <= low if low_open else value < low)
    if too_low or (high is not None and value > high):
        lo = "" if low is None else f"{'(' if low_open else '['}{low:g}"
        hi = "inf)" if high is None else f"{high:g}]"
        raise ConfigCheckError(f"{key} must lie in {lo}, {hi}, got {value:g}")
    return value


def _mapping(key: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigCheckError(f"{key} must be a mapping of class name to value, got {value!r}")
    return value


def check_seed(seed: Any) -> int:
    return int(_number("seed", seed, 0, 2**32 - 1, integer=True))


def check_optimization(optimizer: Mapping[str, Any], scheduler: Mapping[str, Any]) -> None:
    """``model.optimizer`` (name, lr, weight_decay) and ``model.scheduler`` (warmup_steps, decay, min_lr_ratio,
    gamma, decay_every), as :mod:`lfplatform.training.optim` reads them."""
    name = optimizer.get("name", "adamw")
    if name not in OPTIMIZERS:
        raise ConfigCheckError(f"unknown optimizer '{name}'; use model.optimizer.name={' or '.join(OPTIMIZERS)}")
    _number("model.optimizer.lr", optimizer.get("lr"), 0.0, low_open=True)
    _number("model.optimizer.weight_decay", optimizer.get("weight_decay", 0.0), 0.0)
    _number("model.scheduler.warmup_steps", scheduler.get("warmup_steps", 0), 0, integer=True)
    decay = scheduler.get("decay", "cosine")
    if decay not in DECAYS:
        raise ConfigCheckError(f"unknown lr decay '{decay}'; use model.scheduler.decay={', '.join(DECAYS)}")
    _number("model.scheduler.min_lr_ratio", scheduler.get("min_lr_ratio", 0.0), 0.0, 1.0)
    _number("model.scheduler.gamma", scheduler.get("gamma", 0.99), 0.0, 1.0, low_open=True)
    _number("model.scheduler.decay_every", scheduler.get("decay_every", 1), 1, integer=True)


def check_postprocess(postprocess: Mapping[str, Any]) -> None:
    """``model.postprocess``: the keyword arguments of :func:`lfplatform.decode.postprocess.detect_objects`."""
    from lfplatform.decode.postprocess import SCORES, detect_objects

    known = {name for name, p in inspect.signature(detect_objects).parameters.items() if p.kind is p.KEYWORD_ONLY}
    unknown = sorted(set(postprocess) - known)
    if unknown:
        raise ConfigCheckError(f"unknown model.postprocess keys {unknown}; expected a subset of {sorted(known)}")
    if "score" in postprocess and postprocess["score"] not in ("auto", *SCORES):
        raise ConfigCheckError(
            f"model.postprocess.score={postprocess['score']}: use auto (localised when the loss trains the "
            f"uncertainty, else probability), {' or '.join(SCORES)}"
        )
    ranges = {"score_threshold": (0.0, 1.0, False, False), "nms_iou": (0.0, 1.0, False, False),
              "bandwidth": (0.0, None, True, False), "max_objects": (1, None, False, True),
              "localisation_tolerance": (0.0, None, True, False), "motion_gate": (0.0, 1.0, False, False)}
    for key, (low, high, low_open, integer) in ranges.items():
        if key in postprocess:
            _number(f"model.postprocess.{key}", postprocess[key], low, high, low_open=low_open, integer=integer)


def check_evaluation(evaluation: Mapping[str, Any], horizon_s: float) -> None:
    """The evaluation protocol's values: IoU thresholds and recall points in (0, 1], forecast times within the
    forecast horizon (``future_steps * future_interval`` seconds), ``log_images`` a count."""
    for group in ("ap_iou", "forecast_recall"):
        for name, value in _mapping(f"evaluation.{group}", evaluation.get(group, {})).items():
            _number(f"evaluation.{group}.{name}", value, 0.0, 1.0, low_open=True)
    if "forecast_iou" in evaluation:
        _number("evaluation.forecast_iou", evaluation["forecast_iou"], 0.0, 1.0, low_open=True)
    times = evaluation.get("forecast_times", [])
    if isinstance(times, (str, bytes)) or not isinstance(times, (list, tuple)) or not times:
        raise ConfigCheckError(f"evaluation.forecast_times must be a non-empty list of seconds, got {times!r}")
    for t in times:
        _number("evaluation.forecast_times", t, 0.0)
        if float(t) > horizon_s + 1e-9:
            raise ConfigCheckError(
                f"evaluation.forecast_times holds {float(t):g} s, beyond the {horizon_s:g} s the model forecasts "
                "(data.future_steps x data.future_interval); drop it or forecast further"
            )
    if "log_images" in evaluation:
        _number("evaluation.log_images", evaluation["log_images"], 0, integer=True)


def check_run_config(cfg: Mapping[str, Any]) -> None:
    """All of the above on a resolved run config (plain containers)."""
    check_seed(cfg.get("seed", 0))
    model = cfg.get("model") or {}
    check_optimization(model.get("optimizer") or {}, model.get("scheduler") or {})
    postprocess = model.get("postprocess") or {}
    check_postprocess(postprocess)
    if (cfg.get("head") or {}).get("motion_state", False) is not True:  # a bad value is the head's to report

        def positive(value: Any) -> bool:
            return isinstance(value, numbers.Real) and not isinstance(value, bool) and value > 0

        if positive(postprocess.get("motion_gate", 0.0)):
            raise ConfigCheckError(
                "model.postprocess.motion_gate > 0 needs the head's moving logit; set head.motion_state=true or the gate to 0"
            )
        if positive((model.get("loss") or {}).get("motion_state_weight", 0.0)):
            raise ConfigCheckError(
                "model.loss.motion_state_weight > 0 needs a head with a moving logit; set head.motion_state=true"
            )
    data = cfg.get("data") or {}
    steps, interval = data.get("future_steps", 6), data.get("future_interval", 0.5)
    valid = all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in (steps, interval))
    # an invalid forecast layout is the data module's to report
    horizon = float(steps) * float(interval) if valid and steps >= 0 and interval > 0 else math.inf
    check_evaluation(cfg.get("evaluation") or {}, horizon)


_OPEN_SECTIONS = ("trainer.", "logger.", "callbacks.")


def check_added_keys(overrides: list[str]) -> None:
    """Refuse ``+key=value`` overrides that add a key nothing reads (``+foo=1``, ``+evaluation.rooi=atg4d``): the
    key must exist in the config composed without them, or lie in a section that checks its own keys
    (``trainer``, ``logger``, ``callbacks``); group choices and forced additions (``++key=value``) are not checked.
    Raises ConfigValueError naming the near matches. Needs a running Hydra app (it composes the config)."""
    from hydra import compose
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from lfplatform import configs_dir

    groups = {p.name for p in Path(configs_dir()).iterdir() if p.is_dir()}
    parsed = OverridesParser.create().parse_overrides(list(overrides))
    added = [o for o in parsed if o.is_add() and not o.is_force_add() and "/" not in o.key_or_group
             and o.key_or_group not in groups and not o.key_or_group.startswith(("hydra.", *_OPEN_SECTIONS))]
    if not added:
        return
    reference = compose(config_name="lfplatform", overrides=[o.input_line for o in parsed if o not in added])
    for override in added:
        key = override.key_or_group
        if OmegaConf.select(reference, key, default=_ABSENT) is not _ABSENT:
            continue
        where, missing, hint = near_keys(reference, key)
        if not where:
            raise ConfigCheckError(f"{override.input_line}: {_value_part(key, reference)} is a value, not a section; "
                                   "drop the +")
        raise ConfigCheckError(
            f"{override.input_line} adds a key that nothing reads: {where} has no '{missing}' ({hint}); "
            "set an existing key without the + (or ++ to add it anyway)"
        )


_ABSENT = object()


def _value_part(key: str, config: DictConfig) -> str:
    """The longest prefix of ``key`` that names a value (not a section) of ``config``."""
    parts = key.split(".")
    for depth in range(len(parts), 0, -1):
        found = OmegaConf.select(config, ".".join(parts[:depth]), default=_ABSENT)
        if found is not _ABSENT and not isinstance(found, DictConfig):
            return ".".join(parts[:depth])
    return key
