"""The interface every multi-sweep fusion strategy implements (registry ``FUSION``, config group ``fusion/``)."""

from __future__ import annotations

import abc

import torch
from torch import nn

from lfplatform.data.batch import Batch
from lfplatform.data.sensor import SensorSpec
from lfplatform.model.blocks import NetworkInputError, require_positive_int
from lfplatform.model.warp import elevation_limits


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
