"""The versions a record's numbers depend on, held against the ones uv.lock pins.

Two runs are comparable only on one simulator and one set of numerical kernels: a record
made under another torch, MuJoCo, Meta-World, numpy or gymnasium than the lock's (the
versions the reference runs and CI use) is still shown, with a mark that names the
versions that differ, as a reported row under another protocol is marked.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from taco_bench.records.types import Record

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

# the packages whose version changes a run's numbers (the simulator, its tasks, the kernels)
NUMERIC_PACKAGES = ("torch", "mujoco", "metaworld", "numpy", "gymnasium")
LOCK = Path(__file__).resolve().parents[2] / "uv.lock"


@functools.cache
def locked_versions(lock: Path = LOCK) -> dict[str, frozenset[str]]:
    """Each numeric package's versions in the lock (numpy has one per Python range); empty
    where the package runs without its repository's lock (an installed wheel)."""
    try:
        packages = tomllib.loads(lock.read_text()).get("package", [])
    except FileNotFoundError:
        return {}
    found: dict[str, set[str]] = {}
    for package in packages:
        if package.get("name") in NUMERIC_PACKAGES:
            found.setdefault(package["name"], set()).add(str(package["version"]))
    return {name: frozenset(versions) for name, versions in found.items()}


def version_differences(versions: Mapping[str, str],
                        locked: Mapping[str, frozenset[str]]) -> list[str]:
    """'torch 2.14.1 (lock: 2.13.0)' for each numeric package a record ran under another
    version of than the lock's. A build label (``2.13.0+cpu``) is the same release."""
    differences = []
    for package in NUMERIC_PACKAGES:
        if package not in locked:
            continue
        ran = versions.get(package)
        if ran is None or ran.split("+")[0] not in locked[package]:
            differences.append(f"{package} {ran or 'unrecorded'} "
                               f"(lock: {', '.join(sorted(locked[package]))})")
    return differences


def version_mark(records: Iterable[Record],
                 locked: Mapping[str, frozenset[str]] | None = None) -> str:
    """The mark a row's cell carries when any of its records ran off the lock ('' if none)."""
    locked = locked_versions() if locked is None else locked
    differences = sorted({difference for record in records for difference in
                          version_differences(record.versions, locked)})
    return f" **≠ lock:** {'; '.join(differences)}" if differences else ""
