"""The kernel's Pipeline (teleop.ik.kernel._kernel.Pipeline: the compiled shaping, the kernel tick and the
C++ port of teleop.sim.SimulatedArm, writing one log row per tick as teleop.record.rows.RowFiller does)
against the Python loop it replaces in teleop.replay (teleop.control.pipeline.Pipeline + RowFiller, chosen
with TELEOP_REPLAY_PYTHON=1): the same bits, end to end and per part.

Logs are made as `teleop run` makes them, offline: Run.build's controller, arm and source on a simulated
clock (t = k dt), teleop.control.pipeline.Pipeline, RowFiller and the run's recorder (make_recorder, its
sinks fed with Recorder.write_all), so the recording is on the Python path the claim is held against.

1. Rows: each log replayed twice, compiled and with TELEOP_REPLAY_PYTHON=1 (out_dir each): the per-tick
   arrays of both reports bit for bit (NaN-aware), both reports bit-identical to the recording, and the two
   written run.mcap read back (load_log) field for field; and the rows themselves, byte for byte, straight
   from the compiled run and from the Python loop with RowFiller (every field, padding included).
   Robots: arm7, planar2, UR5 and Panda (example-robot-data), tests/urdf/messy.urdf (a continuous joint:
   the sim's non-vector-space path). Methods dls, pinv, gd-bb (3 steps a tick), transpose. Scenarios:
   hand_90hz and phone_30hz (One Euro, noise, losses, bursts), singular_reach, unreachable, jumps (4 Hz
   targets: held references), joint-limit hits, a lagging arm (sim.lag_tau_s), a relative (clutch) stream
   with engage toggles, session and mode changes and a silence (hold, halt, re-engage), a live run that
   inhibited its targets (summary.json), and a summary.json claiming an inhibit the recording did not make
   (both replays then diverge from the recording at the same tick). What-ifs: compiled = Python too.
2. The sim alone: the Python SimulatedArm fed the compiled run's q_cmd gives its measured q bit for bit; and
   a sim slower and narrower than the controller expects (limits scaled down, ranges shrunk, with and
   without a lag): the arm saturates, brakes and stops at its limits, compiled against Python.
3. Errors: Pipeline.run / set_rows / set_sim refuse bad arrays with TypeError / ValueError, and a refused
   call leaves the pipeline as it was; set_rows refuses offsets that do not fit its template, run() a
   target index below -1; Pipeline.q / .v read the arm's final state.
Counts and values only, never timing.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from helpers import live_rows
from teleop.ik import kernel as K

pytestmark = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"
PER_TICK = ("q", "q_cmd", "v_cmd")
PER_TICK_SIDES = ("status", "ctl_mode", "iterations", "err_pos_m", "err_rot_rad")


# ================================================================================= making logs
def _bits(a) -> np.ndarray:
    """The bits of a float array (NaN-aware equality), or the array itself for integers / bytes."""
    a = np.ascontiguousarray(a)
    return a.view(np.uint64) if a.dtype == np.float64 else a


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(_bits(a), _bits(b))


class ClutchSource:
    """A relative (clutch) operator on the simulated clock, 50 Hz: session "left" engaged, released, engaged
    again; a short gap; session "right" (another device: its poses offset by metres); absolute targets at
    the initial end-effector pose; "right" relative again (a mode change back); a silence long enough to
    halt; "left" again (re-engage after the halt)."""

    RATE = 50.0

    def __init__(self, clock, T_ee0):
        from teleop.pose import pq_from_se3
        self.clock = clock
        self.p0, self.q0 = (np.asarray(x, float) for x in pq_from_se3(T_ee0))
        self.next_t = 0.0
        self.seq: dict = {}
        self.counts = {"relative": 0, "absolute": 0, "released": 0}

    # (until t, then: session, mode, engaged, position offset; None: silence)
    PHASES = ((0.5, ("left", "relative", True, 0.0)), (0.7, ("left", "relative", False, 0.0)),
              (1.2, ("left", "relative", True, 0.0)), (1.26, None), (1.8, ("right", "relative", True, 3.0)),
              (2.2, ("right", "absolute", True, 0.0)), (2.6, ("right", "relative", True, 3.0)), (3.3, None),
              (math.inf, ("left", "relative", True, 0.0)))

    def _phase(self, t):
        return next(ph for until, ph in self.PHASES if t < until)

    def poll(self):
        from teleop.target import Target
        t = self.clock()
        if t + 1e-12 < self.next_t:
            return None
        self.next_t += 1.0 / self.RATE
        ph = self._phase(t)
        if ph is None:
            return None
        session, mode, engaged, offset = ph
        if mode == "absolute":
            p, quat = self.p0.copy(), self.q0.copy()
        else:
            a = 0.25 * math.sin(2 * math.pi * t / 1.7)
            p = np.array([offset + 0.05 * math.sin(2 * math.pi * t / 1.3), 0.03 * (1 - math.cos(2 * math.pi * t)),
                          0.02 * math.sin(2 * math.pi * t / 0.9)])
            quat = np.array([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)])
        self.seq[session] = self.seq.get(session, 0) + 1
        self.counts["released" if not engaged else mode] += 1
        p.flags.writeable = quat.flags.writeable = False
        return Target(session, self.seq[session], t, t, mode, engaged, p, quat)

    def close(self):
        pass


def make_log(folder: Path, overrides: dict, seconds: float, scenario: str | None = None, source=None,
             inhibit_at: int | None = None, claim_inhibit_at: int | None = None):
    """A run as `teleop run --out folder` records it, on a simulated clock: Run.build, Pipeline, RowFiller
    and the run's recorder (its sinks, offline). inhibit_at: after that tick the run inhibits its targets, as
    live after a log failure, and summary.json says so; claim_inhibit_at: summary.json says so, the run did
    not (a replay then inhibits where the recording did not). Returns load_log(folder)."""
    from teleop.config import load
    from teleop.control.pipeline import Pipeline
    from teleop.record.rows import RowFiller
    from teleop.schema import row_dtype
    from teleop.record.log import load_log
    from teleop.runner import Run, make_recorder

    values = {"record.rerun": False, **overrides}
    cfg = load(SCENARIOS / f"{scenario}.toml" if scenario else None, {k: str(v) for k, v in values.items()})
    now = [0.0]
    r = Run.build(cfg, clock=lambda: now[0])
    if source is not None:
        r = dataclasses.replace(r, source=source(lambda: now[0], r.robot.fk(r.q0)))
    pipe = Pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    dt = 1.0 / cfg.loop.rate_hz
    n = int(round(seconds / dt))
    t0_ns = 1_700_000_000_000_000_000
    filler = RowFiller(r.robot.nq, r.robot.nv, cfg.ik.method, 0.0, t0_ns)
    rows = np.empty(n, row_dtype(r.robot.nq, r.robot.nv))
    for k in range(n):
        now[0] = t = k * dt
        target = r.source.poll()
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        rows[k] = filler.fill(k, k, t, math.nan, math.nan, target, ref, pipe.state, q, q_cmd, status)
        if inhibit_at is not None and k == inhibit_at:
            pipe.state.inhibit = True
    rec = make_recorder(r, folder)
    rec.meta["t0_unix_ns"] = t0_ns
    report = rec.write_all(rows)
    assert report["written"] == n and not report["sink_errors"], report
    claim = inhibit_at if inhibit_at is not None else claim_inhibit_at
    if claim is not None:
        (folder / "summary.json").write_text(json.dumps({"events": {"log_failed_tick": claim}}))
    log = load_log(folder)
    assert log.ticks == n and log.finalized and log.warnings == []
    log.source = r.source  # for the cases' own checks
    return log


def _erd(name: str) -> str:
    from conftest import erd_urdf_path
    return str(erd_urdf_path(name))


FAST = {"source.period_s": 2.0}  # a figure-8 in 2 s: velocity-clamped ticks
MID7 = [0.0, 0.0, 0.0, -1.5708, 0.0, 1.8675, 0.0]
CASES = {
    "arm7-dls": dict(overrides=FAST, seconds=2.0),
    "arm7-pinv": dict(overrides={**FAST, "ik.method": "pinv"}, seconds=1.5),
    "arm7-gd-bb": dict(overrides={**FAST, "ik.method": "gd-bb", "ik.steps_per_tick": 3}, seconds=1.5),
    "arm7-transpose-500hz": dict(overrides={"ik.method": "transpose", "loop.rate_hz": 500.0}, seconds=1.5),
    "arm7-lag": dict(overrides={**FAST, "sim.lag_tau_s": 0.03, "source.jitter_s": 0.0}, seconds=1.5),
    # joint2 started 0.06 rad from its upper limit, a wide fast figure-8: the joint-limit status
    "arm7-joint-limit": dict(overrides={"robot.q0": str([*MID7[:1], 1.7, *MID7[2:]]), "source.amplitude_m": 0.15,
                                        "source.period_s": 2.0}, seconds=2.0),
    "hand_90hz": dict(scenario="hand_90hz", seconds=2.0),
    "phone_30hz": dict(scenario="phone_30hz", overrides={"source.seed": 8}, seconds=3.0),  # seed 8: losses too
    "singular_reach": dict(scenario="singular_reach", seconds=3.0),
    "unreachable": dict(scenario="unreachable", seconds=3.0),
    "jumps": dict(scenario="jumps", seconds=3.0),
    "planar2": dict(overrides={"robot.urdf": "configs/robots/planar2.urdf", "robot.ee": "ee",
                               "source.trajectory": "circle", "source.radius_m": 0.05}, seconds=1.5),
    "messy-continuous": dict(overrides={"robot.urdf": str(ROOT / "tests/urdf/messy.urdf"), "robot.ee": "tool",
                                        "source.trajectory": "circle", "source.radius_m": 0.03,
                                        "source.period_s": 1.5}, seconds=2.0),
    "ur5": dict(overrides={"robot.ee": "tool0", "source.period_s": 3.0,
                           "robot.q0": "[0.0, -1.57, 1.57, -1.57, -1.57, 0.0]"},
                erd="ur_description/urdf/ur5_robot.urdf", seconds=1.5),
    "panda-gd-bb": dict(overrides={"robot.ee": "panda_hand_tcp", "ik.method": "gd-bb", "source.period_s": 3.0},
                        erd="panda_description/urdf/panda.urdf", seconds=1.5),
    "clutch": dict(source=ClutchSource, seconds=3.6),
    "inhibited": dict(overrides=FAST, seconds=1.5, inhibit_at=640),
    # summary.json says the log failed at tick 704, the recording went on: the replays inhibit from there
    "inhibit-not-recorded": dict(overrides=FAST, seconds=1.5, claim_inhibit_at=704),
}
DIVERGES = {"inhibit-not-recorded": 705}  # cases whose replays differ from the recording, from this tick


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The case's log, made once per module."""
    base = tmp_path_factory.mktemp("pipeline_logs")
    made: dict = {}

    def get(name):
        if name not in made:
            spec = dict(CASES[name])
            over = dict(spec.pop("overrides", {}))
            if "erd" in spec:
                over["robot.urdf"] = _erd(spec.pop("erd"))
            made[name] = make_log(base / name, over, **spec)
        return made[name]

    return get


def _both(log, tmp_path, monkeypatch):
    """replay(log) compiled and on the Python loop, each into its own run folder."""
    from teleop.replay import replay
    monkeypatch.delenv("TELEOP_REPLAY_PYTHON", raising=False)
    rc = replay(log, out_dir=tmp_path / "compiled")
    monkeypatch.setenv("TELEOP_REPLAY_PYTHON", "1")
    rp = replay(log, out_dir=tmp_path / "python")
    monkeypatch.delenv("TELEOP_REPLAY_PYTHON")
    return rc, rp


# ================================================================================= 1. rows, end to end
@pytest.mark.parametrize("name", list(CASES))
def test_compiled_replay_is_the_python_replay_bit_for_bit(name, logs, tmp_path, monkeypatch):
    from teleop.record.log import load_log
    log = logs(name)
    rc, rp = _both(log, tmp_path, monkeypatch)
    n = log.ticks
    # the report's per-tick arrays, bit for bit
    for f in PER_TICK:
        assert _same_bits(rc["per_tick"][f], rp["per_tick"][f]), f
    for f in PER_TICK_SIDES:
        assert _same_bits(rc["per_tick"][f]["replayed"], rp["per_tick"][f]["replayed"]), f
    assert len(rc["per_tick"]["q"]) == n
    # both bit-identical to the recording (made on the Python path), or both diverging at the same tick
    for r in (rc, rp):
        assert r["record"]["written"] == n and r["record"]["drops"] == 0 and not r["record"]["sink_errors"]
        if name in DIVERGES:
            assert not r["bit_identical"] and r["first_diff_tick"] == DIVERGES[name]
            continue
        assert r["bit_identical"] is True, (r["first_diff_tick"], {k: v for k, v in r["fields"].items()
                                                                    if v["differing_ticks"]})
        assert r["first_diff_tick"] is None and r["max_abs_dq"] == 0.0 and r["max_abs_dq_cmd"] == 0.0
    assert rc["fields"] == rp["fields"]
    assert rc["comparison"] == rp["comparison"]
    # the two written logs, field for field
    a, b = load_log(tmp_path / "compiled"), load_log(tmp_path / "python")
    assert a.ticks == b.ticks == n and a.finalized and b.finalized
    fields = [f.name for f in dataclasses.fields(a) if isinstance(getattr(a, f.name), np.ndarray)]
    assert {"q_joint", "q_cmd_joint", "v_cmd", "status", "goal_p", "ref_p", "ee_p", "err", "stamp_ns"} <= set(fields)
    for f in fields:
        assert _same_bits(getattr(a, f), getattr(b, f)), f
        if f not in ("q0", "input_ticks", "lateness_s", "compute_s") and name not in DIVERGES:  # nan there
            assert _same_bits(getattr(a, f), getattr(log, f)), f
    assert a.inputs.keys() == b.inputs.keys() == log.inputs.keys()
    for k, t in a.inputs.items():
        u = b.inputs[k]
        assert (t.session, t.seq, t.mode, t.engaged, t.receive_time_s) == (u.session, u.seq, u.mode, u.engaged,
                                                                             u.receive_time_s)
        assert _same_bits(t.position_m, u.position_m) and _same_bits(t.quat_xyzw, u.quat_xyzw)


def _parts(log):
    """(cfg, robot, Controller, SimulatedArm) as teleop.replay.replay builds them for this log."""
    from teleop.control.controller import Controller
    from teleop.replay import resolve_config
    from teleop.robot import Robot
    from teleop.runner import controller_params
    from teleop.sim import SimulatedArm
    cfg, _ = resolve_config(log)
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(log.freeze))
    ctl = Controller(robot, controller_params(cfg), q_rest=np.asarray(cfg.ik.q_rest or log.q0, float))
    sim = SimulatedArm(robot, log.q0.copy(), 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
    assert ctl.kernel is not None
    return cfg, robot, ctl, sim


def compiled_rows(log, ctl, sim, cfg, robot) -> np.ndarray:
    from teleop.replay_compiled import compiled_pipeline
    prepare = compiled_pipeline(ctl, sim, cfg, log, robot)
    assert prepare is not None
    rows, produce = prepare(log)
    produce(0, len(rows))
    return rows


def test_blocks_give_the_rows_of_one_run(logs):
    """The replay in blocks (run_range, the pipeline's state carried over), in shared memory, as replay --out
    runs it while the sinks write: the rows of one call, byte for byte."""
    from teleop.replay_compiled import compiled_pipeline
    log = logs("clutch")
    cfg, robot, ctl, sim = _parts(log)
    whole = compiled_rows(log, ctl, sim, cfg, robot)
    cfg, robot, ctl, sim = _parts(log)
    rows, produce = compiled_pipeline(ctl, sim, cfg, log, robot)(log, shared=True)
    n = len(rows)
    for begin in range(0, n, 777):
        produce(begin, min(n, begin + 777))
    assert rows.tobytes() == whole.tobytes()


def python_rows(log, ctl, sim, cfg, robot) -> np.ndarray:
    """The Python loop of teleop.replay.replay (Pipeline, ReplaySource, RowFiller), its rows kept."""
    from teleop.control.pipeline import Pipeline
    from teleop.record.rows import RowFiller
    from teleop.schema import row_dtype
    from teleop.sources.replay import ReplaySource
    pipe = Pipeline(ctl, sim, cfg.shaping.to_shaping_config())
    src = ReplaySource(log)
    filler = RowFiller(robot.nq, robot.nv, cfg.ik.method, float(log.deadline_s[0]), int(log.stamp_ns[0]))
    rows = np.zeros(log.ticks, row_dtype(robot.nq, robot.nv))  # its padding zero, as empty_row's
    for i in range(log.ticks):
        target = src.poll()
        q = pipe.q
        t = float(log.deadline_s[i])
        ref, q_cmd, st = pipe.step(target, t)
        rows[i] = filler.fill(i, int(log.deadline_index[i]), t, math.nan, math.nan, target, ref, pipe.state, q,
                              q_cmd, st)
        if log.inhibit_tick is not None and int(log.tick[i]) == log.inhibit_tick and not pipe.state.inhibit:
            pipe.state.inhibit = True
    return rows


def _first_row_difference(a: np.ndarray, b: np.ndarray):
    """(tick, field) of the first byte difference between two row arrays, or None."""
    for i in range(len(a)):
        if a[i].tobytes() != b[i].tobytes():
            bad = [f for f in a.dtype.names if a[i][f].tobytes() != b[i][f].tobytes()]
            return i, bad
    return None


@pytest.mark.parametrize("name", list(CASES))
def test_rows_byte_for_byte(name, logs):
    """Every field of every row (the target's, the reference's, the goal's, the poses, the error, padding
    included): the compiled run's RowWriter against RowFiller on the Python loop."""
    log = logs(name)
    cfg, robot, ctl, sim = _parts(log)
    rc = compiled_rows(log, ctl, sim, cfg, robot)
    cfg, robot, ctl, sim = _parts(log)
    rp = python_rows(log, ctl, sim, cfg, robot)
    assert rc.dtype == rp.dtype and len(rc) == len(rp) == log.ticks
    assert _first_row_difference(rc, rp) is None
    assert rc.tobytes() == rp.tobytes()


@pytest.mark.parametrize("name,overrides", [
    ("arm7-dls", ["ik.method=pinv"]), ("arm7-dls", ["ik.method=gd-bb", "ik.steps_per_tick=2"]),
    ("clutch", ["shaping.filter=one-euro", "shaping.filter_order=3", "shaping.filter_lead=0.5"]),
    ("phone_30hz", ["shaping.filter=none", "sim.lag_tau_s=0.01"]), ("messy-continuous", ["ik.damping=0.05"]),
    ("jumps", ["safety.hold_after_s=0.05", "safety.halt_after_s=0.2"]),
])
def test_what_ifs_compiled_and_python(name, overrides, logs, monkeypatch):
    """A what-if (another method, filter, lag, damping, safety timing) is no longer the recording, but the
    compiled and the Python replays of it are still the same bits."""
    from teleop.replay import replay
    log = logs(name)
    monkeypatch.delenv("TELEOP_REPLAY_PYTHON", raising=False)
    rc = replay(log, overrides)
    monkeypatch.setenv("TELEOP_REPLAY_PYTHON", "1")
    rp = replay(log, overrides)
    assert rc["what_if"] and rp["what_if"] and not rc["bit_identical"]
    for f in PER_TICK:
        assert _same_bits(rc["per_tick"][f], rp["per_tick"][f]), f
    for f in PER_TICK_SIDES:
        assert _same_bits(rc["per_tick"][f]["replayed"], rp["per_tick"][f]["replayed"]), f
    assert rc["fields"] == rp["fields"] and rc["comparison"] == rp["comparison"]


def _status_counts(log) -> dict:
    from teleop.control.controller import Status
    return {Status(int(k)).label: int(c) for k, c in zip(*np.unique(log.status, return_counts=True))}


def test_the_cases_reach_what_they_are_there_for(logs):
    """Each log holds the situation its case is named for (so the bit-for-bit tests above cover it)."""
    from teleop.schema import REF_KINDS
    seen = {}
    for name in CASES:
        log = logs(name)
        st = _status_counts(log)
        kinds = {REF_KINDS[k]: int(c) for k, c in zip(*np.unique(log.ref_kind, return_counts=True))}
        seen[name] = st
        assert log.q_exact == (log.nq == log.nv)
        if name in ("arm7-dls", "arm7-pinv", "arm7-gd-bb", "arm7-lag", "panda-gd-bb", "ur5"):
            assert st.get("velocity-clamped", 0) > 0.5 * log.ticks, (name, st)
        if name.endswith("gd-bb"):
            assert log.method == "gd-bb"
        if name == "arm7-gd-bb":
            assert log.iterations.max() == 3
        if name == "arm7-pinv":
            assert log.method == "pinv"
        if name == "arm7-transpose-500hz":
            assert log.rate_hz == 500.0 and log.method == "transpose"
        if name == "arm7-lag":
            assert log.config.sim.lag_tau_s == 0.03
        if name == "arm7-joint-limit":
            assert st.get("joint-limit", 0) > 100, st
        if name in ("hand_90hz", "phone_30hz"):
            assert log.config.shaping.filter == "one-euro" and log.config.source.noise_m > 0
            assert kinds["extrapolated"] > 0
        if name == "phone_30hz":
            c = log.source.counters
            assert c.lost > 0 and c.superseded > 0 and c.returned == len(log.inputs)
        if name == "singular_reach":
            assert st.get("singular-slowdown", 0) > 100 and st.get("singular-halt", 0) > 100, st
        if name == "unreachable":
            assert st.get("singular-halt", 0) > 1000 and np.nanmax(log.err_pos_m) > 0.3, st
        if name == "jumps":
            assert kinds["held"] > 0.5 * log.ticks and len(log.inputs) == 12
        if name == "planar2":
            assert (log.nq, log.nv) == (2, 2)
        if name == "messy-continuous":
            assert (log.nq, log.nv) == (5, 4) and np.ptp(log.q_joint[:, 0]) > 0.01  # the continuous joint moved
        if name == "clutch":
            ins = [log.inputs[k] for k in sorted(log.inputs)]
            assert {t.session for t in ins} == {"left", "right"}
            assert {t.mode for t in ins} == {"relative", "absolute"} and sum(not t.engaged for t in ins) >= 5
            assert st.get("stale-hold", 0) > 100 and st.get("halted", 0) > 100, st
            assert log.ctl_mode[-1] == 0  # re-engaged after the halt, tracking again
        if name == "inhibit-not-recorded":
            assert log.inhibit_tick == 704 and np.all(log.ctl_mode[1:] == 0)
        if name == "inhibited":
            assert log.inhibit_tick == 640
            assert np.all(log.ctl_mode[1:641] == 0) and np.all(log.ctl_mode[642:] != 0)
    assert len(seen) >= len(CASES) - 2


# ================================================================================= 2. the simulated arm
from teleop.replay_compiled import run_args  # noqa: E402  (the replay's own set-up)
from teleop.control.pipeline import kernel_pipeline as _kernel_pipeline  # noqa: E402


def kernel_pipeline(ctl, sim, cfg, robot):
    return _kernel_pipeline(ctl, sim, cfg.shaping.to_shaping_config())


def _first_differing_tick(a: np.ndarray, b: np.ndarray):
    d = np.flatnonzero((_bits(a) != _bits(b)).reshape(len(a), -1).any(axis=1))
    return None if not len(d) else int(d[0])


@pytest.mark.parametrize("name", ["arm7-dls", "arm7-lag", "arm7-joint-limit", "messy-continuous", "clutch",
                                  "unreachable", "ur5"])
def test_python_sim_fed_the_compiled_commands_measures_the_compiled_q(name, logs):
    """The sim alone: a Python SimulatedArm stepped with the compiled run's q_cmd, tick by tick, measures the
    compiled run's q (the C++ SimArm's output) bit for bit."""
    from teleop.sim import SimulatedArm
    log = logs(name)
    cfg, robot, ctl, sim = _parts(log)
    pl, offsets, template, dt = kernel_pipeline(ctl, sim, cfg, robot)
    pl.set_rows(offsets, template, float(log.deadline_s[0]), int(log.stamp_ns[0]))
    rows = np.empty(log.ticks, dt)
    assert pl.run(*run_args(pl, log), rows) == log.ticks
    assert rows.tobytes() == compiled_rows(log, *_parts(log)[2:], cfg, robot).tobytes()  # = replay's
    arm = SimulatedArm(robot, log.q0.copy(), 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
    qs = np.empty((log.ticks, robot.nq))
    for i in range(log.ticks):
        qs[i] = arm.q
        arm.step(rows["q_cmd"][i])
    assert _first_differing_tick(qs, rows["q"]) is None
    assert np.ptp(rows["q"], axis=0).max() > 0.01  # it moved


def _slow_sim(robot_ctl, log, cfg, v_scale=0.4, a_scale=0.25, shrink=0.05, lag=0.02):
    """A SimulatedArm (of the same URDF) slower and narrower than the controller expects: its velocity and
    acceleration limits scaled down and its joint ranges shrunk by `shrink` rad at both ends, with a lag."""
    from teleop.robot import Robot
    from teleop.sim import SimulatedArm
    r = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(log.freeze))
    r.velocity_limit = robot_ctl.velocity_limit * v_scale
    r.acceleration_limit = robot_ctl.acceleration_limit * a_scale
    b = np.isfinite(r.lower)
    r.lower = np.where(b, r.lower + shrink, r.lower)
    r.upper = np.where(b, r.upper - shrink, r.upper)
    return SimulatedArm(r, log.q0.copy(), 1.0 / cfg.loop.rate_hz, lag), r


@pytest.mark.parametrize("name", ["arm7-joint-limit", "messy-continuous", "clutch", "unreachable"])
@pytest.mark.parametrize("lag", [0.0, 0.02])
def test_a_saturating_sim_compiled_and_python(name, lag, logs):
    """An arm that cannot follow (velocity 0.4x, acceleration 0.25x, ranges 0.05 rad narrower than the
    controller's, with or without a lag): the sim saturates, brakes and sits at its limits; the compiled run
    (the C++ SimArm, its constants read off this SimulatedArm) and the Python loop give the same rows."""
    log = logs(name)
    cfg, robot, ctl, _ = _parts(log)
    sim, srobot = _slow_sim(robot, log, cfg, lag=lag)
    rc = compiled_rows(log, ctl, sim, cfg, robot)
    cfg, robot, ctl, _ = _parts(log)
    sim, srobot = _slow_sim(robot, log, cfg, lag=lag)
    rp = python_rows(log, ctl, sim, cfg, robot)
    bad = _first_row_difference(rc, rp)
    assert bad is None, f"first differing tick {bad[0]}, fields {bad[1]}"
    assert rc.tobytes() == rp.tobytes()
    # the branches were taken: ticks where the arm did not move at the lag's v_des (a limit bound), at the
    # speed limit, at the acceleration limit; commands beyond the narrowed range and the arm stopped on it
    q, qc, dt = rc["q"], rc["q_cmd"], 1.0 / cfg.loop.rate_hz
    v = np.stack([srobot.difference(q[i], q[i + 1]) for i in range(len(q) - 1)]) / dt
    e = np.stack([srobot.difference(q[i], np.clip(qc[i], srobot.lower, srobot.upper)) for i in range(len(q) - 1)])
    v_des = e * (sim.beta / dt)
    bound = int((np.abs(v - v_des) > 1e-6 * (1 + np.abs(v_des))).any(axis=1).sum())
    at_vmax = int((np.abs(v) >= srobot.velocity_limit * (1 - 1e-9)).any(axis=1).sum())
    at_amax = int((np.abs(np.diff(v, axis=0)) >= srobot.acceleration_limit * dt * (1 - 1e-6)).any(axis=1).sum())
    iq = srobot.limit_q_idx
    at_limit = int(((q[:, iq] == srobot.lower[iq]) | (q[:, iq] == srobot.upper[iq])).any(axis=1).sum())
    beyond = int(((qc[:, iq] < srobot.lower[iq]) | (qc[:, iq] > srobot.upper[iq])).any(axis=1).sum())
    assert bound > 0
    if lag == 0.0:
        assert bound > 0.3 * log.ticks and at_vmax > 100 and at_amax > 500, (bound, at_vmax, at_amax)
    if name == "arm7-joint-limit" and lag == 0.0:
        assert at_limit > 1000 and beyond > 1000, (at_limit, beyond)
    assert _first_differing_tick(rc["q"], log.q) is not None  # not the recorded arm: another sim


# ================================================================================= 3. refused calls
@pytest.fixture
def rig(logs):
    """A set-up kernel Pipeline over the arm7-dls log, its run arguments and a rows array."""
    log = logs("arm7-dls")
    cfg, robot, ctl, sim = _parts(log)
    pl, offsets, template, dt = kernel_pipeline(ctl, sim, cfg, robot)
    pl.set_rows(offsets, template, float(log.deadline_s[0]), int(log.stamp_ns[0]))
    return {"pl": pl, "args": run_args(pl, log), "rows": np.empty(log.ticks, dt), "log": log, "dt": dt,
            "offsets": offsets, "template": template, "parts": (cfg, robot, ctl, sim)}


def _with(args, i, value):
    a = list(args)
    a[i] = value
    return a


RECV, SEQ, SESSION, MODE, ENGAGED, P, Q, INDEX, DEADLINE, DLI, TICKS, INHIBIT = range(12)


def test_run_refuses_mismatched_columns(rig):
    pl, args, rows = rig["pl"], rig["args"], rig["rows"]
    for i in (RECV, SEQ, SESSION, MODE, ENGAGED):
        with pytest.raises(ValueError, match="target columns differ"):
            pl.run(*_with(args, i, args[i][:-1]), rows)
    for i in (P, Q):
        with pytest.raises(ValueError, match="target columns differ"):
            pl.run(*_with(args, i, args[i][:-1]), rows)
    for i in (INDEX, DLI, TICKS):
        with pytest.raises(ValueError, match="one entry per deadline"):
            pl.run(*_with(args, i, args[i][:-1]), rows)
    with pytest.raises(ValueError, match="one entry per deadline"):  # deadlines longer than the rest
        pl.run(*_with(args, DEADLINE, np.append(args[DEADLINE], 9.0)), rows)


def test_run_refuses_wrong_dtypes_layouts_and_non_arrays(rig):
    pl, args, rows = rig["pl"], rig["args"], rig["rows"]
    wrong = {RECV: np.float32, SEQ: np.int32, SESSION: np.int64, MODE: np.int8, ENGAGED: np.bool_, P: np.float32,
             Q: np.int64, INDEX: np.int32, DEADLINE: np.float32, DLI: np.uint64, TICKS: np.float64}
    for i, dtype in wrong.items():
        with pytest.raises(TypeError, match="wrong dtype"):
            pl.run(*_with(args, i, args[i].astype(dtype)), rows)
        with pytest.raises(TypeError, match="expected a numpy array"):
            pl.run(*_with(args, i, args[i].tolist()), rows)
    strided = np.repeat(args[DEADLINE], 2)[::2]  # the same values, not contiguous
    assert np.array_equal(strided, args[DEADLINE]) and not strided.flags.c_contiguous
    with pytest.raises(TypeError, match="not C-contiguous"):
        pl.run(*_with(args, DEADLINE, strided), rows)
    with pytest.raises(TypeError, match="not C-contiguous"):
        pl.run(*_with(args, P, np.asfortranarray(args[P])), rows)
    with pytest.raises(TypeError):
        pl.run(*_with(args, INHIBIT, "none"), rows)


def test_run_refuses_a_wrong_rows_array(rig):
    pl, args, rows, dt = rig["pl"], rig["args"], rig["rows"], rig["dt"]
    n = len(rows)
    from teleop.schema import row_dtype
    other = row_dtype(rig["log"].nq + 1, rig["log"].nv + 1)  # another robot's rows: another itemsize
    ro = np.empty(n, dt)
    ro.flags.writeable = False
    bad = {"shorter": np.empty(n - 1, dt), "longer": np.empty(n + 1, dt), "itemsize": np.empty(n, other),
           "bytes": np.empty(n * dt.itemsize, np.uint8), "2-d": np.empty((n, 1), dt),
           "strided": np.empty(2 * n, dt)[::2], "read-only": ro}
    for a in bad.values():
        with pytest.raises(ValueError, match="rows: a writable 1-d array"):
            pl.run(*args, a)
    with pytest.raises(TypeError, match="structured array"):
        pl.run(*args, rows.tolist())
    fresh = K._kernel.Pipeline(rig["parts"][2].kernel.k, pl_params(rig))
    with pytest.raises(ValueError, match="set_rows first"):
        fresh.run(*args, rows)


def pl_params(rig):
    from teleop.control.shaping_kernel import params_of
    return params_of(rig["parts"][0].shaping.to_shaping_config())


def test_run_refuses_an_out_of_range_target_index(rig):
    pl, args, rows = rig["pl"], rig["args"], rig["rows"]
    nt = len(args[RECV])
    for bad in (nt, nt + 1000, 2 ** 62, -2, -5):
        idx = args[INDEX].copy()
        idx[len(idx) // 2] = bad
        with pytest.raises(ValueError, match="out of range"):
            pl.run(*_with(args, INDEX, idx), rows)


def test_set_rows_and_set_sim_refuse_bad_layouts(rig):
    pl = rig["pl"]
    with pytest.raises(ValueError, match="one offset per ROW_FIELDS"):
        pl.set_rows(rig["offsets"][:-1], rig["template"], 0.0, 0)
    cfg, robot, ctl, sim = rig["parts"]
    good = [sim.dt, sim.beta, sim._v_max, sim._dv, sim._lower, sim._upper, sim._inv_c, sim._adt,
            np.ascontiguousarray(sim._lim_lower, float), np.ascontiguousarray(sim._lim_upper, float),
            [int(i) for i in sim._lim_q], [int(i) for i in sim._lim_v], sim.q, sim._v, sim._q_cmd_prev]
    for i in (2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 14):  # every array one entry short
        with pytest.raises(ValueError, match="entries"):
            pl.set_sim(*_with(good, i, np.ascontiguousarray(good[i][:-1], float)))
    with pytest.raises(ValueError, match="differ in length"):
        pl.set_sim(*_with(good, 10, good[10][:-1]))
    with pytest.raises((TypeError, ValueError)):
        pl.set_sim(*_with(good, 12, np.stack([sim.q, sim.q])))  # 2-d


def test_a_refused_call_leaves_the_pipeline_as_it_was(rig):
    """After every kind of refusal above, the same Pipeline runs the log and gives the rows a fresh one
    gives (nothing ran, nothing moved)."""
    pl, args, rows, log = rig["pl"], rig["args"], rig["rows"], rig["log"]
    idx = args[INDEX].copy()
    idx[-1] = len(args[RECV])  # the last tick's index out of range: refused before the first tick
    for bad in (_with(args, INDEX, idx), _with(args, SEQ, args[SEQ][:-1]), _with(args, P, args[P].astype(np.float32))):
        with pytest.raises((ValueError, TypeError)):
            pl.run(*bad, rows)
    with pytest.raises(ValueError):
        pl.run(*args, rows[:-1])
    assert pl.run(*args, rows) == log.ticks
    cfg, robot, ctl, sim = _parts(log)
    assert rows.tobytes() == compiled_rows(log, ctl, sim, cfg, robot).tobytes()
    assert _first_differing_tick(rows["q_cmd"], log.q_cmd) is None


def test_pipeline_exposes_the_sim_state_after_a_run(rig):
    """After a run, Pipeline.q / .v are the arm's final q and v: those of the Python SimulatedArm stepped with
    the run's commands."""
    from teleop.sim import SimulatedArm
    pl, args, rows, log = rig["pl"], rig["args"], rig["rows"], rig["log"]
    cfg, robot = rig["parts"][:2]
    pl.run(*args, rows)
    arm = SimulatedArm(robot, log.q0.copy(), 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
    for qc in rows["q_cmd"]:
        arm.step(qc)
    assert _same_bits(np.asarray(pl.q), arm.q) and _same_bits(np.asarray(pl.v), arm.v)


def test_set_rows_refuses_offsets_outside_the_template(rig):
    pl, offsets, template = rig["pl"], rig["offsets"], rig["template"]
    with pytest.raises(ValueError):
        pl.set_rows(offsets, template[:64], 0.0, 0)
    with pytest.raises(ValueError):
        pl.set_rows([o + len(template) for o in offsets], template, 0.0, 0)


# ================================================================================= 4. the live loop's pipeline
@pytest.mark.parametrize("case", [
    ({"ik.method": "dls"}, None, None, None),
    ({"ik.method": "pinv"}, "phone_30hz", None, None),
    ({}, "hand_90hz", None, 700),
    ({"ik.method": "gd-bb"}, None, ClutchSource, None),
], ids=["dls", "phone_30hz-pinv", "hand_90hz-inhibited", "clutch-gd-bb"])
def test_the_live_compiled_pipeline_logs_the_python_pipelines_rows(case):
    """teleop run's tick on the compiled pipeline (runner.make_pipeline) and on the Python one: the same rows,
    byte for byte (q, commands, reference, goal, poses, errors, statuses, the target fields carried over)."""
    overrides, scenario, source, inhibit_at = case
    a = live_rows(False, overrides, 2.0, scenario, source, inhibit_at)
    b = live_rows(True, overrides, 2.0, scenario, source, inhibit_at)
    assert a.tobytes() == b.tobytes(), _first_row_difference(a, b)
    assert len(np.unique(a["status"])) > 1 and np.any(a["has_target"] == 1)


def test_make_pipeline_takes_the_compiled_chain_on_the_kernel(monkeypatch):
    from teleop.config import load
    from teleop.control.pipeline import CompiledPipeline, Pipeline, make_pipeline
    from teleop.runner import Run

    r = Run.build(load(None, {"ik.kernel": "on"}))
    assert isinstance(make_pipeline(r.controller, r.sim), CompiledPipeline)
    monkeypatch.setenv("TELEOP_PIPELINE_PYTHON", "1")
    assert type(make_pipeline(r.controller, r.sim)) is Pipeline
    monkeypatch.delenv("TELEOP_PIPELINE_PYTHON")
    off = Run.build(load(None, {"ik.kernel": "off"}))
    assert type(make_pipeline(off.controller, off.sim)) is Pipeline
