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
from pathlib import Path

import pytest
from battery import read_json, results_with

from taco_bench import leaderboard
from taco_bench.records.markdown import cell_text
from taco_bench.records.stamps import LEADERBOARD, STAMP_FILE, record_digest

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


def stamps_of(board: Path, verifier, sign: bool = True, **text) -> dict:
    """random's row, every seed stamped (signed by ``verifier`` unless not ``sign``)."""
    row = board / "mtrl-mt10" / "random"
    stamps = {}
    for seed in range(3):
        entry = {"record": record_digest(read_json(row / f"seed-{seed}.json")),
                 "command": LEADERBOARD, "taco-bench": "0.2.0", "commit": None,
                 "checked": "2026-12-22T00:00:00+00:00", **text}
        stamps[f"seed-{seed}"] = verifier.sign_entry(entry) if sign else entry
    (row / STAMP_FILE).write_text(json.dumps(stamps))
    return stamps


def test_a_stamps_version_text_is_escaped_on_the_page(board, verifier):
    verifier.trust(board)
    stamps_of(board, verifier, **{"taco-bench": HOSTILE, "commit": "<b>|bold|</b>\nx"})
    page = leaderboard.render(board)
    row = the_row(page, "random")
    assert len(cells(row)) == len(cells(header(page)))  # no cell added
    mark = cells(row)[2]
    assert mark.startswith(" re-evaluated: `leaderboard --verify`, taco-bench ")
    assert cell_text(HOSTILE) in mark and mark.endswith(f"signed by {verifier.name} ")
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


# -- who stamped: a stamp counts only signed by a key results/allowed_signers lists ---------------
def check_says(board: Path, tmp_path: Path, capsys) -> str:
    """The 'checked' cell of random's row, and that --check names why a stamp is none."""
    page = tmp_path / "lb.md"
    assert leaderboard.main(["--results", str(board), "--out", str(page)]) == 0
    capsys.readouterr()
    assert leaderboard.main(["--results", str(board), "--out", str(page), "--check"]) == 0
    return cells(the_row(page.read_text(), "random"))[2].strip()


def test_a_row_stamped_by_a_listed_verifier_is_re_evaluated_and_names_them(board, verifier,
                                                                           tmp_path, capsys):
    verifier.trust(board)
    stamps_of(board, verifier)
    assert check_says(board, tmp_path, capsys) == (
        f"re-evaluated: `leaderboard --verify`, taco-bench 0.2.0, signed by {verifier.name}")
    assert "counts as no stamp" not in capsys.readouterr().err


@pytest.mark.parametrize(("forge", "why"), [
    ("unsigned", "it is not signed"),  # written by hand with the package's record_digest
    ("edited", "does not verify: the stamp was changed after it was signed"),
    ("unlisted", "signer 'verifier@taco-bench.test' is not in the allowed signers"),
    ("other-key", "made with a key the allowed signers do not list for"),
])
def test_a_stamp_that_is_not_a_listed_verifiers_counts_as_none_and_is_named(
        board, verifier, tmp_path, capsys, forge, why):
    from conftest import Verifier

    if forge != "unlisted":
        verifier.trust(board)
    if forge == "other-key":  # signed in the listed verifier's name with another key
        impostor = Verifier(tmp_path, name=verifier.name)
        stamps_of(board, impostor)
    else:
        stamps = stamps_of(board, verifier, sign=forge != "unsigned")
        if forge == "edited":
            stamps["seed-1"]["taco-bench"] = "9.9.9"
            (board / "mtrl-mt10" / "random" / STAMP_FILE).write_text(json.dumps(stamps))
    assert check_says(board, tmp_path, capsys) == "consistency-checked only" + (
        " (2 of 3 seeds re-evaluated)" if forge == "edited" else "")
    err = capsys.readouterr().err
    assert f"stamp {board / 'mtrl-mt10' / 'random' / STAMP_FILE}: seed-1: counts as no " \
           "stamp: " in err and why in err


def test_stamps_are_sshsig_as_ssh_keygen_makes_and_checks_them(verifier, tmp_path):
    """The signature is OpenSSH's own format: what ssh-keygen -Y sign writes verifies
    here, and what is made here verifies in ssh-keygen -Y verify."""
    import shutil
    import subprocess

    from taco_bench.records import signatures

    if shutil.which("ssh-keygen") is None:
        pytest.skip("ssh-keygen (OpenSSH) is not installed")
    message = b'{"record":"sha256:0"}'
    allowed = tmp_path / "allowed_signers"
    allowed.write_text(verifier.line + "\n")
    by_tool = signatures.sign(message, verifier.key)  # ssh-keygen -Y sign
    signatures.check_signature(message, by_tool, verifier.name,
                               signatures.read_allowed_signers(allowed))
    (tmp_path / "ours.sig").write_text(signatures.armored_signature(message,
                                                                    verifier.private))
    done = subprocess.run(["ssh-keygen", "-Y", "verify", "-f", str(allowed), "-I",
                           verifier.name, "-n", signatures.NAMESPACE, "-s",
                           str(tmp_path / "ours.sig")], input=message, capture_output=True)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize(("text", "shown"), [
    ("a|b", r"a\|b"),
    ("line\nbreak\r\nand\u2028more", "line break and more"),
    ("<i>&", "&lt;i&gt;&amp;"),
    ("[x](y) `z` *w*", r"\[x\](y) \`z\` \*w\*"),
    ("plugin:my_method", "plugin:my_method"),  # names keep their look
])
def test_cell_text_makes_any_text_one_plain_cell(text, shown):
    assert cell_text(text) == shown
