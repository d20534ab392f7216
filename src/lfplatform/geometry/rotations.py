"""Rotations as unit quaternions, both element orders in use: x, y, z, w (Foxglove, ROS, scipy's default) and
w, x, y, z (nuScenes, ``scalar_first=True``).

Written with numpy over K rotations at once (no per-rotation Python loop); ``tests/test_rotations.py`` checks
them against ``scipy.spatial.transform.Rotation`` / ``Slerp`` where scipy is installed (it is not a dependency).
"""

from __future__ import annotations

import numpy as np


def _scalar_last(quaternion: np.ndarray, scalar_first: bool) -> np.ndarray:
    q = np.asarray(quaternion, dtype=np.float64)
    return np.roll(q, -1, axis=-1) if scalar_first else q


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices -> (K, 4) unit quaternions x, y, z, w with w >= 0 (Shepperd's method)."""
    m = rotation
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2; dividing by the largest keeps the result well conditioned.
    squares = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], 1)
    case = np.argmax(squares, axis=1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(squares, case[:, None], 1)[:, 0], 1e-300))
    candidates = np.stack(
        [
            np.stack([(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s], 1),
            np.stack([0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s], 1),
            np.stack([(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s], 1),
            np.stack([(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s], 1),
        ],
        1,
    )  # (K, 4 cases, 4)
    quaternion = candidates[np.arange(len(m)), case]
    quaternion /= np.linalg.norm(quaternion, axis=1, keepdims=True)
    return np.where(quaternion[:, 3:] < 0, -quaternion, quaternion)


def quaternion_to_rotation(quaternion: np.ndarray, scalar_first: bool = False) -> np.ndarray:
    """(K, 4) quaternions x, y, z, w (w, x, y, z with ``scalar_first``; normalised here) -> (K, 3, 3) rotations."""
    quaternion = _scalar_last(quaternion, scalar_first)
    q = quaternion / np.linalg.norm(quaternion, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1),
        ],
        1,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, fraction: np.ndarray) -> np.ndarray:
    """(K, 4), (K, 4) x, y, z, w quaternions, (K,) fractions in [0, 1] -> (K, 4) unit quaternions on the short
    arc from q0 (fraction 0) to q1 (fraction 1)."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    nearly_equal = sin_theta < 1e-9
    safe_sin = np.where(nearly_equal, 1.0, sin_theta)
    w0 = np.where(nearly_equal, 1.0 - fraction, np.sin((1.0 - fraction) * theta) / safe_sin)
    w1 = np.where(nearly_equal, fraction, np.sin(fraction * theta) / safe_sin)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def pose_matrices(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(K, 3) translations, (K, 4) x, y, z, w quaternions -> (K, 4, 4) float64 SE(3)."""
    matrices = np.zeros((len(translation), 4, 4), dtype=np.float64)
    matrices[:, :3, :3] = quaternion_to_rotation(quaternion)
    matrices[:, :3, 3] = translation
    matrices[:, 3, 3] = 1.0
    return matrices
