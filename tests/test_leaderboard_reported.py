"""The papers' reported rows carry the protocol they were measured under (issue 24,
item 6): every block of ``taco_bench/data/reported.toml`` states each protocol fact with
its citation, the page shows it under the table, and marks a row measured under another
protocol than its card's, or whose number has no citable source."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from taco_bench import leaderboard
from taco_bench.cards.protocols import load_protocol
from taco_bench.records.types import ResultError


def _page(tmp_path: Path) -> str:
    """The page with no results: only the reported rows and their notes."""
    (tmp_path / "results").mkdir(exist_ok=True)
    return leaderboard.render(tmp_path / "results")


def _section(page: str, protocol: str) -> str:
    return page.split(f"\n## {protocol}\n", 1)[1].split("\n## ", 1)[0]


def _notes(tmp_path: Path, protocol: str) -> str:
    """A protocol's notes page (leaderboard/<protocol>.md): its table and the full notes."""
    (tmp_path / "results").mkdir(exist_ok=True)
    return leaderboard.build_pages(tmp_path / "results").notes[protocol]


def _rows(section: str, name: str) -> list[str]:
    return [line for line in section.splitlines() if line.startswith(f"| {name} — ")]


def test_every_reported_block_carries_its_protocol_and_citations():
    data = leaderboard.load_reported()  # the checks themselves: raises on a gap
    blocks = [block for blocks in data.values() for block in blocks]
    assert blocks
    for block in blocks:
        assert set(block["measured"]) == set(leaderboard.MEASURED), block["table"]
        for name, fact in block["measured"].items():
            assert fact["cite"].strip(), (block["table"], name)
            assert fact["value"] not in ("", None), (block["table"], name)


def test_the_committed_page_shows_each_blocks_protocol(tmp_path):
    section = _section(_page(tmp_path), "mtrl-mt10")
    taco = _rows(section, "TaCo")[0]
    assert "*reported (Meta-World v2), tab:MT10* [a]" in taco and "≠ card" not in taco
    short = next(line for line in section.splitlines() if line.startswith("- [a] tab:MT10:"))
    assert short == ("- [a] tab:MT10: code not stated; protocol as the card; checked: the "
                     "paper's number, not run here.")
    assert "Notes and sources: [leaderboard/mtrl-mt10.md](leaderboard/mtrl-mt10.md)." in section
    notes = _notes(tmp_path, "mtrl-mt10")
    note = next(line for line in notes.splitlines() if line.startswith("- [a] tab:MT10,"))
    assert ("env steps 20,000,000; episode length 150; goals random; evaluation episodes "
            "per task 5; Meta-World v2; seeds 10") in note
    assert "Sources: code: TaCo paper" in note and "tab:general_hyperparameter" in note


def test_the_page_and_the_notes_pages_show_the_same_rows(tmp_path):
    """The page is the notes pages' tables with short notes: every table row (numbers and
    marks) is the same in both renderings, section by section."""
    page = _page(tmp_path)
    for protocol, notes in leaderboard.build_pages(tmp_path / "results").notes.items():
        rows = [line for line in _section(page, protocol).splitlines() if line.startswith("|")]
        assert rows and rows == [line for line in notes.splitlines() if line.startswith("|")]


def test_moore_is_marked_unlike_the_card_and_uncited(tmp_path):
    """MOORE's official code evaluates 10 episodes per task (the card: 5), and its 88.7
    comes from an issue's text, not a source read here: the board says both."""
    section = _section(_page(tmp_path), "mtrl-mt10")
    (moore,) = _rows(section, "MOORE")
    letter = re.search(r"\[([a-z])\] \*\*≠ card\*\* \*\*uncited\*\*", moore).group(1)
    short = next(line for line in section.splitlines() if line.startswith(f"- [{letter}] "))
    assert "protocol ≠ card: evaluation episodes per task 10 (card: 5)" in short
    assert short.endswith("**uncited**.")
    notes = _notes(tmp_path, "mtrl-mt10")
    note = next(line for line in notes.splitlines() if line.startswith(f"- [{letter}] "))
    assert "**≠ card:** evaluation episodes per task 10 (card: 5)." in note
    assert "**Uncited:** 88.7 is quoted from issue 17's text" in note
    assert "| 88.7 ± n/a |" in moore


def _write(tmp_path: Path, text: str, monkeypatch) -> Path:
    path = tmp_path / "reported.toml"
    path.write_text(text)
    monkeypatch.setattr(leaderboard, "REPORTED", path)
    return path


_BLOCK = """
[[mtrl]]
table = "tab:X"
protocol = "mtrl-mt10"
rows = [{{ name = "Some method", method = "mtsac", mean = 50.0, std = 1.0 }}]

[mtrl.measured]
code = {{ value = "not stated", cite = "nowhere" }}
total_env_steps = {{ value = {steps}, cite = "a table" }}
episode_length = {{ value = 150, cite = "a table" }}
goals = {{ value = "{goals}", cite = "a section" }}
eval_episodes_per_task = {{ value = "not stated", cite = "looked in Sec. 5" }}
metaworld = {{ value = "v2", cite = "a footnote" }}
seeds = {{ value = 3, cite = "a section" }}
"""


def test_a_row_measured_under_another_protocol_than_the_cards_is_marked(tmp_path, monkeypatch):
    card = load_protocol("mtrl-mt10").full.train
    _write(tmp_path, _BLOCK.format(steps=10_000_000, goals="fixed"), monkeypatch)
    section = _section(_page(tmp_path), "mtrl-mt10")
    (row,) = _rows(section, "Some method")
    assert "*reported (Meta-World v2), tab:X* [a] **≠ card**" in row and "| 3 |" in row
    short = next(line for line in section.splitlines() if line.startswith("- [a] "))
    assert f"protocol ≠ card: env steps 10,000,000 (card: {card.total_env_steps:,})" in short
    note = next(line for line in _notes(tmp_path, "mtrl-mt10").splitlines()
                if line.startswith("- [a] "))
    assert (f"**≠ card:** env steps 10,000,000 (card: {card.total_env_steps:,}); "
            "goals fixed (card: random).") in note
    assert "Not stated, so not compared with the card: evaluation episodes per task." in note
    # the same facts as the card's: no mark
    _write(tmp_path, _BLOCK.format(steps=card.total_env_steps, goals="random"), monkeypatch)
    (row,) = _rows(_section(_page(tmp_path), "mtrl-mt10"), "Some method")
    assert "≠ card" not in row and "uncited" not in row


@pytest.mark.parametrize("edit, field, reason", [
    (lambda t: t.replace('seeds = { value = 3, cite = "a section" }\n', ""),
     "mtrl[0].measured.seeds", "missing"),
    (lambda t: t.replace('cite = "a footnote"', 'cite = ""'),
     "mtrl[0].measured.metaworld.cite", "must say where the value is stated"),
    (lambda t: t.replace('{ value = 150, cite = "a table" }', "150"),
     "mtrl[0].measured.episode_length", "must be { value = ..., cite"),
    (lambda t: t.replace('"fixed"', '"sometimes"'),
     "mtrl[0].measured.goals.value", "'sometimes': must be one of"),
    (lambda t: t.replace("value = 10000000", "value = -1"),
     "mtrl[0].measured.total_env_steps.value", "must be a positive integer"),
    (lambda t: t.replace('protocol = "mtrl-mt10"', 'protocol = "mtrl-mt11"'),
     "mtrl[0].protocol", "'mtrl-mt11' is no protocol card"),
    (lambda t: t.replace("[mtrl.measured]", "[mtrl.measure]"),
     "mtrl[0].measured", "missing"),
    (lambda t: t + 'colour = { value = "red", cite = "x" }\n',
     "mtrl[0].measured.colour", "unknown"),
    (lambda t: t.replace('table = "tab:X"', 'table = "tab:X"\nuncited = ""'),
     "mtrl[0].uncited", "must be a non-empty string"),
    (lambda t: t.replace("rows = [", "rows = [[").replace("}]", "}]]"),
     "mtrl[0].rows[0].name", "missing: a mtrl row has name, method, mean"),
    (lambda t: t.replace("mean = 50.0, ", ""),
     "mtrl[0].rows[0].mean", "missing: a mtrl row has name, method, mean"),
    (lambda t: t.replace("[[mtrl]]", "[[mtlr]]").replace("[mtrl.", "[mtlr."),
     "mtlr", "unknown; the kinds are mtrl, transfer, fixed_phi"),
    (lambda t: t.replace("rows = [", "rows = "),
     "(file)", ""),  # not TOML any more: the parser's own message, with the file
])
def test_a_malformed_reported_file_names_the_file_and_the_field(tmp_path, monkeypatch, edit,
                                                                 field, reason):
    text = _BLOCK.format(steps=10_000_000, goals="fixed")
    path = _write(tmp_path, edit(text), monkeypatch)
    with pytest.raises(ResultError) as caught:
        _page(tmp_path)
    assert (caught.value.source, caught.value.field) == (str(path), field)
    assert reason in caught.value.reason


def test_the_command_reports_a_malformed_file_and_exits_2(tmp_path, monkeypatch, capsys):
    path = _write(tmp_path, _BLOCK.format(steps=10_000_000, goals="fixed").replace(
        'seeds = { value = 3, cite = "a section" }\n', ""), monkeypatch)
    (tmp_path / "results").mkdir()
    assert leaderboard.main(["--results", str(tmp_path / "results"),
                             "--out", str(tmp_path / "page.md"), "--check"]) == 2
    assert f"error: {path}: mtrl[0].measured.seeds: missing" in capsys.readouterr().err


def test_a_results_folder_that_does_not_exist_is_an_error_not_an_empty_page(tmp_path, capsys):
    """A typo in --results gave an empty page, and deleted the figures of the sections it
    emptied; now nothing is written."""
    from taco_bench import leaderboard

    page = tmp_path / "leaderboard.md"
    page.write_text("kept\n")
    assert leaderboard.main(["--results", str(tmp_path / "resluts"), "--out", str(page)]) == 2
    err = capsys.readouterr().err
    assert "--results" in err and "is not a folder" in err and len(err.splitlines()) == 1
    assert page.read_text() == "kept\n"
