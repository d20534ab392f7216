"""lfplatform: range-view LiDAR detection and motion forecasting (LaserFlow)."""

import os as _os

__version__ = "0.1.0"

# OpenMP's wait policy is libgomp's own unless LFPLATFORM_OMP_PASSIVE=1 (libgomp reads it when torch is loaded, so
# it has to be set before `import torch`). Threads that spin briefly at the end of a parallel region train 1.2x
# faster on a machine of their own (docs/benchmarks.md, "Which lever gave what"); on one shared with other
# compute jobs a pre-empted thread stalls every barrier, and LFPLATFORM_OMP_PASSIVE=1 makes them sleep instead
# (the test suite does: tests/conftest.py). An OMP_WAIT_POLICY already in the environment wins.
# OMP_WAIT_POLICY_SET tells whether it was set here (a child process of a different setting must drop it).
_OMP_PASSIVE_ON, _OMP_PASSIVE_OFF = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")
_omp_passive = _os.environ.get("LFPLATFORM_OMP_PASSIVE", "0").strip().lower()
if _omp_passive not in _OMP_PASSIVE_ON + _OMP_PASSIVE_OFF:
    import warnings as _warnings

    _warnings.warn(f"LFPLATFORM_OMP_PASSIVE={_omp_passive!r} is not 0 or 1: OpenMP's wait policy is left as it is; "
                   "set LFPLATFORM_OMP_PASSIVE=1 to make its threads sleep at barriers", stacklevel=2)
OMP_WAIT_POLICY_SET = _omp_passive in _OMP_PASSIVE_ON and "OMP_WAIT_POLICY" not in _os.environ
if OMP_WAIT_POLICY_SET:
    _os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def configs_dir() -> str:
    """The folder of lfplatform's Hydra configs: the primary config ``lfplatform.yaml`` and its groups."""
    from pathlib import Path

    import lfplatform.configs

    return str(Path(lfplatform.configs.__file__).resolve().parent)


def __getattr__(name: str):
    # `lfplatform.load_model` without importing torch when only the CLI (or the version) is wanted
    if name in ("load_model", "LoadedModel"):
        from lfplatform.inference import loaded_model

        return getattr(loaded_model, name)
    raise AttributeError(f"module 'lfplatform' has no attribute {name!r}")
