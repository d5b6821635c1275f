"""Method plugins: the example package installed and run, broken plugins, the off switch."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from taco_bench.methods.registry import PluginWarning, available_methods

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "taco-bench-example"


def fake_distribution(root: Path, name: str, entry_points: str) -> None:
    info = root / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[taco_bench.methods]\n{entry_points}\n")


def test_a_plugin_that_fails_to_import_is_a_warning_naming_it(tmp_path, monkeypatch):
    fake_distribution(tmp_path, "broken_plugin", "ghost = broken_plugin_missing.module:Ghost")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.warns(PluginWarning, match=r"'broken_plugin_missing:ghost'.*broken_plugin"):
        methods = available_methods()
    assert "broken_plugin_missing:ghost" not in methods
    assert "taco" in methods  # the reference methods are unaffected


def test_a_plugin_whose_name_is_a_path_is_refused_at_load(tmp_path, monkeypatch):
    """Its name becomes a run folder's name: '..' in it wrote outside --out."""
    fake_distribution(tmp_path, "evil_plugin", "evil/../../x = json:JSONDecoder")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.warns(PluginWarning, match=r"'json:evil/\.\./\.\./x' is not a safe method name"):
        methods = available_methods()
    assert not any("evil" in name for name in methods)


def test_plugins_can_be_switched_off(tmp_path, monkeypatch):
    fake_distribution(tmp_path, "broken_plugin", "ghost = broken_plugin_missing.module:Ghost")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("TACO_BENCH_NO_PLUGINS", "1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no plugin is even looked at
        methods = available_methods()
    assert all(":" not in name for name in methods)


@pytest.mark.slow
def test_the_example_plugin_installs_and_runs_a_protocol(tmp_path):
    site = tmp_path / "site"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
         "--no-build-isolation", "--target", str(site), str(EXAMPLE)],
        capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), os.environ.get("PYTHONPATH", "")])}
    listing = subprocess.run([sys.executable, "-m", "taco_bench.evaluate", "--list"],
                             capture_output=True, text=True, env=env, timeout=120)
    assert "taco_bench_example:lnsac" in listing.stdout
    assert "[plugin: taco-bench-example]" in listing.stdout
    run = subprocess.run(
        [sys.executable, "-m", "taco_bench.evaluate", "--method", "taco_bench_example:lnsac",
         "--protocol", "mtrl", "--budget", "smoke", "--vector-mode", "sync",  # workers: elsewhere
         "--out", str(tmp_path / "runs")],
        capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stderr
    result = (tmp_path / "runs" / "mtrl-mt10" / "taco_bench_example__lnsac" / "smoke" /
              "seed-0" / "result.json")
    assert result.exists()
    assert '"distribution": "taco-bench-example"' in result.read_text()
