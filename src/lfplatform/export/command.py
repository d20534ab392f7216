"""``lfplatform export ckpt_path=... format=onnx|torch_export out=...``: the trained network as a file for
deployment, checked against eager PyTorch and optionally timed next to it.

The exported graph is the tensor-only network of :mod:`lfplatform.export.wrapper` (range images, xyz, valid,
sweep_to_current in; the head outputs out) with a dynamic batch dimension. After writing, the command runs the
file (onnxruntime for ONNX, ``torch.export.load`` for torch_export) at batch sizes 1 and 2 and compares it with
eager PyTorch; a difference above ``tolerance`` fails the export. ``latency_runs=N`` then times both, on the
CPU, for batch size ``batch_size``, and prints the medians.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import torch

from lfplatform.export.exporters import (
    FORMATS,
    ExportError,
    Runner,
    eager_runner,
    example_inputs,
    load_runner,
    max_difference,
    write,
)
from lfplatform.export.wrapper import INPUT_NAMES, TensorNetwork

USAGE = """\
usage: lfplatform export ckpt_path=CKPT|last format=onnx|torch_export out=FILE [options]

Writes the checkpoint's network as a file for deployment: inputs images (B, S+1, C, H, W) float32,
xyz (B, S+1, H, W, 3) float32, valid (B, S+1, H, W) bool, sweep_to_current (B, S+1, 4, 4) float32
(P_0 P_s^-1, sweep 0 current); outputs logits, log_dims, displacement, rotation, log_scale, and moving_logit
for a head trained with head.motion_state=true (the head's HeadOutput fields); B is dynamic. The file is run
and compared with eager PyTorch before the command ends.

ckpt_path=last is the newest checkpoints/last.ckpt below output_root, as for fit and test.

options:
  out=FILE             default: the checkpoint's name with .onnx or .pt2
  output_root=outputs  where ckpt_path=last looks for runs
  tolerance=1e-4       largest absolute difference to eager PyTorch that is accepted
  latency_runs=0       > 0: time eager and exported (median of that many runs) and print both
  batch_size=1         batch size of the timing
  threads=0            > 0: torch and onnxruntime intra-op threads for the timing (0: their defaults)
  opset=18             ONNX opset
"""

_DEFAULTS = {"ckpt_path": None, "format": None, "out": None, "tolerance": "1e-4", "latency_runs": "0",
             "batch_size": "1", "threads": "0", "opset": "18", "output_root": "outputs"}


def parse(args: list[str]) -> dict[str, str | None]:
    """``key=value`` arguments over :data:`_DEFAULTS`; an unknown key or a bare word is a one-line error."""
    options = dict(_DEFAULTS)
    for item in args:
        key, sep, value = item.partition("=")
        if not sep or key not in options:
            raise ExportError(f"unknown argument '{item}'; arguments are {', '.join(k + '=...' for k in options)}")
        options[key] = value
    if not options["ckpt_path"]:
        raise ExportError("export needs a checkpoint: ckpt_path=outputs/<run>/checkpoints/last.ckpt or ckpt_path=last")
    if options["format"] not in FORMATS:
        raise ExportError(f"format={options['format']}: choose format=onnx or format=torch_export")
    return options


def _number(options: dict, key: str, kind: type, low: float):
    try:
        value = kind(options[key])
    except ValueError as exc:
        raise ExportError(f"{key}={options[key]} is not a {kind.__name__}") from exc
    if value < low:
        raise ExportError(f"{key}={options[key]} must be >= {low}")
    return value


def median_ms(runner: Runner, inputs, runs: int) -> float:
    """Median wall time of ``runs`` calls in milliseconds, after two untimed warm-up calls."""
    for _ in range(2):
        runner(inputs)
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        runner(inputs)
        times.append(1000.0 * (time.perf_counter() - started))
    return statistics.median(times)


def main(args: list[str]) -> int:
    if args[:1] in (["-h"], ["--help"]):
        print(USAGE, end="")
        return 0
    from lfplatform.inference.loaded_model import load_model

    options = parse(args)
    fmt = str(options["format"])
    tolerance = _number(options, "tolerance", float, 0.0)
    runs = _number(options, "latency_runs", int, 0)
    batch_size = _number(options, "batch_size", int, 1)
    threads = _number(options, "threads", int, 0)
    opset = _number(options, "opset", int, 7)
    if options["ckpt_path"] == "last":
        from lfplatform.training.commands import find_last_checkpoint

        checkpoint = find_last_checkpoint(Path(str(options["output_root"])).expanduser())
    else:
        checkpoint = Path(str(options["ckpt_path"])).expanduser()
    out = Path(options["out"]).expanduser() if options["out"] else checkpoint.with_suffix(FORMATS[fmt])
    if out.suffix != FORMATS[fmt]:
        raise ExportError(f"out={out}: a {fmt} file is named *{FORMATS[fmt]}")
    if threads:
        torch.set_num_threads(threads)

    model = load_model(checkpoint, device="cpu")
    wrapper = TensorNetwork(model.network, model.channel_names).eval()
    shape = (model.num_sweeps, len(model.channel_names), model.sensor.height, model.sensor.width)
    write(wrapper, example_inputs(shape, 2), fmt, out, opset=opset)
    exported, eager = load_runner(fmt, out, threads), eager_runner(wrapper)
    for size in (1, 2):  # the dynamic batch: other sizes than the one it was traced with
        inputs = example_inputs(shape, size, seed=size)
        difference = max_difference(exported(inputs), eager(inputs))
        if not difference <= tolerance:
            raise ExportError(
                f"{out}: the exported outputs differ from eager PyTorch by {difference:.3g} at batch size {size} "
                f"(tolerance={tolerance:g}); report it with the checkpoint's fusion"
            )
    shapes = ", ".join(f"{name} {tuple(t.shape[1:])}" for name, t in zip(INPUT_NAMES, example_inputs(shape, 1)))
    print(f"wrote {out.resolve()} ({fmt}, {out.stat().st_size / 1e6:.1f} MB): inputs (B, ...) {shapes}; "
          f"outputs {', '.join(wrapper.output_names)}; max difference to eager {difference:.2g} (tolerance {tolerance:g})")
    if runs:
        inputs = example_inputs(shape, batch_size, seed=3)
        eager_ms, exported_ms = median_ms(eager, inputs, runs), median_ms(exported, inputs, runs)
        print(f"latency, batch size {batch_size}, CPU, {torch.get_num_threads()} torch threads, median of {runs}: "
              f"eager {eager_ms:.1f} ms, {fmt} {exported_ms:.1f} ms (ratio {exported_ms / eager_ms:.2f})")
    return 0
