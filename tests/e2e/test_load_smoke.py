"""benchmarks/load.py runs end to end (real API + worker processes) and reports no errors."""

from __future__ import annotations

import subprocess
import sys

from tests.e2e.conftest import ROOT


def test_a_short_load_run_has_no_errors():
    out = subprocess.run(
        [sys.executable, "benchmarks/load.py", "--duration", "3", "--clients", "4", "--backends", "embedded"],
        cwd=ROOT, capture_output=True, text=True, timeout=400,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "mixed load" in out.stdout and "total errors: 0" in out.stdout
