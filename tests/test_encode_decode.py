import math

import pytest
import torch

from lfplatform.decode.nms import NmsInputError, batched_rotated_nms, rotated_nms
from lfplatform.decode.postprocess import DetectionInputError, detect_objects
from lfplatform.geometry.trajectories import encode_trajectories, wrap_half_turn
from lfplatform.geometry.boxes import rotation_2d
from lfplatform.geometry.iou import bev_iou
from lfplatform.model.outputs import HeadOutput

NUM_CLASSES = 4
STEPS = 4  # T + 1
HEIGHT, WIDTH = 16, 96

# Per frame: (label, x, y, length, width, yaw, speed, yaw rate per step).
SCENE = [
    [(1, 12.0, 3.0, 4.5, 1.9, 0.4, 1.5, 0.05), (2, -5.0, 8.0, 0.8, 0.7, -2.0, 0.4, 0.0),
     (3, 3.0, -14.0, 1.8, 0.6, 2.9, 1.0, -0.1), (1, -25.0, -20.0, 4.0, 2.0, -1.4, 0.0, 0.0)],
    [(1, 12.0, 3.0, 4.5, 1.9, 0.4, 1.5, 0.05), (1, 40.0, 1.0, 5.0, 2.1, 3.1, 2.0, 0.02)],
]


def ground_truth(frame_objects):
    """Labels (N,), t = 0 boxes (N, 5), centres (N, T+1, 2), yaws (N, T+1)."""
    params = torch.tensor([obj[1:] for obj in frame_objects], dtype=torch.float64)
    labels = torch.tensor([obj[0] for obj in frame_objects])
    x, y, length, width, yaw0, speed, yaw_rate = params.unbind(1)
    t = torch.arange(STEPS, dtype=torch.float64)
    yaw = yaw0.unsqueeze(1) + yaw_rate.unsqueeze(1) * t
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)
    step = speed.view(-1, 1, 1) * heading
    centers = torch.stack([x, y], dim=1).unsqueeze(1) + torch.cumsum(step, dim=1) - step[:, :1]
    boxes = torch.stack([x, y, length, width, yaw0], dim=1)
    return labels, boxes, centers, yaw


def synthetic_head(points_per_object=25, seed=0):
    """A head whose outputs at object pixels are exactly the encoded ground truth."""
    generator = torch.Generator().manual_seed(seed)
    batch = len(SCENE)
    logits = torch.zeros(batch, NUM_CLASSES, HEIGHT, WIDTH)
    logits[:, 0] = 12.0
    log_dims = torch.randn(batch, 2, HEIGHT, WIDTH, generator=generator)
    displacement = torch.randn(batch, STEPS, 2, HEIGHT, WIDTH, generator=generator)
    rotation = torch.randn(batch, STEPS, 2, HEIGHT, WIDTH, generator=generator)
    log_scale = torch.zeros(batch, STEPS, 2, HEIGHT, WIDTH)
    xyz = 100.0 * torch.randn(batch, HEIGHT, WIDTH, 3, generator=generator)
    valid = torch.rand(batch, HEIGHT, WIDTH, generator=generator) > 0.3
    truths = []
    for frame, objects in enumerate(SCENE):
        labels, boxes, centers, yaw = ground_truth(objects)
        truths.append((labels, boxes, centers, yaw))
        count = len(objects) * points_per_object
        pixels = torch.randperm(HEIGHT * WIDTH, generator=generator)[:count]
        row, col = pixels // WIDTH, pixels % WIDTH
        owner = torch.arange(len(objects)).repeat_interleave(points_per_object)
        local = (torch.rand(count, 2, generator=generator, dtype=torch.float64) - 0.5) * 0.9 * boxes[owner, 2:4]
        xy = boxes[owner, :2] + torch.einsum("pij,pj->pi", rotation_2d(boxes[owner, 4]), local)
        azimuth = torch.atan2(xy[:, 1], xy[:, 0])
        enc_dims, enc_disp, enc_rot = encode_trajectories(xy, azimuth, centers[owner], yaw[owner], boxes[owner, 2:4])
        xyz[frame, row, col, :2] = xy.float()
        xyz[frame, row, col, 2] = 0.5
        valid[frame, row, col] = True
        logits[frame, :, row, col] = 0.0
        logits[frame, labels[owner], row, col] = 12.0
        log_dims[frame, :, row, col] = enc_dims.float().T
        displacement[frame, :, :, row, col] = enc_disp.float().permute(1, 2, 0)
        rotation[frame, :, :, row, col] = enc_rot.float().permute(1, 2, 0)
    head = HeadOutput(logits, log_dims, displacement, rotation, log_scale)
    return head, xyz, valid, truths


def test_ground_truth_round_trip_through_detect_objects():
    head, xyz, valid, truths = synthetic_head()
    detections = detect_objects(head, xyz, valid, score_threshold=0.5, bandwidth=1.0)
    assert len(detections) == len(SCENE)
    for found, (labels, boxes, centers, yaw) in zip(detections, truths):
        assert found["boxes"].shape == (len(labels), 5)
        assert found["trajectory"].shape == (len(labels), STEPS, 2)
        assert found["yaw"].shape == (len(labels), STEPS) and found["scale"].shape == (len(labels), STEPS, 2)
        assert torch.all(found["scores"][:-1] >= found["scores"][1:])
        iou = bev_iou(found["boxes"].double(), boxes)
        match = iou.argmax(dim=1)
        assert torch.equal(torch.sort(match).values, torch.arange(len(labels)))
        assert torch.all(iou.max(dim=1).values > 0.999)
        assert torch.equal(found["labels"], labels[match])
        assert (found["trajectory"].double() - centers[match]).abs().max() < 1e-3
        assert wrap_half_turn(found["yaw"].double() - yaw[match]).abs().max() < 1e-3
        assert (found["dims"].double() - boxes[match, 2:4]).abs().max() < 1e-3
        torch.testing.assert_close(found["scale"], torch.ones_like(found["scale"]))
        assert torch.all(found["scores"] > 0.99)


def test_fusion_weights_by_inverse_scale_product():
    # Two points of one object predict centres 0.3 m apart; the second is 4x more certain (b halved on both axes).
    logits = torch.zeros(1, 2, 1, 2)
    logits[0, 1] = torch.tensor([2.0, 4.0])
    xyz = torch.tensor([[[[10.0, 0.0, 0.0], [10.3, 0.0, 0.0]]]])
    yaw_increment = torch.tensor([0.1, 0.3])
    rotation = torch.stack([torch.cos(2 * yaw_increment), torch.sin(2 * yaw_increment)]).view(1, 1, 2, 1, 2)
    log_dims = torch.log(torch.tensor([4.0, 2.0])).view(1, 2, 1, 1).expand(1, 2, 1, 2).clone()
    log_dims[0, 0, 0, 1] = math.log(5.0)
    log_scale = torch.zeros(1, 1, 2, 1, 2)
    log_scale[0, 0, :, 0, 1] = math.log(0.5)
    head = HeadOutput(logits, log_dims, torch.zeros(1, 1, 2, 1, 2), rotation, log_scale)
    (found,) = detect_objects(head, xyz, torch.ones(1, 1, 2, dtype=torch.bool), score_threshold=0.5)
    weights = torch.tensor([1.0, 4.0]) / 5.0
    assert found["boxes"].shape == (1, 5)
    torch.testing.assert_close(found["trajectory"][0, 0], torch.tensor([10.0 * weights[0] + 10.3 * weights[1], 0.0]))
    torch.testing.assert_close(found["dims"][0], torch.tensor([4.0 * weights[0] + 5.0 * weights[1], 2.0]))
    doubled = (weights * torch.exp(2j * yaw_increment.to(torch.complex64))).sum()
    torch.testing.assert_close(found["yaw"][0, 0], 0.5 * torch.angle(doubled))
    torch.testing.assert_close(found["scale"][0, 0], (weights * torch.tensor([1.0, 0.5])).sum().expand(2))
    probabilities = torch.sigmoid(torch.tensor([2.0, 4.0]))
    torch.testing.assert_close(found["scores"][0], probabilities.mean())
    assert found["labels"].tolist() == [1]


def test_duplicate_clusters_suppressed_and_max_objects():
    head, xyz, valid, truths = synthetic_head(points_per_object=20, seed=3)
    # Split frame 1's first object: half its points predict centres 0.5 m off, a second cluster of the same box.
    labels, boxes, centers, yaw = truths[1]
    close = valid[1] & (head.logits[1].argmax(dim=0) == 1)
    xy = xyz[1, ..., :2]
    near_first = close & ((xy - boxes[0, :2].float()).norm(dim=-1) < 3.5)
    rows, cols = torch.nonzero(near_first, as_tuple=True)
    shifted = rows[::2], cols[::2]
    azimuth = torch.atan2(xy[shifted][:, 1], xy[shifted][:, 0])
    offset = torch.einsum("pji,j->pi", rotation_2d(azimuth), torch.tensor([0.5, 0.0]))
    head.displacement[1, 0, :, shifted[0], shifted[1]] += offset.T
    head.logits[1, 1, shifted[0], shifted[1]] = 11.0  # the shifted copy scores lower
    detections = detect_objects(head, xyz, valid, score_threshold=0.5, bandwidth=0.2, nms_iou=0.5)
    assert len(detections[1]["boxes"]) == len(labels)
    assert torch.all(bev_iou(detections[1]["boxes"].double(), boxes).max(dim=1).values > 0.999)
    without_nms = detect_objects(head, xyz, valid, score_threshold=0.5, bandwidth=0.2, nms_iou=1.0)
    assert len(without_nms[1]["boxes"]) == len(labels) + 1
    capped = detect_objects(head, xyz, valid, score_threshold=0.5, max_objects=2)
    assert [len(frame["boxes"]) for frame in capped] == [2, 2]
    uncapped = detect_objects(head, xyz, valid, score_threshold=0.5)
    torch.testing.assert_close(capped[0]["scores"], uncapped[0]["scores"][:2])


def test_no_foreground_gives_empty_frames():
    head, xyz, valid, _ = synthetic_head()
    detections = detect_objects(head, xyz, torch.zeros_like(valid))
    assert len(detections) == 2
    for frame in detections:
        assert frame["boxes"].shape == (0, 5) and frame["trajectory"].shape == (0, STEPS, 2)
        assert frame["labels"].dtype == torch.int64


def test_detect_objects_errors():
    head, xyz, valid, _ = synthetic_head()
    with pytest.raises(DetectionInputError, match="xyz"):
        detect_objects(head, xyz[..., :2], valid)
    with pytest.raises(DetectionInputError, match="valid"):
        detect_objects(head, xyz, valid.float())
    with pytest.raises(DetectionInputError, match="score_threshold"):
        detect_objects(head, xyz, valid, score_threshold=1.5)
    broken = HeadOutput(head.logits, head.log_dims, head.displacement[:, :2], head.rotation, head.log_scale)
    with pytest.raises(DetectionInputError, match="rotation"):
        detect_objects(broken, xyz, valid)
    assert issubclass(DetectionInputError, ValueError)


def reference_greedy_nms(boxes, scores, threshold):
    order = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    iou = bev_iou(boxes, boxes).tolist()
    kept = []
    for i in order:
        if all(iou[i][j] <= threshold for j in kept):
            kept.append(i)
    return kept


def test_rotated_nms_matches_greedy_reference_and_chains():
    # C overlaps only B; B is suppressed by A, so C survives.
    boxes = torch.tensor([[0.0, 0, 4, 2, 0], [1.0, 0, 4, 2, 0], [2.0, 0, 4, 2, 0]])
    scores = torch.tensor([0.9, 0.8, 0.7])
    assert rotated_nms(boxes, scores, 0.5).tolist() == [0, 2]
    generator = torch.Generator().manual_seed(5)
    for threshold in (0.1, 0.3, 0.6):
        random_boxes = torch.cat(
            [torch.rand(60, 2, generator=generator) * 10, 1 + 3 * torch.rand(60, 2, generator=generator),
             torch.rand(60, 1, generator=generator) * 6],
            dim=1,
        )
        random_scores = torch.rand(60, generator=generator)
        keep = rotated_nms(random_boxes, random_scores, threshold)
        assert keep.tolist() == reference_greedy_nms(random_boxes, random_scores, threshold)


def test_batched_nms_keeps_groups_apart():
    boxes = torch.tensor([[0.0, 0, 4, 2, 0], [0.1, 0, 4, 2, 0], [0.0, 0, 4, 2, 0.05]])
    scores = torch.tensor([0.5, 0.9, 0.7])
    assert batched_rotated_nms(boxes, scores, torch.tensor([0, 0, 1]), 0.5).tolist() == [1, 2]
    assert batched_rotated_nms(boxes, scores, torch.tensor([0, 0, 0]), 0.5).tolist() == [1]
    assert rotated_nms(boxes[:0], scores[:0], 0.5).shape == (0,)
    assert batched_rotated_nms(boxes[:0], scores[:0], torch.zeros(0, dtype=torch.int64), 0.5).shape == (0,)
    with pytest.raises(NmsInputError, match="iou_threshold"):
        rotated_nms(boxes, scores, 1.5)
    with pytest.raises(NmsInputError, match="scores"):
        rotated_nms(boxes, scores[:2], 0.5)


def test_localised_score_ranks_tight_clusters_first():
    """Two objects, one pixel each, equally probable: the localised score is p (1 - e^(-r/b^x)) (1 - e^(-r/b^y))
    of each cluster's t = 0 scales, so the tightly placed one ranks first; probability keeps the given order."""
    logits = torch.zeros(1, 2, 1, 2)
    logits[0, 1] = torch.tensor([3.0, 2.9])  # the first is the more probable
    xyz = torch.tensor([[[[10.0, 0.0, 0.0], [0.0, 20.0, 0.0]]]])
    rotation = torch.zeros(1, 1, 2, 1, 2)
    rotation[:, :, 0] = 1.0
    log_scale = torch.zeros(1, 1, 2, 1, 2)
    log_scale[0, 0, :, 0, 0] = torch.log(torch.tensor([1.5, 0.8]))  # the first is placed loosely
    log_scale[0, 0, :, 0, 1] = torch.log(torch.tensor([0.2, 0.3]))
    log_dims = torch.log(torch.tensor([4.0, 2.0])).view(1, 2, 1, 1).expand(1, 2, 1, 2).clone()
    head = HeadOutput(logits, log_dims, torch.zeros(1, 1, 2, 1, 2), rotation, log_scale)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    (by_probability,) = detect_objects(head, xyz, valid, score_threshold=0.5)
    (localised,) = detect_objects(head, xyz, valid, score_threshold=0.5, score="localised", localisation_tolerance=0.25)
    assert by_probability["boxes"][:, 0].tolist() == pytest.approx([10.0, 0.0])
    assert localised["boxes"][:, 0].tolist() == pytest.approx([0.0, 10.0], abs=1e-6)
    p = torch.sigmoid(torch.tensor([2.9, 3.0]))
    within = (1 - torch.exp(-0.25 / torch.tensor([[0.2, 0.3], [1.5, 0.8]]))).prod(dim=1)
    torch.testing.assert_close(localised["scores"], p * within)
    assert bool((localised["scores"] <= by_probability["scores"].flip(0)).all())  # a probability, below p
    for bad, match in (({"score": "best"}, "score must be one of"), ({"localisation_tolerance": 0.0}, "> 0 metres")):
        with pytest.raises(DetectionInputError, match=match):
            detect_objects(head, xyz, valid, **bad)


def test_motion_gate_holds_the_objects_the_moving_logit_calls_parked():
    head, xyz, valid, truths = synthetic_head()
    foreground = head.logits[:, 1:].amax(dim=1) > 6.0
    moving_logit = torch.zeros(len(SCENE), HEIGHT, WIDTH)
    called_parked = []
    for frame, (labels, boxes, centers, _) in enumerate(truths):
        frame_row, frame_col = torch.nonzero(foreground[frame], as_tuple=True)
        owner = torch.cdist(xyz[frame, frame_row, frame_col, :2].double(), boxes[:, :2]).argmin(dim=1)
        travelled = (centers[:, -1] - centers[:, 0]).norm(dim=-1)
        # moving objects say so except the pedestrian of frame 0 (0.4 m per step), which the logit calls parked
        logit = torch.where(travelled > 0, 6.0, -6.0)
        if frame == 0:
            logit[1] = -6.0
        moving_logit[frame, frame_row, frame_col] = logit[owner].float()
        called_parked.append(logit < 0)
    gated_head = HeadOutput(head.logits, head.log_dims, head.displacement, head.rotation, head.log_scale, moving_logit)
    plain = detect_objects(head, xyz, valid, score_threshold=0.5)
    scored = detect_objects(gated_head, xyz, valid, score_threshold=0.5)
    gated = detect_objects(gated_head, xyz, valid, score_threshold=0.5, motion_gate=0.5)
    seen_held = []
    for frame, (labels, boxes, _, _) in enumerate(truths):
        assert "moving" not in plain[frame]
        match = bev_iou(gated[frame]["boxes"].double(), boxes).argmax(dim=1)
        held = called_parked[frame][match]
        seen_held.append(held)
        expected = torch.sigmoid(torch.where(held, -6.0, 6.0))
        torch.testing.assert_close(gated[frame]["moving"], expected.float())
        for key in ("boxes", "scores", "labels", "scale", "dims"):
            torch.testing.assert_close(gated[frame][key], plain[frame][key])
        # the gate off: trajectories as regressed; on: the parked ones repeat their t = 0 centre and yaw
        torch.testing.assert_close(scored[frame]["trajectory"], plain[frame]["trajectory"])
        trajectory, yaw = gated[frame]["trajectory"], gated[frame]["yaw"]
        torch.testing.assert_close(trajectory[~held], plain[frame]["trajectory"][~held])
        torch.testing.assert_close(trajectory[held], trajectory[held, :1].expand(-1, STEPS, -1))
        torch.testing.assert_close(yaw[held], yaw[held, :1].expand(-1, STEPS))
        torch.testing.assert_close(yaw[held, 0], plain[frame]["yaw"][held, 0])
    assert [int(h.sum()) for h in seen_held] == [2, 0]  # the parked car and the pedestrian of frame 0
    empty = detect_objects(gated_head, xyz, torch.zeros_like(valid), motion_gate=0.5)
    assert empty[0]["moving"].shape == (0,)
    with pytest.raises(DetectionInputError, match=r"motion_gate > 0 needs a head with a moving logit"):
        detect_objects(head, xyz, valid, motion_gate=0.5)
    with pytest.raises(DetectionInputError, match=r"motion_gate must lie in \[0, 1\]"):
        detect_objects(gated_head, xyz, valid, motion_gate=1.5)
