import pytest
import torch

from lfplatform.decode.clustering import ClusteringInputError, mean_shift_cluster


def same_partition(found: torch.Tensor, truth: torch.Tensor) -> bool:
    """True when both labelings group the points identically (up to renaming)."""
    pairs = torch.unique(torch.stack([found, truth], dim=1), dim=0)
    return pairs.shape[0] == torch.unique(found).numel() == torch.unique(truth).numel()


def objects_in_two_frames(points_per_object: int, seed: int):
    generator = torch.Generator().manual_seed(seed)
    # Frame 1 repeats some of frame 0's object positions: clusters must still not span frames.
    objects = [
        torch.tensor([[0.0, 0.0], [6.0, 0.5], [-4.0, 7.0], [30.0, -22.0], [-60.0, 41.0]]),
        torch.tensor([[0.0, 0.0], [6.0, 0.5], [12.0, 12.0], [-35.0, -3.0]]),
    ]
    centers, frames, truth = [], [], []
    next_id = 0
    for frame, positions in enumerate(objects):
        for position in positions:
            noise = 0.25 * torch.randn(points_per_object, 2, generator=generator)
            centers.append(position + noise)
            frames.append(torch.full((points_per_object,), frame, dtype=torch.int64))
            truth.append(torch.full((points_per_object,), next_id, dtype=torch.int64))
            next_id += 1
    permutation = torch.randperm(next_id * points_per_object, generator=generator)
    return torch.cat(centers)[permutation], torch.cat(frames)[permutation], torch.cat(truth)[permutation], next_id


@pytest.mark.parametrize("points_per_object", [1, 40, 2000])
def test_separated_objects_recovered_in_two_frames(points_per_object):
    centers, frames, truth, num_objects = objects_in_two_frames(points_per_object, seed=points_per_object)
    cluster = mean_shift_cluster(centers, frames, bandwidth=1.0)
    assert cluster.dtype == torch.int64 and cluster.shape == truth.shape
    assert torch.equal(torch.unique(cluster), torch.arange(num_objects))  # contiguous ids
    assert same_partition(cluster, truth)
    for cluster_id in range(num_objects):
        assert torch.unique(frames[cluster == cluster_id]).numel() == 1


def test_single_object_with_outliers():
    generator = torch.Generator().manual_seed(7)
    inliers = torch.tensor([10.0, -5.0]) + 0.3 * torch.randn(300, 2, generator=generator)
    outliers = torch.tensor([[25.0, -5.0], [10.0, 14.0], [-3.0, -20.0]])
    centers = torch.cat([inliers, outliers])
    cluster = mean_shift_cluster(centers, torch.zeros(303, dtype=torch.int64), bandwidth=1.0)
    assert torch.unique(cluster[:300]).numel() == 1
    assert torch.unique(cluster).numel() == 4  # each outlier alone
    assert not torch.isin(cluster[300:], cluster[:300]).any()


def test_point_spread_larger_than_a_cell_stays_one_cluster():
    # A 4 m x 2 m blob of centre predictions (spread over many 1 m cells) converges to one mode.
    generator = torch.Generator().manual_seed(8)
    centers = torch.tensor([[2.0, 0.5]]) * torch.randn(500, 2, generator=generator) * 0.5 + torch.tensor([40.0, 3.0])
    cluster = mean_shift_cluster(centers, torch.zeros(500, dtype=torch.int64), bandwidth=1.0)
    assert torch.unique(cluster).numel() == 1


def test_bandwidth_controls_merging_and_negative_coordinates():
    centers = torch.tensor(
        [[-100.0, -100.0], [-100.3, -100.0], [-103.0, -100.0], [-103.2, -100.1]], dtype=torch.float64
    )
    frames = torch.zeros(4, dtype=torch.int64)
    assert same_partition(mean_shift_cluster(centers, frames, bandwidth=1.0), torch.tensor([0, 0, 1, 1]))
    assert torch.unique(mean_shift_cluster(centers, frames, bandwidth=5.0)).numel() == 1
    # No mean updates: only the cell-mean merge step.
    assert same_partition(mean_shift_cluster(centers, frames, bandwidth=1.0, iterations=0), torch.tensor([0, 0, 1, 1]))


def test_empty_and_errors():
    assert mean_shift_cluster(torch.zeros(0, 2), torch.zeros(0, dtype=torch.int64), 1.0).shape == (0,)
    with pytest.raises(ClusteringInputError, match=r"\(P, 2\)"):
        mean_shift_cluster(torch.zeros(5, 3), torch.zeros(5, dtype=torch.int64), 1.0)
    with pytest.raises(ClusteringInputError, match="int64"):
        mean_shift_cluster(torch.zeros(5, 2), torch.zeros(5), 1.0)
    with pytest.raises(ClusteringInputError, match="bandwidth"):
        mean_shift_cluster(torch.zeros(5, 2), torch.zeros(5, dtype=torch.int64), 0.0)
    with pytest.raises(ClusteringInputError, match="NaN"):
        mean_shift_cluster(torch.full((2, 2), float("nan")), torch.zeros(2, dtype=torch.int64), 1.0)
    assert issubclass(ClusteringInputError, ValueError)
