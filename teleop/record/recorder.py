"""Recorder: the tick puts one row into a shared-memory ring; a writer process hands batches to the sinks.

    rec = Recorder(row_dtype(nq, nv), run_dir, [("teleop.record.raw_sink:RawSink", {})], meta={...})
    with rec:                       # start(): spawn the writer, wait until its sinks are open
        ok = rec.put(row)           # in the tick: O(1), never blocks, no allocation; False = dropped
    report = rec.report             # stop(): drain, finalize the sinks, join, unlink; the writer's report

Why a process: sink encoders cost tens of µs per message and a thread holding the GIL can delay the
loop's wake-up by the 5 ms switch interval (docs: DESIGN.md, Recorder). The writer is started with the
"spawn" context (the parent may have threads) and receives one JSON string (segment name, dtype
description, run_dir, sink specs ("module:Class", kwargs), meta): nothing is unpickled that did not
come from this code. Sinks are built in the writer as ``Class(run_dir=Path, meta=dict, **kwargs)`` and
must have ``write(rows)`` (a contiguous structured array, tick order), ``flush()`` and ``close()``.

Shared memory (one segment, named ``teleop_rec_<parent pid>_<random>``, in /dev/shm on Linux):
    header  int64[512]  HEAD rows accepted by put, TAIL rows consumed by the writer, DROPS, HEARTBEAT
                        (writer passes), STOP (set by stop()), STATUS (starting/running/draining/done/
                        crashed), ERROR (errno of the first sink error, -1 for a non-OS error), SINK_ERRORS
                        (failed sinks), REPORT_LEN; per sink: rows delivered, rows lost, failed, errno
    report  64 KiB      the writer's final report (JSON), its length published last in REPORT_LEN
    seq     int64[cap]  slot i's sequence number: the global row index + 1
    slots   cap rows    the rows (written as raw bytes: a structured copy would go field by field)
Single producer (the thread that calls put) and single consumer (the writer); every field has exactly one
writing process, so no read-modify-write is ever shared.

Protocol (cannot tear): put copies the row into slot head % cap, THEN stores seq = head + 1, THEN HEAD. It
never overwrites a slot the writer has not consumed: when head - TAIL >= cap it counts a drop and returns
False. The writer reads HEAD, then for each slot reads seq, copies the row bytes, reads seq again, and
accepts the copy only when both reads equal the expected index + 1; it then advances TAIL (which frees
the slots). A slot whose seq is not yet published ends the batch.

Memory ordering. numpy's stores to shared memory are plain stores, and the stdlib has no memory fence
(ctypes cannot emit one). Each step above is a separate opaque C call, so the compiler cannot reorder them.
x86-64 (TSO) keeps stores in program order, loads in program order, and never moves a load after a later
store: seq-last + read-seq/copy/read-seq is then exact (a published seq implies the row bytes are visible;
the writer's copy is done before its TAIL store frees the slot). ARM64 gives no such guarantee for plain
accesses; there the protocol ASSUMES that the distance between the copy and the seq store (many hundreds
of instructions and calls through the interpreter) orders them in practice. The double read catches a slot
rewritten during the copy; it cannot catch a reordered publication. Not proven for weakly ordered CPUs.

Finalization (drain what is in the ring, flush + close every sink, write the report, unlink the segment):
    stop()          STOP flag; the writer drains up to HEAD (read after the flag), finalizes, exits. After
                    `timeout` stop() sends SIGTERM, after another `timeout` SIGKILL (then stop() unlinks).
    SIGTERM/SIGHUP  handled in the writer: drain up to HEAD as read then, finalize, exit.
    SIGINT          ignored by the writer (Ctrl-C reaches the whole process group, and the parent decides):
                    the parent's handler or `with` block calls stop(); a parent that dies of it instead
                    ends in one of the next two rows. A Ctrl-C before start() returns aborts the start
                    (no row was put yet).
    parent exit     the writer is a daemon: multiprocessing's atexit sends it SIGTERM (as above).
    parent death    (SIGKILL, crash) os.getppid() is checked every pass (a few ms): the orphan is
                    re-parented, so the pid changes. The writer drains every slot whose seq is published
                    (the parent can no longer write; this includes a row whose HEAD store it did not live
                    to make), finalizes, unlinks. (PR_SET_PDEATHSIG is not used: it fires when the parent
                    THREAD that started the writer ends, which is not the parent's death.)
The resource tracker of Python 3.11 registers the segment in both processes; both unregister it at once and
unlink it themselves (no "leaked shared_memory" warning, no double unlink, nothing left after a SIGKILL of
the parent). As for any "spawn" child, the parent's __main__ must be import-safe (``if __name__ ==
"__main__":``): the writer re-imports it.

A sink that raises (constructor, write, flush, close) is reported (stderr, header, report), closed best
effort and given no further rows: its rows from the failing batch on are counted as lost; a failed flush
or close also counts the rows since its last good flush as lost. Neither the writer nor the parent stops.
The writer also writes its report to run_dir/recorder.json (best effort).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import secrets
import time
from pathlib import Path

import numpy as np

from teleop.record.bulk import BulkWrite
from teleop.record.ring import (CRASHED, DROPS, HEAD, HEADER_LEN, MAX_SINKS, REPORT_BYTES, REPORT_LEN, REPORT_OFF,
                                SEGMENT_PREFIX, SINK_ERRORS, STARTING, STATUS, STATUSES, STOP, TAIL, close_segment,
                                dtype_to_json, open_segment, ring_layout, ring_views, unlink_segment)
from teleop.record.writer import writer_main


class Recorder:
    """Shared-memory ring + writer process (see the module docstring).

    dtype: the row dtype (teleop.schema.row_dtype(nq, nv)); run_dir: the run folder (created by
    the writer); sinks: [("module:Class" or a class, kwargs), ...] (kwargs JSON-able; at most 8 sinks);
    capacity: ring rows (16384 = 16 s at 1 kHz); flush_s: the sinks' flush() period while rows arrive;
    poll_s: the writer's sleep between passes; meta: JSON-able dict handed to every sink.
    """

    def __init__(self, dtype: np.dtype, run_dir, sinks, capacity: int = 16384, flush_s: float = 0.25,
                 meta: dict | None = None, poll_s: float = 0.005):
        self.dtype = np.dtype(dtype)
        self._dtype_json = dtype_to_json(self.dtype)
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1 row, got {capacity!r}")
        if not (flush_s > 0 and poll_s > 0):
            raise ValueError(f"flush_s and poll_s must be > 0 s, got {flush_s!r}, {poll_s!r}")
        self.capacity, self.flush_s, self.poll_s = int(capacity), float(flush_s), float(poll_s)
        self.run_dir = Path(run_dir)
        self.sinks = [(s if isinstance(s, str) else f"{s.__module__}:{s.__qualname__}", dict(kw or {}))
                      for s, kw in sinks]
        if len(self.sinks) > MAX_SINKS:
            raise ValueError(f"at most {MAX_SINKS} sinks, got {len(self.sinks)}")
        for spec, _ in self.sinks:
            if ":" not in spec:
                raise ValueError(f"a sink is 'module:Class', got {spec!r}")
        self.meta = dict(meta or {})
        json.dumps([self.sinks, self.meta])  # fail here, not in the writer, when not JSON-able
        self.name: str | None = None
        self.report: dict | None = None
        self._proc = self._shm = None
        self._vdt = np.dtype((np.void, self.dtype.itemsize))
        self._hdr = np.zeros(HEADER_LEN, np.int64)  # until start() and after stop(): local, put() drops
        self._seq = self._slots = None
        self._cap = 0
        self._head = 0
        self._seen = None  # the last dtype object put() accepted (an identity check per put)

    # hot path ------------------------------------------------------------------------------------
    def put(self, row: np.ndarray) -> bool:
        """Copy one row (a 0-d array, or np.void, of self.dtype) into the ring; False (and one drop
        counted) when the ring is full, or before start() / after stop(). O(1), no allocation kept."""
        if row.dtype is not self._seen or row.ndim:
            self._check(row)
        hdr = self._hdr
        head = self._head
        if head - hdr[TAIL] >= self._cap:
            hdr[DROPS] += 1
            return False
        i = head % self._cap
        self._slots[i] = row.view(self._vdt)
        head += 1
        self._seq[i] = head  # published after the row bytes: see "Memory ordering"
        hdr[HEAD] = head
        self._head = head
        return True

    def ring_arrays(self) -> tuple:
        """(header, seq, slots, HEAD, TAIL, DROPS, next head): the ring for a producer outside Python (the native
        loop, teleop.control.native_loop.NativeLoop.attach_ring), which follows put()'s protocol; call
        producer_done() after it stopped, before put() is used again."""
        return self._hdr, self._seq, self._slots, HEAD, TAIL, DROPS, self._head

    def producer_done(self) -> None:
        """The outside producer stopped: put() continues from the HEAD it published."""
        self._head = int(self._hdr[HEAD])

    def _check(self, row) -> None:
        if not isinstance(row, (np.ndarray, np.void)) or row.ndim != 0 or row.dtype != self.dtype:
            raise TypeError(f"put() takes a 0-d row of the recorder's dtype, got "
                            f"{type(row).__name__} {getattr(row, 'shape', '')} {getattr(row, 'dtype', '')}")
        self._seen = row.dtype

    # counters --------------------------------------------------------------------------------------
    drops = property(lambda self: int(self._hdr[DROPS]), doc="Rows put() refused (ring full, or not running).")
    written = property(lambda self: int(self._hdr[TAIL]), doc="Rows the writer took from the ring.")
    accepted = property(lambda self: int(self._hdr[HEAD]), doc="Rows put() stored in the ring.")
    sink_errors = property(lambda self: int(self._hdr[SINK_ERRORS]), doc="Sinks that failed so far.")
    status = property(lambda self: STATUSES[int(self._hdr[STATUS])], doc="The writer's state.")

    @property
    def writer_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    # lifecycle -------------------------------------------------------------------------------------
    def start(self, timeout: float = 60.0) -> Recorder:
        """Create the segment, spawn the writer, and wait until its sinks are built (or it exited)."""
        if self._proc is not None:
            raise RuntimeError("Recorder.start(): already started")
        self.name = f"{SEGMENT_PREFIX}{os.getpid()}_{secrets.token_hex(4)}"
        size = ring_layout(self.capacity, self.dtype.itemsize)[2]
        self._shm = open_segment(self.name, size)
        # Touch every page now: put() must not page-fault in the tick (and RSS stays flat afterwards).
        np.frombuffer(self._shm.buf, np.uint8)[:] = 0
        drops = self._hdr[DROPS]
        self._hdr, self._seq, self._slots = ring_views(self._shm.buf, self.capacity, self.dtype.itemsize)
        self._hdr[DROPS] = drops  # put() before start() counted drops too
        config = {"shm": self.name, "capacity": self.capacity, "dtype": self._dtype_json,
                  "run_dir": str(self.run_dir), "sinks": self.sinks, "meta": self.meta,
                  "flush_s": self.flush_s, "poll_s": self.poll_s, "parent_pid": os.getpid()}
        ctx = mp.get_context("spawn")
        self._proc = ctx.Process(target=writer_main, args=(json.dumps(config),), name="teleop-recorder",
                                 daemon=True)
        try:
            self._proc.start()
            t_end = time.monotonic() + timeout
            while self._hdr[STATUS] == STARTING and self._proc.is_alive() and time.monotonic() < t_end:
                time.sleep(0.001)
        except BaseException:  # e.g. Ctrl-C while the writer starts: no row was put yet
            self.stop(timeout=5.0)
            raise
        if self._hdr[STATUS] in (STARTING, CRASHED):
            self.stop(timeout=5.0)
            raise RuntimeError(f"the recorder's writer did not start (exit code {self._proc.exitcode})")
        self._cap = self.capacity
        return self

    def stop(self, timeout: float = 30.0) -> dict:
        """Stop the writer (drain, finalize the sinks), join it, unlink the segment; return its report:
        exit reason, rows accepted / written, drops, sink errors, per sink rows and lost rows. Idempotent.
        Call it from the producer's thread (or once the producer is done): put() and stop() never overlap."""
        if self.report is not None or self._proc is None:
            return self.report or {}
        self._cap = 0  # from now on put() drops
        hdr, p = self._hdr, self._proc
        hdr[STOP] = 1
        if p.pid is not None:
            p.join(timeout)
        if p.is_alive():
            p.terminate()  # SIGTERM: the writer finalizes
            p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join()
        n = int(hdr[REPORT_LEN])
        if 0 < n <= REPORT_BYTES:
            report = json.loads(bytes(self._shm.buf[REPORT_OFF:REPORT_OFF + n]))
        else:  # the writer died without a report: what the header says
            report = {"exit": "writer lost", "accepted": int(hdr[HEAD]), "written": int(hdr[TAIL]),
                      "drops": int(hdr[DROPS]), "sink_errors": int(hdr[SINK_ERRORS]), "sinks": []}
        report["drops"] = int(hdr[DROPS])  # put() may have counted more after the writer's report
        report["exitcode"] = p.exitcode
        self.report = report
        self._release()
        return report

    @staticmethod
    def shared_rows(dtype: np.dtype, n: int) -> np.ndarray:
        """n zeroed rows in anonymous shared memory: what write_all's forked children see as it is filled."""
        import mmap

        dtype = np.dtype(dtype)
        buf = mmap.mmap(-1, max(1, n * dtype.itemsize))
        return np.frombuffer(buf, dtype, count=n)

    def write_all(self, rows: np.ndarray, chunk_rows: int = 4096, parallel: str | bool = "thread", produce=None,
                  block_rows: int = 8192) -> dict:
        """Offline: every row of a batch (a 1-d array of self.dtype, e.g. a replay's) through the same sinks,
        without the ring or the writer process; each sink gets the same open / write / flush / close calls as
        from the writer. `parallel` (with several sinks): "thread" (or True) runs each sink in a thread of its
        own: the MCAP sink's compiled encoder, zstd, file writes and the Rerun SDK's encoding release the GIL,
        and threads cost no copy-on-write page faults (a fork of this process costs ~0.1 s of CPU in both
        processes); "fork" runs each sink but the last in a forked child (its counts sent back through a pipe;
        for encoders that hold the GIL, e.g. the numpy MCAP encoder); False: one after the other.
        `produce(begin, end)`: rows[begin:end] are filled by it, block by block (`block_rows`), in a thread of
        their own, while the sinks write the blocks already filled (with "fork", rows must live in shared
        memory, `shared_rows`, for the children to see them; an exception in produce is raised here once the
        sinks are closed). Returns the same report as stop() (and writes recorder.json); a child that dies has
        its sink's rows counted lost. Not with start(): a Recorder is used either live (put) or offline
        (write_all). The garbage collector is off meanwhile (restored after): the sinks allocate many small
        objects, and each collection would walk every object of the process (~70 000 after importing Pinocchio,
        numpy and the Rerun SDK; 40 ms over a 60 s replay), holding the GIL the other threads want."""
        import gc

        enabled = gc.isenabled()
        gc.disable()
        try:
            return self._write_all(rows, chunk_rows, parallel, produce, block_rows)
        finally:
            if enabled:
                gc.enable()

    def _write_all(self, rows: np.ndarray, chunk_rows: int, parallel, produce, block_rows: int) -> dict:
        if self._proc is not None:
            raise RuntimeError("Recorder.write_all(): the writer process is running (a live recorder)")
        rows = np.asarray(rows)
        if rows.ndim != 1 or rows.dtype != self.dtype:
            raise TypeError(f"write_all() takes a 1-d array of the recorder's dtype, got {rows.shape} {rows.dtype}")
        report = BulkWrite(self.run_dir, self.sinks, self.meta, rows, chunk_rows).run(parallel, produce, block_rows)
        self.report = report
        return report

    def _release(self) -> None:
        self._cap = 0
        self._hdr = self._hdr.copy()  # counters stay readable
        self._seq = self._slots = None
        if self._shm is not None:
            unlink_segment(self.name)
            close_segment(self._shm)
            self._shm = None

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


