"""lfplatform: range-view LiDAR detection and motion forecasting (LaserFlow)."""

import os as _os

__version__ = "0.1.0"

# OpenMP threads that wait at the end of a parallel region sleep instead of spinning (libgomp reads this when
# torch is loaded, so it has to be set before `import torch`). On a machine with as many cores as intra-op
# threads that also runs DataLoader workers or other jobs, spinning threads take the cores the others need and
# a pre-empted thread stalls every barrier (docs/benchmarks.md: the training throughput). An OMP_WAIT_POLICY
# already in the environment wins; LFPLATFORM_OMP_PASSIVE=0 leaves OpenMP's own default.
# OMP_WAIT_POLICY_SET tells whether it was set here (a child process of a different setting must drop it).
OMP_WAIT_POLICY_SET = _os.environ.get("LFPLATFORM_OMP_PASSIVE", "1") != "0" and "OMP_WAIT_POLICY" not in _os.environ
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
