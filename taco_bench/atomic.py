"""Atomic file writes: a file is either its old content or its new one, never half.

Checkpoints, result records, run requests, the leaderboard and the goal cache are
all written here. The data goes to a temporary file in the target's folder, is
flushed to disk, and is renamed over the target; a process killed mid-write leaves
the old file intact and, at worst, a ``.<name>.*.tmp`` file beside it. This module
imports nothing of taco-bench, so every layer may use it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

TMP_SUFFIX = ".tmp"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (and durably: file and rename synced)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError) and err.filename is None:  # name the file it was for
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # make the rename itself durable
    finally:
        os.close(dir_fd)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def remove_orphans(folder: Path) -> list[Path]:
    """Delete the temporary files that writes killed half-way left in ``folder`` (call
    it only while no other process can be writing there); returns what was deleted."""
    orphans = sorted(Path(folder).glob(f".*{TMP_SUFFIX}")) if Path(folder).is_dir() else []
    for orphan in orphans:
        orphan.unlink(missing_ok=True)
    return orphans
