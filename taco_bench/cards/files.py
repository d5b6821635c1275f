"""Where the card folders live and how a card file is read.

In a checkout the cards are the top-level ``envs/``, ``protocols/`` and
``baselines/`` folders; in an installed wheel hatch copies them to
``taco_bench/_cards/``. ``TACO_BENCH_CARDS`` points at another root (tests use it
for deliberately broken cards).
"""

from __future__ import annotations

import difflib
import os
import sys
from pathlib import Path
from typing import Any

from taco_bench.cards.schema import CardError
from taco_bench.store.reading import CARD_LIMIT, InputFileError, read_text_limited

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

CARD_KINDS = ("envs", "protocols", "baselines")
_PACKAGE_DIR = Path(__file__).resolve().parent.parent


def cards_root() -> Path:
    override = os.environ.get("TACO_BENCH_CARDS")
    if override:
        if not Path(override).is_dir():  # else every card it should hold is "unknown"
            state = "is not a folder" if Path(override).exists() else "does not exist"
            raise CardError(override, "", f"{state}, and TACO_BENCH_CARDS names it as the "
                            "folder of the cards: point TACO_BENCH_CARDS at a folder holding "
                            "envs/, protocols/ and baselines/, or unset it to use the cards "
                            "taco-bench ships")
        return Path(override)
    packaged = _PACKAGE_DIR / "_cards"
    if packaged.is_dir():
        return packaged
    checkout = _PACKAGE_DIR.parent
    if (checkout / "protocols").is_dir():
        return checkout
    raise FileNotFoundError(
        f"no card folders found next to {_PACKAGE_DIR}: reinstall taco-bench "
        "(the wheel ships them) or set TACO_BENCH_CARDS to a folder holding "
        "envs/, protocols/ and baselines/"
    )


def card_dir(kind: str, root: Path | None = None) -> Path:
    assert kind in CARD_KINDS, kind
    return (root or cards_root()) / kind


def card_names(kind: str, root: Path | None = None) -> list[str]:
    folder = card_dir(kind, root)
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def read_toml(path: Path) -> dict[str, Any]:  # a table as read: a schema builds it
    """A card file's table: a regular UTF-8 file of at most CARD_LIMIT bytes, valid TOML."""
    try:
        return tomllib.loads(read_text_limited(path, CARD_LIMIT, "card"))
    except InputFileError as err:
        raise CardError(path, "", err.reason) from None
    except tomllib.TOMLDecodeError as err:
        raise CardError(path, "", f"not valid TOML ({err})") from err
    except RecursionError:  # tomllib recurses into nested arrays and inline tables
        raise CardError(path, "", "nests deeper than Python can read: a card is a few "
                        "flat tables") from None


def unknown_name_message(what: str, name: str, valid: list[str]) -> str:
    """'unknown protocol 'trasnfer'; did you mean 'transfer'? valid: ...'."""
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return f"unknown {what} '{name}'{hint} Valid {what}s: {', '.join(valid)}"


class UnknownNameError(KeyError):
    """An unknown method, protocol or task set; the message lists the valid names."""

    def __init__(self, what: str, name: str, valid: list[str]):
        self.what, self.name, self.valid = what, name, valid
        super().__init__(unknown_name_message(what, name, valid))

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]
