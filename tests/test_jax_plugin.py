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
def installed(site: Path) -> dict[str, str]:
    """The environment of a process that has the example installed in ``site`` (built
    offline, as tests/test_plugins.py builds the torch example)."""
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
         "--no-build-isolation", "--target", str(site), str(EXAMPLE)],
        capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    # XLA on one thread, as the suite runs one test a core: its default thread pool on
    # both cores starved the Ray sweep tests beside it past their timeouts
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site), os.environ.get("PYTHONPATH", "")]),
        "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}


def evaluate(*args: str) -> list[str]:
    return [sys.executable, "-m", "taco_bench.evaluate", *args]


def smoke_args(protocol: str, out: Path) -> list[str]:
    return ["--method", METHOD, "--protocol", protocol, "--budget", "smoke",
            "--vector-mode", "sync", "--out", str(out)]  # env workers: tested elsewhere


def run_ok(env: dict[str, str], *args: str) -> None:
    done = subprocess.run(evaluate(*args), capture_output=True, text=True, env=env,
                          timeout=1200)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]


def comparable(run_dir: Path) -> list[dict]:
    """A run's metrics lines, less what the clock (or the git checkout) decides."""
    return [{k: v for k, v in line.items() if k not in CLOCK_FIELDS | {"git"}}
            for line in read_metrics(run_dir / "metrics.jsonl")]


def killed_after_its_first_checkpoint(env: dict[str, str], out: Path) -> Path:
    """The run folder of an mtrl-mt10 smoke run SIGKILLed once its first checkpoint is
    written (half-way: the smoke stage checkpoints at 200 of its 400 env steps)."""
    victim = subprocess.Popen(evaluate(*smoke_args("mtrl-mt10", out)), env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    run_dir = out / "mtrl-mt10" / FOLDER / "smoke" / "seed-0"
    deadline = time.time() + 900
    while time.time() < deadline and victim.poll() is None:
        if (run_dir / "checkpoint.pt").exists():
            break
        time.sleep(0.05)
    assert victim.poll() is None, "the run ended before it could be killed mid-run"
    os.killpg(victim.pid, signal.SIGKILL)
    victim.wait()
    return run_dir


# One test, not three: the runs are shared, and pytest-xdist would make a module
# fixture's runs once per worker.
@pytest.mark.slow
def test_the_installed_plugin_runs_both_protocols_resumes_a_kill_and_is_submitted(
        tmp_path, monkeypatch, capsys):
    env = installed(tmp_path / "site")
    listing = subprocess.run(evaluate("--list"), capture_output=True, text=True, env=env,
                             timeout=120)
    assert METHOD in listing.stdout and "[plugin: taco-bench-jax-mtsac]" in listing.stdout

    runs = tmp_path / "runs"
    run_ok(env, *smoke_args("mtrl-mt10", runs))
    run_ok(env, *smoke_args("transfer-3to1", runs))
    reference = runs / "mtrl-mt10" / FOLDER / "smoke" / "seed-0"
    mtrl = json.loads((reference / "result.json").read_text())
    transfer = json.loads((runs / "transfer-3to1" / FOLDER / "smoke" / "seed-0" /
                           "result.json").read_text())
    assert mtrl["method"]["distribution"] == "taco-bench-jax-mtsac"
    assert transfer["transfer_mode"] == "finetune"
    assert all(target["source_run"]["method"] == METHOD for target in transfer["targets"])

    # killed after its first checkpoint, resumed: the uninterrupted run's numbers
    run_dir = killed_after_its_first_checkpoint(env, tmp_path / "killed")
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert not state["finished"] and state["vstep"] > 0
    run_ok(env, "--resume", str(run_dir))
    assert comparable(run_dir) == comparable(reference)
    for name in ("curve", "metrics"):
        assert (json.loads((run_dir / "result.json").read_text())[name] == mtrl[name])

    # submit's rehearsal accepts both records (it loads the plugin: its card is checked)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    capsys.readouterr()
    assert submit.main([str(runs), "--dry-run"]) == 0, capsys.readouterr().err
    said = capsys.readouterr().out
    assert f"mtrl-mt10/{METHOD}: seed(s) 0 (smoke budget)" in said
    assert f"transfer-3to1/{METHOD}: seed(s) 0 (smoke budget)" in said
