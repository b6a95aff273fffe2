"""Shared fixtures: the repo's robots, and robots from example-robot-data (the [robots] extra).

- ``arm7``, ``planar2``: a fresh Robot (per test) of configs/robots/{arm7,planar2}.urdf, end-effector
  frame "ee".
- ``panda``: example-robot-data's Panda, end-effector "panda_hand_tcp" (the fingers are frozen);
  ``ur5``: its UR5 (ur5_robot.urdf), end-effector "tool0".
- ``erd_urdf``: a fixture returning ``erd_urdf_path``, so a test can ask for any of its URDFs by their path
  under the robots folder, e.g. ``erd_urdf("ur_description/urdf/ur3_robot.urdf")``; the test fails when the
  package or the file is not there (example-robot-data is pinned in the [robots] extra that `make test`
  installs). ``erd_robots_dir()`` (teleop.robots' lookup) and ``erd_urdf_path(name)`` can also be imported from
  this module (``from conftest import erd_urdf_path``).
- ``NO_RT`` (``--set loop.realtime=false``, for the argv of `teleop run`) and ``NO_RT_SET``
  (``loop.realtime=false``, for ``config.load`` overrides): every run a test starts sets loop.realtime (the
  benchmarks: ``realtime=False``, ``--realtime false``), false but in the tests of that feature
  (tests/e2e/test_realtime.py, test_loop.py's test_realtime_obtained_or_reported_and_restored). CI runs as root,
  where the default ("auto") makes each run's loop a SCHED_FIFO thread with its memory locked: tests running
  side by side would compete as FIFO threads on one CPU.

The compiled kernel: without it (a failed build, TELEOP_NO_KERNEL=1) its tests are skipped and the run ends with
one line saying so and why (kernel_summary_line). With TELEOP_REQUIRE_KERNEL=1 (set by .ci/run) a missing
kernel fails the run at its start instead, with that reason (REQUIRE_KERNEL_MESSAGE).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

with warnings.catch_warnings():  # pinocchio imports hppfcl, which warns that it is now called coal
    warnings.filterwarnings("ignore", "Please update your 'hppfcl' imports", DeprecationWarning)
    import pinocchio  # noqa: F401

from teleop.ik import kernel as _kernel_mod  # noqa: E402
from teleop.robot import Robot  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "configs" / "robots"
NO_RT_SET = "loop.realtime=false"
NO_RT = ("--set", NO_RT_SET)


REQUIRE_KERNEL_MESSAGE = "TELEOP_REQUIRE_KERNEL=1 and the compiled C++ kernel is not available"


def _env_on(name: str) -> bool:
    import os
    return os.environ.get(name, "") not in ("", "0")


# The kind of each test: its folder (tests/unit, tests/equivalence: the kernel against the numpy reference,
# tests/e2e: the teleop command in subprocesses, whole runs), as pytest markers declared in pyproject.toml; the
# encoder-equivalence and soak modules are named.
FOLDER_KINDS = {"e2e": "e2e", "equivalence": "equivalence"}
MODULE_KINDS = {"test_mcap_frames": "equivalence", "test_security_soak": "soak", "test_fuzz_stream": "soak"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = Path(str(item.fspath))
        for kind in {FOLDER_KINDS.get(path.parent.name), MODULE_KINDS.get(path.stem)} - {None}:
            item.add_marker(kind)


def pytest_sessionstart(session):
    """TELEOP_REQUIRE_KERNEL=1 (CI): no kernel, no run — its tests would be skipped without a trace."""
    if _env_on("TELEOP_REQUIRE_KERNEL") and not _kernel_mod.available():
        pytest.exit(f"{REQUIRE_KERNEL_MESSAGE} ({_kernel_mod.UNAVAILABLE}): the kernel's tests would be skipped. "
                    "Build it with `pip install -e .` (a C++17 compiler and CMake; see the Makefile's setup), or "
                    "unset TELEOP_REQUIRE_KERNEL to test the numpy path only", returncode=1)


def kernel_summary_line(skipped: int) -> str:
    return (f"teleop: the compiled C++ kernel is not available ({_kernel_mod.UNAVAILABLE}): {skipped} tests that "
            "need it were skipped (test_kernel*.py, test_mcap_frames.py, ...), only the numpy path was tested; "
            "TELEOP_REQUIRE_KERNEL=1 makes this an error")


def pytest_terminal_summary(terminalreporter):
    if _kernel_mod.available():
        return
    skipped = 0
    for rep in terminalreporter.stats.get("skipped", []):
        longrepr = getattr(rep, "longrepr", None)
        reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
        skipped += "kernel" in str(reason).lower()
    terminalreporter.write_line(kernel_summary_line(skipped), yellow=True, bold=True)


def erd_robots_dir() -> Path | None:
    """example-robot-data's robots folder (teleop.robots.erd_robots_dir: found through the installed
    distribution's file list), or None when it is not installed."""
    from teleop.errors import RobotModelError
    from teleop.robots import erd_robots_dir as robots_dir

    try:
        return robots_dir()
    except RobotModelError:
        return None


def erd_urdf_path(name: str) -> Path:
    """Path of `name` (relative to example-robot-data's robots folder); pytest.fail when absent (it is pinned
    in the [robots] extra that `make test` installs: a missing one is a broken install, not a reason to test less)."""
    d = erd_robots_dir()
    if d is None:
        from teleop.robots import missing_extra_message

        pytest.fail(missing_extra_message("the tests"))
    path = d / name
    if not path.is_file():
        pytest.fail(f"example-robot-data has no {name}")
    return path


@pytest.fixture
def erd_urdf():
    return erd_urdf_path


@pytest.fixture
def arm7() -> Robot:
    return Robot.from_urdf(ROBOTS / "arm7.urdf", "ee")


@pytest.fixture
def planar2() -> Robot:
    return Robot.from_urdf(ROBOTS / "planar2.urdf", "ee")


@pytest.fixture
def panda() -> Robot:
    return Robot.from_urdf(erd_urdf_path("panda_description/urdf/panda.urdf"), "panda_hand_tcp")


@pytest.fixture
def ur5() -> Robot:
    return Robot.from_urdf(erd_urdf_path("ur_description/urdf/ur5_robot.urdf"), "tool0")

