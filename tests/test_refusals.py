"""Issue 26, item 3: everything that can fail is checked before anything is written.

Each refusal is one line on stderr (``error: ...``, naming the field or flag and the
fix), exits with its status (2: bad input; 3: a run folder or checkpoint not in a
state to use), and leaves ``--out`` as it was, so the corrected command runs there.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import pytest

from taco_bench.cards.protocols import load_protocol
from taco_bench.cards.schema import CardError
from taco_bench.envs.cores import CPUS_GRANTED
from taco_bench.evaluate import main as evaluate_main
from taco_bench.store.checkpoint import save_checkpoint
from taco_bench.sweep.__main__ import main as sweep_main

SMOKE = ["--protocol", "mtrl-mt10", "--budget", "smoke", "--vector-mode", "sync",
         "--device", "cpu"]
MTSAC = ["--method", "mtsac", *SMOKE]
RANDOM = ["--method", "random", *SMOKE]


def one_error_line(text: str) -> str:
    """The refusal: exactly one line, starting ``error: ``."""
    lines = text.strip().splitlines()
    assert len(lines) == 1, f"not one line:\n{text}"
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def refusal(capsys) -> str:
    return one_error_line(capsys.readouterr().err)


# 1.-4. (a batch smaller than its tasks, more evaluation episodes than goals, non-finite
# rates, exploration beyond the stage): wrong --set values, the battery's CLI-input
# cases, in tests/test_battery_cli_input.py, with the two --set refusals that were here
# after 9. (a version, a non-integer)


# 5. a method name in a card that names no method ---------------------------------------
def test_a_scratch_method_that_names_no_method_is_refused_at_load(card_root, tmp_path,
                                                                  capsys):
    path = card_root / "protocols" / "transfer-mt10.toml"
    text = path.read_text()
    assert 'scratch_method = "sac"' in text  # the card states it (cards/protocols.py)
    path.write_text(text.replace('scratch_method = "sac"', 'scratch_method = "sacc"', 1))
    out = tmp_path / "runs"
    assert evaluate_main(["--method", "random", "--protocol", "transfer-mt10", "--budget",
                          "smoke", "--vector-mode", "sync", "--device", "cpu",
                          "--out", str(out)]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert "transfer-mt10.toml: scratch_method: unknown method 'sacc'" in line
    assert "did you mean 'sac'?" in line
    with pytest.raises(CardError, match="scratch_method: unknown method 'sacc'"):
        load_protocol("transfer-mt10")  # at load, whatever loads it (sweep, submit, ...)


# 6. a --source whose best.pt does not load ----------------------------------------------
def _finished_source(smoke_runs, folder):
    """A copy of a finished smoke source run of taco on MT10: its header and checkpoint
    pass every check of --source (the run transfer-mt10 starts from is taco's MTRL run)."""
    smoke_runs.get("taco", "transfer-mt10")
    shutil.copytree(smoke_runs.out / "mtrl-mt10" / "taco" / "smoke" / "seed-0", folder)
    return folder


@pytest.mark.parametrize(("damage", "message"), [
    ("corrupt", "is truncated or corrupt (checksum mismatch)"),
    ("no-eval", "is not a best-policy checkpoint"),
])
def test_a_source_whose_best_policy_does_not_load_is_refused(smoke_runs, tmp_path, capsys,
                                                             damage, message):
    source = _finished_source(smoke_runs, tmp_path / "source")
    if damage == "corrupt":
        save_checkpoint(source / "best.pt", {"agent": {}, "eval": {}})
        data = bytearray((source / "best.pt").read_bytes())
        data[-5] ^= 0xFF
        (source / "best.pt").write_bytes(bytes(data))
    else:
        save_checkpoint(source / "best.pt", {"agent": {}})
    out = tmp_path / "runs"
    assert evaluate_main(["--method", "taco", "--protocol", "transfer-mt10", "--budget",
                          "smoke", "--vector-mode", "sync", "--device", "cpu",
                          "--source", str(source), "--out", str(out)]) == 3
    assert not out.exists()
    line = refusal(capsys)
    assert f"--source {source}" in line and "best.pt" in line and message in line


# 7. seed ranges that would not fit in memory --------------------------------------------
# In a child process whose address space is capped a little above what it holds after
# its imports: expanding 0-4294967296 there fails at once (MemoryError), never swamps
# the machine.
CAPPED = textwrap.dedent("""
    import resource, sys
    from taco_bench.{module} import main
    pages = int(open("/proc/self/statm").read().split()[0])
    cap = pages * resource.getpagesize() + (1 << 30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.parametrize(("module", "args"), [
    ("evaluate", MTSAC),
    ("sweep.__main__", ["--methods", "mtsac", "--protocols", "mtrl", "--budget", "smoke"]),
])
@pytest.mark.parametrize(("seeds", "message"), [
    ("0-4294967296", "seed 4294967296 is out of range"),
    ("0-4294967295", "name more than 10000 seeds"),
])
def test_a_seed_range_too_large_is_refused_not_a_memory_error(tmp_path, module, args, seeds,
                                                              message):
    out = tmp_path / "runs"
    done = subprocess.run(
        [sys.executable, "-c", CAPPED.format(module=module), *args, "--seeds", seeds,
         "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert not out.exists()
    line = one_error_line(done.stderr)
    assert "argument --seeds" in line and message in line


# 8. negative sweep resources ------------------------------------------------------------
@pytest.mark.parametrize(("flag", "value"), [("--cpus-per-run", "-1"),
                                             ("--slurm-time-min", "-5")])
def test_negative_sweep_resources_are_refused(tmp_path, capsys, monkeypatch, flag, value):
    monkeypatch.setenv(CPUS_GRANTED, "2")  # restored after, whatever a sweep sets
    out = tmp_path / "sweep"
    assert sweep_main(["--methods", "random", "--protocols", "mtrl", "--seeds", "0",
                       "--budget", "smoke", "--vector-mode", "sync", "--device", "cpu",
                       "--out", str(out), flag, value]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert f"{flag} must be " in line and f"got {value}" in line


# 9. card versions below 1 ---------------------------------------------------------------
def test_a_protocol_version_below_1_is_refused(card_root, tmp_path, capsys):
    path = card_root / "protocols" / "mtrl-mt10.toml"
    path.write_text(path.read_text().replace("version = 1\n", "version = 0\n", 1))
    out = tmp_path / "runs"
    assert evaluate_main([*RANDOM, "--out", str(out)]) == 2
    assert not out.exists()
    line = refusal(capsys)
    assert "mtrl-mt10.toml: version: must be at least 1, got 0" in line
    with pytest.raises(CardError, match="version: must be at least 1"):
        load_protocol("mtrl-mt10")


# Already refused before this change (these pass on the old code too).
def test_a_method_card_version_below_1_is_refused(card_root, tmp_path, capsys):
    path = card_root / "baselines" / "mtsac.toml"
    text = path.read_text()
    assert "\nversion = " in text
    path.write_text("\n".join("version = 0" if line.startswith("version = ") else line
                              for line in text.splitlines()) + "\n")
    out = tmp_path / "runs"
    assert evaluate_main([*MTSAC, "--out", str(out)]) == 2
    assert "mtsac.toml: version: must be at least 1" in refusal(capsys)
    assert not out.exists()


def test_a_record_naming_a_protocol_alias_is_refused_by_submit(smoke_runs):
    """results/ files records by the card's name: a record that says 'mtrl' (an edit; runs
    write the card's name) would be filed apart from its protocol's."""
    from taco_bench.records.types import Record, load_record
    from taco_bench.submit import check_record, pinned_versions

    smoke_runs.get("random", "mtrl-mt10")
    path = smoke_runs.out / "mtrl-mt10" / "random" / "smoke" / "seed-0" / "result.json"
    record = load_record(path)
    # a rehearsal (a smoke record is otherwise refused for its budget alone)
    assert not any("alias" in p for p in check_record(path, record, pinned_versions(),
                                                      dry_run=True))
    edited = record.to_json()
    edited["protocol"]["name"] = "mtrl"
    problems = check_record(path, Record.from_json(edited), pinned_versions(), dry_run=True)
    assert any("protocol.name: 'mtrl' is an alias of the protocol card 'mtrl-mt10'" in p
               for p in problems)
