"""The battery's all-or-nothing surface (issue 35 item 4): a submission's files are in
place whole or not at all, whatever kills the process (a full disk, SIGKILL at any
point), and what a kill leaves is finished or removed by the next run."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from taco_bench import leaderboard
from taco_bench.store import transaction
from taco_bench.store.transaction import JOURNAL, commit_files, pending, recover


def targets(root: Path, n: int = 5) -> list[Path]:
    paths = [root / "results" / "mtrl-mt10" / "m" / f"seed-{i}.json" for i in range(n)]
    for path in paths[:2]:  # two seeds held already, with old numbers
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"old")
    return paths


def contents(paths: list[Path]) -> list[bytes | None]:
    return [p.read_bytes() if p.exists() else None for p in paths]


def leftovers(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob(".*") if p.is_file())


def test_a_full_disk_while_staging_leaves_every_target_as_it_was(tmp_path, monkeypatch):
    paths = targets(tmp_path)
    before = contents(paths)
    real, calls = transaction.atomic_write_bytes, []

    def fills_up(path, data):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(transaction, "atomic_write_bytes", fills_up)
    with pytest.raises(OSError):
        commit_files(tmp_path / "results", [(p, b"new") for p in paths])
    assert contents(paths) == before and leftovers(tmp_path) == []


# A child that commits five files and kills itself with SIGKILL at a chosen moment: at
# the Nth staged write (before the commit) or at the Nth rename (after it).
KILLER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from taco_bench.store import transaction
    where, n, root = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    count = [0]
    def dies(real):
        def wrapped(*args):
            count[0] += 1
            if count[0] == n:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*args)
        return wrapped
    if where == "staging":
        transaction.atomic_write_bytes = dies(transaction.atomic_write_bytes)
    else:
        transaction._move = dies(transaction._move)
    paths = [root / "results" / "mtrl-mt10" / "m" / f"seed-{i}.json" for i in range(5)]
    transaction.commit_files(root / "results", [(p, b"new") for p in paths])
""")


@pytest.mark.parametrize(("where", "n"), [("staging", 1), ("staging", 3), ("staging", 5),
                                          ("renames", 1), ("renames", 3), ("renames", 5)])
def test_a_sigkill_at_any_point_leaves_none_or_completes_on_the_next_run(tmp_path, where, n):
    paths = targets(tmp_path)
    before = contents(paths)
    done = subprocess.run([sys.executable, "-c", KILLER, where, str(n), str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == -9, done.stderr
    if where == "staging":  # killed before the commit: nothing moved, a journal never made
        assert contents(paths) == before and pending(tmp_path / "results") is None
    else:  # killed after it: the journal says what is left to do
        assert pending(tmp_path / "results") is not None
    lines = recover(tmp_path / "results", [tmp_path / "results"])
    expected = before if where == "staging" else [b"new"] * 5
    assert contents(paths) == expected and leftovers(tmp_path) == []
    if where == "renames" or n > 1:
        assert lines  # it says what it did


def test_the_leaderboard_names_an_unfinished_submit_and_its_build_completes_it(tmp_path,
                                                                               capsys):
    results = tmp_path / "results"
    results.mkdir()
    staged = results / ".note.txt.staged-abc"
    staged.write_bytes(b"from a submit")
    (results / JOURNAL).write_text(json.dumps(
        {"transaction": "abc", "moves": [[str(staged), str(results / "note.txt")]]}))
    page = ["--results", str(results), "--out", str(tmp_path / "leaderboard.md")]
    assert leaderboard.main([*page, "--check"]) == 2
    assert "a submit into" in capsys.readouterr().err
    assert leaderboard.main(page) == 0
    assert (results / "note.txt").read_bytes() == b"from a submit"
    assert pending(results) is None and not staged.exists()
    assert "completed an interrupted submit" in capsys.readouterr().err
