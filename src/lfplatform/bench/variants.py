"""The training variants of ``lfplatform bench --sections training``: Hydra overrides and environment of each.

``current`` is this checkout as configured. The others switch one speed lever (or several) of the same
checkout, or run another checkout (``baseline``, ``--baseline DIR``) with its own code.
"""

from __future__ import annotations

# The in-tree switch back to the code paths before the speed work (issue 14): NCHW convolutions.
LEVERS_OFF = ("trainer.runtime.channels_last=false",)
PASSIVE_OMP_ENV = {"LFPLATFORM_OMP_PASSIVE": "1"}  # OpenMP threads sleep at barriers (lfplatform/__init__.py)
BF16 = ("trainer.precision=bf16-mixed",)  # Lightning's bf16 autocast (CPU: oneDNN's AVX512-BF16 / AMX kernels)
NO_RANGE_CHANGE = ("fusion.range_change=false",)  # not a speed lever: what the fusion's range-change channels cost
# name -> (Hydra overrides, environment) of the variants run on this checkout
TREE_VARIANTS: dict[str, tuple[tuple[str, ...], dict[str, str]]] = {
    "current": ((), {}),
    "levers_off": (LEVERS_OFF, {}),
    "one_thread": (("trainer.runtime.intra_op_threads=1",), {}),
    "passive_omp": ((), PASSIVE_OMP_ENV),
    "loader_nice": (("trainer.runtime.loader_nice=10",), {}),
    "compile": (("trainer.runtime.compile=true",), {}),
    "bf16": (BF16, {}),
    "no_range_change": (NO_RANGE_CHANGE, {}),
}
TRAIN_VARIANTS = (*TREE_VARIANTS, "baseline")
VARIANT_LABELS = {
    "current": "this checkout, as configured",
    "levers_off": "this checkout, speed levers off (%s)" % " ".join(LEVERS_OFF),
    "passive_omp": "this checkout, LFPLATFORM_OMP_PASSIVE=1 (OpenMP threads sleep at barriers)",
    "one_thread": "this checkout, trainer.runtime.intra_op_threads=1",
    "loader_nice": "this checkout, trainer.runtime.loader_nice=10",
    "compile": "this checkout, trainer.runtime.compile=true",
    "bf16": "this checkout, %s" % " ".join(BF16),
    "no_range_change": "this checkout, %s" % " ".join(NO_RANGE_CHANGE),
    "baseline": "baseline checkout",
}
