"""The README's two set-up commands are what CI runs and what the project installs with:
`.ci/run` is command 2 and nothing else, and command 1 and the nox sessions take torch by
one rule (scripts/torch_build.py)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# What .ci/run may hold besides command 2: how a bash script starts, nothing that
# installs or sets anything up.
CI_PREAMBLE = {"set -euo pipefail", 'cd "$(dirname "$0")/.."'}


def setup_commands() -> list[str]:
    """The commands of the README's set-up block, comments left out."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Set-up on a fresh machine", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "the README's set-up section has no bash block"
    return [line.strip() for line in block.group(1).splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def ci_commands() -> list[str]:
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    return [line.strip() for line in lines if line.strip()
            and not line.lstrip().startswith("#") and line.strip() not in CI_PREAMBLE]


def test_the_readme_gives_two_set_up_commands():
    commands = setup_commands()
    assert len(commands) == 2, commands
    assert "taco_bench.evaluate" in commands[0] and "nox -s" in commands[1]


def test_ci_runs_command_2_exactly_and_nothing_else():
    assert ci_commands() == [setup_commands()[1]]


def test_command_1_and_the_nox_sessions_take_torch_by_one_rule():
    install = setup_commands()[0].split(" && ")
    # uv first, so that torch and the project are linked from the cache command 2 uses
    rule = "python scripts/torch_build.py --install --project"
    assert rule in install and install.index("pip install uv") < install.index(rule), install
    assert not any(part.startswith("pip install -e") for part in install), install
    noxfile = (ROOT / "noxfile.py").read_text()
    assert "torch_build.choose()" in noxfile and "torch_build.export_lock(" in noxfile


def test_the_rule_takes_the_locked_torch_in_the_build_this_machine_can_use(tmp_path,
                                                                           monkeypatch):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import torch_build
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    release = torch_build.locked_version("torch")
    assert release, "uv.lock pins torch"
    tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
    for version in ("2.9.1+cpu", f"{release}+cpu", "99.0.0+cpu", "2.14.1"):
        (tmp_path / f"torch-{version}-{tag}-{tag}-manylinux_2_28_x86_64.whl").touch()
    monkeypatch.delenv("TACO_BENCH_TORCH", raising=False)
    monkeypatch.setenv("PIP_FIND_LINKS", str(tmp_path))
    monkeypatch.setattr(torch_build, "has_nvidia_gpu", lambda: False)
    chosen = torch_build.choose()  # the locked release's CPU wheel, not the newest one
    assert (chosen.requirement, chosen.build) == ([f"torch=={release}+cpu"], "cpu")
    (tmp_path / f"torch-{release}+cpu-{tag}-{tag}-manylinux_2_28_x86_64.whl").unlink()
    monkeypatch.setattr(torch_build, "cpu_index_answers", lambda: False)
    chosen = torch_build.choose()  # no CPU build of the locked release: said so
    assert chosen.requirement == [f"torch=={release}"] and "no CPU build" in chosen.why
    monkeypatch.setattr(torch_build, "has_nvidia_gpu", lambda: True)
    assert torch_build.choose().requirement == [f"torch=={release}"]
    monkeypatch.setenv("TACO_BENCH_TORCH", "torch==2.13.0")
    assert torch_build.choose().requirement == ["torch==2.13.0"]


@pytest.mark.parametrize("where", ["README.md", "SUBMITTING.md"])
def test_no_page_tells_a_newcomer_to_set_up_torch_by_hand(where):
    """The CPU route is the rule's now: a page that still says to install torch first by
    hand, or to set TACO_BENCH_TORCH for CI, has drifted from what the commands do."""
    text = (ROOT / where).read_text()
    assert "TACO_BENCH_TORCH=torch==2.13.0" not in text
    assert "before\n`pip install -e .`" not in text and "before `pip install -e .`" not in text
