"""Data sources, registered in :data:`lfplatform.registry.SOURCE`: ``simulator`` (generated, cached as MCAP),
``mcap`` (the user's logs) and ``nuscenes`` (through nuscenes-devkit, the ``nuscenes`` extra).

A source is built as ``SOURCE.get(name)(**options, sensor=sensor)`` and offers ``scenes(split) -> list[Path]``
and ``load(path) -> Scene`` for the splits train, val and test; optionally ``num_sweeps(path) -> int`` when it
knows a scene's length without decoding it, and ``labelled_sweeps(path)`` when only some sweeps are labelled.
"""

from lfplatform.sources import mcap, nuscenes, simulator  # noqa: F401  (their decorators register the sources)
