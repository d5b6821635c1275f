"""The command-line tools answer at once: ``--help``, ``--version``, ``--list`` and a refused
argument load neither torch nor Meta-World nor MuJoCo. (A Ctrl-C at any moment, imports
included, ending with exit status 130 is the battery's signals surface:
tests/test_battery_signals.py.)

What these tests assert is which modules a fresh process loads (the cause of a slow
answer), not a time: the seconds each command took are recorded as the test's properties
(``--junitxml`` shows them) and in docs/EVIDENCE.md.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import time

import pytest

from taco_bench._startup import cli_module
from taco_bench.methods.registry import REFERENCE_KINDS, REFERENCE_METHODS, available_methods

HEAVY = ("torch", "metaworld", "mujoco", "matplotlib", "sklearn")
TOOLS = ("evaluate", "submit", "leaderboard", "plot", "export", "smoke", "experts", "sweep",
         "bench", "methods.fidelity")
# Runs the tool as `python -m` does, then says on stderr which heavy modules it loaded,
# whatever way it exits (argparse's --help and errors end in SystemExit).
PROBE = ("import atexit, runpy, sys\n"
         "atexit.register(lambda: print('LOADED', sorted(m for m in {heavy!r} "
         "if m in sys.modules), file=sys.stderr))\n"
         "sys.argv = [{tool!r}, *{args!r}]\n"
         "runpy.run_module({module!r}, run_name='__main__', alter_sys=True)\n")


def run_probe(tool: str, *args: str) -> tuple[subprocess.CompletedProcess, float]:
    module = f"taco_bench.{tool}"
    code = PROBE.format(heavy=HEAVY, tool=module, args=list(args), module=module)
    env = {**os.environ, "TACO_BENCH_NO_PLUGINS": "1"}  # a plugin's imports are its own
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    return done, time.perf_counter() - start


def loaded(done: subprocess.CompletedProcess) -> list[str]:
    lines = [line for line in done.stderr.splitlines() if line.startswith("LOADED ")]
    assert lines, done.stderr
    return ast.literal_eval(lines[-1].removeprefix("LOADED "))


@pytest.mark.parametrize("tool", TOOLS)
@pytest.mark.parametrize("flag", ["--help", "--version"])
def test_help_and_version_load_nothing_heavy(tool, flag, record_property):
    done, seconds = run_probe(tool, flag)
    record_property("seconds", round(seconds, 3))
    assert done.returncode == 0, done.stderr
    assert ("taco-bench" in done.stdout) if flag == "--version" else ("usage:" in done.stdout)
    assert loaded(done) == []


@pytest.mark.parametrize("args", [["--list"], ["--method", "nosuch", "--protocol", "mtrl"],
                                  ["--method", "mtsac", "--protocol", "nosuch"],
                                  ["--seeds", "banana"]])
def test_listing_and_refusals_load_nothing_heavy(args, record_property):
    done, seconds = run_probe("evaluate", *args)
    record_property("seconds", round(seconds, 3))
    assert done.returncode == (0 if args == ["--list"] else 2), done.stderr
    assert loaded(done) == []
    if args == ["--list"]:
        assert "paco" in done.stdout and "mtrl-mt10" in done.stdout


def test_importing_the_evaluate_cli_does_not_import_torch():
    code = ("import sys, taco_bench.evaluate; "
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_the_listed_kinds_are_what_each_reference_class_declares():
    """--list reads a reference method's kinds from the registry's table, not its class."""
    assert set(REFERENCE_KINDS) == set(REFERENCE_METHODS)
    for name, entry in available_methods().items():
        if not entry.is_plugin:
            assert entry.protocol_kinds() == entry.load().protocol_kinds, name
            assert entry.description() == entry.card().description, name


@pytest.mark.parametrize(("argv", "module"), [
    (["python", "-m", "taco_bench.evaluate", "--help"], "taco_bench.evaluate"),
    (["python3", "-X", "importtime", "-m", "taco_bench.sweep"], "taco_bench.sweep"),
    (["python", "-mtaco_bench.submit", "x"], "taco_bench.submit"),
    (["python", "-m", "pytest", "tests"], None),
    (["python", "script.py", "-m", "taco_bench.evaluate"], None),
    (["python", "-c", "import taco_bench"], None),
    (["python"], None),
])
def test_only_the_packages_own_tools_get_the_quiet_ctrl_c(argv, module):
    assert cli_module(argv) == module
