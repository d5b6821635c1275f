"""Typed, validated loading of TOML cards into frozen dataclasses.

A card is a small TOML file; its schema is a frozen dataclass whose fields carry
their help text in ``metadata["help"]`` (one source for defaults, CLI help and
docs). :func:`build` walks the dataclass' type hints and checks every value, so a
wrong type, a missing field or an unknown key fails with the file, the field path
and the reason, instead of surfacing as a confusing error deep inside a run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, Union

MISSING = dataclasses.MISSING

# A table as read (TOML, JSON), open until :func:`build` makes it its type; and a card's
# plain form (:func:`to_plain`) where a record or a header keeps it as its JSON.
Table = Mapping[str, Any]


class CardError(ValueError):
    """A card (or an override of one) is malformed: names the file, field and fix."""

    def __init__(self, source: str | Path, field: str, reason: str):
        self.source = str(source)
        self.field = field
        self.reason = reason
        where = f"{self.source}: {field}" if field else self.source
        super().__init__(f"{where}: {reason}")


@dataclasses.dataclass(frozen=True)
class Vocabulary:
    """How :func:`build` reads values and words what is wrong with them.

    A card is written by hand: an integer field takes 2e7 and a number field 1, both
    converted, and an error says what the field expects in words. A record is written
    by a run and read back to the same bytes: its numbers stay as read, and its errors
    keep the short JSON type names its readers have always been shown."""

    error: type[CardError]
    missing: typing.Callable[[str], str]  # the field's help -> the reason
    mismatch: typing.Callable[[Any, Any], str]  # (type, value) -> the reason
    convert_numbers: bool


def _json_type_name(tp: Any) -> str:
    """A type as the JSON type a record's reader was shown: int, int/float, dict, list."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _json_type_name(typing.get_args(tp)[0])
    if origin in (Union, types.UnionType):
        return "/".join(_json_type_name(a) for a in typing.get_args(tp))
    if tp is float:
        return "int/float"
    if origin is tuple:
        return "list"
    if origin in (dict, Mapping, typing.Mapping) or dataclasses.is_dataclass(tp):
        return "dict"
    if origin is Literal:
        return "str"
    return "NoneType" if tp is type(None) else getattr(tp, "__name__", str(tp))


CARD_WORDS = Vocabulary(
    CardError, lambda help_text: f"missing required field ({help_text})",
    lambda tp, value: f"expected {_type_name(tp)}, got {value!r}", convert_numbers=True)


def record_words(error: type[CardError]) -> Vocabulary:
    """The vocabulary of result records, raising ``error`` (the records' own class)."""
    return Vocabulary(
        error, lambda _help: "missing",
        lambda tp, value: f"expected {_json_type_name(tp)}, got {type(value).__name__}",
        convert_numbers=False)


def param(default: Any = MISSING, *, help: str, factory: Any = MISSING,
          unhashed_default: bool = False, absent_at_default: bool = False,
          absent_when: Callable[[Any], bool] | None = None) -> Any:
    """A dataclass field with its help text (shown in docs/FIDELITY.md and in the card
    errors that name the field).

    ``unhashed_default``: the field is left out of the card's plain form (:func:`to_plain`:
    its hash, the stage a record and a header hold, a run's fingerprint) while it holds
    its default. A field added to a card after records were made under it takes this,
    with the value the code used before as its default: every card that does not set it
    keeps its hash, so those records stay valid; a card that sets another value hashes
    it.

    ``absent_at_default``: the same for a record's field, in a record's words: a key a
    record leaves out while it holds its default (a baseline's own record has no costs
    against itself; a version-1 record, no evidence), so that a record read and written
    again is the same bytes. ``absent_when``: a key a record leaves out when this says so
    of the record's part holding it (a target's costs: whenever it has no SAC-scratch
    result, though a cost is null where it has one and the cost is undefined)."""
    metadata = {"help": help, "unhashed_default": unhashed_default or absent_at_default,
                "absent_when": absent_when}
    if factory is not MISSING:
        return dataclasses.field(default_factory=factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def field_help(cls: type, name: str) -> str:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.metadata.get("help", "")
    raise KeyError(name)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _type_name(typing.get_args(tp)[0])
    if tp is type(None):
        return "nothing"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        return f"a list of {_type_name(typing.get_args(tp)[0])}"
    if origin in (dict, Mapping, typing.Mapping):
        key, value = typing.get_args(tp)
        return f"a table of {_type_name(key)} -> {_type_name(value)}"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _convert(value: Any, tp: Any, source: str, path: str, words: Vocabulary) -> Any:
    """Check ``value`` against type ``tp`` and return it in its frozen form."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *checks = typing.get_args(tp)
        value = _convert(value, base, source, path, words)
        for check in checks:
            check(value, source, path)
        return value
    if origin in (Union, types.UnionType):
        inner = None  # an option the value had the shape of, failing within (say why)
        for option in typing.get_args(tp):
            try:
                return _convert(value, option, source, path, words)
            except CardError as err:
                if inner is None and err.field != path:
                    inner = err
        if inner is not None:
            raise inner
        raise words.error(source, path, words.mismatch(tp, value))
    if tp is type(None):
        if value is None:
            return None
        raise words.error(source, path, words.mismatch(tp, value))
    if origin is Literal:
        if value in typing.get_args(tp):
            return value
        raise words.error(source, path, words.mismatch(tp, value))
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise words.error(source, path, words.mismatch(tp, value))
        (item_type, *_rest) = typing.get_args(tp)
        return tuple(_convert(v, item_type, source, f"{path}[{i}]", words)
                     for i, v in enumerate(value))
    if origin in (dict, Mapping, typing.Mapping) or tp in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise words.error(source, path, words.mismatch(tp, value))
        key_type, value_type = typing.get_args(tp) or (str, Any)
        return types.MappingProxyType(
            {
                _convert(k, key_type, source, f"{path}.{k}", words): _convert(
                    v, value_type, source, f"{path}.{k}", words
                )
                for k, v in value.items()
            }
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise words.error(source, path, words.mismatch(tp, value))
        return build(tp, value, source, prefix=path, words=words)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        # TOML has no integer exponent syntax, so 2e7 arrives as a float: accept
        # floats that are whole numbers, since step counts read best that way.
        if words.convert_numbers and isinstance(value, float) and value.is_integer():
            return int(value)
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value) if words.convert_numbers else value
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"schema type {tp!r} is not supported")
    raise words.error(source, path, words.mismatch(tp, value))


def build(cls: type, data: Table, source: str | Path, prefix: str = "",
          words: Vocabulary = CARD_WORDS) -> Any:
    """Build dataclass ``cls`` from ``data``, validating every field."""
    source = str(source)
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise words.error(source, key,
                          f"unknown key; known keys are {', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        path = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is MISSING and f.default_factory is MISSING:
                raise words.error(source, path, words.missing(f.metadata.get("help", "")))
            continue
        kwargs[name] = _convert(data[name], hints[name], source, path, words)
    try:
        card = cls(**kwargs)
    except CardError:
        raise
    except (TypeError, ValueError) as err:
        raise words.error(source, prefix, str(err)) from err
    check = getattr(card, "validate", None)
    if check is not None:
        try:
            check(source)
        except CardError as err:
            if not prefix:
                raise
            field = f"{prefix}.{err.field}" if err.field else prefix
            raise type(err)(err.source, field, err.reason) from None
    return card


def _left_out(obj: Any, f: dataclasses.Field) -> bool:
    """Whether field ``f`` of ``obj`` is left out of its plain form (see :func:`param`)."""
    value, absent_when = getattr(obj, f.name), f.metadata.get("absent_when")
    if absent_when is not None and absent_when(obj):
        return True
    return f.metadata.get("unhashed_default", False) and value == f.default


def to_plain(obj: Any) -> Any:
    """A JSON-ready copy of a card (tuples to lists, mappings to dicts), without the
    fields that hold their unhashed default (see :func:`param`); :func:`build` gives
    them back their default."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not _left_out(obj, f)}
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj


def content_hash(obj: Any) -> str:
    """SHA-256 of the card's canonical JSON: edits to comments or layout don't change it."""
    canonical = json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


def replace(card: Any, changes: Mapping[str, Any], source: str) -> Any:  # --set's, open
    """A copy of ``card`` with ``changes`` applied and validated like the card itself."""
    data = to_plain(card)
    data.update(changes)
    return build(type(card), data, source)
