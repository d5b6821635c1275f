"""Shared fixtures: registry hygiene and throw-away card folders."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

# JAX (the JAX plugin's tests) on one thread, in this process and every one it starts: the
# suite runs one worker a core, and XLA's default pool on every core starved the tests
# beside it (the Ray sweeps) past their timeouts.
os.environ.setdefault("XLA_FLAGS",
                      "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import gymnasium as gym
import pytest

import taco_bench  # noqa: F401  (registers the TaCoBench namespace)
from taco_bench.cards.files import cards_root
from taco_bench.methods.compiled import compile_unavailable

if os.environ.get("PYTEST_XDIST_WORKER"):
    # pytest -n N (nox -s tests): N workers share the cores, so each gets its share of
    # torch's threads, and so do the runs it starts in subprocesses (OMP_NUM_THREADS).
    # Same numbers as ever where a test compares two runs: both run under the setting.
    import torch

    _cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    _threads = max(1, (_cores or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))
    torch.set_num_threads(_threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(_threads))

# Tests that torch.compile an update on the CPU: they cannot run where torch's CPU
# compiler cannot build (see compile_unavailable), which evaluate --compile then says.
compiles_on_cpu = pytest.mark.skipif(compile_unavailable("cpu") is not None,
                                     reason=str(compile_unavailable("cpu")))


def pytest_collection_modifyitems(config, items):
    """The slow tests first (a stable sort, the rest in their order): the suite runs one
    worker a core, work-stealing, and a two-minute test that started last kept one
    worker busy while the other, its queue empty, idled (CI's wall time is the sum)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def clean_registry():
    """Remove any gymnasium ids a test registers, so tests cannot leak into each other."""
    before = set(gym.registry)
    yield
    for env_id in set(gym.registry) - before:
        del gym.registry[env_id]


@pytest.fixture
def card_root(tmp_path, monkeypatch) -> Path:
    """A copy of the real cards that a test may break; TACO_BENCH_CARDS points at it."""
    root = tmp_path / "cards"
    for kind in ("envs", "protocols", "baselines"):
        shutil.copytree(cards_root() / kind, root / kind)
    monkeypatch.setenv("TACO_BENCH_CARDS", str(root))
    return root


# Real full-budget records, made in seconds: a copy of the cards whose mtrl-mt10 full
# budget is as small as its smoke one and asks for 3 seeds. Submit checks a record
# against that card as it checks one against the shipped card.
def tiny_stage(budget: str = "full", total_env_steps: int = 400,
               exploration_env_steps: int = 80, eval_interval: int = 200,
               eval_episodes_per_task: int = 1, checkpoint_interval: int = 200) -> str:
    """A ``[<budget>.train]`` section of mtrl-mt10 at the smoke budget's sizes (2 envs,
    20-step episodes, the smoke method_overrides), with the given schedule."""
    return (f"[{budget}.train]\n"
            f"total_env_steps = {total_env_steps}\nnum_envs = 2\nepisode_length = 20\n"
            f"exploration_env_steps = {exploration_env_steps}\n"
            f"eval_interval = {eval_interval}\n"
            f"eval_episodes_per_task = {eval_episodes_per_task}\n"
            f"checkpoint_interval = {checkpoint_interval}\n"
            "method_overrides = { batch_size = 40, hidden_sizes = [32, 32], "
            "replay_capacity = 2000 }\n")


TINY_FULL = tiny_stage()


@pytest.fixture(scope="session")
def tiny_cards(tmp_path_factory) -> Path:
    """A cards root whose mtrl-mt10 full budget is tiny and needs 3 seeds (point
    TACO_BENCH_CARDS at it)."""
    root = tmp_path_factory.mktemp("tiny-cards")
    for kind in ("envs", "protocols", "baselines"):
        shutil.copytree(cards_root() / kind, root / kind)
    path = root / "protocols" / "mtrl-mt10.toml"
    text = path.read_text().replace("seeds = 10", "seeds = 3")
    start, end = text.index("[full.train]"), text.index("[smoke.train]")
    path.write_text(text[:start] + TINY_FULL + "\n" + text[end:])
    return root


class SmokeRuns:
    """Smoke pipelines trained once a session, in one ``--out``, for the tests that only
    read what a pipeline leaves (records, checkpoints, curves, what it printed).

    ``get(method, protocol)`` runs the pair on first request (in this process, envs in
    process, as ``nox -s smoke`` runs most pairs) and returns what it printed; later
    requests return that. A test that changes files copies them first."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._printed: dict[tuple[str, str], str] = {}

    def get(self, method: str, protocol: str) -> str:
        import contextlib
        import io

        from taco_bench.evaluate import main as evaluate_main

        if (method, protocol) not in self._printed:
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed):
                status = evaluate_main(["--method", method, "--protocol", protocol,
                                        "--budget", "smoke", "--vector-mode", "sync",
                                        "--out", str(self.out)])
            assert status == 0, printed.getvalue()
            self._printed[(method, protocol)] = printed.getvalue()
        return self._printed[(method, protocol)]


@pytest.fixture(scope="session")
def smoke_runs(tmp_path_factory) -> SmokeRuns:
    return SmokeRuns(tmp_path_factory.mktemp("smoke-runs"))


# -- a results/ folder as submit makes it, from real full-budget records -------------------
def tiny_full_runs(cards: Path, out: Path, method: str) -> Path:
    """``out`` holding three full-budget seeds of ``method`` on mtrl-mt10 of the tiny cards."""
    from taco_bench.evaluate import main as evaluate_main

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TACO_BENCH_CARDS", str(cards))
        assert evaluate_main(["--method", method, "--protocol", "mtrl", "--budget", "full",
                              "--seeds", "0-2", "--vector-mode", "sync", "--out",
                              str(out)]) == 0
    return out


def built_once(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """``name``'s folder, filled by ``build(folder)`` once for the whole test session:
    under pytest-xdist the first worker to ask builds it and the others wait for it and
    share it (where each built its own, the two workers trained the same tiny runs
    twice). Read-only to the tests: one that changes it copies it first."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    import fcntl

    shared = tmp_path_factory.getbasetemp().parent  # the session's, above each worker's
    folder, done = shared / name, shared / f"{name}.done"
    with open(shared / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_mtsac_runs(tiny_cards, tmp_path_factory) -> Path:
    return built_once(tmp_path_factory, "tiny-mtsac",
                      lambda out: tiny_full_runs(tiny_cards, out, "mtsac"))


@pytest.fixture(scope="session")
def tiny_results(tiny_cards, tiny_mtsac_runs, tmp_path_factory) -> Path:
    """results/ as ``submit`` writes it (records, their metrics files) of mtsac and random,
    three full-budget seeds each on the tiny cards: every leaderboard check passes on it.
    Each record states uv.lock's versions (nox's), whatever this test's environment has,
    so that no row carries a ≠ lock mark (the versions are checked against no file)."""
    from taco_bench.records.locked_versions import locked_versions
    from taco_bench.submit import main as submit_main

    def build(folder: Path) -> None:
        random_runs = tiny_full_runs(tiny_cards, folder / "random-runs", "random")
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("TACO_BENCH_CARDS", str(tiny_cards))
            for runs in (tiny_mtsac_runs, random_runs):
                assert submit_main([str(runs), "--results", str(folder / "results"),
                                    "--policies", str(folder / "policies")]) == 0
        locked = {name: min(versions) for name, versions in locked_versions().items()}
        for path in (folder / "results").glob("*/*/seed-*.json"):
            record = json.loads(path.read_text())
            record["versions"].update(locked)
            path.write_text(json.dumps(record, indent=2) + "\n")
    return built_once(tmp_path_factory, "tiny-board", build) / "results"


@pytest.fixture
def board(tiny_results, tiny_cards, tmp_path, monkeypatch) -> Path:
    """A copy of :func:`tiny_results` for a test to change, with the tiny cards current."""
    monkeypatch.setenv("TACO_BENCH_CARDS", str(tiny_cards))
    copy = tmp_path / "results"
    shutil.copytree(tiny_results, copy)
    return copy


# -- a submission --verify re-evaluates: tests/test_cli_errors.py and test_battery_signals.py
@pytest.fixture(scope="session")
def verify_cards(tiny_cards, tmp_path_factory) -> Path:
    """The tiny cards with mtrl-mt10's full budget asking one seed and exploring the whole
    budget (no update: seconds, not a minute): a record every check passes, which
    --verify re-evaluates as it would any."""
    cards = tmp_path_factory.mktemp("verify-cards")
    shutil.copytree(tiny_cards, cards, dirs_exist_ok=True)
    card = cards / "protocols" / "mtrl-mt10.toml"
    text = card.read_text().replace("seeds = 3", "seeds = 1")
    full = text.index("[full.train]")
    card.write_text(text[:full] + text[full:].replace("exploration_env_steps = 80",
                                                      "exploration_env_steps = 400", 1))
    return cards


@pytest.fixture(scope="session")
def tiny_record(verify_cards, tmp_path_factory) -> Path:
    """The --out of a real full-budget mtsac record on those cards, with its policies."""
    from taco_bench.evaluate import main as evaluate_main

    def build(runs: Path) -> None:
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv("TACO_BENCH_CARDS", str(verify_cards))
            assert evaluate_main(["--method", "mtsac", "--protocol", "mtrl", "--budget",
                                  "full", "--seeds", "0", "--vector-mode", "sync", "--out",
                                  str(runs)]) == 0
    return built_once(tmp_path_factory, "tiny-record", build)


@pytest.fixture
def submitted(tiny_record, verify_cards, tmp_path, monkeypatch):
    """(results/, policies/) holding the tiny record as submit puts it there."""
    from taco_bench.submit import main as submit_main

    monkeypatch.setenv("TACO_BENCH_CARDS", str(verify_cards))
    results, policies = tmp_path / "results", tmp_path / "policies"
    assert submit_main([str(tiny_record), "--results", str(results), "--policies",
                        str(policies)]) == 0
    return results, policies


# -- a verifier: an SSH key that signs re-evaluation stamps, and its allowed-signers line --
class Verifier:
    """An Ed25519 key made for the session (OpenSSH's format, unencrypted), its signer
    name, and what a maintainer would add to results/allowed_signers for it."""

    def __init__(self, folder: Path, name: str = "verifier@taco-bench.test") -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import (
            Encoding,
            NoEncryption,
            PrivateFormat,
        )

        from taco_bench.records.signatures import public_key_line

        self.private = Ed25519PrivateKey.generate()
        self.key = Path(folder) / "id_ed25519"
        self.key.write_bytes(self.private.private_bytes(Encoding.PEM, PrivateFormat.OpenSSH,
                                                        NoEncryption()))
        self.key.chmod(0o600)  # ssh-keygen refuses a private key others can read
        self.name = name
        self.line = public_key_line(self.private, name)

    def flags(self) -> list[str]:
        return ["--sign-key", str(self.key), "--signer", self.name]

    def trust(self, results: Path) -> None:
        """List this verifier in ``results``' allowed signers (as a maintainer would)."""
        from taco_bench.records.stamps import ALLOWED_SIGNERS

        Path(results).mkdir(parents=True, exist_ok=True)
        (Path(results) / ALLOWED_SIGNERS).write_text(self.line + "\n")

    def sign_entry(self, entry: dict) -> dict:
        """``entry`` (a stamp without its signature) signed, as add_stamps signs one."""
        from taco_bench.records.signatures import armored_signature
        from taco_bench.records.stamps import stamp_message

        entry = {**entry, "signer": entry.get("signer", self.name)}
        return {**entry, "signature": armored_signature(stamp_message(entry), self.private)}


@pytest.fixture(scope="session")
def verifier(tmp_path_factory) -> Verifier:
    return Verifier(tmp_path_factory.mktemp("verifier"))
