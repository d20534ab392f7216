"""geometry/rotations: quaternions in both element orders, against scipy's Rotation and Slerp."""

import numpy as np
import pytest

from lfplatform.geometry.rotations import pose_matrices, quaternion_to_rotation, rotation_to_quaternion, slerp

transform = pytest.importorskip("scipy.spatial.transform", reason="scipy is the reference, not a dependency")


def _random_quaternions(count: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_conversions_match_scipy_in_both_orders():
    q = _random_quaternions(64, 0)
    reference = transform.Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(quaternion_to_rotation(q), reference, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(np.roll(q, 1, axis=1), scalar_first=True), reference, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(3.0 * q), reference, atol=1e-12)  # normalised first
    back = rotation_to_quaternion(reference)
    assert (back[:, 3] >= 0).all()
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)  # q or -q


def test_slerp_matches_scipy_on_the_short_arc():
    q0, q1 = _random_quaternions(32, 1), _random_quaternions(32, 2)
    fraction = np.random.default_rng(3).uniform(size=32)
    ours = quaternion_to_rotation(slerp(q0, q1, fraction))
    for k in range(32):
        pair = transform.Rotation.from_quat(np.stack([q0[k], q1[k]]))
        expected = transform.Slerp([0.0, 1.0], pair)([fraction[k]]).as_matrix()[0]
        np.testing.assert_allclose(ours[k], expected, atol=1e-9)
    np.testing.assert_allclose(slerp(q0, q0, fraction), q0, atol=1e-12)


def test_pose_matrices_are_rigid():
    q = _random_quaternions(5, 4)
    poses = pose_matrices(np.arange(15.0).reshape(5, 3), q)
    assert poses.shape == (5, 4, 4) and np.allclose(poses[:, 3], [0, 0, 0, 1])
    np.testing.assert_allclose(poses[:, :3, 3], np.arange(15.0).reshape(5, 3))
    np.testing.assert_allclose(poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.broadcast_to(np.eye(3), (5, 3, 3)),
                               atol=1e-12)
