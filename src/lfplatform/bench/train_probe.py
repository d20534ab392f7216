"""Training throughput of one source tree, measured the way ``lfplatform fit`` trains.

Run as a script in its own process, so that two versions of the code (this checkout and, say, a git worktree
of an older commit) can be measured side by side by ``lfplatform bench --baseline DIR``::

    python src/lfplatform/bench/train_probe.py --tree DIR --steps 30 --warmup-steps 5 --out probe.json

It puts ``DIR/src`` first on ``sys.path`` and composes ``DIR/configs/lfplatform.yaml`` with Hydra as the CLI
does (the default config: model small, proposed fusion, vehicle head, uncertainty curriculum, data
sim_small, batch 4), builds the data module and the LightningModule with that tree's own
``training.commands.build_datamodule`` / ``build_module``, and runs a real ``lightning.Trainer.fit``: the
train DataLoader with its workers runs concurrently with the optimiser steps, Lightning's loop, gradient
clipping, the scheduler, the alpha annealing callback and CSV logging included. Validation is off, so the
probe times training steps only. The samples/s are those of the steps after ``--warmup-steps`` (the first
steps start the loader workers and fill the caches); the loss of every step is recorded too (the loss-curve
comparison of docs/benchmarks.md).

Only APIs present in every version of the platform are used (the compose path, build_datamodule,
build_module, the AlphaAnnealing callback), so an older checkout can be probed unchanged.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", required=True, help="checkout whose src/ and configs/ are measured")
    parser.add_argument("--steps", type=int, default=30, help="optimiser steps in all")
    parser.add_argument("--warmup-steps", type=int, default=5, help="first steps left out of the timing")
    parser.add_argument("--cache", required=True, help="simulated-data cache folder (data.source.cache_dir)")
    parser.add_argument("--scenes", type=int, default=3, help="simulated train scenes")
    parser.add_argument("--sweeps", type=int, default=24, help="sweeps per simulated scene")
    parser.add_argument("--seed", type=int, default=42, help="the run's seed (the CLI default)")
    parser.add_argument("--override", action="append", default=[], help="extra Hydra override (repeatable)")
    parser.add_argument("--out", required=True, help="JSON result file")
    args = parser.parse_args(argv)
    if args.steps <= args.warmup_steps or args.warmup_steps < 1:
        parser.error("need --steps > --warmup-steps >= 1")
    return args


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    tree = Path(args.tree).resolve()
    sys.path.insert(0, str(tree / "src"))
    for name in [m for m in sys.modules if m == "lfplatform" or m.startswith("lfplatform.")]:
        del sys.modules[name]  # a parent process's lfplatform must not shadow the tree's

    import lfplatform  # first, as in the CLI: it may set environment variables that torch reads when loaded

    import lightning as L
    import torch
    from hydra import compose, initialize_config_dir
    from lightning.pytorch.loggers import CSVLogger
    from omegaconf import OmegaConf

    from lfplatform.curriculum.callback import AlphaAnnealing
    from lfplatform.training import commands

    if not Path(lfplatform.__file__).resolve().is_relative_to(tree / "src"):
        raise RuntimeError(f"imported {lfplatform.__file__}, not the tree {tree}")

    # Trees before the network groups joined the defaults list take them appended (+fusion=...).
    defaults = OmegaConf.to_container(OmegaConf.load(tree / "configs" / "lfplatform.yaml")).get("defaults", [])
    in_defaults = any(isinstance(item, dict) and "fusion" in item for item in defaults)
    group = "" if in_defaults else "+"
    overrides = [
        f"{group}fusion=proposed", f"{group}curriculum=uncertainty", f"{group}head=vehicle", "logger=csv",
        f"seed={args.seed}",
        f"data.source.cache_dir={args.cache}",
        f"data.source.num_scenes={{train: {args.scenes}, val: 1, test: 1}}",
        f"data.source.sim.num_sweeps={args.sweeps}",
        f"trainer.max_steps={args.steps}", "trainer.limit_val_batches=0", "trainer.log_every_n_steps=10",
        *args.override,
    ]  # fmt: skip
    with initialize_config_dir(config_dir=str(tree / "configs"), version_base=None):
        cfg = compose(config_name="lfplatform", overrides=overrides)

    step_end: list[float] = []
    losses: list[float] = []

    class StepTimes(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            step_end.append(time.perf_counter())
            loss = outputs["loss"] if isinstance(outputs, dict) else outputs
            losses.append(float(loss.detach()) if loss is not None else float("nan"))

    L.seed_everything(int(cfg.seed), workers=True)
    datamodule = commands.build_datamodule(cfg)
    module = commands.build_module(cfg, datamodule)
    trainer_kwargs = OmegaConf.to_container(cfg.trainer, resolve=True)
    trainer_kwargs.pop("runtime", None)  # applied by build_module in the trees that have it
    with tempfile.TemporaryDirectory(prefix="lfprobe-") as logs:
        trainer = L.Trainer(
            default_root_dir=logs, logger=CSVLogger(logs, name="csv", version=""),
            callbacks=[AlphaAnnealing(), StepTimes()], enable_checkpointing=False, enable_progress_bar=False,
            enable_model_summary=False, **trainer_kwargs,
        )  # fmt: skip
        started = time.perf_counter()
        trainer.fit(module, datamodule=datamodule)
        fit_seconds = time.perf_counter() - started
    timed = step_end[args.warmup_steps - 1:]
    seconds = timed[-1] - timed[0]
    samples = (len(timed) - 1) * int(cfg.data.batch_size)
    result = {
        "tree": str(tree),
        "steps": len(step_end),
        "warmup_steps": args.warmup_steps,
        "timed_steps": len(timed) - 1,
        "batch_size": int(cfg.data.batch_size),
        "samples_per_s": samples / seconds,
        "seconds_per_step": seconds / (len(timed) - 1),
        "fit_seconds": fit_seconds,
        "losses": losses,
        "torch_threads": torch.get_num_threads(),
        "num_workers": int(cfg.data.num_workers),
        "runtime": OmegaConf.to_container(cfg.trainer.runtime, resolve=True) if "runtime" in cfg.trainer else None,
        "overrides": list(args.override),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "pid": os.getpid(),
    }
    Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
