"""What several test modules share (import it as `from helpers import ...`; tests/ is on sys.path, see conftest):
the CLI's argv, free local ports, the scripted circle the controller tests drive. Fixtures live in conftest.py."""

from __future__ import annotations

import socket
import sys

from teleop.pose import pq_from_se3
from teleop.sources.scripted import ScriptedSource, make_trajectory

TELEOP = [sys.executable, "-m", "teleop.cli"]  # the CLI, in this interpreter (`python -m teleop.cli ...`)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that nothing is bound to now (UDP by default; socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def wait_first_tick(proc) -> str:
    """Read a started `teleop run`'s stderr up to its first-tick line (the recorder may print lines before it);
    returns what was read. Fails with everything it printed when the run ended first."""
    seen = []
    while True:
        line = proc.stderr.readline()
        seen.append(line)
        if "first tick" in line or not line:
            break
    assert "first tick" in line, "".join(seen) + proc.stderr.read()
    return "".join(seen)


def circle_source(robot, q0, clock, mode="absolute", radius=0.1, period=8.0, seed=0) -> ScriptedSource:
    """A 60 Hz scripted circle (+-3 ms jitter) that starts at the end effector of q0, its orientation held."""
    p0, quat0 = pq_from_se3(robot.fk(q0))
    probe = make_trajectory("circle", radius=radius, period_s=period, quat_xyzw=tuple(quat0))
    centre = p0 - probe.offset(0.0)
    tr = make_trajectory("circle", radius=radius, period_s=period, centre=tuple(centre), quat_xyzw=tuple(quat0))
    return ScriptedSource(tr, rate_hz=60.0, jitter_s=0.003, clock=clock, seed=seed, mode=mode)
