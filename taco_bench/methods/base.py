"""The method contract: everything the suite asks of a method, in one place.

A method is one class that subclasses :class:`Method`. The runner, the evaluator,
the checkpoint writer and the registry touch nothing of it but the members listed
in :data:`CONTRACT` (``SUBMITTING.md`` has the same table, checked by a test).

Why a base class rather than a ``typing.Protocol``: most members are optional hooks
(a transfer's exploration policy, a task distribution, diagnostics), and a method
that has no use for one should not have to write it. With defaults on a base class
the runner calls every hook unconditionally, through one code path, and a method
overrides only what it changes; with a Protocol the runner would have to probe
each optional member with ``hasattr`` and carry the default itself. The registry
checks a method against :data:`CONTRACT` when it loads it
(:func:`contract_problems`), so a wrong or missing member is named at once rather
than met half-way through a run.

This module is the bottom of the methods layer: it imports no other part of
``methods/`` nor the runner.
"""

from __future__ import annotations

import abc
import dataclasses
import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from taco_bench.cards.protocols import PROTOCOL_KINDS, TRANSFER_MODES
from taco_bench.store.checkpoint import State

# A method's own figures for its metrics' train lines (JSON-able): open by nature, each
# method (a plugin's too) reports what it has.
Diagnostics = dict[str, Any]


@dataclass
class Batch:
    """A task-grouped batch: ``C`` chunks of ``c`` transitions of one task each."""

    obs: torch.Tensor  # [C, c, obs_dim]
    action: torch.Tensor  # [C, c, action_dim]
    reward: torch.Tensor  # [C, c]
    next_obs: torch.Tensor  # [C, c, obs_dim]
    terminated: torch.Tensor  # [C, c], 1.0 where the episode really ended (never truncation)
    chunk_task: torch.Tensor  # [C] long
    chunk_valid: torch.Tensor  # [C] 1.0, or 0.0 for a task with no data yet (filler rows)


@dataclass(frozen=True)
class TaskSpec:
    """What a method may know about its tasks when it is built.

    ``task_descriptions`` are Meta-World's short natural-language descriptions, one
    per task (from the task card ``envs/tasks/metaworld-v3.toml``); the runner always
    fills them. A spec built by hand (tests, benches) may leave them empty.
    """

    obs_dim: int
    action_dim: int
    task_names: tuple[str, ...]
    task_descriptions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.task_descriptions and len(self.task_descriptions) != len(self.task_names):
            raise ValueError(f"TaskSpec has {len(self.task_names)} tasks and "
                             f"{len(self.task_descriptions)} descriptions")

    @property
    def num_tasks(self) -> int:
        return len(self.task_names)

    def with_task(self, task: str, description: str = "") -> TaskSpec:
        """The spec of a transfer agent: the trained tasks, then the new one."""
        descriptions = (*self.task_descriptions, description) if self.task_descriptions else ()
        return TaskSpec(self.obs_dim, self.action_dim, (*self.task_names, task), descriptions)


@dataclass(frozen=True)
class TransferSource:
    """What a transfer starts from: a trained source run's best policy."""

    state: State  # the source agent's state_dict() at its best evaluation
    spec: TaskSpec  # the tasks it was trained on, in its order
    mode: str  # the protocol's transfer mode: 'finetune' or 'fixed-phi'


class StackedUpdate(Protocol):
    """What ``Method.stack(agents)`` returns: one update for S agents (S seeds) at once.

    After ``stack``, each agent still acts, evaluates, checkpoints and resumes on its
    own; only its updates go through here.
    """

    def update(self, batches: Sequence[Batch], active: Sequence[bool]
               ) -> list[Mapping[str, torch.Tensor | float]]:
        """One gradient step of every agent on its batch; per-agent diagnostics. An
        inactive agent (its stage has finished) must not affect the others."""

    def compile_update(self, mode: str) -> bool:
        """As ``Method.compile_update``, for the stacked update."""


# Hyper-parameters the runner reads from the config of a method that learns: the
# replay buffer's size, the batch it lays out per update, and updates per vector step.
LEARNER_CONFIG_FIELDS = ("batch_size", "replay_capacity", "updates_per_vector_step")


class Method(abc.ABC):
    """Base of every method; see :data:`CONTRACT` for what each member is for."""

    # -- what the registry and the CLI read from the class -----------------------------
    name: ClassVar[str]
    Config: ClassVar[type]
    protocol_kinds: ClassVar[frozenset[str]]
    transfer_modes: ClassVar[frozenset[str]] = frozenset({"finetune"})
    needs_source: ClassVar[bool] = False
    learns: ClassVar[bool] = True
    stackable: ClassVar[bool] = False
    # -- what the runner reads from an agent ---------------------------------------------
    spec: TaskSpec  # set by __init__
    config: Any  # the Config instance, set by __init__
    trains_during_exploration: bool = False
    updates: int = 0

    def __init__(self, config: Any, spec: TaskSpec, device: torch.device, seed: int):
        self.config, self.spec, self.device = config, spec, device

    @classmethod
    def from_source(cls, config: Any, spec: TaskSpec, source: TransferSource,
                    device: torch.device, seed: int) -> Method:
        raise NotImplementedError(
            f"method '{cls.name}' sets needs_source but does not implement from_source")

    @classmethod
    def stack(cls, agents: Sequence[Method]) -> StackedUpdate:
        raise NotImplementedError(f"method '{cls.name}' does not stack its seeds")

    # -- required ----------------------------------------------------------------------
    @abc.abstractmethod
    def act(self, obs: torch.Tensor, task_ids: torch.Tensor, deterministic: bool
            ) -> torch.Tensor:
        """Actions ``[E, action_dim]`` in [-1, 1] for ``obs [E, obs_dim]`` of tasks
        ``task_ids [E]`` (long, indices into ``spec.task_names``)."""

    @abc.abstractmethod
    def update(self, batch: Batch) -> Mapping[str, torch.Tensor | float]:
        """One gradient step on a task-grouped batch; scalar diagnostics (0-dim tensors
        on the method's device, so that nothing waits for the device, or floats)."""

    @abc.abstractmethod
    def state_dict(self) -> State:
        """Everything needed to continue exactly: tensors and plain Python only."""

    @abc.abstractmethod
    def load_state_dict(self, state: State) -> None:
        """Restore what :meth:`state_dict` returned (tensors arrive on the CPU)."""

    def policy_state(self) -> State:
        """What acting needs and nothing more (tensors and plain Python): the final
        policy a result record's evidence holds the hash of, and a reviewer
        re-evaluates. The default is the whole state_dict."""
        return self.state_dict()

    def load_policy_state(self, state: State) -> None:
        """Restore what :meth:`policy_state` returned, into a freshly built agent."""
        self.load_state_dict(state)

    # -- optional hooks: the defaults are what "no hook" means ---------------------------
    def explore(self, obs: np.ndarray, task_ids: np.ndarray) -> np.ndarray | None:
        """The exploration stage's actions, or None for uniform random ones."""
        return None

    def end_exploration(self) -> None:  # noqa: B027 - doing nothing is the default
        """Called once, after the exploration stage's last vector step."""

    def new_episodes(self, done: np.ndarray) -> None:  # noqa: B027 - as above
        """Called with the ``[E]`` bool mask of sub-envs whose episode just ended."""

    def initial_task_probs(self) -> Sequence[float] | None:
        """A fixed task distribution P over ``spec.task_names``, or None for uniform."""
        return None

    def propose_task_probs(self, env_steps: int
                           ) -> tuple[Sequence[float], Diagnostics] | None:
        """At each episode boundary: a new P and a record for the metrics, or None."""
        return None

    def compile_update(self, mode: str) -> bool:
        """``--compile``: compile the update (``mode`` is torch.compile's: 'default', or
        'reduce-overhead' for CUDA graphs). False: this method cannot, and runs eager."""
        return False

    def temperatures(self) -> Sequence[float]:
        """Per-task SAC temperatures for the metrics' train lines (empty: none)."""
        return ()

    def diagnostics(self) -> Diagnostics:
        """Extra JSON-able fields for the metrics' train lines."""
        return {}


@dataclass(frozen=True)
class Member:
    """One member of the contract."""

    name: str
    kind: str  # "class attribute", "attribute", "method", "classmethod"
    required: bool
    signature: str  # how the suite uses it
    when: str  # who reads or calls it, and when


CONTRACT: tuple[Member, ...] = (
    Member("name", "class attribute", True, "str",
           "the method's name in records and on the leaderboard; a plugin's is "
           "'<package>:<method>'"),
    Member("__doc__", "class attribute", False, "str",
           "a plugin's description: its first line, in --list and in its card"),
    Member("Config", "class attribute", True, "frozen dataclass type",
           "its defaults are the method card (plugins) and every result records its hash; "
           "the registry builds it from baselines/<name>.toml (reference methods)"),
    Member("protocol_kinds", "class attribute", True, "frozenset of 'mtrl' / 'transfer'",
           "the CLI and nox -s smoke: which protocols the method runs"),
    Member("transfer_modes", "class attribute", False,
           "frozenset of 'finetune' / 'fixed-phi'", "the CLI: which transfer protocols fit"),
    Member("needs_source", "class attribute", False, "bool",
           "transfer: start each target from the method's MTRL source run (from_source) "
           "instead of from scratch"),
    Member("learns", "class attribute", False, "bool",
           "False: no replay and no updates; the method is evaluated once (random)"),
    Member("stackable", "class attribute", False, "bool",
           "--stack: whether the seeds of a run can train as one update (Method.stack)"),
    Member("stack", "classmethod", False, "(agents) -> StackedUpdate",
           "--stack, stackable only: once per stage, over the agents of all its seeds"),
    Member("__init__", "method", True, "(config, spec, device, seed)",
           "the runner builds every agent this way (runner.agents.build_agent)"),
    Member("from_source", "classmethod", False,
           "(config, spec, source: TransferSource, device, seed) -> Method",
           "transfer, needs_source only: the target's agent from the source's best policy"),
    Member("spec", "attribute", True, "TaskSpec",
           "the training loop sizes the replay and names tasks in the metrics from it"),
    Member("config", "attribute", True, "the Config instance",
           "a learning method's batch_size, replay_capacity and updates_per_vector_step "
           "are read when a stage starts"),
    Member("updates", "attribute", False, "int",
           "gradient steps taken so far, for the metrics and the progress bar"),
    Member("trains_during_exploration", "attribute", False, "bool",
           "read at every vector step of the exploration stage: update meanwhile?"),
    Member("act", "method", True, "(obs, task_ids, deterministic) -> actions",
           "every vector step after exploration (sampled) and in every evaluation "
           "(deterministic)"),
    Member("update", "method", True, "(batch: Batch) -> {name: scalar}",
           "updates_per_vector_step times per vector step, once the replay holds data"),
    Member("state_dict", "method", True, "() -> dict",
           "at every checkpoint and every new best evaluation (best.pt)"),
    Member("load_state_dict", "method", True, "(state) -> None", "on --resume"),
    Member("policy_state", "method", False, "() -> dict",
           "when a stage ends: its final policy (policy.pt), which the record's evidence "
           "hashes; default: state_dict()"),
    Member("load_policy_state", "method", False, "(state) -> None",
           "submit --verify and leaderboard --verify: the final policy re-evaluated; "
           "default: load_state_dict"),
    Member("explore", "method", False, "(obs, task_ids) -> actions or None",
           "every vector step of the exploration stage"),
    Member("end_exploration", "method", False, "() -> None",
           "once, when the exploration stage ends"),
    Member("new_episodes", "method", False, "(done) -> None",
           "at every vector step where some episode ended"),
    Member("initial_task_probs", "method", False, "() -> P or None",
           "when a stage starts: the task distribution of resets and batches"),
    Member("propose_task_probs", "method", False, "(env_steps) -> (P, record) or None",
           "at every episode boundary: a new P (TaCo-online)"),
    Member("compile_update", "method", False, "(mode) -> bool",
           "with --compile, once per trained agent before its first update; False (the "
           "default) means the method runs eager, with one warning"),
    Member("temperatures", "method", False, "() -> per-task floats",
           "at every metrics train line"),
    Member("diagnostics", "method", False, "() -> dict",
           "at every metrics train line"),
)


def _overrides(cls: type, name: str) -> bool:
    """Whether ``cls`` defines its own ``name`` (for a classmethod: its own function)."""
    def function(owner: type) -> Any:
        member = getattr(owner, name)
        return getattr(member, "__func__", member)

    return function(cls) is not function(Method)


def _accepts(function: Any, arguments: int) -> bool:
    """Whether ``function`` takes ``arguments`` positional arguments after self/cls."""
    try:
        inspect.signature(function).bind(*([None] * arguments))
    except TypeError:
        return False
    except ValueError:  # no signature to read (a builtin): trust it
        return True
    return True


def _positional_arguments(member: Member) -> int:
    inside = member.signature.split(")")[0].lstrip("(")
    return len([part for part in inside.split(",") if part.strip()])


def contract_problems(cls: type) -> list[str]:
    """Each way ``cls`` falls short of the contract, one sentence each (empty: none)."""
    if not (isinstance(cls, type) and issubclass(cls, Method)):
        return [f"{getattr(cls, '__name__', cls)} does not subclass "
                "taco_bench.methods.base.Method (it holds the optional hooks' defaults)"]
    problems = [f"lacks {name}()" for name in sorted(getattr(cls, "__abstractmethods__", ()))]
    problems += [f"lacks the class attribute {m.name} ({m.signature})" for m in CONTRACT
                 if m.kind == "class attribute" and m.required and not hasattr(cls, m.name)]
    if problems:
        return problems
    name = cls.name
    if not isinstance(name, str) or not name:
        problems.append(f"name must be a non-empty str, not {type(name).__name__}")
    config = cls.Config
    if not (isinstance(config, type) and dataclasses.is_dataclass(config)
            and config.__dataclass_params__.frozen):
        problems.append("Config must be a frozen dataclass (@dataclass(frozen=True))")
    elif cls.learns:
        fields = {f.name for f in dataclasses.fields(config)}
        missing = [f for f in LEARNER_CONFIG_FIELDS if f not in fields]
        if missing:
            problems.append(f"Config lacks {', '.join(missing)}, which the runner reads of a "
                            "method that learns (or set learns = False)")
    for attribute, allowed in (("protocol_kinds", PROTOCOL_KINDS),
                               ("transfer_modes", TRANSFER_MODES)):
        value = getattr(cls, attribute)
        if not isinstance(value, frozenset) or not value or not value <= set(allowed):
            problems.append(f"{attribute} must be a non-empty frozenset of "
                            f"{' / '.join(allowed)}")
    for flag in ("needs_source", "learns", "stackable"):
        if not isinstance(getattr(cls, flag), bool):
            problems.append(f"{flag} must be True or False")
    if cls.needs_source and not _overrides(cls, "from_source"):
        problems.append("needs_source is set but from_source is not implemented")
    if cls.stackable is True and not _overrides(cls, "stack"):
        problems.append("stackable is set but stack is not implemented")
    for member in CONTRACT:
        if member.kind not in ("method", "classmethod") or member.name == "__init__":
            continue
        function = getattr(cls, member.name)
        if not callable(function):
            problems.append(f"{member.name} must be a method {member.signature}")
        elif not _accepts(function, _positional_arguments(member) + (
                member.kind == "method")):
            problems.append(f"{member.name} must accept {member.signature}")
    if not _accepts(cls.__init__, 5):
        problems.append("__init__ must accept (config, spec, device, seed)")
    return problems
