"""Method cards as the one source of every value: complete, cited, versioned, and the
fidelity page generated from them (issue 24, items 4, 5 and 7)."""

from __future__ import annotations

import dataclasses
import re

import pytest

from taco_bench.cards.methods import SOURCE_FORMS, load_method_card, source_problem
from taco_bench.cards.schema import CardError
from taco_bench.methods import fidelity
from taco_bench.methods.registry import REFERENCE_METHODS, get_method

# The official codes a card may cite: the ones our reference methods follow.
OFFICIAL_CODES = {
    "TToTMooN/paco-mtrl", "TToTMooN/alf", "facebookresearch/mtrl", "RchalYang/Soft-Module",
    "AhmedMagdyHendawy/MOORE", "rainx0r/metaworld-algorithms", "Farama-Foundation/Metaworld",
    "tianheyu927/PCGrad", "denisyarats/pytorch_sac",
}


def _edit(path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("name", list(REFERENCE_METHODS))
def test_every_value_of_a_reference_card_is_stated_and_cited(name):
    card = get_method(name).card()
    fields = {field.name for field in dataclasses.fields(card.config)}
    assert set(card.sources) == fields
    for key, text in card.sources.items():
        assert source_problem(text) is None, (key, text)
        if text.startswith("code "):
            assert text.split()[1] in OFFICIAL_CODES, (key, text)
    assert [c.version for c in card.changes] == list(range(2, card.version + 1))


def test_a_card_that_leaves_a_value_to_the_config_default_is_refused(card_root):
    _edit(card_root / "baselines" / "mtsac.toml", "\ndiscount = 0.99", "\n")
    from taco_bench.methods.sac import SACConfig

    with pytest.raises(CardError, match=r"config\.discount: missing: a reference card states "
                       "every value"):
        load_method_card("mtsac", SACConfig, card_root)


def test_a_value_without_a_source_is_refused(card_root):
    path = card_root / "baselines" / "mtsac.toml"
    path.write_text(re.sub(r"\ntau = \"[^\"]*\"", "\n", path.read_text()))
    from taco_bench.methods.sac import SACConfig

    with pytest.raises(CardError, match=r"sources\.tau: missing: say where the value comes"):
        load_method_card("mtsac", SACConfig, card_root)


@pytest.mark.parametrize(("text", "problem"), [
    ("the mtrl code", "must start with 'paper', 'code' or 'ours'"),
    ("code mtrl sac.py:83", "write 'code <owner>/<repo> <path>[:<lines>] [note]'"),
    ("paper tab:MT10", "write 'paper <paper> <where>'"),
    ("ours", "write 'ours <reason>'"),
])
def test_a_malformed_source_says_the_form(text, problem):
    assert problem in source_problem(text)


def test_the_source_forms_accept_what_the_cards_write():
    for text in ("paper TaCo tab:general_hyperparameter",
                 "code facebookresearch/mtrl mtrl/agent/sac.py:83",
                 "code TToTMooN/paco-mtrl paco/examples/metaworld_mt10_paco_conf.py:91,256 lr",
                 "ours one gradient step per vector step, as every method here"):
        assert source_problem(text) is None, text
    assert set(SOURCE_FORMS) == {"paper", "code", "ours"}


def test_a_new_version_must_say_what_it_changed(card_root):
    _edit(card_root / "baselines" / "mtsac.toml", "\nversion = 3\n", "\nversion = 4\n")
    from taco_bench.methods.sac import SACConfig

    with pytest.raises(CardError, match=r"changes: must say what each version from 2 to 4 "
                       r"changed, one \[\[changes\]\] entry each \(has \[2, 3\]\)"):
        load_method_card("mtsac", SACConfig, card_root)


def test_the_version_is_in_the_hash_and_the_citations_are_not(card_root, monkeypatch):
    from taco_bench.methods.sac import SACConfig

    before = load_method_card("mtsac", SACConfig, card_root)
    path = card_root / "baselines" / "mtsac.toml"
    path.write_text(re.sub(r'\ntau = "([^"]*)"', r'\ntau = "\1, reworded"', path.read_text()))
    reworded = load_method_card("mtsac", SACConfig, card_root)
    assert reworded.sources["tau"] != before.sources["tau"] and reworded.hash == before.hash
    _edit(path, "\nversion = 3\n", "\nversion = 4\n")
    path.write_text(path.read_text() + '\n[[changes]]\nversion = 4\nwhat = "a test"\n')
    assert load_method_card("mtsac", SACConfig, card_root).hash != before.hash


def test_the_fidelity_page_is_what_the_cards_give():
    """docs/FIDELITY.md is generated: stale, this fails (regenerate with the command)."""
    assert fidelity.main(["--check"]) == 0


def test_the_fidelity_check_fails_on_a_stale_page(tmp_path, capsys):
    page = tmp_path / "FIDELITY.md"
    page.write_text(fidelity.render().replace("| 1280 |", "| 128 |", 1))
    assert fidelity.main(["--check", "--out", str(page)]) == 1
    assert "regenerate it with `python -m taco_bench.methods.fidelity`" in capsys.readouterr().err
    assert fidelity.main(["--out", str(page)]) == 0
    assert fidelity.main(["--check", "--out", str(page)]) == 0


def test_the_page_lists_every_value_and_difference_of_every_card():
    page = fidelity.render()
    for name in REFERENCE_METHODS:
        card = get_method(name).card()
        assert f"(`{name}`, card v{card.version})" in page
        for diff in card.differences:
            assert diff.what in page
        for field in dataclasses.fields(card.config):
            assert f"| `{field.name}` |" in page
