"""The architecture page (docs/site/architecture.md) is the code's: each room of
``taco_bench`` imports only the rooms its row of the page's table allows, and every room
has a row. A room is a folder of the package, or a module at its top."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "taco_bench"
PAGE = ROOT / "docs" / "site" / "architecture.md"
FACE = "the package's face"  # the page's words for taco_bench/__init__.py


def room_of(path: Path) -> str:
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else path.stem


def imported_rooms() -> dict[str, set[str]]:
    """Each room's imports of other rooms (at any depth of a function), from the code."""
    found: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        if "_cards" in path.parts:  # the installed copy of the cards, not code
            continue
        room = room_of(path)
        mine = found.setdefault(room, set())
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if parts[0] == "taco_bench":
                    other = parts[1] if len(parts) > 1 else "__init__"
                    if other != room:
                        mine.add(other)
    return found


def allowed_rooms() -> dict[str, set[str]]:
    """The page's table: room -> the rooms it may import."""
    rows = {}
    for line in PAGE.read_text().splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`") and cells[0] != "room":
            room = cells[0].strip("`")
            may = set(re.findall(r"`([a-z_]+)`", cells[2]))
            if FACE in cells[2]:
                may.add("__init__")
            rows[room] = may
    return rows


def test_every_room_has_a_row_and_imports_only_what_its_row_allows():
    allowed, imported = allowed_rooms(), imported_rooms()
    rooms = set(imported) - {"__init__"}
    assert rooms <= set(allowed), f"rooms without a row on the page: {rooms - set(allowed)}"
    assert set(allowed) <= rooms, f"rows for rooms that are gone: {set(allowed) - rooms}"
    outside = {room: sorted(imported[room] - allowed[room]) for room in rooms
               if imported[room] - allowed[room]}
    assert not outside, f"imports the page does not allow (room: rooms): {outside}"


def test_the_page_reads_the_imports_it_checks():
    """The checker sees real imports (it would pass on an empty reading otherwise)."""
    imported = imported_rooms()
    assert {"runner", "loop", "methods"} <= imported["evaluate"]
    assert imported["store"] == set() and "store" in imported["cards"]
