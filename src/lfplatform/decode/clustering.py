"""LaserNet's approximate mean shift over predicted object centres, vectorized over all points of a batch.

Points are binned into square BEV cells whose side is the kernel bandwidth h. Only occupied cells exist: a cell
is addressed by an integer hash of (frame, cell_x, cell_y) and found with sort / unique / searchsorted, so the
cost grows with the number of points, not with the sensor range. Each cell carries a mean, started at the mean
of its own points and moved a few times to the kernel-weighted mean of the points in its 3 x 3 neighbourhood,

    m_q <- sum_p K(m_q - c_p) c_p / sum_p K(m_q - c_p),    K(d) = exp(-|d|^2 / (2 h^2)),

the sum running over points p whose cell touches q. Cells whose final means lie within h of each other (same
frame) are joined by label propagation, and every point takes its cell's cluster.
"""

from __future__ import annotations

import torch

_NEIGHBOUR_OFFSETS = torch.tensor([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=torch.int64)


class ClusteringInputError(ValueError):
    """Centres, frames or parameters that mean shift cannot use."""


def _cell_keys(group: torch.Tensor, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer hash of each point's cell and of its 8 neighbours, unique per (group, cell).

    Args:
        group: (P,) int64 frame (or other partition) ids.
        cells: (P, 2) int64 cell coordinates.

    Returns:
        own (P,) keys and neighbours (P, 9) keys of the 3 x 3 block around each cell (centre included).
    """
    # One cell of margin on each side keeps the neighbours of border cells inside the hash range.
    origin = cells.min(dim=0).values - 1
    local = cells - origin
    extent = local.max(dim=0).values + 2
    group_local = group - group.min()

    def encode(xy: torch.Tensor) -> torch.Tensor:
        return (group_local.view(-1, *([1] * (xy.dim() - 2))) * extent[1] + xy[..., 1]) * extent[0] + xy[..., 0]

    neighbours = local.unsqueeze(1) + _NEIGHBOUR_OFFSETS.to(cells.device)
    return encode(local), encode(neighbours)


def _lookup(sorted_keys: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position of each query in ``sorted_keys`` (any shape) and whether it is there."""
    position = torch.searchsorted(sorted_keys, queries).clamp_max(sorted_keys.numel() - 1)
    return position, sorted_keys[position] == queries


def _connected_components(num_nodes: int, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Contiguous component ids (num_nodes,) of the undirected graph with edges (source, target), each (E,)."""
    labels = torch.arange(num_nodes, device=source.device)
    both_source = torch.cat([source, target])
    both_target = torch.cat([target, source])
    while True:
        propagated = labels.scatter_reduce(0, both_target, labels[both_source], reduce="amin")
        propagated = propagated[propagated]  # pointer jumping: follow labels to their current root
        if torch.equal(propagated, labels):
            break
        labels = propagated
    return torch.unique(labels, return_inverse=True)[1]


def mean_shift_cluster(
    centers: torch.Tensor, frame: torch.Tensor, bandwidth: float, iterations: int = 3
) -> torch.Tensor:
    """Cluster predicted object centres by approximate mean shift.

    Args:
        centers: (P, 2) float BEV centres predicted by the P foreground points.
        frame: (P,) int64 frame index of each point (any partition: clusters never span two values).
        bandwidth: kernel bandwidth and cell size h in metres, > 0.
        iterations: mean-update rounds (>= 0).

    Returns:
        (P,) int64 cluster ids, contiguous in [0, K).
    """
    if not isinstance(centers, torch.Tensor) or centers.dim() != 2 or centers.shape[1] != 2:
        raise ClusteringInputError("centers must be a (P, 2) tensor of BEV positions")
    if not centers.is_floating_point():
        raise ClusteringInputError(f"centers must be a float tensor, got {centers.dtype}; convert with .float()")
    if not isinstance(frame, torch.Tensor) or frame.shape != (centers.shape[0],) or frame.dtype != torch.int64:
        raise ClusteringInputError("frame must be a (P,) int64 tensor with one frame index per centre")
    if not bandwidth > 0:
        raise ClusteringInputError(f"bandwidth must be > 0 metres, got {bandwidth}")
    if iterations < 0:
        raise ClusteringInputError(f"iterations must be >= 0, got {iterations}")
    if centers.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=centers.device)
    if not bool(torch.isfinite(centers).all()):
        raise ClusteringInputError("centers contain NaN or infinite values; drop those points before clustering")

    cells = torch.floor(centers / bandwidth).long()
    own_keys, neighbour_keys = _cell_keys(frame, cells)
    cell_keys, point_cell = torch.unique(own_keys, return_inverse=True)
    num_cells = cell_keys.numel()

    neighbour_cell, occupied = _lookup(cell_keys, neighbour_keys)  # (P, 9)
    pair_point = torch.arange(centers.shape[0], device=centers.device).unsqueeze(1).expand_as(neighbour_cell)[occupied]
    pair_cell = neighbour_cell[occupied]
    pair_center = centers[pair_point]

    counts = torch.zeros(num_cells, dtype=centers.dtype, device=centers.device).index_add_(
        0, point_cell, torch.ones_like(centers[:, 0])
    )
    means = torch.zeros(num_cells, 2, dtype=centers.dtype, device=centers.device).index_add_(0, point_cell, centers)
    means = means / counts.unsqueeze(1)
    for _ in range(iterations):
        offset = (means[pair_cell] - pair_center) / bandwidth
        weight = torch.exp(-0.5 * (offset * offset).sum(dim=1))
        numerator = torch.zeros_like(means).index_add_(0, pair_cell, weight.unsqueeze(1) * pair_center)
        denominator = torch.zeros_like(counts).index_add_(0, pair_cell, weight)
        # A mean that drifted beyond every kernel's reach (all weights underflow) stays where it is.
        means = torch.where(denominator.unsqueeze(1) > 0, numerator / denominator.clamp_min(1e-30).unsqueeze(1), means)

    # Join cells whose means are closer than h: such means sit in the same or adjacent h-cells.
    cell_frame = torch.zeros(num_cells, dtype=torch.int64, device=centers.device).scatter_(0, point_cell, frame)
    mean_keys, mean_neighbour_keys = _cell_keys(cell_frame, torch.floor(means / bandwidth).long())
    order = torch.argsort(mean_keys)
    sorted_mean_keys = mean_keys[order]
    first = torch.searchsorted(sorted_mean_keys, mean_neighbour_keys, side="left")  # (num_cells, 9)
    last = torch.searchsorted(sorted_mean_keys, mean_neighbour_keys, side="right")
    run_length = (last - first).reshape(-1)
    source = torch.arange(num_cells, device=centers.device).repeat_interleave(9).repeat_interleave(run_length)
    run_start = torch.cumsum(run_length, 0) - run_length
    within_run = torch.arange(int(run_length.sum()), device=centers.device) - run_start.repeat_interleave(run_length)
    target = order[first.reshape(-1).repeat_interleave(run_length) + within_run]
    gap = means[source] - means[target]
    close = (gap * gap).sum(dim=1) < bandwidth * bandwidth
    cell_cluster = _connected_components(num_cells, source[close], target[close])
    return cell_cluster[point_cell]
