"""The procedural city: a grid of two-lane roads with parking strips and sidewalks, a sloped ground plane and
static structures (buildings, walls, poles).

World frame: x east, y north, z up (metres). Roads run along the lines x = i * B and y = j * B for
i, j in 0..n (B the block size, n the number of blocks per side), so the road grid has (n + 1)^2 intersection
nodes. Across a road, measured from its centre line:

    0 .. 3.5 m   travel lane (right-hand traffic: a vehicle heading d keeps to the right of the centre line)
    3.5 .. 6 m   parking strip (bicycles ride at its inner edge, parked cars stand in it)
    6 .. 10 m    sidewalk (pedestrians, poles near the outer edge, low walls just behind it)
    >= 10.6 m    building lots

Buildings also fill a ring of blocks just outside the outermost roads so the city has no empty edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfplatform.errors import UserError

# +x, +y, -x, -y; turning left is (d + 1) % 4, right (d + 3) % 4, back (d + 2) % 4.
DIRECTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

LANE_WIDTH = 3.5
ROAD_HALF_WIDTH = 6.0
SIDEWALK_OUTER = 10.0
VEHICLE_LANE_OFFSET = 1.75
BICYCLE_LANE_OFFSET = 3.2
PARKING_OFFSET = 4.8
PEDESTRIAN_OFFSET = 8.0
PEDESTRIAN_OFFSET_SPREAD = 1.0
POLE_OFFSET = 9.6
WALL_OFFSET = 10.3
BUILDING_SETBACK = 10.6
MARKING_HALF_WIDTH = 0.075
MIN_BLOCK_SIZE = 35.0
# Parked cars and poles keep this far (along the road) from intersection centres.
INTERSECTION_CLEARANCE = 11.0

ROAD_ALBEDO = 0.10
MARKING_ALBEDO = 0.65
SIDEWALK_ALBEDO = 0.28


class WorldConfigError(UserError, ValueError):
    """Invalid world parameters; the message names the parameter and the fix."""


@dataclass
class StaticStructures:
    """Occluders that never move, in the world frame.

    Attributes:
        box_centers: (S, 3) float64 box centres (z = centre height).
        box_half_sizes: (S, 3) float64 half length (along yaw), half width, half height.
        box_yaws: (S,) float64 headings.
        box_albedo: (S,) float64 reflectance of each box.
        pole_xy: (Q, 2) float64 pole axis positions.
        pole_radius: (Q,) float64.
        pole_z_bottom: (Q,) float64 world height of the pole foot.
        pole_z_top: (Q,) float64 world height of the pole top.
        pole_albedo: (Q,) float64.
    """

    box_centers: np.ndarray
    box_half_sizes: np.ndarray
    box_yaws: np.ndarray
    box_albedo: np.ndarray
    pole_xy: np.ndarray
    pole_radius: np.ndarray
    pole_z_bottom: np.ndarray
    pole_z_top: np.ndarray
    pole_albedo: np.ndarray


class WorldMap:
    """Road grid, ground plane and static structures.

    Args:
        block_size: B, distance between neighbouring parallel road centre lines (>= 35 m).
        num_blocks: n, blocks per side of the road grid (>= 1).
        ground_gradient: (2,) dz/dx, dz/dy of the ground plane z = g . xy (0 for flat ground).
    """

    def __init__(self, block_size: float, num_blocks: int, ground_gradient: np.ndarray) -> None:
        if block_size < MIN_BLOCK_SIZE:
            raise WorldConfigError(f"block_size {block_size} m is too small; use at least {MIN_BLOCK_SIZE} m")
        if num_blocks < 1:
            raise WorldConfigError(f"num_blocks must be >= 1, got {num_blocks}")
        self.block_size = float(block_size)
        self.num_blocks = int(num_blocks)
        self.ground_gradient = np.asarray(ground_gradient, dtype=np.float64).reshape(2)
        self.structures: StaticStructures | None = None

    @property
    def extent(self) -> float:
        """Length of the road grid's side, n * B."""
        return self.block_size * self.num_blocks

    def node_position(self, node: np.ndarray) -> np.ndarray:
        """(..., 2) integer node indices -> (..., 2) world xy of the intersection centres."""
        return np.asarray(node, dtype=np.float64) * self.block_size

    def node_in_grid(self, node: np.ndarray) -> np.ndarray:
        """(..., 2) node indices -> (...) bool, whether the intersection exists."""
        node = np.asarray(node)
        return np.all((node >= 0) & (node <= self.num_blocks), axis=-1)

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (...) ground height z."""
        return np.asarray(xy, dtype=np.float64) @ self.ground_gradient

    def ground_normal(self) -> np.ndarray:
        """(3,) unit upward normal of the ground plane."""
        normal = np.array([-self.ground_gradient[0], -self.ground_gradient[1], 1.0])
        return normal / np.linalg.norm(normal)

    def _road_offsets(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Signed distances to the nearest road centre lines: across the nearest x = iB road (dx), across
        the nearest y = jB road (dy), and whether each point lies within the grid's span along that road."""
        xy = np.asarray(xy, dtype=np.float64)
        node = np.clip(np.rint(xy / self.block_size), 0, self.num_blocks)
        offset = xy - node * self.block_size
        lo, hi = -ROAD_HALF_WIDTH, self.extent + ROAD_HALF_WIDTH
        in_span = (xy >= lo) & (xy <= hi)
        # a road along y (x = iB) spans the grid in y, and vice versa
        return offset[..., 0], offset[..., 1], in_span[..., 1], in_span[..., 0]

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (...) bool, inside the carriageway (lanes, parking strips, intersections)."""
        return self.surface(xy)[0]

    def road_marking(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (...) bool, on a painted centre or lane-edge line (none inside intersections)."""
        return self.surface(xy)[1] == MARKING_ALBEDO

    def surface(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) world xy -> on-road flag (...) bool and ground reflectance (...) float64 (asphalt,
        paint or sidewalk), computed together since both need the road offsets."""
        dx, dy, along_y_ok, along_x_ok = self._road_offsets(xy)
        adx, ady = np.abs(dx), np.abs(dy)
        road = ((adx < ROAD_HALF_WIDTH) & along_y_ok) | ((ady < ROAD_HALF_WIDTH) & along_x_ok)
        in_junction = (adx < ROAD_HALF_WIDTH) & (ady < ROAD_HALF_WIDTH)
        line_x = (adx < MARKING_HALF_WIDTH) | (np.abs(adx - LANE_WIDTH) < MARKING_HALF_WIDTH)
        line_y = (ady < MARKING_HALF_WIDTH) | (np.abs(ady - LANE_WIDTH) < MARKING_HALF_WIDTH)
        marking = ~in_junction & ((line_x & along_y_ok) | (line_y & along_x_ok))
        albedo = np.where(marking, MARKING_ALBEDO, np.where(road, ROAD_ALBEDO, SIDEWALK_ALBEDO))
        return road, albedo


def build_structures(
    world: WorldMap, rng: np.random.Generator, num_buildings: int, num_walls: int, num_poles: int
) -> StaticStructures:
    """Random buildings (in 2 x 2 lots per block, grid and outer ring), low walls behind sidewalks and
    poles on sidewalks. Counts are capped by the available lots / block edges."""
    B, n = world.block_size, world.num_blocks

    # --- buildings: each block (bi, bj) for bi, bj in -1..n has 2 x 2 lots inside its setback square
    blocks = np.stack(np.meshgrid(np.arange(-1, n + 1), np.arange(-1, n + 1), indexing="ij"), -1).reshape(-1, 2)
    lot_quadrant = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    lots = (blocks[:, None, :] * 2 + lot_quadrant[None]).reshape(-1, 2)  # lot index in half-block units
    chosen = rng.choice(lots.shape[0], size=min(num_buildings, lots.shape[0]), replace=False)
    lots = lots[np.sort(chosen)]
    interior = B - 2.0 * BUILDING_SETBACK
    lot_size = interior / 2.0
    lot_min = (lots // 2) * B + BUILDING_SETBACK + (lots % 2) * lot_size  # (Nb, 2) lower corner
    setback_lo = rng.uniform(0.0, 0.25 * lot_size, size=lot_min.shape)
    setback_hi = rng.uniform(0.0, 0.25 * lot_size, size=lot_min.shape)
    # a lot's road-facing side stays close to the sidewalk so streets look like canyons
    road_facing_lo = (lots % 2) == 0
    setback_lo = np.where(road_facing_lo, 0.1 * setback_lo, setback_lo + 0.5)
    setback_hi = np.where(~road_facing_lo, 0.1 * setback_hi, setback_hi + 0.5)
    bmin = lot_min + setback_lo
    bmax = lot_min + lot_size - setback_hi
    b_height = rng.uniform(4.0, 25.0, size=lots.shape[0])
    b_xy = 0.5 * (bmin + bmax)
    b_ground = world.ground_height(b_xy)
    # buildings start a little below the local ground so a sloped plane never shows a gap underneath
    b_bottom = b_ground - 0.5 * np.abs(world.ground_gradient).sum() * lot_size - 0.2
    b_centers = np.column_stack([b_xy, 0.5 * (b_bottom + b_ground + b_height)])
    b_half = np.column_stack([0.5 * (bmax - bmin), 0.5 * (b_ground + b_height - b_bottom)])
    b_albedo = rng.uniform(0.2, 0.5, size=lots.shape[0])

    # --- block edges: (node, direction d in {+x, +y}, side +-1) name the sidewalk strip along the road from
    # node to node + d on the left (+1) or right (-1) side
    edges = block_edges(n)
    wall_pick = edges[np.sort(rng.choice(edges.shape[0], size=min(num_walls, edges.shape[0]), replace=False))]
    usable = B - 2.0 * INTERSECTION_CLEARANCE
    wall_len = rng.uniform(0.3, 1.0, size=wall_pick.shape[0]) * usable
    wall_start = INTERSECTION_CLEARANCE + rng.uniform(0.0, 1.0, size=wall_pick.shape[0]) * (usable - wall_len)
    wall_xy, wall_yaw = edge_points(world, wall_pick, wall_start + 0.5 * wall_len, WALL_OFFSET)
    wall_height = rng.uniform(1.0, 2.8, size=wall_pick.shape[0])
    wall_ground = world.ground_height(wall_xy)
    wall_bottom = wall_ground - 0.5 * np.abs(world.ground_gradient).sum() * wall_len - 0.1
    w_centers = np.column_stack([wall_xy, 0.5 * (wall_bottom + wall_ground + wall_height)])
    w_half = np.column_stack(
        [0.5 * wall_len, np.full(wall_len.shape, 0.15), 0.5 * (wall_ground + wall_height - wall_bottom)]
    )
    w_albedo = rng.uniform(0.25, 0.45, size=wall_pick.shape[0])

    # --- poles on random block edges at random positions along them
    pole_edges = edges[rng.integers(0, edges.shape[0], size=num_poles)]
    pole_along = rng.uniform(INTERSECTION_CLEARANCE, B - INTERSECTION_CLEARANCE, size=num_poles)
    pole_xy, _ = edge_points(world, pole_edges, pole_along, POLE_OFFSET)
    pole_radius = rng.uniform(0.08, 0.2, size=num_poles)
    pole_ground = world.ground_height(pole_xy)

    return StaticStructures(
        box_centers=np.concatenate([b_centers, w_centers]),
        box_half_sizes=np.concatenate([b_half, w_half]),
        box_yaws=np.concatenate([np.zeros(lots.shape[0]), wall_yaw]),
        box_albedo=np.concatenate([b_albedo, w_albedo]),
        pole_xy=pole_xy,
        pole_radius=pole_radius,
        pole_z_bottom=pole_ground - 0.1,
        pole_z_top=pole_ground + rng.uniform(3.0, 9.0, size=num_poles),
        pole_albedo=rng.uniform(0.4, 0.7, size=num_poles),
    )


def block_edges(num_blocks: int) -> np.ndarray:
    """(E, 4) int rows (i, j, d, side): the sidewalk beside the road from node (i, j) to its +x (d = 0) or
    +y (d = 1) neighbour, on its left (side = +1) or right (side = -1)."""
    i, j, d, side = np.meshgrid(
        np.arange(num_blocks + 1), np.arange(num_blocks + 1), np.arange(2), np.array([-1, 1]), indexing="ij"
    )
    edges = np.stack([i, j, d, side], -1).reshape(-1, 4)
    end = edges[:, :2] + DIRECTIONS[edges[:, 2]].astype(int)
    return edges[np.all(end <= num_blocks, axis=1)]


def edge_points(
    world: WorldMap, edges: np.ndarray, along: np.ndarray, lateral: float
) -> tuple[np.ndarray, np.ndarray]:
    """World xy (E, 2) and road heading (E,) of points ``along`` metres from each edge's start node, at
    ``lateral`` metres to the edge's side of the road centre line."""
    d = DIRECTIONS[edges[:, 2]]
    left = np.column_stack([-d[:, 1], d[:, 0]])
    xy = world.node_position(edges[:, :2]) + d * along[:, None] + left * (edges[:, 3:4] * lateral)
    return xy, np.arctan2(d[:, 1], d[:, 0])


def lane_route(
    world: WorldMap,
    rng: np.random.Generator,
    start_node: np.ndarray,
    direction: int,
    start_along: float,
    lane_offset: float,
    length: float,
    straight_prob: float,
) -> np.ndarray:
    """Polyline (K, 2) of a random drive along lanes: from ``start_along`` metres past ``start_node`` heading
    ``direction``, keeping ``lane_offset`` to the right of the road centre line; at each intersection it goes
    straight with ``straight_prob`` or turns left / right (quarter circles between the road edges), never
    leaving the grid or making a U-turn, until the polyline is at least ``length`` long."""
    node = np.asarray(start_node, dtype=int) + DIRECTIONS[direction].astype(int)
    d = int(direction)
    points = [_lane_point(world, node, d, -(world.block_size - start_along), lane_offset)]
    total = 0.0
    while total < length:
        options = [o for o in (d, (d + 1) % 4, (d + 3) % 4) if world.node_in_grid(node + DIRECTIONS[o].astype(int))]
        if d in options and rng.random() < straight_prob:
            d_next = d
        else:
            turns = [o for o in options if o != d] or options
            d_next = turns[int(rng.integers(0, len(turns)))]
        if d_next == d:
            segment = [_lane_point(world, node, d, 0.0, lane_offset)]
        else:
            segment = list(_turn_arc(world, node, d, d_next, lane_offset))
        total += float(np.sum(np.linalg.norm(np.diff(np.array([points[-1]] + segment), axis=0), axis=1)))
        points.extend(segment)
        node = node + DIRECTIONS[d_next].astype(int)
        d = d_next
    points.append(_lane_point(world, node, d, -ROAD_HALF_WIDTH, lane_offset))
    return np.array(points)


def _lane_point(world: WorldMap, node: np.ndarray, d: int, along: float, lane_offset: float) -> np.ndarray:
    """Point ``along`` metres past node (negative: before it) on the lane heading d at ``lane_offset``."""
    right = DIRECTIONS[(d + 3) % 4]
    return world.node_position(node) + DIRECTIONS[d] * along + right * lane_offset


def _turn_arc(world: WorldMap, node: np.ndarray, d: int, d_next: int, lane_offset: float, steps: int = 9) -> np.ndarray:
    """(steps, 2) quarter circle from the lane heading d to the lane heading d_next at ``node``, starting and
    ending at the road edges (ROAD_HALF_WIDTH from the node)."""
    u, v = DIRECTIONS[d], DIRECTIONS[d_next]
    corner = world.node_position(node) + lane_offset * (DIRECTIONS[(d + 3) % 4] + DIRECTIONS[(d_next + 3) % 4])
    right_turn = d_next == (d + 3) % 4
    radius = ROAD_HALF_WIDTH - lane_offset if right_turn else ROAD_HALF_WIDTH + lane_offset
    center = corner - radius * u + radius * v
    theta = np.linspace(0.0, 0.5 * np.pi, steps)
    return center + radius * (-np.cos(theta)[:, None] * v + np.sin(theta)[:, None] * u)


def sidewalk_route(
    world: WorldMap,
    rng: np.random.Generator,
    start_corner: np.ndarray,
    offset: float,
    length: float,
    cross_prob: float,
    uturn_prob: float,
) -> np.ndarray:
    """Polyline (K, 2) of a random walk over sidewalk corners.

    A corner (i, j, sx, sy) is the point node(i, j) + offset * (sx, sy), sx, sy = +-1. From it a walker
    follows the sidewalk to the facing corner of a neighbouring intersection, or crosses one of the two
    roads on the crosswalk (probability ``cross_prob``); on a sidewalk leg it turns back half-way with
    probability ``uturn_prob`` (stop and turn). The walk starts part-way along its first leg.
    """
    corner = np.asarray(start_corner, dtype=int).copy()

    def position(c: np.ndarray) -> np.ndarray:
        return world.node_position(c[:2]) + offset * c[2:].astype(np.float64)

    previous = None
    points: list[np.ndarray] = []
    total = 0.0
    while total < length:
        i, j, sx, sy = corner
        along = [np.array([i + sx, j, -sx, sy]), np.array([i, j + sy, sx, -sy])]
        along = [c for c in along if world.node_in_grid(c[:2])]
        crossings = [np.array([i, j, -sx, sy]), np.array([i, j, sx, -sy])]
        non_back = [c for c in along if previous is None or not np.array_equal(c, previous)]
        if (rng.random() < cross_prob and points) or not non_back:
            # (the first leg is never a crossing, so nobody starts in the middle of a road)
            candidates = crossings
        else:
            candidates = non_back
        nxt = candidates[int(rng.integers(0, len(candidates)))]
        start, end = position(corner), position(nxt)
        if not points:
            start = start + rng.uniform(0.1, 0.9) * (end - start)
            points.append(start)
        if len(points) > 1 and not np.array_equal(nxt[:2], corner[:2]) and rng.random() < uturn_prob:
            turn_point = start + rng.uniform(0.3, 0.7) * (end - start)
            points.extend([turn_point, start])
            total += 2.0 * float(np.linalg.norm(turn_point - start))
            continue
        points.append(end)
        total += float(np.linalg.norm(end - start))
        previous, corner = corner, nxt
    return np.array(points)


def offset_right(polyline: np.ndarray, distance: float) -> np.ndarray:
    """Shift a polyline (K, 2) ``distance`` metres to the right of its direction of travel. Every inner
    vertex becomes two, shifted along the normals of its incoming and outgoing segments, so corners are
    cut and a turn-back becomes a step to the other side. Returns (2K - 2, 2)."""
    seg = np.diff(polyline, axis=0)
    seg = seg[np.linalg.norm(seg, axis=1) > 1e-9]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(polyline, axis=0), axis=1) > 1e-9])
    polyline = polyline[keep]
    unit = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    right = np.column_stack([unit[:, 1], -unit[:, 0]])
    starts = polyline[:-1] + distance * right
    ends = polyline[1:] + distance * right
    return np.stack([starts, ends], axis=1).reshape(-1, 2)


def densify(polyline: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline at uniform arc length.

    Args:
        polyline: (K, 2) vertices (consecutive duplicates allowed).
        spacing: metres between output points.

    Returns:
        points (N, 2) at arc lengths 0, spacing, 2 spacing, ... and their headings (N,) along the path.
    """
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    polyline = polyline[keep]
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    s = np.arange(0.0, cumulative[-1] + 1e-9, spacing)
    points = np.column_stack([np.interp(s, cumulative, polyline[:, 0]), np.interp(s, cumulative, polyline[:, 1])])
    step = np.diff(points, axis=0, append=points[-1:] + (points[-1:] - points[-2:-1]))
    return points, np.arctan2(step[:, 1], step[:, 0])
