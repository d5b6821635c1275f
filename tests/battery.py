"""What the battery's modules (tests/test_battery_*.py, one per surface) share: a real
run folder to damage, the inputs a hostile or careless user gives, and the checks that
an answer is one line naming what is wrong.

A case copies the smoke run of random on mtrl-mt10 (made once a session by the
``smoke_runs`` fixture, in seconds) and breaks one thing in the copy.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import shutil
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

RUN = ("mtrl-mt10", "random", "smoke", "seed-0")  # the run's place under its --out
NESTED = "[" * 100_000 + "]" * 100_000  # JSON nested 100,000 deep
HANG_S = 30  # a read that has not answered by then waits on a FIFO


def one_error_line(text: str) -> str:
    """The refusal: exactly one line, starting ``error: ``."""
    lines = text.strip().splitlines()
    assert len(lines) == 1, f"not one line:\n{text}"
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def no_traceback(text: str) -> str:
    assert "Traceback" not in text, text
    return text


def copy_run(smoke_runs, out: Path) -> Path:
    """A copy of the smoke run's folder at ``out``'s layout; returns the run folder."""
    smoke_runs.get("random", "mtrl-mt10")
    run_dir = Path(out).joinpath(*RUN)
    shutil.copytree(Path(smoke_runs.out).joinpath(*RUN), run_dir)
    return run_dir


def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def edit_json(path: Path, edit: Callable[[Any], Any]) -> None:
    data = read_json(path)
    edit(data)
    Path(path).write_text(json.dumps(data))


def as_full(record: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """The smoke record relabelled full (the leaderboard takes nothing else)."""
    record = copy.deepcopy(record)
    record["budget"], record["seed"] = "full", seed
    return record


def results_with(record: dict[str, Any], results: Path, protocol: str = "mtrl-mt10",
                 method: str = "random") -> Path:
    """``results/<protocol>/<method>/seed-<n>.json`` holding ``record``; returns its path."""
    path = Path(results) / protocol / method / f"seed-{record['seed']}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record))
    return path


# -- what stands where a file should ------------------------------------------------------------
def put_fifo(path: Path) -> None:
    Path(path).unlink(missing_ok=True)
    os.mkfifo(path)


def put_dev_zero(path: Path) -> None:
    Path(path).unlink(missing_ok=True)
    Path(path).symlink_to("/dev/zero")


def put_huge(path: Path, size: int) -> None:
    """A sparse file of ``size`` bytes (instant, and no disk used)."""
    Path(path).unlink(missing_ok=True)
    with open(path, "wb") as handle:
        handle.truncate(size)


BAD_FILES = {"fifo": put_fifo, "dev-zero": put_dev_zero}
BAD_FILE_WORDS = {"fifo": "is a FIFO (named pipe)", "dev-zero": "is a character device"}


class Hung(BaseException):
    """A read still blocked at the alarm: a BaseException, so that no ``except
    Exception`` of the code under test takes it for a failure it can report and go on."""


@contextlib.contextmanager
def no_hang(seconds: int = HANG_S) -> Iterator[None]:
    """Fail, instead of waiting for ever, where the code under test blocks (an open of a
    FIFO with no writer): SIGALRM interrupts the system call, and again every second
    after, should the code catch it and block again."""
    def alarm(signum, frame):
        raise Hung(f"still waiting after {seconds} s: the read hangs")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds, 1.0)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# -- a run that submit --verify re-evaluates ----------------------------------------------------
def verifiable_run(tiny_cards, tmp_path, monkeypatch) -> Path:
    """The --out of a record submit checks as far as --verify: no --set (an overridden
    record is refused before it), so the tiny card's own exploration is the whole budget."""
    from taco_bench.evaluate import main as evaluate_main

    cards = tmp_path / "cards"
    shutil.copytree(tiny_cards, cards)
    card = cards / "protocols" / "mtrl-mt10.toml"
    text = card.read_text()
    full = text.index("[full.train]")
    card.write_text(text[:full] + text[full:].replace("exploration_env_steps = 80",
                                                      "exploration_env_steps = 400", 1))
    monkeypatch.setenv("TACO_BENCH_CARDS", str(cards))
    runs = tmp_path / "runs"
    assert evaluate_main(["--method", "mtsac", "--protocol", "mtrl", "--budget", "full",
                          "--seeds", "0", "--vector-mode", "sync", "--out", str(runs)]) == 0
    return runs
