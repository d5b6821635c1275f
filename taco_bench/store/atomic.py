"""Atomic file writes: a file is either its old content or its new one, never half.

Checkpoints, result records, run requests, the leaderboard and the goal cache are
all written here. The data goes to a temporary file in the target's folder, is
flushed to disk, and is renamed over the target; a process killed mid-write leaves
the old file intact and, at worst, a ``.<name>.pid<PID>@<host>.*.tmp`` file beside it.

A temporary file names the process writing it (its PID and host) and is locked
(``flock``) by that process until it is renamed: :func:`remove_orphans` removes only
the temporary files whose writer is gone, never one that another live process is
still writing. :func:`folder_lock` serialises the processes that update one folder
(``submit`` into ``results/``). This module imports nothing of taco-bench, so every
layer may use it.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

try:
    import fcntl
except ImportError:  # no advisory locks (Windows): the writer's PID alone decides
    fcntl = None  # type: ignore[assignment]

TMP_SUFFIX = ".tmp"
# A temporary file of a writer on another host (shared storage), or of a PID that has
# since been reused, is an orphan once unlocked and older than this.
ORPHAN_AGE_S = 3600.0
_WRITER = re.compile(r"\.pid(\d+)@([A-Za-z0-9-]*)\.[^.]+" + re.escape(TMP_SUFFIX) + "$")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:64]


@contextlib.contextmanager
def atomic_writer(path: Path) -> Iterator[BinaryIO]:
    """A binary handle whose content replaces ``path`` atomically (and durably: file and
    rename synced) when the block ends without an error; on an error ``path`` is left
    as it was and the temporary file is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=TMP_SUFFIX,
                               prefix=f".{path.name}.pid{os.getpid()}@{_host()}.")
    try:
        with os.fdopen(fd, "wb") as handle:
            if fcntl is not None:  # held until the rename: a clean-up leaves it alone
                fcntl.flock(handle, fcntl.LOCK_EX)
            yield handle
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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (and durably: file and rename synced)."""
    with atomic_writer(path) as handle:
        handle.write(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def _writer_gone(name: str, age_s: float) -> bool:
    """Whether the process that wrote the temporary file ``name`` has gone (the file is
    not locked: the caller holds its lock)."""
    found = _WRITER.search(name)
    if found is None:  # named before writers were (no PID): only its lock said it was live
        return True
    if age_s > ORPHAN_AGE_S:
        return True
    if found.group(2) != _host():  # another host's process: its lock and its age decide
        return False
    try:
        os.kill(int(found.group(1)), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, ValueError):  # alive (another user's), or odd
        return False
    return False


def remove_orphans(folder: Path, pattern: str = f".*{TMP_SUFFIX}") -> list[Path]:
    """Delete the temporary files in ``folder`` that writes killed half-way left: those
    whose writer has gone; one another live process is writing stays. ``pattern``: only
    the temporary files of these names (a glob; in a folder shared with others' files,
    those of the writes of one target). Returns what was deleted."""
    folder = Path(folder)
    removed = []
    for candidate in sorted(folder.glob(pattern)) if folder.is_dir() else []:
        try:
            fd = os.open(candidate, os.O_RDONLY)
        except OSError:  # renamed into place (or removed) since the listing
            continue
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:  # locked: its writer is at work
                    continue
            held = os.fstat(fd)
            try:
                now = os.stat(candidate)
            except FileNotFoundError:
                continue
            if (now.st_ino, now.st_dev) != (held.st_ino, held.st_dev):
                continue  # the name is another file's now
            if _writer_gone(candidate.name, time.time() - held.st_mtime):
                candidate.unlink(missing_ok=True)
                removed.append(candidate)
        finally:
            os.close(fd)
    return removed


@contextlib.contextmanager
def folder_lock(folder: Path, on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """Hold ``folder`` (made if need be) for this process: another process's
    ``folder_lock`` on it waits until this one ends (``on_wait`` is called first, to
    say so). The lock is an advisory lock on the folder itself, so nothing is written
    into it (where the file system cannot lock a folder, on ``<folder>/.lock``); it ends
    with the process, however that ends."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:  # no advisory locks (Windows): unguarded
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            _lock_or_wait(fd, on_wait)
        except OSError:  # a folder this file system does not lock (NFS): a file in it
            os.close(fd)
            fd = os.open(folder / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
            _lock_or_wait(fd, on_wait)
        yield
    finally:
        os.close(fd)


def _lock_or_wait(fd: int, on_wait) -> None:
    """An exclusive flock on ``fd``; when another process holds it, ``on_wait()`` first
    (say so), then wait for it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        if on_wait is not None:
            on_wait()
        fcntl.flock(fd, fcntl.LOCK_EX)
