"""The golden updates hold on any x86 CPU with AVX2: where torch runs other kernels in
this process (an AVX-512 machine's), the golden tests skip here, and this runs them in a
child on the kernels their fixtures' inputs were built on (``golden.FIXTURE_KERNELS``),
at their own tolerances. Where this process runs those kernels, they ran here."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from taco_bench.runner import golden

TESTS = Path(__file__).resolve().parent
GOLDEN = sorted(path for path in TESTS.glob("test_golden_*.py")
                if path.name != Path(__file__).name)


def has_avx2() -> bool:
    """Whether the CPU has AVX2 (Linux's flags), the fixtures' kernels' instructions."""
    try:
        return " avx2 " in f" {Path('/proc/cpuinfo').read_text().replace(chr(10), ' ')} "
    except OSError:
        return False


@pytest.mark.slow
def test_the_golden_updates_run_on_their_fixtures_kernels():
    assert GOLDEN, "no golden test modules found"
    if golden.on_fixture_kernels():
        pytest.skip("this process runs the fixtures' kernels: the golden tests ran in it")
    if not has_avx2():
        pytest.skip("this CPU has no AVX2, so no kernels the fixtures' inputs rebuild on")
    child = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider",
         *map(str, GOLDEN)],
        cwd=TESTS.parent, env={**os.environ, **golden.FIXTURE_KERNELS_ENV},
        capture_output=True, text=True, timeout=1800)
    said = child.stdout[-6000:] + child.stderr[-2000:]
    assert child.returncode == 0, said
    # the child ran them, not skipped them again: its kernels are the fixtures'
    assert "rebuild bit for bit" not in said and " passed" in said, said
