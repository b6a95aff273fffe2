"""FixedRateLoop: a fixed-rate loop on an absolute monotonic schedule (default 1000 Hz).

Deadline k is t0 + k*period, t0 being read once at start() and never re-anchored. A deadline that
has already passed when its wait begins (the previous tick overran), or that we wake for so late
that the following deadline has passed too, is counted in `missed_deadlines` and skipped: the loop
waits for the next deadline in the future, never a burst of catch-up ticks (phase is kept).
Invariant: executed_ticks + missed_deadlines == deadline_index + 1.

Names follow loop-rate-limiters' RateLimiter (frequency, period, dt, slack, remaining(), sleep()).
Times are seconds on the loop's monotonic clock unless a name ends in _us (microseconds).

Real time (``realtime`` = "auto" or True; docs/RELIABILITY.md, "Real-time loop thread"): at start() the
calling thread, which runs the loop, asks for SCHED_FIFO at ``priority`` with SCHED_RESET_ON_FORK (threads and
processes started later are SCHED_OTHER), the process locks its memory (mlockall(MCL_CURRENT | MCL_FUTURE);
MCL_CURRENT alone under a finite RLIMIT_MEMLOCK without CAP_IPC_LOCK, where MCL_FUTURE would make an allocation
past the limit fail) and the thread is pinned to ``cpu`` ("auto": the last CPU it may run on). "auto" takes what
is granted and reports the rest in ``fallback_reason``; True raises InputError when any of it is refused.
stop() restores the previous policy, affinity and memory lock. A SCHED_FIFO loop busy-waits at most
FIFO_SPIN_FRACTION of a period (``spin_s``), so that it sleeps through most of every period and never starves
the threads and processes beside it.
"""

from __future__ import annotations

import ctypes
import gc
import math
import os
import sys
import time
from contextlib import suppress
from dataclasses import dataclass
from typing import Callable

import numpy as np

from teleop.errors import InputError

_POLICY_NAMES = {
    getattr(os, n): n
    for n in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR")
    if hasattr(os, n)
}
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)
MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h>; mlockall has no os-module wrapper
FIFO_SPIN_FRACTION = 0.25  # a SCHED_FIFO loop busy-waits at most this fraction of a period


def policy_name(policy: int) -> str:
    """"SCHED_FIFO" etc. of a policy number as os.sched_getscheduler returns it (SCHED_RESET_ON_FORK ignored)."""
    policy &= ~_RESET_ON_FORK
    return _POLICY_NAMES.get(policy, f"policy {policy}")


def _status(field: str) -> str | None:
    """The first word of a field of /proc/self/status, or None where there is none."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return line.split()[1]
    except (OSError, IndexError):
        pass
    return None


def _status_kb(field: str) -> int | None:
    """A "kB" field of /proc/self/status (VmLck, VmRSS, VmSize), or None where there is none."""
    v = _status(field)
    return int(v) if v is not None and v.isdigit() else None


def _lock_future_allowed() -> bool:
    """Whether MCL_FUTURE can never make an allocation fail: CAP_IPC_LOCK (bit 14 of CapEff) or an unlimited
    RLIMIT_MEMLOCK. Under a finite limit, every mapping made later counts against it, and one past it fails."""
    try:
        import resource

        if resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY:
            return True
    except (ImportError, AttributeError, OSError, ValueError):
        pass
    try:
        return bool(int(_status("CapEff") or "0", 16) >> 14 & 1)
    except ValueError:
        return False


def _limit(name: str) -> str:
    """The soft limit `name` (e.g. "RLIMIT_RTPRIO") as text, for the reason of a refusal."""
    try:
        import resource

        soft = resource.getrlimit(getattr(resource, name))[0]
        return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    except (ImportError, AttributeError, OSError, ValueError):
        return "unknown"


_libc = None


def _mlock_call(name: str, *args: int) -> int:
    """libc's mlockall / munlockall: 0, or the errno of the refusal (ENOSYS where there is no such call)."""
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL(None, use_errno=True)
        fn = getattr(_libc, name)
    except (OSError, AttributeError):
        import errno

        return errno.ENOSYS
    return 0 if fn(*args) == 0 else ctypes.get_errno()


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Summary of the current or last run. Percentiles (numpy "linear") cover the last `history`
    samples; maxima cover the whole run; NaN when there is no sample. Lateness = wake time minus
    deadline (one sample per wake, none for tick 0, which defines t0); compute = time from the wake
    to the end of the tick (run()) or to the next sleep() call."""

    frequency_hz: float
    executed_ticks: int
    deadline_index: int
    missed_deadlines: int
    lateness_samples: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    compute_samples: int
    compute_p50_us: float
    compute_p99_us: float
    compute_p999_us: float
    compute_max_us: float
    gc_collections: int
    scheduler: str | None
    affinity: list[int] | None
    memory_locked: bool | None = None
    realtime_fallback: str | None = None


class FixedRateLoop:
    """A fixed-rate loop. Drive it with run(tick), or RateLimiter style:
    `loop.start(); while ...: work(); loop.sleep()` then `loop.stop()` (or `with loop:`).

    frequency: Hz (> 0). spin_margin_s: sleep until this long before a deadline, then busy-spin.
    history: samples kept per statistic (preallocated ring, no allocation in the loop).
    manage_gc: at start() collect, gc.freeze() and gc.disable(); run gc.collect(0) while waiting
      when more than gc_slack_s (default: half a period) is left before the deadline; at stop()
      gc.unfreeze() (unless objects were already frozen before start()) and re-enable gc if it was
      enabled before.
    realtime: False (default), "auto" or True: at start(), SCHED_FIFO | SCHED_RESET_ON_FORK at
      `priority` for the calling thread, mlockall(MCL_CURRENT | MCL_FUTURE) for the process (left
      alone when some memory is locked already), and the pinning of `cpu`. "auto" falls back quietly
      where refused; True raises InputError (after undoing what was obtained). `scheduler`,
      `affinity`, `memory_locked` and `fallback_reason` report what was obtained and why not; stop()
      restores the previous policy, affinity and memory lock (munlockall). The memory lock is the
      process's: run one real-time loop per process at a time. probe() takes and gives back all of it
      (the attributes then say what start() would obtain).
    cpu: None (no pinning), a CPU number, or "auto": the last CPU the thread may run on when
      realtime is "auto" or True, no pinning when it is False. An explicit CPU is pinned whatever
      realtime is (a refusal is reported, or raised with realtime=True).
    clock: monotonic seconds; sleep(seconds); wall_clock: seconds since the epoch (read once).
    on_first_tick: called with no argument by run() after the first tick returns.
    """

    def __init__(
        self, frequency: float = 1000.0, *, spin_margin_s: float = 2e-4, history: int = 2**17,
        manage_gc: bool = True, gc_slack_s: float | None = None,
        realtime: bool | str = False, priority: int = 50, cpu: int | str | None = None,
        clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
        wall_clock: Callable[[], float] = time.time,
        on_first_tick: Callable[[], None] | None = None,
    ) -> None:
        if not (math.isfinite(frequency) and frequency > 0):
            raise InputError(f"frequency must be a finite number of Hz > 0, got {frequency!r}")
        if not (math.isfinite(spin_margin_s) and spin_margin_s >= 0):
            raise InputError(f"spin_margin_s must be >= 0 s, got {spin_margin_s!r}")
        if int(history) < 1:
            raise InputError(f"history must be >= 1 sample, got {history!r}")
        if cpu is not None and cpu != "auto" and (isinstance(cpu, (bool, str)) or int(cpu) < 0):
            raise InputError(f"cpu must be None, \"auto\" or a CPU number >= 0, got {cpu!r}")
        if not (isinstance(realtime, bool) or realtime == "auto"):
            raise InputError(f"realtime must be True, False or \"auto\", got {realtime!r}")
        self._frequency = float(frequency)
        self._period = 1.0 / self._frequency
        self.spin_margin_s = float(spin_margin_s)
        self.manage_gc = bool(manage_gc)
        self.gc_slack_s = self._period / 2 if gc_slack_s is None else float(gc_slack_s)
        self.realtime, self.priority = realtime, int(priority)
        self.cpu = cpu if cpu is None or cpu == "auto" else int(cpu)
        self.spin_s = self.spin_margin_s  # the margin in use: bounded by FIFO_SPIN_FRACTION under SCHED_FIFO
        self._clock, self._sleep, self._wall_clock = clock, sleep, wall_clock
        self._on_first_tick = on_first_tick
        self._history = int(history)
        self._late, self._comp = np.zeros(self._history), np.zeros(self._history)  # rings, s
        self.t0_monotonic_s = math.nan  # monotonic time of deadline 0
        self.t0_wall_s = math.nan  # wall-clock time read at t0
        self.running = False
        self.scheduler: str | None = None  # policy obtained at the last start(), e.g. "SCHED_FIFO"
        self.affinity: list[int] | None = None  # CPUs allowed after the last start()
        self.memory_locked: bool | None = None  # process memory locked during the last start()..stop()
        self.fallback_reason: str | None = None  # why realtime/cpu was not obtained, if it was not
        self._prev_sched = self._prev_affinity = None
        self._tid = 0  # the thread whose scheduling start() sets: 0 = the calling one (NativeLoop: its thread's id)
        self._munlock = False
        self._gc_active = self._gc_unfreeze = self._gc_was_enabled = False
        self._reset()

    def _reset(self) -> None:
        self.deadline_index = 0  # k of the last deadline executed or missed
        self.executed_ticks = 0  # deadlines reached (ticks run)
        self.missed_deadlines = self.gc_collections = 0
        self.slack = 0.0  # deadline minus time when the last wait began; < 0 when the tick overran
        self._wake = math.nan
        self.last_lateness_s = math.nan  # of the current tick (nan for tick 0, which defines t0)
        self.last_compute_s = math.nan   # of the previous tick
        self._n_late = self._n_comp = 0
        self._late_max = self._comp_max = -math.inf

    frequency = property(lambda self: self._frequency, doc="Loop frequency, Hz.")
    period = property(lambda self: self._period, doc="Loop period, s.")
    dt = period

    @property
    def next_tick(self) -> float:
        """Monotonic time of the next deadline, s."""
        return self.t0_monotonic_s + (self.deadline_index + 1) * self._period

    def deadline(self, k: int) -> float:
        """Monotonic time of deadline k: t0 + k*period, s."""
        return self.t0_monotonic_s + k * self._period

    def wall_time(self, t: float) -> float:
        """Wall-clock time (s since the epoch) of monotonic time t, from the single t0 anchor."""
        return self.t0_wall_s + (t - self.t0_monotonic_s)

    def remaining(self) -> float:
        """Time left before the next deadline, s (negative when it has passed)."""
        return self.next_tick - self._clock()

    def __enter__(self) -> FixedRateLoop:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Set up scheduling and gc, reset the counters and anchor t0 (deadline 0 = now)."""
        if self.running:
            raise RuntimeError("FixedRateLoop.start(): the loop is already running")
        self._acquire_os()
        if self.manage_gc:
            self._gc_was_enabled = gc.isenabled()
            self._gc_unfreeze = gc.get_freeze_count() == 0
            gc.collect()  # then freeze what survives, so that collections never scan it
            gc.freeze()
            gc.disable()
            self._gc_active = True
        self._reset()
        self.running = True
        t0 = self._clock()
        self.t0_wall_s = self._wall_clock()
        self.t0_monotonic_s = self._wake = t0
        self.executed_ticks = 1

    def probe(self) -> None:
        """Take and give back what start() takes of the OS (scheduling, memory lock, pinning) without starting:
        with realtime=True, start()'s InputError when it is refused, before anything else is started."""
        if self.running:
            raise RuntimeError("FixedRateLoop.probe(): the loop is running")
        try:
            self._acquire_os()
        finally:
            self._release_os()

    def stop(self) -> None:
        """Restore gc, scheduler, affinity and memory lock. Counters and statistics are kept. Idempotent."""
        if not self.running:
            return
        self.running = False
        if self._gc_active:
            self._gc_active = False
            if self._gc_unfreeze:
                gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
        self._release_os()

    def _release_os(self) -> None:
        if self._prev_sched is not None:
            with suppress(OSError):
                os.sched_setscheduler(self._tid, *self._prev_sched)
        if self._prev_affinity is not None:
            with suppress(OSError):
                os.sched_setaffinity(self._tid, self._prev_affinity)
        if self._munlock:
            _mlock_call("munlockall")
        self._prev_sched = self._prev_affinity = None
        self._munlock = False

    def _acquire_os(self) -> None:
        self.scheduler = self.affinity = self.fallback_reason = None
        self.memory_locked, self.spin_s = False, self.spin_margin_s
        want = self.realtime is True or self.realtime == "auto"
        reasons, notes = [], []
        if want:
            try:
                prev = (os.sched_getscheduler(self._tid), os.sched_getparam(self._tid))
                fifo = os.SCHED_FIFO
                lo, hi = os.sched_get_priority_min(fifo), os.sched_get_priority_max(fifo)
                prio = min(max(self.priority, lo), hi)
                try:
                    os.sched_setscheduler(self._tid, fifo | _RESET_ON_FORK, os.sched_param(prio))
                except OSError as exc:
                    reasons.append(f"SCHED_FIFO at priority {prio} refused ({exc.strerror or exc}; it needs "
                                   f"CAP_SYS_NICE or RLIMIT_RTPRIO >= {prio}, which is {_limit('RLIMIT_RTPRIO')})")
                else:
                    self._prev_sched = prev
            except (OSError, AttributeError) as exc:
                reasons.append(f"SCHED_FIFO unavailable ({exc!r})")
            locked_before = _status_kb("VmLck")
            if locked_before:
                self.memory_locked = True  # some memory is locked already: the caller's, left as it is
            else:
                future = _lock_future_allowed()
                err = _mlock_call("mlockall", MCL_CURRENT | (MCL_FUTURE if future else 0))
                if err == 0:
                    self.memory_locked = self._munlock = True
                    if not future:  # taken as is: not a refusal, realtime=true runs with it
                        notes.append(f"mlockall without MCL_FUTURE (RLIMIT_MEMLOCK is finite, "
                                     f"{_limit('RLIMIT_MEMLOCK')} B: memory mapped later is not locked)")
                else:
                    size = _status_kb("VmSize")
                    reasons.append(f"mlockall refused ({os.strerror(err)}; it needs CAP_IPC_LOCK or RLIMIT_MEMLOCK "
                                   f"above the process size, {'?' if size is None else size} kB, which is "
                                   f"{_limit('RLIMIT_MEMLOCK')} B)")
        cpu = self.cpu
        if cpu == "auto":
            cpu = None
            if want:
                try:
                    cpu = max(os.sched_getaffinity(self._tid))
                except (OSError, AttributeError) as exc:
                    reasons.append(f"affinity unavailable ({exc!r})")
        if cpu is not None:
            try:
                prev_aff = os.sched_getaffinity(self._tid)
                os.sched_setaffinity(self._tid, {cpu})
                self._prev_affinity = prev_aff
            except (OSError, AttributeError) as exc:
                reasons.append(f"affinity {{{cpu}}} refused ({getattr(exc, 'strerror', None) or exc!r})")
        with suppress(OSError, AttributeError):
            self.scheduler = policy_name(os.sched_getscheduler(self._tid))
        with suppress(OSError, AttributeError):
            self.affinity = sorted(os.sched_getaffinity(self._tid))
        if self.scheduler == "SCHED_FIFO":
            self.spin_s = min(self.spin_margin_s, FIFO_SPIN_FRACTION * self._period)
        self.fallback_reason = "; ".join(reasons + notes) or None
        if self.realtime is True and reasons:
            self._release_os()
            raise InputError(f"real-time loop required (realtime = true) but refused: {'; '.join(reasons)}. "
                             "Grant it (README, Real-time scheduling) or use realtime = \"auto\" to run without it")

    def _index_after(self, t: float) -> int:
        """Smallest k >= 0 with t0 + k*period > t."""
        t0, p = self.t0_monotonic_s, self._period
        k = max(0, math.floor((t - t0) / p) + 1)
        while t0 + k * p <= t:
            k += 1
        while k > 0 and t0 + (k - 1) * p > t:
            k -= 1
        return k

    def _wait(self, now: float, limit: int) -> bool:
        """Wait for the next deadline < `limit` (an index); False (no wait) when there is none."""
        t0, p, clock = self.t0_monotonic_s, self._period, self._clock
        k = self.deadline_index + 1
        d = t0 + k * p
        self.slack = d - now
        while True:
            if now > d:  # deadline k passed before its wait began, or while we slept: skip
                after = self._index_after(now)
                self.missed_deadlines += min(after, limit) - k
                k = after
                d = t0 + k * p
            if k >= limit:
                self.deadline_index = limit - 1
                return False
            if self._gc_active and d - now > self.gc_slack_s:
                gc.collect(0)
                self.gc_collections += 1
                now = clock()
            rest = d - now - self.spin_s
            if rest > 0:
                self._sleep(rest)
            now = clock()
            while now < d:
                now = clock()
            if now <= t0 + (k + 1) * p:
                break
        self.deadline_index = k
        self.executed_ticks += 1
        x = now - d
        self.last_lateness_s = x
        self._late[self._n_late % self._history] = x
        self._n_late += 1
        if x > self._late_max:
            self._late_max = x
        self._wake = now
        return True

    def _record_compute(self, now: float) -> None:
        x = now - self._wake
        self.last_compute_s = x
        self._comp[self._n_comp % self._history] = x
        self._n_comp += 1
        if x > self._comp_max:
            self._comp_max = x

    def sleep(self) -> None:
        """Wait for the next deadline (RateLimiter style). The time since the last wake is recorded
        as compute time. Starts the loop if needed (t0 = now, then waits one period)."""
        if not self.running:
            self.start()
            now = self.t0_monotonic_s
        else:
            now = self._clock()
            self._record_compute(now)
        self._wait(now, sys.maxsize)

    def run(
        self, tick: Callable[[int, float], object], *, duration_s: float | None = None,
        max_ticks: int | None = None, should_stop: Callable[[], bool] | None = None,
    ) -> LoopStats:
        """Call tick(k, t_deadline_s) at each deadline k (t_deadline_s = t0 + k*period, monotonic s)
        until `max_ticks` ticks ran, the next deadline is at or after t0 + duration_s, or
        should_stop() (called after each tick) returns True. At least one tick runs. start() and
        stop() are called here (stop() also when tick raises). Returns stats()."""
        if max_ticks is not None and max_ticks < 1:
            raise InputError(f"max_ticks must be None or >= 1, got {max_ticks!r}")
        if duration_s is not None and not duration_s > 0:
            raise InputError(f"duration_s must be None or > 0 s, got {duration_s!r}")
        self.start()
        try:
            limit = sys.maxsize
            if duration_s is not None:  # the first index whose deadline is >= t0 + duration_s
                t_end = self.t0_monotonic_s + duration_s
                limit = self._index_after(t_end)
                if limit > 1 and self.deadline(limit - 1) >= t_end:
                    limit -= 1
            clock, first = self._clock, self._on_first_tick
            while True:
                k = self.deadline_index
                tick(k, self.t0_monotonic_s + k * self._period)
                self._record_compute(clock())
                if first is not None and self.executed_ticks == 1:
                    first()
                if max_ticks is not None and self.executed_ticks >= max_ticks:
                    break
                if should_stop is not None and should_stop():
                    break
                if not self._wait(clock(), limit):
                    break
        finally:
            self.stop()
        return self.stats()

    def stats(self) -> LoopStats:
        """Statistics summary (computed now; allocates, so call it outside the loop)."""
        m_late, m_comp = min(self._n_late, self._history), min(self._n_comp, self._history)
        return LoopStats(
            self._frequency, self.executed_ticks, self.deadline_index, self.missed_deadlines,
            *sample_summary(self._late[:m_late], self._n_late, self._late_max),
            *sample_summary(self._comp[:m_comp], self._n_comp, self._comp_max), self.gc_collections, self.scheduler,
            None if self.affinity is None else list(self.affinity), self.memory_locked, self.fallback_reason,
        )


def sample_summary(kept: np.ndarray, n: int, mx: float) -> tuple[int, float, float, float, float]:
    """(samples, p50, p99, p99.9, max) in µs of a statistic's kept samples (s; numpy "linear" percentiles), n the
    samples taken, mx their maximum (s); NaN when there is none. LoopStats's lateness and compute fields."""
    m = min(n, len(kept))
    if m == 0:
        return 0, math.nan, math.nan, math.nan, math.nan
    p = np.percentile(kept[:m], (50.0, 99.0, 99.9)) * 1e6
    return m, float(p[0]), float(p[1]), float(p[2]), mx * 1e6
