"""Scene-blocked shuffling: random order over samples that keeps a loader worker's scene cache warm.

A uniform shuffle over (scene, sweep) samples of many long scenes decodes a whole scene for almost every
sample once the scenes outnumber the per-worker cache. :class:`SceneBlockSampler` shuffles the scenes, takes
them ``block_scenes`` at a time and shuffles the samples within each block, so each worker decodes every scene
once per epoch while a batch still mixes ``block_scenes`` scenes.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


class SceneBlockSampler(Sampler[int]):
    """Sample indices in shuffled blocks of ``block_scenes`` scenes.

    Args:
        scene_ids: (N,) int scene id of every sample of the dataset.
        block_scenes: scenes per block (>= 1); keep it <= the dataset's ``cache_scenes``.
        seed: base seed; epoch ``e`` uses ``seed + e`` when ``set_epoch`` is called, else a fresh draw from
            torch's global generator (so ``seed_everything`` makes runs repeatable).
    """

    def __init__(self, scene_ids: np.ndarray, block_scenes: int, seed: int | None = None) -> None:
        if int(block_scenes) < 1:
            raise ValueError(f"block_scenes must be >= 1, got {block_scenes}")
        self.scene_ids = np.asarray(scene_ids, dtype=np.int64)
        self.block_scenes = int(block_scenes)
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return int(self.scene_ids.shape[0])

    def __iter__(self) -> Iterator[int]:
        if self.seed is None:
            seed = int(torch.randint(0, 2**31 - 1, (1,)).item())
        else:
            seed = self.seed + self.epoch
        rng = np.random.default_rng(seed)
        scenes = np.unique(self.scene_ids)
        rng.shuffle(scenes)
        rank = np.empty(int(scenes.max()) + 1 if scenes.size else 0, dtype=np.int64)
        rank[scenes] = np.arange(scenes.size)
        block = rank[self.scene_ids] // self.block_scenes  # (N,) block of each sample
        # sort by block, then by a random key within the block
        order = np.lexsort((rng.random(self.scene_ids.shape[0]), block))
        return iter(order.tolist())
