"""The native loop thread (teleop.control.native_loop.NativeLoop, teleop/ik/kernel/loop.hpp) against the Python
loop it replaces in `teleop run` (FixedRateLoop + the tick of teleop.runner: Pipeline and RowFiller, kept as the
reference with TELEOP_LOOP_PYTHON=1).

1. The same bits: the same targets at the same deadlines, on the test clock (time jumps to each deadline: lateness
   and compute 0), give the same rows byte for byte — padding included — as the Python tick with the Python
   Pipeline, over hold, halt, resume, clutch sessions (several, with mode changes), an inhibited run and several
   methods; the queue hands over the newest target at each tick and counts the others superseded.
2. On the real clock: a short run with a UDP feeder on 127.0.0.1 writes one row a tick into a real Recorder's
   ring (both sinks), FixedRateLoop's invariant holds, the accounting identities hold, and the log replays
   bit-identically.
3. Supervision: a stop request ends the thread after its current tick; an exception in a supervise hook still
   joins it; the floor (no pipeline) only waits and counts.
Counts and values only, never timing.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from teleop.ik import kernel as K

pytestmark = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"
T0_WALL = 1.7e9  # s since the epoch: t0_ns = 1.7e18 exactly


def _build(overrides: dict, scenario: str | None, source):
    from teleop.config import load
    from teleop.runner import Run

    cfg = load(SCENARIOS / f"{scenario}.toml" if scenario else None, {k: str(v) for k, v in overrides.items()})
    now = [0.0]
    r = Run.build(cfg, clock=lambda: now[0])
    if source is not None:
        r = dataclasses.replace(r, source=source(lambda: now[0], r.robot.fk(r.q0)))
    return cfg, r, now


def _script(r, now, n: int, dt: float) -> dict:
    """{tick: [targets]} the run's source gives when polled at each deadline t = k dt."""
    out = {}
    for k in range(n):
        now[0] = k * dt
        t = r.source.poll()
        if t is not None:
            out[k] = [t]
    return out


def python_rows(overrides, scenario, source, n, inhibit_at=None):
    """The Python loop's tick (teleop.runner.run's: Pipeline, RowFiller) on the test clock: lateness 0 (NaN at
    tick 0, which defines t0), compute of the previous tick 0 (NaN at tick 0)."""
    from teleop.control.pipeline import Pipeline
    from teleop.record.rows import RowFiller
    from teleop.schema import row_dtype

    cfg, r, now = _build(overrides, scenario, source)
    dt = 1.0 / cfg.loop.rate_hz
    script = _script(r, now, n, dt)
    pipe = Pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    filler = RowFiller(r.robot.nq, r.robot.nv, cfg.ik.method, 0.0, int(round(T0_WALL * 1e9)))
    rows = np.zeros(n, row_dtype(r.robot.nq, r.robot.nv))
    for k in range(n):
        t = 0.0 + k * dt
        targets = script.get(k, [None])
        target = targets[-1]
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        late = math.nan if k == 0 else 0.0
        rows[k] = filler.fill(k, k, t, late, late, target, ref, pipe.state, q, q_cmd, status)
        if inhibit_at is not None and k == inhibit_at:
            pipe.state.inhibit = True
    return rows, script


def _ring(n: int, itemsize: int):
    from teleop.record.ring import HEADER_LEN

    return (np.zeros(HEADER_LEN, np.int64), np.zeros(n, np.int64), np.zeros(n, np.dtype((np.void, itemsize))))


def native_rows(overrides, scenario, source, n, inhibit_at=None, extra: dict | None = None):
    """The native loop on the test clock, fed the same targets at the same deadlines (release_k = the tick);
    extra {tick: [targets]} adds targets queued before the tick's own (superseded by it)."""
    from teleop.control.native_loop import NativeLoop
    from teleop.control.pipeline import CompiledPipeline
    from teleop.record.ring import DROPS, HEAD, TAIL
    from teleop.schema import row_dtype

    cfg, r, now = _build(overrides, scenario, source)
    dt = 1.0 / cfg.loop.rate_hz
    script = _script(r, now, n, dt)
    pipe = CompiledPipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    loop = NativeLoop(pipe, cfg.loop.rate_hz, n_max=n + 2)
    dtype = row_dtype(r.robot.nq, r.robot.nv)
    hdr, seq, slots = _ring(n, dtype.itemsize)
    loop.attach_ring(hdr, seq, slots, HEAD, TAIL, DROPS)
    loop.use_virtual_clock(0.0, T0_WALL, -1 if inhibit_at is None else inhibit_at)
    pushed = 0
    for k in range(n):
        for t in (extra or {}).get(k, []) + script.get(k, []):
            assert loop.push(t, release_k=k)
            pushed += 1
    stats = loop.run(max_ticks=n)
    assert stats.executed_ticks == n and stats.missed_deadlines == 0 and stats.deadline_index == n - 1
    assert hdr[HEAD] == n and hdr[DROPS] == 0 and list(seq) == list(range(1, n + 1))
    return slots.view(dtype), loop, pushed


def _first_difference(a, b):
    for name in a.dtype.names:
        bad = np.flatnonzero([x.tobytes() != y.tobytes() for x, y in zip(a[name], b[name])])
        if bad.size:
            return name, int(bad[0])
    return None


class ClutchSource:
    """A relative (clutch) operator at 50 Hz: session "left" engaged, released, engaged again; "right" (another
    device), absolute targets, "right" relative again (a mode change), a silence long enough to halt, "left"
    again (re-engage after the halt)."""

    PHASES = ((0.5, ("left", "relative", True)), (0.7, ("left", "relative", False)),
              (1.2, ("left", "relative", True)), (1.26, None), (1.8, ("right", "relative", True)),
              (2.2, ("right", "absolute", True)), (2.6, ("right", "relative", True)), (3.3, None),
              (math.inf, ("left", "relative", True)))

    def __init__(self, clock, T_ee0):
        from teleop.pose import pq_from_se3

        self.clock, self.next_t, self.seq = clock, 0.0, {}
        self.p0, self.q0 = (np.asarray(x, float) for x in pq_from_se3(T_ee0))
        self.counters = None

    def poll(self):
        from teleop.target import Target

        t = self.clock()
        if t + 1e-12 < self.next_t:
            return None
        self.next_t += 0.02
        ph = next(ph for until, ph in self.PHASES if t < until)
        if ph is None:
            return None
        session, mode, engaged = ph
        if mode == "absolute":
            p, quat = self.p0.copy(), self.q0.copy()
        else:
            a = 0.25 * math.sin(2 * math.pi * t / 1.7)
            p = np.array([0.05 * math.sin(2 * math.pi * t / 1.3), 0.03 * (1 - math.cos(2 * math.pi * t)), 0.0])
            quat = np.array([0.0, 0.0, math.sin(a / 2), math.cos(a / 2)])
        self.seq[session] = self.seq.get(session, 0) + 1
        return Target(session, self.seq[session], t, t, mode, engaged, p, quat)

    def close(self):
        pass


CASES = {
    "dls": ({"ik.method": "dls"}, None, None, None, 2.0),
    "phone_30hz-pinv": ({"ik.method": "pinv"}, "phone_30hz", None, None, 2.0),
    "hand_90hz-inhibited": ({}, "hand_90hz", None, 700, 2.0),
    "clutch-gd-bb": ({"ik.method": "gd-bb"}, None, ClutchSource, None, 4.5),
}


@pytest.mark.parametrize("name", list(CASES))
def test_native_loop_rows_are_the_python_loops_byte_for_byte(name):
    overrides, scenario, source, inhibit_at, seconds = CASES[name]
    n = int(round(seconds * 1000))
    a, script = python_rows(overrides, scenario, source, n, inhibit_at)
    b, loop, pushed = native_rows(overrides, scenario, source, n, inhibit_at)
    assert a.tobytes() == b.tobytes(), _first_difference(a, b)
    res = loop.results
    assert res.returned == pushed == len(script) and res.superseded == 0
    assert np.array_equal(res.status_counts[:10], np.bincount(a["status"], minlength=10)[:10])
    assert np.array_equal(res.err_p[:n], a["err_pos_m"]) or np.allclose(res.err_p[:n], a["err_pos_m"], 0, 0, True)
    modes = a["ctl_mode"]
    changes = np.flatnonzero(np.diff(np.concatenate([[2], modes])))  # the run starts halted (HALT = 2)
    assert sum(res.events.values()) == len(changes)
    if inhibit_at is not None:
        assert res.log_failed_tick == inhibit_at
    if source is ClutchSource:  # what the case is there for: sessions, releases, a halt and a resume
        assert {b"left", b"right"} <= {bytes(s).rstrip(b"\0") for s in a["session"][a["has_target"] == 1]}
        assert res.events["halt"] >= 1 and res.events["resume"] >= 2 and np.any(a["engaged"][a["has_target"] == 1] == 0)


def test_the_loop_takes_the_newest_queued_target_and_counts_the_rest_superseded():
    """Two earlier targets queued before each scripted one: the rows are the same as without them (only the
    newest is applied), every extra is counted superseded, and the row's seq is the newest's."""
    overrides, scenario, source, inhibit_at, seconds = CASES["dls"]
    n = 600
    a, script = python_rows(overrides, scenario, source, n)
    extra = {}
    for k, (t,) in script.items():
        extra[k] = [dataclasses.replace(t, seq=t.seq - 2, position_m=t.position_m + 0.3),
                    dataclasses.replace(t, seq=t.seq - 1, position_m=t.position_m - 0.3)]
    b, loop, pushed = native_rows(overrides, scenario, source, n, extra=extra)
    assert a.tobytes() == b.tobytes(), _first_difference(a, b)
    assert loop.results.returned == len(script) and loop.results.superseded == 2 * len(script)
    assert pushed == 3 * len(script)


# ================================================================================= 2. the real clock
def test_a_real_run_with_a_udp_feeder_records_every_tick(tmp_path):
    """200 ms at 1 kHz on the real clock: datagrams sent to a UdpSource on 127.0.0.1 reach the loop through the
    Feeder; the recorder's ring holds one row per tick (both sinks write them), FixedRateLoop's invariant and
    the stream's identities hold, and the log replays bit-identically."""
    from teleop.config import load
    from teleop.control.native_loop import Feeder, NativeLoop
    from teleop.control.pipeline import CompiledPipeline
    from teleop.pose import pq_from_se3
    from teleop.record.log import load_log
    from teleop.replay import replay
    from teleop.runner import Run, make_recorder
    from teleop.sources.udp import UdpSource
    from teleop.stream import encode_target

    cfg = load(None, {"source.kind": "udp", "source.url": "udp://127.0.0.1:0", "record.rerun": "true"})
    r = Run.build(cfg)
    assert isinstance(r.source, UdpSource)
    pipe = CompiledPipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    rec = make_recorder(r, tmp_path)
    loop = NativeLoop(pipe, cfg.loop.rate_hz, n_max=1000)
    p0, q0 = pq_from_se3(r.robot.fk(r.q0))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = {"n": 0}

    def supervise():  # the main thread: a datagram every supervision pass (~2 ms), the last one a malformed one
        if sent["n"] < 60:
            p = np.asarray(p0) + [0.0005 * sent["n"], 0.0, 0.0]
            sock.sendto(encode_target("op", sent["n"] + 1, time.time(), p, q0), r.source.address)
        elif sent["n"] == 60:
            sock.sendto(b"{not json", r.source.address)
        sent["n"] += 1

    rec.start()
    loop.attach_ring(*rec.ring_arrays(), owner=rec)
    feeder = Feeder(r.source, loop)
    feeder.start()
    try:
        stats = loop.run(duration_s=0.2, supervise=supervise)
    finally:
        feeder.stop()
        rec.producer_done()
        report = rec.stop(timeout=10.0)
        r.source.close()
        sock.close()
    loop.adjust_counters(r.source.counters)
    c = r.source.counters
    assert stats.executed_ticks + stats.missed_deadlines == stats.deadline_index + 1
    assert report["written"] == stats.executed_ticks and report["drops"] == 0 and not report["sink_errors"]
    assert c.consistent and c.accepted >= 1 and c.returned == loop.results.returned
    assert c.read == c.accepted + sum(c.rejected.values())
    assert feeder.error is None
    log = load_log(tmp_path)
    assert log.ticks == stats.executed_ticks and log.input_count == loop.results.returned
    assert (tmp_path / "run.rrd").exists()
    assert replay(log)["bit_identical"]


# ================================================================================= 3. supervision
def test_a_stop_request_ends_the_loop_and_a_failing_hook_still_joins_it():
    from teleop.control.native_loop import NativeLoop

    loop = NativeLoop(None, 1000.0)  # the floor: a no-op tick
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] >= 5

    stats = loop.run(should_stop=stop)  # no duration: only the stop request ends it
    assert stats.executed_ticks >= 1 and stats.executed_ticks + stats.missed_deadlines == stats.deadline_index + 1
    assert loop._k.done

    loop2 = NativeLoop(None, 1000.0)

    def boom():
        raise RuntimeError("supervisor hook failed")

    with pytest.raises(RuntimeError, match="hook failed"):
        loop2.run(duration_s=5.0, supervise=boom)
    assert loop2._k.done  # joined: the finally stopped and joined the thread
    assert loop2.results is None


def test_the_floor_counts_ticks_and_the_duration_sets_the_deadlines():
    from teleop.control.native_loop import NativeLoop

    loop = NativeLoop(None, 2000.0)
    loop.use_virtual_clock(10.0, T0_WALL)
    stats = loop.run(duration_s=0.05)
    assert stats.deadline_index == 99 and stats.executed_ticks == 100 and stats.missed_deadlines == 0
    assert stats.lateness_max_us == 0.0 and stats.compute_max_us == 0.0
