"""What every run records about where it came from: versions, commit, device."""

from __future__ import annotations

import subprocess
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is heavy: a record's reader (records/types.py) needs PINNED only
    import torch

PINNED = ("taco-bench", "torch", "metaworld", "mujoco", "gymnasium", "numpy")
_PACKAGE_DIR = Path(__file__).resolve().parent


def package_versions() -> dict[str, str | None]:
    found: dict[str, str | None] = {}
    for name in PINNED:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def git_state() -> dict[str, object]:
    """The checkout's commit and whether it had uncommitted changes (None if not a repo)."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=_PACKAGE_DIR, capture_output=True,
                                  text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status)}


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        import torch

        return f"cuda:{torch.cuda.get_device_name(device)}"
    return "cpu"
