"""Sensor poses from a tree of transforms, as a ROS 2 bag records them.

A typical bag has ``odom -> base_link`` on ``/tf`` (or as ``nav_msgs/Odometry``) and ``base_link -> velodyne`` on
``/tf_static``. The pose of the point-cloud frame at a sweep's stamp is the chain from the root of its tree down
to it, each link evaluated at that stamp: a static link (``/tf_static``, latched: valid at every time, the last
message of a link wins) is constant, a dynamic link is interpolated between its two nearest transforms
(linear translation, slerp rotation; an exact stamp is used as is) and gives no pose outside its time span.

Transforms are duck-typed: ``stamp_ns``, ``parent``, ``child``, ``translation`` (x, y, z) and ``rotation``
(x, y, z, w quaternion).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lfplatform.geometry.rotations import pose_matrices, slerp

ErrorFactory = Callable[[str], Exception]


@dataclass
class ChainPoses:
    """Poses of one frame at a set of stamps.

    Attributes:
        poses: (S, 4, 4) float64 frame -> root of its tree.
        found: (S,) bool every dynamic link of the chain covers the stamp.
        chain: frames from the root down to the frame.
        span_ns: (first, last) stamp covered by every dynamic link (None: the chain is static).
    """

    poses: np.ndarray
    found: np.ndarray
    chain: list[str]
    span_ns: tuple[int, int] | None


def interpolate(transforms: Sequence[Any], stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One link at each stamp: exact match or interpolation. (S,) int64 ns -> ((S, 4, 4), (S,) bool found)."""
    times = np.array([t.stamp_ns for t in transforms], dtype=np.int64)
    translations = np.array([t.translation for t in transforms], dtype=np.float64)
    quaternions = np.array([t.rotation for t in transforms], dtype=np.float64)
    order = np.argsort(times, kind="stable")
    times, translations, quaternions = times[order], translations[order], quaternions[order]
    matrices = np.zeros((len(stamps), 4, 4), dtype=np.float64)
    upper = np.searchsorted(times, stamps, side="left")
    exact = (upper < len(times)) & (times[np.minimum(upper, len(times) - 1)] == stamps)
    inside = ~exact & (upper > 0) & (upper < len(times))
    if exact.any():
        index = upper[exact]
        matrices[exact] = pose_matrices(translations[index], quaternions[index])
    if inside.any():
        hi = upper[inside]
        lo = hi - 1
        fraction = (stamps[inside] - times[lo]).astype(np.float64) / (times[hi] - times[lo]).astype(np.float64)
        translation = translations[lo] + fraction[:, None] * (translations[hi] - translations[lo])
        matrices[inside] = pose_matrices(translation, slerp(quaternions[lo], quaternions[hi], fraction))
    return matrices, exact | inside


def _checked_link(error: ErrorFactory, child: str, transforms: list[Any], static: bool) -> list[Any]:
    """The link's transforms, one per stamp (static: the last one), after checking their rotations."""
    quaternions = np.array([t.rotation for t in transforms], dtype=np.float64)
    if not (np.isfinite(quaternions).all() and (np.linalg.norm(quaternions, axis=1) > 1e-9).all()):
        raise error(f"a transform of frame '{child}' has a zero or non-finite rotation quaternion")
    if static:
        return [transforms[-1]]
    by_stamp: dict[int, Any] = {}
    for transform in transforms:
        previous = by_stamp.setdefault(transform.stamp_ns, transform)
        if (previous.translation, previous.rotation) != (transform.translation, transform.rotation):
            raise error(f"two different transforms of frame '{child}' at {transform.stamp_ns} ns; remove the duplicate")
    return list(by_stamp.values())


def chain_poses(error: ErrorFactory, dynamic: Sequence[Any], static: Sequence[Any], frame: str,
                stamps: np.ndarray) -> ChainPoses:
    """Poses of ``frame`` relative to the root of its transform tree at ``stamps`` ((S,) int64 ns).

    Args:
        error: makes the exception for a one-line message (the file and topic are the caller's).
        dynamic: stamped transforms (``/tf``, odometry), interpolated.
        static: latched transforms (``/tf_static``), constant.
    """
    if not dynamic and not static:
        raise error("pose topic has no transforms; the log needs sensor poses")
    links: dict[str, tuple[bool, list[Any]]] = {}
    for is_static, transforms in ((True, static), (False, dynamic)):
        for transform in transforms:
            kind, items = links.setdefault(transform.child, (is_static, []))
            if kind != is_static:
                raise error(f"frame '{transform.child}' has both static and dynamic transforms; poses are ambiguous")
            items.append(transform)
    if frame not in links:
        children = ", ".join(sorted(links))
        raise error(
            f"no transform with child frame '{frame}' (the point cloud frame), directly or through a chain of "
            f"/tf and /tf_static; child frames present: {children}"
        )
    chain, poses = [frame], np.tile(np.eye(4), (len(stamps), 1, 1))
    found = np.ones(len(stamps), dtype=bool)
    first, last = None, None
    while chain[-1] in links:
        child = chain[-1]
        is_static, transforms = links[child]
        parents = sorted({t.parent for t in transforms})
        if len(parents) > 1:
            raise error(f"frame '{child}' has several parents ({', '.join(parents)}); poses are ambiguous")
        if parents[0] in chain:
            raise error(f"the transforms form a cycle through frame '{parents[0]}'; fix the frame ids")
        transforms = _checked_link(error, child, transforms, is_static)
        if is_static:
            t = transforms[0]
            link = np.broadcast_to(pose_matrices(np.array([t.translation], float), np.array([t.rotation], float)),
                                   poses.shape)
        else:
            link, covered = interpolate(transforms, stamps)
            found &= covered
            times = [t.stamp_ns for t in transforms]
            first = min(times) if first is None else max(first, min(times))
            last = max(times) if last is None else min(last, max(times))
        poses = link @ poses  # parent <- child, applied after the part of the chain below
        chain.append(parents[0])
    span = None if first is None else (int(first), int(last))
    return ChainPoses(poses=poses, found=found, chain=chain[::-1], span_ns=span)
