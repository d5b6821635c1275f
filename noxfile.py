"""Sessions: ``nox -s tests smoke`` is what CI runs (see .ci/run and the README)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import nox

nox.needs_version = ">=2025.2.9"
nox.options.sessions = ["lint", "tests", "smoke", "leaderboard"]
nox.options.error_on_missing_interpreters = True
# uv builds each session's venv from its cache in seconds, where pip unpacks torch and
# the rest anew for each of the four sessions; without uv (install nox[uv] to have it)
# nox falls back to virtualenv and pip, same packages, slower.
nox.options.default_venv_backend = "uv|virtualenv"


# The rule for which torch build to install, shared with the README's command 1
# (scripts/torch_build.py: the CPU build where there is no NVIDIA GPU and one can be had).
sys.path.insert(0, str(Path(__file__).resolve().parent / "scripts"))
import torch_build  # noqa: E402

# uv does not read pip's configuration: the sessions hand pip's settings to uv (as command
# 1's install does), so that both resolve from the same places under the same caps (a
# machine whose pip config names local wheels, extra indexes or constraints gets the same
# torch in both).
torch_build.hand_pip_settings_to_uv(os.environ)

# Bytecode: pip compiles a package's as it installs it, uv only when asked, and asked
# (UV_COMPILE_BYTECODE) it compiled all of torch and its neighbours into every session's
# venv, 40-57 s a session on 2 cores (measured), most of it for modules nothing imports.
# Without it Python writes the .pyc of what is imported, at its first import, unless
# PYTHONDONTWRITEBYTECODE is set, as container images often set it; then every process
# the tests start compiled torch again (`import torch, metaworld` 8-9 s each time
# against 4). So the sessions let Python write bytecode into their own venvs (an empty
# value is unset, for Python): the first import pays once, a few seconds.
SESSION_ENV = {"PYTHONDONTWRITEBYTECODE": ""}

PYPROJECT = nox.project.load_toml("pyproject.toml")
# Which torch the session venvs get: scripts/torch_build.py's rule, said once a session.
TORCH = torch_build.choose()
# Processes the tests and the smoke run use at once: one a core, at most 4 (each holds
# torch, Meta-World and its envs, 1-2 GB).
JOBS = max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                  else os.cpu_count() or 1))


def uv_command() -> list[str]:
    """How to run uv: nox[uv] brings it to nox's own interpreter."""
    found = shutil.which("uv")
    return [found] if found else [sys.executable, "-m", "uv"]


def lock_constraints(session: nox.Session) -> str:
    """uv.lock's versions as a constraints file: every session installs the packages the
    lock pins, the same on every machine (torch left out where TACO_BENCH_TORCH names
    another). The lock itself is checked against pyproject.toml by the lint session."""
    # In the session's folder, not session.create_tmp(): that sets TMPDIR inside the
    # virtualenv for every command after it, and Ray's workers refuse a temp dir there
    # (the tests' Ray sweeps then hung until their timeouts).
    path = Path(session.virtualenv.location) / "uv-lock-constraints.txt"
    problem = torch_build.export_lock(uv_command(), path, TORCH.build == "as named")
    if problem:
        session.error(f"uv export of uv.lock failed: {problem}")
    return str(path)


def install_project(session: nox.Session, *groups: str) -> None:
    session.env.update(SESSION_ENV)
    session.log(TORCH.line())
    locked = ["-c", lock_constraints(session)]
    session.install(*TORCH.requirement, *locked)
    session.install("-e", ".", *locked)
    for group in groups:
        session.install(*nox.project.dependency_groups(PYPROJECT, group), *locked)


@nox.session
def lint(session: nox.Session) -> None:
    """ruff, and uv.lock still what pyproject.toml resolves to (`uv lock --check`)."""
    session.install("ruff")
    session.run("ruff", "check", "taco_bench", "tests", "scripts", "noxfile.py", "examples")
    session.run(*uv_command(), "lock", "--check", external=True)


@nox.session
def tests(session: nox.Session) -> None:
    """The test suite (pytest), benchmarks excluded."""
    install_project(session, "test")
    # One worker a core (pytest-xdist), work-stealing: run one after another, the suite
    # kept one of CI's two cores idle (user time 52% of 2 x wall, measured), as most
    # tests step envs or train on one. `-n 0` in the posargs runs it in one process.
    session.run("pytest", "-n", str(JOBS), "--dist", "worksteal", *session.posargs)


@nox.session
def smoke(session: nox.Session) -> None:
    """Every method through every protocol that fits it, at the smoke budget."""
    install_project(session)
    tmp = session.create_tmp()
    # One pair per core at a time: a pair steps its envs and trains on one core at this
    # size, and runs one after another left the second core of CI's two idle.
    session.run("python", "-m", "taco_bench.smoke", "--out", tmp, "--jobs", str(JOBS),
                *session.posargs)
    # The sweep's planning and execution run in the tests (tests/test_sweep.py: the local
    # engine on this very grid and seeds 0-1, Ray, submitit), not here a second time.


@nox.session
def leaderboard(session: nox.Session) -> None:
    """Fail if leaderboard.md is not exactly what the records in results/ give."""
    install_project(session)
    session.run("python", "-m", "taco_bench.leaderboard", "--check")


@nox.session(default=False)
def bench(session: nox.Session) -> None:
    """Speed figures (env steps/s, update FLOP/s): numbers for notes, not pass/fail."""
    install_project(session, "test")
    session.run("pytest", "-m", "benchmark", "--benchmark-only", "tests/test_benchmarks.py")
    session.run("python", "-m", "taco_bench.bench", *(session.posargs or ["env", "update"]))


@nox.session(default=False)
def build(session: nox.Session) -> None:
    """Release check: the sdist and the wheel (built from the sdist), `twine check`, and
    the wheel alone installed in a fresh venv outside the repository, run from there."""
    import tempfile
    from pathlib import Path

    session.install(*nox.project.dependency_groups(PYPROJECT, "release"))
    dist = Path(session.create_tmp()) / "dist"
    for old in dist.glob("taco_bench-*"):
        old.unlink()
    # build makes the sdist, then the wheel from that sdist (not from the tree), so a file
    # the sdist lacks fails here; uv (build[uv]) makes its isolated build env.
    session.run("python", "-m", "build", "--installer", "uv", "--outdir", str(dist))
    wheels, sdists = list(dist.glob("taco_bench-*.whl")), list(dist.glob("taco_bench-*.tar.gz"))
    if len(wheels) != 1 or len(sdists) != 1:
        session.error(f"expected one wheel and one sdist in {dist}, found "
                      f"{[p.name for p in dist.iterdir()]}")
    session.run("twine", "check", "--strict", str(wheels[0]), str(sdists[0]))

    with tempfile.TemporaryDirectory(prefix="taco-bench-release-") as tmp:
        where = Path(tmp)
        python = where / "venv" / "bin" / "python"
        # the session's Python (uv takes the interpreter that venv was made from)
        session.run("uv", "venv", "--quiet", "--python", str(Path(session.bin) / "python"),
                    str(python.parent.parent))
        # the torch the other sessions install (TORCH; uv finds pip's
        # find-links through UV_FIND_LINKS above), hard-linked from uv's cache, then the
        # wheel alone (no bytecode compiled up front: see SESSION_ENV)
        session.env.update(SESSION_ENV)
        session.run("uv", "pip", "install", "--quiet", "--python", str(python),
                    *TORCH.requirement)
        session.run("uv", "pip", "install", "--quiet", "--python", str(python),
                    str(wheels[0]))
        # nothing of the checkout may leak in: no cards override, no PYTHONPATH, and a
        # working directory outside the repository
        env = {"TACO_BENCH_CARDS": None, "PYTHONPATH": None, "VIRTUAL_ENV": None}
        with session.chdir(where):
            session.run(str(python), "-c", (
                "import pathlib, sys, torch, taco_bench; from taco_bench.cards.files import "
                "cards_root; here = pathlib.Path(taco_bench.__file__).resolve(); "
                f"venv = pathlib.Path({str(python.parent.parent)!r}).resolve(); "
                "ok = here.is_relative_to(venv) and cards_root().name == '_cards'; "
                "print('taco_bench', taco_bench.__version__, 'from', here.parent, 'cards', "
                "cards_root(), 'torch', torch.__version__); "
                "sys.exit(0 if ok else 'not the installed wheel')"),
                env=env, external=True)
            session.run(str(python), "-m", "taco_bench.evaluate", "--list",
                        env=env, external=True)
            out = where / "runs"
            session.run(str(python), "-m", "taco_bench.evaluate", "--method", "random",
                        "--protocol", "mtrl", "--budget", "smoke", "--vector-mode", "sync",
                        "--out", str(out), env=env, external=True)
            records = list(out.rglob("result.json"))
            if not records:
                session.error(f"the smoke run wrote no result.json under {out}")
            session.log(f"smoke record: {records[0].relative_to(where)}")


def ensure_chromium(session: nox.Session) -> None:
    """Make the browser check possible, or say plainly that it will be skipped.

    The check drives the system's Chromium (Debian's ``chromium`` package; Playwright's own
    browser download cannot reach its host from a machine that has only the package
    registries). Where it is missing and this is root with apt, it is installed, as a
    fresh Debian machine allows; where it cannot be installed the browser part is skipped
    with a line that says so, except under CI, where a skipped check would pass unseen.
    """
    if os.environ.get("TACO_BENCH_DOCS_NO_BROWSER") == "1" or shutil.which("chromium") \
            or shutil.which("chromium-browser") or os.environ.get("TACO_BENCH_CHROMIUM"):
        return
    apt = shutil.which("apt-get")
    if apt and os.geteuid() == 0:
        session.log("no chromium: installing Debian's chromium for the docs' browser check")
        install = [apt, "install", "-y", "-qq", "--no-install-recommends", "chromium"]
        quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
        ok = subprocess.run(install, check=False, **quiet).returncode == 0 or (
            subprocess.run([apt, "update", "-qq"], check=False, **quiet).returncode == 0
            and subprocess.run(install, check=False, **quiet).returncode == 0)
        if ok and shutil.which("chromium"):
            session.log(f"installed {shutil.which('chromium')}")
            return
        reason = "apt-get could not install chromium"
    else:
        reason = "not root with apt-get" if apt else "no apt-get on this machine"
    if os.environ.get("CI"):
        session.error(f"no chromium for the docs' browser check ({reason}): CI must run it")
    session.log(f"SKIPPING the docs' browser check: no chromium ({reason}); install Debian's "
                "`chromium` (or name one in TACO_BENCH_CHROMIUM) to run it")
    session.env["TACO_BENCH_DOCS_NO_BROWSER"] = "1"


@nox.session(default=False)
def docs(session: nox.Session) -> None:
    """The docs site: `mkdocs build --strict` (docs/gen_pages.py writes the card pages and
    the figures of a smoke run first), then docs/check_site.py: every internal link, and
    every page opened in headless Chromium. Without the system's chromium the session
    installs Debian's where it can (root with apt-get), else skips the browser part and
    says so (never under CI); TACO_BENCH_DOCS_NO_BROWSER=1 skips it on purpose."""
    install_project(session, "docs")
    ensure_chromium(session)
    # Material prints a banner about MkDocs 2 at every build: not a warning of this site
    env = {"NO_MKDOCS_2_WARNING": "1"}
    session.run("mkdocs", "build", "--strict", env=env)
    session.run("python", "docs/check_site.py", *session.posargs, env=env)
