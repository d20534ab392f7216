"""Sources and the DataModule: MCAP logs and the cached simulator, with tiny configs and tmp_path caches."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from lfplatform.data import Batch, LaserFlowDataModule
from lfplatform.data.datamodule import DataConfigError, SampleCollator, resolve_sensor
from lfplatform.data.mcap import McapFormatError, write_scene
from lfplatform.registry import SOURCE
from lfplatform.sources.mcap import SourceConfigError
from test_samples import NUM_SWEEPS_IN_SCENE, SENSOR, make_scene

SAMPLE_SWEEPS = 3


def _write_logs(root: Path, counts: dict[str, int]) -> None:
    for split, count in counts.items():
        (root / split).mkdir(parents=True)
        for i in range(count):
            write_scene(make_scene(f"{split}{i}", num_sweeps=NUM_SWEEPS_IN_SCENE - i), root / split / f"{i}.mcap")


def _mcap_config(root: Path, **overrides) -> dict:
    cfg = {
        "sensor": SENSOR.to_dict(),
        "num_sweeps": SAMPLE_SWEEPS,
        "future_steps": 2,
        "future_interval": 0.3,
        "map_channels": True,
        "min_points": 1,
        "batch_size": 4,
        "num_workers": 0,
        "augment": {"enabled": False},
        "source": {"name": "mcap", "root": str(root), "splits": {s: f"{s}/*.mcap" for s in ("train", "val", "test")}},
    }
    cfg.update(overrides)
    return cfg


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("logs")
    _write_logs(root, {"train": 2, "val": 1, "test": 1})
    return root


def test_sources_are_registered():
    assert {"simulator", "mcap"} <= set(SOURCE.names())


def test_properties_before_setup_and_batches(logs):
    dm = LaserFlowDataModule.from_config(_mcap_config(logs))
    assert dm.sensor == SENSOR
    assert (dm.in_channels, dm.num_sweeps, dm.future_steps, dm.time_steps, dm.future_interval) == (5, 3, 2, 3, 0.3)
    dm.setup("fit")
    expected = (NUM_SWEEPS_IN_SCENE - 2) + (NUM_SWEEPS_IN_SCENE - 1 - 2)
    assert len(dm.datasets["train"]) == expected
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch)
    assert batch.images.shape == (4, 3, 5, SENSOR.height, SENSOR.width)
    assert batch.boxes.shape[2:] == (3, 5)
    assert batch.channel_names == dm.channel_names
    val_ids = [fid for b in dm.val_dataloader() for fid in b.frame_id]
    assert val_ids == [f"val0:{i}" for i in range(2, NUM_SWEEPS_IN_SCENE)]
    # the MCAP round trip gives the same sample as the in-memory scene
    direct = dm.builder.build(make_scene("val0"), 4)
    loaded = dm.datasets["val"][2]
    assert loaded["frame_id"] == "val0:4"
    for key in ("images", "sweep_to_current", "cls", "obj_index", "boxes", "box_valid"):
        assert torch.allclose(loaded[key].double(), direct[key].double(), atol=1e-5), key


def test_training_skips_broken_logs_and_evaluation_raises(tmp_path, caplog):
    _write_logs(tmp_path, {"train": 2, "val": 1})
    (tmp_path / "train" / "9.mcap").write_bytes(b"not an mcap file")
    (tmp_path / "val" / "9.mcap").write_bytes(b"\x89MCAP0\r\n broken")
    cfg = _mcap_config(tmp_path, batch_size=64)
    cfg["source"]["splits"].pop("test")
    dm = LaserFlowDataModule.from_config(cfg)
    with caplog.at_level(logging.WARNING):
        train = dm._dataset("train")
    assert train.skipped == 1 and "9.mcap" in caplog.text
    # a file that breaks after indexing: its samples are left out of the batch, counted
    write_scene(make_scene("late", num_sweeps=6), tmp_path / "train" / "0.mcap")
    late_train = LaserFlowDataModule.from_config(cfg)._dataset("train")
    (tmp_path / "train" / "0.mcap").write_bytes(b"truncated")
    batch = next(iter(_full_batch_loader(late_train)))
    assert batch.batch_size == NUM_SWEEPS_IN_SCENE - 1 - 2
    assert late_train.skipped == 6 - 2 + 1
    with pytest.raises(McapFormatError):
        dm._dataset("val")


def _full_batch_loader(dataset):
    return DataLoader(dataset, batch_size=len(dataset), collate_fn=SampleCollator(dataset.builder))


def test_augmented_training_with_a_worker(logs):
    cfg = _mcap_config(logs, num_workers=1, batch_size=2,
                       augment={"enabled": True, "translation_std": [1.0, 1.0, 0.2], "rotation_deg": 180.0,
                                "scale_range": [0.95, 1.05]})
    dm = LaserFlowDataModule.from_config(cfg)
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert loader.persistent_workers and loader.num_workers == 1
    batch = next(iter(loader))
    plain = dm.builder.collate([dm.builder.build(_train_scene(name), int(index))
                                for name, index in (fid.split(":") for fid in batch.frame_id)])
    assert batch.images.shape == plain.images.shape
    assert not torch.allclose(batch.xyz, plain.xyz)  # augmented
    # ranges are rebuilt from the augmented points: every valid pixel's range is its point's norm
    assert torch.allclose(batch.images[:, :, 0][batch.valid], torch.linalg.vector_norm(batch.xyz[batch.valid], dim=-1), atol=1e-4)


def _train_scene(name: str):
    """The in-memory scene that _write_logs stored as ``name`` (train<i> has NUM_SWEEPS_IN_SCENE - i sweeps)."""
    return make_scene(name, num_sweeps=NUM_SWEEPS_IN_SCENE - int(name.removeprefix("train")))


def test_predict_on_an_unlabelled_file(logs, tmp_path):
    scene = make_scene("unlabelled")
    scene.labels = None
    path = write_scene(scene, tmp_path / "log.mcap")
    dm = LaserFlowDataModule.from_config(_mcap_config(logs))
    dm.predict_split = str(path)
    batch = next(iter(dm.predict_dataloader()))
    assert batch.boxes.shape[1] == 0 and batch.frame_id[0] == "unlabelled:2"
    dm.predict_split = "nowhere.mcap"
    dm.datasets.pop("predict")
    with pytest.raises(DataConfigError, match="neither a split"):
        dm.setup("predict")


def test_config_errors(logs, tmp_path):
    with pytest.raises(DataConfigError, match="unknown \\['bacth_size'\\]"):
        LaserFlowDataModule.from_config({**_mcap_config(logs), "bacth_size": 2})
    with pytest.raises(ValueError, match="unknown sensor preset"):
        resolve_sensor("hdl128")
    cfg = _mcap_config(logs)
    cfg["source"]["root"] = "???"
    with pytest.raises(SourceConfigError, match="data.source.root"):
        LaserFlowDataModule.from_config(cfg).setup("fit")
    cfg = _mcap_config(tmp_path)
    with pytest.raises(SourceConfigError, match="no files match"):
        LaserFlowDataModule.from_config(cfg).setup("fit")
    with pytest.raises(ValueError, match="augment.scale_range"):
        LaserFlowDataModule.from_config(_mcap_config(logs, augment={"scale_range": [0.0, 1.0]}))


TINY_SIM = {"num_sweeps": 6, "warmup_s": 0.5, "num_vehicles": 6, "num_parked": 4, "num_pedestrians": 4,
            "num_bicycles": 2, "num_buildings": 10, "num_walls": 2, "num_poles": 4}


def _sim_options(cache: Path, **overrides) -> dict:
    options = {"name": "simulator", "seed": 3, "workers": 1, "cache_dir": str(cache),
               "num_scenes": {"train": 2, "val": 1, "test": 1}, "sim": dict(TINY_SIM)}
    options.update(overrides)
    return options


def _sim_config(cache: Path) -> dict:
    return {"sensor": "small", "num_sweeps": 2, "future_steps": 2, "future_interval": 0.1, "batch_size": 2,
            "num_workers": 0, "source": _sim_options(cache)}


def test_simulator_source_caches_resumes_and_trains(tmp_path, monkeypatch):
    import lfplatform.sources.simulator as simulator

    simulated: list[int] = []
    real_simulate = simulator.simulate_scenes

    def counting(config, sensor, seeds, workers=2):
        simulated.extend(seeds)
        return real_simulate(config, sensor, seeds, workers=workers)

    monkeypatch.setattr(simulator, "simulate_scenes", counting)
    dm = LaserFlowDataModule.from_config(_sim_config(tmp_path))
    dm.setup("fit")
    (dataset_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert sorted(p.name for p in (dataset_dir / "train").glob("*.mcap")) == ["train_000000.mcap", "train_000001.mcap"]
    assert (dataset_dir / "train" / "manifest.json").is_file() and not (dataset_dir / "test").exists()
    assert simulated == [simulator.scene_seed(3, "train", 0), simulator.scene_seed(3, "train", 1),
                         simulator.scene_seed(3, "val", 0)]
    assert len(dm.datasets["train"]) == 2 * (6 - 1)
    batch = next(iter(dm.train_dataloader()))
    assert batch.images.shape == (2, 2, 5, 32, 512)
    assert batch.box_valid[..., 0].any() and (batch.cls > 0).any()

    # cached: a second module generates nothing
    simulated.clear()
    LaserFlowDataModule.from_config(_sim_config(tmp_path)).setup("fit")
    assert simulated == []

    # an interrupted generation (no manifest, one scene missing) is resumed, never read as complete
    kept = dataset_dir / "train" / "train_000000.mcap"
    kept_stat = kept.stat()
    (dataset_dir / "train" / "manifest.json").unlink()
    (dataset_dir / "train" / "train_000001.mcap").unlink()
    paths = SOURCE.get("simulator")(**{k: v for k, v in _sim_options(tmp_path).items() if k != "name"},
                                    sensor=dm.sensor).scenes("train")
    assert simulated == [simulator.scene_seed(3, "train", 1)]
    assert [p.name for p in paths] == ["train_000000.mcap", "train_000001.mcap"]
    assert kept.stat().st_mtime_ns == kept_stat.st_mtime_ns

    # another simulator config is another dataset
    other = _sim_options(tmp_path, seed=4)
    other.pop("name")
    assert SOURCE.get("simulator")(**other, sensor=dm.sensor).root != dataset_dir
    with pytest.raises(SourceConfigError, match="num_scenes"):
        SOURCE.get("simulator")(**{**other, "num_scenes": {"train": 1}}, sensor=dm.sensor)


def test_generate_dataset_reads_back_through_the_mcap_source(tmp_path):
    from lfplatform.sources.simulator import generate_dataset

    options = _sim_options(tmp_path / "ignored", num_scenes={"train": 1, "val": 1, "test": 1})
    options.pop("name")
    out = generate_dataset(options, resolve_sensor("small"), tmp_path / "dataset")
    assert not (tmp_path / "ignored").exists()
    source = SOURCE.get("mcap")(root=out, splits={s: f"{s}/*.mcap" for s in ("train", "val", "test")},
                                sensor=resolve_sensor("small"), require_labels=True)
    for split in ("train", "val", "test"):
        (path,) = source.scenes(split)
        scene = source.load(path)
        assert len(scene.sweeps) == 6 and scene.labels is not None and scene.name == f"{split}_000000"


def test_sample_strides_and_scene_block_shuffle(logs):
    from lfplatform.data.sampling import SceneBlockSampler

    full = LaserFlowDataModule.from_config(_mcap_config(logs))
    strided = LaserFlowDataModule.from_config(
        _mcap_config(logs, val_sample_stride=3, test_sample_stride=2, shuffle_block_scenes=1)
    )
    full.setup("fit"), strided.setup("fit")
    full.setup("test"), strided.setup("test")
    for split, stride in (("val", 3), ("test", 2)):
        every = full.datasets[split].sweep_ids
        assert strided.datasets[split].sweep_ids.tolist() == every[::stride].tolist()
    assert len(strided.datasets["train"]) == len(full.datasets["train"])  # training keeps every sample
    loader = strided.train_dataloader()
    assert isinstance(loader.sampler, SceneBlockSampler)
    scenes = strided.datasets["train"].scene_ids[list(loader.sampler)]
    assert (np.diff(scenes) != 0).sum() == 1  # one scene per block: each scene's samples come together
    with pytest.raises(DataConfigError, match="data.val_sample_stride must be >= 1"):
        LaserFlowDataModule.from_config(_mcap_config(logs, val_sample_stride=0))
    with pytest.raises(DataConfigError, match="data.shuffle_block_scenes must be >= 0"):
        LaserFlowDataModule.from_config(_mcap_config(logs, shuffle_block_scenes=-1))
