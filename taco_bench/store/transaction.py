"""Several files put in place as one step: all of them, or none.

``submit`` writes a group's records into ``results/`` and their policies into the
policies folder. Written one by one, a full disk or a kill half-way left some seeds in
place and not others, and the leaderboard then built a row of the seeds that made it.
Here the files are first written whole beside their targets (``.<name>.staged-<id>``),
then a journal naming every (staged, target) pair is written atomically into the
journal's folder: that write is the commit. Only then are the staged files renamed over
their targets, and the journal removed.

A kill before the journal leaves the targets as they were and staged files that
:func:`recover` removes; a kill after it leaves a journal that :func:`recover` plays to
the end (every rename is idempotent), so the group is complete. A reader that finds a
journal (the leaderboard) knows that a group is between the two and says so.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from taco_bench.store.atomic import atomic_write_bytes, atomic_write_text, remove_orphans

JOURNAL = ".transaction-journal.json"
STAGED = ".staged-"


def _staged_name(target: Path, tx: str) -> Path:
    return target.with_name(f".{target.name}{STAGED}{tx}")


def _sync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_files(journal_dir: Path, writes: list[tuple[Path, bytes]]) -> None:
    """Put every ``(target, data)`` in place, all or none (see the module's text). A
    failure before the commit (a full disk while staging) removes what was staged and
    leaves every target as it was."""
    journal_dir = Path(journal_dir)
    tx = secrets.token_hex(6)
    pairs: list[tuple[Path, Path]] = []
    try:
        for target, data in writes:
            staged = _staged_name(Path(target), tx)
            atomic_write_bytes(staged, data)
            pairs.append((staged, Path(target)))
        atomic_write_text(journal_dir / JOURNAL, json.dumps(
            {"transaction": tx, "moves": [[str(s), str(t)] for s, t in pairs]}))
    except BaseException:
        for staged, _ in pairs:
            staged.unlink(missing_ok=True)
        raise
    _play(journal_dir, pairs)


def _move(staged: Path, target: Path) -> None:
    os.replace(staged, target)  # atomic within the folder: the target is old or new


def _play(journal_dir: Path, pairs: list[tuple[Path, Path]]) -> None:
    for staged, target in pairs:
        if staged.exists():  # gone: renamed by an earlier play of this journal
            _move(staged, target)
    for folder in sorted({target.parent for _, target in pairs}):
        _sync_folder(folder)
    (journal_dir / JOURNAL).unlink(missing_ok=True)
    _sync_folder(journal_dir)


def pending(journal_dir: Path) -> Path | None:
    """The journal of a transaction that was committed but not played to the end."""
    path = Path(journal_dir) / JOURNAL
    return path if path.exists() else None


def recover(journal_dir: Path, roots: list[Path], what: str = "submit") -> list[str]:
    """Finish what a killed transaction left: play a committed journal to its end, remove
    the staged files of one that never committed and the temporary files of killed
    atomic writes under ``roots``. Returns what it did, a line each (``what`` made the
    transaction: a submit, a leaderboard build)."""
    done = []
    journal = pending(journal_dir)
    if journal is not None:
        moves = json.loads(journal.read_text())["moves"]
        _play(Path(journal_dir), [(Path(s), Path(t)) for s, t in moves])
        done.append(f"completed an interrupted {what}: {len(moves)} file(s) put in place")
    for root in roots:
        if not Path(root).is_dir():
            continue
        for folder in [Path(root), *(p for p in Path(root).rglob("*")
                                      if p.is_dir() and not p.is_symlink())]:
            stale = [p for p in folder.glob(f".*{STAGED}*") if p.is_file()]
            for path in stale:
                path.unlink(missing_ok=True)
            orphans = remove_orphans(folder)
            done += [f"removed {p}, staged by a {what} that never committed" for p in stale]
            done += [f"removed {p}, left by a write that was killed" for p in orphans]
    return done
