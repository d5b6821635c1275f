"""What was checked of each submitted record, as the leaderboard shows it.

Every record on the board was consistency-checked by ``submit``: it agrees with its
protocol, with its own arithmetic and with the files of its run (their hashes, the
curve in its metrics.jsonl). That is all a record alone can show: it is self-reported.

A re-evaluation goes further: ``submit --verify`` (from the run's own files) and
``leaderboard --verify POLICIES`` (from the published policies) evaluate each stage's
final policy and its snapshots again (:func:`taco_bench.runner.evidence.reevaluation_problems`).
Each record that passes gets an entry in its row's stamp file,
``results/<protocol>/<method>/verified.json``: the sha256 of the record, the command,
and the taco-bench version and commit that ran it. A row is marked re-evaluated when
every record in it has an entry whose hash is the record's (a record edited since
loses its mark), and consistency-checked only otherwise.

A stamp is the word of whoever ran the command and committed the file; a reviewer
checks it by running ``leaderboard --verify`` on the published policies, which writes
its own. No check proves the training budget (SUBMITTING.md, "What a row proves").
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from taco_bench.records.evidence_files import now_iso
from taco_bench.records.markdown import cell_text
from taco_bench.records.types import ResultError
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.reading import InputFileError, load_json

STAMP_FILE = "verified.json"
SUBMIT = "submit --verify"  # from the run folders, by the submitter
LEADERBOARD = "leaderboard --verify"  # from the published policies, by anyone
COMMANDS = (SUBMIT, LEADERBOARD)
CONSISTENCY_ONLY = "consistency-checked only"
_ENTRY = ("record", "command", "taco-bench", "commit", "checked")


def record_digest(record: Mapping[str, Any]) -> str:
    """``sha256:<hex>`` of the record as canonical JSON (its content, not its layout)."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def read_stamps(folder: Path) -> dict[str, dict[str, Any]]:
    """A row folder's stamps (``seed-<n>`` -> entry); none if it has no stamp file. A
    file that is not a stamp file is a ResultError naming it."""
    path = Path(folder) / STAMP_FILE
    if not path.exists():
        return {}
    try:
        stamps = load_json(path, "stamp file")
    except OSError as err:
        raise ResultError(path, "(file)", f"cannot be read ({err.strerror or err}); remove "
                          "it, and run leaderboard --verify to stamp the row again") from None
    except InputFileError as err:  # not JSON, a FIFO, nested too deep, too large
        raise ResultError(path, "(file)", f"{err.reason}; remove it, and run leaderboard "
                          "--verify to stamp the row again") from None
    if not isinstance(stamps, dict):
        raise ResultError(path, "(top)", "expected an object of seed-<n> entries")
    for key, entry in stamps.items():
        if not (isinstance(entry, dict) and set(entry) == set(_ENTRY)
                and entry["command"] in COMMANDS):
            raise ResultError(path, key, f"expected an entry with {', '.join(_ENTRY)} and a "
                              f"command of {' or '.join(COMMANDS)}")
    return stamps


def add_stamps(folder: Path, records: Iterable[Mapping[str, Any]], command: str) -> None:
    """Stamp ``records`` (all of one row, each re-evaluated and passed) in ``folder``."""
    from taco_bench.records.provenance import git_state, package_versions

    stamps = read_stamps(folder)
    version, commit = package_versions()["taco-bench"], git_state()["commit"]
    for record in records:
        stamps[f"seed-{record['seed']}"] = {
            "record": record_digest(record), "command": command, "taco-bench": version,
            "commit": commit, "checked": now_iso()}
    ordered = dict(sorted(stamps.items(), key=lambda item: int(item[0].split("-")[-1])))
    atomic_write_text(Path(folder) / STAMP_FILE, json.dumps(ordered, indent=2) + "\n")


def row_mark(records: list[Mapping[str, Any]], stamps: Mapping[str, Mapping[str, Any]]
             ) -> str:
    """What was checked of a row's ``records``, as its cell on the page says it."""
    passed = []
    for record in records:
        entry = stamps.get(f"seed-{record['seed']}")
        if entry is not None and entry["record"] == record_digest(record):
            passed.append(entry)
    if not records or len(passed) < len(records):
        return CONSISTENCY_ONLY + (f" ({len(passed)} of {len(records)} seeds re-evaluated)"
                                   if passed else "")
    # the version and commit are the stamp's own text: escaped, as all text on the page
    how = sorted({f"`{entry['command']}`, taco-bench {cell_text(entry['taco-bench'])}"
                  + (f" ({cell_text(str(entry['commit'])[:7])})" if entry["commit"] else "")
                  for entry in passed})
    return "re-evaluated: " + "; ".join(how)
