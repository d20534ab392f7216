"""Scene-blocked shuffling and evaluation sample strides."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lfplatform.data.sampling import SceneBlockSampler


def test_scene_blocks_cover_every_sample_once_and_keep_scenes_together():
    scene_ids = np.repeat(np.arange(10), [5, 7, 3, 9, 4, 6, 8, 2, 5, 6])
    sampler = SceneBlockSampler(scene_ids, block_scenes=3, seed=1)
    order = np.asarray(list(sampler))
    assert sorted(order.tolist()) == list(range(len(scene_ids)))
    scenes = scene_ids[order]
    # blocks of 3 scenes: a scene's samples all fall inside one block, and a block holds at most 3 scenes
    block_of_scene, seen_blocks = {}, []
    current: set[int] = set()
    for scene in scenes:
        if scene not in current and len(current) == 3:
            seen_blocks.append(current)
            current = set()
        current.add(int(scene))
    seen_blocks.append(current)
    for index, block in enumerate(seen_blocks):
        for scene in block:
            assert block_of_scene.setdefault(scene, index) == index
    assert sum(len(b) for b in seen_blocks) == 10
    # shuffled within a block: not simply sorted by scene
    assert not np.all(np.diff(scenes) >= 0)


def test_scene_block_order_is_reproducible_per_epoch_and_follows_torch_seed():
    scene_ids = np.repeat(np.arange(6), 4)
    a, b = SceneBlockSampler(scene_ids, 2, seed=5), SceneBlockSampler(scene_ids, 2, seed=5)
    assert list(a) == list(b)
    b.set_epoch(1)
    assert list(a) != list(b)
    free = SceneBlockSampler(scene_ids, 2)
    torch.manual_seed(3)
    first = list(free)
    torch.manual_seed(3)
    assert list(free) == first
    with pytest.raises(ValueError, match="block_scenes must be >= 1"):
        SceneBlockSampler(scene_ids, 0)
