"""``python -m taco_bench.methods.fidelity``: write ``docs/FIDELITY.md`` from the method cards.

The page is generated, never edited, so it cannot drift from what runs: per reference
method, every hyper-parameter with our value and where it comes from (the card's
``[sources]``), every known difference from the paper or official code it follows
(``[[differences]]``, cosmetic ones marked), and what each card version changed.
``--check`` exits 1 when the committed page is not what the cards give (a test runs it).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from taco_bench.cards.methods import MethodCard
from taco_bench.cards.schema import field_help, to_plain
from taco_bench.methods.registry import REFERENCE_METHODS, get_method
from taco_bench.store.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[2]
PAGE = REPO / "docs" / "FIDELITY.md"

HEADER = """\
# Fidelity: every value of every reference method, and where it comes from

Generated from `baselines/*.toml` by `python -m taco_bench.methods.fidelity`; do not edit
by hand (`--check`, run by the tests, fails when this page is stale).

A reference method is its paper, and its official code where the paper is silent. Each
card states every hyper-parameter its method has (the method's `Config` defaults are
not a source: a card that leaves a value out is refused) and cites each in one of
three forms: **paper** (a paper's table or text), **code** (the official repository,
file and lines, at the commits docs/EVIDENCE.md names) or **ours** (our choice, where
neither decides it, with the reason). Below each table: every known way ours departs
from what the card follows, with its reason (*cosmetic* where no result can change),
and what each card version changed. A record made under an older card version is
refused by `submit`, naming the change.
"""


def _value(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return ", ".join(f"{k}: {_value(v)}" for k, v in value.items()) or "{}"
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _source(text: str) -> str:
    """A [sources] entry as Markdown: the form in bold, a code location in backticks."""
    form, _, rest = text.partition(" ")
    if form == "code":
        repo, _, rest = rest.partition(" ")
        where, _, note = rest.partition(" ")
        return f"**code** `{repo}` `{where}`" + (f" {note}" if note else "")
    return f"**{form}** {rest}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def method_section(card: MethodCard) -> list[str]:
    title = card.paper_name or card.name
    lines = [f"## {title} (`{card.name}`, card v{card.version})", "", card.description, ""]
    if card.follows:
        lines += [f"Follows {card.follows}.", ""]
    if dataclasses.fields(card.config):
        lines += ["| value | ours | source | what it is |", "|---|---|---|---|"]
        for field in dataclasses.fields(card.config):
            source = card.sources.get(field.name, "")
            # every value, also one at its unhashed default (to_plain of the whole
            # config leaves those out of the hash, not out of the page)
            value = to_plain(getattr(card.config, field.name))
            lines.append(f"| `{field.name}` | {_cell(_value(value))} | "
                         f"{_cell(_source(source)) if source else '—'} | "
                         f"{_cell(field_help(type(card.config), field.name))} |")
    else:
        lines.append("No hyper-parameters.")
    lines += ["", "Differences from what the card follows:", ""]
    if not card.differences:
        lines.append("- none known")
    for diff in card.differences:
        mark = " *(cosmetic)*" if diff.cosmetic else ""
        lines.append(f"- {diff.what}{mark} **Why:** {diff.why}")
    if card.changes:
        lines += ["", "Card versions:", ""]
        lines += [f"- v{change.version}: {change.what}"
                  for change in sorted(card.changes, key=lambda c: c.version)]
    return [*lines, ""]


def render() -> str:
    lines = [HEADER]
    for name in REFERENCE_METHODS:
        lines += method_section(get_method(name).card())
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m taco_bench.methods.fidelity",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    # the version line of every tool (taco_bench.cli's), written here: the methods sit
    # below the command-line layer and do not import it
    from taco_bench import __version__

    parser.add_argument("--version", action="version",
                        version=f"{parser.prog} (taco-bench {__version__})")
    parser.add_argument("--out", default=str(PAGE), help="page to write")
    parser.add_argument("--check", action="store_true",
                        help="do not write: exit 1 if the page differs from the cards")
    args = parser.parse_args(argv)
    page, out = render(), Path(args.out)
    if args.check:
        if (out.read_text() if out.exists() else "") != page:
            print(f"{out} is not what baselines/*.toml give; regenerate it with "
                  "`python -m taco_bench.methods.fidelity` and commit it", file=sys.stderr)
            return 1
        print(f"{out} matches the method cards")
        return 0
    atomic_write_text(out, page)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
