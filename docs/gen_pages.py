"""The docs site's generated pages, written at build time: never edit them, never commit them.

MkDocs runs this file as a hook (``hooks:`` in mkdocs.yml): before every build,
``on_config`` writes the pages below into ``docs/site/`` (git ignores them; the pages
committed there are ``index.md`` and ``api/``) and sets the navigation, so that
``mkdocs build`` and ``mkdocs serve`` need no step before them. ``python
docs/gen_pages.py`` writes the same pages without building, to read them.

What is generated, and from what, so that no page can drift from what runs:

* ``protocols/<name>.md``: one per protocol card, every value of the card loaded by
  ``taco_bench.cards.protocols.load_protocol`` with the file and line it comes from
  (or the schema default it falls back to) and the schema's help for it;
* ``methods/<name>.md``: one per reference method card, the fidelity table of
  ``taco_bench.methods.fidelity`` (the same rows docs/FIDELITY.md holds);
* ``getting-started.md``, ``environments.md``, ``running.md``: the README's sections,
  with the task-set cards, the spaces of a real env and the output of a smoke run;
* ``statistics.md`` and ``figures/``: the figures ``taco_bench.plot`` draws from a smoke
  run of ``evaluate --method taco --protocol transfer-3to1 --budget smoke``, made at
  build time and kept in ``build/docs-smoke/`` until the code or the cards change;
* ``submitting.md``, ``evidence.md``, ``fidelity.md``: SUBMITTING.md, docs/EVIDENCE.md
  and docs/FIDELITY.md as they are.

``TACO_BENCH_DOCS_SMOKE=DIR`` takes the run and the figures from ``DIR`` (as this
file leaves them in ``build/docs-smoke/``) instead of making them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SITE_SRC = REPO / "docs" / "site"
SMOKE_CACHE = REPO / "build" / "docs-smoke"
# What the smoke run behind the figures and the getting-started output runs.
SMOKE_COMMAND = ["-m", "taco_bench.evaluate", "--method", "taco", "--protocol", "transfer-3to1",
                 "--budget", "smoke", "--vector-mode", "sync"]
# Written here at every build; everything else in docs/site/ is committed.
GENERATED = ("protocols", "methods", "figures", "leaderboard", "getting-started.md",
             "environments.md", "running.md", "statistics.md", "submitting.md", "evidence.md",
             "fidelity.md")
FIGURE_CAPTIONS = {
    "success_curves.png": "Evaluation success over env steps: mean over seeds with a 95% "
                          "bootstrap band, one panel per protocol (MTRL) or transfer target.",
    "transfer_cost.png": "Relative transfer cost per target against SAC-scratch (at the smoke "
                         "budget no run reaches the threshold, so there is no cost to draw).",
    "w_pca.png": "PCA of the learned compositional vectors w_tau, for compositional methods.",
}


def _write(path: Path, text: str) -> None:
    """Write only what changed, so that ``mkdocs serve`` does not rebuild in a loop."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def readme_section(title: str, level: int = 2) -> str:
    """The body of one README section (up to the next heading of its level or above)."""
    text = (REPO / "README.md").read_text()
    marks = "#" * level
    match = re.search(rf"^{marks} {re.escape(title)}\n(.*?)(?=^#{{1,{level}}} |\Z)", text,
                      re.S | re.M)
    if match is None:
        raise SystemExit(f"docs/gen_pages.py: README.md has no section '{marks} {title}' "
                         "(renamed? update the title here)")
    return match.group(1).strip() + "\n"


# --- protocol cards -----------------------------------------------------------------------

def toml_lines(path: Path) -> dict[tuple, tuple[int, str]]:
    """(table..., key) -> (line number, the line's comment) for every key of a card file.

    Enough TOML for the cards: ``[a.b]`` and ``[[a]]`` tables (the n-th ``[[a]]`` is
    ``("a", n)``), ``key = value`` lines, and multi-line strings skipped over.
    """
    found: dict[tuple, tuple[int, str]] = {}
    table: tuple = ()
    arrays: dict[str, int] = {}
    in_string = False
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if in_string:
            in_string = line.count('"""') % 2 == 0
            continue
        stripped = line.strip()
        if match := re.fullmatch(r"\[\[\s*([\w.-]+)\s*\]\].*", stripped):
            name = match.group(1)
            arrays[name] = arrays.get(name, -1) + 1
            table = (name, arrays[name])
        elif match := re.fullmatch(r"\[\s*([\w.-]+)\s*\].*", stripped):
            table = tuple(match.group(1).split("."))
        elif match := re.fullmatch(r"([\w-]+)\s*=\s*(.*)", stripped):
            value = match.group(2)
            comment = ""
            for i, char in enumerate(value):
                if char == "#" and value[:i].count('"') % 2 == 0:
                    comment = value[i + 1:].strip()
                    break
            found[(*table, match.group(1))] = (number, comment)
            in_string = value.count('"""') % 2 == 1
    return found


def protocol_rows(card: Any, path: Path) -> list[str]:
    """Every value of a protocol card, a table per part: key, value, source, meaning."""
    from taco_bench.cards.protocols import Budget, ProtocolCard, Stage, TransferPair
    from taco_bench.methods.fidelity import _value

    lines = toml_lines(path)

    def source(key: tuple, cls: type, field: str) -> str:
        if key in lines:
            number, comment = lines[key]
            return f"line {number}" + (f" ({comment})" if comment else "")
        return f"default (`{cls.__name__}.{field}`)"

    def helptext(cls: type, field: str) -> str:
        return next(f.metadata.get("help", "") for f in dataclasses.fields(cls)
                    if f.name == field)

    out: list[str] = []

    def table(title: str) -> None:
        out.extend(["", f"### {title}", "", "| value | ours | source | what it is |",
                    "|---|---|---|---|"])

    def row(name: str, value: Any, key: tuple, cls: type, field: str) -> None:
        shown = f"{value:_}" if isinstance(value, int) and not isinstance(value, bool) \
            else _value(value)  # 6_000_000, as the cards write it
        out.append(f"| `{name}` | {_cell(shown)} | {_cell(source(key, cls, field))} | "
                   f"{_cell(helptext(cls, field))} |")

    table("The card")
    for field in dataclasses.fields(ProtocolCard):
        value = getattr(card, field.name)
        if field.name in ("full", "smoke", "notes", "transfers"):
            continue
        row(field.name, list(value) if isinstance(value, tuple) else value,
            (field.name,), ProtocolCard, field.name)
    if card.transfers:
        table("Transfers (`[[transfers]]`)")
        for i, pair in enumerate(card.transfers):
            for field in dataclasses.fields(TransferPair):
                row(f"[{i}].{field.name}", getattr(pair, field.name),
                    ("transfers", i, field.name), TransferPair, field.name)
    for budget_name in ("full", "smoke"):
        budget = getattr(card, budget_name)
        if card.kind == "transfer":
            table(f"The {budget_name} budget (`[{budget_name}]`)")
            row("max_targets", budget.max_targets, (budget_name, "max_targets"), Budget,
                "max_targets")
        for field in dataclasses.fields(Budget):
            stage = getattr(budget, field.name)
            if not isinstance(stage, Stage):
                continue
            table(f"The {budget_name} budget, {field.name} stage (`[{budget_name}.{field.name}]`)"
                  f": {helptext(Budget, field.name)}")
            for stage_field in dataclasses.fields(Stage):
                value = getattr(stage, stage_field.name)
                if stage_field.name == "method_overrides":
                    value = dict(value)
                row(stage_field.name, value, (budget_name, field.name, stage_field.name),
                    Stage, stage_field.name)
    return out


def protocol_page(name: str) -> str:
    from taco_bench.cards.files import card_dir
    from taco_bench.cards.protocols import load_protocol

    card = load_protocol(name)
    path = card_dir("protocols") / f"{name}.toml"
    aliases = ", ".join(f"`{a}`" for a in card.aliases) or "none"
    lines = [f"# {card.name} (card v{card.version})", "", card.description, "",
             f"Generated from `protocols/{name}.toml` when this site was built; the card is "
             "the source, and any change to it shows here.", "",
             "| | |", "|---|---|",
             f"| kind | {card.kind} |", f"| reported in the paper | `{card.reported_in}` |",
             f"| seeds a full result needs | {card.seeds} |",
             f"| names on the command line | `{card.name}`, aliases: {aliases} |",
             f"| card hash (every result records it) | `{card.hash}` |", ""]
    lines += ["## Task sets", ""]
    for task_set in card.task_sets():
        lines.append(f"- [`{task_set.name}`](../environments.md#set-{task_set.name}) "
                     f"(`TaCoBench/{task_set.env_id}-v0`): " + ", ".join(task_set.tasks))
    lines.append("")
    if card.notes.strip():
        lines += ["## Choices the paper leaves open", "", card.notes.strip(), ""]
    lines += ["## Every value and where it comes from", "",
              f"A source is the line of `protocols/{name}.toml` that sets the value, or, for a "
              "value the card leaves out, the schema's default (`taco_bench/cards/protocols.py`"
              "). `full` is the paper's budget; `smoke` runs every stage at a "
              "tiny size (CI, and a plugin's first check).", "",
              *protocol_rows(card, path), ""]
    lines += ["Run it:", "", "```bash",
              f"python -m taco_bench.evaluate --method taco --protocol {name} --budget smoke",
              "```", ""]
    return "\n".join(lines)


def protocols_index(names: list[str]) -> str:
    from taco_bench.cards.protocols import load_protocol

    lines = ["# Protocols", "",
             "A protocol card (`protocols/*.toml`) says what is trained, for how long and how it "
             "is scored; each result records the card's hash, so results are compared only "
             "under the same card. Every step count is in env steps. One page per card:", "",
             "| protocol | kind | what | paper |", "|---|---|---|---|"]
    for name in names:
        card = load_protocol(name)
        lines.append(f"| [`{name}`]({name}.md) | {card.kind} | {_cell(card.description)} | "
                     f"`{card.reported_in}` |")
    return "\n".join(lines) + "\n"


# --- method cards -------------------------------------------------------------------------

def method_page(name: str) -> str:
    from taco_bench.methods.fidelity import method_section
    from taco_bench.methods.registry import get_method

    method = get_method(name)
    section = method_section(method.card())
    section[0] = "# " + section[0].removeprefix("## ")
    cls = method.load()
    kinds = ", ".join(sorted(cls.protocol_kinds))
    modes = ", ".join(sorted(getattr(cls, "transfer_modes", ()) or ()))
    intro = [f"Generated from `baselines/{name}.toml` when this site was built, by "
             "`taco_bench.methods.fidelity` (the rows of [the fidelity page](../fidelity.md)).",
             ""]
    intro += [f"Class `{method.target}`; runs protocols of kind {kinds}"
              + (f" (transfer modes: {modes})" if "transfer" in kinds and modes else "") + ".",
              ""]
    return "\n".join([section[0], "", *intro, *section[1:]])


def methods_index(names: list[str]) -> str:
    from taco_bench.methods.registry import get_method

    lines = ["# Methods", "",
             "Each reference method has a card (`baselines/*.toml`) that states every "
             "hyper-parameter, cites its source (paper, official code, or ours with the "
             "reason), and lists every known difference from what it follows. One page per "
             "card:", "", "| method | card | what |", "|---|---|---|"]
    for name in names:
        card = get_method(name).card()
        lines.append(f"| [{_cell(card.paper_name or name)}]({name}.md) | `{name}` v{card.version}"
                     f" | {_cell(card.description)} |")
    lines += ["", "A plugin adds its own: see [Submitting](../submitting.md)."]
    return "\n".join(lines) + "\n"


# --- environments -------------------------------------------------------------------------

def _bounds(space: Any) -> list[str]:
    """An observation Box's bounds as rows of index ranges with equal bounds."""
    rows, start = [], 0
    low, high = space.low, space.high
    for i in range(1, len(low) + 1):
        if i == len(low) or (low[i], high[i]) != (low[start], high[start]):
            where = f"{start}" if i - 1 == start else f"{start}-{i - 1}"
            rows.append(f"| {where} | {low[start]:g} | {high[start]:g} |")
            start = i
    return rows


def environments_page() -> str:
    import gymnasium as gym

    import taco_bench  # noqa: F401 - registers the TaCoBench namespace
    from taco_bench.cards.tasksets import all_task_sets

    env = gym.make("TaCoBench/reach-v0")
    _, info = env.reset(seed=0)
    one_hot = gym.make("TaCoBench/MT10-v0", one_hot=True)
    lines = ["# The environments", "", readme_section("The environments"),
             "## Spaces", "",
             "Read from `gym.make(\"TaCoBench/reach-v0\")` when this site was built:", "",
             f"- observation: `Box` of shape `{env.observation_space.shape}`, "
             f"`{env.observation_space.dtype}` (with `one_hot=True` on MT10: "
             f"`{one_hot.observation_space.shape}`, the one-hot task id appended);",
             f"- action: `Box({env.action_space.low.min():g}, {env.action_space.high.max():g}, "
             f"{env.action_space.shape})`, `{env.action_space.dtype}`: end-effector xyz and "
             "gripper;",
             f"- episodes: {env.spec.max_episode_steps} steps (truncation), never terminated;",
             "- `info` at reset: " + ", ".join(f"`{k}`" for k in sorted(info)) + "; at every "
             "step also `success` and Meta-World's own entries.", "",
             "Observation bounds (Meta-World leaves the object coordinates unbounded):", "",
             "| index | low | high |", "|---|---|---|", *_bounds(env.observation_space), ""]
    env.close()
    one_hot.close()
    lines += ["## Task sets", "",
              "One id per task-set card (`envs/*.toml`), for `gym.make_vec` (or `gym.make` "
              "for one task-switching env), and one per task, `TaCoBench/<task>-v0`.", ""]
    for card in all_task_sets():
        lines += [f"### {card.name} {{#set-{card.name}}}", "",
                  f"`TaCoBench/{card.env_id}-v0`: {card.description} Source: {card.source}.",
                  "", ", ".join(f"`{t}`" for t in card.tasks), ""]
    return "\n".join(lines)


# --- the smoke run and its figures --------------------------------------------------------

def _code_key() -> str:
    """A hash of what the smoke run's output depends on: the package and the cards."""
    digest = hashlib.sha256(" ".join(SMOKE_COMMAND).encode())
    for folder in ("taco_bench", "protocols", "baselines", "envs"):
        for path in sorted((REPO / folder).rglob("*")):
            if path.is_file() and path.suffix in (".py", ".toml", ".json"):
                digest.update(str(path.relative_to(REPO)).encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()


def smoke_run() -> Path:
    """The folder of the smoke run: runs/, figures/ and the commands' output."""
    if os.environ.get("TACO_BENCH_DOCS_SMOKE"):
        return Path(os.environ["TACO_BENCH_DOCS_SMOKE"])
    key = _code_key()
    stamp = SMOKE_CACHE / "key"
    if stamp.exists() and stamp.read_text() == key and (SMOKE_CACHE / "figures").is_dir():
        return SMOKE_CACHE
    shutil.rmtree(SMOKE_CACHE, ignore_errors=True)
    SMOKE_CACHE.mkdir(parents=True)
    print("docs/gen_pages.py: making the smoke run behind the figures "
          f"(python {' '.join(SMOKE_COMMAND)}; about a minute, kept in {SMOKE_CACHE})",
          file=sys.stderr, flush=True)
    for args, log in (([*SMOKE_COMMAND, "--out", "runs"], "evaluate.txt"),
                      (["-m", "taco_bench.plot", "runs", "--out", "figures"], "plot.txt")):
        # one torch thread: at the smoke budget's sizes more threads only spin (measured on
        # 2 busy cores: 31 s of CPU for the whole run against 2-3 minutes)
        env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1",
               "MKL_NUM_THREADS": "1"}
        done = subprocess.run([sys.executable, *args], cwd=SMOKE_CACHE, capture_output=True,
                              text=True, env=env)
        (SMOKE_CACHE / log).write_text(done.stdout + done.stderr)
        if done.returncode:
            raise SystemExit(f"docs/gen_pages.py: python {' '.join(args)} failed "
                             f"(exit {done.returncode}):\n{done.stdout}{done.stderr}")
    stamp.write_text(key)
    return SMOKE_CACHE


def _output(path: Path) -> str:
    """A command's captured output as it reads in a terminal: progress bars left out."""
    keep = [line.rstrip() for line in path.read_text().splitlines()
            if line.strip() and "it/s]" not in line and "s/it]" not in line
            and "Warning" not in line and not line.startswith(" ")]
    return "\n".join(keep)


def statistics_page(smoke: Path) -> str:
    figures = sorted((smoke / "figures").glob("*.png"))
    if not figures:
        raise SystemExit(f"docs/gen_pages.py: {smoke / 'figures'} holds no figure")
    out = SITE_SRC / "figures"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    lines = ["# Statistics and figures", "",
             "`python -m taco_bench.plot RUN_DIRS... --out DIR` draws these figures from run "
             "folders or submitted records, and `python -m taco_bench.leaderboard` draws one "
             "aggregate figure per leaderboard section. The figures below were drawn when this "
             "site was built, from one seed of a smoke run:", "", "```bash",
             "OMP_NUM_THREADS=1 python " + " ".join(SMOKE_COMMAND) + " --out runs",
             "python -m taco_bench.plot runs --out figures", "```", "",
             "At the smoke budget nothing learns (every success is 0): the figures show what "
             "is drawn and how, not results.", "",
             "## How the statistics are computed", "",
             "::: taco_bench.records.stats", "    options:", "      members: false",
             "      show_root_heading: false", "      show_root_toc_entry: false", "",
             "## The figures", ""]
    for figure in figures:
        shutil.copy2(figure, out / figure.name)
        caption = FIGURE_CAPTIONS.get(figure.name)
        if caption is None and figure.name.startswith("aggregate_"):
            caption = (f"Aggregates over methods for {figure.stem.removeprefix('aggregate_')}: "
                       "IQM and mean with 95% stratified-bootstrap intervals, the performance "
                       "profile with its band, and the probability of improvement.")
        lines += [f"### {figure.name}", "", caption or "", "",
                  f"![{figure.stem}](figures/{figure.name})", ""]
    lines += ["What `plot` printed:", "", "```text", _output(smoke / "plot.txt"), "```", ""]
    return "\n".join(lines)


def getting_started_page(smoke: Path) -> str:
    return "\n".join([
        "# Getting started", "", readme_section("Set-up on a fresh machine (two commands)"),
        "## What command 1 prints", "",
        "Command 1 trains the source MTRL policy of each transfer pair, the SAC-scratch "
        "baseline, and the transfer, all at the smoke budget, and prints one line per stage "
        "and, per transfer target, its n and alpha, SAC-scratch's, and the two transfer "
        "costs. This is what the same command printed for "
        "the `transfer-3to1` card when this site was built (progress bars left out; "
        "`--vector-mode sync` steps the envs in this process, the same numbers, and one torch "
        "thread is all the smoke budget's tiny networks use well):", "",
        "```text", "$ OMP_NUM_THREADS=1 python " + " ".join(SMOKE_COMMAND) + " --out runs",
        _output(smoke / "evaluate.txt"), "```", "",
        "At the smoke budget nothing reaches the 0.9 success threshold, so each target "
        "reads `alpha 0` and `transfer costs undefined`; the smoke budget checks that every "
        "stage runs, not what it learns. Each run's last line names its `result.json`. "
        "The smoke budget of a transfer card trains only the first target of each "
        "pair (`max_targets = 1`, see the card's page under Protocols).", "",
        "## What command 2 prints", "",
        "nox prints each session's commands as it runs them (`nox > ...`) and ends with one "
        "line per session, `nox > Session lint was successful`, and so on for `tests`, "
        "`smoke` and `leaderboard`; any failure names its session and the exit status is "
        "1. `tests` ends with pytest's summary (passed, skipped and the slowest tests), and "
        "`smoke` with one line per method and protocol pair.", "",
        "Next: [the environments](environments.md), [the protocols](protocols/index.md), "
        "[the methods](methods/index.md), and [submitting a method](submitting.md).", ""])


def running_page() -> str:
    return "\n".join(["# Running on a machine, a GPU box, Ray or Slurm", "",
                      "From the README; every flag is in `python -m taco_bench.evaluate --help`.",
                      "", "## Running", "", readme_section("Running"),
                      "## Running on a GPU", "", readme_section("Running on a GPU"),
                      "## Sweeps on Ray or Slurm", "", readme_section("Sweeps"),
                      "## Measuring speed", "", readme_section("Measuring speed")])


# --- the whole site -----------------------------------------------------------------------

def generate() -> list[Any]:
    """Write every generated page; return the site's navigation."""
    sys.path.insert(0, str(REPO))
    from taco_bench.cards.protocols import protocol_names
    from taco_bench.methods.registry import REFERENCE_METHODS

    for name in GENERATED:
        target = SITE_SRC / name
        if target.is_dir() and name != "figures":
            for stale in target.glob("*.md"):
                stale.unlink()
    protocols = protocol_names()
    methods = list(REFERENCE_METHODS)
    for name in protocols:
        _write(SITE_SRC / "protocols" / f"{name}.md", protocol_page(name))
    _write(SITE_SRC / "protocols" / "index.md", protocols_index(protocols))
    for name in methods:
        _write(SITE_SRC / "methods" / f"{name}.md", method_page(name))
    _write(SITE_SRC / "methods" / "index.md", methods_index(methods))
    smoke = smoke_run()
    _write(SITE_SRC / "getting-started.md", getting_started_page(smoke))
    _write(SITE_SRC / "environments.md", environments_page())
    _write(SITE_SRC / "running.md", running_page())
    _write(SITE_SRC / "statistics.md", statistics_page(smoke))
    for page, source in (("submitting.md", "SUBMITTING.md"), ("evidence.md", "docs/EVIDENCE.md"),
                         ("fidelity.md", "docs/FIDELITY.md")):
        _write(SITE_SRC / page, (REPO / source).read_text())
    leaderboard_pages(protocols)
    return [
        {"Home": "index.md"},
        {"Getting started": "getting-started.md"},
        {"Environments": "environments.md"},
        {"Protocols": [{"Overview": "protocols/index.md"},
                       *({name: f"protocols/{name}.md"} for name in protocols)]},
        {"Methods": [{"Overview": "methods/index.md"},
                     *({name: f"methods/{name}.md"} for name in methods)]},
        {"Running (GPU, Ray, Slurm)": "running.md"},
        {"Statistics and figures": "statistics.md"},
        {"Leaderboard": [{"Tables": "leaderboard/index.md"},
                         *({name: f"leaderboard/{name}.md"} for name in protocols)]},
        {"Submitting": "submitting.md"},
        {"API reference": [{"The method contract": "api/method.md"},
                           {"Cards": "api/cards.md"},
                           {"Environments": "api/envs.md"},
                           {"Statistics": "api/stats.md"},
                           {"Metrics lines": "api/logs.md"}]},
        {"Architecture": "architecture.md"},
        {"Evidence": "evidence.md"},
        {"Fidelity (every method)": "fidelity.md"},
    ]


def leaderboard_pages(protocols: list[str]) -> None:
    """leaderboard.md as the site's Leaderboard page, with each protocol's notes page and
    figure as `python -m taco_bench.leaderboard` committed them beside it (the page's links
    into leaderboard/ become links to its neighbours)."""
    folder = SITE_SRC / "leaderboard"
    folder.mkdir(parents=True, exist_ok=True)
    page = (REPO / "leaderboard.md").read_text()
    _write(folder / "index.md", page.replace("](leaderboard/", "]("))
    for name in protocols:
        _write(folder / f"{name}.md", (REPO / "leaderboard" / f"{name}.md").read_text())
    import json

    manifest = REPO / "leaderboard" / "manifest.json"  # the figures it made, not a user's
    made = json.loads(manifest.read_text())["made"] if manifest.exists() else []
    for name in made:
        if name.endswith(".png"):
            shutil.copyfile(REPO / "leaderboard" / name, folder / name)


def on_config(config: Any) -> Any:
    """MkDocs hook: generate the pages, then build with their navigation."""
    config["nav"] = generate()
    return config


if __name__ == "__main__":
    generate()
    print(f"wrote the generated pages under {SITE_SRC}")
