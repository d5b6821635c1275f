"""What was checked of each submitted record, as the leaderboard shows it.

Every record on the board was consistency-checked, by ``submit`` and again by every
build of the page: it agrees with its protocol, with its own arithmetic and with the
files of its run (their hashes, the curve in its metrics.jsonl). That is all a record
alone can show: it is self-reported.

A re-evaluation goes further: ``submit --verify`` (from the run's own files) and
``leaderboard --verify POLICIES`` (from the published policies) evaluate each stage's
final policy and its snapshots again (:func:`taco_bench.runner.verification.reevaluation_problems`).
Whoever ran it stamps each record that passed, in its row's stamp file,
``results/<protocol>/<method>/verified.json``: the sha256 of the record, the command,
the taco-bench version and commit that ran it, the verifier's name (``signer``) and
their SSH signature over all of that (:mod:`taco_bench.records.signatures`). A stamp
counts only where its signature verifies with a key that ``results/allowed_signers``
lists for its signer; any other (unsigned, changed since, signed by a key not listed)
counts as none, and the build names it. A row is marked re-evaluated when every record
in it has a stamp that counts and whose hash is the record's (a record edited since
loses its mark), naming the signers; consistency-checked only otherwise.

No check proves the training budget (SUBMITTING.md, "What a row proves").
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from taco_bench.records.evidence_files import now_iso
from taco_bench.records.markdown import cell_text
from taco_bench.records.signatures import AllowedSigner, SignatureError, check_signature, sign
from taco_bench.records.types import Record, RecordLike, ResultError
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.reading import InputFileError, load_json

STAMP_FILE = "verified.json"
SUBMIT = "submit --verify"  # from the run folders, by the submitter
LEADERBOARD = "leaderboard --verify"  # from the published policies, by anyone
COMMANDS = (SUBMIT, LEADERBOARD)
CONSISTENCY_ONLY = "consistency-checked only"
ALLOWED_SIGNERS = "allowed_signers"  # in results/: whose signatures a stamp counts with
_ENTRY = ("record", "command", "taco-bench", "commit", "checked")  # what every entry has
_SIGNED = ("signer", "signature")  # and what makes it count


# One seed's stamp as stamps.json holds it: the record's digest, the command, the
# taco-bench version and commit, when, and the signer and signature (text, or null).
Stamp = dict[str, str | None]

@dataclass(frozen=True)
class Signing:
    """Who signs the stamps a re-evaluation writes: a name the allowed signers list, and
    their private key file (:func:`taco_bench.records.signatures.sign`)."""

    signer: str
    key: Path


def stamp_message(entry: Stamp) -> bytes:
    """The bytes a stamp's signature is over: the entry less its signature, as
    canonical JSON (so that a changed version, command, record hash or signer breaks it)."""
    body = {key: value for key, value in entry.items() if key != "signature"}
    return json.dumps(body, sort_keys=True, separators=(",", ":")).encode()


def record_digest(record: RecordLike) -> str:
    """``sha256:<hex>`` of the record as canonical JSON (its content, not its layout)."""
    data = record.to_json() if isinstance(record, Record) else record
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def read_stamps(folder: Path) -> dict[str, Stamp]:
    """A row folder's stamps (``seed-<n>`` -> entry); none if it has no stamp file. A
    file that is not a stamp file is a ResultError naming it; an entry without a
    signature reads, and counts as no stamp (:func:`stamp_problems` names it)."""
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
        if not (isinstance(entry, dict) and set(_ENTRY) <= set(entry)
                <= set(_ENTRY) | set(_SIGNED) and entry["command"] in COMMANDS
                and all(isinstance(entry.get(name, ""), str) for name in _SIGNED)
                and all(value is None or isinstance(value, str) for value in entry.values())):
            raise ResultError(path, key, f"expected an entry with {', '.join(_ENTRY)}, a "
                              f"command of {' or '.join(COMMANDS)}, and a signer and "
                              "signature (text; every value text or null)")
    return stamps


def stamp_problem(entry: Stamp, allowed: list[AllowedSigner]) -> str | None:
    """Why a stamp counts as none (unsigned, or its signature does not verify for its
    signer with a listed key), or None where it counts."""
    if not all(name in entry for name in _SIGNED):
        return "it is not signed (stamps made before signatures, or written by hand)"
    try:
        check_signature(stamp_message(entry), entry["signature"], entry["signer"], allowed)
    except SignatureError as err:
        return f"its signature: {err}"
    return None


def counted_stamps(folder: Path, allowed: list[AllowedSigner]
                   ) -> tuple[dict[str, Stamp], list[str]]:
    """(the row's stamps that count, a line for each that does not, naming it and why)."""
    stamps, counted, problems = read_stamps(folder), {}, []
    for key, entry in stamps.items():
        why = stamp_problem(entry, allowed)
        if why is None:
            counted[key] = entry
        else:
            problems.append(f"{Path(folder) / STAMP_FILE}: {key}: counts as no stamp: {why}")
    return counted, problems


def add_stamps(folder: Path, records: Iterable[Record], command: str,
               signing: Signing) -> None:
    """Stamp ``records`` (all of one row, each re-evaluated and passed) in ``folder``,
    each entry signed by ``signing``'s key."""
    from taco_bench.records.provenance import git_state, package_versions

    stamps = read_stamps(folder)
    version, commit = package_versions()["taco-bench"], git_state()["commit"]
    for record in records:
        entry = {"record": record_digest(record), "command": command, "taco-bench": version,
                 "commit": commit, "checked": now_iso(), "signer": signing.signer}
        entry["signature"] = sign(stamp_message(entry), signing.key)
        stamps[f"seed-{record.seed}"] = entry
    ordered = dict(sorted(stamps.items(), key=lambda item: int(item[0].split("-")[-1])))
    atomic_write_text(Path(folder) / STAMP_FILE, json.dumps(ordered, indent=2) + "\n")


def row_mark(records: list[Record], stamps: Mapping[str, Stamp]
             ) -> str:
    """What was checked of a row's ``records``, as its cell on the page says it
    (``stamps``: those that count, :func:`counted_stamps`)."""
    passed = []
    for record in records:
        entry = stamps.get(f"seed-{record.seed}")
        if entry is not None and entry["record"] == record_digest(record):
            passed.append(entry)
    if not records or len(passed) < len(records):
        return CONSISTENCY_ONLY + (f" ({len(passed)} of {len(records)} seeds re-evaluated)"
                                   if passed else "")
    # the version, commit and signer are the stamp's own text: escaped, as all page text
    how = sorted({f"`{entry['command']}`, taco-bench {cell_text(entry['taco-bench'])}"
                  + (f" ({cell_text(str(entry['commit'])[:7])})" if entry["commit"] else "")
                  + f", signed by {cell_text(entry['signer'])}"
                  for entry in passed})
    return "re-evaluated: " + "; ".join(how)
