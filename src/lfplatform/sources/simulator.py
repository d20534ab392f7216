"""The ``simulator`` source: simulated scenes, generated once and cached as MCAP files.

Cache layout (one dataset per distinct sensor, simulator config, seed and scene counts)::

    <cache_dir>/<key>/config.json          what the key was computed from
    <cache_dir>/<key>/<split>/<split>_<i>.mcap
    <cache_dir>/<key>/<split>/manifest.json  written last, atomically: the split is complete

Every MCAP file is written atomically, so an interrupted generation leaves only complete files; the next run
keeps them and simulates the missing scenes only. A split without a manifest is never read. Generation of a
split holds an exclusive file lock, so concurrent processes (DDP ranks, parallel jobs) generate it once.

``config.json`` is written before any scene, and a folder is used only when its ``config.json`` equals the
options asked for: ``lfplatform data generate`` into a folder made with other options (or holding other files)
is refused, so two datasets are never mixed. The manifest records each file's size; a cached scene that is
missing, has another size, or fails to decode is named in a warning and simulated again from its seed.
Scene i of a split is simulated with seed ``seed * 10_000_000 + split_code * 1_000_000 + i`` (train 0,
val 1, test 2): splits never share a scene, and raising a count keeps the existing scenes.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any, Callable, Mapping

from lfplatform.atomic_files import remove_partials, write_text_atomic
from lfplatform.data.mcap import McapFormatError, read_scene, write_scene
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.sim import SimConfig, simulate_scenes
from lfplatform.data.structures import Scene
from lfplatform.registry import SOURCE
from lfplatform.sources.mcap import SPLITS, SourceConfigError, check_split

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
CONFIG = "config.json"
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
        self.simulated = 0  # scenes simulated by this object (generation and repairs)
        # progress(split, scenes done, scenes to simulate) after each scene a generation writes (data generate)
        self.progress: Callable[[str, int, int], None] | None = None

    def manifest(self, split: str) -> dict[str, Any] | None:
        path = self.root / split / MANIFEST
        if not path.is_file():
            return None
        try:
            with open(path) as stream:
                manifest = json.load(stream)
            if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), list):
                raise ValueError("not a manifest")
        except (OSError, ValueError) as exc:
            log.warning("manifest %s is unreadable (%s); generating the split's missing scenes again", path, exc)
            return None
        return manifest

    def check_folder(self) -> None:
        """Use this folder only for the dataset described by ``self.description``: refuse one whose
        ``config.json`` records other options, or that holds other files and no ``config.json``; write
        ``config.json`` before any scene (so an interrupted run is recognised by the next)."""
        self.root.mkdir(parents=True, exist_ok=True)
        wanted = json.loads(json.dumps(self.description, sort_keys=True))
        config_path = self.root / CONFIG
        folder = os.open(self.root, os.O_RDONLY)  # the lock is on the folder itself: nothing is left in it
        try:
            fcntl.flock(folder, fcntl.LOCK_EX)
            self._check_folder_locked(wanted, config_path)
        finally:
            os.close(folder)

    def _check_folder_locked(self, wanted: Any, config_path: Path) -> None:
        remove_partials(self.root)  # config.json's temporary of a killed run (only config.json is written here)
        if config_path.is_file():
            try:
                recorded = json.loads(config_path.read_text())
            except (OSError, ValueError) as exc:
                raise SourceConfigError(
                    f"{config_path} is unreadable ({exc}); delete the folder {self.root} and generate it again"
                ) from exc
            if recorded != wanted:
                raise SourceConfigError(
                    f"{self.root} holds a dataset made with other options ({_differences(recorded, wanted)}); "
                    "write it to a new or empty folder, or delete this one first"
                )
            return
        foreign = sorted(p.name for p in self.root.iterdir() if not _is_generation_leftover(p))
        if foreign:
            raise SourceConfigError(
                f"{self.root} is not empty and holds no lfplatform dataset (no {CONFIG}; found "
                f"{', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); choose a new or empty folder"
            )
        write_text_atomic(config_path, json.dumps(self.description, indent=1, sort_keys=True))

    def ensure(self, split: str) -> dict[str, Any]:
        """The split's manifest, generating the split first when it is incomplete and simulating again the
        scenes whose files are missing or have another size than recorded."""
        manifest = self.manifest(split)
        if manifest is not None and not self._damaged(split, manifest):
            return manifest
        self.check_folder()
        split_dir = self.root / split
        split_dir.mkdir(parents=True, exist_ok=True)
        with self._split_lock(split):
            manifest = self.manifest(split)  # another process may have finished it while we waited
            if manifest is None or self._damaged(split, manifest):
                manifest = self._generate(split, split_dir)
        return manifest

    def _split_lock(self, split: str):
        return _FileLock(self.root / f".{split}.lock")

    def _damaged(self, split: str, manifest: Mapping[str, Any]) -> list[str]:
        """Files of the manifest that are missing or whose size differs from the recorded one."""
        sizes = manifest.get("sizes") or [None] * len(manifest["files"])
        damaged = []
        for name, size in zip(manifest["files"], sizes):
            path = self.root / split / name
            actual = path.stat().st_size if path.is_file() else None
            if actual is None or (size is not None and actual != size):
                damaged.append(name)
        return damaged

    def repair(self, path: Path, error: Exception) -> None:
        """Simulate again the scene of ``path`` (it failed to decode: ``error``) and rewrite it atomically."""
        split = path.parent.name
        with self._split_lock(split):
            log.warning("cached scene %s is damaged (%s); simulating it again", path, error)
            manifest = self.manifest(split)
            if manifest is None or path.name not in manifest["files"]:
                raise SourceConfigError(f"{path} is not a file of the simulated dataset at {self.root}")
            index = manifest["files"].index(path.name)
            try:
                read_scene(path, sensor=self.sensor)  # another process may have repaired it while we waited
                return
            except McapFormatError:
                pass
            num_sweeps, size = self._simulate(split, [index])
            sizes = list(manifest.get("sizes") or [None] * len(manifest["files"]))
            sweeps = list(manifest["num_sweeps"])
            sizes[index], sweeps[index] = size[0], num_sweeps[index]
            manifest = {**manifest, "sizes": sizes, "num_sweeps": sweeps}
            write_text_atomic(path.parent / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))

    def _simulate(self, split: str, indices: list[int]) -> tuple[dict[int, int], list[int]]:
        """Simulate and write scenes ``indices`` of ``split``: ({index: sweeps}, [file sizes])."""
        split_dir = self.root / split
        seeds = [scene_seed(self.seed, split, i) for i in indices]
        num_sweeps, sizes = {}, []
        workers = self.workers if len(indices) > 1 else 1
        for i, scene in zip(indices, simulate_scenes(self.sim, self.sensor, seeds, workers=workers)):
            scene.name = f"{split}_{i:06d}"
            write_scene(scene, split_dir / _scene_file(split, i))
            num_sweeps[i] = len(scene.sweeps)
            sizes.append((split_dir / _scene_file(split, i)).stat().st_size)
            self.simulated += 1
            if self.progress is not None:
                self.progress(split, len(sizes), len(indices))
        return num_sweeps, sizes

    def _generate(self, split: str, split_dir: Path) -> dict[str, Any]:
        # under the split's lock no one else writes here: temporaries are what a killed writer left
        for temporary in remove_partials(split_dir):
            log.info("removed %s, left by an interrupted write", temporary)
        count = self.counts[split]
        previous = self.manifest(split)
        damaged = set(self._damaged(split, previous)) if previous is not None else set()
        for name in sorted(damaged):
            if (split_dir / name).is_file():
                log.warning("cached scene %s has another size than recorded; simulating it again", split_dir / name)
        missing = [i for i in range(count)
                   if not (split_dir / _scene_file(split, i)).is_file() or _scene_file(split, i) in damaged]
        if missing:
            log.info("simulating %d of %d %s scenes into %s", len(missing), count, split, split_dir)
        # sweep counts let the data module index samples without decoding every scene
        num_sweeps, new_sizes = self._simulate(split, missing)
        sizes = dict(zip(missing, new_sizes))
        for i in range(count):
            if i not in num_sweeps:  # written by an interrupted earlier run: decoded once, re-simulated if damaged
                path = split_dir / _scene_file(split, i)
                try:
                    num_sweeps[i] = len(read_scene(path, sensor=self.sensor).sweeps)
                except McapFormatError as exc:
                    log.warning("cached scene %s is damaged (%s); simulating it again", path, exc)
                    again, size = self._simulate(split, [i])
                    num_sweeps[i] = again[i]
                    sizes[i] = size[0]
                    continue
                sizes[i] = path.stat().st_size
        manifest = {
            "split": split,
            "files": [_scene_file(split, i) for i in range(count)],
            "num_sweeps": [num_sweeps[i] for i in range(count)],
            "seeds": [scene_seed(self.seed, split, i) for i in range(count)],
            "sizes": [sizes[i] for i in range(count)],
        }
        write_text_atomic(split_dir / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        return manifest


class _FileLock:
    """An exclusive ``flock`` on ``path`` (created), held within a ``with`` block."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> "_FileLock":
        self.stream = open(self.path, "w")
        fcntl.flock(self.stream, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stream.close()


def _is_generation_leftover(path: Path) -> bool:
    """What an interrupted generation leaves before config.json exists: lock files, empty split folders."""
    if path.name.startswith(".") and path.name.endswith((".lock", ".partial")):
        return True
    return path.is_dir() and path.name in SPLITS and not any(path.iterdir())


def _differences(recorded: Any, wanted: Any, prefix: str = "") -> str:
    """``seed: 0 in the folder, 1 asked for; ...`` for the leaves where two configs differ (first few)."""
    found: list[str] = []

    def walk(a: Any, b: Any, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                walk(a.get(name), b.get(name), f"{key}.{name}" if key else name)
        elif a != b:
            show = lambda v: json.dumps(v) if len(json.dumps(v)) <= 40 else json.dumps(v)[:37] + "..."  # noqa: E731
            found.append(f"{key}: {show(a)} in the folder, {show(b)} asked for")

    walk(recorded, wanted, prefix)
    return "; ".join(found[:3]) + (f"; and {len(found) - 3} more" if len(found) > 3 else "")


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
        self._manifests: dict[str, dict[str, Any]] = {}

    def _manifest(self, split: str) -> dict[str, Any]:
        """The split's manifest (generated and checked once per process)."""
        if split not in self._manifests:
            self._manifests[split] = self.dataset.ensure(split)
        return self._manifests[split]

    @property
    def root(self) -> Path:
        return self.dataset.root

    def scenes(self, split: str) -> list[Path]:
        """The split's MCAP files, generating the split on first use."""
        check_split(split)
        manifest = self._manifest(split)
        return [self.dataset.root / split / name for name in manifest["files"]]

    def num_sweeps(self, path: str | Path) -> int:
        """Sweeps in one of this source's files, from the split manifest."""
        path = Path(path)
        manifest = self._manifest(path.parent.name) if path.parent.name in SPLITS else None
        if manifest is None or path.name not in manifest["files"]:
            raise SourceConfigError(f"{path} is not a file of the simulated dataset at {self.dataset.root}")
        return int(manifest["num_sweeps"][manifest["files"].index(path.name)])

    def load(self, path: str | Path, require_labels: bool = True) -> Scene:
        """One cached scene; a file that fails to decode (truncated, corrupt) is simulated again, with a warning."""
        try:
            return read_scene(path, sensor=self.sensor, require_labels=require_labels)
        except McapFormatError as exc:
            if Path(path).parent.parent != self.dataset.root:
                raise
            self.dataset.repair(Path(path), exc)
            return read_scene(path, sensor=self.sensor, require_labels=require_labels)


def generate_dataset(source_options: Mapping[str, Any], sensor: SensorSpec, out_dir: str | Path,
                     stats: dict[str, int] | None = None,
                     progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Simulate every split of a simulator source's options into ``out_dir/<split>/`` (resumable).

    ``cache_dir`` in the options is ignored: ``out_dir`` is the dataset folder. A folder made with other options,
    or holding other files, is refused (:class:`SourceConfigError`); one made with these options is completed
    (missing or damaged scenes simulated again). Returns ``out_dir``, and fills ``stats`` with ``simulated`` and
    ``scenes`` counts; read the result back with the ``mcap`` source (``root: out_dir``,
    ``splits: {train: "train/*.mcap", ...}``). ``progress(split, done, total)`` is called after each scene
    simulated.
    """
    out_dir = Path(out_dir).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    options = {k: v for k, v in source_options.items() if k != "cache_dir"}
    dataset = _SimulatedDataset(out_dir, sensor, *_parse_options(options, sensor))
    dataset.check_folder()  # a folder made with other options, or holding other files, is refused
    dataset.progress = progress
    for split in SPLITS:
        dataset.ensure(split)
    if stats is not None:
        stats.update(simulated=dataset.simulated, scenes=sum(dataset.counts.values()))
    return out_dir

