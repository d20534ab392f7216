"""Exact intersection over union of rotated boxes in the bird's-eye view.

Boxes are (x, y, l, w, yaw) rows as in :mod:`lfplatform.geometry.boxes`. For every pair (a, b) the corners of a
are expressed in b's own frame, where b is the axis-aligned rectangle |x| <= l_b / 2, |y| <= w_b / 2, and
clipped by b's four half-planes (Sutherland-Hodgman), all pairs at once on fixed-size vertex buffers. Working in
b's frame keeps the arithmetic near the origin (accurate in float32 far from the sensor) and makes the
half-plane tests plain coordinate comparisons.
"""

from __future__ import annotations

import torch

from lfplatform.geometry.boxes import box_corners, rotation_2d

# Clipping a convex quadrilateral by four half-planes leaves at most 8 vertices in exact arithmetic; the extra
# slots absorb spurious sign changes of nearly collinear vertices under rounding instead of dropping vertices.
MAX_VERTICES = 12
# Pairs processed at once by bev_iou; bounds the vertex buffers to a few tens of megabytes.
PAIRS_PER_CHUNK = 32768


class BoxFormatError(ValueError):
    """Boxes that are not (..., 5) finite (x, y, l, w, yaw) rows with non-negative sizes."""


def _check_boxes(name: str, boxes: torch.Tensor) -> None:
    if not isinstance(boxes, torch.Tensor) or boxes.dim() != 2 or boxes.shape[-1] != 5:
        shape = tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__
        raise BoxFormatError(f"{name} must be a (N, 5) tensor of (x, y, l, w, yaw) boxes, got {shape}")
    if not boxes.is_floating_point():
        raise BoxFormatError(f"{name} must be float32 or float64, got {boxes.dtype}; convert with .float()")
    if not bool(torch.isfinite(boxes).all()):
        raise BoxFormatError(f"{name} contains NaN or infinite values; drop or repair those boxes first")
    if bool((boxes[:, 2:4] < 0).any()):
        raise BoxFormatError(f"{name} has negative length or width; sizes must be >= 0")


def _next_index(count: torch.Tensor, slots: int) -> torch.Tensor:
    """Index of the cyclically next vertex for each slot: (K,) counts -> (K, slots), wrapping at count."""
    index = torch.arange(slots, device=count.device).expand(count.shape[0], slots) + 1
    return torch.where(index < count.unsqueeze(1), index, torch.zeros_like(index))


def _polygon_area(vertices: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """Shoelace area of counter-clockwise polygons stored in the first ``count`` slots.

    Args:
        vertices: (K, S, 2) vertex buffers.
        count: (K,) number of valid vertices per polygon (fewer than 3 gives area 0).

    Returns:
        (K,) non-negative areas.
    """
    slots = vertices.shape[1]
    following = torch.gather(vertices, 1, _next_index(count, slots).unsqueeze(-1).expand(-1, -1, 2))
    cross = vertices[..., 0] * following[..., 1] - following[..., 0] * vertices[..., 1]
    valid = torch.arange(slots, device=count.device).unsqueeze(0) < count.unsqueeze(1)
    return (0.5 * torch.where(valid, cross, torch.zeros_like(cross)).sum(dim=1)).clamp_min(0.0)


def _clip_half_plane(
    vertices: torch.Tensor, count: torch.Tensor, axis: int, sign: float, limit: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the part of each polygon where ``sign * vertex[axis] <= limit``.

    Args:
        vertices: (K, S, 2) vertex buffers, valid in the first ``count`` slots.
        count: (K,) int64.
        axis: 0 for x, 1 for y.
        sign: +1.0 or -1.0.
        limit: (K,) half extent of the clipping rectangle along ``axis``.

    Returns:
        Clipped (K, MAX_VERTICES, 2) buffers and their (K,) counts.
    """
    pairs, slots = vertices.shape[0], vertices.shape[1]
    valid = torch.arange(slots, device=count.device).unsqueeze(0) < count.unsqueeze(1)
    following_index = _next_index(count, slots)
    following = torch.gather(vertices, 1, following_index.unsqueeze(-1).expand(-1, -1, 2))
    depth = limit.unsqueeze(1) - sign * vertices[..., axis]  # >= 0 inside
    following_depth = torch.gather(depth, 1, following_index)
    inside = depth >= 0
    crosses = valid & (inside != (following_depth >= 0))
    # Where the edge crosses, depth and following_depth have opposite signs, so the denominator is nonzero.
    denominator = torch.where(crosses, depth - following_depth, torch.ones_like(depth))
    fraction = (depth / denominator).unsqueeze(-1)
    crossing = vertices + fraction * (following - vertices)

    # Output slot 2i holds vertex i when inside, slot 2i+1 the crossing of edge (i, i+1) when it has one.
    candidates = torch.stack([vertices, crossing], dim=2).reshape(pairs, 2 * slots, 2)
    keep = torch.stack([valid & inside, crosses], dim=2).reshape(pairs, 2 * slots)
    position = torch.cumsum(keep, dim=1) - 1
    discard_slot = MAX_VERTICES
    target = torch.where(keep & (position < MAX_VERTICES), position, torch.full_like(position, discard_slot))
    clipped = vertices.new_zeros(pairs, MAX_VERTICES + 1, 2)
    clipped.scatter_(1, target.unsqueeze(-1).expand(-1, -1, 2), candidates)
    new_count = keep.sum(dim=1).clamp_max(MAX_VERTICES)
    return clipped[:, :MAX_VERTICES], new_count


def _padded_corners(corners: torch.Tensor) -> torch.Tensor:
    """(K, 4, 2) corners -> (K, MAX_VERTICES, 2) buffers, so areas are summed in the same order as clipped ones."""
    return torch.cat([corners, corners.new_zeros(corners.shape[0], MAX_VERTICES - 4, 2)], dim=1)


def _pairwise_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of K box pairs: a (K, 5), b (K, 5) of one floating dtype -> (K,)."""
    pairs = a.shape[0]
    to_b_frame = rotation_2d(-b[:, 4])  # (K, 2, 2)
    center_in_b = torch.einsum("kij,kj->ki", to_b_frame, a[:, :2] - b[:, :2])
    corners_a = _padded_corners(box_corners(center_in_b, a[:, 2:4], a[:, 4] - b[:, 4]))
    corners_b = _padded_corners(box_corners(torch.zeros_like(b[:, :2]), b[:, 2:4], torch.zeros_like(b[:, 4])))
    four = torch.full((pairs,), 4, dtype=torch.int64, device=a.device)
    # Both areas use the shoelace sum of the clipped polygons, so identical boxes give exactly 1.
    area_a = _polygon_area(corners_a, four)
    area_b = _polygon_area(corners_b, four)

    half_length, half_width = 0.5 * b[:, 2], 0.5 * b[:, 3]
    vertices, count = corners_a, four
    half_planes = ((0, 1.0, half_length), (0, -1.0, half_length), (1, 1.0, half_width), (1, -1.0, half_width))
    for axis, sign, limit in half_planes:
        vertices, count = _clip_half_plane(vertices, count, axis, sign, limit)
    intersection = torch.minimum(_polygon_area(vertices, count), torch.minimum(area_a, area_b))
    union = area_a + area_b - intersection
    positive = union > torch.finfo(a.dtype).tiny
    iou = intersection / torch.where(positive, union, torch.ones_like(union))
    return torch.where(positive, iou, torch.zeros_like(iou)).clamp(0.0, 1.0)


def _chunked_pairwise_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """:func:`_pairwise_iou` of (K, 5) pairs, PAIRS_PER_CHUNK at a time -> (K,)."""
    pieces = [
        _pairwise_iou(a[start : start + PAIRS_PER_CHUNK], b[start : start + PAIRS_PER_CHUNK])
        for start in range(0, a.shape[0], PAIRS_PER_CHUNK)
    ]
    return torch.cat(pieces) if pieces else a.new_zeros(0)


def bev_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of every box in ``a`` with every box in ``b``, exact for any rotation.

    Args:
        a: (N, 5) boxes (x, y, l, w, yaw), float32 or float64.
        b: (M, 5) boxes of the same dtype and device.

    Returns:
        (N, M) IoU in [0, 1]; pairs whose union has zero area get 0.
    """
    _check_boxes("a", a)
    _check_boxes("b", b)
    if a.dtype != b.dtype:
        raise BoxFormatError(f"a and b must share a dtype, got {a.dtype} and {b.dtype}; convert one with .to()")
    n, m = a.shape[0], b.shape[0]
    result = a.new_zeros(n, m)
    if n == 0 or m == 0:
        return result
    # Only pairs whose circumscribed circles meet can overlap; the rest keep IoU 0 without being clipped.
    radius_a = 0.5 * torch.hypot(a[:, 2], a[:, 3])
    radius_b = 0.5 * torch.hypot(b[:, 2], b[:, 3])
    rows_per_chunk = max(1, PAIRS_PER_CHUNK // m)
    for start in range(0, n, rows_per_chunk):
        rows = slice(start, start + rows_per_chunk)
        offset = a[rows, None, :2] - b[None, :, :2]
        reach = radius_a[rows].unsqueeze(1) + radius_b.unsqueeze(0)
        row, col = torch.nonzero((offset * offset).sum(dim=-1) <= reach * reach, as_tuple=True)
        result[start + row, col] = _chunked_pairwise_iou(a[start + row], b[col])
    return result


def bev_iou_aligned(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of corresponding rows: a (N, 5), b (N, 5) -> (N,), same conventions as :func:`bev_iou`."""
    _check_boxes("a", a)
    _check_boxes("b", b)
    if a.shape != b.shape:
        raise BoxFormatError(f"bev_iou_aligned needs a and b of equal shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.dtype != b.dtype:
        raise BoxFormatError(f"a and b must share a dtype, got {a.dtype} and {b.dtype}; convert one with .to()")
    return _chunked_pairwise_iou(a, b)
