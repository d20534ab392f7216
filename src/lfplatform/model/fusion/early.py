"""The paper's "Early Fusion" ablation: render the previous sweeps' points into the current range image.

Each previous sweep s contributes three input channels in the current image frame, built from its points
x' = P_0 P_s^-1 x (nearest r' wins per pixel, see :func:`warp_to_current_frame`):

- range: the sweep's range channel scaled by r' / r, i.e. the range seen from the current pose, in the
  same units as the range channel (exact for ranges in metres or any multiple of them);
- intensity: the point's intensity channel;
- valid: 1 where a point landed;
- with ``range_change=true`` (not in the paper), the rendered range minus the current range channel, clipped to
  +-5 m and 0 where either is missing (:func:`~lfplatform.model.fusion.base.signed_range_change`): the same
  cue the sweep-feature fusions' option adds.

These are concatenated after the current sweep's C channels and fed to one small CNN; there is no per-sweep
feature extraction.
"""

from __future__ import annotations

import torch

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.blocks import NetworkInputError, require_positive_int, residual_stack
from lfplatform.model.fusion.base import Fusion, signed_range_change
from lfplatform.model.warp import transform_points, warp_to_current_frame
from lfplatform.registry import FUSION

RENDERED_CHANNELS = ("range", "intensity", "valid")


@FUSION.register("early")
class EarlyFusion(Fusion):
    """Rendered previous sweeps + current channels -> residual CNN.

    Args:
        channels: kernels of each convolution (16 in the paper) and out_channels.
        layers: residual blocks of the CNN.
        range_change: render a fourth channel per previous sweep, its range change (see the module docstring).

    Input channels of the CNN: C + 3 S, or C + 4 S with ``range_change``. Needs every sweep's raw points at once,
    so it does not support streaming (``supports_streaming`` is False): streaming inference recomputes it every
    frame.
    """

    def __init__(
        self,
        in_channels: int,
        num_sweeps: int,
        sensor: SensorSpec,
        channels: int = 16,
        layers: int = 2,
        range_change: bool = False,
    ) -> None:
        super().__init__(in_channels, num_sweeps, sensor)
        name = type(self).__name__
        self.channels = require_positive_int(channels, "channels", name)
        require_positive_int(layers, "layers", name)
        if not isinstance(range_change, bool):
            raise NetworkInputError(f"{name}: range_change must be true or false, got {range_change!r}")
        self.range_change = range_change
        per_sweep = len(RENDERED_CHANNELS) + int(range_change)
        self.network = residual_stack(in_channels + per_sweep * (num_sweeps - 1), channels, layers)
        self.out_channels = channels

    def render_previous_sweeps(self, batch: Batch) -> torch.Tensor:
        """(B, 3 S, H, W): for s = 1..S the rendered range, intensity, valid of sweep s, in that order, then its
        range change with ``range_change`` ((B, 4 S, H, W))."""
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
        rendered = [warped, mask]
        if self.range_change:
            at = names.index("range")
            current_range = batch.images[:, 0, at : at + 1].repeat_interleave(num_previous, dim=0)
            rendered.append(signed_range_change(warped[:, :1], mask, current_range))
        rendered = torch.cat(rendered, dim=1)
        return rendered.reshape(b, num_previous * rendered.shape[1], h, w)

    def forward(self, batch: Batch) -> torch.Tensor:
        """batch -> (B, channels, H, W)."""
        rendered = self.render_previous_sweeps(batch)
        return self.network(torch.cat([batch.images[:, 0], rendered], dim=1))
