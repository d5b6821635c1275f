"""``python -m taco_bench.plot RUN_DIRS...``: figures from runs, as PNG files.

* ``success_curves.png``: evaluation success over env steps, mean over seeds with a
  95% bootstrap band, one panel per protocol (MTRL) or transfer target; each method's
  label gives its area under the success curve (records.success_auc), mean over seeds;
* ``transfer_cost.png``: relative transfer cost per target against SAC-scratch;
* ``w_pca.png``: the PCA of the learned compositional vectors w_tau (the paper's
  PCA figure), for compositional methods;
* ``aggregate_<protocol>.png``: per protocol, rliable's aggregates across methods: IQM
  and mean with 95% stratified-bootstrap intervals, the performance profile with its
  band, and the probability of improvement between methods (scores as
  :mod:`taco_bench.records.stats` defines them: per-task final success for MTRL, per-target
  final success for transfer).

Records are a run folder's ``result.json`` or a ``results/<protocol>/<method>/seed-<n>.json``.
A figure with nothing to draw is not written (and the command says so).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.protocols import load_protocol
from taco_bench.export import EXIT_OS, EXIT_USAGE, os_error_line, output_problem
from taco_bench.methods.registry import get_method
from taco_bench.records import stats
from taco_bench.records.measures import relative_transfer_cost
from taco_bench.records.types import Record, RecordLike, ResultError, as_record, load_record
from taco_bench.store.checkpoint import load_checkpoint
from taco_bench.store.run_files import BEST, CHECKPOINT, RESULT_FILE


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend, imported at the first figure (half
    a second that `--help` and a refused argument do not pay)."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot

    return matplotlib.pyplot


Records = list[tuple[Path, RecordLike]]  # (the folder it was read from, the record)

FIGSIZE = (12.0, 7.0)
DPI = 100  # so every figure is 1200 x 700 pixels
BAND_SEED = 0


def find_records(run_dirs: list[Path]) -> list[tuple[Path, Record]]:
    """(folder, record) of every run folder's result.json and every submitted
    ``results/`` record (seed-<n>.json) under the given folders."""
    found = []
    for root in run_dirs:
        paths = [*Path(root).rglob(RESULT_FILE), *Path(root).rglob("seed-*.json")]
        for path in sorted(paths):
            found.append((path.parent, load_record(path)))
    return found


def mean_band(curves: list[list[tuple[int, float]]], rng: np.random.Generator, reps: int = 500
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, mean, low, high of curves [(env_steps, success)] over seeds. A curve that
    stopped early (transfer stops at the threshold) holds its last value."""
    xs = np.array(sorted({x for curve in curves for x, _ in curve}))
    table = np.empty((len(curves), len(xs)))
    for i, curve in enumerate(curves):
        steps = np.array([x for x, _ in curve])
        values = np.array([y for _, y in curve])
        index = np.searchsorted(steps, xs, side="right") - 1
        table[i] = np.where(index >= 0, values[np.clip(index, 0, None)], values[0])
    means = table.mean(axis=0)
    picks = rng.integers(0, len(curves), size=(reps, len(curves)))
    replicates = table[picks].mean(axis=1)
    low, high = np.quantile(replicates, [0.025, 0.975], axis=0)
    return xs, means, low, high


def _save(fig, path: Path, text: dict[str, str] | None = None) -> Path:
    """Write the PNG without the matplotlib version in it (the same numbers give the
    same file on one matplotlib) and with ``text`` as PNG text chunks."""
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None, **(text or {})})
    pyplot().close(fig)
    return path


def _panels(count: int):
    cols = min(count, 3)
    rows = int(np.ceil(count / cols))
    fig, axes = pyplot().subplots(rows, cols, figsize=FIGSIZE, dpi=DPI, squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    return fig, axes.flat


def plot_success_curves(records: Records, out: Path) -> Path | None:
    panels: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for _, record in records:
        record = as_record(record)
        # one panel a protocol and budget: a smoke curve never shares a full one's axes
        protocol = f"{record.protocol_name} ({record.budget} budget)"
        for stage in record.stages().values():  # MTRL's one, or each target
            title = f"{protocol}: {stage.label}" if stage.label else protocol
            panels[title][record.method_name].append(stage)
    if not panels:
        return None
    fig, axes = _panels(len(panels))
    rng = np.random.default_rng(BAND_SEED)
    for ax, (title, methods) in zip(axes, sorted(panels.items())):
        for method, stages in sorted(methods.items()):
            xs, mean, low, high = mean_band([stage.mean_curve for stage in stages], rng)
            seeds = f"{len(stages)} seed{'' if len(stages) == 1 else 's'}"
            auc = np.mean([stage.success_auc for stage in stages])  # over seeds
            ax.plot(xs, mean, label=f"{method} ({seeds}; success AUC {auc:.2f})")
            ax.fill_between(xs, low, high, alpha=0.25)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel("evaluation success")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
    return _save(fig, out / "success_curves.png")


def plot_transfer_cost(records: Records, out: Path) -> Path | None:
    n_by: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for _, record in records:
        record = as_record(record)
        for target in record.targets:  # none in an MTRL record
            n = np.nan if target.n is None else float(target.n)
            n_by[(record.protocol_name, target.task)][record.method_name].append(n)
    bars = []
    for (protocol, task), methods in sorted(n_by.items()):
        scratch = methods.get("sac")
        if scratch is None:
            continue
        for method, n in sorted(methods.items()):
            if method != "sac":
                bars.append((f"{task}\n({protocol})", method, relative_transfer_cost(n, scratch)))
    if not bars:
        return None
    fig, ax = pyplot().subplots(figsize=FIGSIZE, dpi=DPI)
    labels = sorted({b[0] for b in bars})
    methods = sorted({b[1] for b in bars})
    width = 0.8 / len(methods)
    for j, method in enumerate(methods):
        values = [next((v for lab, m, v in bars if lab == label and m == method), np.nan)
                  for label in labels]
        shown = [v if np.isfinite(v) else 0.0 for v in values]
        positions = np.arange(len(labels)) + j * width
        ax.bar(positions, shown, width, label=method)
        for x, v in zip(positions, values):
            if not np.isfinite(v):  # inf: only scratch reached it; nan: neither did
                ax.annotate("only SAC-scratch\nreached it" if np.isinf(v) else
                            "neither\nreached it", (x, 0.02), ha="center", fontsize=6)
    if not any(np.isfinite(v) for _, _, v in bars):
        ax.text(0.5, 0.6, "No transfer cost to draw: no target was reached by both the method "
                "and SAC-scratch\n(the cost needs both runs to reach the success threshold; "
                "smoke budgets are far too short to)", transform=ax.transAxes, ha="center",
                va="center", fontsize=8, wrap=True)
    ax.axhline(1.0, color="black", linewidth=1, linestyle="--", label="SAC-scratch = 1")
    ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels, fontsize=7)
    ax.set_ylabel("relative transfer cost (lower is better)")
    ax.legend(fontsize=8)
    return _save(fig, out / "transfer_cost.png")


def _w_of(method: str, run_dir: Path) -> np.ndarray | None:
    """The compositional vectors w [tasks, K] in the run's last checkpoint, as the method
    reads them from its saved state (its ``task_weights``); None for a method that has
    none, or is not installed, and for a run with no checkpoint."""
    try:
        task_weights = getattr(get_method(method).load(), "task_weights", None)
    except UnknownNameError:
        return None
    if task_weights is None:  # no w to read: its checkpoints are not even opened
        return None
    for name in (CHECKPOINT, BEST):
        if (run_dir / name).exists():
            w = task_weights(load_checkpoint(run_dir / name)["agent"])
            return None if w is None else np.asarray(w)
    return None


def plot_w_pca(records: Records, out: Path) -> Path | None:
    runs = []
    for run_dir, record in records:
        record = as_record(record)
        for run in record.multitask_runs(run_dir):  # the MTRL run, or each target's source
            w = _w_of(record.method_name, run.folder)
            if w is not None:
                runs.append((run.folder, f"{record.method_name} {run.name} seed {record.seed}",
                             w, run.tasks))
    # one panel a run: a transfer's source may be an MTRL record's own run (cards/twins.py)
    by_run: dict[Path, tuple] = {}
    for folder, title, w, tasks in runs:
        by_run.setdefault(folder.resolve(), (title, w, tasks))
    unique = {title: (w, tasks) for title, w, tasks in by_run.values()}
    if not unique:
        return None
    fig, axes = _panels(min(len(unique), 6))
    for ax, (title, (w, tasks)) in zip(axes, sorted(unique.items())):
        centred = w - w.mean(axis=0)
        _, singular, vt = np.linalg.svd(centred, full_matrices=False)
        total = float((singular ** 2).sum())
        share = [float(v ** 2) / total if total > 0 else 0.0 for v in singular[:2]] + [0.0]
        points = centred @ vt[:2].T if vt.shape[0] >= 2 else np.c_[centred @ vt[:1].T,
                                                                   np.zeros(len(w))]
        ax.scatter(points[:, 0], points[:, 1])
        for (x, y), task in zip(points, tasks):
            ax.annotate(task, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_title(f"PCA of w_tau: {title}", fontsize=9)
        ax.set_xlabel(f"PC 1 ({share[0]:.0%} of the variance of w)")
        ax.set_ylabel(f"PC 2 ({share[1]:.0%})")
    return _save(fig, out / "w_pca.png")


# -- aggregates across methods (rliable's figures) ----------------------------------------
def _intervals(ax, stats_of: dict[str, stats.MethodStats], which: str, colours: dict) -> None:
    """One horizontal interval per method, best IQM at the top (rliable's style)."""
    for row, (method, entry) in enumerate(reversed(stats_of.items())):
        point, low, high = getattr(entry, which)
        ax.barh(row, high - low, left=low, height=0.6, color=colours[method], alpha=0.75)
        ax.plot([point, point], [row - 0.3, row + 0.3], color="black", linewidth=2)
    ax.set_yticks(range(len(stats_of)), [f"{m} ({e.runs})" for m, e in
                                         reversed(stats_of.items())], fontsize=8)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel(f"{'IQM' if which == 'iqm' else 'mean'} score (95% CI)")


def draw_aggregate(title: str, result: stats.Aggregates, path: Path, score: str = "score"
                   ) -> Path:
    """IQM, mean, performance profile and probability of improvement, in one PNG that
    carries :func:`taco_bench.records.stats.digest` of what it draws."""
    fig, axes = pyplot().subplots(2, 2, figsize=FIGSIZE, dpi=DPI)
    palette = pyplot().get_cmap("tab10")
    colours = {m: palette(i % 10) for i, m in enumerate(sorted(result.methods))}
    _intervals(axes[0, 0], result.methods, "iqm", colours)
    _intervals(axes[0, 1], result.methods, "mean", colours)
    profile = axes[1, 0]
    for method, entry in result.methods.items():
        point, low, high = entry.profile
        profile.plot(result.taus, point, color=colours[method], label=method)
        profile.fill_between(result.taus, low, high, color=colours[method], alpha=0.2)
    profile.set_xlabel("success threshold tau")
    profile.set_ylabel("fraction of run-task scores > tau")
    profile.set_ylim(-0.02, 1.02)
    profile.legend(fontsize=7)
    _pair_panel(axes[1, 1], result)
    columns = score.rsplit(" ", 1)[-1]  # "task" or "target"
    count = len(result.tasks)
    fig.suptitle(f"{title}: {score} over {count} {columns}{'' if count == 1 else 's'}; (n): "
                 "runs of a method",
                 fontsize=10)
    return _save(fig, path, {stats.DIGEST_KEY: stats.digest(result)})


def _pair_panel(ax, result: stats.Aggregates) -> None:
    if not result.pairs:
        ax.set_axis_off()
        ax.text(0.5, 0.5, "one method: no pair to compare", ha="center", va="center")
        return
    for row, (_, _, (point, low, high)) in enumerate(reversed(result.pairs)):
        ax.barh(row, high - low, left=low, height=0.6, color="tab:blue", alpha=0.6)
        ax.plot([point, point], [row - 0.3, row + 0.3], color="black", linewidth=2)
    ax.set_yticks(range(len(result.pairs)), [f"P({x} > {y})" for x, y, _ in
                                             reversed(result.pairs)], fontsize=7)
    ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("probability of improvement (95% CI)")


def records_by_protocol(records: Records) -> dict[str, list[Record]]:
    by_protocol: dict[str, list[Record]] = defaultdict(list)
    for _, record in records:
        record = as_record(record)
        by_protocol[record.protocol_name].append(record)
    return dict(sorted(by_protocol.items()))


def plot_aggregates(records: Records, out: Path) -> list[Path]:
    """One aggregate figure per protocol; a protocol whose records do not make one
    score matrix is named and left out, the others are still drawn."""
    paths = []
    for protocol, found in records_by_protocol(records).items():
        # a transfer's pairs: each method against SAC-scratch, the method first
        try:
            card = load_protocol(protocol)
            reference = card.scratch_method if card.kind == "transfer" else None
        except UnknownNameError:  # a protocol this install has no card for: every pair
            reference = None
        try:
            result = stats.aggregate(*stats.score_matrices(found), reference=reference)
        except stats.StatsError as err:
            print(f"aggregates: {err}", file=sys.stderr)
            continue
        score = found[0].SCORE
        paths.append(draw_aggregate(protocol, result, out / f"aggregate_{protocol}.png", score))
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.plot", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from taco_bench.cli import add_version_flag

    add_version_flag(parser)
    parser.add_argument("run_dirs", nargs="+", help="run folders (or folders holding them)")
    parser.add_argument("--out", default="plots", help="folder for the PNG files")
    args = parser.parse_args(argv)
    out = Path(args.out)
    problem = output_problem(out, "--out", folder=True)
    if problem:
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        records = find_records([Path(d) for d in args.run_dirs])
    except ResultError as err:
        print(f"error: {err} (not a valid result record: rerun its run, or leave its folder "
              "out)", file=sys.stderr)
        return EXIT_USAGE
    if not records:
        print(f"no {RESULT_FILE} under {', '.join(args.run_dirs)}", file=sys.stderr)
        return EXIT_USAGE
    from taco_bench.cards.schema import CardError
    from taco_bench.cli import one_line
    from taco_bench.store.checkpoint import CheckpointError

    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, plot in (("success curves", plot_success_curves),
                           ("transfer cost", plot_transfer_cost), ("PCA of w", plot_w_pca),
                           ("aggregates", plot_aggregates)):
            made = plot(records, out)
            paths = made if isinstance(made, list) else [made] if made else []
            print(f"{name}: {', '.join(map(str, paths))}" if paths
                  else f"{name}: nothing to draw in these runs")
    except OSError as err:  # permission, disk full, a figure's name taken by a folder
        print(os_error_line(err, Path(err.filename or out), atomic=False),
              file=sys.stderr)
        return EXIT_OS
    except (CardError, CheckpointError) as err:  # a card or checkpoint a figure reads
        print(f"error: {one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    return 0


if __name__ == "__main__":
    sys.exit(main())
