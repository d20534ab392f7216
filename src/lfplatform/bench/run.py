"""``lfplatform bench``: latency, memory, streaming, training/loader throughput, FLOP/s and range scaling.

Everything is measured side by side in one run on the current machine and written to ``<out>/bench.json``
and ``<out>/bench.md`` (the markdown table is also printed). Inputs come from the simulator
(:func:`lfplatform.data.sim.simulate_scene`), batch 1, S+1 sweeps.

Sections (``--sections``):

- ``latency``: per stage (range-image build of the S+1 sweeps, feature CNN, transformer, warp, backbone,
  heads, decode + clustering + NMS) and end to end (the per-run sum of the stages, which run back to back,
  synchronised after each on CUDA), median of ``--runs`` runs after ``--warmup``; FLOPs per stage
  (:class:`torch.utils.flop_counter.FlopCounterMode`) and the achieved GFLOP/s; peak memory
  (``torch.cuda.max_memory_allocated`` on CUDA; on CPU the rise of the resident set's high-water mark,
  /proc/self/status VmHWM, over the first inference in a fresh process). The decode stage gets the
  network's regression outputs with the class logits set from the ground-truth pixel classes: an untrained
  network finds no object, a trained one about as many foreground points as the ground truth has.
- ``streaming``: :class:`~lfplatform.inference.StreamingPredictor` against a full recompute over the same
  frames, network only and with range-image building (1 new sweep against S+1).
- ``training``: samples/s of the default config (model ``small``, ``proposed`` fusion, ``vehicle`` head,
  ``uncertainty`` curriculum, data ``sim_small``) trained by ``lightning.Trainer.fit`` in a fresh process per
  variant, against the samples/s of that config's train DataLoader, its collate step and pinning. The
  ratio uses the loader with the per-sweep range-image cache off (``cache_sweeps: 0``, every sample builds
  its S+1 range images): the default split's 800 sweeps dwarf the 64-image cache, whereas the benchmark's
  small split would fit in it; the loader with the config's cache is reported too.
- ``compute``: a large fp32 matmul's GFLOP/s on the same device, the reference for the network's GFLOP/s.
- ``cuda``: fp32, bf16 autocast and ``torch.compile`` variants of the network forward and the end-to-end
  latency beside the paper's 60 ms (skipped without CUDA).
- ``scaling``: forward cost of the range-view network and of a BEV network of the same depth and width
  (:mod:`lfplatform.bench.bev`) at several ranges, at 0.2 m BEV cells where they fit in memory.
- ``fit`` (only when asked for): ``lfplatform fit`` at two step counts, the check of the training figure.

One module per section (:mod:`~lfplatform.bench.latency`, ``streaming``, ``training``, ``fit``, ``cuda``,
``scaling``); options in :mod:`~lfplatform.bench.options`, the tables in :mod:`~lfplatform.bench.report`.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import torch

from lfplatform.bench.configs import compose_config
from lfplatform.bench.cuda import cuda_section
from lfplatform.bench.fit import fit_section
from lfplatform.bench.latency import latency_section
from lfplatform.bench.options import SECTIONS, BenchConfigError, BenchSettings, build_parser, resolve_settings
from lfplatform.bench.report import to_markdown
from lfplatform.bench.scaling import scaling_section
from lfplatform.bench.streaming import streaming_section
from lfplatform.bench.timing import matmul_gflops
from lfplatform.bench.training import training_section
from lfplatform.errors import print_traceback_if_verbose

__all__ = ["compose_config", "main", "run_benchmark"]  # compose_config: the configs tests compose as the bench does


def _cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo, as lscpu shows it), else what platform reports."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: torch.device) -> dict[str, Any]:
    return {
        "device": device.type,
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else _cpu_model(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
    }


def run_benchmark(settings: BenchSettings, command: str, log: Callable[[str], None]) -> dict[str, Any]:
    """Every selected section; the bench.json dict."""
    results: dict[str, Any] = {
        "command": command,
        "machine": machine_info(settings.device),
        "settings": {
            "sensors": [s.name for s in settings.sensors], "num_sweeps": settings.num_sweeps, "runs": settings.runs,
            "warmup": settings.warmup, "quick": settings.quick, "model": settings.model, "fusion": settings.fusion,
            "sections": list(settings.sections), "seed": settings.seed,
        },
    }  # fmt: skip
    started = time.perf_counter()
    sections: dict[str, Callable[[BenchSettings, Callable[[str], None]], Any]] = {
        "latency": latency_section,
        "streaming": streaming_section,
        "training": training_section,
        "compute": lambda s, _: matmul_gflops(s.device),
        "cuda": cuda_section,
        "scaling": scaling_section,
        "fit": fit_section,
    }
    for name in SECTIONS:
        if name in settings.sections:
            results[name] = sections[name](settings, log)
    results["wall_time_s"] = time.perf_counter() - started
    results["load_average_after"] = list(os.getloadavg())
    return results


def main(argv: list[str]) -> int:
    """``lfplatform bench [options]``; returns the exit code (2 for a bad option)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_request:  # --help, or argparse's own usage error (already printed)
        return int(exit_request.code or 0)
    try:
        settings = resolve_settings(args)
    except (BenchConfigError, ValueError) as error:
        print_traceback_if_verbose()
        print(f"lfplatform bench: error: {error}", file=sys.stderr)
        return 2

    def log(message: str) -> None:
        print(f"[bench] {message}", file=sys.stderr, flush=True)

    results = run_benchmark(settings, "lfplatform bench " + " ".join(argv), log)
    settings.out.mkdir(parents=True, exist_ok=True)
    markdown = to_markdown(results)
    for name, text in (("bench.json", json.dumps(results, indent=1)), ("bench.md", markdown + "\n")):
        with tempfile.NamedTemporaryFile("w", dir=settings.out, prefix=f".{name}.", delete=False) as stream:
            stream.write(text)
        os.replace(stream.name, settings.out / name)
    print(markdown)
    return 0
