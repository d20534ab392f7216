"""Vectorized ray casting of one LiDAR revolution against a ground plane, oriented boxes and vertical
cylinders, in the world frame.

A revolution has H x W rays: ray (row, col) starts at ``origins[col]`` (the sensor position when column col
is captured) with unit direction ``directions[row, col]``. Moving boxes may give one pose per column, so each
ray meets every object where it is at that ray's capture time.

Culling keeps the work near the number of actual ray-object crossings: for every primitive a bounding
circle (covering its motion during the sweep and the sensor's) gives the columns whose azimuth can meet it
and, per column, the rows whose elevation can; only those (ray, primitive) pairs are intersected, by a slab
test for boxes and a quadratic for cylinders. The nearest hit along each ray wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KIND_NONE = 0
KIND_GROUND = 1
KIND_BOX = 2
KIND_CYLINDER = 3
_EPS = 1e-9


@dataclass
class BoxSet:
    """Upright oriented boxes (yaw about +z).

    Attributes:
        centers: (T, P, 3) float64 world centres, T = 1 (static) or W (one pose per column time).
        yaws: (T, P) float64 headings (length along the heading).
        half_sizes: (P, 3) float64 half length, half width, half height.
        albedo: (P,) float64 reflectance.
        track_id: (P,) int64 label of each box, -1 for unlabelled structures.
    """

    centers: np.ndarray
    yaws: np.ndarray
    half_sizes: np.ndarray
    albedo: np.ndarray
    track_id: np.ndarray

    def __len__(self) -> int:
        return int(self.half_sizes.shape[0])


@dataclass
class CylinderSet:
    """Static vertical cylinders (poles).

    Attributes:
        xy: (Q, 2) float64 axis positions.
        radius: (Q,) float64.
        z_bottom: (Q,) float64, z_top: (Q,) float64 world heights of the ends.
        albedo: (Q,) float64.
    """

    xy: np.ndarray
    radius: np.ndarray
    z_bottom: np.ndarray
    z_top: np.ndarray
    albedo: np.ndarray

    def __len__(self) -> int:
        return int(self.radius.shape[0])


@dataclass
class RayHits:
    """Nearest hit of every ray.

    Attributes:
        distance: (H, W) float64 distance along the ray, inf where nothing was hit.
        normal: (H, W, 3) float64 unit surface normal at the hit (zeros where none).
        albedo: (H, W) float64 reflectance of the primitive hit (ground: 0, the caller shades it).
        track_id: (H, W) int64 label of the box hit, -1 otherwise.
        kind: (H, W) int8 KIND_NONE, KIND_GROUND, KIND_BOX or KIND_CYLINDER.
    """

    distance: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    track_id: np.ndarray
    kind: np.ndarray


def ray_plane_intersection(
    origins: np.ndarray, directions: np.ndarray, normal: np.ndarray, offset: float
) -> np.ndarray:
    """Distance along each ray to the plane {p : normal . p = offset}, hit from above only.

    Args:
        origins: (..., 3), directions: (..., 3) unit vectors; normal: (3,) unit, pointing up.

    Returns:
        (...) float64 distance, inf where the ray points away from the plane or starts below it.
    """
    denom = directions @ normal
    t = (offset - origins @ normal) / np.where(denom < -_EPS, denom, -1.0)
    return np.where((denom < -_EPS) & (t > 0.0), t, np.inf)


def ray_box_intersection(
    origins: np.ndarray, directions: np.ndarray, centers: np.ndarray, yaws: np.ndarray, half_sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of N rays against N upright boxes (pairwise).

    Args:
        origins: (N, 3), directions: (N, 3) unit, centers: (N, 3), yaws: (N,), half_sizes: (N, 3).

    Returns:
        distance (N,) to the entry point, inf where the ray misses or starts inside the box, and the unit
        outward normal (N, 3) of the face entered, in the world frame.
    """
    c, s = np.cos(yaws), np.sin(yaws)
    rel = origins - centers
    local_o = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]])
    local_d = np.column_stack(
        [c * directions[:, 0] + s * directions[:, 1], -s * directions[:, 0] + c * directions[:, 1], directions[:, 2]]
    )
    safe_d = np.where(np.abs(local_d) < _EPS, np.where(local_d < 0, -_EPS, _EPS), local_d)
    t1 = (-half_sizes - local_o) / safe_d
    t2 = (half_sizes - local_o) / safe_d
    t_min = np.minimum(t1, t2)
    t_near = t_min.max(axis=1)
    t_far = np.maximum(t1, t2).min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0.0)
    axis = t_min.argmax(axis=1)
    rows = np.arange(axis.shape[0])
    local_n = np.zeros_like(local_d)
    local_n[rows, axis] = -np.sign(local_d[rows, axis])
    normal = np.column_stack(
        [c * local_n[:, 0] - s * local_n[:, 1], s * local_n[:, 0] + c * local_n[:, 1], local_n[:, 2]]
    )
    return np.where(hit, t_near, np.inf), normal


def ray_cylinder_intersection(
    origins: np.ndarray,
    directions: np.ndarray,
    xy: np.ndarray,
    radius: np.ndarray,
    z_bottom: np.ndarray,
    z_top: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """N rays against N vertical cylinders (pairwise): mantle and top cap.

    Args:
        origins: (N, 3), directions: (N, 3) unit, xy: (N, 2), radius, z_bottom, z_top: (N,).

    Returns:
        distance (N,) to the first hit, inf where none (or the ray starts inside), and unit normals (N, 3).
    """
    rel = origins[:, :2] - xy
    a = np.einsum("ij,ij->i", directions[:, :2], directions[:, :2])
    b = 2.0 * np.einsum("ij,ij->i", rel, directions[:, :2])
    c = np.einsum("ij,ij->i", rel, rel) - radius**2
    disc = b**2 - 4.0 * a * c
    safe_a = np.maximum(a, _EPS)
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * safe_a)
    z_side = origins[:, 2] + t_side * directions[:, 2]
    side_ok = (disc >= 0.0) & (a > _EPS) & (c > 0.0) & (t_side > 0.0) & (z_side >= z_bottom) & (z_side <= z_top)
    t_side = np.where(side_ok, t_side, np.inf)

    down = directions[:, 2] < -_EPS
    t_cap = (z_top - origins[:, 2]) / np.where(down, directions[:, 2], -1.0)
    cap_xy = rel + t_cap[:, None] * directions[:, :2]
    cap_ok = down & (origins[:, 2] > z_top) & (t_cap > 0.0) & (np.einsum("ij,ij->i", cap_xy, cap_xy) <= radius**2)
    t_cap = np.where(cap_ok, t_cap, np.inf)

    use_cap = t_cap < t_side
    distance = np.minimum(t_side, t_cap)
    side_xy = rel + np.where(np.isfinite(t_side), t_side, 0.0)[:, None] * directions[:, :2]
    side_n = np.column_stack([side_xy / np.maximum(radius, _EPS)[:, None], np.zeros_like(radius)])
    normal = np.where(use_cap[:, None], np.array([0.0, 0.0, 1.0]), side_n)
    return distance, normal


def _angle_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| wrapped into [0, pi] for angles a, b in [-pi, pi] (broadcasting)."""
    gap = np.abs(a - b)
    return np.minimum(gap, 2.0 * np.pi - gap)


@dataclass
class _RayGeometry:
    """Per-revolution quantities the culling needs."""

    origins: np.ndarray  # (W, 3)
    directions: np.ndarray  # (H, W, 3)
    column_azimuth: np.ndarray  # (W,) world azimuth of each column's middle ray
    column_spread: np.ndarray  # (W,) largest azimuth offset of the column's other rays from it
    elevation: np.ndarray  # (H, W) world elevation of each ray
    reference: np.ndarray  # (3,) origin of the middle column
    origin_spread: float  # largest horizontal distance of any origin from the reference


def _ray_geometry(origins: np.ndarray, directions: np.ndarray) -> _RayGeometry:
    height, width = directions.shape[:2]
    azimuth = np.arctan2(directions[..., 1], directions[..., 0])
    column_azimuth = azimuth[height // 2]
    column_spread = _angle_gap(azimuth, column_azimuth[None, :]).max(axis=0)
    elevation = np.arcsin(np.clip(directions[..., 2], -1.0, 1.0))
    reference = origins[width // 2]
    origin_spread = float(np.linalg.norm(origins[:, :2] - reference[:2], axis=1).max())
    return _RayGeometry(origins, directions, column_azimuth, column_spread, elevation, reference, origin_spread)


def _candidates(
    geometry: _RayGeometry,
    center_xy: np.ndarray,
    radius: np.ndarray,
    z_low: np.ndarray,
    z_high: np.ndarray,
    max_distance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, col, primitive) index triples of the rays that may meet each primitive.

    Args:
        center_xy: (P, 2) bounding-circle centres; radius: (P,) radii covering the primitive's motion.
        z_low, z_high: (P,) lowest and highest world z the primitive reaches during the sweep.
    """
    rel = center_xy - geometry.reference[:2]
    distance = np.hypot(rel[:, 0], rel[:, 1])
    reach = radius + geometry.origin_spread
    near = distance - reach <= max_distance
    inside = distance <= reach
    half_angle = np.where(inside, np.pi, np.arcsin(np.clip(reach / np.maximum(distance, _EPS), 0.0, 1.0)))
    azimuth = np.arctan2(rel[:, 1], rel[:, 0])
    overlap = _angle_gap(geometry.column_azimuth[:, None], azimuth[None, :]) <= (
        geometry.column_spread[:, None] + half_angle[None, :] + 1e-6
    )
    col, prim = np.nonzero(overlap & near[None, :])

    oz = geometry.origins[col, 2]
    d_near = np.maximum(distance[prim] - reach[prim], 1e-3)
    d_far = distance[prim] + reach[prim]
    dz_low = z_low[prim] - oz
    dz_high = z_high[prim] - oz
    el_low = np.arctan2(dz_low, np.where(dz_low < 0.0, d_near, d_far))
    el_high = np.arctan2(dz_high, np.where(dz_high > 0.0, d_near, d_far))
    el_low = np.where(inside[prim], -np.pi, el_low)
    el_high = np.where(inside[prim], np.pi, el_high)
    ray_el = geometry.elevation[:, col].T  # (pairs, H)
    rows_ok = (ray_el >= el_low[:, None] - 1e-6) & (ray_el <= el_high[:, None] + 1e-6)
    pair, row = np.nonzero(rows_ok)
    return row, col[pair], prim[pair]


def _cast_boxes(
    geometry: _RayGeometry, boxes: BoxSet, max_distance: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hits of one box set: flat ray index, distance, normal (n, 3), primitive index of each hit."""
    width = geometry.origins.shape[0]
    per_column = boxes.centers.shape[0] > 1
    if per_column and boxes.centers.shape[0] != width:
        raise ValueError(
            f"moving boxes give {boxes.centers.shape[0]} poses but the sweep has {width} columns; pass 1 or {width}"
        )
    reference = boxes.centers[boxes.centers.shape[0] // 2]
    motion = np.linalg.norm(boxes.centers[..., :2] - reference[None, :, :2], axis=-1).max(axis=0)
    radius = np.hypot(boxes.half_sizes[:, 0], boxes.half_sizes[:, 1]) + motion
    z_low = boxes.centers[..., 2].min(axis=0) - boxes.half_sizes[:, 2]
    z_high = boxes.centers[..., 2].max(axis=0) + boxes.half_sizes[:, 2]
    row, col, prim = _candidates(geometry, reference[:, :2], radius, z_low, z_high, max_distance)
    pose = col if per_column else np.zeros_like(col)
    distance, normal = ray_box_intersection(
        geometry.origins[col],
        geometry.directions[row, col],
        boxes.centers[pose, prim],
        boxes.yaws[pose, prim],
        boxes.half_sizes[prim],
    )
    hit = distance <= max_distance
    return (row * width + col)[hit], distance[hit], normal[hit], prim[hit]


def _cast_cylinders(
    geometry: _RayGeometry, cylinders: CylinderSet, max_distance: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    width = geometry.origins.shape[0]
    row, col, prim = _candidates(
        geometry, cylinders.xy, cylinders.radius, cylinders.z_bottom, cylinders.z_top, max_distance
    )
    distance, normal = ray_cylinder_intersection(
        geometry.origins[col],
        geometry.directions[row, col],
        cylinders.xy[prim],
        cylinders.radius[prim],
        cylinders.z_bottom[prim],
        cylinders.z_top[prim],
    )
    hit = distance <= max_distance
    return (row * width + col)[hit], distance[hit], normal[hit], prim[hit]


def cast_rays(
    origins: np.ndarray,
    directions: np.ndarray,
    ground_normal: np.ndarray | None,
    ground_offset: float,
    boxes: list[BoxSet],
    cylinders: CylinderSet | None,
    max_distance: float,
) -> RayHits:
    """Nearest hit of each ray of a revolution.

    Args:
        origins: (W, 3) float64 world ray origin of each column.
        directions: (H, W, 3) float64 world unit ray directions.
        ground_normal: (3,) unit upward normal of the ground plane {p : n . p = ground_offset}, or None.
        ground_offset: plane offset.
        boxes: box sets (static ones with T = 1, moving ones with T = W poses).
        cylinders: poles, or None.
        max_distance: hits farther than this are ignored.

    Returns:
        RayHits of shape (H, W).
    """
    height, width = directions.shape[:2]
    if origins.shape != (width, 3):
        raise ValueError(f"origins must be (W, 3) = ({width}, 3) to match directions, got {origins.shape}")
    geometry = _ray_geometry(origins, directions)
    flat_dirs = directions.reshape(-1, 3)
    flat_origins = np.broadcast_to(origins[None], (height, width, 3)).reshape(-1, 3)

    best = np.full(height * width, np.inf)
    kind = np.zeros(height * width, dtype=np.int8)
    normal = np.zeros((height * width, 3))
    albedo = np.zeros(height * width)
    track = np.full(height * width, -1, dtype=np.int64)
    if ground_normal is not None:
        ground_t = ray_plane_intersection(flat_origins, flat_dirs, np.asarray(ground_normal, np.float64), ground_offset)
        ground_t = np.where(ground_t <= max_distance, ground_t, np.inf)
        best = ground_t
        on_ground = np.isfinite(ground_t)
        kind[on_ground] = KIND_GROUND
        normal[on_ground] = ground_normal

    results = []  # (ray, distance, normal, albedo, track, kind) per primitive group
    for box_set in boxes:
        if len(box_set):
            ray, dist, nrm, prim = _cast_boxes(geometry, box_set, max_distance)
            results.append((ray, dist, nrm, box_set.albedo[prim], box_set.track_id[prim], KIND_BOX))
    if cylinders is not None and len(cylinders):
        ray, dist, nrm, prim = _cast_cylinders(geometry, cylinders, max_distance)
        results.append((ray, dist, nrm, cylinders.albedo[prim], np.full(prim.shape, -1, np.int64), KIND_CYLINDER))

    if results:
        all_ray = np.concatenate([r[0] for r in results])
        all_dist = np.concatenate([r[1] for r in results])
        np.minimum.at(best, all_ray, all_dist)
        winner = all_dist <= best[all_ray]
        ray_w = all_ray[winner]
        normal[ray_w] = np.concatenate([r[2] for r in results])[winner]
        albedo[ray_w] = np.concatenate([r[3] for r in results])[winner]
        track[ray_w] = np.concatenate([r[4] for r in results])[winner]
        kind[ray_w] = np.concatenate([np.full(r[0].shape, r[5], np.int8) for r in results])[winner]
    return RayHits(
        distance=best.reshape(height, width),
        normal=normal.reshape(height, width, 3),
        albedo=albedo.reshape(height, width),
        track_id=track.reshape(height, width),
        kind=kind.reshape(height, width),
    )
