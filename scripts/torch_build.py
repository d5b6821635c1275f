"""Which build of torch this machine installs, said in one line: one rule for the README's
command 1 (``python scripts/torch_build.py --install`` in its venv) and for every nox
session (the noxfile asks :func:`choose`), so that both get the same torch: the release
uv.lock pins (the reference runs'), in the build this machine can use.

PyPI's Linux wheels of torch are CUDA builds of several GB. On a machine without an
NVIDIA GPU the CPU build does the same work in a tenth of the disk, so, in this order:

1. ``TACO_BENCH_TORCH`` set: that requirement, as given (e.g. ``torch==2.13.0``).
2. An NVIDIA GPU (``nvidia-smi`` or the driver's ``/proc/driver/nvidia``): torch from the
   package index as configured (PyPI: a CUDA build).
3. No GPU, and a CPU wheel of torch for this Python in pip's find-links (a machine image
   may keep one): that wheel.
4. No GPU, and PyTorch's CPU index answers within a few seconds: torch from it.
5. Otherwise torch from the package index as configured, which on Linux is a CUDA build:
   the line says so, and why no CPU build could be had.

Standard library only: it runs before anything is installed.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

CPU_INDEX = "https://download.pytorch.org/whl/cpu"
PROBE_SECONDS = 3.0
LOCK = Path(__file__).resolve().parents[1] / "uv.lock"


def locked_version(package: str, lock: Path = LOCK) -> str | None:
    """The version uv.lock pins for ``package`` (its first entry), or None without a lock."""
    try:
        text = lock.read_text()
    except OSError:
        return None
    found = re.search(rf'^\[\[package\]\]\nname = "{re.escape(package)}"\nversion = "([^"]+)"',
                      text, re.M)
    return found.group(1) if found else None


@dataclass(frozen=True)
class TorchBuild:
    """What to ask the installer for, and why, in words."""

    requirement: list[str]  # arguments for `pip install` / `uv pip install`
    build: str  # "cpu", "cuda" or "as named"
    why: str

    def line(self) -> str:
        return f"torch: {' '.join(self.requirement)} ({self.build} build: {self.why})"


def has_nvidia_gpu() -> bool:
    return Path("/proc/driver/nvidia/version").exists() or shutil.which("nvidia-smi") is not None


def pip_setting(name: str) -> list[str]:
    """A pip setting (``find-links``, ``extra-index-url``, ...): its environment variable,
    else pip's configuration files; whitespace-separated values as a list."""
    env = os.environ.get("PIP_" + name.upper().replace("-", "_"))
    if env:
        return env.split()
    try:
        done = subprocess.run([sys.executable, "-m", "pip", "config", "get", f"global.{name}"],
                              capture_output=True, text=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return []
    return done.stdout.split() if done.returncode == 0 else []


def local_cpu_wheel(find_links: list[str], release: str | None = None) -> str | None:
    """The newest CPU wheel of torch for this Python in the find-links folders (of
    ``release`` where one is given), as a pinned requirement (``torch==2.13.0+cpu``), or
    None."""
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    pattern = re.compile(rf"torch-([0-9][^-]*\+cpu)-{tag}-{tag}-.*\.whl$")
    found = []
    for link in find_links:
        folder = Path(urlparse(link).path if link.startswith("file:") else link)
        if folder.is_dir():
            found += [m.group(1) for p in folder.iterdir() if (m := pattern.match(p.name))
                      and release in (None, m.group(1).split("+")[0])]
    if not found:
        return None
    newest = max(found, key=lambda v: [int(x) for x in re.findall(r"\d+", v.split("+")[0])])
    return f"torch=={newest}"


def cpu_index_answers(url: str = CPU_INDEX, seconds: float = PROBE_SECONDS) -> bool:
    """Whether PyTorch's CPU index takes a TCP connection (no download: a connect only)."""
    host = urlparse(url).hostname or ""
    try:
        with socket.create_connection((host, 443), timeout=seconds):
            return True
    except OSError:
        return False


def choose() -> TorchBuild:
    named = os.environ.get("TACO_BENCH_TORCH")
    if named:
        return TorchBuild(named.split(), "as named", "TACO_BENCH_TORCH")
    release = locked_version("torch")
    torch = f"torch=={release}" if release else "torch"
    if has_nvidia_gpu():
        return TorchBuild([torch], "cuda", "an NVIDIA GPU is here")
    wheel = local_cpu_wheel(pip_setting("find-links"), release)
    if wheel:
        return TorchBuild([wheel], "cpu", "no NVIDIA GPU; a CPU wheel in pip's find-links")
    if cpu_index_answers():
        return TorchBuild([torch, "--index-url", CPU_INDEX], "cpu",
                          "no NVIDIA GPU; PyTorch's CPU index")
    return TorchBuild([torch], "cuda", "no NVIDIA GPU, but no CPU build to be had: PyTorch's "
                      "CPU index does not answer and pip's find-links hold no CPU wheel of "
                      f"torch {release or ''}, so the package index's build, several GB")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python scripts/torch_build.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--install", action="store_true",
                        help="install it into this Python with pip (else: only say which)")
    args = parser.parse_args(argv)
    build = choose()
    print(build.line(), flush=True)
    if not args.install:
        return 0
    return subprocess.run([sys.executable, "-m", "pip", "install", "--quiet",
                           *build.requirement], check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
