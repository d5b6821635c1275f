"""Compare the numbers of two trees of runs (two ``--out`` folders).

    python scripts/compare_runs.py OLD_OUT NEW_OUT

Every ``result.json`` and ``metrics.jsonl`` under OLD_OUT is read with its twin under
NEW_OUT, and their contents are compared with what depends on the clock, the machine,
the installed versions or the folder's place taken out (wall times, rates, dates,
versions, git state, paths): what is left must be equal. Prints one line per file
pair that differs, with the first differing field, and exits 1 if any does (2 if a
file has no twin). A refactor that keeps the numbers leaves this silent.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

# Fields whose values are the clock's, the machine's or the place's, not the run's.
VOLATILE = {"wall_time", "env_steps_per_s", "updates_per_s", "seconds", "created",
            "versions", "git", "device", "dir", "fingerprint", "cpu_seconds"}


def scrub(value: Any, old_root: str, new_root: str) -> Any:
    """``value`` without its volatile fields, and with its paths made relative."""
    if isinstance(value, dict):
        return {key: scrub(item, old_root, new_root) for key, item in value.items()
                if key not in VOLATILE}
    if isinstance(value, list):
        return [scrub(item, old_root, new_root) for item in value]
    if isinstance(value, str):
        return value.replace(old_root, "<out>").replace(new_root, "<out>")
    return value


def first_difference(a: Any, b: Any, where: str = "") -> str | None:
    if type(a) is not type(b):
        return f"{where or '.'}: {a!r} != {b!r}"
    if isinstance(a, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a or key not in b:
                return f"{where}.{key}: only in {'new' if key in b else 'old'}"
            found = first_difference(a[key], b[key], f"{where}.{key}")
            if found:
                return found
        return None
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} items != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            found = first_difference(x, y, f"{where}[{i}]")
            if found:
                return found
        return None
    return None if a == b else f"{where or '.'}: {a!r} != {b!r}"


def without_log_hashes(record: Any) -> Any:
    """A record's evidence hashes each stage's metrics.jsonl, whose lines hold wall times:
    that hash is the clock's; the policies' hashes are the numbers'."""
    if isinstance(record, dict) and isinstance(record.get("evidence"), dict):
        record = dict(record, evidence={stage: {k: v for k, v in files.items() if k != "metrics"}
                                        for stage, files in record["evidence"].items()})
    return record


def read(path: Path) -> Any:
    if path.suffix == ".jsonl":
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return without_log_hashes(json.loads(path.read_text()))


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    old, new = (Path(arg).resolve() for arg in argv)
    files = sorted(p for pattern in ("result.json", "metrics.jsonl")
                   for p in old.rglob(pattern))
    status = compared = 0
    for path in files:
        twin = new / path.relative_to(old)
        if not twin.exists():
            print(f"missing in {new}: {path.relative_to(old)}")
            status = 2
            continue
        found = first_difference(scrub(read(path), str(old), str(new)),
                                 scrub(read(twin), str(old), str(new)))
        compared += 1
        if found:
            print(f"differs: {path.relative_to(old)}: {found}")
            status = max(status, 1)
    print(f"{compared} file pairs compared, {'all equal' if status == 0 else 'see above'}")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
