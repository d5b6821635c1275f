"""``python -m taco_bench.export RUN_DIRS... --csv out.csv``: every metric as one tidy table.

One row per number of every ``metrics.jsonl`` under the folders given (MTRL runs,
each transfer target, source runs): ``run, method, protocol, seed, env_steps, task,
metric, value``. A per-task number (``eval/success/reach``) has its task in ``task``
and ``eval/success`` in ``metric``; a number of the whole run leaves ``task`` empty.
The names are the sinks' (logs/scalars.py), so the table, TensorBoard and W&B hold
the same series under the same names. The table is written whole or not at all.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from collections.abc import Iterator
from pathlib import Path

from taco_bench.cards.tasksets import metaworld_task_names
from taco_bench.logs.metrics_file import read_metrics
from taco_bench.logs.scalars import header_of, line_scalars, line_step
from taco_bench.records.types import ResultError, load_record
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.run_files import METRICS as METRICS_FILE
from taco_bench.store.run_files import RESULT_FILE

COLUMNS = ("run", "method", "protocol", "budget", "overrides", "seed", "env_steps", "task",
           "metric", "value")
# A transfer target's outcome, from its run's result.json, as rows of its stage: the
# protocol's alpha is the mean of transfer/reached over seeds.
TARGET_FIELDS = ("n", "reached", "transfer_cost", "relative_transfer_cost", "final_success")


EXIT_USAGE = 2  # the command line or the files it names are not what it needs
EXIT_OS = 1  # the operating system refused the write (permission, disk full, ...)


def output_problem(path: Path, flag: str, folder: bool = False, example: str = "out"
                   ) -> str | None:
    """Why ``path`` (a command's ``flag``) cannot be written as a file (or, ``folder``,
    made a folder of files), said with the fix; None if it can be. Checked before
    anything is computed or written, so that a refused command leaves nothing."""
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        return (f"{flag} {path} is a file, and {flag} names the folder to write into: name "
                "a folder (it is made if missing)")
    if not folder and path.is_dir():
        return f"{flag} {path} is a folder: name the file to write, e.g. {path / example}"
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                return (f"{flag} {path}: {parent} is a file, so nothing can be written "
                        "under it: choose a path in a folder")
            break
    return None


def os_error_line(err: OSError, target: Path, atomic: bool = True) -> str:
    """An OSError met writing ``target``, as one line (``atomic``: written whole or not
    at all, so nothing was left half-written)."""
    return f"error: cannot write {target}: {err.strerror or err}" + (
        "; nothing was left half-written (files are written whole or not at all)"
        if atomic else "")


def metrics_files(roots: list[Path]) -> list[Path]:
    found = []
    for root in roots:
        root = Path(root)
        if root.is_file() and root.name == METRICS_FILE:
            found.append(root)
        elif root.is_dir():
            found.extend(sorted(root.rglob(METRICS_FILE)))
        else:
            raise FileNotFoundError(f"{root}: no such run folder or {METRICS_FILE}")
    return found


def split_task(metric: str, tasks: frozenset[str]) -> tuple[str, str]:
    """``eval/success/reach`` -> (``reach``, ``eval/success``); else ("", metric)."""
    head, _, last = metric.rpartition("/")
    return (last, head) if head and last in tasks else ("", metric)


def tidy_rows(path: Path, run: str) -> Iterator[tuple]:
    tasks = frozenset(metaworld_task_names())
    # Every line taken whole (a method's own kinds and fields too), and the header as the
    # JSON it is: export reads a bench's files as well as a run's (records/parts's
    # StageHeader is a run stage's), so what a header lacks is an empty cell, not an error.
    lines = read_metrics(path)  # names a line that is not a JSON object
    header = header_of(lines)
    if header is None:
        raise ValueError(f"{path}: no header line, so not a taco-bench metrics file")
    method = header.get("method", {}).get("name", "")
    protocol = header.get("protocol", {}).get("name", "")
    budget = header.get("budget", "")
    overrides = json.dumps(header.get("overrides") or {}, sort_keys=True)
    seed = header.get("seed", "")
    step = 0
    for line in lines:
        step = line_step(line, step)
        for metric, value in line_scalars(line).items():
            task, name = split_task(metric, tasks)
            yield (run, method, protocol, budget, overrides, seed, step, task, name, value)
    for field, value in _target_outcome(path).items():
        yield (run, method, protocol, budget, overrides, seed, step, path.parent.name,
               f"transfer/{field}", value)


def _target_outcome(path: Path) -> dict[str, str | float]:
    """A transfer target stage's outcome from its run's record (n, reached, the costs;
    empty where the stage is no target of a finished transfer run). Absent numbers
    (n/a: not reached) are left empty, not zero."""
    record_path = path.parent.parent / RESULT_FILE
    if not record_path.exists():
        return {}
    try:
        record = load_record(record_path)
    except ResultError as err:
        raise ValueError(str(err)) from None
    target = next((t for t in record.targets if t.task == path.parent.name), None)
    if target is None:  # an MTRL record has no targets
        return {}
    return {field: "" if getattr(target, field) is None else float(getattr(target, field))
            for field in TARGET_FIELDS}


def export_csv(roots: list[Path]) -> tuple[str, int, int]:
    """The CSV text, its number of rows and of metrics files."""
    files = metrics_files(roots)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    rows = 0
    for path in files:
        run = str(path.parent)
        for row in tidy_rows(path, run):
            writer.writerow(row)
            rows += 1
    return buffer.getvalue(), rows, len(files)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("run_dirs", nargs="+", type=Path, help="run folders (or --out roots)")
    parser.add_argument("--csv", required=True, type=Path, help="the table to write")
    args = parser.parse_args(argv)
    problem = output_problem(args.csv, "--csv", example="metrics.csv")
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        text, rows, files = export_csv(args.run_dirs)
    except (OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    if not files:
        print(f"error: no {METRICS_FILE} under {', '.join(map(str, args.run_dirs))}",
              file=sys.stderr)
        return EXIT_USAGE
    try:
        atomic_write_text(args.csv, text)  # makes its folder
    except OSError as err:
        print(os_error_line(err, args.csv), file=sys.stderr)
        return EXIT_OS
    print(f"{args.csv}: {rows} rows from {files} metrics files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
