"""Writing the tensor-only network (:class:`~lfplatform.export.wrapper.TensorNetwork`) as ONNX or as a
``torch.export`` program, and running what was written.

Both formats take the batch dimension as dynamic (1 to :data:`MAX_BATCH`); S+1, C, H and W are fixed by the
checkpoint's sensor and sweep layout.
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from lfplatform.errors import UserError
from lfplatform.export.wrapper import INPUT_NAMES, MOVING_OUTPUT, OUTPUT_NAMES, TensorNetwork

FORMATS = {"onnx": ".onnx", "torch_export": ".pt2"}
MAX_BATCH = 256

Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
Runner = Callable[[Inputs], tuple[np.ndarray, ...]]


class ExportError(UserError, ValueError):
    """An export that cannot be made as asked (format, output file, missing exporter); the message says the fix."""


def example_inputs(sweep_shape: tuple[int, int, int, int], batch_size: int, seed: int = 0) -> Inputs:
    """Random inputs of ``sweep_shape`` = (S+1, C, H, W) for B = ``batch_size`` samples: points 2 to 50 m away
    in every direction, about 70 % of the pixels valid, sweeps 0.5 m apart (P_0 P_s^-1 a translation)."""
    generator = torch.Generator().manual_seed(seed)
    (s1, c, h, w), b = sweep_shape, batch_size
    direction = torch.nn.functional.normalize(torch.randn(b, s1, h, w, 3, generator=generator), dim=-1)
    xyz = direction * (2.0 + 48.0 * torch.rand(b, s1, h, w, 1, generator=generator))
    valid = torch.rand(b, s1, h, w, generator=generator) < 0.7
    xyz = torch.where(valid.unsqueeze(-1), xyz, 0.0)
    images = torch.randn(b, s1, c, h, w, generator=generator)
    poses = torch.eye(4).repeat(b, s1, 1, 1)
    poses[:, :, 0, 3] = 0.5 * torch.arange(s1, dtype=torch.float32)
    return images, xyz, valid, poses


def _dynamic_batch() -> dict[str, dict[int, object]]:
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    return {name: {0: batch} for name in INPUT_NAMES}


# Warnings of torch's exporters about their own internals, not about the model: an internal pytree deprecation,
# the dynamic axes sharing one name (they are the one batch dimension), and weights being on the CPU (they are).
_EXPORTER_NOISE = ("isinstance\\(treespec, LeafSpec\\)", "The axis name: batch will not be used",
                   "No complete tensor found in the group")


@contextlib.contextmanager
def _exporter_noise_filtered():
    with warnings.catch_warnings():
        for message in _EXPORTER_NOISE:
            warnings.filterwarnings("ignore", message=f".*{message}")
        yield


def export_program(wrapper: TensorNetwork, example: Inputs) -> torch.export.ExportedProgram:
    """``torch.export`` of the wrapper with a dynamic batch dimension."""
    with torch.no_grad(), _exporter_noise_filtered():
        return torch.export.export(wrapper, example, dynamic_shapes=_dynamic_batch())


def write(wrapper: TensorNetwork, example: Inputs, fmt: str, out: Path, opset: int = 18) -> Path:
    """Export ``wrapper`` (in eval mode, on the CPU) to ``out`` as ``fmt`` (``onnx`` or ``torch_export``)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "torch_export":
        program = export_program(wrapper, example)
        with _exporter_noise_filtered():
            torch.export.save(program, str(out))
        return out
    _require("onnxscript")  # torch's ONNX exporter translates the torch.export graph with it
    # The exporter prints its progress and a warning per torchvision operator it skips: only its errors matter.
    with contextlib.redirect_stdout(io.StringIO()), _quiet("torch.onnx"), _exporter_noise_filtered():
        program = torch.onnx.export(
            wrapper, example, input_names=list(INPUT_NAMES), output_names=list(wrapper.output_names),
            dynamic_shapes=_dynamic_batch(), opset_version=opset, dynamo=True,
        )
    program.save(str(out))
    return out


@contextlib.contextmanager
def _quiet(logger_name: str):
    logger = logging.getLogger(logger_name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _require(module: str):
    try:
        return __import__(module)
    except ImportError as exc:
        raise ExportError(f"the ONNX export needs {module}; pip install 'lfplatform[export]'") from exc


def load_runner(fmt: str, path: Path, threads: int = 0) -> Runner:
    """A function running the exported file on inputs (tensors on the CPU) and returning numpy outputs in
    the wrapper's ``output_names`` order (:data:`OUTPUT_NAMES`, then ``moving_logit`` when the head has it):
    onnxruntime for ``onnx``, ``torch.export.load`` for ``torch_export``.
    ``threads`` > 0 sets onnxruntime's intra-op threads (0: its default)."""
    if fmt == "torch_export":
        module = torch.export.load(str(path)).module()

        def run_program(inputs: Inputs) -> tuple[np.ndarray, ...]:
            with torch.no_grad():
                return tuple(t.numpy() for t in module(*inputs))

        return run_program
    onnxruntime = _require("onnxruntime")
    options = onnxruntime.SessionOptions()
    if threads > 0:
        options.intra_op_num_threads = threads
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run_session(inputs: Inputs) -> tuple[np.ndarray, ...]:
        return tuple(session.run(None, {n: t.numpy() for n, t in zip(INPUT_NAMES, inputs)}))

    return run_session


def eager_runner(wrapper: TensorNetwork) -> Runner:
    """The wrapper itself, as a :data:`Runner`."""

    def run_eager(inputs: Inputs) -> tuple[np.ndarray, ...]:
        with torch.no_grad():
            return tuple(t.numpy() for t in wrapper(*inputs))

    return run_eager


def max_difference(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> float:
    """The largest absolute difference between two output tuples of the same shapes."""
    if len(a) != len(b):
        raise AssertionError(f"the exported file gives {len(a)} outputs, eager PyTorch {len(b)}")
    for name, x, y in zip((*OUTPUT_NAMES, MOVING_OUTPUT), a, b):
        if x.shape != y.shape:
            raise AssertionError(f"{name}: exported shape {x.shape} differs from eager {y.shape}")
    return max(float(np.abs(x.astype(np.float64) - y).max()) for x, y in zip(a, b))
