"""SE(3) helpers for 4x4 homogeneous matrices, working on numpy arrays and torch tensors alike.

Poses follow :mod:`lfplatform.data.structures`: ``sensor_to_world`` maps sensor-frame points to the world,
and the paper's P_0 P_s^-1 is ``relative_pose(sensor_to_world_0, sensor_to_world_s)``.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


class PoseError(ValueError):
    """A pose or point array has the wrong shape."""


def _check_matrix(transform: Array, name: str = "transform") -> None:
    if tuple(transform.shape[-2:]) != (4, 4):
        raise PoseError(f"{name} must have shape (..., 4, 4), got {tuple(transform.shape)}; pass homogeneous 4x4 matrices")


def make_se3(rotation: Array, translation: Array) -> Array:
    """Assemble (..., 4, 4) matrices from rotations (..., 3, 3) and translations (..., 3)."""
    if tuple(rotation.shape[-2:]) != (3, 3) or translation.shape[-1] != 3:
        raise PoseError(
            f"make_se3 needs rotation (..., 3, 3) and translation (..., 3), got {tuple(rotation.shape)} "
            f"and {tuple(translation.shape)}"
        )
    batch = tuple(rotation.shape[:-2])
    if isinstance(rotation, torch.Tensor):
        out = torch.zeros(batch + (4, 4), dtype=rotation.dtype, device=rotation.device)
    else:
        out = np.zeros(batch + (4, 4), dtype=np.result_type(rotation, translation))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1
    return out


def rotation_z(angle: float, dtype: np.dtype = np.float64) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians counter-clockwise about +z."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


def invert_se3(transform: Array) -> Array:
    """Exact inverse of rigid transforms (..., 4, 4): [R t; 0 1]^-1 = [R^T -R^T t; 0 1]."""
    _check_matrix(transform)
    rotation = transform[..., :3, :3]
    translation = transform[..., :3, 3]
    if isinstance(transform, torch.Tensor):
        rotation_t = rotation.transpose(-1, -2)
        new_translation = -torch.einsum("...ij,...j->...i", rotation_t, translation)
    else:
        rotation_t = np.swapaxes(rotation, -1, -2)
        new_translation = -np.einsum("...ij,...j->...i", rotation_t, translation)
    return make_se3(rotation_t, new_translation)


def compose(*transforms: Array) -> Array:
    """Matrix product ``transforms[0] @ transforms[1] @ ...``: the rightmost acts first."""
    if not transforms:
        raise PoseError("compose needs at least one transform")
    for transform in transforms:
        _check_matrix(transform)
    result = transforms[0]
    for transform in transforms[1:]:
        result = result @ transform
    return result


def relative_pose(sensor_to_world_current: Array, sensor_to_world_other: Array) -> Array:
    """The paper's P_0 P_s^-1: maps points of the other sweep's frame into the current sweep's frame."""
    return compose(invert_se3(sensor_to_world_current), sensor_to_world_other)


def transform_points(points: Array, transform: Array) -> Array:
    """Apply a (4, 4) transform to (N, 3) points (or (N, >=3): only the first three columns are used).

    Returns (N, 3) in the dtype of ``points``.
    """
    _check_matrix(transform)
    if points.ndim != 2 or points.shape[1] < 3:
        raise PoseError(f"points must have shape (N, >=3), got {tuple(points.shape)}")
    xyz = points[:, :3]
    if isinstance(points, torch.Tensor):
        matrix = torch.as_tensor(transform, dtype=xyz.dtype, device=xyz.device)
        return xyz @ matrix[:3, :3].T + matrix[:3, 3]
    matrix = np.asarray(transform)
    return (xyz @ matrix[:3, :3].T + matrix[:3, 3]).astype(points.dtype, copy=False)
