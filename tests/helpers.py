"""What several test modules share (import it as `from helpers import ...`; tests/ is on sys.path, see conftest):
the CLI's argv, free local ports, the scripted circle the controller tests drive, the rows of the live tick on a
simulated clock (live_rows). Fixtures live in conftest.py."""

from __future__ import annotations

import dataclasses
import socket
import sys
from pathlib import Path

import numpy as np

from teleop.pose import pq_from_se3
from teleop.sources.scripted import ScriptedSource, make_trajectory

ROOT = Path(__file__).resolve().parents[1]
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


def live_rows(compiled: bool, overrides: dict, seconds: float, scenario: str | None = None, source=None,
              inhibit_at: int | None = None) -> np.ndarray:
    """The rows `teleop run`'s tick (runner.run's: source poll, Pipeline.step, the row filled) would log over
    `seconds` on a simulated clock (t = k dt), with the Python Pipeline + RowFiller, or with
    teleop.control.pipeline.CompiledPipeline and its rows(); the config's defaults, configs/scenarios/SCENARIO.toml
    and overrides; source(clock, T_ee0) replaces the run's source; after tick inhibit_at, targets are inhibited."""
    from teleop.config import load
    from teleop.control.pipeline import CompiledPipeline, Pipeline
    from teleop.record.rows import RowFiller
    from teleop.schema import row_dtype
    from teleop.runner import Run

    path = ROOT / "configs" / "scenarios" / f"{scenario}.toml" if scenario else None
    cfg = load(path, {k: str(v) for k, v in overrides.items()})
    now = [0.0]
    r = Run.build(cfg, clock=lambda: now[0])
    if source is not None:
        r = dataclasses.replace(r, source=source(lambda: now[0], r.robot.fk(r.q0)))
    shaping = cfg.shaping.to_shaping_config()
    if compiled:
        pipe = CompiledPipeline(r.controller, r.sim, shaping)
        filler = pipe.rows()
    else:
        pipe = Pipeline(r.controller, r.sim, shaping)
        filler = RowFiller(r.robot.nq, r.robot.nv, cfg.ik.method, 0.0, 0)
    filler.t0_mono, filler.t0_ns = 0.25, 1_700_000_000_000_000_000
    dt = 1.0 / cfg.loop.rate_hz
    n = int(round(seconds / dt))
    rows = np.zeros(n, row_dtype(r.robot.nq, r.robot.nv))  # zeros: the assignment below copies fields, not padding
    for k in range(n):
        now[0] = t = k * dt
        target = r.source.poll()
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        rows[k] = filler.fill(k, k + 3, t, 1e-6 * k, 2e-6 * k, target, ref, pipe.state, q, q_cmd, status)
        if inhibit_at is not None and k == inhibit_at:
            pipe.state.inhibit = True
    return rows
