"""The method registry: reference methods and plugins, looked up by name.

Plugins register a class in the ``taco_bench.methods`` entry-point group; a
plugin's name is namespaced by its top-level package (``mypkg:mymethod``) so it
can never shadow a reference method. A plugin that fails to import is skipped
with a warning naming it, and ``TACO_BENCH_NO_PLUGINS=1`` turns plugins off.

A class written against the 0.1 contract (duck-typed: every required member, no
``Method`` base) is still accepted in 0.2.x, with ``Method``'s defaults for the
optional members and one :class:`MethodContractDeprecation` warning saying what to
change; from :data:`DUCK_TYPED_REFUSED_FROM` on it is refused (CHANGELOG.md).
"""

from __future__ import annotations

import functools
import importlib
import os
import re
import sys
import warnings
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import TYPE_CHECKING

from taco_bench.cards.files import UnknownNameError
from taco_bench.cards.methods import (
    MethodCard,
    load_method_card,
    method_description,
    plugin_card,
)
from taco_bench.cards.protocols import ProtocolCard

if TYPE_CHECKING:
    # The contract (methods/base.py) imports torch: loaded when a method class is, so
    # that naming, listing and refusing methods (the CLIs' --help, --list) does not.
    from taco_bench.methods.base import Method

ENTRY_POINT_GROUP = "taco_bench.methods"

# name -> "module:Class"; resolved lazily so `--list` does not import torch models.
REFERENCE_METHODS: dict[str, str] = {
    "random": "taco_bench.methods.random_agent:RandomMethod",
    "sac": "taco_bench.methods.sac_scratch:SACScratch",
    "mtsac": "taco_bench.methods.mtsac:MTSAC",
    "mhsac": "taco_bench.methods.mhsac:MultiHeadSAC",
    "paco": "taco_bench.methods.paco:PaCo",
    "taco": "taco_bench.methods.taco:TaCo",
    "taco-online": "taco_bench.methods.taco:TaCoOnline",
    "anil": "taco_bench.methods.anil:ANIL",
    "film": "taco_bench.methods.film:FiLMSAC",
    "pcgrad": "taco_bench.methods.pcgrad:PCGrad",
    "soft-module": "taco_bench.methods.soft_module:SoftModule",
    "care": "taco_bench.methods.care:CARE",
    "moore": "taco_bench.methods.moore:MOORE",
}
# The protocol kinds each reference method runs, as its class declares them
# (``protocol_kinds``), repeated here so that `evaluate --list` answers without importing
# the classes and torch with them; tests/test_cli_startup.py checks that the two agree.
REFERENCE_KINDS: dict[str, frozenset[str]] = {
    "random": frozenset({"mtrl", "transfer"}), "sac": frozenset({"transfer"}),
    "mtsac": frozenset({"mtrl"}), "mhsac": frozenset({"mtrl"}),
    "paco": frozenset({"mtrl", "transfer"}), "taco": frozenset({"mtrl", "transfer"}),
    "taco-online": frozenset({"mtrl", "transfer"}), "anil": frozenset({"transfer"}),
    "film": frozenset({"mtrl"}), "pcgrad": frozenset({"mtrl"}),
    "soft-module": frozenset({"mtrl"}), "care": frozenset({"mtrl"}),
    "moore": frozenset({"mtrl"}),
}


class MethodContractError(TypeError):
    """A method class lacks a member of the contract, or has one of the wrong kind."""


class PluginWarning(UserWarning):
    """A method plugin could not be loaded; it is skipped."""


class MethodContractDeprecation(DeprecationWarning):
    """A method class meets the contract by duck typing, which a later version refuses."""


# The 0.1 contract was duck-typed; 0.2.0 made Method the base every method subclasses,
# and accepts a duck-typed class for one minor version (tests/test_release.py fails
# once the package reaches this version with the adapter still here).
DUCK_TYPED_REFUSED_FROM = "0.3.0"
# Python hides a DeprecationWarning not raised in __main__, so a plugin's author running
# `python -m taco_bench.evaluate` would never see this one: shown once, unless the user
# set warning filters of their own (-W, PYTHONWARNINGS).
if not sys.warnoptions:
    warnings.filterwarnings("default", category=MethodContractDeprecation)


@dataclass(frozen=True)
class MethodEntry:
    name: str
    target: str  # "module:Class"
    distribution: str  # "taco-bench" for reference methods, else the plugin's distribution

    @property
    def is_plugin(self) -> bool:
        return self.distribution != "taco-bench"

    def load(self) -> type[Method]:
        return load_method_class(self.name, self.target)

    def protocol_kinds(self) -> frozenset[str]:
        """The kinds of protocol it runs; a reference method's without importing it."""
        if self.is_plugin:
            return self.load().protocol_kinds
        return REFERENCE_KINDS[self.name]

    def description(self) -> str:
        """Its one-line description; a reference method's from its card alone."""
        return self.card().description if self.is_plugin else method_description(self.name)

    def card(self) -> MethodCard:
        cls = self.load()
        if self.is_plugin:
            description = (cls.__doc__ or "").strip().splitlines()[0:1]
            return plugin_card(self.name, " ".join(description), cls.Config, self.target)
        return load_method_card(self.name, cls.Config, target=self.target)


def load_method_class(name: str, target: str) -> type[Method]:
    """The class at ``target`` ("module:Class"), checked against the method contract."""
    from taco_bench.methods.base import Method, contract_problems

    module_name, _, attr = target.partition(":")
    cls = original = getattr(importlib.import_module(module_name), attr)
    if isinstance(original, type) and not issubclass(original, Method):
        cls = _adopt_duck_typed(name, target, original)
    problems = contract_problems(cls)
    if not problems and cls.name != name:
        problems = [f"its name is '{cls.name}' but it is registered as '{name}' (records and "
                    "the leaderboard name a method by its registered name)"]
    if problems and cls is not original and hasattr(original, "start_transfer"):
        problems.append("the 0.1 contract's start_transfer(source_state, mode) is now the "
                        "classmethod from_source(config, spec, source, device, seed)")
    if problems:
        raise MethodContractError(
            f"method '{name}' ({target}) does not meet the method contract: "
            + "; ".join(problems)
            + " (the contract: taco_bench/methods/base.py and SUBMITTING.md)")
    if cls is not original and original not in _WARNED:
        _WARNED.add(original)
        warnings.warn(
            f"method '{name}' ({target}): {original.__name__} does not subclass "
            "taco_bench.methods.base.Method, as the method contract asks since taco-bench "
            "0.2.0; it runs with Method's defaults for the optional hooks it lacks, and "
            f"taco-bench {DUCK_TYPED_REFUSED_FROM} will refuse it. To change: 'from "
            f"taco_bench.methods.base import Method' and 'class {original.__name__}(Method):' "
            "(CHANGELOG.md, 0.2.0)",
            MethodContractDeprecation, stacklevel=2)
    return cls


def duck_typed_missing(cls: type) -> list[str]:
    """The required members of the contract that a class not subclassing Method lacks."""
    from taco_bench.methods.base import CONTRACT

    missing = []
    for member in CONTRACT:
        if not member.required or member.kind == "attribute":  # set by __init__: unseen here
            continue
        if member.name == "__init__":
            if cls.__init__ is object.__init__:
                missing.append("__init__(config, spec, device, seed)")
        elif not hasattr(cls, member.name):
            missing.append(f"{member.name}()" if member.kind in ("method", "classmethod")
                           else member.name)
    return missing


# duck-typed class -> its Method subclass, and the classes warned of (once a process)
_ADOPTED: dict[type, type[Method]] = {}
_WARNED: set[type] = set()


def _adopt_duck_typed(name: str, target: str, cls: type) -> type[Method]:
    """A Method subclass of a class written against the 0.1 (duck-typed) contract.

    Its own members come first in the MRO, ``Method`` supplies the defaults of the
    optional hooks the 0.1 contract did not have (policy_state, compile_update, ...).
    A class lacking a required member is refused with the members it lacks.
    """
    if cls in _ADOPTED:
        return _ADOPTED[cls]
    missing = duck_typed_missing(cls)
    if missing:
        raise MethodContractError(
            f"method '{name}' ({target}) does not meet the method contract: {cls.__name__} "
            f"does not subclass taco_bench.methods.base.Method and lacks {', '.join(missing)} "
            "(the contract: taco_bench/methods/base.py and SUBMITTING.md)")
    from taco_bench.methods.base import Method

    try:
        adopted = type(Method)(cls.__name__, (cls, _duck_typed_base()), {
            "__doc__": cls.__doc__, "__module__": cls.__module__,
            "__qualname__": cls.__qualname__})
    except TypeError as err:  # a metaclass or layout that cannot sit beside Method's
        raise MethodContractError(
            f"method '{name}' ({target}): {cls.__name__} does not subclass "
            f"taco_bench.methods.base.Method and cannot be adapted to it ({err}); "
            "subclass Method") from None
    _ADOPTED[cls] = adopted
    return adopted


@functools.cache
def _duck_typed_base() -> type[Method]:
    """The class between an adopted duck-typed class and Method (made once, with the
    contract's import)."""
    from taco_bench.methods.base import Method

    class _DuckTypedBase(Method):
        """Its __init__ owes Method nothing (a duck-typed class never called
        Method.__init__), so a bare super().__init__() in it stays harmless."""

        def __init__(self, *args: object, **kwargs: object) -> None:
            pass

    return _DuckTypedBase


# A method's name becomes a folder name (run folders, results/, policies): letters,
# digits, '_', '.', '-', not starting with a '.', and a plugin's one ':' namespace.
SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*(:[A-Za-z0-9][A-Za-z0-9_.-]*)?$")


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot name a method, or None."""
    if SAFE_NAME.match(name) and ".." not in name:
        return None
    return (f"'{name}' is not a safe method name (it becomes a folder name): letters, "
            "digits, '_', '.' and '-', as 'package:method'")


def plugins_enabled() -> bool:
    return os.environ.get("TACO_BENCH_NO_PLUGINS", "") in ("", "0")


def _plugin_entries() -> dict[str, MethodEntry]:
    found: dict[str, MethodEntry] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        namespace = ep.value.split(":")[0].split(".")[0]
        name = ep.name if ":" in ep.name else f"{namespace}:{ep.name}"
        dist = ep.dist.name if ep.dist is not None else namespace
        entry = MethodEntry(name, ep.value, dist)
        try:
            if problem := name_problem(name):
                raise MethodContractError(problem)
            entry.load()
        except Exception as err:
            warnings.warn(
                f"method plugin '{name}' (entry point {ep.value!r} of {dist}) failed to "
                f"load and is skipped: {type(err).__name__}: {err}",
                PluginWarning,
                stacklevel=2,
            )
            continue
        found[name] = entry
    return found


def available_methods() -> dict[str, MethodEntry]:
    methods = {
        name: MethodEntry(name, target, "taco-bench") for name, target in REFERENCE_METHODS.items()
    }
    if plugins_enabled():
        methods.update(_plugin_entries())
    return methods


def get_method(name: str) -> MethodEntry:
    methods = available_methods()
    if name not in methods:
        raise UnknownNameError("method", name, sorted(methods))
    return methods[name]


def check_fit(method_cls: type, protocol: ProtocolCard) -> str | None:
    """Why the method cannot run this protocol, or None if it can."""
    if protocol.kind not in method_cls.protocol_kinds:
        return (f"method '{method_cls.name}' runs {'/'.join(sorted(method_cls.protocol_kinds))} "
                f"protocols, and '{protocol.name}' is a {protocol.kind} protocol")
    modes = method_cls.transfer_modes
    if protocol.kind == "transfer" and protocol.transfer_mode not in modes:
        return (f"method '{method_cls.name}' has no '{protocol.transfer_mode}' transfer "
                f"(it supports: {', '.join(sorted(modes))})")
    return None
