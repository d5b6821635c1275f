"""A method in JAX: the DLPack boundary, its pytree in a checkpoint, and the example
plugin (examples/taco-bench-jax-mtsac) installed as a user would and run: mtrl-mt10 and
transfer-3to1 at the smoke budget, killed and resumed to the same metrics, its records
accepted by ``submit --dry-run``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import pytest
import torch

WHY = ("JAX is not installed: the JAX plugin's tests need jax, equinox and optax, which "
       "the test dependency group (pyproject.toml) installs")
jax = pytest.importorskip("jax", reason=WHY)
pytest.importorskip("equinox", reason=WHY)
pytest.importorskip("optax", reason=WHY)

from taco_bench import submit  # noqa: E402  (after the skip: only where JAX is)
from taco_bench.logs.metrics_file import read_metrics  # noqa: E402
from taco_bench.methods.base import Batch, TaskSpec  # noqa: E402
from taco_bench.methods.interop import (  # noqa: E402
    batch_to_jax,
    tensors_to_tree,
    to_jax,
    to_torch,
    tree_to_tensors,
)
from taco_bench.store.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "taco-bench-jax-mtsac"
METHOD = "taco_bench_jax_mtsac:mtsac"
FOLDER = "taco_bench_jax_mtsac__mtsac"
CLOCK_FIELDS = {"wall_time", "env_steps_per_s", "updates_per_s", "seconds"}


def a_batch(tasks: int = 3, chunk: int = 8) -> Batch:
    generator = torch.Generator().manual_seed(0)
    return Batch(obs=torch.randn(tasks, chunk, 39, generator=generator),
                 action=torch.rand(tasks, chunk, 4, generator=generator) * 2 - 1,
                 reward=torch.randn(tasks, chunk, generator=generator),
                 next_obs=torch.randn(tasks, chunk, 39, generator=generator),
                 terminated=torch.zeros(tasks, chunk), chunk_task=torch.arange(tasks),
                 chunk_valid=torch.ones(tasks))


# -- the boundary ------------------------------------------------------------------
def test_arrays_cross_the_boundary_without_copies_on_the_cpu():
    tensor = torch.randn(1280, 39)
    array = to_jax(tensor)
    assert array.unsafe_buffer_pointer() == tensor.data_ptr()  # one buffer, two views
    result = array + 1.0  # an action, say: JAX's buffer handed back to torch
    assert to_torch(result).data_ptr() == result.unsafe_buffer_pointer()
    batch = a_batch()
    arrays = batch_to_jax(batch)
    for name in ("obs", "action", "reward", "next_obs", "terminated", "chunk_valid"):
        assert arrays[name].unsafe_buffer_pointer() == getattr(batch, name).data_ptr(), name
    assert arrays["chunk_task"].dtype == "int32"  # JAX's 32-bit integers: a copy of C ints


Adam = namedtuple("Adam", "count mu")


def test_a_pytree_is_saved_as_tensors_under_its_key_paths_and_rebuilt_exactly(tmp_path):
    import jax.numpy as jnp

    tree = {"net": (jnp.arange(6.0).reshape(2, 3), jnp.ones(2)),
            "opt": Adam(jnp.int32(7), {"w": jnp.zeros(3)}), "key": jax.random.PRNGKey(4)}
    tensors = tree_to_tensors(tree)
    assert sorted(tensors) == ["['key']", "['net'][0]", "['net'][1]", "['opt'].count",
                               "['opt'].mu['w']"]
    save_checkpoint(tmp_path / "c.pt", {"agent": tensors})  # weights_only on the way back
    loaded = load_checkpoint(tmp_path / "c.pt")["agent"]
    template = jax.tree_util.tree_map(jnp.zeros_like, tree)
    rebuilt = tensors_to_tree(loaded, template, "the test's state")
    for (path, want), got in zip(jax.tree_util.tree_flatten_with_path(tree)[0],
                                 jax.tree_util.tree_leaves(rebuilt)):
        assert got.dtype == want.dtype and bool((got == want).all()), path
    del loaded["['opt'].count"]
    with pytest.raises(ValueError, match=r"missing \[\"\['opt'\]\.count\"\]"):
        tensors_to_tree(loaded, template, "the test's state")


@pytest.mark.slow  # it compiles and takes a gradient step
def test_the_agent_resumes_from_its_checkpoint_to_the_same_update(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))
    from taco_bench_jax_mtsac.method import JaxMTSAC, JaxMTSACConfig

    spec, config = TaskSpec(39, 4, ("a", "b", "c")), JaxMTSACConfig(hidden_sizes=(16, 16))
    agent = JaxMTSAC(config, spec, torch.device("cpu"), seed=3)
    agent.update(a_batch())
    save_checkpoint(tmp_path / "c.pt", {"agent": agent.state_dict()})
    resumed = JaxMTSAC(config, spec, torch.device("cpu"), seed=4)  # other weights and keys
    resumed.load_state_dict(load_checkpoint(tmp_path / "c.pt")["agent"])
    assert resumed.updates == 1
    mine, theirs = agent.update(a_batch()), resumed.update(a_batch())
    assert {k: float(v) for k, v in mine.items()} == {k: float(v) for k, v in theirs.items()}
    obs, tasks = torch.randn(5, 39), torch.tensor([0, 1, 2, 0, 1])
    assert torch.equal(agent.act(obs, tasks, False), resumed.act(obs, tasks, False))


# -- the plugin, installed and run ----------------------------------------------------
@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory) -> dict[str, str]:
    """The environment of a process that has the example installed (built offline, as
    tests/test_plugins.py builds the torch example)."""
    site = tmp_path_factory.mktemp("site")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
         "--no-build-isolation", "--target", str(site), str(EXAMPLE)],
        capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), os.environ.get("PYTHONPATH", "")])}


def evaluate(*args: str) -> list[str]:
    return [sys.executable, "-m", "taco_bench.evaluate", *args]


def smoke_args(protocol: str, out: Path) -> list[str]:
    return ["--method", METHOD, "--protocol", protocol, "--budget", "smoke",
            "--vector-mode", "sync", "--out", str(out)]  # env workers: tested elsewhere


def run_ok(env: dict[str, str], *args: str) -> None:
    done = subprocess.run(evaluate(*args), capture_output=True, text=True, env=env,
                          timeout=1200)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]


@pytest.fixture(scope="module")
def runs(plugin_env, tmp_path_factory) -> Path:
    """One --out folder with the plugin's mtrl-mt10 and transfer-3to1 smoke runs."""
    out = tmp_path_factory.mktemp("runs")
    run_ok(plugin_env, *smoke_args("mtrl-mt10", out))
    run_ok(plugin_env, *smoke_args("transfer-3to1", out))
    return out


def comparable(run_dir: Path) -> list[dict]:
    """A run's metrics lines, less what the clock (or the git checkout) decides."""
    lines = []
    for line in read_metrics(run_dir / "metrics.jsonl"):
        line = {k: v for k, v in line.items() if k not in CLOCK_FIELDS | {"git"}}
        lines.append(line)
    return lines


@pytest.mark.slow
def test_the_plugin_runs_mtrl_and_transfer_and_submit_accepts_its_records(
        runs, plugin_env, monkeypatch, capsys):
    listing = subprocess.run(evaluate("--list"), capture_output=True, text=True,
                             env=plugin_env, timeout=120)
    assert METHOD in listing.stdout and "[plugin: taco-bench-jax-mtsac]" in listing.stdout
    mtrl = json.loads((runs / "mtrl-mt10" / FOLDER / "smoke" / "seed-0" / "result.json"
                       ).read_text())
    transfer = json.loads((runs / "transfer-3to1" / FOLDER / "smoke" / "seed-0" /
                           "result.json").read_text())
    assert mtrl["method"]["distribution"] == "taco-bench-jax-mtsac"
    assert transfer["transfer_mode"] == "finetune"
    assert all(target["source_run"]["method"] == METHOD for target in transfer["targets"])
    monkeypatch.syspath_prepend(plugin_env["PYTHONPATH"].split(os.pathsep)[0])
    assert submit.main([str(runs), "--dry-run"]) == 0, capsys.readouterr().err
    said = capsys.readouterr().out
    assert "mtrl-mt10" in said and "transfer-3to1" in said


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_uninterrupted_runs_metrics(runs, plugin_env, tmp_path):
    victim = subprocess.Popen(evaluate(*smoke_args("mtrl-mt10", tmp_path)),
                              env=plugin_env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    run_dir = tmp_path / "mtrl-mt10" / FOLDER / "smoke" / "seed-0"
    checkpoint = run_dir / "checkpoint.pt"
    deadline = time.time() + 900
    while time.time() < deadline and victim.poll() is None:  # killed after its first one
        if checkpoint.exists():
            break
        time.sleep(0.05)
    assert victim.poll() is None, "the run ended before it could be killed mid-run"
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    state = load_checkpoint(checkpoint)
    assert not state["finished"] and state["vstep"] > 0
    run_ok(plugin_env, "--resume", str(run_dir))
    reference = runs / "mtrl-mt10" / FOLDER / "smoke" / "seed-0"
    assert comparable(run_dir) == comparable(reference)
    for name in ("curve", "metrics"):
        assert (json.loads((run_dir / "result.json").read_text())[name]
                == json.loads((reference / "result.json").read_text())[name])
