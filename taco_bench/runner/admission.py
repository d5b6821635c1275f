"""What a record must pass to be on the board, checked from the record alone.

``submit`` runs these before it writes a record into results/, and the leaderboard runs
them again on every record results/ holds, at every build: a record put there by hand,
or one whose card changed since, is refused by name instead of shown. Each check gives
problems ``(field, reason)``, the reason naming the fix:

* the record was made without ``--set`` overrides;
* its protocol card is the current one (name, hash), and its method card is the
  installed one (version, and hash as the record's stage runs it);
* the packages taco-bench pins by ``==`` are at those versions;
* the protocol's arithmetic holds (:func:`taco_bench.runner.verification.record_problems`).

What the run's files add (their hashes, the curve in metrics.jsonl) is
:mod:`taco_bench.runner.verification`'s; the seed count is a group's, :func:`seed_shortfall`.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, requires

from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.plan import plan_budget
from taco_bench.cards.protocols import ProtocolCard, load_protocol
from taco_bench.methods.registry import get_method
from taco_bench.records.types import Problem, Record
from taco_bench.runner.verification import record_problems


def pinned_versions() -> dict[str, str]:
    """name -> version for every ``==`` requirement of taco-bench (from its metadata)."""
    try:
        lines = requires("taco-bench") or []
    except PackageNotFoundError:
        lines = []
    pins = {}
    for line in lines:
        spec = line.split(";")[0].strip()
        if "==" in spec:
            name, version = (part.strip() for part in spec.split("==", 1))
            pins[name] = version
    return pins


def protocol_problems(record: Record) -> tuple[ProtocolCard | None, list[Problem]]:
    """The record's protocol card if it is the current one (else None), and why not."""
    name = record.protocol_name
    try:
        card = load_protocol(name)
    except UnknownNameError as err:
        return None, [("protocol.name", f"{err}")]
    if card.name != name:  # results/ files records by card name
        return None, [("protocol.name", f"'{name}' is an alias of the protocol card "
                       f"'{card.name}'; a record names its card (runs write it so): the "
                       "record was edited, rerun it")]
    if record.protocol_hash != card.hash:
        return None, [("protocol.hash", f"differs from the current {card.name} card "
                       f"({card.hash[:19]}): the card changed since; rerun under the "
                       "current card")]
    return card, []


def method_problems(record: Record, card: ProtocolCard | None,
                    budget: str) -> list[Problem]:
    """The record's method card against the installed one: its version, and its hash
    against the card the record's stage runs with (the stage's method_overrides
    applied; without the protocol card those are unknown, so the hash is not compared)."""
    try:
        installed = get_method(record.method_name).card()
    except UnknownNameError as err:
        return [("method.name", f"{err} (install the plugin that provides it)")]
    ran_card = record.method.card  # records before card versions: v1
    ran = 1 if ran_card is None else ran_card.get("version", 1)
    if isinstance(ran, int) and ran < installed.version:
        return [("method.card.version", f"the run used {installed.name} card v{ran}; the "
                 f"installed card is v{installed.version}, which changed "
                 f"{installed.change_since(ran)}: rerun under the current card")]
    if isinstance(ran, int) and ran > installed.version:
        return [("method.card.version", f"the run used {installed.name} card v{ran}, newer "
                 f"than the installed v{installed.version}: submit with the taco-bench "
                 "version that has that card")]
    if card is None:
        return []
    current = plan_budget(card, budget, installed).train.card.hash
    if record.method_hash != current:
        return [("method.hash", f"differs from the installed method's card as the {budget} "
                 f"stage runs it ({current[:19]}): rerun with the current card")]
    return []


def version_problems(record: Record, pins: dict[str, str]) -> list[Problem]:
    problems = []
    for package, version in pins.items():
        ran = record.versions.get(package)
        if ran != version:
            used = "no recorded version" if ran is None else ran
            problems.append((f"versions.{package}", f"the run used {used}, the benchmark "
                             f"pins {version}; rerun with {package}=={version}"))
    return problems


def admission_problems(record: Record, pins: dict[str, str], budget: str
                       ) -> tuple[ProtocolCard | None, list[Problem]]:
    """(the record's current protocol card, or None; every problem of the checks above),
    the record held against its protocol's ``budget``."""
    problems: list[Problem] = []
    if record.overridden:
        changed = ", ".join(f"{key}={value}" for key, value in record.overrides.items())
        problems.append(("overridden", f"the run changed card values ({changed or 'by --set'}); "
                         "rerun without --set so that it is comparable"))
    card, found = protocol_problems(record)
    problems += found + method_problems(record, card, budget) + version_problems(record, pins)
    if card is not None:  # the arithmetic is against the card's budget
        problems += record_problems(record, card, budget)
    return card, problems


def seed_shortfall(protocol: str, seeds: list[int]) -> str | None:
    """Why ``seeds`` of one (protocol, method) are too few for the protocol, or None
    (None too for a protocol without a card: its records are refused on their own)."""
    try:
        needed = load_protocol(protocol).seeds
    except UnknownNameError:
        return None
    if len(seeds) >= needed:
        return None
    return (f"{len(seeds)} seed(s) ({', '.join(map(str, sorted(seeds)))}), the protocol needs "
            f"{needed}; run the others with --seeds 0-{needed - 1}")
