"""The paper's "Early Fusion" ablation: render the previous sweeps' points into the current range image.

Each previous sweep s contributes three input channels in the current image frame, built from its points
x' = P_0 P_s^-1 x (nearest r' wins per pixel, see :func:`warp_to_current_frame`):

- range: the sweep's range channel scaled by r' / r, i.e. the range seen from the current pose, in the
  same units as the range channel (exact for ranges in metres or any multiple of them);
- intensity: the point's intensity channel;
- valid: 1 where a point landed.

These are concatenated after the current sweep's C channels and fed to one small CNN; there is no per-sweep
feature extraction.
"""

from __future__ import annotations

import torch

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.blocks import NetworkInputError, require_positive_int, residual_stack
from lfplatform.model.fusion.base import Fusion
from lfplatform.model.warp import transform_points, warp_to_current_frame
from lfplatform.registry import FUSION

RENDERED_CHANNELS = ("range", "intensity", "valid")


@FUSION.register("early")
class EarlyFusion(Fusion):
    """Rendered previous sweeps + current channels -> residual CNN.

    Args:
        channels: kernels of each convolution (16 in the paper) and out_channels.
        layers: residual blocks of the CNN.

    Input channels of the CNN: C + 3 S. Needs every sweep's raw points at once, so it does not support
    streaming (``supports_streaming`` is False): streaming inference recomputes it every frame.
    """

    def __init__(
        self,
        in_channels: int,
        num_sweeps: int,
        sensor: SensorSpec,
        channels: int = 16,
        layers: int = 2,
    ) -> None:
        super().__init__(in_channels, num_sweeps, sensor)
        name = type(self).__name__
        self.channels = require_positive_int(channels, "channels", name)
        require_positive_int(layers, "layers", name)
        self.network = residual_stack(in_channels + len(RENDERED_CHANNELS) * (num_sweeps - 1), channels, layers)
        self.out_channels = channels

    def render_previous_sweeps(self, batch: Batch) -> torch.Tensor:
        """(B, 3 S, H, W): for s = 1..S the rendered range, intensity, valid of sweep s, in that order."""
        self.check_batch(batch)
        names = tuple(batch.channel_names)
        if "range" not in names or "intensity" not in names:
            raise NetworkInputError(
                f"EarlyFusion: needs 'range' and 'intensity' input channels, batch has {names}"
            )
        b, s1, c, h, w = batch.images.shape
        num_previous = s1 - 1
        if num_previous == 0:
            return batch.images.new_zeros(b, 0, h, w)
        images = batch.images[:, 1:].reshape(b * num_previous, c, h, w)
        xyz, valid, poses = batch.previous_geometry()
        own_range = torch.linalg.vector_norm(xyz, dim=-1)
        current_range = torch.linalg.vector_norm(transform_points(xyz, poses), dim=-1)
        range_ratio = torch.where(own_range > 0, current_range / own_range.clamp_min(1e-6), 0.0)
        rendered_range = images[:, names.index("range")] * range_ratio.to(images.dtype)
        point_channels = torch.stack([rendered_range, images[:, names.index("intensity")]], dim=1)
        warped, mask = warp_to_current_frame(
            point_channels, xyz, valid, poses, self.beam_elevations, w, self.elevation_limits
        )
        return torch.cat([warped, mask], dim=1).reshape(b, num_previous * len(RENDERED_CHANNELS), h, w)

    def forward(self, batch: Batch) -> torch.Tensor:
        """batch -> (B, channels, H, W)."""
        rendered = self.render_previous_sweeps(batch)
        return self.network(torch.cat([batch.images[:, 0], rendered], dim=1))
