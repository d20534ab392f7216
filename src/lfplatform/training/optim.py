"""Optimisers and learning-rate schedules from config."""

from __future__ import annotations

import math
from typing import Any, Iterable

import torch


def build_optimizer(params: Iterable[torch.nn.Parameter], cfg: dict[str, Any]) -> torch.optim.Optimizer:
    """``cfg``: name (adamw | adam), lr, weight_decay."""
    name = cfg.get("name", "adamw")
    kwargs = {"lr": float(cfg["lr"]), "weight_decay": float(cfg.get("weight_decay", 0.0))}
    if name == "adamw":
        return torch.optim.AdamW(params, **kwargs)
    if name == "adam":
        return torch.optim.Adam(params, **kwargs)
    raise ValueError(f"unknown optimizer '{name}'; use model.optimizer.name=adamw or adam")


def lr_factor(step: int, total_steps: int, cfg: dict[str, Any]) -> float:
    """Multiplier of the base learning rate at optimiser step ``step``: linear warm-up over
    ``warmup_steps``, then ``decay``: cosine down to ``min_lr_ratio`` at ``total_steps``, exponential
    (``gamma`` every ``decay_every`` steps) or constant."""
    warmup = int(cfg.get("warmup_steps", 0))
    if step < warmup:
        return (step + 1) / warmup
    decay = cfg.get("decay", "cosine")
    if decay == "constant":
        return 1.0
    if decay == "exponential":
        return float(cfg.get("gamma", 0.99)) ** ((step - warmup) / max(int(cfg.get("decay_every", 1)), 1))
    if decay == "cosine":
        floor = float(cfg.get("min_lr_ratio", 0.0))
        progress = min((step - warmup) / max(total_steps - warmup, 1), 1.0)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ValueError(f"unknown lr decay '{decay}'; use model.scheduler.decay=cosine, exponential or constant")
