"""Timing helpers of the benchmark and its reference: a large fp32 matmul's GFLOP/s on the same device."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_calls(fn: Callable[[], Any], runs: int, warmup: int, device: torch.device) -> list[float]:
    """Seconds of ``runs`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        synchronize(device)
        seconds.append(time.perf_counter() - start)
    return seconds


def time_in_turn(calls: dict[str, Callable[[], Any]], runs: int, warmup: int,
                 device: torch.device) -> dict[str, float]:  # fmt: skip
    """Median ms of each call, the calls run in turn (one of each per run), so that all see the same load."""
    for _ in range(warmup):
        for fn in calls.values():
            fn()
    seconds: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(runs):
        for name, fn in calls.items():
            seconds[name] += time_calls(fn, 1, 0, device)
    return {name: median_ms(values) for name, values in seconds.items()}


def median_ms(seconds: Sequence[float]) -> float:
    return 1000.0 * statistics.median(seconds)


def matmul_call(device: torch.device) -> tuple[Callable[[], Any], int]:
    """(a call of a large square fp32 matmul on ``device``, its FLOPs): 2048 on CPU, 8192 on CUDA (call it with
    TF32 off, see :func:`matmul_gflops`)."""
    size = 8192 if device.type == "cuda" else 2048
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    return (lambda: a @ b), 2 * size**3


def matmul_gflops(device: torch.device, runs: int = 5) -> dict[str, Any]:
    """fp32 GFLOP/s of a large square matmul (TF32 off) on ``device``."""
    previous_tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        call, flops = matmul_call(device)
        seconds = time_calls(call, runs, 1, device)
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous_tf32
    size = 8192 if device.type == "cuda" else 2048
    return {"size": size, "runs": runs, "gflops_per_s": flops / statistics.median(seconds) / 1e9}
