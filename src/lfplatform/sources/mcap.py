"""The ``mcap`` source: the user's own MCAP logs, one file per scene, split by glob patterns under a root."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

from lfplatform.data.mcap import McapTopics, read_scene
from lfplatform.data.sensor import SensorSpec
from lfplatform.data.structures import Scene
from lfplatform.errors import UserError
from lfplatform.registry import SOURCE

SPLITS: tuple[str, ...] = ("train", "val", "test")


class SourceConfigError(UserError, ValueError):
    """A source option is missing, unknown or points at nothing."""


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise SourceConfigError(f"unknown split '{split}'; use one of {', '.join(SPLITS)}")


@SOURCE.register("mcap")
class McapSource:
    """Scenes from MCAP logs (see :mod:`lfplatform.data.mcap` for the formats read).

    Args:
        root: folder the split patterns are relative to.
        splits: glob pattern per split, e.g. ``{train: "train/*.mcap", val: "val/*.mcap", test: "test/*.mcap"}``;
            a split may be left out when it is never used.
        topics: topic names (fields of :class:`~lfplatform.data.mcap.McapTopics`); None for the defaults.
        require_labels: refuse unlabelled logs (training and evaluation need labels).
        sensor: the SensorSpec used for logs without ``lfplatform.sensor`` metadata.
    """

    def __init__(
        self,
        root: str | Path,
        splits: Mapping[str, str],
        sensor: SensorSpec,
        topics: Mapping[str, str] | None = None,
        require_labels: bool = False,
    ) -> None:
        if root is None or str(root) in ("", "???"):
            raise SourceConfigError("mcap source needs data.source.root: the folder holding your .mcap logs")
        self.root = Path(root).expanduser()
        unknown = set(splits) - set(SPLITS)
        if unknown:
            raise SourceConfigError(f"mcap source: unknown splits {sorted(unknown)}; use {', '.join(SPLITS)}")
        self.splits = dict(splits)
        try:
            self.topics = McapTopics(**dict(topics or {}))
        except TypeError as exc:
            raise SourceConfigError(
                f"mcap source: bad topics {dict(topics or {})} ({exc}); keys are lidar, poses, annotations, markers, static_poses"
            ) from None
        self.sensor = sensor
        self.require_labels = bool(require_labels)

    def scenes(self, split: str) -> list[Path]:
        """The split's logs, sorted by path."""
        check_split(split)
        if split not in self.splits:
            raise SourceConfigError(f"mcap source has no pattern for split '{split}'; set data.source.splits.{split}")
        if not self.root.is_dir():
            raise SourceConfigError(f"mcap source root {self.root} is not a folder; set data.source.root")
        paths = sorted(p for p in self.root.glob(self.splits[split]) if p.is_file())
        if not paths:
            raise SourceConfigError(
                f"no files match '{self.splits[split]}' under {self.root} for split '{split}'; fix data.source.splits"
            )
        return paths

    def load(self, path: str | Path, require_labels: bool | None = None) -> Scene:
        """Read one log; ``require_labels`` overrides the source's setting (False for inference)."""
        needs_labels = self.require_labels if require_labels is None else require_labels
        return read_scene(path, topics=self.topics, sensor=self.sensor, require_labels=needs_labels)

