"""The contract of a multi-sweep fusion strategy (registry ``FUSION``, config group ``fusion/``).

:class:`Fusion` is what every fusion, builtin or plugin, subclasses. What the rest of lfplatform relies on:

- construction ``cls(in_channels, num_sweeps, sensor, **options)`` (:func:`~lfplatform.model.network.build_network`
  passes the config's options by name and checks them against the constructor's signature);
- the attributes ``in_channels``, ``num_sweeps``, ``sensor``, ``out_channels`` (the backbone is built for it),
  ``beam_elevations`` and ``elevation_limits`` (for warping into the current image);
- ``forward(batch) -> (B, out_channels, H, W)``;
- ``supports_streaming``: False for a fusion that must see all sweeps at once (``early``); streaming inference
  then recomputes the whole network every frame.

:class:`SweepFusion` is the base of fusions whose sweeps are encoded one by one with shared weights
(``proposed``, ``late``, plugins such as ``gated``). Its ``forward`` composes three named steps, which
streaming inference (:mod:`lfplatform.inference.streaming`) and the benchmark call one by one so that each
sweep's encoding is computed once and reused over frames:

1. :meth:`SweepFusion.encode`: one sweep's image -> its features, in its own image frame;
2. :meth:`SweepFusion.transform_previous`: previous sweeps' features + their geometry -> transformed features
   (identity by default);
3. :meth:`SweepFusion.warp_and_concatenate`: current features + transformed previous features -> the fused map.
"""

from __future__ import annotations

import abc

import torch
from torch import nn

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.blocks import NetworkInputError, require_positive_int
from lfplatform.model.runtime import is_channels_last
from lfplatform.model.warp import elevation_limits, warp_to_current_frame


class Fusion(nn.Module, abc.ABC):
    """Turns the S+1 sweeps of a :class:`Batch` into one feature map in the current sweep's image frame.

    Args:
        in_channels: C, input channels per sweep (``Batch.images.shape[2]``).
        num_sweeps: S+1, sweeps per sample including the current one (``Batch.num_sweeps``).
        sensor: the LiDAR; its beam table gives the current image's rows. The images are taken to span a full
            revolution, so the column projection uses the images' own width W.
        **options: strategy options; a subclass consumes its own and passes none on.

    Attributes:
        out_channels: F, channels of the fused map.
        beam_elevations: (H,) buffer, beam elevations in radians, row order.
        elevation_limits: (lowest, highest) elevation still assigned to a beam (:func:`~lfplatform.model.warp.elevation_limits`).
    """

    out_channels: int

    @property
    def supports_streaming(self) -> bool:
        """True when a sweep's contribution can be computed once and reused in later frames (see
        :class:`SweepFusion`); False makes streaming inference recompute the whole network every frame."""
        return False

    def __init__(self, in_channels: int, num_sweeps: int, sensor: SensorSpec, **options: object) -> None:
        super().__init__()
        name = type(self).__name__
        if options:
            raise NetworkInputError(f"{name}: unknown options {sorted(options)}; remove them from the fusion config")
        if not isinstance(sensor, SensorSpec):
            raise NetworkInputError(f"{name}: sensor must be a SensorSpec, got {type(sensor).__name__}")
        self.in_channels = require_positive_int(in_channels, "in_channels", name)
        self.num_sweeps = require_positive_int(num_sweeps, "num_sweeps", name)
        self.sensor = sensor
        self.register_buffer("beam_elevations", sensor.elevations(), persistent=False)
        # Python floats, so that the warp does not read them back from a (device) tensor on every forward
        self.elevation_limits = elevation_limits(sensor.elevations())

    def check_batch(self, batch: Batch) -> None:
        """Raise a one-line :class:`NetworkInputError` if ``batch`` does not fit this fusion."""
        name = type(self).__name__
        images = batch.images
        if images.ndim != 5:
            raise NetworkInputError(f"{name}: images must be (B, S+1, C, H, W), got shape {tuple(images.shape)}")
        b, s1, c, h, w = images.shape
        if s1 != self.num_sweeps:
            raise NetworkInputError(
                f"{name}: batch has {s1} sweeps but the network was built for num_sweeps={self.num_sweeps}; "
                "rebuild it or change the data's sweep count"
            )
        if c != self.in_channels:
            raise NetworkInputError(
                f"{name}: batch has {c} channels {tuple(batch.channel_names)} but the network was built for "
                f"in_channels={self.in_channels}; rebuild it for these channels"
            )
        if h != self.sensor.height:
            raise NetworkInputError(
                f"{name}: images have {h} rows but sensor '{self.sensor.name}' has {self.sensor.height} beams; "
                "use the sensor the data was recorded with"
            )
        expected = {
            "xyz": (b, s1, h, w, 3),
            "valid": (b, s1, h, w),
            "sweep_to_current": (b, s1, 4, 4),
        }
        for field_name, shape in expected.items():
            actual = tuple(getattr(batch, field_name).shape)
            if actual != shape:
                raise NetworkInputError(f"{name}: batch.{field_name} must have shape {shape}, got {actual}")

    @abc.abstractmethod
    def forward(self, batch: Batch) -> torch.Tensor:
        """Fused features (B, out_channels, H, W) in the current sweep's image frame."""


class SweepFusion(Fusion):
    """A fusion that encodes every sweep on its own, so that a sweep's encoding can be cached across frames.

    Subclasses implement :meth:`encode` and set ``feature_channels`` (F, channels of one sweep's encoding) and
    ``out_channels``; they may override :meth:`transform_previous` (a step that depends on the current pose)
    and :meth:`warp_and_concatenate` (how the warped sweeps are combined). ``forward`` composes the three,
    so the streaming path and the full path compute the same thing.
    """

    feature_channels: int

    @property
    def supports_streaming(self) -> bool:
        return True

    @abc.abstractmethod
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """Per-sweep features: images (N, C, H, W), each in its own image frame -> (N, F, H, W).

        Must not mix the N sweeps (in eval mode): a sweep's features are cached and reused in later frames.
        """

    def transform_previous(
        self, previous: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor, sweep_to_current: torch.Tensor
    ) -> torch.Tensor:
        """Previous sweeps' features before the warp; the identity unless a subclass transforms them.

        Args:
            previous: (N, F, H, W) encodings of N previous sweeps, each in its own image frame.
            xyz: (N, H, W, 3), valid: (N, H, W), sweep_to_current: (N, 4, 4) of the same sweeps
                (:meth:`Batch.previous_geometry`).

        Returns:
            (N, F, H, W).
        """
        return previous

    def warp_previous(
        self, previous: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor, sweep_to_current: torch.Tensor,
        width: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The previous sweeps' maps in the current image frame (:func:`warp_to_current_frame` with this fusion's
        beam table): previous (N, F, H, W) and their geometry -> warped (N, F, H, W), mask (N, 1, H, W)."""
        return warp_to_current_frame(
            previous, xyz, valid, sweep_to_current, self.beam_elevations, width, self.elevation_limits
        )

    def warp_and_concatenate(
        self,
        current: torch.Tensor,
        previous: torch.Tensor,
        xyz: torch.Tensor,
        valid: torch.Tensor,
        sweep_to_current: torch.Tensor,
    ) -> torch.Tensor:
        """Warp the previous sweeps' maps into the current image frame and concatenate them to the current one.

        Args:
            current: (B, F, H, W) current sweeps' features.
            previous: (B S, F, H, W) transformed previous sweeps' features, sample by sample, sweep 1 (newest)
                first within a sample.
            xyz: (B S, H, W, 3), valid: (B S, H, W), sweep_to_current: (B S, 4, 4) of the previous sweeps.

        Returns:
            (B, F + S (F + 1), H, W): current features, then per previous sweep s = 1..S its warped features and
            its warp mask (:func:`concatenate_sweeps`).
        """
        b, _, _, w = current.shape
        num_previous = previous.shape[0] // b
        if num_previous == 0:
            return current
        warped, mask = self.warp_previous(previous, xyz, valid, sweep_to_current, w)
        return concatenate_sweeps(current, [warped, mask], is_channels_last(previous))

    def forward(self, batch: Batch) -> torch.Tensor:
        """batch (images (B, S+1, C, H, W), ...) -> (B, out_channels, H, W): encode every sweep (one batched
        call over B (S+1) images), transform the previous ones, warp and concatenate."""
        self.check_batch(batch)
        b, s1, c, h, w = batch.images.shape
        features = self.encode(batch.images.reshape(b * s1, c, h, w))  # (B (S+1), F, H, W)
        if s1 == 1:
            return features
        current, previous = _split_current(features, b, s1)
        xyz, valid, sweep_to_current = batch.previous_geometry()
        previous = self.transform_previous(previous, xyz, valid, sweep_to_current)
        return self.warp_and_concatenate(current, previous, xyz, valid, sweep_to_current)


RANGE_CHANGE_CLIP = 5.0  # metres: a car at 12 m/s moves 4.8 m over 4 sweeps at 10 Hz; larger is an occlusion edge


def signed_range_change(moved_range: torch.Tensor, landed: torch.Tensor, current_range: torch.Tensor) -> torch.Tensor:
    """The builtin fusions' ``range_change`` channel (not in the paper): how each surface moved along its ray.
    moved_range (N, 1, H, W), the ego-motion-compensated range r' of the previous point on each current pixel;
    landed (N, 1, H, W), where a previous point landed; current_range (N, 1, H, W), 0 where empty ->
    (N, 1, H, W) r' minus the current range in metres, clipped to +-RANGE_CHANGE_CLIP, 0 where either is missing."""
    both = (landed > 0) & (current_range > 0)
    change = torch.where(both, moved_range - current_range, torch.zeros_like(moved_range))
    return change.clamp(-RANGE_CHANGE_CLIP, RANGE_CHANGE_CLIP)


def concatenate_sweeps(current: torch.Tensor, per_sweep: list[torch.Tensor], channels_last: bool) -> torch.Tensor:
    """current (B, F, H, W) and S previous sweeps' maps per_sweep[i] (B S, K_i, H, W), sample by sample, ->
    (B, F + S sum(K_i), H, W): current, then per previous sweep its maps in list order. With ``channels_last``
    (the network's maps are NHWC) the concatenation works on the NHWC view, so that no reshape silently turns a
    map back into NCHW (a copy, then another one in the next convolution)."""
    b, _, h, w = current.shape
    num_previous = per_sweep[0].shape[0] // b
    if not channels_last:
        stacked = torch.cat(per_sweep, dim=1)
        return torch.cat([current, stacked.reshape(b, num_previous * stacked.shape[1], h, w)], dim=1)
    # NHWC: (B S, H, W, K) -> (B, H, W, S K), channels ordered sweep by sweep as above
    stacked = torch.cat([m.permute(0, 2, 3, 1) for m in per_sweep], dim=-1)
    stacked = stacked.unflatten(0, (b, num_previous)).permute(0, 2, 3, 1, 4).reshape(b, h, w, -1)
    return torch.cat([current.permute(0, 2, 3, 1), stacked], dim=-1).permute(0, 3, 1, 2)


def _split_current(features: torch.Tensor, b: int, s1: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B (S+1), F, H, W) -> current (B, F, H, W), previous (B S, F, H, W); NHWC maps stay NHWC."""
    _, channels, h, w = features.shape
    current = features.unflatten(0, (b, s1))[:, 0]
    if is_channels_last(features):
        previous = features.permute(0, 2, 3, 1).unflatten(0, (b, s1))[:, 1:]
        previous = previous.reshape(b * (s1 - 1), h, w, channels).permute(0, 3, 1, 2)
    else:
        previous = features.reshape(b, s1, channels, h, w)[:, 1:].reshape(b * (s1 - 1), channels, h, w)
    return current, previous
