"""Prediction heads (paper Sec. III-B; registry ``HEAD``, config group ``head/``).

Per pixel the head predicts class logits and one class-agnostic box trajectory: log dims (l, w), and for
t = 0..T displacements (d^x_t, d^y_t), rotations (cos 2 omega_t, sin 2 omega_t) and log-scales (s^x_t, s^y_t).

The regression is shared across classes because a pixel lies on at most one object, whose class the
classifier decides; per-class regression would multiply the outputs by the class count and leave the rare
classes (bicycles) with a fraction of the regression signal, while the decoder only ever reads the outputs of
the predicted class anyway.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from lfplatform.errors import finite_real
from lfplatform.model.blocks import ConvBNReLU, NetworkInputError, require_positive_int
from lfplatform.model.outputs import HeadOutput
from lfplatform.registry import HEAD

# Regression channel layout: log_dims (2), displacement (T+1, 2), rotation (T+1, 2), log-scale (T+1, 2).
_PER_STEP_OUTPUTS = 3 * 2
ROTATION_INITS = ("azimuth", "zero")
MOTION_BRANCHES = ("shared", "separate")


class PredictionHead(nn.Module):
    """Classification branch and class-agnostic regression branch (and, with ``motion_branch="separate"``, a
    forecast branch), each 3x3 conv-BN-ReLU then 1x1 conv.

    Args:
        in_channels: F, backbone channels.
        num_time_steps: T+1, the current step plus T future steps.
        hidden_channels: kernels of each branch's 3x3 convolution.
        prior_probability: initial softmax probability of every foreground class (RetinaNet's pi), so that
            the background-dominated loss does not swamp early training.
        initial_dims: (length, width) in metres the dims output starts at (a typical passenger car).
        initial_scale: Laplace scale b in metres the log-scales start at.
        rotation_init: what the t = 0 rotation output (cos 2 omega_0, sin 2 omega_0) starts at (the later steps'
            increments start at (1, 0), no turn). ``azimuth``: (1, 0), every box along its point's ray. ``zero``:
            (0, 0), so each pixel's heading starts wherever its small random weights point. The corner loss peaks
            at 90 degrees of heading error (boxes are symmetric under a half turn), so with ``azimuth`` the pixels
            of a car seen side-on start on that peak (see :mod:`lfplatform.losses.heading`).
        initial_offset: metres the t = 0 centre offset starts at along the point's ray (d^x_0; d^y_0 starts at
            0): a box's centre lies behind the surface its points are on, so 0 puts every centre on its point.
        motion_scale: metres of each forecast step's displacement (d_t, t >= 1) per unit of the network's
            output. The increments are metres per step (up to several for a moving car) while the other outputs
            are of order one; a scale > 1 lets the last layer reach them with proportionally smaller weights.
        motion_branch: where the forecast outputs (d_t, rotation and log-scales of t >= 1) come from. ``shared``
            (the paper's): the regression branch, one hidden layer for the box and its future. ``separate``: a
            third branch of the same shape, so that the motion's gradient reaches the box's outputs only
            through the backbone (docs/results.md, "The 600-step fit").
        motion_state: one more output of the forecasts' branch (the regression branch, or the motion branch
            with ``separate``), ``moving_logit``: the logit that the pixel's object moves within the horizon,
            trained by ``model.loss.motion_state_weight`` (:mod:`lfplatform.losses.motion_state`; not in the
            paper). It starts near probability 0.5, like the other small-weight outputs.

    forward: features (B, F, H, W) -> HeadOutput with C = len(classes).
    """

    classes: tuple[str, ...] = ()

    def __init__(
        self,
        in_channels: int,
        num_time_steps: int,
        hidden_channels: int = 64,
        prior_probability: float = 0.01,
        initial_dims: Sequence[float] = (4.5, 1.9),
        initial_scale: float = 1.0,
        rotation_init: str = "azimuth",
        initial_offset: float = 0.0,
        motion_scale: float = 1.0,
        motion_branch: str = "shared",
        motion_state: bool = False,
    ) -> None:
        super().__init__()
        name = type(self).__name__
        if len(self.classes) < 2 or self.classes[0] != "background":
            raise NetworkInputError(f"{name}: classes must start with 'background' and name >= 1 object class")
        require_positive_int(in_channels, "in_channels", name)
        self.num_time_steps = require_positive_int(num_time_steps, "num_time_steps", name)
        require_positive_int(hidden_channels, "hidden_channels", name)
        num_foreground = len(self.classes) - 1
        if not 0.0 < prior_probability < 1.0 / num_foreground:
            raise NetworkInputError(
                f"{name}: prior_probability must lie in (0, {1.0 / num_foreground:g}), got {prior_probability!r}"
            )
        initial_dims = tuple(float(d) for d in initial_dims)
        if len(initial_dims) != 2 or min(initial_dims) <= 0 or initial_scale <= 0:
            raise NetworkInputError(
                f"{name}: initial_dims must be two positive metres (length, width) and initial_scale positive"
            )
        if not finite_real(initial_offset) >= 0:
            raise NetworkInputError(f"{name}: initial_offset must be a finite number of metres >= 0, got {initial_offset!r}")
        if not finite_real(motion_scale) > 0:
            raise NetworkInputError(f"{name}: motion_scale must be a finite number of metres > 0, got {motion_scale!r}")
        self.motion_scale = float(motion_scale)
        if rotation_init not in ROTATION_INITS:
            raise NetworkInputError(
                f"{name}: rotation_init must be one of {', '.join(ROTATION_INITS)}, got {rotation_init!r}"
            )
        self.class_branch = nn.Sequential(
            ConvBNReLU(in_channels, hidden_channels), nn.Conv2d(hidden_channels, len(self.classes), 1)
        )
        if motion_branch not in MOTION_BRANCHES:
            raise NetworkInputError(
                f"{name}: motion_branch must be one of {', '.join(MOTION_BRANCHES)}, got {motion_branch!r}"
            )
        if not isinstance(motion_state, bool):
            raise NetworkInputError(f"{name}: motion_state must be true or false, got {motion_state!r}")
        if motion_state and num_time_steps < 2:
            raise NetworkInputError(f"{name}: motion_state needs forecast steps (num_time_steps >= 2)")
        self.motion_state = motion_state
        separate = motion_branch == "separate" and num_time_steps > 1
        box_steps = 1 if separate else num_time_steps
        self.regression_branch = nn.Sequential(
            ConvBNReLU(in_channels, hidden_channels),
            nn.Conv2d(hidden_channels, 2 + _PER_STEP_OUTPUTS * box_steps + int(motion_state and not separate), 1),
        )
        self.motion_branch = None
        if separate:
            self.motion_branch = nn.Sequential(
                ConvBNReLU(in_channels, hidden_channels),
                nn.Conv2d(hidden_channels, _PER_STEP_OUTPUTS * (num_time_steps - 1) + int(motion_state), 1),
            )
        self._initialise(prior_probability, initial_dims, initial_scale, rotation_init, float(initial_offset))

    def _initialise(
        self, prior_probability: float, initial_dims: tuple[float, float], initial_scale: float, rotation_init: str,
        initial_offset: float,
    ) -> None:
        classifier, regressor = self.class_branch[-1], self.regression_branch[-1]
        # the layers with per-step rows (displacement, rotation, log-scale): those rows and the first one's step t
        state_row = int(self.motion_state)
        if self.motion_branch is None:
            step_layers = [(regressor, slice(2, regressor.out_channels - state_row), 0)]
        else:
            motion = self.motion_branch[-1]
            step_layers = [(regressor, slice(2, None), 0), (motion, slice(0, motion.out_channels - state_row), 1)]
        for layer in (classifier, *(layer for layer, _, _ in step_layers)):
            nn.init.normal_(layer.weight, std=0.01)
            nn.init.zeros_(layer.bias)
        # softmax(0, b, ..., b) gives every foreground class probability pi when b = log(pi / (1 - (C-1) pi))
        num_foreground = len(self.classes) - 1
        with torch.no_grad():
            classifier.bias[1:] = math.log(prior_probability / (1.0 - num_foreground * prior_probability))
            regressor.bias[:2] = torch.log(torch.tensor(initial_dims))
            for layer, rows, first_step in step_layers:
                steps = layer.bias[rows].view(3, -1, 2)
                # the motion rows start as small in metres whatever the scale: only their learning rate changes
                motion_rows = layer.weight[rows].view(3, steps.shape[1], 2, -1)[0, max(0, 1 - first_step):]
                motion_rows /= self.motion_scale
                steps[1, :, 0] = 1.0  # (cos 2 omega, sin 2 omega) = (1, 0): no rotation w.r.t. the azimuth / last step
                steps[2] = math.log(initial_scale)
            t0 = regressor.bias[step_layers[0][1]].view(3, -1, 2)[:, 0]
            t0[0, 0] = initial_offset
            if rotation_init == "zero":
                t0[1, 0] = 0.0

    def forward(self, features: torch.Tensor) -> HeadOutput:
        b, _, h, w = features.shape
        steps = self.num_time_steps
        regression = self.regression_branch(features)
        forecast = regression if self.motion_branch is None else self.motion_branch(features)
        moving_logit = forecast[:, -1] if self.motion_state else None
        if self.motion_branch is None:
            per_step = regression[:, 2 : 2 + _PER_STEP_OUTPUTS * steps].reshape(b, 3, steps, 2, h, w)
        else:
            forecast = forecast[:, : _PER_STEP_OUTPUTS * (steps - 1)].reshape(b, 3, steps - 1, 2, h, w)
            per_step = torch.cat([regression[:, 2:].reshape(b, 3, 1, 2, h, w), forecast], dim=2)
        displacement = per_step[:, 0]
        if self.motion_scale != 1.0:
            displacement = torch.cat([displacement[:, :1], self.motion_scale * displacement[:, 1:]], dim=1)
        return HeadOutput(
            logits=self.class_branch(features),
            log_dims=regression[:, :2],
            displacement=displacement,
            rotation=per_step[:, 1],
            log_scale=per_step[:, 2],
            moving_logit=moving_logit,
        )


@HEAD.register("vehicle")
class VehicleHead(PredictionHead):
    """Vehicles only (the paper's ATG4D / nuScenes vehicle models)."""

    classes = ("background", "vehicle")


@HEAD.register("multiclass")
class MulticlassHead(PredictionHead):
    """Vehicles, pedestrians and bicycles with one network (paper Sec. IV, multi-class)."""

    classes = ("background", "vehicle", "pedestrian", "bicycle")
