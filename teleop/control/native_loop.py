"""NativeLoop: the live loop on a C++ thread that never takes the GIL (teleop/ik/kernel/loop.hpp).

The thread owns the whole cycle: it waits for each deadline (clock_nanosleep to an absolute time on CLOCK_MONOTONIC,
then a spin of ``spin_s``), takes the newest target from a lock-free single-producer/single-consumer queue, steps
the compiled chain (teleop.control.pipeline.CompiledPipeline's Pipeline: shaping, controller tick, simulated arm),
writes the log row into the recorder's shared-memory ring (teleop.record.ring's protocol, in C++) and keeps
FixedRateLoop's statistics. Its schedule is FixedRateLoop's, operation for operation (missed deadlines skipped,
executed + missed == deadline_index + 1); FixedRateLoop stays the reference (TELEOP_LOOP_PYTHON=1) and gives the
same rows for the same targets at the same deadlines (tests/equivalence/test_native_loop.py).

Threads (docs/ARCHITECTURE.md, "The native loop"):
- the loop thread (C++): touches only the Pipeline, the queue's consumer side, the ring and its own counters;
  SCHED_FIFO and pinning are set on it (by its thread id) through FixedRateLoop's own code, as for the Python loop.
- the feeder (Feeder, a Python thread): the source's poll() — the one admission path, teleop.stream.admit_payload,
  with its checks, reasons, counters and session rule — and push() of each accepted target into the queue.
- the main thread supervises: waits in timed waits of SUPERVISE_S with the GIL released (so SIGINT/SIGTERM
  handlers run within a few ms and stop the loop), calls on_first_tick, reports faults, inhibits targets when the
  log fails, and joins the thread on every path (the C++ destructor joins too).
Accounting: the loop takes the newest target queued by its tick; the others it took are superseded (as a poll
that read several); targets still queued when the loop ends are counted superseded too. ``returned`` is then the
targets the loop applied, and ``accepted == returned + superseded`` holds exactly (``adjust_counters``).
"""

from __future__ import annotations

import math
import os
import threading
import time
from contextlib import suppress
from dataclasses import dataclass, field

import numpy as np

from teleop.control.loop import FixedRateLoop, LoopStats, sample_summary
from teleop.errors import TeleopError

SUPERVISE_S = 0.002  # the main thread's timed wait: a signal is handled, and the loop stopped, within a few ms
QUEUE_CAPACITY = 4096  # accepted targets in flight between the feeder and the loop (a full queue refuses)
BURST_POLLS = 8  # polls the feeder may run ahead of the ticks after a quiet spell (then one per tick)


@dataclass
class NativeResults:
    """What a native run measured, per deadline k (< n_max): err_p (m), err_r (rad), delay (s, receive ->
    the tick that applied it; NaN where none); status_counts (per Status code), events {hold, halt, resume},
    the accounting of the queue, fault_tick / log_failed_tick (None: none)."""

    err_p: np.ndarray
    err_r: np.ndarray
    delay: np.ndarray
    status_counts: np.ndarray
    events: dict
    ticks: int
    returned: int
    superseded: int
    left_queued: int
    queue_full: int
    fault_tick: int | None
    log_failed_tick: int | None
    ring_head: int
    raw: dict = field(repr=False, default_factory=dict)


class NativeLoop:
    """The live loop's cycle on a C++ thread. pipe: a CompiledPipeline (None: the floor, a no-op tick that only
    waits and measures). frequency, spin_margin_s, realtime, priority, cpu, history: as FixedRateLoop's (whose code
    takes the scheduling and memory lock, for this loop's thread). n_max: the per-deadline arrays' length.
    Run it once: ``run(duration_s=..., max_ticks=..., should_stop=..., supervise=...)``; push() from one feeder."""

    def __init__(self, pipe=None, frequency: float = 1000.0, *, spin_margin_s: float = 2e-4,
                 realtime: bool | str = False, priority: int = 50, cpu: int | str | None = None,
                 history: int = 2**17, n_max: int = 0, queue_capacity: int = QUEUE_CAPACITY,
                 on_first_tick=None):
        from teleop.control.shaping_kernel import MODES
        from teleop.ik import kernel as kernel_mod

        kernel_mod._need()
        self._os = FixedRateLoop(frequency, spin_margin_s=spin_margin_s, realtime=realtime, priority=priority,
                                 cpu=cpu, manage_gc=False, history=1)
        self._pipe = pipe
        self._k = kernel_mod._kernel.NativeLoop(None if pipe is None else pipe._pl, self._os.period,
                                                float(spin_margin_s), int(history), int(n_max), int(queue_capacity))
        self._sessions = {} if pipe is None else pipe._sessions  # session -> id, shared with the pipeline
        self._modes = MODES
        self._on_first_tick = on_first_tick
        self._virtual = False
        self.results: NativeResults | None = None
        self.frequency, self.period = self._os.frequency, self._os.period

    # ------------------------------------------------------------------ set-up
    def attach_ring(self, hdr: np.ndarray, seq: np.ndarray, slots: np.ndarray, head_index: int, tail_index: int,
                    drops_index: int, head: int = 0, owner=None) -> None:
        """Write each tick's row into a ring laid out as the recorder's (teleop.record.ring): its header, seq and
        slots arrays, the header's HEAD/TAIL/DROPS indexes and the next row's index; `owner` (the Recorder) is
        kept alive with it. ``loop.attach_ring(*rec.ring_arrays(), owner=rec)``."""
        self._k.set_ring(hdr, seq, slots.view(np.uint8).reshape(-1), int(head_index), int(tail_index),
                         int(drops_index), int(head), owner)

    def use_virtual_clock(self, t0: float, t0_wall: float, inhibit_at: int = -1) -> None:
        """Tests: time jumps to each deadline (lateness and compute 0); t0 (monotonic s) and t0_wall (epoch s)
        given; targets pushed with release_k are taken from deadline release_k on; inhibit_at >= 0 inhibits
        targets after that tick's row, as a failing log does."""
        self._k.set_virtual_clock(float(t0), float(t0_wall), int(inhibit_at))
        self._virtual = True

    def push(self, target, release_k: int = 0) -> bool:
        """Hand an accepted target to the loop (from one thread at a time). False: the queue is full."""
        sid = self._sessions.get(target.session)
        if sid is None:
            sid = self._sessions[target.session] = len(self._sessions)
        from teleop.schema import SESSION_BYTES

        return self._k.push(float(target.receive_time_s), int(target.seq), sid,
                            target.session.encode()[:SESSION_BYTES], self._modes.get(target.mode, len(self._modes)),
                            bool(target.engaged), np.ascontiguousarray(target.position_m, float),
                            np.ascontiguousarray(target.quat_xyzw, float), int(release_k))

    # ------------------------------------------------------------------ the run
    ticks = property(lambda self: self._k.ticks, doc="Ticks run so far (read while it runs).")
    faults = property(lambda self: self._k.faults, doc="Controller faults so far.")
    queued = property(lambda self: self._k.queued, doc="Targets in the queue now.")

    def inhibit(self) -> None:
        """From now on nothing new is applied (the arm holds, then halts): the log is failing."""
        self._k.inhibit()

    def request_stop(self) -> None:
        self._k.request_stop()

    def run(self, *, duration_s: float | None = None, max_ticks: int | None = None, should_stop=None,
            supervise=None, helper_tids=()) -> LoopStats:
        """Start the thread, set its scheduling (FixedRateLoop's realtime / cpu, on the thread's id), let it go
        and supervise it until it ends: every SUPERVISE_S, on_first_tick once the first tick ran, supervise()
        (the caller's checks), should_stop() (True: the loop ends after its current tick). The thread is joined
        and the scheduling given back on every path. With the loop thread pinned, the supervising thread and
        helper_tids (the feeder) run on the other CPUs meanwhile (_keep_off_the_loop_cpu). Returns the LoopStats;
        self.results the rest."""
        k = self._k
        restore: dict = {}  # the supervising thread's affinity, given back at the end
        k.start(float(duration_s or 0.0), int(max_ticks or 0))
        try:
            self._os._tid = k.tid
            if not self._virtual:
                self._os._acquire_os()  # InputError (realtime = true refused): the thread is stopped below
            k.spin_s = self._os.spin_s
            restore = self._keep_off_the_loop_cpu(helper_tids)
            k.go()
            first = self._on_first_tick
            while True:
                done = k.wait(SUPERVISE_S)
                if first is not None and k.ticks >= 1:
                    first, _ = None, first()
                if supervise is not None:
                    supervise()
                if done:
                    break
                if should_stop is not None and should_stop():
                    k.request_stop()
        finally:
            k.join()
            self._os._release_os()
            for tid, cpus in restore.items():
                with suppress(OSError):
                    os.sched_setaffinity(tid, cpus)
        self.results = self._results(k.results())
        if self.results.raw["error"]:
            raise TeleopError(f"the native loop thread failed: {self.results.raw['error']}")
        return self.stats()

    def _keep_off_the_loop_cpu(self, tids) -> dict:
        """When the loop thread is pinned to one CPU and the process may use others: move the calling (supervising)
        thread and the helper threads `tids` (the feeder) off it, so that its CPU is the loop's alone. Returns
        {tid: previous affinity} for the main thread (the helpers end with the run)."""
        aff = self._os.affinity
        try:
            allowed = os.sched_getaffinity(0)
        except (OSError, AttributeError):
            return {}
        if not aff or len(aff) != 1 or len(allowed) < 2:
            return {}
        others = set(allowed) - set(aff)
        restore = {0: allowed}
        for tid in (0, *tids):
            with suppress(OSError):
                os.sched_setaffinity(tid, others)
        return restore

    def _results(self, r: dict) -> NativeResults:
        return NativeResults(
            r["err_p"], r["err_r"], r["delay"], np.asarray(r["status_counts"], np.int64),
            dict(zip(("hold", "halt", "resume"), r["events"])), int(r["executed"]), r["returned"], r["superseded"],
            r["left_queued"], r["queue_full"], None if r["fault_tick"] < 0 else r["fault_tick"],
            None if r["log_failed_tick"] < 0 else r["log_failed_tick"], r["ring_head"], r)

    def stats(self) -> LoopStats:
        r = self.results.raw
        o = self._os
        return LoopStats(self.frequency, r["executed"], r["deadline_index"], r["missed"],
                         *sample_summary(r["late"], r["n_late"], r["late_max"]),
                         *sample_summary(r["comp"], r["n_comp"], r["comp_max"]), 0,
                         o.scheduler, None if o.affinity is None else list(o.affinity), o.memory_locked,
                         o.fallback_reason)

    t0_monotonic_s = property(lambda self: self.results.raw["t0"] if self.results else math.nan)
    t0_wall_s = property(lambda self: self.results.raw["t0_wall"] if self.results else math.nan)

    def adjust_counters(self, counters) -> None:
        """Move what the loop superseded, and what it never took (still queued, or refused by a full queue), from
        the source's `returned` (the feeder's poll returned them) to `superseded`: then returned = targets
        applied, and every identity holds. Call it once, after the feeder stopped."""
        r = self.results
        if not (hasattr(counters, "returned") and hasattr(counters, "superseded")):
            return  # a source without that accounting
        moved = r.superseded + int(self._k.queued) + int(self._k.queue_full)  # queued now: the feeder has stopped
        counters.returned -= moved
        counters.superseded += moved


class Feeder(threading.Thread):
    """A thread that hands every target `source` accepts to the native loop: source.poll() (the one admission
    path), woken by the source's wait(timeout) where it has one (UDP: the socket readable; zenoh: a payload
    arrived), else every `idle_s`. It polls at most once per tick on average (the Python loop's bound under a
    flood: max_per_poll reads a tick; a quiet spell lends BURST_POLLS polls, so a datagram is never held for a
    tick when the stream is sparse), and not before the first tick. An exception is kept in ``error`` (the loop goes on without targets: it holds,
    then halts) and reported by the supervisor."""

    def __init__(self, source, loop: NativeLoop, idle_s: float = 5e-4, wait_s: float = 0.01):
        super().__init__(name="teleop-feeder", daemon=True)
        self.source, self.loop, self.idle_s, self.wait_s = source, loop, idle_s, wait_s
        self.error: BaseException | None = None
        self._stop_event = threading.Event()

    def run(self) -> None:
        src, loop, push, stop = self.source, self.loop, self.loop.push, self._stop_event
        wait = getattr(src, "wait", None)
        polls = 0
        try:
            while not stop.is_set():
                if wait is not None:
                    wait(self.wait_s)
                else:
                    time.sleep(self.idle_s)
                ticks = loop.ticks
                if polls >= ticks:  # the flood bound: one poll (max_per_poll reads) per tick, as the Python loop's
                    time.sleep(loop.period / 4)
                    continue
                polls = max(polls, ticks - BURST_POLLS) + 1  # quiet ticks lend at most BURST_POLLS polls
                target = src.poll()
                if target is not None:
                    push(target)
        except BaseException as exc:  # noqa: BLE001 - kept and reported; the loop must not die of it
            self.error = exc

    def stop(self, timeout: float = 1.0) -> None:
        self._stop_event.set()
        self.join(timeout)
