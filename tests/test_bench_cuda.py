"""The bench's CUDA rows (fp32, bf16 autocast, torch.compile, end to end) on a real GPU; skipped without one."""

from __future__ import annotations

import math

import pytest
import torch

from lfplatform.bench.cuda import PAPER_END_TO_END_MS, cuda_section
from lfplatform.bench.loader import pinned_transfer
from lfplatform.bench.options import build_parser, resolve_settings
from lfplatform.bench.pipeline import pipeline_for
from lfplatform.bench.report import to_markdown

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="the CUDA rows need a CUDA device")


def _settings(tmp_path):
    args = build_parser().parse_args(["--quick", "--sensors", "8x128", "--num-sweeps", "3", "--runs", "2",
                                      "--warmup", "1", "--device", "cuda", "--out", str(tmp_path)])  # fmt: skip
    return resolve_settings(args)


def _finite_positive(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


@needs_cuda
def test_cuda_section_times_fp32_bf16_and_compile_on_a_tiny_sensor(tmp_path):
    settings = _settings(tmp_path)
    cuda = cuda_section(settings, lambda message: None)
    assert cuda["device_name"] == torch.cuda.get_device_name(settings.device)
    assert cuda["paper_end_to_end_ms"] == PAPER_END_TO_END_MS
    row = cuda["8x128"]
    assert row["shape"] == [8, 128]
    for key in ("end_to_end_ms", "fp32_ms", "bf16_autocast_ms"):
        assert _finite_positive(row[key]), key
    # torch.compile either ran (a time and its compile time) or reported why it could not, in one line
    assert ("compile_ms" in row and _finite_positive(row["compile_ms"]) and _finite_positive(row["compile_time_s"])
            or "\n" not in row["compile_error"])  # fmt: skip
    text = to_markdown({"command": "test", "machine": {"device": "cuda", "device_name": cuda["device_name"],
                        "cpu_count": 1, "torch_threads": 1, "torch_version": torch.__version__},
                        "settings": {"model": "small", "fusion": "proposed", "num_sweeps": 3, "runs": 2,
                                     "warmup": 1}, "cuda": cuda})  # fmt: skip
    assert "## CUDA variants" in text and "| 8x128 |" in text


@needs_cuda
def test_pinned_copy_of_a_batch_reaches_the_device(tmp_path):
    settings = _settings(tmp_path)
    state: dict = {}
    pipeline_for(settings.sensors[0], settings, frames=1).run(state)
    batch = state["batch"].to("cpu")
    result = pinned_transfer(batch, settings.device, runs=3)
    for key in ("pageable_copy_ms", "pin_ms", "pinned_copy_ms", "pinned_speedup"):
        assert _finite_positive(result[key]), key


def test_cpu_reports_why_pinning_is_not_measured():
    assert "CUDA" in pinned_transfer(None, torch.device("cpu"), runs=1)["skipped"]
