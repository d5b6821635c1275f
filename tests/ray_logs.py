"""What a Ray sweep test prints when it times out: the sweep's own logs and the tails of
Ray's logs, so that a hang on a CI machine says where it stopped (a task never
scheduled, a worker that never started, a run that stalled) instead of only that it did."""

from __future__ import annotations

from pathlib import Path

RAY_TEMP = Path("/tmp/ray")  # Ray's default temp dir: session_<time>_<pid>/logs
TAIL_LINES = 25
MOST_FILES = 12


def _tail(path: Path, lines: int = TAIL_LINES) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError as err:
        return f"(unreadable: {err})"
    return "\n".join(text.splitlines()[-lines:])


def newest_session(temp: Path = RAY_TEMP) -> Path | None:
    sessions = [p for p in temp.glob("session_2*") if p.is_dir()]
    return max(sessions, key=lambda p: p.stat().st_mtime) if sessions else None


def diagnosis(out: Path, session: Path | None = None) -> str:
    """The sweep's logs under ``out`` and the newest Ray session's error logs, tailed."""
    parts = []
    for log in sorted((Path(out) / "sweep-logs").glob("*")):
        parts.append(f"--- {log}\n{_tail(log)}")
    if (Path(out) / "sweep.json").exists():
        parts.append(f"--- sweep.json\n{_tail(Path(out) / 'sweep.json')}")
    session = session or newest_session()
    if session is not None:
        logs = sorted((session / "logs").glob("*"), key=lambda p: p.stat().st_mtime)
        wanted = [p for p in logs if p.suffix == ".err" or p.name.startswith(
            ("raylet", "gcs_server", "runtime_env", "python-core-driver"))]
        for log in wanted[-MOST_FILES:]:
            if log.is_file() and log.stat().st_size:
                parts.append(f"--- {log}\n{_tail(log)}")
    return "\n".join(parts) or f"(no sweep logs under {out}, no Ray session in {RAY_TEMP})"
