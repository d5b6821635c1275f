"""``python -m taco_bench.leaderboard``: build ``leaderboard.md`` from ``results/``.

The page is generated, never edited: per protocol, one row per method with its seed
count, the paper's statistic (mean +- std over seeds), the IQM with a 95% stratified
bootstrap interval and the per-task (or per-target) numbers; the papers' own
numbers (``data/reported.toml``) follow as separate rows labelled as reported, each
pointing to a note with the code and protocol it was measured under and where each is
stated, and marked where that protocol is not the card's.

The page shows only what its build checked. Every build (and ``--check``, which CI runs,
and ``--verify``) runs on every record in results/ each check ``submit`` ran that the
repository can run again (:func:`admit`): the protocol and method cards as they are now
(versions, hashes), no overrides, the pinned packages, the protocol's arithmetic, the
metrics files the submission published beside the record (their hashes in its evidence,
their headers, their eval lines against its curve), and each row's seed count. A record
that fails one is refused by name on stderr and left off the page, and the command
exits 1; a row's seeds and marks count only what passed. Smoke-budget and misplaced
records stop the build (exit 2). The policies are not in the repository: their hashes
and their numbers are what ``--verify`` checks.
Each row says what was checked of its records (:mod:`taco_bench.records.stamps`):
re-evaluated (``--verify`` evaluates every record's final policies and snapshots from
the published policies again and stamps those that pass, by command and version), or
consistency-checked only.
The bootstrap uses a fixed seed, so the same results give the same page, byte for
byte (``--check`` compares the committed page with what the records give).

Each protocol section with records gets its figure, ``leaderboard/<protocol>.png``
beside the page: rliable's aggregates across its methods (:mod:`taco_bench.records.stats`).
PNG bytes vary with the matplotlib version, so a figure carries the digest of the
numbers it draws in a PNG text chunk, the page shows it, and ``--check`` compares
digests: a figure that is missing, stale, or left from a protocol with no records
fails it. A section without records has no figure: the paper's reported rows are
means and standard deviations, not per-run scores, so they have nothing to resample.

A build writes the page, the notes pages and the figures as one transaction
(:mod:`taco_bench.store.transaction`, its journal in ``leaderboard/``): a kill at any
point leaves them all as they were or a journal that the next build plays to its end,
and the next build removes the staged and temporary files a killed one left.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from taco_bench.cards.files import tomllib
from taco_bench.cards.protocols import FULL_BUDGET, ProtocolCard, load_protocol, protocol_names
from taco_bench.cards.tasksets import load_task_set
from taco_bench.export import os_error_line, output_problem
from taco_bench.records import stats
from taco_bench.records.locked_versions import version_mark
from taco_bench.records.measures import (
    iqm,
    mean_std,
    mtrl_success,
    probability_of_improvement,
    relative_transfer_cost,
    stratified_bootstrap,
    success_normalized_steps,
    transfer_cost,
)
from taco_bench.records.signatures import SignatureError, SigningError, read_allowed_signers
from taco_bench.records.stamps import (
    ALLOWED_SIGNERS,
    LEADERBOARD,
    Signing,
    add_stamps,
    counted_stamps,
    row_mark,
)
from taco_bench.records.types import Record, ResultError, TargetResult, load_record, record_type
from taco_bench.store.atomic import atomic_write_text
from taco_bench.store.run_files import folder_name

REPO = Path(__file__).resolve().parent.parent
REPORTED = Path(__file__).resolve().parent / "data" / "reported.toml"
BOOTSTRAP_SEED = 0
BOOTSTRAP_REPS = 2000
MTRL_REFERENCE = "mtsac"  # the probability of improvement is against this baseline
FIGURES = "leaderboard"  # the folder of the sections' figures, beside the page
EXIT_INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C during --verify
# What the "checked" column means (SUBMITTING.md, "What a row proves", says it too)
CHECKED_LEGEND = (
    "**checked** says what was checked of a row's records. *consistency-checked only*: "
    "this page's build checked each record again, as `submit` did, against its protocol "
    "and method cards, its own arithmetic and the metrics files published beside it in "
    "`results/` (their hashes and its curve); its numbers are self-reported. "
    "*re-evaluated*: its policies were evaluated again, by the command and taco-bench "
    "version named, as the verifier named signed (a stamp counts only signed with a key "
    "`results/allowed_signers` lists for them), and gave the record's final success "
    "exactly and its curve's success at the evaluation points 1/5, 2/5, 3/5 and 4/5 of "
    "the way through each stage (those it reached): exactly for a run on the CPU, within "
    "sampling error for one on a GPU (Fisher's exact test against 4x the goals, unseen "
    "by the run), so the curve came from "
    "policies that had those successes. No check proves the training budget "
    "(that the policies were trained as the record says, and not longer): only training "
    "again can. **≠ lock** marks a row with records made under other versions of torch, "
    "MuJoCo, Meta-World, numpy or gymnasium than uv.lock's (the reference runs' and CI's), "
    "and names them.",)


Results = dict[str, dict[str, list[Record]]]  # protocol -> method -> records


def load_results(results_dir: Path) -> Results:
    """protocol -> method -> records, from ``results/<protocol>/<method>/seed-<n>.json``."""
    found: Results = defaultdict(lambda: defaultdict(list))
    for path in sorted(Path(results_dir).glob("*/*/seed-*.json")):
        record = load_record(path)
        protocol, method = path.parent.parent.name, path.parent.name
        if record.budget != FULL_BUDGET:
            raise ResultError(path, "budget", "smoke-budget records never enter the "
                              "leaderboard; remove the file")
        expected = (record.protocol_name, folder_name(record.method_name),
                    f"seed-{record.seed}")
        if (protocol, method, path.stem) != expected:
            raise ResultError(path, "protocol/method/seed", f"the record says {expected}; "
                              f"it belongs in results/{'/'.join(expected)}.json")
        found[protocol][record.method_name].append(record)  # its name, not its folder
    return found


def _record_path(results_dir: Path, protocol: str, record: Record) -> Path:
    return (Path(results_dir) / protocol / folder_name(record.method_name)
            / f"seed-{record.seed}.json")


@dataclass(frozen=True)
class Admission:
    """What a build shows of ``results/`` and what it refused: every record held again to
    every check ``submit`` runs that the repository can run (its cards, its arithmetic,
    the metrics files published beside it, the row's seed count)."""

    shown: Results
    refused: list[str]  # "path: field: reason", each naming the fix


def admit(results_dir: Path, results: Results | None = None) -> Admission:
    """Every record of ``results_dir`` checked (:func:`taco_bench.runner.admission.
    admission_problems` and :func:`taco_bench.runner.verification.published_problems`); a
    row whose passing records are fewer than its protocol's seeds is refused whole."""
    from taco_bench.runner.admission import admission_problems, pinned_versions, seed_shortfall
    from taco_bench.runner.verification import published_problems

    results = load_results(results_dir) if results is None else results
    pins, refused = pinned_versions(), []
    shown: Results = defaultdict(dict)
    for protocol, by_method in sorted(results.items()):
        for method, records in sorted(by_method.items()):
            passed = []
            for record in sorted(records, key=lambda r: r.seed):
                path = _record_path(results_dir, protocol, record)
                card, problems = admission_problems(record, pins, FULL_BUDGET)
                if card is not None:
                    problems += published_problems(record, path.with_suffix(""))
                refused += [f"{path}: {field}: {reason}" for field, reason in problems]
                if not problems:
                    passed.append(record)
            short = seed_shortfall(protocol, [r.seed for r in passed]) if passed else None
            if short is not None:
                row = Path(results_dir) / protocol / folder_name(method)
                refused.append(f"{row}: {short} that pass (none of the row is shown)")
            elif passed:
                shown[protocol][method] = passed
    return Admission(shown, refused)


def _pct(value: float) -> str:
    return "n/a" if not np.isfinite(value) else f"{100 * value:.1f}"


def _num(value: float, digits: int = 3) -> str:
    if np.isnan(value):
        return "n/a"
    return "inf" if np.isinf(value) else f"{value:.{digits}f}"


# -- reported rows: the papers' numbers and the protocol each was measured under ----------
# The facts every block of reported.toml records in its `measured` table, each as
# {value, cite}, with the words the page uses for them. They are what a reader needs to
# tell whether a quoted number is comparable with the card's own rows.
MEASURED = {"code": "code", "total_env_steps": "env steps", "episode_length": "episode length",
            "goals": "goals", "eval_episodes_per_task": "evaluation episodes per task",
            "metaworld": "Meta-World", "seeds": "seeds"}
NOT_STATED = "not stated"  # a value no source gives; its cite says where we looked
_COUNTS = {"total_env_steps", "episode_length", "eval_episodes_per_task", "seeds"}
GOAL_SETTINGS = ("random", "fixed")  # a goal drawn from the task's set, or one per task
# Every card's runs draw one of the task's 50 goals at each reset
# (taco_bench/envs/task_set_env.py); no card field sets it, so it is stated here.
SUITE_GOALS = "random"
# What a row of each kind gives besides its name and method (the std is optional for
# mtrl: a number quoted without one shows "n/a").
ROW_NUMBERS = {"mtrl": ("mean",), "transfer": ("target", "cost", "success"),
               "fixed_phi": ("target", "mean", "std")}


def _check_fact(path: Path, field: str, name: str, fact: Any) -> None:
    if not isinstance(fact, dict) or set(fact) != {"value", "cite"}:
        raise ResultError(path, field, 'must be { value = ..., cite = "where it is stated" }')
    if not isinstance(fact["cite"], str) or not fact["cite"].strip():
        raise ResultError(path, f"{field}.cite", "must say where the value is stated "
                          f"(for {NOT_STATED!r}: where we looked)")
    value = fact["value"]
    if value == NOT_STATED:
        return
    if name in _COUNTS:
        ok, want = type(value) is int and value > 0, "a positive integer"
    elif name == "goals":
        ok, want = value in GOAL_SETTINGS, f"one of {GOAL_SETTINGS}"
    else:
        ok, want = isinstance(value, str) and bool(value.strip()), "a non-empty string"
    if not ok:
        raise ResultError(path, f"{field}.value", f"{value!r}: must be {want} or {NOT_STATED!r}")


# reported.toml's blocks as TOML tables: checked here field by field, shown as written
def load_reported(path: Path | None = None) -> dict[str, list[dict[str, Any]]]:
    """reported.toml (kind -> blocks), every block checked: a table, a protocol card, rows,
    and each MEASURED fact with its citation. A bad file fails the page, naming the file
    and the field, rather than showing a number without its protocol."""
    path = Path(path or REPORTED)
    try:
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ResultError(path, "(file)", str(err)) from None
    cards = set(protocol_names())
    for kind, blocks in data.items():
        if kind not in ROW_NUMBERS:
            raise ResultError(path, kind, f"unknown; the kinds are {', '.join(ROW_NUMBERS)}")
        if not (isinstance(blocks, list) and all(isinstance(b, dict) for b in blocks)):
            raise ResultError(path, kind, f"must be an array of tables ([[{kind}]])")
        for i, block in enumerate(blocks):
            where = f"{kind}[{i}]"
            for key, want in (("table", str), ("protocol", str), ("rows", list),
                              ("measured", dict)):
                if not isinstance(block.get(key), want):
                    raise ResultError(path, f"{where}.{key}", "missing" if key not in block
                                      else f"must be a {want.__name__}")
            for j, row in enumerate(block["rows"]):
                need = ("name", "method", *ROW_NUMBERS[kind])
                lacking = [key for key in need if not isinstance(row, dict) or key not in row]
                if lacking:
                    raise ResultError(path, f"{where}.rows[{j}].{lacking[0]}",
                                      f"missing: a {kind} row has {', '.join(need)}")
            if block["protocol"] not in cards:
                raise ResultError(path, f"{where}.protocol",
                                  f"{block['protocol']!r} is no protocol card")
            for key in ("uncited", "note"):
                if key in block and not (isinstance(block[key], str) and block[key].strip()):
                    raise ResultError(path, f"{where}.{key}", "must be a non-empty string")
            unknown = sorted(set(block["measured"]) - set(MEASURED))
            if unknown:
                raise ResultError(path, f"{where}.measured.{unknown[0]}",
                                  f"unknown; the fields are {', '.join(MEASURED)}")
            for name in MEASURED:
                field = f"{where}.measured.{name}"
                if name not in block["measured"]:
                    raise ResultError(path, field, f"missing (give {NOT_STATED!r} and where "
                                      "you looked if no source states it)")
                _check_fact(path, field, name, block["measured"][name])
    return data


def _show(value: Any) -> str:
    return f"{value:,}" if type(value) is int else str(value)


def _card_protocol(card: ProtocolCard) -> dict[str, int | str]:
    """The MEASURED facts a card fixes, as reported.toml words them (a transfer card's
    train stage is each target's: its steps are the cap n_max)."""
    stage = card.full.train
    return {"total_env_steps": stage.total_env_steps, "episode_length": stage.episode_length,
            "eval_episodes_per_task": stage.eval_episodes_per_task, "goals": SUITE_GOALS}


Notes = tuple[list[str], list[str]]  # (the page's short lines, the notes page's full ones)


def _reported(card: ProtocolCard, kinds: tuple[str, ...]) -> tuple[list, Notes]:
    """The reported rows of ``card``'s section, as (kind, row, label, seeds), and the notes
    under its table, one per block, lettered: on the page a line of provenance (code,
    protocol match, what was checked), on the protocol's notes page the protocol it was
    measured under and its sources. The label marks a block measured under other steps,
    episode length, evaluation episodes or goals than the card's (**≠ card**) and one
    whose numbers have no source we could cite (**uncited**)."""
    data = load_reported()
    blocks = [(kind, b) for kind in kinds for b in data.get(kind, [])
              if b["protocol"] == card.name]
    rows, short, notes = [], [], []
    for letter, (kind, block) in zip("abcdefghijklmnopqrstuvwxyz", blocks):
        facts = block["measured"]
        value = {name: fact["value"] for name, fact in facts.items()}
        ours = _card_protocol(card)
        differs = [f"{MEASURED[n]} {_show(value[n])} (card: {_show(v)})"
                   for n, v in ours.items() if value[n] not in (NOT_STATED, v)]
        unstated = [MEASURED[n] for n in ours if value[n] == NOT_STATED]
        version = ("version not stated" if value["metaworld"] == NOT_STATED
                   else value["metaworld"])
        label = (f"*reported (Meta-World {version}), {block['table']}* [{letter}]"
                 + (" **≠ card**" if differs else "")
                 + (" **uncited**" if "uncited" in block else ""))
        rows += [(kind, row, label, _show(value["seeds"])) for row in block["rows"]]
        note = [f"- [{letter}] {block['table']}, measured under: "
                + "; ".join(f"{MEASURED[n]} {_show(v)}" for n, v in value.items()) + "."]
        if differs:
            note.append(f"**≠ card:** {'; '.join(differs)}.")
        if unstated:
            note.append(f"Not stated, so not compared with the card: {', '.join(unstated)}.")
        if "uncited" in block:
            note.append(f"**Uncited:** {block['uncited']}")
        if "note" in block:
            note.append(block["note"])
        note.append("Sources: " + "; ".join(f"{MEASURED[n]}: {f['cite']}"
                                            for n, f in facts.items()) + ".")
        notes.append(" ".join(note))
        match = (f"≠ card: {'; '.join(differs)}" if differs else
                 f"as the card where stated ({len(unstated)} value(s) not stated)" if unstated
                 else "as the card")
        short.append(f"- [{letter}] {block['table']}: code {value['code']}; protocol {match}; "
                     "checked: the paper's number, not run here"
                     + ("; **uncited**" if "uncited" in block else "") + ".")
    return rows, (short, notes)


def _mtrl_section(card: ProtocolCard, records: dict[str, list[Record]],
                  marks: dict[str, str]) -> tuple[list[str], Notes]:
    from taco_bench.records.markdown import cell_text  # a record's text, as page text

    tasks = load_task_set(card.task_set).tasks
    lines = [f"Success rate (%) of the final policy, {card.full.train.eval_episodes_per_task} "
             "evaluation episodes per task on distinct goals. Headline: "
             + ("IQM" if card.aggregate == "iqm" else "mean ± std over seeds (the paper's)")
             + f". P(>{MTRL_REFERENCE}) is the probability of improvement over "
             f"{MTRL_REFERENCE}.", ""]
    header = ["method", "seeds", "checked", "mean ± std", "IQM [95% CI]",
              f"P(>{MTRL_REFERENCE})", *tasks]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    matrices = {method: np.array([[r.scores()[t] for t in tasks] for r in rs])
                for method, rs in records.items()}
    if not records:
        lines.append("| *no full-budget results yet* |" + " |" * (len(header) - 1))
    for method, scores in matrices.items():
        rng = np.random.default_rng(BOOTSTRAP_SEED)
        per_task, per_run = mtrl_success(scores)
        mean, std = mean_std(per_run)
        point, low, high = stratified_bootstrap(scores, iqm, rng, BOOTSTRAP_REPS)
        reference = matrices.get(MTRL_REFERENCE)
        poi = ("—" if reference is None or method == MTRL_REFERENCE
               else f"{probability_of_improvement(scores, reference):.2f}")
        lines.append("| " + " | ".join([
            cell_text(method), str(len(scores)), marks[method], f"{_pct(mean)} ± {_pct(std)}",
            f"{_pct(point)} [{_pct(low)}, {_pct(high)}]", poi,
            *(_pct(v) for v in per_task)]) + " |")
    reported, notes = _reported(card, ("mtrl",))
    for _, row, label, seeds in reported:
        lines.append("| " + " | ".join([
            f"{row['name']} — {label}", seeds, "—",
            f"{row['mean']:.1f} ± " + (f"{row['std']:.1f}" if "std" in row else "n/a"),
            "—", "—", *("—" for _ in tasks)]) + " |")
    return lines, notes


def _target_runs(records: list[Record]) -> dict[str, list[TargetResult]]:
    runs: dict[str, list[TargetResult]] = defaultdict(list)
    for record in records:
        for target in record.targets:
            runs[target.task].append(target)
    return runs


def _transfer_section(card: ProtocolCard, records: dict[str, list[Record]],
                      marks: dict[str, str]) -> tuple[list[str], Notes]:
    from taco_bench.records.markdown import cell_text  # a record's text, as page text

    scratch = _target_runs(records.get(card.scratch_method, []))
    fixed = card.transfer_mode == "fixed-phi"
    lines = [f"n: env steps (millions) to an evaluation success ≥ {card.success_threshold}, "
             f"mean over the seeds that reached it within {card.full.train.total_env_steps:,} "
             "steps; α: the fraction that did; transfer cost n / n_scratch and relative "
             "transfer cost (n/α) / (n_scratch/α_scratch), against "
             f"{card.scratch_method} (SAC-scratch)."
             + (" Headline for fixed-Phi: final success (%), mean ± std." if fixed else ""), ""]
    header = ["target", "method", "seeds", "checked", "n (M)", "α", "transfer cost",
              "relative cost", "final success (%)"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows = []
    for method, method_records in records.items():
        for task, runs in sorted(_target_runs(method_records).items()):
            n = [np.nan if r.n is None else float(r.n) for r in runs]
            mean_n, alpha, _ = success_normalized_steps(n)
            base = [np.nan if r.n is None else float(r.n) for r in scratch.get(task, [])]
            cost = transfer_cost(n, base) if base else np.nan
            relative = relative_transfer_cost(n, base) if base else np.nan
            final_mean, final_std = mean_std([r.final_success for r in runs])
            rows.append((task, method, [
                cell_text(task), cell_text(method), str(len(runs)), marks[method],
                _num(mean_n / 1e6, 2),
                f"{alpha:.1f}",
                _num(cost), _num(relative), f"{_pct(final_mean)} ± {_pct(final_std)}"]))
    if not rows:
        lines.append("| *no full-budget results yet* |" + " |" * (len(header) - 1))
    for _, _, cells in sorted(rows, key=lambda r: (r[0], r[1])):
        lines.append("| " + " | ".join(cells) + " |")
    reported, notes = _reported(card, ("transfer", "fixed_phi"))
    for kind, row, label, seeds in reported:
        cells = (["—", f"{row['success']:.1f}", f"{row['cost']:.3f}", "—", "—"]
                 if kind == "transfer" else
                 ["—", "—", "—", "—", f"{row['mean']:.1f} ± {row['std']:.1f}"])
        lines.append("| " + " | ".join([row["target"], f"{row['name']} — {label}",
                                         seeds, "—", *cells]) + " |")
    return lines, notes


def _figure_lines(card: ProtocolCard, result: stats.Aggregates, folder: str = FIGURES
                  ) -> list[str]:
    score = record_type(card.kind).SCORE
    where = f"{folder}/{card.name}.png" if folder else f"{card.name}.png"
    return [f"![{card.name}: IQM and mean with 95% CIs, performance profile, probability "
            f"of improvement]({where})", "",
            f"Figure: rliable's aggregates over this suite's rows above (not the reported "
            f"ones); a score is the {score} of one seed; IQM and mean with 95% stratified "
            f"bootstrap intervals, the performance profile with its band, P(X > Y) with its "
            f"interval; figure data `{stats.digest(result)[:19]}`.", ""]


INTRO = (
    "Generated from `results/` by `python -m taco_bench.leaderboard`; do not edit by hand. "
    "Our rows ran on Meta-World v3; rows marked *reported (Meta-World v2)* are the papers' "
    "numbers, outside the statistics, each with a line under its table: its code, whether "
    "it was measured under the card's protocol, and what was checked. **checked** says what "
    "this repository's build checked of our rows' records; **≠ card**, **≠ lock** and "
    "**uncited** are explained, with every note and source, on each protocol's notes page "
    "(`leaderboard/<protocol>.md`, and the docs site's Leaderboard pages).")
FULL_INTRO = (
    "Generated from `results/` by `python -m taco_bench.leaderboard`, with leaderboard.md: "
    "the same table, with the full notes and sources. Results here ran on Meta-World v3 "
    "(see each record's versions); the papers' numbers were measured on Meta-World v2 and "
    "appear only as rows marked *reported (Meta-World v2)*, outside the statistics. Each "
    "such row's letter points to the note under its table: the code and protocol it was "
    "measured under, with the sources; **≠ card** marks a row measured under other env "
    "steps, episode length, evaluation episodes or goals than the card's, **uncited** one "
    "whose number has no source we could cite. Only records that pass every check this "
    "build runs (a protocol card as it is now among them) are counted; IQM intervals are "
    "95% stratified bootstrap intervals "
    f"({BOOTSTRAP_REPS} replicates, seed {BOOTSTRAP_SEED}).")


@dataclass(frozen=True)
class Pages:
    """One build: the page (tables, a line of provenance per reported row), each
    protocol's notes page (the same table, the full notes and sources), and the aggregates
    each section's figure draws."""

    page: str
    notes: dict[str, str]  # protocol -> its notes page (leaderboard/<protocol>.md)
    figures: dict[str, stats.Aggregates]
    refused: list[str]  # the records left off the page, each "path: field: reason"
    stamp_notes: list[str]  # the stamps that count as none, each naming why


def build_pages(results_dir: Path) -> Pages:
    admission = admit(results_dir)
    allowed = read_allowed_signers(Path(results_dir) / ALLOWED_SIGNERS)
    out = ["# taco-bench leaderboard", "", INTRO, "", *CHECKED_LEGEND, ""]
    notes_pages, figures, stamp_notes = {}, {}, []
    for name in protocol_names():
        card = load_protocol(name)
        records = admission.shown.get(name, {})
        head = [f"{card.description} Reproduces `{card.reported_in}`; card v{card.version}, "
                f"`{card.hash[:19]}`; {card.seeds} seeds per method.", ""]
        section = _mtrl_section if card.kind == "mtrl" else _transfer_section
        marks = {}
        for method, rs in records.items():
            stamps, problems = counted_stamps(results_dir / name / folder_name(method), allowed)
            stamp_notes += problems
            marks[method] = (row_mark(list(rs), stamps)
                             + version_mark(rs))
        table, (short, full) = section(card, records, marks)
        link = f"{FIGURES}/{name}.md"
        out += [f"## {name}", "", *head, *table, "", *short, *([""] if short else []),
                f"Notes and sources: [{link}]({link}).", ""]
        notes = [f"# {name}: notes and sources", "", FULL_INTRO, "", *CHECKED_LEGEND, "",
                 *head, *table, "", *full, *([""] if full else [])]
        if records:
            reference = MTRL_REFERENCE if card.kind == "mtrl" else card.scratch_method
            try:
                figures[name] = stats.aggregate(
                    *stats.score_matrices([r for rs in records.values() for r in rs]),
                    reference=reference, seed=BOOTSTRAP_SEED, reps=BOOTSTRAP_REPS)
            except stats.StatsError as err:
                raise ResultError(results_dir / name, "tasks", str(err)) from None
            out += _figure_lines(card, figures[name])
            notes += _figure_lines(card, figures[name], folder="")
        notes_pages[name] = "\n".join(notes).rstrip() + "\n"
    return Pages("\n".join(out).rstrip() + "\n", notes_pages, figures, admission.refused,
                 stamp_notes)


def build(results_dir: Path) -> tuple[str, dict[str, stats.Aggregates]]:
    """(the page, protocol -> the aggregates its figure draws) from ``results_dir``."""
    pages = build_pages(results_dir)
    return pages.page, pages.figures


def render(results_dir: Path) -> str:
    return build(results_dir)[0]


def png_digest(path: Path) -> str | None:
    """The data digest a figure was drawn from (its PNG text chunk), or None (also for
    a file that is no PNG: --check then calls it stale, not a crash)."""
    from PIL import Image  # matplotlib's own PNG library

    from taco_bench.store.reading import FIGURE_LIMIT, InputFileError, check_regular

    try:
        check_regular(path, FIGURE_LIMIT, "figure")  # a FIFO named <protocol>.png would hang
        with Image.open(path) as image:
            return getattr(image, "text", {}).get(stats.DIGEST_KEY)
    except (OSError, InputFileError):  # PIL's UnidentifiedImageError, a truncated file
        return None


def figure_problems(folder: Path, figures: dict[str, stats.Aggregates]) -> list[str]:
    """What is wrong with the figures in ``folder`` against what the records give."""
    problems = []
    for name, result in sorted(figures.items()):
        path = folder / f"{name}.png"
        if not path.exists():
            problems.append(f"{path} is missing")
        elif png_digest(path) != stats.digest(result):
            problems.append(f"{path} was drawn from other numbers than {name}'s records give")
    made = read_manifest(folder)  # a PNG of the user's own, not in it, is left alone
    extra = sorted(name for name in made - {f"{n}.png" for n in figures} if name.endswith(".png"))
    problems += [f"{folder / name} belongs to no protocol with records" for name in extra]
    return problems


# The files the leaderboard made in its folder, so that it removes only those it made and
# no longer makes (a figure of a protocol left without records) and leaves a user's own.
MANIFEST = "manifest.json"


def read_manifest(folder: Path) -> set[str]:
    from taco_bench.store.reading import InputFileError, load_json

    try:
        data = load_json(folder / MANIFEST, "leaderboard manifest")
    except FileNotFoundError:
        return set()
    except InputFileError:  # unreadable: trust none of it, remove nothing
        return set()
    names = data.get("made", []) if isinstance(data, dict) else []
    # a plain name in this folder only: a manifest edited to name ../x removes nothing
    return {n for n in names if isinstance(n, str) and n == Path(n).name and n != MANIFEST}


def folder_problems(folder: Path, names: list[str]) -> list[str]:
    """Why the leaderboard may not write ``names`` into ``folder``: a symlink, to the folder
    or to one of its files, would send the write (or a removal) out of it."""
    if folder.is_symlink():
        return [f"{folder} is a symlink: the leaderboard writes only into a real folder "
                "beside its page; replace the link by a folder"]
    return [f"{folder / name} is a symlink: the leaderboard writes only regular files; "
            "remove the link" for name in [*names, MANIFEST] if (folder / name).is_symlink()]


def tidy_folder(folder: Path, made: list[str]) -> list[Path]:
    """Remove what an earlier build made and this one does not (never a symlink, never a
    file it did not make), then record what this one made."""
    removed = []
    for name in sorted(read_manifest(folder) - set(made)):
        path = folder / name
        if path.is_file() and not path.is_symlink():
            path.unlink()
            removed.append(path)
    atomic_write_text(folder / MANIFEST, json.dumps({"made": sorted(made)}, indent=1) + "\n")
    return removed


def notes_problems(folder: Path, notes: dict[str, str]) -> list[str]:
    """Each protocol's notes page that is missing or not what the records give."""
    from taco_bench.store.reading import PAGE_LIMIT, InputFileError, read_text_limited

    problems = []
    for name, text in sorted(notes.items()):
        path = folder / f"{name}.md"
        try:
            current = read_text_limited(path, PAGE_LIMIT, "notes page")
        except FileNotFoundError:
            problems.append(f"{path} is missing")
            continue
        except (OSError, InputFileError) as err:
            problems.append(str(err))
            continue
        if current != text:
            problems.append(f"{path} is not what the records and reported numbers give")
    return problems


def figure_png(name: str, result: stats.Aggregates) -> bytes:
    """A section's figure, as the PNG bytes the build puts in place with the page."""
    import io

    import matplotlib

    from taco_bench.plot import draw_aggregate  # matplotlib only when drawing

    buffer = io.BytesIO()
    with matplotlib.rc_context({"savefig.format": "png"}):
        draw_aggregate(name, result, buffer)  # type: ignore[arg-type]  (savefig takes it)
    return buffer.getvalue()


def finish_killed_build(out: Path, folder: Path) -> list[str]:
    """What a build killed half-way left (the caller holds ``folder``): its committed
    journal played to the end, or its staged files removed, and the temporary files of
    its killed writes, in ``folder`` and those of the page beside it. A line each."""
    from glob import escape

    from taco_bench.store.atomic import TMP_SUFFIX, remove_orphans
    from taco_bench.store.transaction import STAGED, recover

    done = recover(folder, [folder] if folder.is_dir() else [], what="leaderboard build")
    if not out.parent.is_dir():
        return done
    stale = [p for p in out.parent.glob(f".{escape(out.name)}{STAGED}*")
             if p.is_file() and not p.name.endswith(TMP_SUFFIX)]
    for path in stale:
        path.unlink(missing_ok=True)
    done += [f"removed {p}, staged by a leaderboard build that never committed" for p in stale]
    for pattern in (f".{escape(out.name)}.pid*{TMP_SUFFIX}",
                    f"..{escape(out.name)}{STAGED}*{TMP_SUFFIX}"):
        done += [f"removed {p}, left by a write that was killed"
                 for p in remove_orphans(out.parent, pattern)]
    return done


def _verify_record(record: Record, card: ProtocolCard, folder: Path, name: str
                   ) -> tuple[bool, list[str]]:
    """Whether one record (``name``: protocol/method/seed-n) was evaluated, and its
    problems against its policies in ``folder``, each stage's policy evaluated again."""
    from taco_bench.cards.files import UnknownNameError
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.verification import published_policies, stage_reevaluation_problems

    method = record.method_name
    try:
        get_method(method)
    except UnknownNameError:
        return False, [f"{name}: method '{method}' is not installed, so its policies cannot "
                       "be evaluated: install the plugin that provides it, then verify again"]
    if record.schema_version < 3:
        return False, [f"{name}: a record of schema {record.schema_version} keeps no "
                       "snapshot policies, so its curve cannot be re-evaluated (its row stays "
                       "consistency-checked only): resubmit it from a run of this taco-bench"]
    files, snapshots = published_policies(record, folder)
    missing = [str(path) for path in files.values() if not path.exists()]
    if missing:
        return False, [f"{name}: no policy {', '.join(missing)}"]
    problems = []
    for stage, path in files.items():  # one at a time, so that a failure names its file
        found = stage_reevaluation_problems(record, stage, path, card,
                                            snapshots.get(stage, {}))
        problems += [f"{name}: {field}: {reason}" for field, reason in found]
    return True, problems


def verify(results_dir: Path, policies: Path, signing: Signing | None = None) -> int:
    """Every record the page shows (those of ``results_dir`` made under a current card)
    against its policies in ``policies`` (``<protocol>/<method>/seed-<n>/final.pt`` or
    ``<target>.pt``, and their snapshots ``<stage>@<env_steps>.pt``), evaluated again;
    the records it leaves out are listed, with why. Each record that passes is stamped
    in its row's verified.json (:mod:`taco_bench.records.stamps`)."""
    admission = admit(results_dir)
    problems, checked = [], 0
    passed: dict[Path, list[Record]] = defaultdict(list)
    for protocol, by_method in sorted(admission.shown.items()):
        card = load_protocol(protocol)
        for method, records in sorted(by_method.items()):
            for record in records:
                name = f"{protocol}/{method}/seed-{record.seed}"
                print(f"verifying {name} ...", flush=True)
                folder = policies / protocol / folder_name(method) / f"seed-{record.seed}"
                evaluated, found = _verify_record(record, card, folder, name)
                problems += found
                checked += evaluated
                if evaluated and not found:
                    passed[results_dir / protocol / folder_name(method)].append(record)
    for row, records in sorted(passed.items()) if signing is not None else ():
        add_stamps(row, list(records), LEADERBOARD, signing)
    for line in admission.refused:
        print(f"refused {line}", file=sys.stderr)
    for line in problems:
        print(f"  - {line}", file=sys.stderr)
    print(f"verified {checked} record(s) against their policies in {policies}: "
          f"{len(problems)} problem(s)" + (f", {len(admission.refused)} refusal(s) (their "
                                           "records are not on the page)"
                                           if admission.refused else ""),
          file=sys.stderr if problems or admission.refused else sys.stdout)
    stamped = sum(map(len, passed.values()))
    if stamped and signing is None:
        print(f"{stamped} record(s) passed; no stamp written, as none would count unsigned: "
              "pass --sign-key and --signer to stamp them (SUBMITTING.md, 'Verifiers')")
    elif stamped:
        print(f"stamped the {stamped} record(s) that passed as re-evaluated (verified.json "
              f"in their rows' folders of {results_dir}): rebuild the page with `python -m "
              "taco_bench.leaderboard` and commit both", flush=True)
    return 1 if problems or admission.refused else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.leaderboard",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("--results", default=str(REPO / "results"), help="results folder")
    parser.add_argument("--out", default=str(REPO / "leaderboard.md"), help="page to write")
    parser.add_argument("--check", action="store_true",
                        help="do not write: exit 1 if the page differs from what it should be")
    parser.add_argument("--verify", metavar="POLICIES", default=None,
                        help="do not build the page: evaluate every record's final policies "
                        "and snapshots from this folder again (submit's --policies), stamp "
                        "those that pass as re-evaluated (results/<protocol>/<method>/"
                        "verified.json), and exit 1 on any difference")
    from taco_bench.cli import add_signing_flags, signing_from

    add_signing_flags(parser)
    args = parser.parse_args(argv)
    from taco_bench.cards.schema import CardError
    from taco_bench.cli import one_line

    signing = signing_from(parser, args)
    from taco_bench.store.reading import PAGE_LIMIT, InputFileError, read_text_limited

    if not Path(args.results).is_dir():  # a typo must not give an empty page (and delete
        # the figures of the sections it empties)
        print(f"error: --results {args.results} is not a folder (the submitted records: "
              "results/ at the repository's root, or where submit --results put them)",
              file=sys.stderr)
        return 2
    from taco_bench.store.atomic import folder_lock
    from taco_bench.store.transaction import pending, recover

    journal = pending(Path(args.results))
    if journal is not None and (args.check or args.verify is not None):
        print(f"error: {journal}: a submit into {args.results} was killed after it committed "
              "and before all its files were in place: build the page (python -m "
              "taco_bench.leaderboard), or run any submit, to complete it first",
              file=sys.stderr)
        return 2
    if journal is not None:  # complete it, as the submit would have: then the page
        with folder_lock(Path(args.results)):
            for line in recover(Path(args.results), []):
                print(line, file=sys.stderr)
    out = Path(args.out)
    folder = out.parent / FIGURES
    if args.verify is None:
        problem = output_problem(out, "--out", example="leaderboard.md")
        if problem is None and folder.exists() and not folder.is_dir():
            problem = (f"--out {out}: its figures go into {folder}, which is a file: move "
                       "the file, or choose another --out")
        if problem:
            print(f"error: {problem}", file=sys.stderr)
            return 2
    try:
        if args.verify is not None:
            try:
                return verify(Path(args.results), Path(args.verify), signing)
            except OSError as err:  # the stamps could not be written
                print(os_error_line(err, Path(err.filename or args.results)), file=sys.stderr)
                return 1
        pages = build_pages(Path(args.results))
        page, figures = pages.page, pages.figures
    except (ResultError, CardError, SignatureError, SigningError) as err:  # a record, a
        # card or the allowed signers that cannot be read, a stamp that cannot be signed
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: --verify evaluates for minutes; nothing was
        # written yet (verify writes nothing; a build writes after this)
        print("stopped by Ctrl-C before anything was written: run the same command again",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    for line in pages.refused:  # on the page: only what passed; CI fails on these
        print(f"refused {line}", file=sys.stderr)
    for line in pages.stamp_notes:  # the rows lose their mark; nothing else fails
        print(f"stamp {line}", file=sys.stderr)
    if args.check:
        try:
            current = (read_text_limited(out, PAGE_LIMIT, "leaderboard page")
                       if out.exists() else "")
        except (OSError, InputFileError) as err:  # a FIFO, a folder, /dev/zero, unreadable
            print(f"error: {one_line(err)}", file=sys.stderr)
            return 2
        problems = [*(f"refused {line}" for line in pages.refused),
                    *figure_problems(folder, figures),
                    *notes_problems(folder, pages.notes)]
        made = {*(f"{name}.md" for name in pages.notes), *(f"{name}.png" for name in figures)}
        if read_manifest(folder) != made:
            problems.append(f"{folder / MANIFEST} does not list what the build makes")
        if current != page:
            problems.insert(0, f"{out} is not what {args.results} gives")
        for line in problems:
            print(f"  - {line}", file=sys.stderr)
        if problems:
            print("regenerate them with `python -m taco_bench.leaderboard` and commit "
                  f"{out.name} and {FIGURES}/", file=sys.stderr)
            return 1
        print(f"{out} and its {len(figures)} figure(s) match {args.results}")
        return 0
    made = [*(f"{name}.md" for name in pages.notes), *(f"{name}.png" for name in figures)]
    refused = folder_problems(folder, made)
    if refused:
        for line in refused:
            print(f"error: {line}", file=sys.stderr)
        return 2
    from taco_bench.store.transaction import commit_files

    try:
        writes = [(out, page.encode()),
                  *((folder / f"{name}.md", text.encode())
                    for name, text in sorted(pages.notes.items())),
                  *((folder / f"{name}.png", figure_png(name, result))
                    for name, result in sorted(figures.items()))]
        folder.mkdir(parents=True, exist_ok=True)
        with folder_lock(folder):  # one build at a time writes this page and folder
            for line in finish_killed_build(out, folder):
                print(line, file=sys.stderr)
            # the manifest lists what an earlier build made too, until tidy_folder has
            # removed what this one no longer makes: a kill between them loses no name
            listed = sorted({*made, *read_manifest(folder)})
            commit_files(folder, [*writes, (folder / MANIFEST, json.dumps(
                {"made": listed}, indent=1).encode() + b"\n")])
            removed = tidy_folder(folder, made)
    except OSError as err:
        print(os_error_line(err, Path(err.filename or out)), file=sys.stderr)
        return 1
    drawn = [folder / f"{name}.png" for name in sorted(figures)]
    print(f"wrote {out}" + (f" and {', '.join(map(str, drawn))}" if drawn else "")
          + (f"; removed {', '.join(map(str, removed))}, which it had made" if removed else ""))
    if pages.refused:
        print(f"{len(pages.refused)} problem(s) above: the page shows only the records that "
              f"passed every check; fix or remove the others in {args.results}",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
