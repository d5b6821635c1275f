"""One rule for each protocol fact (issue 36 item 4): what "reached the threshold" means,
and which seeds a protocol runs when none are named, each written once and asked by every
part that needs it."""

from __future__ import annotations

import pytest

from taco_bench.cards.protocols import load_protocol, protocol_names, reaches
from taco_bench.evaluate import build_parser
from taco_bench.records.measures import steps_to_threshold
from taco_bench.sweep.plan import SweepSpec, seeds_of


@pytest.mark.parametrize(("success", "expected"), [(0.9, True), (0.95, True),
                                                   (0.8999999, False), (0.0, False)])
def test_reaching_is_at_or_above_the_threshold(success, expected):
    card = load_protocol("transfer-3to1")
    assert card.success_threshold == 0.9
    assert reaches(success, 0.9) is expected and card.reached(success) is expected
    # the metrics' steps to threshold apply the same rule to a curve
    n = steps_to_threshold([0, 100], [0.0, success], 0.9, cap=100)
    assert (n == 100.0) is expected


@pytest.mark.parametrize("name", protocol_names())
def test_evaluate_and_sweep_take_the_same_default_seeds(name):
    card = load_protocol(name)
    assert card.default_seeds("full") == tuple(range(card.seeds))
    assert card.default_seeds("smoke") == (0,)
    for budget in ("full", "smoke"):
        spec = SweepSpec(methods=("mtsac",), protocols=(name,), seeds=None, out="/tmp/x",
                         budget=budget)
        assert seeds_of(spec, card) == card.default_seeds(budget)


def test_the_default_seeds_are_documented_in_both_helps():
    from taco_bench.sweep.__main__ import build_parser as sweep_parser

    for parser in (build_parser(), sweep_parser()):
        text = " ".join(parser.format_help().split())
        assert "seed 0" in text and "smoke" in text, parser.prog


# The hashes every protocol card had before its cards stated their defaults (b16768092dc3
# and the rest, as leaderboard.md names them): stating a value the code defaulted to
# changes no hash, since the hash is of the resolved card.
HASHES_BEFORE_STATING = {
    "fixed-phi": "sha256:b16768092dc3", "mtrl-mt10": "sha256:865ae5276b56",
    "mtrl-mt10-30m": "sha256:6ed6ba7020c9", "mtrl-mt10-mwplus": "sha256:f439f8226453",
    "mtrl-mt50": "sha256:05480843802e", "mtrl-mt50-mwplus": "sha256:0d8dc49bef5a",
    "transfer-12": "sha256:ab39e2616f45", "transfer-3to1": "sha256:4cc4430932d5",
    "transfer-mt10": "sha256:00273dea9c43",
}


def test_stating_the_defaults_changed_no_card_hash():
    assert {name: load_protocol(name).hash[:19] for name in protocol_names()} == \
        HASHES_BEFORE_STATING


@pytest.mark.parametrize(("card", "field"), [
    ("transfer-3to1", "success_threshold"), ("transfer-mt10", "scratch_method"),
    ("transfer-12", "transfer_mode"), ("fixed-phi", "aggregate"), ("mtrl-mt10", "aggregate")])
def test_a_card_that_leaves_a_value_it_decides_to_the_code_is_refused(card_root, card, field):
    from taco_bench.cards.schema import CardError

    path = card_root / "protocols" / f"{card}.toml"
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(line for line in lines if not line.startswith(f"{field} =")))
    with pytest.raises(CardError) as info:
        load_protocol(card, card_root)
    assert info.value.field == field and "states every value" in str(info.value)
