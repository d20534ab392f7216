"""The slope of the pixels' predicted on their true t = 0 centre offsets: sums that merge, against numpy's fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lfplatform.metrics.centre_offsets import CentreOffsetSlope, offset_slope


def offsets(seed: int, count: int, slope: tuple[float, float], noise: float = 0.1):
    generator = torch.Generator().manual_seed(seed)
    true = torch.randn(count, 2, generator=generator, dtype=torch.float64) * 1.5 + torch.tensor([1.4, 0.0])
    predicted = torch.tensor(slope) * true + 0.3 + noise * torch.randn(count, 2, generator=generator, dtype=torch.float64)
    return true, predicted


def test_the_slope_matches_numpys_least_squares_fit():
    true, predicted = offsets(0, 500, (0.25, 0.6))
    metric = CentreOffsetSlope()
    metric.update(true, predicted)
    result = metric.compute()
    for i, axis in enumerate(("radial", "tangential")):
        expected = np.polyfit(true[:, i].numpy(), predicted[:, i].numpy(), 1)[0]
        assert float(result[axis]) == pytest.approx(expected, rel=1e-9)
        assert float(offset_slope(predicted, true)[i]) == pytest.approx(expected, rel=1e-9)
    assert float(result["radial"]) == pytest.approx(0.25, abs=0.02)


def test_batches_and_processes_merge_to_the_slope_of_their_union():
    parts = [offsets(seed, count, (0.8, 0.1)) for seed, count in ((1, 40), (2, 300), (3, 7))]
    whole = CentreOffsetSlope()
    whole.update(torch.cat([t for t, _ in parts]), torch.cat([p for _, p in parts]))
    per_batch = CentreOffsetSlope()
    for true, predicted in parts:
        per_batch.update(true, predicted)
    rank0, rank1 = CentreOffsetSlope(), CentreOffsetSlope()
    rank0.update(*parts[0])
    for true, predicted in parts[1:]:
        rank1.update(true, predicted)
    rank0.merge_state(rank1)  # what DDP's sum reduction does with the ranks' states
    for metric in (per_batch, rank0):
        for axis in ("radial", "tangential"):
            assert float(metric.compute()[axis]) == pytest.approx(float(whole.compute()[axis]), rel=1e-9)


def test_learned_offsets_give_one_and_a_constant_gives_zero():
    true, _ = offsets(4, 50, (1.0, 1.0))
    learned, constant = CentreOffsetSlope(), CentreOffsetSlope()
    learned.update(true, true.clone())
    constant.update(true, torch.full_like(true, 1.5))
    assert [float(v) for v in learned.compute().values()] == pytest.approx([1.0, 1.0])
    assert [float(v) for v in constant.compute().values()] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_no_spread_in_the_true_offsets_has_no_slope():
    metric = CentreOffsetSlope()
    assert all(math.isnan(float(v)) for v in metric.compute().values())  # nothing seen yet
    metric.update(torch.tensor([[1.2, 0.4]] * 3, dtype=torch.float64), torch.tensor([[1.0, 0.0], [2.0, 1.0], [0.5, 0.2]]))
    assert all(math.isnan(float(v)) for v in metric.compute().values())


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError, match=r"must both be \(P, 2\)"):
        CentreOffsetSlope().update(torch.zeros(3, 2), torch.zeros(4, 2))
