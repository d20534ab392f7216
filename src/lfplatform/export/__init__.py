"""Deployment exports of a trained network: a tensor-only wrapper, ONNX and ``torch.export`` files."""

from lfplatform.export.exporters import FORMATS, ExportError, export_program, load_runner, write
from lfplatform.export.wrapper import INPUT_NAMES, OUTPUT_NAMES, TensorNetwork

__all__ = ["FORMATS", "INPUT_NAMES", "OUTPUT_NAMES", "ExportError", "TensorNetwork", "export_program", "load_runner",
           "write"]
