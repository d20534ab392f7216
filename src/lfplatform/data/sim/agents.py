"""Traffic: the ego vehicle, moving vehicles, bicycles and pedestrians following routes with bounded
kinematics, plus parked cars.

Every moving agent follows a dense route (0.5 m spacing) precomputed from the road grid:

- steering: vehicles and bicycles use pure pursuit towards the route point a speed-dependent look-ahead
  ahead (yaw rate v * 2 sin(alpha) / L, bounded), pedestrians turn their heading towards it (bounded yaw
  rate) and slow down while it lies behind them, so they can stop and turn on the spot;
- speed: the agent tracks min(cruise speed, curve speed profile, car-following speed) with bounded
  acceleration and braking; cruise speeds are redrawn at random moments (accelerate / brake) and
  pedestrians make random stops;
- yielding: an agent brakes for any agent or parked car in a corridor ahead of it; when two agents see each
  other the one with the higher index yields, and an agent blocked for long ignores the others briefly so
  junctions never lock up.

Index 0 is the ego vehicle; it is simulated like a vehicle but never labelled or ray cast.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfplatform.data.structures import CLASS_IDS
from lfplatform.data.sim import world as W

ROUTE_SPACING = 0.5
EGO_CLASS = 0
VEHICLE = CLASS_IDS["vehicle"]
PEDESTRIAN = CLASS_IDS["pedestrian"]
BICYCLE = CLASS_IDS["bicycle"]


@dataclass(frozen=True)
class ClassKinematics:
    """Motion limits of one agent class (SI units)."""

    cruise_min: float
    cruise_max: float
    max_accel: float
    comfort_decel: float
    max_decel: float
    max_lateral_accel: float
    max_yaw_rate: float
    lookahead_min: float
    lookahead_gain: float
    lookahead_max: float
    standstill_gap: float
    cruise_redraw_rate: float  # expected redraws of the cruise speed per second


KINEMATICS: dict[int, ClassKinematics] = {
    EGO_CLASS: ClassKinematics(3.0, 13.0, 2.5, 3.0, 6.0, 2.5, 1.0, 3.0, 0.6, 9.0, 2.5, 0.35),
    VEHICLE: ClassKinematics(5.0, 14.0, 2.5, 3.0, 6.0, 2.5, 1.0, 3.0, 0.6, 9.0, 2.5, 0.1),
    BICYCLE: ClassKinematics(3.0, 6.5, 1.2, 2.0, 4.0, 2.0, 1.5, 2.0, 0.5, 5.0, 1.5, 0.1),
    PEDESTRIAN: ClassKinematics(0.8, 1.8, 1.0, 1.5, 3.0, 1.0, 2.5, 1.0, 0.0, 1.0, 0.6, 0.05),
}
PEDESTRIAN_HEADING_GAIN = 4.0
PEDESTRIAN_STOP_RATE = 0.08  # stops per second while walking
SPEED_GAIN = 2.0  # 1/s, how fast an agent closes the gap to its desired speed
YIELD_LATERAL_MARGIN = 0.1
PATIENCE_S = 6.0
CROSSING_HORIZON_S = 4.0
IGNORE_S = 2.0


def sample_sizes(rng: np.random.Generator, class_id: int, count: int) -> np.ndarray:
    """(count, 3) length, width, height of agents of one class (vehicles include ~10 % vans)."""
    if class_id == VEHICLE:
        car = np.column_stack(
            [
                np.clip(rng.normal(4.5, 0.35, count), 3.6, 5.4),
                np.clip(rng.normal(1.9, 0.1, count), 1.65, 2.1),
                np.clip(rng.normal(1.6, 0.12, count), 1.35, 2.0),
            ]
        )
        van = np.column_stack(
            [rng.uniform(5.2, 6.2, count), rng.uniform(1.95, 2.1, count), rng.uniform(2.0, 2.5, count)]
        )
        return np.where((rng.random(count) < 0.1)[:, None], van, car)
    if class_id == PEDESTRIAN:
        return np.column_stack(
            [
                np.clip(rng.normal(0.6, 0.08, count), 0.45, 0.8),
                np.clip(rng.normal(0.6, 0.08, count), 0.45, 0.8),
                np.clip(rng.normal(1.75, 0.1, count), 1.45, 2.0),
            ]
        )
    if class_id == BICYCLE:
        return np.column_stack(
            [
                np.clip(rng.normal(1.8, 0.1, count), 1.6, 2.0),
                np.clip(rng.normal(0.6, 0.05, count), 0.5, 0.7),
                np.clip(rng.normal(1.7, 0.08, count), 1.5, 1.9),
            ]
        )
    raise ValueError(f"no size model for class id {class_id}; use 1 (vehicle), 2 (pedestrian) or 3 (bicycle)")


ALBEDO_RANGE = {VEHICLE: (0.15, 0.8), PEDESTRIAN: (0.15, 0.45), BICYCLE: (0.2, 0.5)}


@dataclass
class AgentState:
    """Snapshot of the moving agents.

    Attributes:
        position: (A, 2) float64 world xy of the box centres.
        yaw: (A,) float64 heading (continuous, not wrapped, so snapshots interpolate).
        speed: (A,) float64 m/s along the heading.
    """

    position: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray


class Traffic:
    """All agents of a scene and their motion.

    Args:
        world: the road grid.
        rng: the scene's random generator.
        num_vehicles, num_bicycles, num_pedestrians, num_parked: agent counts (parked capped by free slots).
        duration_s: simulated time the routes must cover (warm-up plus recording).
        ego_speed_range: (min, max) ego cruise speed, m/s.

    Attributes (A moving agents, index 0 the ego; P parked cars):
        class_id: (A,) int64 0 for the ego, else the global class id.
        size: (A, 3) float64 length, width, height.
        albedo: (A,) float64.
        parked_position: (P, 2), parked_yaw: (P,), parked_size: (P, 3), parked_albedo: (P,).
    """

    def __init__(
        self,
        world: W.WorldMap,
        rng: np.random.Generator,
        num_vehicles: int,
        num_bicycles: int,
        num_pedestrians: int,
        num_parked: int,
        duration_s: float,
        ego_speed_range: tuple[float, float],
    ) -> None:
        self.world = world
        self.rng = rng
        kinds = np.concatenate(
            [
                [EGO_CLASS],
                np.full(num_vehicles, VEHICLE),
                np.full(num_bicycles, BICYCLE),
                np.full(num_pedestrians, PEDESTRIAN),
            ]
        ).astype(np.int64)
        self.class_id = kinds
        count = kinds.shape[0]
        self.size = np.zeros((count, 3))
        self.size[0] = (4.6, 1.9, 1.6)
        self.albedo = np.zeros(count)
        for cid in (VEHICLE, BICYCLE, PEDESTRIAN):
            mask = kinds == cid
            self.size[mask] = sample_sizes(rng, cid, int(mask.sum()))
            self.albedo[mask] = rng.uniform(*ALBEDO_RANGE[cid], size=int(mask.sum()))

        params = [KINEMATICS[int(c)] for c in kinds]
        for name in ClassKinematics.__dataclass_fields__:
            setattr(self, name, np.array([getattr(p, name) for p in params], dtype=np.float64))
        self.cruise_min[0], self.cruise_max[0] = ego_speed_range
        self.is_pedestrian = kinds == PEDESTRIAN

        polylines = self._plan_routes(duration_s)
        dense = [W.densify(p, ROUTE_SPACING) for p in polylines]
        length = max(d[0].shape[0] for d in dense)
        self.route = np.zeros((count, length, 2))
        self.route_heading = np.zeros((count, length))
        self.route_count = np.array([d[0].shape[0] for d in dense])
        for i, (points, heading) in enumerate(dense):
            k = points.shape[0]
            self.route[i, :k] = points
            self.route[i, k:] = points[-1]
            self.route_heading[i, :k] = heading
            self.route_heading[i, k:] = heading[-1]
        self.speed_profile = self._speed_profile()
        self.route_zone, self.next_zone_start = self._intersection_zones()

        self.progress = np.zeros(count)
        self.position = self.route[:, 0].copy()
        self.yaw = self.route_heading[:, 0].copy()
        self.cruise = self.cruise_min + rng.random(count) * (self.cruise_max - self.cruise_min)
        self.speed = np.minimum(self.cruise, self.speed_profile[:, 0])
        self.stop_timer = np.zeros(count)
        self.blocked_time = np.zeros(count)
        self.ignore_timer = np.zeros(count)

        self._place_parked(num_parked)

    # ------------------------------------------------------------------ setup
    def _plan_routes(self, duration_s: float) -> list[np.ndarray]:
        world, rng = self.world, self.rng
        n, B = world.num_blocks, world.block_size
        starts: list[np.ndarray] = []
        polylines: list[np.ndarray] = []
        for i, cid in enumerate(self.class_id):
            cid = int(cid)
            needed = duration_s * self.cruise_max[i] * 1.3 + 30.0
            clearance = self.size[i, 0] + 2.0
            for _attempt in range(50):
                if cid == PEDESTRIAN:
                    corner = np.concatenate([rng.integers(0, n + 1, size=2), rng.choice([-1, 1], size=2)])
                    polyline = W.sidewalk_route(
                        world, rng, corner, W.PEDESTRIAN_OFFSET, needed, cross_prob=0.25, uturn_prob=0.12
                    )
                    # walkers keep to the right of the sidewalk centre, so oncoming ones pass each other
                    polyline = W.offset_right(polyline, rng.uniform(0.35, W.PEDESTRIAN_OFFSET_SPREAD))
                else:
                    if cid == EGO_CLASS:
                        centre = n // 2
                        node = np.array([centre, centre]) - rng.integers(0, 2, size=2) * (n > 1)
                    else:
                        node = rng.integers(0, n + 1, size=2)
                    valid = [d for d in range(4) if world.node_in_grid(node + W.DIRECTIONS[d].astype(int))]
                    direction = valid[int(rng.integers(0, len(valid)))]
                    along = rng.uniform(W.ROAD_HALF_WIDTH + 2.0, B - W.ROAD_HALF_WIDTH - 8.0)
                    offset = W.BICYCLE_LANE_OFFSET if cid == BICYCLE else W.VEHICLE_LANE_OFFSET
                    straight = 0.4 if cid == EGO_CLASS else 0.55
                    polyline = W.lane_route(world, rng, node, direction, along, offset, needed, straight)
                start = polyline[0]
                if not starts or np.min(np.linalg.norm(np.array(starts) - start, axis=1)) > clearance:
                    break
            starts.append(start)
            polylines.append(polyline)
        return polylines

    def _speed_profile(self) -> np.ndarray:
        """(A, K) highest speed at each route point that still allows braking (comfortably) for every
        curve ahead and for the route end: v(s)^2 = min_{s' >= s} (cap(s')^2 + 2 b (s' - s))."""
        window = 4  # route points each side (2 m) over which the heading change gives the curvature
        heading = np.unwrap(self.route_heading, axis=1)
        padded = np.pad(heading, ((0, 0), (window, window)), mode="edge")
        curvature = np.abs(padded[:, 2 * window :] - padded[:, : -2 * window]) / (2 * window * ROUTE_SPACING)
        cap = np.sqrt(self.max_lateral_accel[:, None] / np.maximum(curvature, 1e-4))
        cap = np.minimum(cap, 40.0)
        index = np.arange(cap.shape[1])
        cap[index[None, :] >= self.route_count[:, None] - 1] = 0.0
        s = index * ROUTE_SPACING
        budget = cap**2 + 2.0 * self.comfort_decel[:, None] * s[None, :]
        reach = np.minimum.accumulate(budget[:, ::-1], axis=1)[:, ::-1]
        return np.sqrt(np.maximum(reach - 2.0 * self.comfort_decel[:, None] * s[None, :], 0.0))

    def _intersection_zones(self) -> tuple[np.ndarray, np.ndarray]:
        """Per route point: id of the intersection square it lies in (-1 outside, and always -1 for
        pedestrians) and the index of the next point where the route enters a square (K if none)."""
        world = self.world
        node = np.rint(self.route / world.block_size)
        inside = np.all(np.abs(self.route - node * world.block_size) < W.ROAD_HALF_WIDTH, axis=-1)
        inside &= world.node_in_grid(node) & ~self.is_pedestrian[:, None]
        zone = np.where(inside, node[..., 0] * (world.num_blocks + 1) + node[..., 1], -1).astype(np.int64)
        length = zone.shape[1]
        entering = inside & ~np.pad(inside, ((0, 0), (1, 0)))[:, :-1]
        start = np.where(entering, np.arange(length)[None, :], length)
        next_start = np.minimum.accumulate(start[:, ::-1], axis=1)[:, ::-1]
        return zone, next_start

    def _junction_gap(self, index: np.ndarray) -> np.ndarray:
        """(A,) distance to the stop line of the next intersection for road users that must wait there
        (inf otherwise). One heading at a time: an agent waits while an agent with a different heading
        occupies the square, or approaches it and would arrive earlier; agents that can no longer stop go."""
        rows = np.arange(index.shape[0])
        zone_now = self.route_zone[rows, index]
        start = self.next_zone_start[rows, index]
        has_next = start < self.route_count
        start = np.minimum(start, self.route_count - 1)
        next_zone = np.where(has_next, self.route_zone[rows, start], -2)
        to_entry = start * ROUTE_SPACING - self.progress
        v = self.speed
        horizon = v**2 / (2.0 * self.comfort_decel) + 4.0
        committed = to_entry < v**2 / (2.0 * self.max_decel)
        approaching = has_next & (to_entry < horizon) & ~committed
        arrival = np.where(approaching | committed, to_entry / np.maximum(v, 0.5), np.inf)
        heading_gap = np.abs(self.yaw[:, None] - self.yaw[None, :]) % (2.0 * np.pi)
        compatible = np.minimum(heading_gap, 2.0 * np.pi - heading_gap) < np.deg2rad(30.0)
        same_square_now = zone_now[None, :] == next_zone[:, None]
        earlier = (arrival[None, :] < arrival[:, None]) | (
            (arrival[None, :] == arrival[:, None]) & (rows[None, :] < rows[:, None])
        )
        claims = (approaching | committed)[None, :] & (next_zone[None, :] == next_zone[:, None]) & earlier
        conflict = (same_square_now | claims) & ~compatible & approaching[:, None]
        np.fill_diagonal(conflict, False)
        return np.where(conflict.any(axis=1), to_entry - 1.0, np.inf)

    def _place_parked(self, num_parked: int) -> None:
        """Parked cars in random non-overlapping slots of the parking strips, away from intersections."""
        world, rng = self.world, self.rng
        n, B = world.num_blocks, world.block_size
        slot_len = 6.5
        per_edge = int((B - 2.0 * W.INTERSECTION_CLEARANCE) // slot_len)
        edges = W.block_edges(n)
        slots = np.repeat(edges, per_edge, axis=0)
        along = np.tile(W.INTERSECTION_CLEARANCE + slot_len * (np.arange(per_edge) + 0.5), edges.shape[0])
        take = np.sort(rng.choice(slots.shape[0], size=min(num_parked, slots.shape[0]), replace=False))
        jitter = rng.uniform(-0.6, 0.6, take.shape[0])
        xy, heading = W.edge_points(world, slots[take], along[take] + jitter, W.PARKING_OFFSET)
        # a car parks facing the direction of the lane on its side (right-hand traffic)
        heading = np.where(slots[take, 3] < 0, heading, heading + np.pi)
        self.parked_position = xy
        self.parked_yaw = np.arctan2(np.sin(heading), np.cos(heading))
        self.parked_size = sample_sizes(rng, VEHICLE, take.shape[0])
        self.parked_size[:, 0] = np.minimum(self.parked_size[:, 0], slot_len - 1.4)
        self.parked_albedo = rng.uniform(*ALBEDO_RANGE[VEHICLE], size=take.shape[0])

    # ------------------------------------------------------------------ motion
    def _route_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route point (A, 2) and heading (A,) at arc length s (A,), linearly interpolated."""
        f = np.clip(s / ROUTE_SPACING, 0.0, self.route_count - 1.0)
        k0 = np.floor(f).astype(np.int64)
        k1 = np.minimum(k0 + 1, self.route_count - 1)
        w = (f - k0)[:, None]
        rows = np.arange(s.shape[0])
        point = (1.0 - w) * self.route[rows, k0] + w * self.route[rows, k1]
        return point, self.route_heading[rows, k0]

    def _obstacle_gap(self) -> np.ndarray:
        """(A,) free distance ahead of each moving agent to the nearest agent or parked car it must yield to
        (inf when the corridor ahead is clear)."""
        pos = np.concatenate([self.position, self.parked_position])
        yaw = np.concatenate([self.yaw, self.parked_yaw])
        size = np.concatenate([self.size, self.parked_size])
        count = self.position.shape[0]
        heading = np.column_stack([np.cos(self.yaw), np.sin(self.yaw)])
        reach = self.speed**2 / (2.0 * self.comfort_decel) + self.standstill_gap + self.size[:, 0] + 4.0
        rel = pos[None, :, :] - self.position[:, None, :]  # (A, A + P, 2)
        forward = rel[..., 0] * heading[:, None, 0] + rel[..., 1] * heading[:, None, 1]
        # the largest half extent of any agent bounds how far ahead a corridor hit can start
        bound = 0.5 * np.hypot(size[:, 0], size[:, 1]).max()
        me, other = np.nonzero((forward > 0.0) & (forward < reach[:, None] + bound))
        keep = me != other
        me, other = me[keep], other[keep]
        fwd = forward[me, other]
        lateral = rel[me, other, 1] * heading[me, 0] - rel[me, other, 0] * heading[me, 1]
        dyaw = yaw[other] - self.yaw[me]
        c, s = np.abs(np.cos(dyaw)), np.abs(np.sin(dyaw))
        along_extent = 0.5 * (c * size[other, 0] + s * size[other, 1])
        across_extent = 0.5 * (s * size[other, 0] + c * size[other, 1])
        in_corridor = (np.abs(lateral) < 0.5 * self.size[me, 1] + across_extent + YIELD_LATERAL_MARGIN) & (
            fwd - along_extent < reach[me]
        )
        me, other, fwd, along_extent = me[in_corridor], other[in_corridor], fwd[in_corridor], along_extent[in_corridor]
        sees = np.zeros((count, pos.shape[0]), dtype=bool)
        sees[me, other] = True
        # when two agents see each other, the one with the lower index has the right of way
        both_moving = other < count
        mutual = np.zeros(me.shape, dtype=bool)
        mutual[both_moving] = sees[other[both_moving], me[both_moving]]
        yields = ~(mutual & (me < other))
        gap = np.full(count, np.inf)
        np.minimum.at(gap, me[yields], (fwd - 0.5 * self.size[me, 0] - along_extent)[yields])
        return gap

    def _crossing_gap(self) -> np.ndarray:
        """(A,) for road users: distance ahead to the nearest pedestrian on the carriageway that a
        constant-velocity prediction brings within reach in CROSSING_HORIZON_S (turning vehicles see
        pedestrians their straight corridor misses); inf otherwise."""
        ped = np.nonzero(self.is_pedestrian & self.world.on_road(self.position))[0]
        road = np.nonzero(~self.is_pedestrian)[0]
        gap = np.full(self.speed.shape[0], np.inf)
        if ped.size == 0 or road.size == 0:
            return gap
        heading = np.column_stack([np.cos(self.yaw), np.sin(self.yaw)])
        velocity = self.speed[:, None] * heading
        rel_p = self.position[ped][None, :, :] - self.position[road][:, None, :]  # (R, Pd, 2)
        rel_v = velocity[ped][None, :, :] - velocity[road][:, None, :]
        speed_sq = np.maximum(np.einsum("ijk,ijk->ij", rel_v, rel_v), 1e-6)
        t_close = np.clip(-np.einsum("ijk,ijk->ij", rel_p, rel_v) / speed_sq, 0.0, CROSSING_HORIZON_S)
        closest = np.linalg.norm(rel_p + rel_v * t_close[..., None], axis=-1)
        clearance = 0.5 * (self.size[road, None, 1] + self.size[None, ped, 0]) + 1.0
        forward = np.einsum("ijk,ik->ij", rel_p, heading[road])
        ahead = forward - 0.5 * (self.size[road, None, 0] + self.size[None, ped, 0])
        conflict = (closest < clearance) & (forward > 0.0)
        gap[road] = np.where(conflict, np.maximum(ahead, 0.0), np.inf).min(axis=1)
        return gap

    def _pedestrian_must_wait(self) -> np.ndarray:
        """(A,) pedestrians standing off the carriageway whose next steps would meet a road user within
        CROSSING_HORIZON_S (constant-velocity closest approach): they wait at the kerb."""
        ped = np.nonzero(self.is_pedestrian)[0]
        road = np.nonzero(~self.is_pedestrian)[0]
        wait = np.zeros(self.speed.shape[0], dtype=bool)
        if ped.size == 0 or road.size == 0:
            return wait
        velocity = self.speed[:, None] * np.column_stack([np.cos(self.yaw), np.sin(self.yaw)])
        # the pedestrian is assumed to walk at its cruise speed, so one standing still still checks
        ped_velocity = self.cruise[ped, None] * np.column_stack([np.cos(self.yaw[ped]), np.sin(self.yaw[ped])])
        rel_p = self.position[road][None, :, :] - self.position[ped][:, None, :]
        rel_v = velocity[road][None, :, :] - ped_velocity[:, None, :]
        speed_sq = np.maximum(np.einsum("ijk,ijk->ij", rel_v, rel_v), 1e-6)
        t_close = np.clip(-np.einsum("ijk,ijk->ij", rel_p, rel_v) / speed_sq, 0.0, CROSSING_HORIZON_S)
        closest = np.linalg.norm(rel_p + rel_v * t_close[..., None], axis=-1)
        clearance = 0.5 * (self.size[ped, None, 0] + self.size[None, road, 0]) + 1.0
        ahead = self.position[ped] + 1.0 * np.column_stack([np.cos(self.yaw[ped]), np.sin(self.yaw[ped])])
        kerb = ~self.world.on_road(self.position[ped]) & self.world.on_road(ahead)
        wait[ped] = kerb & (closest < clearance).any(axis=1)
        return wait

    def step(self, dt: float) -> None:
        """Advance every moving agent by dt seconds."""
        rng, v = self.rng, self.speed
        count = v.shape[0]
        lookahead = np.clip(self.lookahead_gain * v + self.lookahead_min, self.lookahead_min, self.lookahead_max)
        target, _ = self._route_at(self.progress + lookahead)
        to_target = target - self.position
        distance = np.maximum(np.linalg.norm(to_target, axis=1), 0.1)
        alpha = np.arctan2(to_target[:, 1], to_target[:, 0]) - self.yaw
        alpha = np.arctan2(np.sin(alpha), np.cos(alpha))
        yaw_rate = np.where(self.is_pedestrian, PEDESTRIAN_HEADING_GAIN * alpha, v * 2.0 * np.sin(alpha) / distance)
        yaw_rate = np.clip(yaw_rate, -self.max_yaw_rate, self.max_yaw_rate)

        f = np.clip(self.progress / ROUTE_SPACING, 0, self.route_count - 1).astype(np.int64)
        desired = np.minimum(self.cruise, self.speed_profile[np.arange(count), f])
        desired = np.where(self.stop_timer > 0.0, 0.0, desired)
        gap = np.minimum(np.minimum(self._obstacle_gap(), self._junction_gap(f)), self._crossing_gap())
        gap = np.where(self._pedestrian_must_wait(), 0.0, gap)
        gap = np.where(self.ignore_timer > 0.0, np.inf, gap)
        following = np.sqrt(2.0 * self.comfort_decel * np.maximum(gap - self.standstill_gap, 0.0))
        blocked = following < desired
        desired = np.minimum(desired, following)
        desired = np.where(self.is_pedestrian, desired * np.maximum(np.cos(alpha), 0.0), desired)
        accel = np.clip(SPEED_GAIN * (desired - v), -self.max_decel, self.max_accel)
        v_new = np.maximum(v + accel * dt, 0.0)

        yaw_mid = self.yaw + 0.5 * yaw_rate * dt
        v_mid = 0.5 * (v + v_new)
        self.position = self.position + (v_mid * dt)[:, None] * np.column_stack([np.cos(yaw_mid), np.sin(yaw_mid)])
        _, tangent = self._route_at(self.progress)
        along = np.where(self.is_pedestrian, 1.0, np.maximum(np.cos(yaw_mid - tangent), 0.0))
        self.progress = self.progress + v_mid * dt * along
        self.yaw = self.yaw + yaw_rate * dt
        self.speed = v_new

        stuck = blocked & (v_new < 0.2)
        self.blocked_time = np.where(stuck, self.blocked_time + dt, 0.0)
        self.ignore_timer = np.maximum(self.ignore_timer - dt, 0.0)
        release = self.blocked_time > PATIENCE_S
        self.ignore_timer = np.where(release, IGNORE_S, self.ignore_timer)
        self.blocked_time = np.where(release, 0.0, self.blocked_time)

        redraw = rng.random(count) < self.cruise_redraw_rate * dt
        fresh = self.cruise_min + rng.random(count) * (self.cruise_max - self.cruise_min)
        self.cruise = np.where(redraw, fresh, self.cruise)
        start_stop = self.is_pedestrian & (self.stop_timer <= 0.0) & (rng.random(count) < PEDESTRIAN_STOP_RATE * dt)
        stop_length = rng.uniform(1.0, 5.0, size=count)
        self.stop_timer = np.where(start_stop, stop_length, np.maximum(self.stop_timer - dt, 0.0))

    def snapshot(self) -> AgentState:
        return AgentState(self.position.copy(), self.yaw.copy(), self.speed.copy())
