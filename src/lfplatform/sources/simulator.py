"""The ``simulator`` source: simulated scenes, generated once and cached as MCAP files.

Cache layout (one dataset per distinct sensor, simulator config, seed and scene counts)::

    <cache_dir>/<key>/config.json          what the key was computed from
    <cache_dir>/<key>/<split>/<split>_<i>.mcap
    <cache_dir>/<key>/<split>/manifest.json  written last, atomically: the split is complete

Every MCAP file is written atomically, so an interrupted generation leaves only complete files; the next run
keeps them and simulates the missing scenes only. A split without a manifest is never read. Generation of a
split holds an exclusive file lock, so concurrent processes (DDP ranks, parallel jobs) generate it once.
Scene i of a split is simulated with seed ``seed * 10_000_000 + split_code * 1_000_000 + i`` (train 0,
val 1, test 2): splits never share a scene, and raising a count keeps the existing scenes.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Mapping

from lfplatform.atomic_files import write_text_atomic
from lfplatform.data.mcap_io import read_scene, write_scene
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scenes
from lfplatform.data.structures import Scene
from lfplatform.registry import SOURCE
from lfplatform.sources.mcap import SPLITS, SourceConfigError, check_split

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
CACHE_FORMAT = 1
SPLIT_CODES = {split: code for code, split in enumerate(SPLITS)}
SCENES_PER_SPLIT_LIMIT = 1_000_000


def scene_seed(seed: int, split: str, index: int) -> int:
    """The simulator seed of scene ``index`` of ``split``."""
    return seed * 10 * SCENES_PER_SPLIT_LIMIT + SPLIT_CODES[split] * SCENES_PER_SPLIT_LIMIT + index


def _scene_file(split: str, index: int) -> str:
    return f"{split}_{index:06d}.mcap"


class _SimulatedDataset:
    """Generation and lookup of one dataset folder (``<root>/<split>/...``)."""

    def __init__(self, root: Path, sensor: SensorSpec, sim: SimConfig, seed: int, counts: Mapping[str, int],
                 workers: int, description: dict[str, Any]) -> None:
        self.root, self.sensor, self.sim, self.seed = root, sensor, sim, seed
        self.counts, self.workers, self.description = dict(counts), workers, description

    def manifest(self, split: str) -> dict[str, Any] | None:
        path = self.root / split / MANIFEST
        if not path.is_file():
            return None
        with open(path) as stream:
            return json.load(stream)

    def ensure(self, split: str) -> dict[str, Any]:
        """The split's manifest, generating the split first when it is incomplete."""
        manifest = self.manifest(split)
        if manifest is not None:
            return manifest
        split_dir = self.root / split
        split_dir.mkdir(parents=True, exist_ok=True)
        with open(self.root / f".{split}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            manifest = self.manifest(split)  # another process may have finished it while we waited
            if manifest is None:
                manifest = self._generate(split, split_dir)
        return manifest

    def _generate(self, split: str, split_dir: Path) -> dict[str, Any]:
        config_path = self.root / "config.json"
        if not config_path.is_file():
            write_text_atomic(config_path, json.dumps(self.description, indent=1, sort_keys=True))
        count = self.counts[split]
        missing = [i for i in range(count) if not (split_dir / _scene_file(split, i)).is_file()]
        if missing:
            log.info("simulating %d of %d %s scenes into %s", len(missing), count, split, split_dir)
        seeds = [scene_seed(self.seed, split, i) for i in missing]
        # sweep counts let the data module index samples without decoding every scene
        num_sweeps: dict[int, int] = {}
        for i, scene in zip(missing, simulate_scenes(self.sim, self.sensor, seeds, workers=self.workers)):
            scene.name = f"{split}_{i:06d}"
            write_scene(scene, split_dir / _scene_file(split, i))
            num_sweeps[i] = len(scene.sweeps)
        for i in range(count):
            if i not in num_sweeps:  # written by an interrupted earlier run
                num_sweeps[i] = len(read_scene(split_dir / _scene_file(split, i), sensor=self.sensor).sweeps)
        manifest = {
            "split": split,
            "files": [_scene_file(split, i) for i in range(count)],
            "num_sweeps": [num_sweeps[i] for i in range(count)],
            "seeds": [scene_seed(self.seed, split, i) for i in range(count)],
        }
        write_text_atomic(split_dir / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        return manifest


def _parse_options(options: Mapping[str, Any], sensor: SensorSpec) -> tuple[SimConfig, int, dict[str, int], int, dict[str, Any]]:
    """(sim config, seed, counts per split, workers, description hashed into the cache key)."""
    known = {"num_scenes", "seed", "workers", "cache_dir", "sim"}
    unknown = set(options) - known
    if unknown:
        raise SourceConfigError(f"unknown simulator source options {sorted(unknown)}; expected a subset of {sorted(known)}")
    counts = dict(options.get("num_scenes") or {})
    if set(counts) != set(SPLITS) or any(not isinstance(n, int) or not 0 < n < SCENES_PER_SPLIT_LIMIT for n in counts.values()):
        raise SourceConfigError(
            f"simulator num_scenes must give train, val and test counts in [1, {SCENES_PER_SPLIT_LIMIT}), got {counts}"
        )
    seed = options.get("seed", 0)
    workers = options.get("workers", 2)
    if not isinstance(seed, int) or seed < 0 or not isinstance(workers, int) or workers < 1:
        raise SourceConfigError(f"simulator needs an integer seed >= 0 and workers >= 1, got seed={seed}, workers={workers}")
    sim = SimConfig.from_dict(dict(options.get("sim") or {}))
    description = {
        "format": CACHE_FORMAT,
        "sensor": sensor.to_dict(),
        "sim": sim.to_dict(),
        "seed": seed,
        "num_scenes": {split: counts[split] for split in SPLITS},
    }
    return sim, seed, counts, workers, description


def dataset_key(description: Mapping[str, Any]) -> str:
    """Short stable hash of what a simulated dataset is made from."""
    return hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()[:16]


@SOURCE.register("simulator")
class SimulatorSource:
    """Simulated scenes (see the module docstring for the cache layout).

    Args:
        num_scenes: scenes per split, ``{train: n, val: n, test: n}``.
        seed: dataset seed (scene seeds derive from it).
        workers: simulator processes.
        cache_dir: folder of cached datasets.
        sim: :class:`~lfplatform.data.sim.SimConfig` fields.
        sensor: the simulated LiDAR.
    """

    def __init__(self, sensor: SensorSpec, cache_dir: str | Path | None = None, **options: Any) -> None:
        if not cache_dir:
            raise SourceConfigError("simulator source needs data.source.cache_dir (a folder for generated scenes)")
        sim, seed, counts, workers, description = _parse_options(options, sensor)
        root = Path(cache_dir).expanduser() / dataset_key(description)
        self.dataset = _SimulatedDataset(root, sensor, sim, seed, counts, workers, description)
        self.sensor = sensor

    @property
    def root(self) -> Path:
        return self.dataset.root

    def scenes(self, split: str) -> list[Path]:
        """The split's MCAP files, generating the split on first use."""
        check_split(split)
        manifest = self.dataset.ensure(split)
        return [self.dataset.root / split / name for name in manifest["files"]]

    def num_sweeps(self, path: str | Path) -> int:
        """Sweeps in one of this source's files, from the split manifest."""
        path = Path(path)
        manifest = self.dataset.ensure(path.parent.name) if path.parent.name in SPLITS else None
        if manifest is None or path.name not in manifest["files"]:
            raise SourceConfigError(f"{path} is not a file of the simulated dataset at {self.dataset.root}")
        return int(manifest["num_sweeps"][manifest["files"].index(path.name)])

    def load(self, path: str | Path, require_labels: bool = True) -> Scene:
        return read_scene(path, sensor=self.sensor, require_labels=require_labels)


def generate_dataset(source_options: Mapping[str, Any], sensor: SensorSpec, out_dir: str | Path) -> Path:
    """Simulate every split of a simulator source's options into ``out_dir/<split>/`` (resumable).

    ``cache_dir`` in the options is ignored: ``out_dir`` is the dataset folder. Returns ``out_dir``; read the
    result back with the ``mcap`` source (``root: out_dir``, ``splits: {train: "train/*.mcap", ...}``).
    """
    out_dir = Path(out_dir).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    options = {k: v for k, v in source_options.items() if k != "cache_dir"}
    dataset = _SimulatedDataset(out_dir, sensor, *_parse_options(options, sensor))
    for split in SPLITS:
        dataset.ensure(split)
    return out_dir

