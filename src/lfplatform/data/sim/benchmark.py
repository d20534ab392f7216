"""Throughput of the simulator: ``python -m lfplatform.data.sim.benchmark --sensor hdl32e --sweeps 40``.

Prints sweeps per second for one scene generated in this process (one core): overall (world building,
traffic warm-up and ray casting) and after setup (the per-sweep cost).
"""

from __future__ import annotations

import argparse
import time

from lfplatform.data.sensor import SENSOR_PRESETS, SensorSpec
from lfplatform.data.sim.simulate import SimConfig, simulate_scene


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensor", default="hdl32e", choices=sorted(SENSOR_PRESETS))
    parser.add_argument("--sweeps", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    sensor = SensorSpec.preset(args.sensor)
    config = SimConfig(num_sweeps=args.sweeps)
    start = time.perf_counter()
    simulate_scene(SimConfig(num_sweeps=1), sensor, args.seed)
    setup = time.perf_counter() - start  # world, traffic warm-up and one sweep
    start = time.perf_counter()
    scene = simulate_scene(config, sensor, args.seed)
    elapsed = time.perf_counter() - start
    points = sum(len(s) for s in scene.sweeps) / len(scene.sweeps)
    per_sweep = (elapsed - setup) / max(args.sweeps - 1, 1)
    print(
        f"{args.sensor} ({sensor.height} x {sensor.width}): {args.sweeps} sweeps in {elapsed:.2f} s = "
        f"{args.sweeps / elapsed:.1f} sweeps/s overall, {1.0 / per_sweep:.1f} sweeps/s after setup, "
        f"{points:.0f} points per sweep"
    )

if __name__ == "__main__":
    main()
