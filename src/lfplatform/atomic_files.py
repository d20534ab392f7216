"""Files that appear whole or not at all: written to a hidden temporary beside the target, synced, then renamed.

A reader never sees a half-written file, and a failed or interrupted write leaves the previous version (or
nothing) in place, so caches, logs and "this step finished" markers cannot be corrupted.
"""

from __future__ import annotations

import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator


@contextmanager
def atomic_open(path: str | os.PathLike, binary: bool = False) -> Iterator[IO]:
    """Open a temporary ``.<name>.<random>.partial`` beside ``path`` for writing; on a clean exit it is synced
    and renamed onto ``path``, on any exception it is removed. The parent folder must exist."""
    target = Path(path)
    temporary = target.parent / f".{target.name}.{secrets.token_hex(6)}.partial"
    try:
        with open(temporary, "xb" if binary else "x", encoding=None if binary else "utf-8") as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` by ``text`` (UTF-8) atomically (see :func:`atomic_open`)."""
    with atomic_open(path) as stream:
        stream.write(text)


def remove_partials(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporaries (``.<name>.<random>.partial``) that writes killed mid-way (kill -9, power loss)
    left in ``folder``; returns them. Call it only while no other process writes there, i.e. under the lock
    that the folder's writers hold."""
    removed = []
    for temporary in Path(folder).glob(".*.partial"):
        if temporary.is_file():
            temporary.unlink(missing_ok=True)
            removed.append(temporary)
    return removed
