"""Method cards (``baselines/*.toml``): a method's hyper-parameters, each with its source.

A reference card is the one place a reference method's values are stated. Its
``[config]`` table is validated against the method's ``Config`` dataclass (so it can
only name hyper-parameters the method has) and must state every one of them; the
only fields it may leave out are optional ones whose default is "none" (TOML has no
null), and those too are cited. ``[sources]`` says where each value comes from, in a
form a test checks (:data:`SOURCE_FORMS`); ``[[differences]]`` lists every known way
ours departs from the code or paper it follows, with the reason; ``version`` counts
the changes that alter results, each said in ``[[changes]]``. ``docs/FIDELITY.md``
is generated from these tables (:mod:`taco_bench.methods.fidelity`).

Plugins need no file: their ``Config`` defaults are their card (version 1).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taco_bench.cards.files import card_dir, read_toml
from taco_bench.cards.schema import CardError, build, content_hash, param, replace, to_plain

# Where a value comes from, as the first word of its [sources] entry says:
#   paper <paper> <where>    a paper's table or text ("paper TaCo tab:general_hyperparameter")
#   code <owner>/<repo> <path>[:<lines>] [note]    the official code, at a file (and lines)
#   ours <reason>            our own choice where neither paper nor code decides it
SOURCE_FORMS = {
    "paper": re.compile(r"^paper \S+ \S.*$"),
    "code": re.compile(r"^code [\w.-]+/[\w.-]+ [\w./-]+(:\d+(-\d+)?(,\d+(-\d+)?)*)?( .+)?$"),
    "ours": re.compile(r"^ours \S.*$"),
}


def source_problem(text: str) -> str | None:
    """Why ``text`` is not a [sources] entry, or None when it is one."""
    form = SOURCE_FORMS.get(text.split(" ", 1)[0])
    if form is None:
        return ("must start with 'paper', 'code' or 'ours' (see SOURCE_FORMS in "
                "taco_bench/cards/methods.py)")
    if not form.match(text):
        return {"paper": "write 'paper <paper> <where>', e.g. 'paper TaCo tab:MT10'",
                "code": "write 'code <owner>/<repo> <path>[:<lines>] [note]'",
                "ours": "write 'ours <reason>'"}[text.split(" ", 1)[0]]
    return None


@dataclass(frozen=True, kw_only=True)
class Difference:
    what: str = param(help="how ours differs from the code or paper the card follows")
    why: str = param(help="the reason we differ")
    cosmetic: bool = param(False, help="true where the difference cannot change a result")


@dataclass(frozen=True, kw_only=True)
class CardChange:
    version: int = param(help="the card version this change made")
    what: str = param(help="what changed in the results' terms, and why")


@dataclass(frozen=True, kw_only=True)
class _CardHeader:
    name: str = param(help="method name (the file's stem)")
    version: int = param(help="bumped whenever a change would alter results; say it in [[changes]]")
    description: str = param(help="what the method is")
    paper_name: str = param("", help="the method's name in the paper's tables")
    follows: str = param("", help="the papers and official code the card follows")
    # each method's own hyper-parameters: open here, built into its config class
    config: Mapping[str, Any] = param(help="hyper-parameters, checked against the method")
    sources: Mapping[str, str] = param(help="config key -> where its value comes from")
    differences: tuple[Difference, ...] = param((), help="known departures, with reasons")
    changes: tuple[CardChange, ...] = param((), help="what each version after 1 changed")

    def validate(self, source: str) -> None:
        if self.version < 1:
            raise CardError(source, "version", "must be at least 1")
        said = sorted(change.version for change in self.changes)
        if said != list(range(2, self.version + 1)):
            raise CardError(source, "changes", f"must say what each version from 2 to "
                            f"{self.version} changed, one [[changes]] entry each (has "
                            f"{said or 'none'})")
        for key, text in self.sources.items():
            problem = source_problem(text)
            if problem:
                raise CardError(source, f"sources.{key}", problem)


@dataclass(frozen=True)
class MethodCard:
    name: str
    description: str
    paper_name: str
    config: Any  # an instance of the method's Config dataclass
    source: str  # the file it came from, or the plugin's class
    target: str = ""  # "module:Class" of the method it configures (set by the registry)
    version: int = 1
    follows: str = ""
    sources: Mapping[str, str] = dataclasses.field(default_factory=dict)
    differences: tuple[Difference, ...] = ()
    changes: tuple[CardChange, ...] = ()

    @property
    def hash(self) -> str:
        return content_hash(self.as_dict())

    def as_dict(self) -> dict[str, Any]:  # the card's plain form (its config is open)
        """What the results depend on (and the hash covers): not the citations."""
        return {
            "name": self.name,
            "version": self.version,
            "description": self.description,
            "paper_name": self.paper_name,
            "config": to_plain(self.config),
        }

    def change_since(self, version: int) -> str:
        """What the versions after ``version`` changed, in one line."""
        return "; ".join(f"v{c.version}: {c.what}" for c in sorted(
            self.changes, key=lambda c: c.version) if c.version > version)

    def with_config(self, changes: Mapping[str, Any], source: str) -> MethodCard:  # --set's
        """The card with some hyper-parameters replaced, validated like the file."""
        config = replace(self.config, changes, source)
        return dataclasses.replace(self, config=config)


def _check_complete(config_cls: type, header: _CardHeader, path: Path) -> None:
    """Every field of the method stated (or, if its default is none, cited) and cited."""
    for field in dataclasses.fields(config_cls):
        optional = field.default is None
        if field.name not in header.config and not optional:
            raise CardError(path, f"config.{field.name}", "missing: a reference card states "
                            "every value of its method (the Config's default is not a source)")
        if field.name not in header.sources:
            raise CardError(path, f"sources.{field.name}", "missing: say where the value "
                            "comes from ('paper ...', 'code ...' or 'ours ...')")
    known = {field.name for field in dataclasses.fields(config_cls)}
    for key in header.sources:
        if key not in known:
            raise CardError(path, f"sources.{key}", "names no hyper-parameter of the method")


def _card_header(name: str, root: Path | None) -> tuple[Path, _CardHeader]:
    path = card_dir("baselines", root) / f"{name}.toml"
    if not path.is_file():
        raise CardError(path, "", f"reference method '{name}' has no card; "
                        f"add baselines/{name}.toml")
    header = build(_CardHeader, read_toml(path), path)
    if header.name != name:
        raise CardError(path, "name", f"must equal the file's stem '{name}'")
    return path, header


def method_description(name: str, root: Path | None = None) -> str:
    """Reference method ``name``'s one-line description, read from its card without the
    method's class (so ``evaluate --list`` does not import torch)."""
    return _card_header(name, root)[1].description


def load_method_card(name: str, config_cls: type, root: Path | None = None,
                     target: str = "") -> MethodCard:
    """The card of reference method ``name``, its config built as ``config_cls``."""
    path, header = _card_header(name, root)
    config = build(config_cls, header.config, path, prefix="config")
    _check_complete(config_cls, header, path)
    return MethodCard(header.name, header.description, header.paper_name, config, str(path),
                      target, header.version, header.follows, header.sources,
                      header.differences, header.changes)


def plugin_card(name: str, description: str, config_cls: type, origin: str) -> MethodCard:
    return MethodCard(name, description, "", config_cls(), origin, origin)
