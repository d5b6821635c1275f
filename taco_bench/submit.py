"""``python -m taco_bench.submit RUN_DIR``: check result records and add them to results/.

Every ``result.json`` under RUN_DIR (the ``--out`` of ``taco_bench.evaluate``) is
checked: the schema; the full budget; no ``--set`` overrides; the protocol card's
hash equals the current card's; the method card's hash equals the installed
method's; the pinned packages (Meta-World, MuJoCo) at the pinned versions; and, per
(protocol, method), the protocol's number of seeds. Anything wrong is reported with
the file, the field and the fix, and then nothing is written: a submission lands
whole or not at all. Two submits into one results/ at once go one after the other (a
lock on the folder): the second sees the first's records, and refuses to replace one
with other numbers unless it is given --replace. Accepted records go to
``results/<protocol>/<method>/seed-<n>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from importlib.metadata import PackageNotFoundError, requires
from pathlib import Path
from typing import Any

from taco_bench.atomic import atomic_write_bytes, folder_lock
from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.overrides import Overrides, method_card_for
from taco_bench.cards.protocols import FULL_BUDGET, load_protocol
from taco_bench.evaluate import one_line
from taco_bench.evidence import (
    folder_problems,
    record_problems,
    run_folder_policies,
    stage_reevaluation_problems,
)
from taco_bench.methods.registry import get_method
from taco_bench.results import (
    RESULT_FILE,
    ResultError,
    folder_name,
    read_record,
    submission_files,
)
from taco_bench.verification import SUBMIT, add_stamps

REPO = Path(__file__).resolve().parent.parent


def pinned_versions() -> dict[str, str]:
    """name -> version for every ``==`` requirement of taco-bench (from its metadata)."""
    try:
        lines = requires("taco-bench") or []
    except PackageNotFoundError:
        lines = []
    pins = {}
    for line in lines:
        spec = line.split(";")[0].strip()
        if "==" in spec:
            name, version = (part.strip() for part in spec.split("==", 1))
            pins[name] = version
    return pins


EXIT_INTERRUPTED = 130  # 128 + SIGINT


def check_record(path: Path, record: dict[str, Any], pins: dict[str, str],
                 verify: bool = False) -> list[str]:
    """Problems with one (schema-valid) record, each naming the field and the fix: its
    provenance, the protocol's budget and its own arithmetic, the run folder's files
    it came from, and (``verify``) its final policies evaluated again."""
    problems = []

    def problem(field: str, reason: str) -> None:
        problems.append(f"{path}: {field}: {reason}")

    if record["budget"] != FULL_BUDGET:
        problem("budget", f"is '{record['budget']}'; only full-budget runs are submitted "
                "(rerun with --budget full)")
    if record["overridden"]:
        changed = ", ".join(f"{key}={value}" for key, value in record["overrides"].items())
        problem("overridden", f"the run changed card values ({changed or 'by --set'}); rerun "
                "without --set so that it is comparable")
    card = None
    try:
        card = load_protocol(record["protocol"]["name"])
        if card.name != record["protocol"]["name"]:  # results/ files records by card name
            problem("protocol.name", f"'{record['protocol']['name']}' is an alias of the "
                    f"protocol card '{card.name}'; a record names its card (runs write it "
                    "so): the record was edited, rerun it")
            card = None
        elif record["protocol"]["hash"] != card.hash:
            problem("protocol.hash", f"differs from the current {card.name} card "
                    f"({card.hash[:19]}): the card changed since; rerun under the current card")
            card = None
    except UnknownNameError as err:
        problem("protocol.name", f"{err}")
    try:
        entry = get_method(record["method"]["name"])
        installed = entry.card()
        current = installed.hash
        if card is not None:  # the card its full stage runs with (method_overrides applied)
            current = method_card_for(installed, card.full.train, Overrides(),
                                      card.stage_origin(FULL_BUDGET, "train")).hash
        ran_card = record["method"].get("card")  # records before card versions: v1
        ran = ran_card.get("version", 1) if isinstance(ran_card, dict) else 1
        if isinstance(ran, int) and ran < installed.version:
            problem("method.card.version", f"the run used {installed.name} card v{ran}; the "
                    f"installed card is v{installed.version}, which changed "
                    f"{installed.change_since(ran)}: rerun under the current card")
        elif isinstance(ran, int) and ran > installed.version:
            problem("method.card.version", f"the run used {installed.name} card v{ran}, newer "
                    f"than the installed v{installed.version}: submit with the taco-bench "
                    "version that has that card")
        elif record["method"]["hash"] != current:
            problem("method.hash", f"differs from the installed method's card "
                    f"({current[:19]}): rerun with the current card")
    except UnknownNameError as err:
        problem("method.name", f"{err} (install the plugin that provides it)")
    for package, version in pins.items():
        ran = record["versions"].get(package)
        if ran != version:
            used = "no recorded version" if ran is None else ran
            problem(f"versions.{package}", f"the run used {used}, the benchmark pins "
                    f"{version}; rerun with {package}=={version}")
    if card is None or record["budget"] != FULL_BUDGET:
        return problems  # the checks below compare against the card's full budget
    found = record_problems(record, card) + folder_problems(record, path.parent)
    if verify and not found:
        print(f"verifying {path}: evaluating its final policies and snapshots again",
              flush=True)
        policies, snapshots = run_folder_policies(record, path.parent)
        found = [problem for stage, policy in policies.items()  # a failure names its file
                 for problem in stage_reevaluation_problems(record, stage, policy, card,
                                                            snapshots.get(stage, {}))]
    for field, reason in found:
        problem(field, reason)
    return problems


def collect(run_dir: Path, verify: bool = False
            ) -> tuple[dict[tuple[str, str], dict[int, tuple]], list[str]]:
    groups: dict[tuple[str, str], dict[int, tuple]] = defaultdict(dict)
    problems: list[str] = []
    paths = sorted(Path(run_dir).rglob(RESULT_FILE))
    if not paths:
        problems.append(f"{run_dir}: no {RESULT_FILE} found: point at the --out folder of "
                        "`python -m taco_bench.evaluate`")
    pins = pinned_versions()
    for path in paths:
        try:
            record = read_record(path)
        except ResultError as err:
            problems.append(f"{err} (the file is not a valid result record; rerun the run)")
            continue
        problems += check_record(path, record, pins, verify)
        key = (record["protocol"]["name"], record["method"]["name"])
        if record["seed"] in groups[key]:
            problems.append(f"{path}: seed: seed {record['seed']} of {key[1]} on {key[0]} "
                            f"appears twice (also {groups[key][record['seed']][0]})")
        groups[key][record["seed"]] = (path, record)
    for (protocol, method), seeds in sorted(groups.items()):
        try:
            needed = load_protocol(protocol).seeds
        except UnknownNameError:
            continue  # already reported per record
        if len(seeds) < needed:
            problems.append(f"{run_dir}: {protocol}/{method}: {len(seeds)} seed(s) "
                            f"({', '.join(map(str, sorted(seeds)))}), the protocol needs "
                            f"{needed}; run the others "
                            f"with --seeds 0-{needed - 1}")
    return groups, problems


def _write(groups: dict[tuple[str, str], dict[int, tuple]], results: Path, policies: Path,
           replace: bool, refuse: bool, verified: bool = False) -> list[str]:
    """Write the accepted records into ``results`` and their policies into ``policies``,
    unless a record would silently replace one with other numbers (without
    ``replace``) or ``refuse``; returns those problems (then nothing is written). Call
    it holding the results folder's lock."""
    problems, writes = [], []
    for (protocol, method), seeds in sorted(groups.items()):
        for seed, (path, record) in sorted(seeds.items()):
            target = results / protocol / folder_name(method) / f"seed-{seed}.json"
            text = json.dumps(record, indent=2, sort_keys=True) + "\n"
            if target.exists() and target.read_text() != text and not replace:
                problems.append(f"{path}: seed: results already hold {target}, with other "
                                "numbers; pass --replace to supersede it")
            writes.append((target, text.encode()))
            folder = policies / protocol / folder_name(method) / f"seed-{seed}"
            for name, source in submission_files(record, path.parent).items():
                if source.exists():
                    writes.append((folder / name, source.read_bytes()))
    if problems or refuse:
        return problems
    for target, data in writes:
        atomic_write_bytes(target, data)
    for (protocol, method), seeds in sorted(groups.items()) if verified else ():
        add_stamps(results / protocol / folder_name(method),
                   [record for _, record in seeds.values()], SUBMIT)
    return []


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.submit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="the --out folder of taco_bench.evaluate")
    parser.add_argument("--results", default=str(REPO / "results"), help="results folder")
    parser.add_argument("--replace", action="store_true",
                        help="replace records already in results/ for the same seeds")
    parser.add_argument("--verify", action="store_true",
                        help="also evaluate every final policy again (CPU, the protocol's "
                        "goals) and refuse a record whose success differs")
    parser.add_argument("--policies", default=str(REPO / "policies"),
                        help="where the final policies go (not into git: see SUBMITTING.md)")
    args = parser.parse_args(argv)
    try:
        groups, problems = collect(Path(args.run_dir), args.verify)
    except KeyboardInterrupt:  # --verify evaluates for minutes; nothing is written yet
        print("stopped by Ctrl-C before anything was written: run the same command again",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    results, policies = Path(args.results), Path(args.policies)
    try:
        if problems:  # refused already: the records results/ holds only reported
            problems += _write(groups, results, policies, args.replace, refuse=True)
        else:
            # The check against results/ and the writes under one lock: two submits at
            # once go one after the other, and the second sees the first's records.
            with folder_lock(results, on_wait=lambda: print(
                    f"{results} is in use by another submit: waiting for it to finish",
                    file=sys.stderr, flush=True)):
                problems += _write(groups, results, policies, args.replace, refuse=False,
                                   verified=args.verify)
    except OSError as err:
        print(f"error: {one_line(err)} (--results {results}, --policies {policies}: "
              "folders this user can write to)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # each file is written whole (atomic), so a rerun finishes
        print("stopped by Ctrl-C while writing: the files written are whole; run the same "
              "command again to write the rest", file=sys.stderr)
        return EXIT_INTERRUPTED
    if problems:
        print(f"submission refused; nothing was written ({len(problems)} problem(s)):",
              file=sys.stderr)
        for line in problems:
            print(f"  - {line}", file=sys.stderr)
        return 1
    records = sum(len(seeds) for seeds in groups.values())
    print(f"accepted {records} record(s) into {args.results}, their policies into "
          f"{args.policies}; now run `python -m taco_bench.leaderboard`, commit results/ and "
          "leaderboard.md, and publish the policies folder (SUBMITTING.md)")
    print("re-evaluated: their final policies and snapshots gave their curves (their rows "
          "are marked so); the training budget stays self-reported" if args.verify else
          "self-reported: these records were checked against their protocol, their own "
          "arithmetic and their run's files, not re-evaluated (their rows are marked "
          "consistency-checked only); --verify evaluates their policies again")
    return 0


if __name__ == "__main__":
    sys.exit(main())
