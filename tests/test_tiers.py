"""The test tiers' process counts (tests/conftest.py ``pytest_configure``).

addopts runs the fast suite on two workers (``-n 2``); the slow tier must run one test at a time
unless asked otherwise: two of its multi-process training runs side by side on two cores take
twice as long each and can pass their timeouts.  Bugs caught: the hook gone (``-m slow`` would
start two workers), the hook overriding a ``-n`` the user gave on the command line.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("args, workers", [(["-m", "slow"], False), (["-m", "slow", "-n", "2"], True)],
                         ids=["slow-tier-one-process", "explicit-n-kept"])
def test_the_slow_tier_runs_in_one_process_unless_told(args, workers):
    # select nothing (-k matches no test), so only the session's set-up runs
    out = subprocess.run([sys.executable, "-m", "pytest", "tests/test_docs.py", *args, "-k", "zzz_no_such_test"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 5, out.stdout + out.stderr  # 5: no tests collected/selected
    assert ("created: 2/2 workers" in out.stdout) is workers, out.stdout
