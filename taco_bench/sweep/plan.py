"""A sweep's plan: the grid of (method, protocol, seeds) expanded into runs and what they
need first.

Three kinds of node, each trained once and shared by every node that needs it:

* ``source``: a method's source MTRL runs on one source set under one source stage
  (the runs a transfer starts from; ``<out>/sources/...``, keyed as the runner keys
  them, so transfer-mt10 and transfer-12 share MT10's). Where an MTRL protocol trains
  that very stage (``cards/twins.py``: mtrl-mt10 for MT10's) its ``run`` node is the
  source, one node for both;
* ``run``: one ``evaluate`` run (one seed, or a stack of seeds): a protocol's MTRL run,
  or a transfer, which needs its method's source nodes and the SAC-scratch baseline;
* the baseline is itself a ``run`` node (sac on the transfer protocol), shared by
  every method's transfer of that protocol, budget and seed.

The plan is data (frozen dataclasses of strings and numbers), so that an engine can ship
a node to another process or machine, and :func:`execute` can run it there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from taco_bench.cards.overrides import Overrides
from taco_bench.cards.protocols import ProtocolCard, load_protocol
from taco_bench.cards.twins import mtrl_twin
from taco_bench.methods.registry import get_method


@dataclass(frozen=True)
class Node:
    """One unit of a sweep: what to run, on which seeds, and after which nodes."""

    name: str  # unique in the plan, and a file name (logs/<name>.log)
    kind: str  # "source" or "run"
    method: str
    protocol: str
    seeds: tuple[int, ...]  # one seed, or the seeds of a stack
    needs: tuple[str, ...] = ()  # names of the nodes that must finish first
    cpus: float = 1.0
    gpus: float = 0.0
    folders: tuple[str, ...] = field(default=())  # where its run folders will be
    source_set: str = ""  # a source node: the task set it trains on...
    source_key: str = ""  # ...and the key of its runs (runner/sources.py)


@dataclass(frozen=True)
class SweepSpec:
    """The grid and how every run of it runs (the options evaluate takes)."""

    methods: tuple[str, ...]
    protocols: tuple[str, ...]
    seeds: tuple[int, ...] | None  # None: each protocol's own count (0 to seeds-1)
    out: str
    budget: str = "full"
    stack: bool = False
    device: str = "auto"
    vector_mode: str = "async"
    compile: str | None = None
    log: tuple[str, ...] = ()  # --log sinks of every run (logs/sinks.py)
    cpus_per_run: float | None = None  # None: the stage's envs + 1 (the learner)
    gpus_per_run: float | None = None  # None: 1 a stack, 0.25 a lone seed on CUDA, else 0


def seeds_of(spec: SweepSpec, protocol: ProtocolCard) -> tuple[int, ...]:
    """The seeds a protocol's cells run: the grid's, or the protocol's default at the
    sweep's budget (as `evaluate` takes them)."""
    return protocol.default_seeds(spec.budget) if spec.seeds is None else tuple(spec.seeds)


def _groups(spec: SweepSpec, method: str, seeds: tuple[int, ...]) -> list[tuple[int, ...]]:
    stackable = spec.stack and len(seeds) > 1 and get_method(method).load().stackable
    return [seeds] if stackable else [(seed,) for seed in seeds]


def _resources(spec: SweepSpec, protocol: ProtocolCard, seeds: tuple[int, ...]
               ) -> tuple[float, float]:
    stage = protocol.budget(spec.budget).train
    cpus = spec.cpus_per_run if spec.cpus_per_run is not None else stage.num_envs + 1
    if spec.gpus_per_run is not None:
        gpus = spec.gpus_per_run
    elif spec.device == "cuda":
        gpus = 1.0 if len(seeds) > 1 else 0.25
    else:
        gpus = 0.0
    return float(cpus), float(gpus)


def _run_folders(spec: SweepSpec, method: str, protocol: str, seeds: Sequence[int]
                 ) -> tuple[str, ...]:
    from taco_bench.store.run_files import folder_name

    return tuple(str(Path(spec.out) / protocol / folder_name(method) / spec.budget /
                     f"seed-{seed}") for seed in seeds)


def _seeds_label(seeds: tuple[int, ...]) -> str:
    return f"s{seeds[0]}" if len(seeds) == 1 else f"s{seeds[0]}-{seeds[-1]}"


def misfits(spec: SweepSpec) -> list[str]:
    """The grid's (method, protocol) cells the method cannot run, said why: a grid of
    methods x protocols usually has some (mtsac has no transfer); they are left out."""
    from taco_bench.methods.registry import check_fit

    found = []
    for protocol_name in spec.protocols:
        protocol = load_protocol(protocol_name)
        for method in spec.methods:
            reason = check_fit(get_method(method).load(), protocol)
            if reason:
                found.append(reason)
    return found


def build_plan(spec: SweepSpec) -> list[Node]:
    """Every node of the grid, each once, in an order where a node follows its needs;
    the cells a method cannot run (:func:`misfits`) are left out."""
    from taco_bench.methods.registry import check_fit

    nodes: dict[str, Node] = {}

    def add(node: Node) -> str:
        nodes.setdefault(node.name, node)
        return node.name

    for protocol_name in spec.protocols:
        protocol = load_protocol(protocol_name)
        for method in spec.methods:
            entry = get_method(method)
            cls = entry.load()
            if check_fit(cls, protocol) is not None:
                continue
            for seeds in _groups(spec, method, seeds_of(spec, protocol)):
                cpus, gpus = _resources(spec, protocol, seeds)
                needs: list[str] = []
                if protocol.kind == "transfer":
                    if cls.needs_source:
                        for source_set, key in _source_keys(spec, entry, protocol):
                            twin = mtrl_twin(protocol, source_set, spec.budget, entry.card(),
                                             Overrides())
                            if twin is not None:  # the MTRL run is the source run
                                needs.append(add(_run_node(spec, entry.name, twin, seeds)))
                                continue
                            needs.append(add(Node(
                                name=f"source-{entry.name}-{source_set}-{key}-{spec.budget}-"
                                     f"{_seeds_label(seeds)}".replace(":", "__"),
                                kind="source", method=entry.name, protocol=protocol.name,
                                seeds=seeds, cpus=cpus, gpus=gpus, source_set=source_set,
                                source_key=key)))
                    scratch = protocol.scratch_method
                    if entry.name != scratch:  # the baseline's own stacks that hold my seeds
                        needs += [add(_run_node(spec, scratch, protocol, group))
                                  for group in _groups(spec, scratch,
                                                       seeds_of(spec, protocol))
                                  if set(group) & set(seeds)]
                add(_run_node(spec, entry.name, protocol, seeds, tuple(needs)))
    return _ordered(list(nodes.values()))


def _source_keys(spec: SweepSpec, entry, protocol: ProtocolCard) -> list[tuple[str, str]]:
    """(source set, key) of each source run a transfer needs: two protocols whose
    source runs have one key share them (the runner's own keying)."""
    from taco_bench.cards.plan import plan_budget
    from taco_bench.cards.tasksets import load_task_set
    from taco_bench.runner.sources import source_key

    source = plan_budget(protocol, spec.budget, entry.card()).source
    return [(name, source_key(source, load_task_set(name)))
            for name in sorted({pair.source for pair in protocol.transfers})]


def _run_node(spec: SweepSpec, method: str, protocol: ProtocolCard, seeds: tuple[int, ...],
              needs: tuple[str, ...] = ()) -> Node:
    cpus, gpus = _resources(spec, protocol, seeds)
    return Node(name=f"{protocol.name}-{method}-{spec.budget}-{_seeds_label(seeds)}".replace(
        ":", "__"), kind="run", method=method, protocol=protocol.name, seeds=seeds,
        needs=needs, cpus=cpus, gpus=gpus,
        folders=_run_folders(spec, method, protocol.name, seeds))


def _ordered(nodes: list[Node]) -> list[Node]:
    """Needs first; among equals, the order of the grid."""
    done: list[Node] = []
    names: set[str] = set()
    pending = list(nodes)
    while pending:
        ready = [n for n in pending if set(n.needs) <= names]
        for node in ready:
            done.append(node)
            names.add(node.name)
        pending = [n for n in pending if n.name not in names]
    return done


def env_steps(node: Node, budget: str) -> int:
    """The env steps a node trains at most: its stage's total a seed (a transfer: each
    target's, which stops early once it reaches the threshold)."""
    protocol = load_protocol(node.protocol)
    stages = protocol.budget(budget)
    if node.kind == "source":
        return stages.source.total_env_steps * len(node.seeds)
    if protocol.kind == "mtrl":
        return stages.train.total_env_steps * len(node.seeds)
    from taco_bench.cards.tasksets import load_task_set

    targets = sum(len(load_task_set(pair.targets).tasks[:stages.max_targets])
                  for pair in protocol.transfers)
    return targets * stages.train.total_env_steps * len(node.seeds)


def totals(plan: Sequence[Node], states: dict[str, str], budget: str) -> str:
    """The plan's env steps, all and still to run (transfer targets at their cap)."""
    every = sum(env_steps(node, budget) for node in plan)
    left = sum(env_steps(node, budget) for node in plan
               if states.get(node.name) != "finished")
    return (f"{every / 1e6:,.1f}M env steps in all, {left / 1e6:,.1f}M still to run "
            "(transfer targets counted at their cap)")


def describe(plan: Sequence[Node], states: dict[str, str], estimate: str,
             budget: str = "full") -> str:
    """The plan as a person reads it, before anything runs."""
    lines = [f"{len(plan)} node(s), {totals(plan, states, budget)}; estimate: {estimate}"]
    for node in plan:
        needs = f" after {', '.join(node.needs)}" if node.needs else ""
        lines.append(f"  {node.name}: {node.kind} {node.method} on {node.protocol}, seeds "
                     f"{', '.join(map(str, node.seeds))}, {node.cpus:g} CPU / {node.gpus:g} GPU"
                     f" [{states.get(node.name, 'new')}]{needs}")
    return "\n".join(lines)
