"""Which build of torch this machine installs, said in one line: one rule for the README's
command 1 (``python scripts/torch_build.py --install --project`` in its venv) and for
every nox session (the noxfile asks :func:`choose`), so that both get the same torch: the
release uv.lock pins (the reference runs'), in the build this machine can use.

``--install`` installs it, and ``--project`` then the project (editable) at uv.lock's
versions, with uv where the venv has it (command 1 installs it first): uv hard-links
each package from its cache, which the nox sessions of command 2 link from too, so torch
and the rest sit on disk once for both commands (pip copies them; measured in
docs/EVIDENCE.md). Without uv, pip, and the project unlocked (the line says so).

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


# pip settings uv reads under its own names (uv does not read pip's configuration)
UV_NAMES = (("find-links", "UV_FIND_LINKS", ","), ("index-url", "UV_INDEX_URL", " "),
            ("extra-index-url", "UV_EXTRA_INDEX_URL", " "), ("constraint", "UV_CONSTRAINT", " "))


def hand_pip_settings_to_uv(env: dict[str, str]) -> None:
    """Put pip's settings (find-links, indexes, constraints) into ``env`` as uv's, where
    ``env`` does not set them already, so that uv resolves from the places pip would,
    under the same caps; pip weighs every index alike, which uv does with
    unsafe-best-match."""
    for pip_name, uv_name, joiner in UV_NAMES:
        if uv_name not in env and (values := pip_setting(pip_name)):
            env[uv_name] = joiner.join(values)
    if "UV_EXTRA_INDEX_URL" in env or "UV_INDEX_URL" in env:
        env.setdefault("UV_INDEX_STRATEGY", "unsafe-best-match")


def uv_command() -> list[str] | None:
    """How to run uv: beside this Python (a venv's, pip-installed), else on PATH."""
    beside = shutil.which("uv", path=str(Path(sys.executable).parent))
    found = beside or shutil.which("uv")
    return [found] if found else None


def export_lock(uv: list[str], out: Path, without_torch: bool = False) -> str | None:
    """uv.lock's versions as a constraints file at ``out`` (torch left out where another is
    named); None if it worked, else uv's error."""
    skip = ["--no-emit-package", "torch"] if without_torch else []
    done = subprocess.run([*uv, "export", "--frozen", "--format", "requirements-txt",
                           "--no-hashes", "--no-header", "--no-annotate", "--all-extras",
                           "--all-groups", "--no-emit-project", *skip, "-o", str(out)],
                          cwd=LOCK.parent, capture_output=True, text=True, check=False)
    return None if done.returncode == 0 else done.stderr.strip()


def install(build: TorchBuild, project: bool) -> int:
    """Install ``build``'s torch into this Python, and with ``project`` the project too:
    with uv at the lock's versions where uv is here, else with pip."""
    uv = uv_command()
    if uv is None:
        if project:
            print("install: pip (no uv in this venv: `pip install uv` first for the lock's "
                  "versions and one copy on disk); the project unlocked", flush=True)
        pip = [sys.executable, "-m", "pip", "install", "--quiet"]
        done = subprocess.run([*pip, *build.requirement], check=False)
        if done.returncode or not project:
            return done.returncode
        return subprocess.run([*pip, "-e", str(LOCK.parent)], check=False).returncode
    env = dict(os.environ)
    hand_pip_settings_to_uv(env)
    constraints = Path(sys.prefix) / "uv-lock-constraints.txt"  # in the venv, as nox's
    problem = export_lock(uv, constraints, without_torch=build.build == "as named")
    if problem:
        print(f"install: uv export of uv.lock failed: {problem}", file=sys.stderr)
        return 1
    print(f"install: uv, at uv.lock's versions ({constraints})", flush=True)
    uv_pip = [*uv, "pip", "install", "--quiet", "--python", sys.executable,
              "-c", str(constraints)]
    done = subprocess.run([*uv_pip, *build.requirement], env=env, check=False)
    if done.returncode or not project:
        return done.returncode
    return subprocess.run([*uv_pip, "-e", str(LOCK.parent)], env=env, check=False).returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python scripts/torch_build.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--install", action="store_true",
                        help="install it into this Python (else: only say which)")
    parser.add_argument("--project", action="store_true",
                        help="with --install: then the project, editable, at uv.lock's "
                             "versions (with uv, where this venv has it)")
    args = parser.parse_args(argv)
    if args.project and not args.install:
        parser.error("--project installs the project after torch: give --install too")
    build = choose()
    print(build.line(), flush=True)
    return install(build, args.project) if args.install else 0


if __name__ == "__main__":
    sys.exit(main())
