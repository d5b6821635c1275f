"""The battery's stamps-and-page surface (issue 35, items 5 and 6): text a submitter
controls that the leaderboard puts on its page.

A stamp's taco-bench version (or a method's name) went into leaderboard.md as it was:
a ``|`` added table cells, a newline ended the table, ``<img onerror=...>`` was raw
HTML on a page GitHub renders, ``[text](url)`` a link. Every such piece is now escaped
(taco_bench/records/markdown.py): the row keeps its cells and the text reads as itself.
"""

from __future__ import annotations

import json
import re

import pytest
from battery import read_json, results_with

from taco_bench import leaderboard
from taco_bench.records.markdown import cell_text
from taco_bench.records.verification import LEADERBOARD, STAMP_FILE, record_digest

HOSTILE = "0.2.0 | 99.9 | <img src=x onerror=alert(1)>\n\n# [click](https://example.org) `x`"


def cells(row: str) -> list[str]:
    """A Markdown table row's cells (a backslash-escaped pipe is not a border)."""
    return re.split(r"(?<!\\)\|", row.strip().strip("|"))


@pytest.fixture
def record(board):
    """random's seed-0 record of a results/ that passes every check (conftest.board)."""
    return read_json(board / "mtrl-mt10" / "random" / "seed-0.json")


def the_row(page: str, method: str) -> str:
    rows = [line for line in page.splitlines() if line.startswith(f"| {method} |")]
    assert len(rows) == 1, page
    return rows[0]


def header(page: str) -> str:
    return next(line for line in page.splitlines() if line.startswith("| method |"))


def test_a_stamps_version_text_is_escaped_on_the_page(record, board):
    path = board / "mtrl-mt10" / "random" / "seed-0.json"
    stamp = {"seed-0": {"record": record_digest(record),
                        "command": LEADERBOARD, "taco-bench": HOSTILE,
                        "commit": "<b>|bold|</b>\nx", "checked": "2026-12-22T00:00:00+00:00"}}
    stamp.update({f"seed-{seed}": {**stamp["seed-0"], "record": record_digest(read_json(
        path.with_name(f"seed-{seed}.json")))} for seed in (1, 2)})  # the whole row stamped
    (path.parent / STAMP_FILE).write_text(json.dumps(stamp))
    page = leaderboard.render(board)
    row = the_row(page, "random")
    assert len(cells(row)) == len(cells(header(page)))  # no cell added
    mark = cells(row)[2]
    assert mark.startswith(" re-evaluated: `leaderboard --verify`, taco-bench ")
    assert cell_text(HOSTILE) in mark
    assert "<img" not in page and "<b>" not in page
    assert not re.search(r"(?<!\\)\]\(https://example.org\)", page)  # no link made


def test_a_method_name_with_markup_never_reaches_the_page(record, board, tmp_path, capsys):
    """A name no installed method has is refused (its card cannot be checked), so a
    record cannot bring its own markup onto the page; names that can are escaped
    (test_cell_text_makes_any_text_one_plain_cell)."""
    name = "evil|<img src=x onerror=alert(1)>:m"  # a folder name can hold all but /
    record["method"] = {**record["method"], "name": name}
    path = results_with(record, board, method=name.replace(":", "__"))
    assert leaderboard.main(["--results", str(board), "--out", str(tmp_path / "lb.md")]) == 1
    assert f"refused {path}: method.name: " in capsys.readouterr().err
    assert "<img" not in (tmp_path / "lb.md").read_text()


@pytest.mark.parametrize(("text", "shown"), [
    ("a|b", r"a\|b"),
    ("line\nbreak\r\nand\u2028more", "line break and more"),
    ("<i>&", "&lt;i&gt;&amp;"),
    ("[x](y) `z` *w*", r"\[x\](y) \`z\` \*w\*"),
    ("plugin:my_method", "plugin:my_method"),  # names keep their look
])
def test_cell_text_makes_any_text_one_plain_cell(text, shown):
    assert cell_text(text) == shown
