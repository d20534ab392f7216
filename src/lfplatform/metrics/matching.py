"""Per-frame greedy matching of detections to ground truth, and the torchmetrics base class built on it.

Every metric here matches inside ``update()``, frame by frame, and stores only per-detection rows (score,
true-positive flag, class, errors) plus per-frame ground-truth counts as list states reduced with ``"cat"``.
Gathering those rows across DDP ranks is therefore exact: ``compute()`` sees the same rows as one process would.

Frame ids: a frame may carry ``"frame_id"`` (non-negative int or str). When the same frame id arrives more than
once (DistributedSampler pads the last batch by repeating samples), only one copy counts. Frames without an id are
always counted.
"""

from __future__ import annotations

import hashlib
from abc import abstractmethod
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torchmetrics import Metric

from lfplatform.geometry.iou import bev_iou
from lfplatform.metrics.roi import RegionOfInterest

DEFAULT_IOU_THRESHOLDS: dict[str, float] = {"vehicle": 0.7, "pedestrian": 0.5, "bicycle": 0.5}

# A frame's copy id is rank * 2**40 + the rank's running frame count: unique over ranks, ordered, int64-safe.
_COPY_ID_RANK_STRIDE = 1 << 40


class MetricInputError(ValueError):
    """Predictions, targets or metric options that do not follow the documented format."""


DIFFICULTY_LEVELS: dict[str, int] = {"LEVEL_1": 6, "LEVEL_2": 1}
"""Waymo's difficulty levels as the fewest LiDAR points in the box at t = 0: LEVEL_1 more than 5, LEVEL_2 at least 1."""


def resolve_classes(classes: Sequence[str] | Mapping[str, int]) -> dict[str, int]:
    """Class name -> label id.

    A sequence maps by position: ``classes[0]`` -> label 1, ``classes[1]`` -> label 2, ... (label 0 is background).
    For ("vehicle", "pedestrian", "bicycle") this equals the global ids of ``lfplatform.data.structures``; for a
    subset of those, pass a mapping such as ``{"pedestrian": CLASS_IDS["pedestrian"]}`` instead.
    """
    if isinstance(classes, str):
        raise MetricInputError(f"classes must be a sequence of names or a name->id dict, got the string {classes!r}")
    if isinstance(classes, Mapping):
        mapping = {str(name): int(label) for name, label in classes.items()}
    else:
        mapping = {str(name): position + 1 for position, name in enumerate(classes)}
    if not mapping:
        raise MetricInputError("classes is empty; pass at least one class name, e.g. ('vehicle',)")
    if len(set(mapping.values())) != len(mapping):
        raise MetricInputError(f"class label ids must be distinct, got {mapping}")
    if any(label <= 0 for label in mapping.values()):
        raise MetricInputError(f"class label ids must be >= 1 (0 is background), got {mapping}")
    return mapping


def resolve_per_class(
    value: float | Mapping[str, float] | None, class_ids: Mapping[str, int], defaults: Mapping[str, float], what: str
) -> dict[str, float]:
    """A per-class option from a float (all classes), a name->value dict, or None (the paper's defaults)."""
    if value is None:
        missing = [name for name in class_ids if name not in defaults]
        if missing:
            raise MetricInputError(f"no default {what} for classes {missing}; pass {what} as a float or a dict")
        resolved = {name: float(defaults[name]) for name in class_ids}
    elif isinstance(value, Mapping):
        missing = [name for name in class_ids if name not in value]
        if missing:
            raise MetricInputError(f"{what} dict lacks classes {missing}; give a value for every evaluated class")
        resolved = {name: float(value[name]) for name in class_ids}
    else:
        resolved = {name: float(value) for name in class_ids}
    for name, number in resolved.items():
        if not 0.0 < number <= 1.0:
            raise MetricInputError(f"{what} for {name!r} must be in (0, 1], got {number}")
    return resolved


def resolve_roi(roi: RegionOfInterest | str | Mapping[str, Any] | None) -> RegionOfInterest | None:
    """None (no RoI), a RegionOfInterest, or anything :meth:`RegionOfInterest.from_config` accepts."""
    return None if roi is None else RegionOfInterest.from_config(roi)


def frame_key(frame_id: Any) -> int:
    """A stable non-negative int64 key for a frame id (int as is, str by a process-independent hash)."""
    if isinstance(frame_id, torch.Tensor):
        if frame_id.numel() != 1:
            raise MetricInputError(f"frame_id tensor must hold one value, got shape {tuple(frame_id.shape)}")
        frame_id = frame_id.item()
    if isinstance(frame_id, (str, bytes)):
        data = frame_id.encode() if isinstance(frame_id, str) else frame_id
        return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 1
    if isinstance(frame_id, (int, np.integer)) and not isinstance(frame_id, bool):
        if frame_id < 0 or frame_id >= 1 << 63:
            raise MetricInputError(f"integer frame_id must be in [0, 2**63), got {frame_id}")
        return int(frame_id)
    raise MetricInputError(f"frame_id must be a non-negative int or a str, got {type(frame_id).__name__}")


def greedy_match(
    iou: torch.Tensor,
    scores: torch.Tensor,
    pred_class: torch.Tensor,
    gt_class: torch.Tensor,
    thresholds: torch.Tensor,
) -> torch.Tensor:
    """Greedy assignment of one frame's detections to its ground truth.

    Detections are visited by descending score (stable for ties); each takes the still unmatched ground truth of
    its own class with the highest IoU, if that IoU >= the class threshold. Each ground truth is matched at most
    once, so a duplicate detection of a matched object is a false positive.

    Args:
        iou: (N, M) BEV IoU of detections with ground truth.
        scores: (N,) detection confidences.
        pred_class: (N,) class index of each detection.
        gt_class: (M,) class index of each ground truth.
        thresholds: (C,) IoU threshold per class index.

    Returns:
        (N,) int64 index of the matched ground truth, -1 for false positives.
    """
    n, m = iou.shape
    matched = np.full(n, -1, dtype=np.int64)
    if n == 0 or m == 0:
        return torch.from_numpy(matched)
    iou_np = iou.detach().to("cpu", torch.float64).numpy()
    pred_np = pred_class.detach().cpu().numpy()
    needed = thresholds.detach().to("cpu", torch.float64).numpy()[pred_np]
    eligible = (pred_np[:, None] == gt_class.detach().cpu().numpy()[None, :]) & (iou_np >= needed[:, None])
    candidate_iou = np.where(eligible, iou_np, -1.0)
    order = np.argsort(-scores.detach().to("cpu", torch.float64).numpy(), kind="stable")
    order = order[eligible[order].any(axis=1)]
    taken = np.zeros(m, dtype=bool)
    # Greedy assignment is sequential by definition; the loop runs only over detections with a candidate.
    for index in order:
        row = np.where(taken, -1.0, candidate_iou[index])
        best = int(row.argmax())
        if row[best] >= 0.0:
            matched[index] = best
            taken[best] = True
    return torch.from_numpy(matched)


def _distributed_rank() -> int:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank()
    return 0


def _as_tensor(frame: Mapping[str, Any], key: str, where: str) -> torch.Tensor:
    if key not in frame:
        raise MetricInputError(f"{where} lacks {key!r}; each frame dict needs keys documented by the metric")
    value = frame[key]
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise MetricInputError(f"{where}[{key!r}] must be a tensor or numpy array, got {type(value).__name__}")
    return value.detach().cpu()


class FrameMatchedMetric(Metric):
    """Base of the detection metrics: filtering by class and RoI, greedy matching, exact DDP states.

    Frames are matched on the CPU (greedy assignment is sequential); the rows then move to the metric's device.
    Subclasses declare ``detection_fields`` (name -> (trailing shape, dtype)) and implement
    :meth:`_detection_rows`, returning those fields for every kept detection of a frame; ``det_copy`` (the frame's
    copy id) is added here. Frame-level states: ``frame_key``, ``frame_copy`` (F,) int64 and ``frame_gt_count``
    (F, C) int64 ground truths per class inside the RoI.

    Difficulty levels (Waymo's convention): with ``min_points`` set, targets carry "num_points" (M,) (LiDAR points
    in the box at t = 0) and ground truths with fewer points are *ignored*: they are matched like any other, but a
    detection matched to one is dropped (neither true nor false positive) and they are not counted. LEVEL_1 is
    ``min_points=6`` (more than 5 points), LEVEL_2 ``min_points=1`` (:data:`DIFFICULTY_LEVELS`).

    Every state is a list reduced by ``"cat"``. A rank that saw no frames may call ``update([], [])``; even without
    it the states are padded with correctly shaped empty tensors before syncing, so gloo never sees a missing or
    mis-shaped state.
    """

    full_state_update = False
    is_differentiable = False

    pred_keys: tuple[str, ...] = ()
    target_keys: tuple[str, ...] = ()

    def __init__(
        self,
        classes: Sequence[str] | Mapping[str, int],
        iou_thresholds: Mapping[str, float],
        roi: RegionOfInterest | str | Mapping[str, Any] | None,
        detection_fields: Mapping[str, tuple[tuple[int, ...], torch.dtype]],
        min_points: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if min_points is not None and (isinstance(min_points, bool) or int(min_points) < 0):
            raise MetricInputError(f"min_points must be a point count >= 0 or None, got {min_points!r}")
        self.min_points = None if min_points is None else int(min_points)
        self.class_ids = resolve_classes(classes)
        self.class_names = list(self.class_ids)
        self.iou_thresholds = {name: float(iou_thresholds[name]) for name in self.class_names}
        self.roi = resolve_roi(roi)
        max_label = max(self.class_ids.values())
        label_to_index = torch.full((max_label + 1,), -1, dtype=torch.int64)
        for index, name in enumerate(self.class_names):
            label_to_index[self.class_ids[name]] = index
        self._label_to_index = label_to_index
        self._threshold_per_index = torch.tensor([self.iou_thresholds[name] for name in self.class_names])
        self._state_specs: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
            "frame_key": ((), torch.int64),
            "frame_copy": ((), torch.int64),
            "frame_gt_count": ((len(self.class_names),), torch.int64),
            "det_copy": ((), torch.int64),
        }
        for name, spec in detection_fields.items():
            self._state_specs[f"det_{name}"] = (tuple(spec[0]), spec[1])
        for name in self._state_specs:
            self.add_state(name, default=[], dist_reduce_fx="cat")
        self._frames_seen = 0

    # ----------------------------------------------------------------------------------------------- hooks
    def _check_frame(self, pred: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], where: str) -> None:
        """Subclass shape checks of the extra keys; ``where`` names the frame ("frame 3") for error messages."""

    @abstractmethod
    def _detection_rows(
        self,
        pred: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        pred_class: torch.Tensor,
        matched: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Per-detection rows of the subclass fields for one frame.

        Args:
            pred: the frame's kept detections, every tensor indexed to (N, ...).
            target: the frame's kept ground truth, every tensor indexed to (M, ...).
            pred_class: (N,) class index of each detection.
            matched: (N,) index into the kept ground truth, -1 for false positives.
        """

    # ---------------------------------------------------------------------------------------------- update
    def _empty(self, name: str) -> torch.Tensor:
        shape, dtype = self._state_specs[name]
        float_dtype = self.dtype if dtype.is_floating_point else dtype
        return torch.zeros((0, *shape), dtype=float_dtype, device=self.device)

    def _class_index(self, labels: torch.Tensor) -> torch.Tensor:
        """(K,) label ids -> (K,) class index, -1 for labels that are not evaluated."""
        labels = labels.to("cpu", torch.int64)
        inside = (labels >= 0) & (labels < self._label_to_index.shape[0])
        return torch.where(inside, self._label_to_index[labels.clamp(0, self._label_to_index.shape[0] - 1)], -1)

    def _load_frame(self, frame: Mapping[str, Any], keys: tuple[str, ...], where: str) -> dict[str, torch.Tensor]:
        if not isinstance(frame, Mapping):
            raise MetricInputError(f"{where} must be a dict of tensors, got {type(frame).__name__}")
        loaded = {key: _as_tensor(frame, key, where) for key in keys}
        boxes = loaded["boxes"]
        if boxes.ndim != 2 or boxes.shape[1] != 5:
            raise MetricInputError(
                f"{where}['boxes'] must be (N, 5) (x, y, l, w, yaw), got {tuple(boxes.shape)}; "
                "from (x, y, z, l, w, h, yaw) rows take boxes[:, [0, 1, 3, 4, 6]]"
            )
        count = boxes.shape[0]
        for key, value in loaded.items():
            if value.ndim == 0 or value.shape[0] != count:
                raise MetricInputError(
                    f"{where}[{key!r}] has shape {tuple(value.shape)} but there are {count} boxes; "
                    "every per-object tensor needs the object count as its first dimension"
                )
        return loaded

    def update(self, preds: Sequence[Mapping[str, Any]], targets: Sequence[Mapping[str, Any]]) -> None:
        """Match one batch of frames.

        Args:
            preds: one dict per frame: boxes (N, 5) (x, y, l, w, yaw), scores (N,), labels (N,) label ids, plus
                the metric's extra keys; optional "frame_id".
            targets: one dict per frame: boxes (M, 5), labels (M,), plus the metric's extra keys; optional
                "frame_id" (used when preds lack it).
        """
        if isinstance(preds, Mapping) or isinstance(targets, Mapping):
            raise MetricInputError("preds and targets must be lists with one dict per frame; wrap a single frame in [ ]")
        if len(preds) != len(targets):
            raise MetricInputError(f"got {len(preds)} prediction frames but {len(targets)} target frames")
        rank = _distributed_rank()
        rows: dict[str, list[torch.Tensor]] = {name: [] for name in self._state_specs}
        num_classes = len(self.class_names)
        for position, (pred_frame, target_frame) in enumerate(zip(preds, targets)):
            where_pred, where_target = f"preds[{position}]", f"targets[{position}]"
            pred = self._load_frame(pred_frame, ("boxes", "scores", "labels", *self.pred_keys), where_pred)
            level_keys = ("num_points",) if self.min_points is not None else ()
            target = self._load_frame(target_frame, ("boxes", "labels", *self.target_keys, *level_keys), where_target)
            if pred["scores"].ndim != 1 or not bool(torch.isfinite(pred["scores"]).all()):
                raise MetricInputError(f"{where_pred}['scores'] must be (N,) finite confidences")
            self._check_frame(pred, target, f"frame {position}")

            copy = rank * _COPY_ID_RANK_STRIDE + self._frames_seen
            self._frames_seen += 1
            frame_id = pred_frame.get("frame_id", target_frame.get("frame_id"))
            key = -1 - copy if frame_id is None else frame_key(frame_id)

            pred_class = self._class_index(pred["labels"])
            gt_class = self._class_index(target["labels"])
            keep_pred = pred_class >= 0
            keep_gt = gt_class >= 0
            if self.roi is not None:
                keep_pred &= self.roi.contains(pred["boxes"][:, :2])
                keep_gt &= self.roi.contains(target["boxes"][:, :2])
            pred = {name: value[keep_pred] for name, value in pred.items()}
            target = {name: value[keep_gt] for name, value in target.items()}
            pred_class, gt_class = pred_class[keep_pred], gt_class[keep_gt]

            iou = bev_iou(pred["boxes"].double(), target["boxes"].double())
            matched = greedy_match(iou, pred["scores"], pred_class, gt_class, self._threshold_per_index)
            if self.min_points is not None:
                ignored = target["num_points"].to(torch.int64) < self.min_points  # (M,)
                drop = (matched >= 0) & ignored[matched.clamp_min(0)] if ignored.numel() else matched < -1
                pred = {name: value[~drop] for name, value in pred.items()}
                pred_class, matched = pred_class[~drop], matched[~drop]
                gt_class = torch.where(ignored, torch.full_like(gt_class, num_classes), gt_class)

            rows["frame_key"].append(torch.tensor([key], dtype=torch.int64))
            rows["frame_copy"].append(torch.tensor([copy], dtype=torch.int64))
            rows["frame_gt_count"].append(torch.bincount(gt_class, minlength=num_classes + 1)[:num_classes].unsqueeze(0))
            rows["det_copy"].append(torch.full((pred_class.shape[0],), copy, dtype=torch.int64))
            for name, value in self._detection_rows(pred, target, pred_class, matched).items():
                rows[f"det_{name}"].append(value)

        for name, pieces in rows.items():
            piece = torch.cat(pieces) if pieces else self._empty(name)
            expected_shape, dtype = self._state_specs[name]
            if tuple(piece.shape[1:]) != expected_shape:
                raise MetricInputError(f"state {name} got rows of shape {tuple(piece.shape)}, expected (K, {expected_shape})")
            target_dtype = self.dtype if dtype.is_floating_point else dtype
            getattr(self, name).append(piece.detach().to(device=self.device, dtype=target_dtype))

    # --------------------------------------------------------------------------------------------- compute
    def _sync_dist(self, dist_sync_fn: Any = None, process_group: Any = None) -> None:
        for name in self._state_specs:
            state = getattr(self, name)
            if isinstance(state, list) and not state:
                state.append(self._empty(name))
        super()._sync_dist(dist_sync_fn, process_group=process_group)

    def _gathered(self, name: str) -> torch.Tensor:
        state = getattr(self, name)
        if isinstance(state, torch.Tensor):
            return state
        return torch.cat(state) if state else self._empty(name)

    def deduplicated_states(self) -> dict[str, torch.Tensor]:
        """All states concatenated, keeping one copy (the lowest copy id) of every frame id seen more than once.

        Returns:
            frame_* tensors (F', ...) and det_* tensors (D', ...) of the kept frames.
        """
        states = {name: self._gathered(name) for name in self._state_specs}
        keys, copies = states["frame_key"], states["frame_copy"]
        if keys.numel() == 0:
            return states
        unique_keys, inverse = torch.unique(keys, return_inverse=True)
        first_copy = torch.full((unique_keys.shape[0],), torch.iinfo(torch.int64).max, dtype=torch.int64, device=keys.device)
        first_copy = first_copy.scatter_reduce(0, inverse, copies, reduce="amin")
        keep_frame = copies == first_copy[inverse]
        keep_detection = torch.isin(states["det_copy"], copies[keep_frame])
        return {
            name: value[keep_frame] if name.startswith("frame_") else value[keep_detection]
            for name, value in states.items()
        }

    def reset(self) -> None:
        super().reset()
        self._frames_seen = 0


__all__ = [
    "DEFAULT_IOU_THRESHOLDS",
    "DIFFICULTY_LEVELS",
    "FrameMatchedMetric",
    "MetricInputError",
    "frame_key",
    "greedy_match",
    "resolve_classes",
    "resolve_per_class",
    "resolve_roi",
]
