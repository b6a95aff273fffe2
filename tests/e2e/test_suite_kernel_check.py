"""The suite's guard for the compiled kernel (tests/conftest.py). Without the kernel its tests are skipped: with
TELEOP_REQUIRE_KERNEL=1 (set by .ci/run) the run fails at its start and says why, otherwise the run ends with one
line saying how many tests that need the kernel were skipped and why. Real pytest runs in subprocesses, on the
real kernel test files, with the kernel hidden as after a failed build (TELEOP_NO_KERNEL=1)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from teleop.ik import kernel as K

ROOT = Path(__file__).resolve().parents[2]
FILES = ["tests/equivalence/test_kernel.py", "tests/unit/test_mcap_frames.py"]
LINE = "teleop: the compiled C++ kernel is not available"


def _pytest(*args, **env) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k not in ("TELEOP_REQUIRE_KERNEL", "TELEOP_NO_KERNEL")}
    e.update(env)
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-W", "ignore::DeprecationWarning",
                           *args], cwd=ROOT, env=e, capture_output=True, text=True, timeout=600)


def test_a_required_kernel_that_is_missing_fails_the_run_with_the_reason():
    p = _pytest(*FILES, TELEOP_NO_KERNEL="1", TELEOP_REQUIRE_KERNEL="1")
    out = p.stdout + p.stderr
    assert p.returncode == 1, out
    assert ("TELEOP_REQUIRE_KERNEL=1 and the compiled C++ kernel is not available (TELEOP_NO_KERNEL is set): the "
            "kernel's tests would be skipped") in out
    assert not re.search(r"\d+ (passed|skipped|failed)", out), out  # stopped before any test


def test_a_missing_kernel_is_said_in_one_line_with_the_count_of_skipped_tests():
    p = _pytest(*FILES, TELEOP_NO_KERNEL="1")
    assert p.returncode == 0, p.stdout + p.stderr
    lines = [s for s in p.stdout.splitlines() if s.startswith(LINE)]
    assert len(lines) == 1, p.stdout
    m = re.search(r"^(\d+) skipped in ", p.stdout, re.M)
    assert m and int(m.group(1)) > 0, p.stdout
    assert lines[0].startswith(f"{LINE} (TELEOP_NO_KERNEL is set): {m.group(1)} tests that need it were skipped")


@pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")
def test_with_the_kernel_the_required_run_starts_and_says_nothing():
    p = _pytest("--collect-only", *FILES, TELEOP_REQUIRE_KERNEL="1")
    assert p.returncode == 0, p.stdout + p.stderr
    assert LINE not in p.stdout and "TELEOP_REQUIRE_KERNEL" not in p.stdout + p.stderr
    assert re.search(r"^(\d+) tests collected", p.stdout, re.M), p.stdout
