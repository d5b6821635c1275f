"""The command line: listing, exit status 2 for unknown names, the random floor end to end."""

from __future__ import annotations

import subprocess
import sys

import pytest

from taco_bench.cli import parse_seeds
from taco_bench.evaluate import main


def test_list_shows_methods_and_protocols(capsys):
    assert main(["--list"]) == 0
    out = capsys.readouterr().out
    assert "random" in out and "mtrl-mt10" in out and "alias: transfer" in out


def test_unknown_method_exits_2_with_suggestion(capsys):
    assert main(["--method", "radnom", "--protocol", "mtrl"]) == 2
    err = capsys.readouterr().err
    assert "unknown method 'radnom'; did you mean 'random'?" in err and "Valid methods:" in err


def test_unknown_protocol_exits_2_with_suggestion(capsys):
    assert main(["--method", "random", "--protocol", "mtrl-mt100"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'mtrl-mt10'?" in err and "transfer-3to1" in err


def test_missing_arguments_exit_2():
    with pytest.raises(SystemExit) as info:
        main(["--method", "random"])
    assert info.value.code == 2


def test_seed_lists():
    assert parse_seeds("0,2,5") == [0, 2, 5]
    assert parse_seeds("0-3") == [0, 1, 2, 3]


@pytest.mark.slow
def test_random_runs_a_protocol_end_to_end(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "taco_bench.evaluate", "--method", "random", "--protocol", "mtrl",
         "--budget", "smoke", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "mean success" in done.stdout and "window-close" in done.stdout


def test_an_absent_cuda_device_is_a_clear_error(capsys, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["--method", "random", "--protocol", "mtrl", "--budget", "smoke",
                 "--device", "cuda", "--out", str(tmp_path)]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


def test_smoke_runs_every_protocol_and_says_what_it_leaves_out():
    from taco_bench.cards.protocols import load_protocol, protocol_names
    from taco_bench.smoke import DUPLICATE_RUNNER, REPRESENTATIVES, smoke_pairs, vector_modes

    pairs, left_out = smoke_pairs()
    assert {protocol for _, protocol in pairs} == set(protocol_names())
    # MT50 (50 tasks): the three only; the MT10 cards whose smoke run is mtrl-mt10's
    # repeat that very run, so one method shows that the card runs
    for protocol in ("mtrl-mt50",):
        assert sorted(m for m, p in pairs if p == protocol) == sorted(REPRESENTATIVES)
        assert "film" in left_out[protocol]
    for protocol in ("mtrl-mt10-30m", "mtrl-mt10-mwplus"):
        assert [m for m, p in pairs if p == protocol] == [DUPLICATE_RUNNER]
        assert "film" in left_out[protocol] and "mtsac" in left_out[protocol]
    assert "mtrl-mt10" not in left_out and ("film", "mtrl-mt10") in pairs
    every, none_left = smoke_pairs(every_pair=True)
    assert not none_left and set(pairs) < set(every)
    assert {(m, p) for p, methods in left_out.items() for m in methods} == set(every) - set(pairs)
    # each kind of protocol runs once through worker processes, the rest in-process
    modes = vector_modes(pairs, "first-async")
    asynchronous = [p for (_, p), mode in zip(pairs, modes) if mode == "async"]
    assert sorted(load_protocol(p).kind for p in asynchronous) == ["mtrl", "transfer"]
    assert vector_modes(pairs, "sync") == ["sync"] * len(pairs)


def test_smoke_jobs_never_run_two_pairs_that_share_a_run_folder_at_once():
    """--jobs N: a transfer run reads its protocol's scratch-method run and shares its
    method's source runs, so the scratch runs come first and each method's transfer
    pairs stay in one job; every pair runs once."""
    from taco_bench.cards.protocols import load_protocol
    from taco_bench.smoke import smoke_pairs, smoke_phases, vector_modes

    pairs = smoke_pairs(every_pair=True)[0]
    phases = smoke_phases(pairs, vector_modes(pairs, "first-async"))
    ran = [(m, p) for phase in phases for job in phase for m, p, _ in job]
    assert sorted(ran) == sorted(pairs)
    kind = {p: load_protocol(p) for _, p in pairs}
    first, then = phases
    scratch = [job for job in first if any(kind[p].kind == "transfer" for _, p, _ in job)]
    assert len(scratch) == 1 and all(m == kind[p].scratch_method for m, p, _ in scratch[0])
    for job in then:
        assert len({m for m, _, _ in job}) == 1
        assert all(kind[p].kind == "transfer" and m != kind[p].scratch_method
                   for m, p, _ in job)


def test_smoke_says_why_it_leaves_methods_out(capsys):
    from taco_bench.smoke import main as smoke_main

    assert smoke_main(["--protocols", "mtrl-mt10-30m,mtrl-mt50", "--list"]) == 0
    out = capsys.readouterr().out
    assert "mtrl-mt10-30m (the same smoke run as mtrl-mt10) runs taco only" in out
    assert "mtrl-mt50 (50 tasks) runs mtsac, mhsac, taco only; not run: care," in out
    assert "taco x mtrl-mt50 (sync)\n" in out and "film x mtrl-mt50" not in out
    assert "mhsac x mtrl-mt50 (async)\n" in out  # the first MTRL pair of the selection


def test_compile_is_refused_in_one_line_where_torch_cannot_compile_for_the_cpu(
        capsys, tmp_path, monkeypatch):
    import torch

    from taco_bench.evaluate import main

    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "DEFAULT")
    assert main(["--method", "mtsac", "--protocol", "mtrl", "--budget", "smoke", "--compile",
                 "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ATEN_CPU_CAPABILITY=default" in err
    assert not (tmp_path / "runs").exists()  # refused before anything is written

