"""Shared fixtures: the repo's robots, and robots from example-robot-data (skipped when it is absent).

- ``arm7``, ``planar2``: a fresh Robot (per test) of configs/robots/{arm7,planar2}.urdf, end-effector
  frame "ee".
- ``panda``: example-robot-data's Panda, end-effector "panda_hand_tcp" (the fingers are frozen);
  ``ur5``: its UR5 (ur5_robot.urdf), end-effector "tool0".
- ``erd_urdf``: a fixture returning ``erd_urdf_path``, so a test can ask for any of its URDFs by their path
  under the robots folder, e.g. ``erd_urdf("ur_description/urdf/ur3_robot.urdf")``; the test is skipped
  when the file is not there. ``erd_robots_dir()`` and ``erd_urdf_path(name)`` can also be imported from
  this module (``from conftest import erd_urdf_path``).
"""

from __future__ import annotations

import importlib.util
import site
import sys
import warnings
from functools import lru_cache
from pathlib import Path

import pytest

with warnings.catch_warnings():  # pinocchio imports hppfcl, which warns that it is now called coal
    warnings.filterwarnings("ignore", "Please update your 'hppfcl' imports", DeprecationWarning)
    import pinocchio  # noqa: F401

from teleop.robot import Robot  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = ROOT / "configs" / "robots"
_ERD_SUBDIR = Path("share") / "example-robot-data" / "robots"


@lru_cache(maxsize=1)
def erd_robots_dir() -> Path | None:
    """example-robot-data's robots folder, or None. Looks where its Python module says, then in the
    cmeel prefix of every site-packages folder, then under sys.prefix (a conda/robotpkg install)."""
    candidates = []
    try:  # the Python module, when installed with it
        import example_robot_data  # type: ignore[import-not-found]

        candidates.append(Path(example_robot_data.getModelPath("panda_description/urdf/panda.urdf")))
    except Exception:
        pass
    spec = importlib.util.find_spec("cmeel")
    roots = [Path(p).parent for p in (spec.submodule_search_locations or [])] if spec else []
    roots += [Path(p) for p in (*site.getsitepackages(), site.getusersitepackages(), *sys.path) if p]
    candidates += [r / "cmeel.prefix" / _ERD_SUBDIR for r in roots]
    candidates += [Path(sys.prefix) / _ERD_SUBDIR, Path(sys.prefix) / "cmeel.prefix" / _ERD_SUBDIR]
    for c in candidates:
        if c.name == "robots" and c.is_dir():
            return c
        if c.is_dir() and (c / "robots").is_dir():  # getModelPath gives the folder above "robots"
            return c / "robots"
    return None


def erd_urdf_path(name: str) -> Path:
    """Path of `name` (relative to example-robot-data's robots folder); pytest.skip when absent."""
    d = erd_robots_dir()
    if d is None:
        pytest.skip("example-robot-data is not installed")
    path = d / name
    if not path.is_file():
        pytest.skip(f"example-robot-data has no {name}")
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

