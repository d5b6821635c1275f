"""The method contract: declared once, checked on load, documented exactly, and all the
suite touches of a method.

The end-to-end test installs a plugin (a package and its entry points on sys.path)
whose methods implement the required members only, runs them through an MTRL and a
transfer protocol from the CLI, resumes one run, and records every member of the
method that code of the suite reads or calls: that set must be the contract, all of
it and nothing more.
"""

from __future__ import annotations

import dataclasses
import re
import textwrap
from pathlib import Path

import pytest
from conftest import compiles_on_cpu

from taco_bench.evaluate import main as evaluate_main
from taco_bench.methods.base import CONTRACT, Method, TaskSpec, contract_problems
from taco_bench.methods.registry import MethodContractError, load_method_class
from taco_bench.runner.stages import CompileWarning

SUBMITTING = Path(__file__).resolve().parent.parent / "SUBMITTING.md"


# -- the registry's check ------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    batch_size: int = 8
    replay_capacity: int = 100
    updates_per_vector_step: int = 1


class Complete(Method):
    name = "tests:complete"
    Config = LearnerConfig
    protocol_kinds = frozenset({"mtrl"})

    def act(self, obs, task_ids, deterministic):
        return obs[:, :4] * 0

    def update(self, batch):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        """Nothing to restore: the method keeps no state."""


def test_a_method_that_meets_the_contract_has_no_problems():
    assert contract_problems(Complete) == []


def test_the_registry_names_each_missing_or_wrong_member():
    class NotAMethod:
        """A class with none of the contract."""

    assert "does not subclass taco_bench.methods.base.Method" in contract_problems(
        NotAMethod)[0]

    class Lacking(Method):
        Config = LearnerConfig

        def act(self, obs, task_ids, deterministic):
            return obs

    problems = " | ".join(contract_problems(Lacking))
    for part in ("lacks update()", "lacks state_dict()", "lacks load_state_dict()",
                 "lacks the class attribute name", "lacks the class attribute protocol_kinds"):
        assert part in problems

    @dataclasses.dataclass  # not frozen
    class Mutable:
        batch_size: int = 8

    class Wrong(Complete):
        Config = Mutable
        protocol_kinds = {"mtrl"}  # a set, not a frozenset
        transfer_modes = frozenset({"fine-tune"})
        needs_source = True  # but no from_source
        learns = "yes"

        def act(self, obs):  # the runner passes (obs, task_ids, deterministic)
            return obs

    problems = " | ".join(contract_problems(Wrong))
    for part in ("Config must be a frozen dataclass", "protocol_kinds must be a non-empty "
                 "frozenset", "transfer_modes must be", "needs_source is set but from_source",
                 "learns must be True or False", "act must accept (obs, task_ids, deterministic)"):
        assert part in problems

    @dataclasses.dataclass(frozen=True)
    class NoReplay:
        batch_size: int = 8

    class Forgetful(Complete):
        Config = NoReplay

    assert contract_problems(Forgetful) == [
        "Config lacks replay_capacity, updates_per_vector_step, which the runner reads of a "
        "method that learns (or set learns = False)"]


def test_loading_a_broken_method_is_refused_with_its_name():
    with pytest.raises(MethodContractError, match=r"'tests:lacking'.*lacks update\(\)"):
        load_method_class("tests:lacking", "test_contract:Unfinished")
    with pytest.raises(MethodContractError, match="registered as 'tests:other'"):
        load_method_class("tests:other", "test_contract:Complete")


class Unfinished(Method):
    name = "tests:lacking"
    Config = LearnerConfig
    protocol_kinds = frozenset({"mtrl"})

    def act(self, obs, task_ids, deterministic):
        return obs


# -- the documentation ------------------------------------------------------------------------
def documented_members() -> list[tuple[str, str, bool]]:
    rows = re.findall(r"^\| `([^`]+)` \| ([a-z ]+) \| (yes|no) \|", SUBMITTING.read_text(),
                      flags=re.MULTILINE)
    return [(name, kind, required == "yes") for name, kind, required in rows]


def test_submitting_md_documents_exactly_the_declared_contract():
    assert documented_members() == [(m.name, m.kind, m.required) for m in CONTRACT]


def test_the_base_class_declares_exactly_the_contract():
    declared = {name for name in vars(Method) if not name.startswith("_")}
    declared |= set(Method.__annotations__) | {"__init__", "__doc__"}
    assert declared == {m.name for m in CONTRACT}
    no_default = {name for name in Method.__annotations__ if name not in vars(Method)}
    required = set(Method.__abstractmethods__) | no_default | {"__init__"}
    assert required == {m.name for m in CONTRACT if m.required}


def test_a_task_spec_carries_one_description_per_task():
    from taco_bench.runner.agents import task_spec

    spec = task_spec(("reach", "door-open"))
    assert spec.task_descriptions[0].startswith("Reach a goal position")
    grown = spec.with_task("sweep", "Sweep a puck off the table.")
    assert grown.task_names[-1] == "sweep" and len(grown.task_descriptions) == 3
    with pytest.raises(ValueError, match="2 tasks and 1 descriptions"):
        TaskSpec(39, 4, ("a", "b"), ("only one",))


# -- what the suite touches, end to end ---------------------------------------------------------
PLUGIN = '''
"""A plugin written from base.py alone: the required members, nothing else."""
import sys
from abc import ABCMeta
from dataclasses import dataclass

import torch

from taco_bench.methods.base import Method

TOUCHED = set()


def record(name, depth=2):
    """Note ``name`` when code of the suite (not this file, not the contract's own
    checker in methods/base.py) reads it."""
    if name.startswith("__") and name not in ("__doc__", "__init__"):
        return
    caller = sys._getframe(depth).f_globals.get("__name__", "")
    if caller.startswith("taco_bench") and caller != "taco_bench.methods.base":
        TOUCHED.add(name)


class Recording(ABCMeta):
    def __getattribute__(cls, name):
        record(name)
        return super().__getattribute__(name)


@dataclass(frozen=True)
class MinimalConfig:
    batch_size: int = 20
    replay_capacity: int = 5000
    updates_per_vector_step: int = 1


class Minimal(Method, metaclass=Recording):
    """Random actions and a running mean of the reward: the least a method can be."""

    name = "minimal_plugin:minimal"
    Config = MinimalConfig
    protocol_kinds = frozenset({"mtrl", "transfer"})

    def __init__(self, config, spec, device, seed):
        record("__init__")
        super().__init__(config, spec, device, seed)
        self.generator = torch.Generator().manual_seed(seed)
        self.mean = torch.zeros(())

    def __getattribute__(self, name):
        record(name)
        return object.__getattribute__(self, name)

    def act(self, obs, task_ids, deterministic):
        return torch.rand((obs.shape[0], 4), generator=self.generator) * 2 - 1

    def update(self, batch):
        loss = (batch.reward - self.mean).pow(2).mean()
        self.mean = self.mean + 0.01 * (batch.reward.mean() - self.mean)
        return {"loss": loss}

    def state_dict(self):
        return {"generator": self.generator.get_state(), "mean": self.mean}

    def load_state_dict(self, state):
        self.generator.set_state(state["generator"])
        self.mean = state["mean"].clone()


class MinimalFromSource(Minimal):
    """The same, starting each transfer target from its source run."""

    name = "minimal_plugin:minimal-source"
    protocol_kinds = frozenset({"transfer"})
    needs_source = True

    @classmethod
    def from_source(cls, config, spec, source, device, seed):
        agent = cls(config, spec, device, seed)
        agent.mean = source.state["mean"].clone()
        return agent
'''


@pytest.fixture
def minimal_plugin(tmp_path, monkeypatch):
    package = tmp_path / "site" / "minimal_plugin"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(textwrap.dedent(PLUGIN))
    info = tmp_path / "site" / "minimal_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: minimal-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[taco_bench.methods]\nminimal = minimal_plugin:Minimal\n"
        "minimal-source = minimal_plugin:MinimalFromSource\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    import minimal_plugin

    yield minimal_plugin
    monkeypatch.delitem(__import__("sys").modules, "minimal_plugin")


@compiles_on_cpu  # it asks for --compile, refused where torch cannot compile for the CPU
@pytest.mark.slow
def test_a_minimal_method_runs_and_the_suite_touches_exactly_the_contract(minimal_plugin,
                                                                            tmp_path):
    out = str(tmp_path / "runs")
    common = ["--budget", "smoke", "--out", out, "--vector-mode", "sync"]
    assert evaluate_main(["--method", "minimal_plugin:minimal", "--protocol", "mtrl",
                          *common]) == 0
    run_dir = Path(out) / "mtrl-mt10" / "minimal_plugin__minimal" / "smoke" / "seed-0"
    assert evaluate_main(["--resume", str(run_dir)]) == 0  # loads its state back
    assert evaluate_main(["--method", "minimal_plugin:minimal", "--protocol", "transfer",
                          "--seeds", "0-1", "--stack", *common]) == 0  # runs them in turn
    with pytest.warns(CompileWarning, match="'minimal_plugin:minimal-source' has no compiled"):
        assert evaluate_main(["--method", "minimal_plugin:minimal-source", "--protocol",
                              "transfer", "--compile", *common]) == 0
    touched = minimal_plugin.TOUCHED
    contract = {member.name for member in CONTRACT}
    # stack: for stackable methods only (the minimal one is not; tests/test_stacking.py
    # runs it through the reference methods); load_policy_state: by submit --verify and
    # leaderboard --verify only (tests/test_results.py).
    contract -= {"stack", "load_policy_state"}
    assert touched - contract == set(), "the suite touches members the contract lacks"
    assert contract - touched == set(), "the contract lists members the suite never touches"
