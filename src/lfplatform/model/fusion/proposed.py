"""LaserFlow's multi-sweep fusion (paper Sec. III-A, Fig. 3a) and its "No Transformer Network" ablation.

Pipeline for a sample of S+1 sweeps (sweep 0 current):

1. ``encode``: feature CNN, weights shared across sweeps, run on every sweep's own range image (batched over
   B*(S+1));
2. ``transform_previous``, ``proposed`` only: the transformer CNN, weights shared across sweeps, on each *previous* sweep's features
   concatenated with its ego-motion features delta = R_theta^T [Delta^x_s, Delta^y_s] (batched over B*S);
3. ``warp_and_concatenate``: the previous sweeps' maps are warped into the current image frame
   (:func:`warp_to_current_frame`); output = concat(current features, then per previous sweep s = 1..S: warped
   features, warp mask[, range change]).

``range_change=true`` (not in the paper; the constructor defaults to false, the ``fusion/`` configs to true) adds,
per previous sweep, the ego-motion-compensated range of its point that lands on each current pixel minus the
current range there (:func:`~lfplatform.model.fusion.base.signed_range_change`: metres, clipped to +-5, 0 where
either is missing): a signed, explicit cue of how each surface moved, which the paper leaves for the backbone to
infer from the warped features.

The transformer runs on the previous sweeps only: the paper says "the extracted features from the previous
sweeps are concatenated with the corresponding ego-motion features and passed into another CNN" and that the
result is "warped ... and concatenated with the current sweep's feature map". The current sweep is already
in the target frame (its Delta is 0), so there is nothing for the transformer to undo.
"""

from __future__ import annotations

import torch

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.geometry.projection import column_to_azimuth
from lfplatform.model.blocks import NetworkInputError, require_positive_int, residual_stack
from lfplatform.model.fusion.base import SweepFusion, concatenate_sweeps, signed_range_change
from lfplatform.model.runtime import is_channels_last
from lfplatform.model.warp import transform_points
from lfplatform.registry import FUSION

EGO_MOTION_FRAMES = ("local", "global")


def ego_motion_features(
    xyz: torch.Tensor, valid: torch.Tensor, sweep_to_current: torch.Tensor, frame: str = "local"
) -> torch.Tensor:
    """Per-pixel ego-motion features of N sweeps (paper Eq. 1).

    Args:
        xyz: (N, H, W, 3) points in each sweep's own frame.
        valid: (N, H, W) bool.
        sweep_to_current: (N, 4, 4) P_0 P_s^-1; its translation is Delta_s.
        frame: ``local`` gives R_theta^T [Delta^x, Delta^y] with theta the point's azimuth on valid pixels and
            the column-centre azimuth elsewhere; ``global`` gives [Delta^x, Delta^y] on every pixel.

    Returns:
        (N, 2, H, W) in the dtype of ``xyz``.
    """
    if frame not in EGO_MOTION_FRAMES:
        raise NetworkInputError(f"ego_motion_frame must be one of {EGO_MOTION_FRAMES}, got {frame!r}")
    n, h, w, _ = xyz.shape
    delta = sweep_to_current[:, :2, 3].to(xyz.dtype)  # (N, 2)
    delta_x = delta[:, 0].view(n, 1, 1).expand(n, h, w)
    delta_y = delta[:, 1].view(n, 1, 1).expand(n, h, w)
    if frame == "global":
        return torch.stack([delta_x, delta_y], dim=1)
    column_azimuth = column_to_azimuth(torch.arange(w, device=xyz.device), w).to(xyz.dtype)
    point_azimuth = torch.atan2(xyz[..., 1], xyz[..., 0])
    azimuth = torch.where(valid.bool(), point_azimuth, column_azimuth.view(1, 1, w))
    cos, sin = torch.cos(azimuth), torch.sin(azimuth)
    return torch.stack([cos * delta_x + sin * delta_y, -sin * delta_x + cos * delta_y], dim=1)


class SweepFeatureFusion(SweepFusion):
    """Shared per-sweep feature CNN, optional shared transformer CNN, warp, concat.

    Args:
        channels: kernels of every fusion convolution (16 in the paper).
        feature_layers: residual blocks of the feature CNN.
        transformer_layers: residual blocks of the transformer CNN; 0 means no transformer.
        ego_motion_frame: ``local`` or ``global`` ego-motion features (transformer only).
        range_change: add the per-sweep range change (see the module docstring); the encoding then carries the
            sweep's own range image (input channel 0, ``range``) as its last channel.

    out_channels = channels + S * (channels + 1), or channels + S * (channels + 2) with ``range_change``.
    """

    def __init__(
        self,
        in_channels: int,
        num_sweeps: int,
        sensor: SensorSpec,
        *,
        channels: int,
        feature_layers: int,
        transformer_layers: int,
        ego_motion_frame: str,
        range_change: bool = False,
    ) -> None:
        super().__init__(in_channels, num_sweeps, sensor)
        name = type(self).__name__
        self.channels = require_positive_int(channels, "channels", name)
        require_positive_int(feature_layers, "feature_layers", name)
        if isinstance(transformer_layers, bool) or not isinstance(transformer_layers, int) or transformer_layers < 0:
            raise NetworkInputError(f"{name}: transformer_layers must be an integer >= 0, got {transformer_layers!r}")
        if ego_motion_frame not in EGO_MOTION_FRAMES:
            raise NetworkInputError(
                f"{name}: ego_motion_frame must be one of {EGO_MOTION_FRAMES}, got {ego_motion_frame!r}"
            )
        if not isinstance(range_change, bool):
            raise NetworkInputError(f"{name}: range_change must be true or false, got {range_change!r}")
        if range_change and num_sweeps < 2:
            raise NetworkInputError(
                f"{name}: range_change compares previous sweeps with the current one; it needs num_sweeps >= 2, "
                f"got {num_sweeps}"
            )
        self.ego_motion_frame = ego_motion_frame
        self.range_change = range_change
        self.feature_net = residual_stack(in_channels, channels, feature_layers)
        has_previous = num_sweeps > 1
        self.transformer = (
            residual_stack(channels + 2, channels, transformer_layers)
            if transformer_layers > 0 and has_previous
            else None
        )
        self.feature_channels = channels + int(range_change)
        self.out_channels = channels + (num_sweeps - 1) * (channels + 1 + int(range_change))

    def check_batch(self, batch: Batch) -> None:
        super().check_batch(batch)
        names = tuple(batch.channel_names)
        if self.range_change and names[:1] != ("range",):
            raise NetworkInputError(
                f"{type(self).__name__}: range_change reads the range from input channel 0, but the batch's channels "
                f"are {names}; put 'range' first or set fusion.range_change=false"
            )

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """The shared feature CNN: (N, C, H, W) -> (N, feature_channels, H, W); with ``range_change`` the last
        channel is the sweep's range image (input channel 0), which the warp compares against."""
        if is_channels_last(self.feature_net[0].conv1.weight):  # once here, not in each first convolution
            images = images.contiguous(memory_format=torch.channels_last)
        features = self.feature_net(images)
        if self.range_change:  # no cast: under bf16 autocast the ranges keep float32's centimetres
            features = torch.cat([features, images[:, :1]], dim=1)
        return features

    def transform_previous(
        self, previous: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor, sweep_to_current: torch.Tensor
    ) -> torch.Tensor:
        """The transformer CNN on previous[n] concatenated with its ego-motion features (identity without a
        transformer): (N, feature_channels, H, W) -> (N, channels, H, W). The range image that ``range_change``
        adds to the encoding is dropped: the warp takes the moved ranges from the points themselves."""
        if self.range_change:
            previous = previous[:, : self.channels]
        if self.transformer is None:
            return previous
        ego = ego_motion_features(xyz, valid, sweep_to_current, self.ego_motion_frame).to(previous.dtype)
        if is_channels_last(previous):
            ego = ego.contiguous(memory_format=torch.channels_last)
        return self.transformer(torch.cat([previous, ego], dim=1))

    def warp_and_concatenate(
        self,
        current: torch.Tensor,
        previous: torch.Tensor,
        xyz: torch.Tensor,
        valid: torch.Tensor,
        sweep_to_current: torch.Tensor,
    ) -> torch.Tensor:
        """:meth:`SweepFusion.warp_and_concatenate`; with ``range_change``, ``current`` is (B, channels + 1, H, W)
        (its range image last) and each previous sweep adds its range change after its mask:
        (B, channels + S (channels + 2), H, W)."""
        if not self.range_change:
            return super().warp_and_concatenate(current, previous, xyz, valid, sweep_to_current)
        b, _, _, w = current.shape
        current_features, current_range = current[:, : self.channels], current[:, self.channels :]
        num_previous = previous.shape[0] // b
        if num_previous == 0:
            return current_features
        with torch.no_grad(), torch.autocast(xyz.device.type, enabled=False):  # float32, as in the warp
            moved_range = torch.linalg.vector_norm(transform_points(xyz.float(), sweep_to_current.float()), dim=-1)
        carried = torch.cat([previous, moved_range.unsqueeze(1)], dim=1)  # promoted, as in encode
        warped, mask = self.warp_previous(carried, xyz, valid, sweep_to_current, w)
        warped_features, warped_range = warped[:, : self.channels], warped[:, self.channels :]
        change = signed_range_change(warped_range, mask, current_range.repeat_interleave(num_previous, dim=0))
        return concatenate_sweeps(current_features, [warped_features, mask, change], is_channels_last(previous))


@FUSION.register("proposed")
class ProposedFusion(SweepFeatureFusion):
    """The paper's fusion: feature CNN -> (+ ego-motion) transformer CNN -> warp -> concat."""

    def __init__(
        self,
        in_channels: int,
        num_sweeps: int,
        sensor: SensorSpec,
        channels: int = 16,
        feature_layers: int = 2,
        transformer_layers: int = 2,
        ego_motion_frame: str = "local",
        range_change: bool = False,
    ) -> None:
        require_positive_int(transformer_layers, "transformer_layers", type(self).__name__)
        super().__init__(
            in_channels,
            num_sweeps,
            sensor,
            channels=channels,
            feature_layers=feature_layers,
            transformer_layers=transformer_layers,
            ego_motion_frame=ego_motion_frame,
            range_change=range_change,
        )


@FUSION.register("late")
class LateFusion(SweepFeatureFusion):
    """The "No Transformer Network" ablation: feature CNN -> warp -> concat (no ego-motion features)."""

    def __init__(
        self,
        in_channels: int,
        num_sweeps: int,
        sensor: SensorSpec,
        channels: int = 16,
        feature_layers: int = 2,
        range_change: bool = False,
    ) -> None:
        super().__init__(
            in_channels,
            num_sweeps,
            sensor,
            channels=channels,
            feature_layers=feature_layers,
            transformer_layers=0,
            ego_motion_frame="local",
            range_change=range_change,
        )
