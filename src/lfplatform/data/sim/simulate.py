"""Scene generation: world + traffic + a spinning LiDAR on the ego vehicle -> labelled :class:`Scene`.

Per revolution the traffic is stepped in sub-steps of at most ``SimConfig.sim_step_s``; agent and ego poses
are interpolated to the capture time of every column (column c at c / W * sweep_duration), each column is
cast from the sensor pose at that time against the agents at that time, and the hits are expressed in the
sensor frame at the sweep start. Points are thus motion-compensated for the ego, while moving objects show
their real rolling-shutter smear.
"""

from __future__ import annotations

import math
import multiprocessing
from dataclasses import asdict, dataclass, fields
from functools import partial
from typing import Any, Iterable, Iterator

import numpy as np
import torch

from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import raycast
from lfplatform.data.sim.agents import AgentState, Traffic
from lfplatform.data.sim.world import WorldMap, build_structures
from lfplatform.data.structures import BoxLabels, Scene, Sweep
from lfplatform.errors import UserError
from lfplatform.geometry.projection import column_to_azimuth


class SimConfigError(UserError, ValueError):
    """Invalid simulator configuration; the message names the field and the fix."""


@dataclass
class SimConfig:
    """Parameters of the procedural world. Defaults give a busy urban scene (4 x 4 blocks of 50 m).

    Attributes:
        num_sweeps: recorded revolutions per scene.
        warmup_s: simulated seconds before recording so traffic settles (queues, turns, stops).
        block_size: metres between parallel road centre lines (>= 35).
        num_blocks: blocks per side of the road grid.
        max_ground_slope: largest ground gradient (rise over run) of a sloped scene.
        flat_ground_prob: probability that a scene's ground is flat.
        num_vehicles, num_bicycles, num_pedestrians: moving agents besides the ego.
        num_parked: parked cars (labelled vehicles with zero velocity), capped by the parking slots.
        num_buildings: buildings (capped by 4 lots per block, outer ring included).
        num_walls: low walls behind sidewalks.
        num_poles: poles on sidewalks.
        ego_speed_min, ego_speed_max: range of the ego's cruise speed, m/s.
        range_noise_std: Gaussian range noise, metres.
        dropout_prob: probability that a return is lost.
        intensity_noise_std: Gaussian noise on the [0, 1] intensity.
        sim_step_s: longest traffic integration step, seconds.
    """

    num_sweeps: int = 60
    warmup_s: float = 3.0
    block_size: float = 50.0
    num_blocks: int = 4
    max_ground_slope: float = 0.03
    flat_ground_prob: float = 0.3
    num_vehicles: int = 40
    num_parked: int = 50
    num_pedestrians: int = 60
    num_bicycles: int = 15
    num_buildings: int = 90
    num_walls: int = 20
    num_poles: int = 60
    ego_speed_min: float = 3.0
    ego_speed_max: float = 13.0
    range_noise_std: float = 0.02
    dropout_prob: float = 0.02
    intensity_noise_std: float = 0.03
    sim_step_s: float = 0.025

    def __post_init__(self) -> None:
        counts = ("num_sweeps", "num_blocks", "num_vehicles", "num_parked", "num_pedestrians", "num_bicycles",
                  "num_buildings", "num_walls", "num_poles")
        for name in counts:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise SimConfigError(f"SimConfig.{name} must be a non-negative integer, got {value!r}")
        if self.num_sweeps < 1 or self.num_blocks < 1:
            raise SimConfigError("SimConfig.num_sweeps and num_blocks must be at least 1")
        if self.block_size < 35.0:
            raise SimConfigError(f"SimConfig.block_size {self.block_size} m is too small; use at least 35 m")
        if not 0.0 <= self.ego_speed_min <= self.ego_speed_max:
            raise SimConfigError("SimConfig needs 0 <= ego_speed_min <= ego_speed_max (m/s)")
        for name in ("dropout_prob", "flat_ground_prob"):
            if not 0.0 <= getattr(self, name) < 1.0 + (name == "flat_ground_prob"):
                raise SimConfigError(f"SimConfig.{name} must be a probability in [0, 1), got {getattr(self, name)}")
        for name in ("warmup_s", "max_ground_slope", "range_noise_std", "intensity_noise_std"):
            if getattr(self, name) < 0.0:
                raise SimConfigError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_ground_slope > 0.1:
            raise SimConfigError(f"SimConfig.max_ground_slope {self.max_ground_slope} is not gentle; use <= 0.1")
        if self.sim_step_s <= 0.0:
            raise SimConfigError(f"SimConfig.sim_step_s must be > 0, got {self.sim_step_s}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SimConfig":
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise SimConfigError(f"unknown SimConfig keys {unknown}; valid keys: {', '.join(valid)}")
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class _Rig:
    """Sweep-invariant sensor quantities."""

    sensor: SensorSpec
    beam_directions: np.ndarray  # (H, W, 3) unit ray directions in the sensor frame
    column_times: np.ndarray  # (W,) capture time of each column after the sweep start


def _make_rig(sensor: SensorSpec) -> _Rig:
    width = sensor.width
    azimuth = column_to_azimuth(torch.arange(width), width).double().numpy()
    elevation = np.deg2rad(np.asarray(sensor.elevations_deg, dtype=np.float64))
    cos_el = np.cos(elevation)[:, None]
    sin_el = np.broadcast_to(np.sin(elevation)[:, None], (elevation.size, width))
    directions = np.stack([cos_el * np.cos(azimuth)[None, :], cos_el * np.sin(azimuth)[None, :], sin_el], axis=-1)
    return _Rig(sensor, directions, np.arange(width) / width * sensor.sweep_duration)


def _interpolate_states(
    states: list[AgentState], step: float, times: np.ndarray, agents: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """xy (T, N, 2) and yaw (T, N) of the agents with indices ``agents`` (N,) at ``times`` (T,), from
    snapshots taken every ``step`` seconds (at least two)."""
    position = np.stack([s.position[agents] for s in states])
    yaw = np.stack([s.yaw[agents] for s in states])
    f = np.clip(times / step, 0.0, len(states) - 1.0)
    k0 = np.minimum(np.floor(f).astype(np.int64), len(states) - 2)
    k1 = k0 + 1
    w = f - k0
    xy = (1.0 - w)[:, None, None] * position[k0] + w[:, None, None] * position[k1]
    heading = (1.0 - w)[:, None] * yaw[k0] + w[:, None] * yaw[k1]
    return xy, heading


def _vehicle_poses(world: WorldMap, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T, 4, 4) upright vehicle -> world poses on the ground from xy (T, 2) and yaw (T,)."""
    pose = np.zeros((xy.shape[0], 4, 4))
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = c, -s, s, c
    pose[:, 2, 2] = pose[:, 3, 3] = 1.0
    pose[:, :2, 3] = xy
    pose[:, 2, 3] = world.ground_height(xy)
    return pose


def _render_sweep(
    world: WorldMap,
    traffic: Traffic,
    states: list[AgentState],
    step: float,
    static_boxes: raycast.BoxSet,
    poles: raycast.CylinderSet,
    rig: _Rig,
    config: SimConfig,
    rng: np.random.Generator,
    timestamp: float,
) -> tuple[Sweep, BoxLabels]:
    sensor = rig.sensor
    height, width = rig.beam_directions.shape[:2]
    # only agents that can come within range during the sweep are posed per column and cast
    reach = sensor.max_range + 2.0 * traffic.cruise_max.max() * sensor.sweep_duration + 10.0
    near = np.nonzero(np.linalg.norm(states[0].position - states[0].position[0], axis=1) < reach)[0]
    xy, yaw = _interpolate_states(states, step, rig.column_times, near)  # (W, N, 2), (W, N); ego first

    sensor_poses = _vehicle_poses(world, xy[:, 0], yaw[:, 0]) @ sensor.mount_matrix  # (W, 4, 4)
    origins = sensor_poses[:, :3, 3]
    directions = np.einsum("wij,hwj->hwi", sensor_poses[:, :3, :3], rig.beam_directions)

    others = near[1:]
    agent_size = traffic.size[others]
    agent_z = world.ground_height(xy[:, 1:]) + 0.5 * agent_size[None, :, 2]
    moving = raycast.BoxSet(
        centers=np.concatenate([xy[:, 1:], agent_z[..., None]], axis=-1),
        yaws=yaw[:, 1:],
        half_sizes=0.5 * agent_size,
        albedo=traffic.albedo[others],
        track_id=(others - 1).astype(np.int64),
    )
    hits = raycast.cast_rays(
        origins, directions, world.ground_normal(), 0.0, [static_boxes, moving], poles, sensor.max_range
    )

    noise = rng.normal(0.0, config.range_noise_std, size=(height, width)) if config.range_noise_std > 0 else 0.0
    measured = hits.distance + noise
    kept_by_dropout = rng.random((height, width)) >= config.dropout_prob
    world_points = origins[None] + directions * np.where(np.isfinite(measured), measured, 0.0)[..., None]
    world_to_start = np.linalg.inv(sensor_poses[0])
    start_points = world_points @ world_to_start[:3, :3].T + world_to_start[:3, 3]
    start_range = np.linalg.norm(start_points, axis=-1)
    keep = (
        np.isfinite(measured)
        & (measured >= sensor.min_range)
        & (measured <= sensor.max_range)
        & (start_range >= sensor.min_range)
        & (start_range <= sensor.max_range)
        & kept_by_dropout
    )
    intensity_noise = rng.normal(0.0, config.intensity_noise_std, size=(height, width))

    # points in capture order: column by column, top beam first
    keep_t = keep.T
    rows = np.broadcast_to(np.arange(height)[None, :], (width, height))[keep_t]
    cols = np.broadcast_to(np.arange(width)[:, None], (width, height))[keep_t]
    p_world = world_points[rows, cols]
    p_start = start_points[rows, cols]
    kind = hits.kind[rows, cols]
    on_road, ground_albedo = world.surface(p_world[:, :2])
    albedo = np.where(kind == raycast.KIND_GROUND, ground_albedo, hits.albedo[rows, cols])
    incidence = np.abs(np.einsum("ij,ij->i", directions[rows, cols], hits.normal[rows, cols]))
    intensity = np.clip(albedo * (0.35 + 0.65 * incidence) + intensity_noise[rows, cols], 0.0, 1.0)

    sweep = Sweep(
        points=np.column_stack([p_start, intensity]).astype(np.float32),
        ring=(height - 1 - rows).astype(np.int16),
        time=rig.column_times[cols].astype(np.float32),
        timestamp=float(timestamp),
        sensor_to_world=sensor_poses[0].copy(),
        fields={
            "height_above_ground": (p_world[:, 2] - world.ground_height(p_world[:, :2])).astype(np.float32),
            "on_road": on_road.astype(np.float32),
        },
    )
    labels = _labels(world, traffic, states[0], world_to_start, hits.track_id[rows, cols], sensor.max_range)
    return sweep, labels


def _labels(
    world: WorldMap,
    traffic: Traffic,
    state: AgentState,
    world_to_start: np.ndarray,
    point_track: np.ndarray,
    max_range: float,
) -> BoxLabels:
    """Boxes of every agent (moving and parked) within max_range of the sensor at the sweep start."""
    xy = np.concatenate([state.position[1:], traffic.parked_position])
    yaw = np.concatenate([state.yaw[1:], traffic.parked_yaw])
    speed = np.concatenate([state.speed[1:], np.zeros(traffic.parked_yaw.shape[0])])
    size = np.concatenate([traffic.size[1:], traffic.parked_size])
    class_id = np.concatenate([traffic.class_id[1:], np.ones(traffic.parked_yaw.shape[0], dtype=np.int64)])
    track_id = np.arange(xy.shape[0], dtype=np.int64)

    centre_world = np.column_stack([xy, world.ground_height(xy) + 0.5 * size[:, 2]])
    rotation = world_to_start[:3, :3]
    centre = centre_world @ rotation.T + world_to_start[:3, 3]
    heading = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)]) @ rotation.T
    velocity = (speed[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)])) @ rotation.T
    near = np.linalg.norm(centre, axis=1) <= max_range
    counts = np.bincount(point_track[point_track >= 0], minlength=xy.shape[0])
    yaw_start = np.arctan2(heading[:, 1], heading[:, 0])
    boxes = np.column_stack([centre, size, yaw_start])
    return BoxLabels(
        boxes=boxes[near].astype(np.float32),
        class_id=class_id[near],
        track_id=track_id[near],
        velocity=velocity[near, :2].astype(np.float32),
        num_points=counts[near].astype(np.int64),
        point_track=point_track.astype(np.int64),
    )


def simulate_scene(config: SimConfig, sensor: SensorSpec, seed: int) -> Scene:
    """Generate one labelled scene; the same (config, sensor, seed) gives bit-identical arrays."""
    if not isinstance(config, SimConfig):
        raise SimConfigError(
            f"config must be a SimConfig (use SimConfig.from_dict for dicts), got {type(config).__name__}"
        )
    rng = np.random.default_rng(seed)
    slope = 0.0 if rng.random() < config.flat_ground_prob else rng.uniform(0.0, config.max_ground_slope)
    slope_direction = rng.uniform(-np.pi, np.pi)
    gradient = slope * np.array([np.cos(slope_direction), np.sin(slope_direction)])
    world = WorldMap(config.block_size, config.num_blocks, gradient)
    structures = build_structures(world, rng, config.num_buildings, config.num_walls, config.num_poles)
    world.structures = structures

    sweep_duration = sensor.sweep_duration
    substeps = max(1, math.ceil(sweep_duration / config.sim_step_s - 1e-9))
    step = sweep_duration / substeps
    warmup_steps = int(round(config.warmup_s / step))
    traffic = Traffic(
        world,
        rng,
        config.num_vehicles,
        config.num_bicycles,
        config.num_pedestrians,
        config.num_parked,
        duration_s=(warmup_steps + (config.num_sweeps + 1) * substeps) * step,
        ego_speed_range=(config.ego_speed_min, config.ego_speed_max),
    )

    moving_count = traffic.size.shape[0] - 1
    parked_xy = traffic.parked_position
    parked_z = world.ground_height(parked_xy) + 0.5 * traffic.parked_size[:, 2]
    static_boxes = raycast.BoxSet(
        centers=np.concatenate([structures.box_centers, np.column_stack([parked_xy, parked_z])])[None],
        yaws=np.concatenate([structures.box_yaws, traffic.parked_yaw])[None],
        half_sizes=np.concatenate([structures.box_half_sizes, 0.5 * traffic.parked_size]),
        albedo=np.concatenate([structures.box_albedo, traffic.parked_albedo]),
        track_id=np.concatenate(
            [np.full(structures.box_yaws.shape[0], -1, np.int64), moving_count + np.arange(parked_xy.shape[0])]
        ),
    )
    poles = raycast.CylinderSet(
        xy=structures.pole_xy,
        radius=structures.pole_radius,
        z_bottom=structures.pole_z_bottom,
        z_top=structures.pole_z_top,
        albedo=structures.pole_albedo,
    )
    rig = _make_rig(sensor)

    for _ in range(warmup_steps):
        traffic.step(step)
    sweeps, labels = [], []
    for index in range(config.num_sweeps):
        states = [traffic.snapshot()]
        for _ in range(substeps):
            traffic.step(step)
            states.append(traffic.snapshot())
        sweep, label = _render_sweep(
            world, traffic, states, step, static_boxes, poles, rig, config, rng, index * sweep_duration
        )
        sweeps.append(sweep)
        labels.append(label)
    return Scene(
        name=f"sim_{seed}",
        sensor=sensor,
        sweeps=sweeps,
        labels=labels,
        metadata={"generator": config.to_dict(), "seed": seed},
    )


def simulate_scenes(
    config: SimConfig, sensor: SensorSpec, seeds: Iterable[int], workers: int = 2
) -> Iterator[Scene]:
    """Generate scenes for ``seeds`` in ``workers`` spawned processes, yielded in seed order.

    ``workers <= 1`` generates them inline. Scripts that use workers > 1 need the usual
    ``if __name__ == "__main__":`` guard, since worker processes are spawned.
    """
    seeds = [int(s) for s in seeds]
    if workers <= 1 or len(seeds) <= 1:
        for seed in seeds:
            yield simulate_scene(config, sensor, seed)
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(processes=min(workers, len(seeds))) as pool:
        yield from pool.imap(partial(simulate_scene, config, sensor), seeds, chunksize=1)
