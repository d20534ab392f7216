"""Two gloo processes give the same metric values as one, also when a rank saw no frames."""

from __future__ import annotations

import math
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from lfplatform.metrics import BEVAveragePrecision, ForecastL2AtRecall, TrajectoryCalibration

STEPS = 7
NUM_FRAMES = 6


def make_frames(seed: int = 0):
    """Frames with detections (noisy copies of the ground truth plus false positives) and trajectories."""
    generator = torch.Generator().manual_seed(seed)
    preds, targets = [], []
    for index in range(NUM_FRAMES):
        count = 3 + index % 4
        centres = torch.stack([torch.arange(count) * 12.0 - 20.0, (torch.rand(count, generator=generator) - 0.5) * 30], 1)
        yaw = (torch.rand(count, generator=generator) - 0.5) * 2 * math.pi
        boxes = torch.cat([centres, torch.tensor([[4.5, 1.9]]).expand(count, 2), yaw.unsqueeze(1)], 1)
        motion = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1).unsqueeze(1) * torch.arange(STEPS).view(1, -1, 1)
        gt_trajectory = centres.unsqueeze(1) + motion
        noise = torch.randn(count, 5, generator=generator) * torch.tensor([0.3, 0.3, 0.2, 0.1, 0.05])
        false = torch.tensor([[0.0, 60.0, 4.0, 2.0, 0.0]])
        pred_boxes = torch.cat([boxes + noise, false])
        pred_trajectory = torch.cat(
            [gt_trajectory + torch.randn(count, STEPS, 2, generator=generator) * 0.5, false[:, :2].expand(STEPS, 2)[None]]
        )
        valid = torch.rand(count, STEPS, generator=generator) > 0.1
        preds.append({
            "boxes": pred_boxes,
            "scores": torch.rand(count + 1, generator=generator),
            "labels": torch.ones(count + 1, dtype=torch.int64),
            "trajectory": pred_trajectory,
            "yaw": torch.cat([yaw, torch.zeros(1)]).unsqueeze(1).expand(-1, STEPS),
            "scale": torch.full((count + 1, STEPS, 2), 0.5),
            "frame_id": f"scene/{index}",
        })
        targets.append({"boxes": boxes, "labels": torch.ones(count, dtype=torch.int64), "trajectory": gt_trajectory,
                        "valid": valid, "yaw": yaw.unsqueeze(1).expand(-1, STEPS)})
    return preds, targets


def make_metrics():
    return {
        "ap": BEVAveragePrecision(iou_threshold=0.5),
        "forecast": ForecastL2AtRecall(recall=0.6),
        "calibration": TrajectoryCalibration(time_steps=STEPS, num_bins=8),
    }


def single_process_results():
    preds, targets = make_frames()
    results = {}
    for name, metric in make_metrics().items():
        metric.update(preds, targets)
        results[name] = metric.compute()
    return results


def worker(rank: int, port: int, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    try:
        preds, targets = make_frames()
        results = {}
        # Scenario 1: rank 0 gets every frame; rank 1 none (AP and calibration never updated, forecast
        # updated with an empty batch).
        for name, metric in make_metrics().items():
            if rank == 0:
                metric.update(preds, targets)
            elif name == "forecast":
                metric.update([], [])
            results[f"alone/{name}"] = metric.compute()
        # Scenario 2: frames split over the ranks, and rank 1 pads with a repeat of frame 0, as
        # DistributedSampler does; the frame id makes it count once.
        mine = list(range(rank, NUM_FRAMES, 2)) + ([0] if rank == 1 else [])
        for name, metric in make_metrics().items():
            for index in mine:
                metric.update([preds[index]], [targets[index]])
            results[f"split/{name}"] = metric.compute()
        torch.save(results, f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_two_gloo_ranks_match_one_process(tmp_path):
    mp.spawn(worker, args=(free_port(), str(tmp_path)), nprocs=2, join=True)
    reference = single_process_results()
    assert 0.0 < reference["ap"]["AP/vehicle"].item() < 1.0
    for rank in (0, 1):
        results = torch.load(tmp_path / f"rank{rank}.pt")
        for scenario in ("alone", "split"):
            for name, expected in reference.items():
                got = results[f"{scenario}/{name}"]
                assert set(got) == set(expected)
                for key, value in expected.items():
                    assert torch.allclose(got[key].double(), value.double(), equal_nan=True, atol=1e-12), (
                        rank, scenario, name, key
                    )
