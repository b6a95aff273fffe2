"""FixedRateLoop: schedule, skipping, statistics, RateLimiter API, gc and scheduler handling.

Everything but the last test runs on a driven fake clock; no assertion depends on real timing.
Fake times start at 1024 s so that every subtraction of two nearby times is exact (Sterbenz), and a
fake sleep(d - now) lands exactly on d. Frequencies of 1024 Hz keep every time a dyadic rational.
"""

from __future__ import annotations

import gc
import math
import os

import numpy as np
import pytest

from teleop.control.loop import FixedRateLoop, LoopStats, policy_name
from teleop.errors import InputError

US = 1e6


class FakeClock:
    """Monotonic fake time: sleep(dt) advances it by dt (+ the next queued oversleep), each read
    advances it by read_step, and a tick can advance() it to simulate compute time."""

    def __init__(self, t: float = 1024.0, read_step: float = 0.0, oversleep=()):
        self.t, self.read_step, self.oversleep = t, read_step, list(oversleep)
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        t = self.t
        self.t += self.read_step
        return t

    def sleep(self, dt: float) -> None:
        assert dt > 0
        self.sleeps.append(dt)
        self.t += dt + (self.oversleep.pop(0) if self.oversleep else 0.0)

    def advance(self, dt: float) -> None:
        self.t += dt


def make(clock: FakeClock, frequency: float = 1000.0, **kw) -> FixedRateLoop:
    kw.setdefault("spin_margin_s", 0.0)
    kw.setdefault("manage_gc", False)
    kw.setdefault("realtime", False)  # explicit: tests never compete as SCHED_FIFO threads (tests/conftest.py)
    return FixedRateLoop(frequency, clock=clock, sleep=clock.sleep, wall_clock=lambda: 1.7e9, **kw)


def test_deadlines_are_absolute_no_drift():
    clock = FakeClock()
    loop = make(clock)
    seen = []
    stats = loop.run(lambda k, t: seen.append((k, t, clock())), max_ticks=20_000)
    t0, p = loop.t0_monotonic_s, loop.period
    assert t0 == 1024.0 and loop.t0_wall_s == 1.7e9 and p == loop.dt == 1e-3 and loop.frequency == 1000.0
    assert [k for k, _, _ in seen] == list(range(20_000))
    assert all(t == t0 + k * p and now == t for k, t, now in seen)
    acc, drifted = t0, False  # accumulating the period would have drifted: the test is meaningful
    for k, t, _ in seen[1:]:
        acc += p
        drifted |= acc != t
    assert drifted
    assert (stats.executed_ticks, stats.deadline_index, stats.missed_deadlines) == (20_000, 19_999, 0)
    assert stats.lateness_samples == 19_999 and stats.lateness_max_us == 0.0
    assert loop.wall_time(t0 + 2.5) == 1.7e9 + 2.5
    assert isinstance(stats, LoopStats) and not loop.running


def test_slow_tick_counts_missed_deadlines_and_skips_them():
    clock = FakeClock()
    loop = make(clock)
    p = loop.period
    seen, slacks = [], []

    def tick(k, t):
        seen.append(k)
        slacks.append(loop.slack)
        if k == 5:
            clock.advance(3.5 * p)

    stats = loop.run(tick, max_ticks=10)
    assert seen == [0, 1, 2, 3, 4, 5, 9, 10, 11, 12]  # 6, 7, 8 skipped, no catch-up burst
    assert (loop.executed_ticks, loop.deadline_index, loop.missed_deadlines) == (10, 12, 3)
    assert loop.executed_ticks + loop.missed_deadlines == loop.deadline_index + 1
    assert slacks[6] == pytest.approx(-2.5 * p)  # the wait after tick 5 began 2.5 periods late
    assert slacks[1] == pytest.approx(p)
    assert stats.compute_max_us == pytest.approx(3.5 * p * US)
    assert stats.lateness_max_us == 0.0  # tick 9 ran exactly at its deadline


def test_oversleep_past_next_deadline_is_missed_short_oversleep_is_late():
    p = 2.0**-10
    clock = FakeClock(oversleep=[0.5 * p, 1.5 * p])
    loop = make(clock, 1024.0)
    seen = []
    stats = loop.run(lambda k, t: seen.append((k, clock() - t)), max_ticks=4)
    # wait for 1 overslept 0.5 period: late, run; wait for 2 woke at 3.5 periods: 2 and 3 missed.
    assert seen == [(0, 0.0), (1, 0.5 * p), (4, 0.0), (5, 0.0)]
    assert (stats.executed_ticks, stats.deadline_index, stats.missed_deadlines) == (4, 5, 2)
    assert stats.lateness_samples == 3 and stats.lateness_max_us == 0.5 * p * US


def test_statistics_percentiles_of_known_values():
    p, q = 2.0**-10, 2.0**-20
    rng = np.random.default_rng(0)
    late = rng.permutation(np.arange(200)) * q  # wakes 1..200: 0..199 units of 2**-20 s late
    clock = FakeClock(oversleep=list(late))
    loop = make(clock, 1024.0)
    comp = np.array([(k % 50) * 4 * q for k in range(201)])  # tick compute: 0..196 units
    stats = loop.run(lambda k, t: clock.advance(comp[k]), max_ticks=201)
    assert (stats.executed_ticks, stats.missed_deadlines, stats.deadline_index) == (201, 0, 200)
    assert (stats.lateness_samples, stats.compute_samples) == (200, 201)
    assert stats.lateness_p50_us == pytest.approx(99.5 * q * US)
    assert stats.lateness_max_us == pytest.approx(199 * q * US)
    exp = np.percentile(late * US, [99.0, 99.9])
    assert (stats.lateness_p99_us, stats.lateness_p999_us) == pytest.approx(tuple(exp))
    exp = np.percentile(comp * US, [50.0, 99.0, 99.9])
    assert (stats.compute_p50_us, stats.compute_p99_us, stats.compute_p999_us) == pytest.approx(tuple(exp))
    assert stats.compute_max_us == pytest.approx(196 * q * US)
    assert p > (199 + 196) * q  # no deadline could be missed


def test_history_ring_keeps_last_samples_and_global_max():
    q = 2.0**-20
    clock = FakeClock(oversleep=[100 * q] + [0.0] * 199)
    loop = make(clock, 1024.0, history=64)
    stats = loop.run(lambda k, t: None, max_ticks=201)
    assert stats.lateness_samples == 64 and stats.compute_samples == 64
    assert stats.lateness_p999_us == 0.0  # the spike left the window...
    assert stats.lateness_max_us == pytest.approx(100 * q * US)  # ...but not the maximum


def test_sleep_then_spin_before_deadline():
    p, q = 2.0**-10, 2.0**-20
    clock = FakeClock(read_step=q)
    loop = make(clock, 1024.0, spin_margin_s=64 * q)
    seen = []
    loop.run(lambda k, t: seen.append(clock() - t), max_ticks=50)
    # each wait sleeps to 64 reads' worth before the deadline, then spins until it is reached
    assert len(clock.sleeps) == 49
    assert all(0 < s < p - 64 * q for s in clock.sleeps)
    assert all(0 <= late <= 2 * q for late in seen)
    assert loop.missed_deadlines == 0


def test_rate_limiter_api():
    p = 2.0**-10
    clock = FakeClock()
    loop = make(clock, 1024.0)
    loop.start()
    t0 = loop.t0_monotonic_s
    assert loop.running and loop.deadline_index == 0 and loop.executed_ticks == 1
    clock.advance(p / 4)
    assert loop.remaining() == 0.75 * p and loop.next_tick == t0 + p
    loop.sleep()
    assert clock() == t0 + p and loop.slack == 0.75 * p and loop.deadline_index == 1
    clock.advance(1.5 * p)  # overrun: deadline 2 passes during the work
    assert loop.remaining() == -0.5 * p
    loop.sleep()
    assert clock() == t0 + 3 * p and loop.slack == -0.5 * p
    assert (loop.executed_ticks, loop.deadline_index, loop.missed_deadlines) == (3, 3, 1)
    loop.stop()
    loop.stop()  # idempotent
    s = loop.stats()
    assert not loop.running and s.compute_samples == 2 and s.compute_max_us == 1.5 * p * US
    with pytest.raises(RuntimeError):
        with loop:
            loop.start()
    assert not loop.running


def test_sleep_starts_lazily_and_context_manager():
    p = 2.0**-10
    clock = FakeClock()
    with make(clock, 1024.0) as loop:
        t0 = loop.t0_monotonic_s
        for _ in range(5):
            loop.sleep()
        assert clock() == t0 + 5 * p and loop.deadline_index == 5
    assert not loop.running
    lazy = make(clock, 1024.0)
    lazy.sleep()  # anchors t0 = now and waits one period
    assert lazy.running and clock() == lazy.t0_monotonic_s + p and lazy.deadline_index == 1
    lazy.stop()


def test_duration_and_should_stop():
    p = 2.0**-10
    clock = FakeClock()
    loop = make(clock, 1024.0)
    seen = []
    stats = loop.run(lambda k, t: seen.append(k), duration_s=10 * p)
    assert seen == list(range(10)) and stats.deadline_index == 9 and clock() == 1024.0 + 9 * p

    def overrun_last(k, t):  # an overrun across the end: only deadlines before the end are missed
        if k == 7:
            clock.advance(5.5 * p)

    stats = loop.run(overrun_last, duration_s=10 * p)
    assert (stats.executed_ticks, stats.missed_deadlines, stats.deadline_index) == (8, 2, 9)
    n = iter(range(100))
    stats = loop.run(lambda k, t: None, should_stop=lambda: next(n) == 3)
    assert stats.executed_ticks == 4
    first = []
    make(clock, on_first_tick=lambda: first.append(1)).run(lambda k, t: None, max_ticks=5)
    assert first == [1]
    for bad in ({"max_ticks": 0}, {"duration_s": 0.0}, {"duration_s": -1.0}):
        with pytest.raises(InputError):
            loop.run(lambda k, t: None, **bad)
    for bad in ({"frequency": 0.0}, {"frequency": math.inf}, {"history": 0}, {"spin_margin_s": -1.0},
                {"realtime": "yes"}, {"realtime": 1}, {"cpu": -1}, {"cpu": "last"}, {"cpu": True}):
        with pytest.raises(InputError):
            FixedRateLoop(**bad)


def test_gc_frozen_disabled_during_run_and_restored():
    assert gc.isenabled()
    frozen_before = gc.get_freeze_count()
    clock = FakeClock()
    loop = make(clock, 1024.0, manage_gc=True)
    during = []
    stats = loop.run(lambda k, t: during.append((gc.isenabled(), gc.get_freeze_count())), max_ticks=20)
    assert all(not enabled and frozen > 0 for enabled, frozen in during)
    assert stats.gc_collections == 19  # the whole period is slack: gen-0 collection at each wait
    assert gc.isenabled() and gc.get_freeze_count() == frozen_before

    busy = make(clock, 1024.0, manage_gc=True)  # less slack than gc_slack_s: no collection
    assert busy.run(lambda k, t: clock.advance(busy.period * 0.75), max_ticks=20).gc_collections == 0

    with pytest.raises(ZeroDivisionError):  # restored when the tick raises
        loop.run(lambda k, t: 1 / 0)
    assert gc.isenabled() and gc.get_freeze_count() == frozen_before and not loop.running

    gc.disable()  # gc disabled by the caller stays disabled
    try:
        loop.run(lambda k, t: None, max_ticks=3)
        assert not gc.isenabled()
    finally:
        gc.enable()


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no POSIX scheduling API")
def test_realtime_obtained_or_reported_and_restored():
    """realtime="auto" (more in tests/e2e/test_realtime.py, where the refusal is real: a child without the privileges)."""
    policy_before, affinity_before = os.sched_getscheduler(0), os.sched_getaffinity(0)
    cpu = max(affinity_before)
    clock = FakeClock()
    loop = make(clock, realtime="auto", cpu=cpu, priority=10)
    during = []
    loop.run(lambda k, t: during.append((os.sched_getscheduler(0), os.sched_getaffinity(0))), max_ticks=3)
    policy, affinity = during[0]
    if loop.scheduler == "SCHED_FIFO":
        assert policy == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK and policy_name(policy) == "SCHED_FIFO"
        assert os.sched_getparam(0).sched_priority == 0  # restored
    else:
        assert loop.fallback_reason and "SCHED_FIFO" in loop.fallback_reason
    assert loop.affinity == sorted(affinity)
    assert loop.affinity == [cpu] or "affinity" in loop.fallback_reason
    assert os.sched_getscheduler(0) == policy_before and os.sched_getaffinity(0) == affinity_before
    assert loop.stats().scheduler == loop.scheduler
    assert loop.stats().memory_locked is loop.memory_locked and loop.stats().realtime_fallback == loop.fallback_reason

    plain = make(clock, cpu=10_000)  # no such CPU: quiet fallback, reported
    plain.run(lambda k, t: None, max_ticks=2)
    assert plain.scheduler is not None and plain.scheduler.startswith("SCHED_")
    assert plain.affinity == sorted(affinity_before) and "affinity" in plain.fallback_reason


def test_real_clock_1khz_run_completes():
    loop = FixedRateLoop(1000.0, realtime=False)
    stats = loop.run(lambda k, t: None, max_ticks=200)
    assert stats.executed_ticks == 200
    assert stats.executed_ticks + stats.missed_deadlines == stats.deadline_index + 1
    assert stats.lateness_samples == 199 and stats.compute_samples == 200
    assert all(math.isfinite(v) for v in (stats.lateness_p99_us, stats.compute_max_us))
    stats = FixedRateLoop(1000.0, realtime=False).run(lambda k, t: None, duration_s=0.1)
    assert stats.deadline_index == 99 and stats.executed_ticks > 0
    assert stats.executed_ticks + stats.missed_deadlines == 100
