"""Every shell command the docs show is run here at the smoke budget or marked not run, with
the reason; every run-folder path they name is one a smoke run writes.

The commands are read from the pages themselves (README.md, SUBMITTING.md, the docs site's
hand-written index), so an edit that breaks a command, or adds one the tests do not know,
fails here. A command runs as written, in a scratch folder whose ``runs/`` holds a smoke
run, with the two changes :func:`as_run_here` makes and says why.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = ("README.md", "SUBMITTING.md", "docs/site/index.md")

NOT_RUN = {
    # the set-up commands: CI is command 2, and command 1's parts run elsewhere
    "python3 -m venv .venv && . .venv/bin/activate && pip install uv && python "
    "scripts/torch_build.py --install --project && python -m taco_bench.evaluate --method taco "
    "--protocol transfer --budget smoke": "command 1, the set-up: nox -s smoke runs its taco x "
    "transfer-mt10 pair, nox -s build installs the package in a fresh venv, "
    "tests/test_readme_commands.py checks its torch rule",
    'python3 -m pip install "nox[uv]>=2025.2.9" && python3 -m nox -s lint tests smoke '
    "leaderboard build docs": "command 2 is CI itself (.ci/run runs it)",
    'python3 -m pip install "nox[uv]>=2025.2.9" && python3 -m nox -s docs':
        "a part of command 2 (its docs session)",
    # full budgets and clusters: hours to days, on a GPU or many machines
    "python -m taco_bench.evaluate --method taco --protocol transfer --budget full --seeds 0-4 "
    "--device cuda --out runs/": "a full budget on a GPU; nox -s smoke runs the pair at the "
    "smoke budget",
    "python -m taco_bench.evaluate --method taco --protocol mtrl --budget full --seeds 0-9 "
    "--stack --compile --device cuda --out runs/": "a full budget on a GPU; tests/test_stacking.py "
    "and tests/test_cuda.py run stacking and compilation small",
    "python -m taco_bench.evaluate --method mypkg:mymethod --protocol mtrl-mt10 --budget full "
    "--seeds 0-9 --device cuda --out runs/": "a full budget of a placeholder plugin",
    "python -m taco_bench.sweep --methods taco,paco,mtsac --protocols mtrl,transfer --seeds 0-9 "
    "--out /shared/runs --engine ray --address HEAD:6379 --stack --device cuda":
        "a Ray cluster; tests/test_sweep.py runs the Ray and submitit engines on this machine",
    # installs and a placeholder package
    "pip install 'taco-bench[sweep]'": "an install; the tests session has ray and submitit",
    "pip install ./mypkg": "a placeholder package; tests/test_plugins.py installs the example "
                           "plugin as a user would",
    "python -m taco_bench.evaluate --method mypkg:mymethod --protocol mtrl --budget smoke":
        "a placeholder plugin; tests/test_plugins.py runs the example plugin so",
    "git add results/ leaderboard.md": "git",
    # a verifier's own key, and a maintainer's line for it: tests/test_battery_stamps.py and
    # tests/test_forgery.py sign stamps with a key made for the session and list it so
    "python -m taco_bench.leaderboard --verify policies/ --sign-key ~/.ssh/id_ed25519 "
    "--signer you@example.org": "needs the verifier's own SSH key; the tests sign with one "
    "made for the session",
    'echo "you@example.org namespaces=\\"taco-bench-stamp\\" $(cut -d\' \' -f1,2 '
    '~/.ssh/id_ed25519.pub)" >> results/allowed_signers': "a maintainer's edit of the trust "
    "file; the tests list the session's verifier so (conftest.Verifier.trust)",
    # the JAX example: tests/test_jax_plugin.py installs it as a user would and runs it
    "pip install ./examples/taco-bench-jax-mtsac": "an install; tests/test_jax_plugin.py "
    "installs the JAX example so",
    "python -m taco_bench.evaluate --method taco_bench_jax_mtsac:mtsac --protocol mtrl-mt10 "
    "--budget smoke --out runs/": "needs the JAX example installed; tests/test_jax_plugin.py "
    "runs it so",
    "python -m taco_bench.evaluate --method taco_bench_jax_mtsac:mtsac --protocol "
    "transfer-3to1 --budget smoke --out runs/": "needs the JAX example installed; "
    "tests/test_jax_plugin.py runs it so",
}


def page_commands(page: str) -> list[str]:
    """The shell commands of a page's ``bash`` blocks, each on one line: continuation lines
    joined, comments dropped, words as a shell splits them."""
    text = (ROOT / page).read_text()
    commands = []
    for block in re.findall(r"```(?:bash|sh|console)\n(.*?)```", text, re.S):
        for command in re.sub(r"\\\n", " ", block).splitlines():
            words = shlex.split(command, comments=True)
            if words:
                commands.append(shlex.join(words))
    return commands


def normalised(command: str) -> str:
    return shlex.join(shlex.split(command))


def all_commands() -> list[tuple[str, str]]:
    return [(page, command) for page in PAGES for command in page_commands(page)]


def as_run_here(command: str) -> list[str]:
    """The command as this test runs it: the interpreter running the tests for `python`;
    `submit` rehearsed (--dry-run), since a real submit refuses a smoke record; the
    leaderboard pointed at the scratch folder's results/ and page, not the repository's."""
    words = shlex.split(command)
    assert words[:2] == ["python", "-m"], command
    words[0] = sys.executable
    tool = words[2]
    if tool == "taco_bench.submit" and "--dry-run" not in words:
        words.append("--dry-run")
    if tool == "taco_bench.leaderboard":
        words += ["--results", "results"] + ([] if "--verify" in words else
                                             ["--out", "leaderboard.md"])
    return words


def test_every_command_is_run_or_marked_not_run_with_a_reason():
    known = {normalised(c) for c in NOT_RUN}
    unknown = [(page, c) for page, c in all_commands()
               if c not in known and not c.startswith("python -m taco_bench.")]
    assert not unknown, ("commands the docs show that the tests neither run nor mark "
                         f"(add them to NOT_RUN with the reason, or run them): {unknown}")
    stale = known - {c for _, c in all_commands()}
    assert not stale, f"NOT_RUN names commands no page shows any more: {sorted(stale)}"


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """A folder whose runs/ holds a smoke run, as the docs' `runs/` does."""
    where = tmp_path_factory.mktemp("docs-commands")
    done = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--method", "random",
                           "--protocol", "mtrl", "--budget", "smoke", "--vector-mode", "sync",
                           "--out", "runs/"], cwd=where, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    (where / "results").mkdir()
    (where / "policies").mkdir()
    return where


RUN = sorted({c for _, c in all_commands() if normalised(c) not in
              {normalised(k) for k in NOT_RUN}})


@pytest.mark.slow
@pytest.mark.parametrize("command", RUN)
def test_each_documented_command_runs(command, scratch):
    done = subprocess.run(as_run_here(command), cwd=scratch, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, (command, done.stdout[-2000:], done.stderr[-2000:])
    assert "Traceback" not in done.stderr, done.stderr


def doc_run_paths() -> list[tuple[str, str]]:
    """The run-folder paths the pages name (`runs/...`), as (page, path)."""
    return [(page, path) for page in PAGES
            for path in re.findall(r"`(runs/[^`\s]*)`", (ROOT / page).read_text())]


def as_glob(path: str) -> str:
    """`runs/<protocol>/<method>/<budget>/seed-<n>` as a glob under a smoke tree: a
    placeholder is any one name, and the full budget's folder is the smoke one's."""
    path = re.sub(r"<[^>]+>", "*", path.removeprefix("runs/")).rstrip("/")
    return path.replace("/full/", "/smoke/").removesuffix("/full") + (
        "/smoke" if path.endswith("/full") else "")


@pytest.mark.slow
def test_every_run_path_the_docs_name_is_one_a_smoke_run_writes(scratch, smoke_runs):
    paths = doc_run_paths()
    assert any("sources" in p for _, p in paths) and len(paths) >= 3, paths
    smoke_runs.get("paco", "fixed-phi")  # a transfer whose source runs under sources/
    for page, path in paths:
        trees = [scratch / "runs", smoke_runs.out]
        assert any(list(tree.glob(as_glob(path))) for tree in trees), (
            f"{page} names {path}, which no smoke run writes")
