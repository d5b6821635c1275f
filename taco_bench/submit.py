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
``results/<protocol>/<method>/seed-<n>.json``. A record of another budget (a smoke
run) is refused in one line that says so.

``--dry-run`` rehearses a submission on runs of any budget (a smoke run's records are
held against the card's smoke budget, as full ones against the full budget): every
check above, ``--verify``'s re-evaluation if given and the check against results/,
and nothing written; it says what it would accept (exit 0) or refuse (exit 1).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

from taco_bench.cards.protocols import FULL_BUDGET, ProtocolCard
from taco_bench.cli import add_signing_flags, add_version_flag, one_line, signing_from
from taco_bench.records.evidence_files import published_metrics, submission_files
from taco_bench.records.signatures import SigningError
from taco_bench.records.stamps import SUBMIT, Signing, add_stamps
from taco_bench.records.types import Record, ResultError, load_record, record_text
from taco_bench.runner.admission import admission_problems, pinned_versions, seed_shortfall
from taco_bench.runner.verification import (
    GPU_RECHECK_FACTOR,
    folder_problems,
    run_folder_policies,
    stage_reevaluation_problems,
)
from taco_bench.store.atomic import folder_lock
from taco_bench.store.run_files import RESULT_FILE, folder_name
from taco_bench.store.transaction import commit_files, recover

REPO = Path(__file__).resolve().parent.parent


EXIT_INTERRUPTED = 130  # 128 + SIGINT


Problem = tuple[str, str]  # (field, reason), as taco_bench.runner.verification gives them


def smoke_refusal(path: Path, budget: str) -> str:
    """The one line for a record of another budget than full: nothing else about it can
    make it submittable, so nothing else is said (its method card, shrunk by the
    budget's method_overrides, would only differ from the full stage's)."""
    return (f"{path}: budget: is '{budget}', and the leaderboard takes full-budget records "
            f"only: submit runs made with --budget full (submit --dry-run rehearses a "
            f"submission on {budget} runs)")


def _verify_problems(record: Record, path: Path, card: ProtocolCard,
                     budget: str) -> list[Problem]:
    policies, snapshots = run_folder_policies(record, path.parent)
    kept = sum(len(points) for points in snapshots.values())
    what = (f"its final policies and {kept} curve snapshot(s)" if kept else
            "its final policies (its run kept no curve snapshots: a smoke budget keeps none)")
    print(f"verifying {path}: evaluating {what} again", flush=True)
    problems = [problem for stage, policy in policies.items()  # a failure names its file
                for problem in stage_reevaluation_problems(record, stage, policy, card,
                                                           snapshots.get(stage, {}), budget)]
    if not problems:  # what it found, said (a failure says it as its problems)
        how = ("exactly (a CPU run: evaluation is deterministic)"
               if record.device.startswith("cpu") else
               "the final exactly, the snapshots within sampling error of an evaluation "
               f"on {GPU_RECHECK_FACTOR}x as many goals the run did not use (a GPU run)")
        print("  re-evaluated: each stage's final success"
              + (f" and the curve at its {kept} snapshot point(s)" if kept else "")
              + f" as the record says, {how}", flush=True)
    return problems


def check_record(path: Path, record: Record, pins: dict[str, str],
                 verify: bool = False, dry_run: bool = False) -> list[str]:
    """Problems with one (schema-valid) record, each naming the field and the fix: its
    provenance, the protocol's budget and its own arithmetic, the run folder's files
    it came from, and (``verify``) its final policies evaluated again. A record of
    another budget than full is refused in one line, unless ``dry_run`` (a rehearsal):
    then it is held against its own budget of the card, as a full one is against full."""
    budget = record.budget
    if budget != FULL_BUDGET and not dry_run:
        return [smoke_refusal(path, budget)]
    card, problems = admission_problems(record, pins, budget)
    if card is not None:  # the run folder's files, against the card's budget
        found = folder_problems(record, path.parent)
        if verify and not found and not problems:
            found = _verify_problems(record, path, card, budget)
        problems += found
    return [f"{path}: {field}: {reason}" for field, reason in problems]


Groups = dict[tuple[str, str], dict[int, tuple]]  # (protocol, method) -> seed -> (path, record)


def _seed_problems(run_dir: Path, groups: Groups, dry_run: bool
                   ) -> tuple[list[str], list[str]]:
    """(problems, notes): each (protocol, method) needs the protocol's number of seeds.
    A rehearsal on small runs (no full-budget record in the group) usually has fewer,
    so there the shortfall is a note, not a refusal."""
    problems, notes = [], []
    for (protocol, method), seeds in sorted(groups.items()):
        short = seed_shortfall(protocol, list(seeds))
        if short is None:
            continue
        line = f"{run_dir}: {protocol}/{method}: {short}"
        full = any(record.budget == FULL_BUDGET for _, record in seeds.values())
        (notes if dry_run and not full else problems).append(line)
    return problems, notes


def collect(run_dir: Path, verify: bool = False, dry_run: bool = False
            ) -> tuple[Groups, list[str], list[str]]:
    """(the records by (protocol, method) and seed, the problems, the notes) of every
    record under ``run_dir``; ``dry_run``: a rehearsal (check_record's)."""
    groups: Groups = defaultdict(dict)
    problems: list[str] = []
    paths = sorted(Path(run_dir).rglob(RESULT_FILE))
    if not paths:
        problems.append(f"{run_dir}: no {RESULT_FILE} found: point at the --out folder of "
                        "`python -m taco_bench.evaluate`")
    pins = pinned_versions()
    for path in paths:
        try:
            record = load_record(path)
        except ResultError as err:
            problems.append(f"{err} (the file is not a valid result record; rerun the run)")
            continue
        problems += check_record(path, record, pins, verify, dry_run)
        if record.budget != FULL_BUDGET and not dry_run:
            continue  # refused in its one line; not counted among the seeds submitted
        key = (record.protocol_name, record.method_name)
        if record.seed in groups[key]:
            problems.append(f"{path}: seed: seed {record.seed} of {key[1]} on {key[0]} "
                            f"appears twice (also {groups[key][record.seed][0]})")
        groups[key][record.seed] = (path, record)
    seed_problems, notes = _seed_problems(run_dir, groups, dry_run)
    return groups, problems + seed_problems, notes


def _write(groups: Groups, results: Path, policies: Path, replace: bool, refuse: bool,
           stamp_with: Signing | None = None) -> list[str]:
    """Write the accepted records into ``results`` and their policies into ``policies``,
    unless a record would silently replace one with other numbers (without
    ``replace``) or ``refuse``; returns those problems (then nothing is written). Call
    it holding the results folder's lock."""
    from taco_bench.store.reading import (
        CHECKPOINT_LIMIT,
        JSON_LIMIT,
        METRICS_LIMIT,
        InputFileError,
        read_bytes_limited,
    )

    problems, writes = [], []
    for (protocol, method), seeds in sorted(groups.items()):
        for seed, (path, record) in sorted(seeds.items()):
            target = results / protocol / folder_name(method) / f"seed-{seed}.json"
            text = record_text(record)  # as the run wrote it: the same record, the same bytes
            try:  # within limits: a FIFO or /dev/zero put in results/ is a line, not a hang
                held = (read_bytes_limited(target, JSON_LIMIT, "result record")
                        if target.exists() else None)
            except InputFileError as err:
                held = None
                problems.append(f"{err}: remove it, and submit again")
            if held is not None and held != text.encode() and not replace:
                problems.append(f"{path}: seed: results already hold {target}, with other "
                                "numbers; pass --replace to supersede it")
            writes.append((target, text.encode()))
            # each stage's metrics.jsonl beside the record, so that every build of the
            # leaderboard checks the record's evidence and curve against it again
            published = [(target.with_suffix("") / name, source, METRICS_LIMIT, "metrics file")
                         for name, source in published_metrics(record, path.parent).items()]
            folder = policies / protocol / folder_name(method) / f"seed-{seed}"
            published += [(folder / name, source, CHECKPOINT_LIMIT, "policy")
                          for name, source in submission_files(record, path.parent).items()]
            for destination, source, limit, what in published:
                if not source.exists():
                    continue
                try:  # hashed as a regular file by the checks; read as one here too
                    writes.append((destination, read_bytes_limited(source, limit, what)))
                except InputFileError as err:
                    problems.append(str(err))
    if problems or refuse:
        return problems
    commit_files(results, writes)  # every record and policy of the submission, or none
    for (protocol, method), seeds in sorted(groups.items()) if stamp_with else ():
        add_stamps(results / protocol / folder_name(method),
                   [record for _, record in seeds.values()], SUBMIT, stamp_with)
    return []


def _say_refused(head: str, problems: list[str]) -> None:
    print(f"{head}; nothing was written ({len(problems)} problem(s)):", file=sys.stderr)
    for line in problems:
        print(f"  - {line}", file=sys.stderr)


def _proof_line(verified: bool, signed: bool = False) -> str:
    """What an accepted row proves: re-evaluated, or consistency-checked only."""
    if verified and signed:
        return ("re-evaluated: their final policies and snapshots gave their curves, and your "
                "signed stamps say so (their rows are marked so where results/allowed_signers "
                "lists your key); the training budget stays self-reported")
    if verified:
        return ("re-evaluated here, but not stamped: a stamp counts only signed (--sign-key, "
                "--signer), so their rows are marked consistency-checked only until a listed "
                "verifier runs leaderboard --verify on the published policies")
    return ("self-reported: these records were checked against their protocol, their own "
            "arithmetic and their run's files, not re-evaluated (their rows are marked "
            "consistency-checked only); --verify evaluates their policies again")


def _plan_lines(groups: Groups, results: Path, policies: Path) -> list[str]:
    """What a submit would write, a line per (protocol, method)."""
    lines = []
    for (protocol, method), seeds in sorted(groups.items()):
        budgets = sorted({record.budget for _, record in seeds.values()})
        files = sum(source.exists() for path, record in seeds.values()
                    for source in submission_files(record, path.parent).values())
        where = f"{protocol}/{folder_name(method)}"
        lines.append(f"{protocol}/{method}: seed(s) {', '.join(map(str, sorted(seeds)))} "
                     f"({', '.join(budgets)} budget) -> {results / where}/seed-<n>.json, "
                     f"{files} policy file(s) -> {policies / where}/seed-<n>/")
    return lines


def _rehearse(args: argparse.Namespace, groups: Groups, problems: list[str],
              notes: list[str]) -> int:
    """--dry-run: every check of a submission, the one against results/ included, and
    nothing written (not even the lock, which would make the results folder)."""
    results, policies = Path(args.results), Path(args.policies)
    try:
        problems += _write(groups, results, policies, args.replace, refuse=True)
    except OSError as err:
        print(f"error: {one_line(err)} (--results {results}: a folder this user can read)",
              file=sys.stderr)
        return 1
    for note in notes:
        print(f"note: {note}")
    if problems:
        _say_refused("dry run: submit would refuse this submission", problems)
        return 1
    records = sum(len(seeds) for seeds in groups.values())
    print(f"dry run: submit would accept {records} record(s); nothing was written:")
    for line in _plan_lines(groups, results, policies):
        print(f"  {line}")
    budgets = {record.budget for seeds in groups.values() for _, record in seeds.values()}
    if budgets != {FULL_BUDGET}:
        print("the leaderboard takes full-budget records only: run with --budget full, "
              "then submit without --dry-run")
    print(_proof_line(args.verify))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.submit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(parser)
    parser.add_argument("run_dir", help="the --out folder of taco_bench.evaluate")
    parser.add_argument("--results", default=str(REPO / "results"), help="results folder")
    parser.add_argument("--replace", action="store_true",
                        help="replace records already in results/ for the same seeds")
    parser.add_argument("--verify", action="store_true",
                        help="also evaluate every final policy again (CPU, the protocol's "
                        "goals) and refuse a record whose success differs")
    parser.add_argument("--policies", default=str(REPO / "policies"),
                        help="where the final policies go (not into git: see SUBMITTING.md)")
    parser.add_argument("--dry-run", action="store_true",
                        help="rehearse: every check (with --verify, the re-evaluation too), "
                        "on runs of any budget (smoke too, each held against its own "
                        "budget), and write nothing; exit 0 if it would be accepted")
    add_signing_flags(parser)
    args = parser.parse_args(argv)
    signing = signing_from(parser, args)
    from taco_bench.cards.schema import CardError

    try:
        groups, problems, notes = collect(Path(args.run_dir), args.verify, args.dry_run)
    except CardError as err:  # a card folder or file that cannot be read: every record's
        print(f"error: {one_line(err)}", file=sys.stderr)  # check needs the cards
        return 2
    except KeyboardInterrupt:  # --verify evaluates for minutes; nothing is written yet
        print("stopped by Ctrl-C before anything was written: run the same command again",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.dry_run:
        return _rehearse(args, groups, problems, notes)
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
                for line in recover(results, [results, policies]):  # a killed submit's
                    print(line, file=sys.stderr)
                problems += _write(groups, results, policies, args.replace, refuse=False,
                                   stamp_with=signing if args.verify else None)
    except OSError as err:
        print(f"error: {one_line(err)} (--results {results}, --policies {policies}: "
              "folders this user can write to)", file=sys.stderr)
        return 1
    except SigningError as err:  # after the commit: the records are in, unstamped
        print(f"error: {err}; the records are in {results}, not stamped: sign them with "
              "`python -m taco_bench.leaderboard --verify POLICIES --sign-key KEY --signer "
              "NAME`", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # all or nothing (store/transaction.py)
        print("stopped by Ctrl-C while writing: the submission is in place whole or not at "
              "all (the next submit or leaderboard build completes a committed one)",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    if problems:
        _say_refused("submission refused", problems)
        return 1
    records = sum(len(seeds) for seeds in groups.values())
    print(f"accepted {records} record(s) into {args.results}, their policies into "
          f"{args.policies}; now run `python -m taco_bench.leaderboard`, commit results/ and "
          "leaderboard.md, and publish the policies folder (SUBMITTING.md)")
    print(_proof_line(args.verify, signing is not None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
