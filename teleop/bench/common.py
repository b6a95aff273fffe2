"""What the benchmarks share: the default robot, the config of a live-loop benchmark, the progress printer, and
small measures (children's CPU time, the files' sizes, NaN as None)."""

from __future__ import annotations

import contextlib
import math
import os
import resource
import sys
from pathlib import Path

from teleop.config import load as load_config

DEFAULT_ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "arm7.urdf"


def _bench_config(sets: dict, urdf=None, ee=None):
    """The config of a live-loop benchmark: defaults, `sets`, and the robot when given."""
    if urdf:
        sets["robot.urdf"] = str(urdf)
    if ee:
        sets["robot.ee"] = ee
    return load_config(None, sets)


def _say(prefix: str, progress: bool):
    """A progress printer to stderr (silent when progress is False)."""
    def say(msg: str) -> None:
        if progress:
            print(f"{prefix}: {msg}", file=sys.stderr, flush=True)
    return say


def _nan_none(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def _children_cpu_s() -> float:
    """CPU time (user + system, s) of this process's children that have ended and been waited for."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _file_sizes(folder: Path, names=("run.mcap", "run.rrd")) -> dict:
    return {n: (folder / n).stat().st_size for n in names if (folder / n).is_file()}



@contextlib.contextmanager
def loop_path(name: str):
    """Within: `teleop run` ticks on the Python loop (name "python": TELEOP_LOOP_PYTHON=1, the reference) or on the
    native loop thread (any other name); the variable is given back after."""
    old = os.environ.get("TELEOP_LOOP_PYTHON")
    os.environ["TELEOP_LOOP_PYTHON"] = "1" if name == "python" else "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("TELEOP_LOOP_PYTHON", None)
        else:
            os.environ["TELEOP_LOOP_PYTHON"] = old
