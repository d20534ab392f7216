"""Procedural LiDAR simulator, the built-in default dataset: a city grid with traffic, ray cast by a
spinning LiDAR on a moving ego vehicle, delivered as labelled :class:`lfplatform.data.structures.Scene`."""

from lfplatform.data.sim.agents import Traffic
from lfplatform.data.sim.raycast import BoxSet, CylinderSet, RayHits, cast_rays
from lfplatform.data.sim.simulate import SimConfig, SimConfigError, simulate_scene, simulate_scenes
from lfplatform.data.sim.world import StaticStructures, WorldMap, build_structures

__all__ = [
    "BoxSet",
    "CylinderSet",
    "RayHits",
    "SimConfig",
    "SimConfigError",
    "StaticStructures",
    "Traffic",
    "WorldMap",
    "build_structures",
    "cast_rays",
    "simulate_scene",
    "simulate_scenes",
]
