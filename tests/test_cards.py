"""Cards load, hash and fail loudly: one test per kind of error, asserting the message."""

from __future__ import annotations

import re

import pytest

from taco_bench.cards.files import UnknownNameError, card_names
from taco_bench.cards.methods import load_method_card
from taco_bench.cards.protocols import load_protocol, protocol_aliases, protocol_names
from taco_bench.cards.schema import CardError, to_plain
from taco_bench.cards.tasksets import all_task_sets, load_task_set
from taco_bench.methods.registry import available_methods

EXPECTED_PROTOCOLS = {
    "mtrl-mt10", "mtrl-mt10-30m", "mtrl-mt10-mwplus", "transfer-mt10", "transfer-3to1",
    "transfer-12", "fixed-phi",
}


def test_every_shipped_card_loads():
    assert set(protocol_names()) >= EXPECTED_PROTOCOLS
    for name in protocol_names():
        card = load_protocol(name)
        card.task_sets()  # every task set it names loads too
        assert card.smoke.train.total_env_steps < card.full.train.total_env_steps
    assert len(all_task_sets()) == len(card_names("envs"))
    for name, entry in available_methods().items():
        if not entry.is_plugin:
            assert entry.card().name == name


def test_paper_figures_in_protocol_cards():
    mtrl = load_protocol("mtrl-mt10")
    stage = mtrl.full.train
    assert (stage.total_env_steps, stage.num_envs, stage.episode_length) == (20_000_000, 10, 150)
    assert stage.eval_episodes_per_task == 5 and mtrl.seeds == 10
    assert stage.exploration_env_steps == 1500 * 10
    assert load_protocol("mtrl-mt10-30m").full.train.total_env_steps == 30_000_000
    transfer = load_protocol("transfer-mt10")
    assert transfer.success_threshold == 0.9 and transfer.seeds == 5
    assert transfer.full.train.total_env_steps == 6_000_000
    assert transfer.full.train.exploration_env_steps == 20_000
    assert load_task_set(transfer.transfers[0].targets).tasks == (
        "sweep", "shelf-place", "sweep-into", "lever-pull")
    mwplus = load_protocol("mtrl-mt10-mwplus")
    assert mwplus.full.train.episode_length == 500
    assert mwplus.full.train.eval_episodes_per_task == 50 and mwplus.aggregate == "iqm"
    assert load_protocol("fixed-phi").transfer_mode == "fixed-phi"


def test_aliases_resolve():
    assert protocol_aliases() == {"mtrl": "mtrl-mt10", "transfer": "transfer-mt10"}
    assert load_protocol("transfer").name == "transfer-mt10"


def test_unknown_protocol_suggests_the_nearest():
    with pytest.raises(UnknownNameError, match="did you mean 'transfer'") as info:
        load_protocol("trasnfer")
    assert "mtrl-mt10" in str(info.value)


def test_hash_is_stable_and_follows_content(card_root):
    first = load_protocol("mtrl-mt10", card_root).hash
    path = card_root / "protocols" / "mtrl-mt10.toml"
    path.write_text("# a comment changes nothing\n" + path.read_text())
    assert load_protocol("mtrl-mt10", card_root).hash == first
    path.write_text(path.read_text().replace("seeds = 10", "seeds = 9"))
    assert load_protocol("mtrl-mt10", card_root).hash != first


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, f"fixture text {old!r} not in {path}"
    path.write_text(text.replace(old, new, 1))


def test_wrong_type_names_file_field_and_reason(card_root):
    path = card_root / "protocols" / "mtrl-mt10.toml"
    _edit(path, "seeds = 10", 'seeds = "ten"')
    with pytest.raises(CardError) as info:
        load_protocol("mtrl-mt10", card_root)
    message = str(info.value)
    assert str(path) in message and "seeds" in message and "expected an integer" in message


def test_missing_field(card_root):
    path = card_root / "protocols" / "transfer-mt10.toml"
    _edit(path, "eval_episodes_per_task = 10\n", "")
    with pytest.raises(CardError, match=r"full\.train\.eval_episodes_per_task: missing required"):
        load_protocol("transfer-mt10", card_root)


def test_unknown_key(card_root):
    path = card_root / "protocols" / "mtrl-mt10.toml"
    _edit(path, "seeds = 10", "seeds = 10\nseedz = 3")
    with pytest.raises(CardError, match=r"seedz: unknown key; known keys are .*seeds"):
        load_protocol("mtrl-mt10", card_root)


def test_unknown_task(card_root):
    path = card_root / "envs" / "mt10.toml"
    _edit(path, '"reach",', '"reech",')
    with pytest.raises(CardError, match=r"tasks\[0\]: unknown Meta-World task 'reech'; "
                       "did you mean 'reach'"):
        load_task_set("mt10", card_root)


def test_unknown_task_set_in_protocol(card_root):
    _edit(card_root / "protocols" / "mtrl-mt10.toml", 'task_set = "mt10"', 'task_set = "mt11"')
    with pytest.raises(CardError, match=r"task_set: unknown task set 'mt11'"):
        load_protocol("mtrl-mt10", card_root)


def test_invalid_toml(card_root):
    (card_root / "protocols" / "mtrl-mt10.toml").write_text("name = [unclosed\n")
    with pytest.raises(CardError, match="not valid TOML"):
        load_protocol("mtrl-mt10", card_root)


def test_step_counts_must_fit_the_envs(card_root):
    _edit(card_root / "protocols" / "mtrl-mt10.toml", "checkpoint_interval = 600_000",
          "checkpoint_interval = 600_001")
    with pytest.raises(CardError, match=re.escape(
            "full.train.checkpoint_interval: must be a multiple of num_envs * episode_length")):
        load_protocol("mtrl-mt10", card_root)


def test_log_interval_is_hashed_only_off_its_old_fixed_value(card_root):
    """log_interval came after records were made under the cards: at 15_000 (the fixed
    interval before it) a card, and the stage a record or header holds, are as before."""
    path = card_root / "protocols" / "mtrl-mt10.toml"
    stated = load_protocol("mtrl-mt10", card_root)
    assert stated.full.train.log_interval == 15_000
    assert "log_interval" not in to_plain(stated.full.train)
    _edit(path, "log_interval = 15_000\n", "")
    assert load_protocol("mtrl-mt10", card_root).hash == stated.hash
    _edit(path, "checkpoint_interval = 600_000", "checkpoint_interval = 600_000\n"
          "log_interval = 30_000")
    changed = load_protocol("mtrl-mt10", card_root)
    assert changed.hash != stated.hash and to_plain(changed.full.train)["log_interval"] == 30_000
    _edit(path, "log_interval = 30_000", "log_interval = 0")
    with pytest.raises(CardError, match=re.escape("full.train.log_interval: must be positive")):
        load_protocol("mtrl-mt10", card_root)


def test_transfer_needs_a_source_stage(card_root):
    path = card_root / "protocols" / "transfer-mt10.toml"
    text = path.read_text()
    # drop the [smoke.source] table: everything from its header to the next table
    path.write_text(re.sub(r"\[smoke\.source\]\n(?:[^\[\n].*\n|\n)*", "", text))
    with pytest.raises(CardError, match=r"smoke\.source: transfer needs a source stage"):
        load_protocol("transfer-mt10", card_root)


def test_name_must_match_file(card_root):
    _edit(card_root / "envs" / "mt10.toml", 'name = "mt10"', 'name = "mt-ten"')
    with pytest.raises(CardError, match="must equal the file's stem 'mt10'"):
        load_task_set("mt10", card_root)


def test_method_card_config_is_checked_against_the_method(card_root):
    path = card_root / "baselines" / "random.toml"
    path.write_text(path.read_text() + "learning_rate = 0.1\n")
    from taco_bench.methods.random_agent import RandomConfig

    with pytest.raises(CardError, match=r"config\.learning_rate: unknown key"):
        load_method_card("random", RandomConfig, card_root)
