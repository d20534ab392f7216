"""The Lightning DataModule: a source's scenes -> multi-sweep samples -> Batches.

Samples are (scene, current sweep) pairs. Scenes are decoded lazily in each worker and kept in a small LRU
cache (``cache_scenes`` per worker), and the builder keeps an LRU of per-sweep range images
(``cache_sweeps``, used for un-augmented samples), so that an epoch is not dominated by MCAP decoding.

Training skips a sample whose scene fails to load (``McapFormatError``, or a file that no longer holds the
sweeps it was indexed with): it logs a warning with the running count of skipped samples of that process
and leaves the sample out of its batch. Validation, test and predict raise instead.
"""

from __future__ import annotations

import functools
import logging
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from lfplatform.data.augment import AugmentConfig
from lfplatform.data.batch import Batch
from lfplatform.data.mcap import McapFormatError, read_scene
from lfplatform.data.sampling import SceneBlockSampler
from lfplatform.data.samples import SampleBuilder
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import Scene
from lfplatform.errors import UserError
from lfplatform.registry import SOURCE

log = logging.getLogger(__name__)

SPLITS: tuple[str, ...] = ("train", "val", "test")
STAGE_SPLITS: dict[str, tuple[str, ...]] = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}


class DataConfigError(UserError, ValueError):
    """A data config value is missing, unknown or out of range."""


class SceneLoadError(UserError, ValueError):
    """A scene cannot be used as indexed (every sample of a batch failed, or a file changed under us)."""


def resolve_sensor(sensor_cfg: str | Mapping[str, Any] | SensorSpec) -> SensorSpec:
    """A SensorSpec from a preset name or a dict of SensorSpec fields."""
    if isinstance(sensor_cfg, SensorSpec):
        return sensor_cfg
    try:
        if isinstance(sensor_cfg, str):
            return SensorSpec.preset(sensor_cfg)
        if isinstance(sensor_cfg, Mapping):
            return SensorSpec.from_dict(dict(sensor_cfg))
    except (TypeError, ValueError) as exc:
        raise DataConfigError(f"data.sensor: {exc}") from exc
    raise DataConfigError(f"data.sensor must be a preset name or a dict of SensorSpec fields, got {sensor_cfg!r}")


def describe_sensor(sensor: SensorSpec) -> str:
    """``'small' (32 beams x 512 columns, 10 Hz, 1-70 m)``."""
    return (f"'{sensor.name}' ({sensor.height} beams x {sensor.width} columns, {sensor.rotation_hz:g} Hz, "
            f"{sensor.min_range:g}-{sensor.max_range:g} m)")


def same_sensor(a: SensorSpec, b: SensorSpec) -> bool:
    """Whether two sensors give the same range images: every field but the name, floats to rounding."""
    if a.width != b.width or a.height != b.height:
        return False
    floats = lambda s: np.array([*s.elevations_deg, s.rotation_hz, s.max_range, s.min_range, *s.mount])  # noqa: E731
    return bool(np.allclose(floats(a), floats(b), rtol=1e-9, atol=1e-6))


def check_scene_sensor(path: Path, scene: Scene, sensor: SensorSpec) -> None:
    """Refuse a scene recorded with another sensor than ``sensor`` (a log's ``lfplatform.sensor`` metadata
    wins over the config when it is read, so the range images would be built for the wrong beams and columns)."""
    if not isinstance(scene.sensor, SensorSpec) or same_sensor(scene.sensor, sensor):
        return
    from lfplatform.data.sensor import SENSOR_PRESETS

    preset = next((name for name, spec in SENSOR_PRESETS.items() if same_sensor(spec, scene.sensor)), None)
    fix = f"data.sensor={preset}" if preset else "data.sensor={...the log's lfplatform.sensor fields...}"
    raise DataConfigError(
        f"{path} was recorded with sensor {describe_sensor(scene.sensor)} (its lfplatform.sensor metadata) but "
        f"data.sensor is {describe_sensor(sensor)}; set {fix} or convert the log"
    )


def check_scene_rings(path: Path, scene: Scene, sensor: SensorSpec) -> None:
    """A scene whose ring (beam) indices do not fit the sensor's beams cannot form range images."""
    for index, sweep in enumerate(scene.sweeps):
        if sweep.ring is None or len(sweep.ring) == 0:
            continue
        ring = np.asarray(sweep.ring)
        low, high = int(ring.min()), int(ring.max())
        if low < 0 or high >= sensor.height:
            bad = high if high >= sensor.height else low
            raise SceneLoadError(
                f"{path} sweep {index} has ring index {bad} outside [0, {sensor.height}) of sensor "
                f"{describe_sensor(sensor)}; the log comes from another sensor or its ring field is wrong"
            )


class SceneSampleDataset(Dataset):
    """Samples over (scene file, current sweep index) pairs.

    Args:
        paths: scene files.
        load: ``load(path) -> Scene``.
        builder: makes the samples.
        num_sweeps: optional ``num_sweeps(path) -> int`` that knows a scene's length without decoding it;
            without it every scene is decoded once here to find its samples.
        labelled_sweeps: optional ``labelled_sweeps(path) -> (N,) bool`` per-sweep label flags (None for an
            unlabelled scene) of sources that label only some sweeps, known without decoding (with
            ``num_sweeps``); samples then sit on labelled sweeps (:meth:`SampleBuilder.indices_for`).
        augment: random augmentation per sample (training), or None.
        skip_failures: leave out samples whose scene fails to load instead of raising (training).
        cache_scenes: decoded scenes kept per process.
        sample_stride: keep every n-th sample of each scene (1: all); a cheaper validation over every scene.
    """

    def __init__(
        self,
        paths: Sequence[Path],
        load: Callable[[Path], Scene],
        builder: SampleBuilder,
        num_sweeps: Callable[[Path], int] | None = None,
        labelled_sweeps: Callable[[Path], Sequence[bool] | None] | None = None,
        augment: AugmentConfig | None = None,
        skip_failures: bool = False,
        cache_scenes: int = 4,
        sample_stride: int = 1,
    ) -> None:
        if int(sample_stride) < 1:
            raise DataConfigError(f"sample stride must be >= 1 (1: every sample), got {sample_stride}")
        self.paths = [Path(p) for p in paths]
        self.load = load
        self.builder = builder
        self.augment = augment if augment is not None and augment.enabled else None
        self.skip_failures = skip_failures
        self.cache_scenes = max(int(cache_scenes), 1)
        self.skipped = 0
        self._scenes: OrderedDict[int, Scene] = OrderedDict()
        self._failed: set[int] = set()
        self._failures: dict[int, str] = {}
        self._names: dict[str, int] = {}

        scene_ids, sweep_ids = [], []
        for scene_id, path in enumerate(self.paths):
            try:
                if num_sweeps is None:
                    indices = np.asarray(builder.sample_indices(self._checked(scene_id, self.load(path))),
                                         dtype=np.int64)
                else:
                    labelled = labelled_sweeps(path) if labelled_sweeps is not None else None
                    indices = np.asarray(builder.indices_for(num_sweeps(path), labelled), dtype=np.int64)
            except (McapFormatError, SceneLoadError) as exc:
                if not skip_failures:
                    raise
                self._record_failure(scene_id, exc)
                continue
            indices = indices[:: int(sample_stride)]
            scene_ids.append(np.full(len(indices), scene_id))
            sweep_ids.append(indices)
        self.scene_ids = np.concatenate(scene_ids).astype(np.int64) if scene_ids else np.zeros(0, np.int64)
        self.sweep_ids = np.concatenate(sweep_ids).astype(np.int64) if sweep_ids else np.zeros(0, np.int64)
        if len(self.scene_ids) == 0 and self._failures:
            first = min(self._failures)
            raise DataConfigError(
                f"no samples: {len(self._failures)} of {len(self.paths)} scene(s) failed to load and the rest give no "
                f"{builder.num_sweeps}-sweep sample; first failure: {self._failures[first]}"
            )
        if len(self.scene_ids) == 0:
            raise DataConfigError(
                f"no samples: {len(self.paths)} scene(s) give no {builder.num_sweeps}-sweep sample; use longer scenes "
                "or fewer num_sweeps"
            )

    def __len__(self) -> int:
        return int(len(self.scene_ids))

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_scenes"] = OrderedDict()
        return state

    def _checked(self, scene_id: int, scene: Scene) -> Scene:
        """The scene, after checking that it fits the sensor and that no other scene of this dataset has its
        name (frame ids are ``<scene name>:<sweep>``: two scenes of one name would be scored as one)."""
        path = self.paths[scene_id]
        check_scene_sensor(path, scene, self.builder.sensor)
        check_scene_rings(path, scene, self.builder.sensor)
        other = self._names.setdefault(scene.name, scene_id)
        if other != scene_id:
            raise DataConfigError(
                f"{self.paths[other]} and {path} both hold scene '{scene.name}' (the lfplatform.scene metadata name, "
                "else the file name): their frames would be scored as one; give each log its own scene name"
            )
        return scene

    def _record_failure(self, scene_id: int, error: Exception) -> None:
        self._failures.setdefault(scene_id, str(error))
        self._failed.add(scene_id)
        self.skipped += 1
        log.warning("skipping a sample of %s (%s); %d sample(s) skipped so far in this process",
                    self.paths[scene_id], error, self.skipped)

    def _scene(self, scene_id: int) -> Scene:
        if scene_id in self._scenes:
            self._scenes.move_to_end(scene_id)
            return self._scenes[scene_id]
        scene = self._checked(scene_id, self.load(self.paths[scene_id]))
        self._scenes[scene_id] = scene
        if len(self._scenes) > self.cache_scenes:
            self._scenes.popitem(last=False)
        return scene

    def __getitem__(self, item: int) -> dict[str, Any] | None:
        scene_id, sweep_index = int(self.scene_ids[item]), int(self.sweep_ids[item])
        if scene_id in self._failed:
            self.skipped += 1
            return None
        try:
            scene = self._scene(scene_id)
            if sweep_index >= len(scene.sweeps):
                raise SceneLoadError(
                    f"{self.paths[scene_id]} now holds {len(scene.sweeps)} sweeps, fewer than when it was indexed; "
                    "regenerate the data set or clear its cache"
                )
        except (McapFormatError, SceneLoadError) as exc:
            if not self.skip_failures:
                raise
            self._record_failure(scene_id, exc)
            return None
        augmentation = None
        if self.augment is not None:
            # torch's generator is seeded per worker and per epoch by the DataLoader (and by seed_everything)
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))
            augmentation = self.augment.sample(rng)
        return self.builder.build(scene, sweep_index, augmentation=augmentation)


class SampleCollator:
    """DataLoader ``collate_fn``: drops skipped (None) samples and collates the rest into a Batch."""

    def __init__(self, builder: SampleBuilder) -> None:
        self.builder = builder

    def __call__(self, samples: Sequence[dict[str, Any] | None]) -> Batch:
        kept = [sample for sample in samples if sample is not None]
        if not kept:
            raise SceneLoadError(
                f"all {len(samples)} samples of a batch failed to load; check the warnings above for the broken files"
            )
        return self.builder.collate(kept)


class LoaderWorkerInit:
    """DataLoader ``worker_init_fn`` that adds ``nice`` niceness to the worker, so that on a machine with few
    cores the workers do not pre-empt the training process's intra-op threads. It also runs Lightning's worker
    seeding where ``seed_everything(workers=True)`` asked for it (Lightning adds its own only to loaders
    without a ``worker_init_fn``)."""

    def __init__(self, nice: int) -> None:
        self.nice = int(nice)

    def __call__(self, worker_id: int) -> None:
        if os.environ.get("PL_SEED_WORKERS") == "1":
            from lightning.fabric.utilities.seed import pl_worker_init_function

            pl_worker_init_function(worker_id)
        try:
            os.nice(self.nice)
        except OSError:  # not permitted here: run at the parent's priority
            pass


class LaserFlowDataModule(L.LightningDataModule):
    """Data for fit / validate / test / predict (see :meth:`from_config` for the config keys).

    ``predict_split`` (default ``test``) names the split that ``predict`` runs over, or an MCAP file.
    ``loader_worker_nice`` is the niceness the loader workers add to themselves (``trainer.runtime.loader_nice``,
    set by the training commands).
    """

    loader_worker_nice: int = 0

    def __init__(
        self,
        sensor: SensorSpec,
        source: Mapping[str, Any],
        num_sweeps: int = 5,
        future_steps: int = 6,
        future_interval: float = 0.5,
        map_channels: bool = True,
        min_points: int = 1,
        batch_size: int = 4,
        num_workers: int = 2,
        augment: AugmentConfig | None = None,
        cache_scenes: int = 8,
        cache_sweeps: int = 64,
        shuffle_block_scenes: int = 0,
        val_sample_stride: int = 1,
        test_sample_stride: int = 1,
    ) -> None:
        super().__init__()
        if batch_size < 1 or num_workers < 0:
            raise DataConfigError(f"need batch_size >= 1 and num_workers >= 0, got {batch_size} and {num_workers}")
        source = dict(source)
        if "name" not in source:
            raise DataConfigError("data.source needs a name (simulator, mcap or a plugin's source)")
        self.source_name = source.pop("name")
        self.source_options = source
        self._sensor = sensor
        self.augment = augment or AugmentConfig()
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.cache_scenes = int(cache_scenes)
        if shuffle_block_scenes < 0:
            raise DataConfigError(f"data.shuffle_block_scenes must be >= 0 (0: uniform shuffle), got {shuffle_block_scenes}")
        self.shuffle_block_scenes = int(shuffle_block_scenes)
        for name, stride in (("val_sample_stride", val_sample_stride), ("test_sample_stride", test_sample_stride)):
            if stride < 1:
                raise DataConfigError(f"data.{name} must be >= 1 (1: every sample), got {stride}")
        self.sample_strides = {"val": int(val_sample_stride), "test": int(test_sample_stride)}
        self.builder_options = dict(
            num_sweeps=num_sweeps, future_steps=future_steps, future_interval=future_interval,
            map_channels=map_channels, min_points=min_points, cache_sweeps=cache_sweeps,
        )  # fmt: skip
        self.builder = SampleBuilder(sensor, **self.builder_options)
        self.predict_split = "test"
        self._source: Any = None
        self.datasets: dict[str, SceneSampleDataset] = {}

    @classmethod
    def from_config(cls, data_cfg: Mapping[str, Any]) -> "LaserFlowDataModule":
        """Build from a data config (configs/data/*.yaml): sensor, num_sweeps, future_steps, future_interval,
        map_channels, min_points, batch_size, num_workers, augment, source, and optionally cache_scenes,
        cache_sweeps, shuffle_block_scenes (> 0: training shuffles within blocks of that many scenes, see
        :class:`~lfplatform.data.sampling.SceneBlockSampler`), val_sample_stride and test_sample_stride (those
        splits keep every n-th sample of each scene). ``root`` and ``version`` may stand at the top of a data config as the user-facing spelling
        of where the data lives (``data.root=...``); the config interpolates them into ``source``."""
        cfg = {k: v for k, v in data_cfg.items() if k not in ("root", "version")}
        required = {"sensor", "source"}
        optional = {"num_sweeps", "future_steps", "future_interval", "map_channels", "min_points", "batch_size",
                    "num_workers", "augment", "cache_scenes", "cache_sweeps", "shuffle_block_scenes", "val_sample_stride", "test_sample_stride"}
        missing, unknown = required - set(cfg), set(cfg) - required - optional
        if missing or unknown:
            raise DataConfigError(
                f"data config: missing {sorted(missing)}, unknown {sorted(unknown)}; "
                f"keys are {sorted(required | optional)}"
            )
        cfg["sensor"] = resolve_sensor(cfg["sensor"])
        cfg["augment"] = AugmentConfig.from_dict(cfg.get("augment"))
        return cls(**cfg)

    # ------------------------------------------------------------------ what the model needs before setup
    @property
    def sensor(self) -> SensorSpec:
        return self._sensor

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.builder.channel_names

    @property
    def in_channels(self) -> int:
        return self.builder.in_channels

    @property
    def num_sweeps(self) -> int:
        return self.builder.num_sweeps

    @property
    def future_steps(self) -> int:
        return self.builder.future_steps

    @property
    def time_steps(self) -> int:
        return self.builder.time_steps

    @property
    def future_interval(self) -> float:
        return self.builder.future_interval

    # ------------------------------------------------------------------ datasets
    @property
    def source(self) -> Any:
        if self._source is None:
            self._source = SOURCE.get(self.source_name)(**self.source_options, sensor=self._sensor)
        return self._source

    def _dataset(self, split: str) -> SceneSampleDataset:
        if split not in self.datasets:
            source = self.source
            train = split == "train"
            self.datasets[split] = SceneSampleDataset(
                source.scenes(split),
                source.load,
                self.builder,
                num_sweeps=getattr(source, "num_sweeps", None),
                labelled_sweeps=getattr(source, "labelled_sweeps", None),
                augment=self.augment if train else None,
                skip_failures=train,
                cache_scenes=self.cache_scenes,
                sample_stride=self.sample_strides.get(split, 1),
            )
        return self.datasets[split]

    def predict_builder(self) -> SampleBuilder:
        """The sample builder of ``predict``: as for evaluation, but unlabelled logs are accepted."""
        return SampleBuilder(self._sensor, labels_required=False, **self.builder_options)

    def _predict_inputs(self) -> tuple[list, Any]:
        """(scene paths, loader) of ``predict_split``: a split of the source, or one MCAP file."""
        if self.predict_split in SPLITS:
            return self.source.scenes(self.predict_split), self.source.load
        path = Path(self.predict_split).expanduser()
        if not path.is_file():
            raise DataConfigError(
                f"predict input '{self.predict_split}' is neither a split ({', '.join(SPLITS)}) nor an MCAP file"
            )
        return [path], functools.partial(read_scene, topics=getattr(self.source, "topics", None), sensor=self._sensor)

    def predict_scenes(self) -> Iterator[Scene]:
        """The scenes of ``predict_split`` in order, loaded one at a time (for sequential, streaming predict)."""
        paths, load = self._predict_inputs()
        names: dict[str, Path] = {}
        for path in paths:
            scene = load(path)
            check_scene_sensor(path, scene, self._sensor)
            check_scene_rings(path, scene, self._sensor)
            if scene.name in names:
                raise DataConfigError(
                    f"{names[scene.name]} and {path} both hold scene '{scene.name}': their predictions would share "
                    "frame ids; give each log its own scene name"
                )
            names[scene.name] = Path(path)
            yield scene

    def _predict_dataset(self) -> SceneSampleDataset:
        paths, load = self._predict_inputs()
        return SceneSampleDataset(paths, load, self.predict_builder(), cache_scenes=self.cache_scenes)

    def setup(self, stage: str | None = None) -> None:
        if stage == "predict":
            self.datasets["predict"] = self._predict_dataset()
            return
        for split in STAGE_SPLITS.get(stage or "fit", SPLITS):
            self._dataset(split)

    def _loader(self, dataset: SceneSampleDataset, shuffle: bool) -> DataLoader:
        sampler = None
        if shuffle and self.shuffle_block_scenes > 0:
            sampler, shuffle = SceneBlockSampler(dataset.scene_ids, self.shuffle_block_scenes), False
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=SampleCollator(dataset.builder),
            pin_memory=torch.cuda.is_available(),
            persistent_workers=self.num_workers > 0,
            worker_init_fn=LoaderWorkerInit(self.loader_worker_nice) if self.num_workers and self.loader_worker_nice else None,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self._dataset("train"), shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self._dataset("val"), shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self._dataset("test"), shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        if "predict" not in self.datasets:
            self.setup("predict")
        return self._loader(self.datasets["predict"], shuffle=False)
