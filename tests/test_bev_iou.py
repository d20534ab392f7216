import math

import pytest
import torch
from shapely.geometry import Polygon

from lfplatform.geometry.boxes import box_corners
from lfplatform.geometry.iou import BoxFormatError, bev_iou, bev_iou_aligned


def shapely_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Reference IoU matrix from shapely polygons (float64)."""
    def polygons(boxes):
        corners = box_corners(boxes[:, :2].double(), boxes[:, 2:4].double(), boxes[:, 4].double())
        return [Polygon(c.tolist()) for c in corners]

    pa, pb = polygons(a), polygons(b)
    out = torch.zeros(len(pa), len(pb), dtype=torch.float64)
    for i, p in enumerate(pa):
        for j, q in enumerate(pb):
            union = p.union(q).area
            out[i, j] = p.intersection(q).area / union if union > 0 else 0.0
    return out


def random_boxes(n: int, generator: torch.Generator, spread: float = 4.0) -> torch.Tensor:
    centers = (torch.rand(n, 2, generator=generator, dtype=torch.float64) - 0.5) * spread
    dims = 0.2 + 3.0 * torch.rand(n, 2, generator=generator, dtype=torch.float64)
    yaw = (torch.rand(n, generator=generator, dtype=torch.float64) - 0.5) * 4 * math.pi
    return torch.cat([centers, dims, yaw.unsqueeze(1)], dim=1)


def box(x, y, l, w, yaw, dtype=torch.float64):
    return torch.tensor([[x, y, l, w, yaw]], dtype=dtype)


def test_matches_shapely_on_random_boxes_float64():
    generator = torch.Generator().manual_seed(0)
    a, b = random_boxes(40, generator), random_boxes(30, generator)
    expected = shapely_iou(a, b)
    assert (expected > 0).float().mean() > 0.3  # the sample must exercise real overlaps
    torch.testing.assert_close(bev_iou(a, b), expected, rtol=1e-4, atol=1e-10)


def test_matches_shapely_float32_far_from_origin():
    generator = torch.Generator().manual_seed(1)
    a, b = random_boxes(25, generator), random_boxes(25, generator)
    offset = torch.tensor([60.0, -45.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    expected = shapely_iou(a, b)
    got = bev_iou((a + offset).float(), (b + offset).float())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), expected, rtol=0, atol=2e-4)


def test_aligned_equals_diagonal():
    generator = torch.Generator().manual_seed(2)
    a, b = random_boxes(50, generator), random_boxes(50, generator)
    torch.testing.assert_close(bev_iou_aligned(a, b), torch.diagonal(bev_iou(a, b)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identical_boxes_give_exactly_one(dtype):
    generator = torch.Generator().manual_seed(3)
    boxes = random_boxes(20, generator).to(dtype) + torch.tensor([30.0, 20.0, 0, 0, 0], dtype=dtype)
    assert torch.all(torch.diagonal(bev_iou(boxes, boxes)) == 1.0)
    assert torch.all(bev_iou_aligned(boxes, boxes) == 1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nearly_identical(dtype):
    a = box(3.0, -2.0, 4.0, 1.8, 0.7, dtype)
    b = a + torch.tensor([[1e-6, -1e-6, 1e-6, 0.0, 1e-6]], dtype=dtype)
    iou = bev_iou(a, b)
    assert torch.isfinite(iou).all()
    assert 1.0 - 1e-5 <= float(iou) <= 1.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_touching_edges_and_disjoint_give_zero(dtype):
    a = box(0.0, 0.0, 2.0, 2.0, 0.0, dtype)
    touching = torch.cat([box(2.0, 0.0, 2.0, 2.0, 0.0, dtype), box(0.0, 2.0, 2.0, 2.0, math.pi / 2, dtype)])
    corner_touch = box(2.0, 2.0, 2.0, 2.0, 0.0, dtype)
    disjoint = box(10.0, 0.0, 2.0, 2.0, 0.3, dtype)
    iou = bev_iou(a, torch.cat([touching, corner_touch, disjoint]))
    assert torch.isfinite(iou).all()
    assert torch.all(iou.abs() < 1e-6)
    assert float(iou[0, -1]) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_tiny_boxes(dtype):
    a = box(5.0, 5.0, 1e-3, 1e-3, 0.2, dtype)
    shifted = box(5.0 + 5e-4, 5.0, 1e-3, 1e-3, 0.2, dtype)
    expected = shapely_iou(a.double(), shifted.double())
    iou = bev_iou(a, torch.cat([a, shifted]))
    assert float(iou[0, 0]) == 1.0
    assert abs(float(iou[0, 1]) - float(expected)) < (1e-6 if dtype == torch.float64 else 1e-2)
    far = box(80.0, -60.0, 1e-3, 1e-3, 1.1, dtype)
    assert float(bev_iou(far, far)) == 1.0


def test_degenerate_boxes_never_nan():
    boxes = torch.tensor(
        [[0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.4], [0.0, 0.0, 2.0, 2.0, 0.0], [1e-30, 0, 1e-30, 1e-30, 0]],
        dtype=torch.float64,
    )
    iou = bev_iou(boxes, boxes)
    assert torch.isfinite(iou).all()
    assert float(iou[0, 0]) == 0.0 and float(iou[1, 1]) == 0.0 and float(iou[0, 2]) == 0.0
    assert float(iou[2, 2]) == 1.0


def test_nested_boxes():
    outer = box(1.0, 1.0, 6.0, 4.0, 0.5)
    inner = box(1.2, 0.9, 2.0, 1.0, 1.3)
    assert abs(float(bev_iou(outer, inner)) - 2.0 / 24.0) < 1e-12
    assert abs(float(bev_iou(inner, outer)) - 2.0 / 24.0) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_square_rotated_by_quarter_turn_and_box_by_half_turn(dtype):
    square = box(4.0, -3.0, 2.0, 2.0, 0.3, dtype)
    quarter = box(4.0, -3.0, 2.0, 2.0, 0.3 + math.pi / 2, dtype)
    rect = box(4.0, -3.0, 4.0, 1.5, 0.3, dtype)
    half = box(4.0, -3.0, 4.0, 1.5, 0.3 + math.pi, dtype)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert abs(float(bev_iou(square, quarter)) - 1.0) < tol
    assert abs(float(bev_iou(rect, half)) - 1.0) < tol
    # A non-square box turned by a quarter turn overlaps only in the central square.
    turned = box(4.0, -3.0, 4.0, 1.5, 0.3 + math.pi / 2, dtype)
    assert abs(float(bev_iou(rect, turned)) - 1.5**2 / (2 * 6.0 - 1.5**2)) < tol


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_collinear_overlapping_edges(dtype):
    a = box(0.0, 0.0, 4.0, 2.0, 0.0, dtype)
    # Shares the top edge line y = 1, shifted along it by 1.5 m.
    b = box(1.5, 0.0, 4.0, 2.0, 0.0, dtype)
    # Shares the top edge line and is thinner; rotated frames put the same configuration at an angle.
    c = box(1.0, 0.5, 4.0, 1.0, 0.0, dtype)
    boxes = torch.cat([b, c])
    expected = torch.tensor([[5.0 / 11.0, 3.0 / 9.0]], dtype=torch.float64)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert torch.allclose(bev_iou(a, boxes).double(), expected, atol=tol, rtol=0)
    angle = 0.9
    rotate = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=dtype)
    def turned(x):
        return torch.cat([x[:, :2] @ rotate.T, x[:, 2:4], x[:, 4:] + angle], dim=1)
    assert torch.allclose(bev_iou(turned(a), turned(boxes)).double(), expected, atol=10 * tol, rtol=0)


def test_shape_and_chunking():
    generator = torch.Generator().manual_seed(4)
    a, b = random_boxes(70, generator), random_boxes(3, generator)
    import lfplatform.geometry.iou as iou_module

    full = bev_iou(a, b)
    original = iou_module.PAIRS_PER_CHUNK
    iou_module.PAIRS_PER_CHUNK = 7
    try:
        chunked = bev_iou(a, b)
        aligned = bev_iou_aligned(a[:10], b.repeat(4, 1)[:10])
    finally:
        iou_module.PAIRS_PER_CHUNK = original
    assert full.shape == (70, 3)
    torch.testing.assert_close(chunked, full)
    torch.testing.assert_close(aligned, torch.stack([full[i, i % 3] for i in range(10)]))
    assert bev_iou(a[:0], b).shape == (0, 3)
    assert bev_iou_aligned(a[:0], b[:0]).shape == (0,)


def test_bad_input_errors():
    good = box(0, 0, 1, 1, 0)
    with pytest.raises(BoxFormatError, match=r"\(N, 5\)"):
        bev_iou(torch.zeros(3, 4, dtype=torch.float64), good)
    with pytest.raises(BoxFormatError, match="negative"):
        bev_iou(box(0, 0, -1, 1, 0), good)
    with pytest.raises(BoxFormatError, match="NaN"):
        bev_iou(box(0, float("nan"), 1, 1, 0), good)
    with pytest.raises(BoxFormatError, match="dtype"):
        bev_iou(good.float(), good)
    with pytest.raises(BoxFormatError, match="float32 or float64"):
        bev_iou(torch.zeros(1, 5, dtype=torch.int64), good)
    with pytest.raises(BoxFormatError, match="equal shape"):
        bev_iou_aligned(good, good.repeat(2, 1))
    assert issubclass(BoxFormatError, ValueError)
