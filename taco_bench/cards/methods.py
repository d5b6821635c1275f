"""Method cards (``baselines/*.toml``): a method's hyper-parameters, as the paper gives them.

The ``[config]`` table is validated against the method's own ``Config`` dataclass,
so a card can only name hyper-parameters the method really has. Plugins need no
file: their ``Config`` defaults are their card.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taco_bench.cards.files import card_dir, card_names, read_toml
from taco_bench.cards.schema import CardError, build, content_hash, param, replace, to_plain


@dataclass(frozen=True, kw_only=True)
class _CardHeader:
    name: str = param(help="method name (the file's stem)")
    description: str = param(help="what the method is")
    config: Mapping[str, Any] = param(help="hyper-parameters, checked against the method")
    paper_name: str = param("", help="the method's name in the paper's tables")


@dataclass(frozen=True)
class MethodCard:
    name: str
    description: str
    paper_name: str
    config: Any  # an instance of the method's Config dataclass
    source: str  # the file it came from, or the plugin's class
    target: str = ""  # "module:Class" of the method it configures (set by the registry)

    @property
    def hash(self) -> str:
        return content_hash(self.as_dict())

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "description": self.description,
            "paper_name": self.paper_name,
            "config": to_plain(self.config),
        }

    def with_config(self, changes: Mapping[str, Any], source: str) -> MethodCard:
        """The card with some hyper-parameters replaced, validated like the file."""
        config = replace(self.config, changes, source)
        return dataclasses.replace(self, config=config)


def reference_card_names(root: Path | None = None) -> list[str]:
    return card_names("baselines", root)


def load_method_card(name: str, config_cls: type, root: Path | None = None,
                     target: str = "") -> MethodCard:
    """The card of reference method ``name``, its config built as ``config_cls``."""
    path = card_dir("baselines", root) / f"{name}.toml"
    if not path.is_file():
        raise CardError(path, "", f"reference method '{name}' has no card; "
                        f"add baselines/{name}.toml")
    header = build(_CardHeader, read_toml(path), path)
    if header.name != name:
        raise CardError(path, "name", f"must equal the file's stem '{name}'")
    config = build(config_cls, header.config, path, prefix="config")
    return MethodCard(header.name, header.description, header.paper_name, config, str(path),
                      target)


def plugin_card(name: str, description: str, config_cls: type, origin: str) -> MethodCard:
    return MethodCard(name, description, "", config_cls(), origin, origin)
