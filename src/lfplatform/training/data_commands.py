"""``lfplatform data generate`` and ``lfplatform data export``: the commands that write datasets, not models."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from omegaconf import DictConfig

from lfplatform.training.commands import ConfigValueError, _container, build_datamodule

log = logging.getLogger("lfplatform")


def generate_data(cfg: DictConfig) -> None:
    from lfplatform.sources.simulator import generate_dataset
    from lfplatform.data.datamodule import resolve_sensor

    if not cfg.out:
        raise ConfigValueError("data generate needs an output folder: out=DIR")
    data_cfg = _container(cfg.data)
    if data_cfg["source"]["name"] != "simulator":
        raise ConfigValueError(
            f"data generate writes simulated datasets; data={data_cfg['source']['name']} is not simulated"
        )
    from lfplatform.training.console import ItemProgress

    options = {k: v for k, v in data_cfg["source"].items() if k != "name"}
    stats: dict[str, int] = {}
    with ItemProgress() as progress:
        path = generate_dataset(options, resolve_sensor(data_cfg["sensor"]), Path(cfg.out), stats=stats,
                                progress=lambda split, done, total: progress.update(f"simulating {split}", done, total,
                                                                                    "scenes"))
    if stats["simulated"] == 0:
        print(f"dataset already complete at {Path(path).resolve()} ({stats['scenes']} scenes); nothing simulated")
    else:
        print(f"dataset written to {Path(path).resolve()} ({stats['simulated']} of {stats['scenes']} scenes simulated)")


def export_data(cfg: DictConfig) -> None:
    """``lfplatform data export``: every scene of split ``input`` of the data config's source as an MCAP log
    ``out/<scene name>.mcap`` (:func:`lfplatform.data.mcap.write_scene`: point clouds, poses, boxes and markers
    where every sweep is labelled), the input log to open in Foxglove next to ``lfplatform predict``'s output."""
    import dataclasses

    from lfplatform.data.datamodule import SPLITS
    from lfplatform.data.mcap import write_scene
    from lfplatform.training.console import ItemProgress

    if not cfg.out:
        raise ConfigValueError("data export needs an output folder: out=DIR")
    split = str(cfg.input)
    if split not in SPLITS:
        raise ConfigValueError(f"data export input={split}: name a split of the source ({', '.join(SPLITS)})")
    source = build_datamodule(cfg).source
    out = Path(str(cfg.out)).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    scene_ids = source.scenes(split)
    with ItemProgress() as progress:
        for done, scene_id in enumerate(scene_ids, start=1):
            scene = source.load(scene_id)
            if scene.labels is not None and any(labels is None for labels in scene.labels):
                # the log format labels every sweep or none (nuScenes labels its 2 Hz keyframes only)
                log.info("scene %s: %d of %d sweeps are labelled; exported without boxes", scene.name,
                         sum(labels is not None for labels in scene.labels), len(scene.labels))
                scene = dataclasses.replace(scene, labels=None)
            write_scene(scene, out / f"{scene.name.replace(os.sep, '_')}.mcap")
            progress.update(f"exporting {split}", done, len(scene_ids), "scenes")
    print(f"wrote {len(scene_ids)} scenes of {split} to {out.resolve()} (open them in Foxglove; "
          "`lfplatform predict input=FILE` writes predictions to show over one)", flush=True)
