"""Recorder.write_all's work: a whole batch of rows through the recorder's sinks offline, without the ring or the
writer process (each sink gets the same open / write / flush / close calls as from the writer), in threads, in
forked children, or one after the other, optionally while a producer fills the rows block by block. The
contract (parallel modes, produce, the report) is Recorder.write_all's docstring."""

from __future__ import annotations

import contextlib
import json
import os
import threading
from pathlib import Path

import numpy as np

from teleop.record.ring import ERROR, HEAD, HEADER_LEN, SINK0, SINK_ERRORS, SINK_FIELDS, TAIL
from teleop.record.writer import NoSegment, Writer, sink_entry, sink_factory

PARALLEL = ("thread", "fork", True, False)
_CHILD_KEYS = ("rows", "lost", "unflushed", "error", "errno")  # what a forked child reports of its sink


class BulkWrite:
    """One write_all: the sinks' bookkeeping (a Writer without a segment), their factories, the forked children."""

    def __init__(self, run_dir: Path, sinks: list, meta: dict, rows: np.ndarray, chunk_rows: int):
        self.run_dir, self.rows, self.chunk_rows, self.meta = run_dir, rows, chunk_rows, meta
        self.n = len(rows)
        w = self.w = Writer.__new__(Writer)  # its sink bookkeeping, without a segment
        w.run_dir, w.sinks = run_dir, []
        self.hdr = w.hdr = np.zeros(HEADER_LEN, np.int64)
        w.cfg = {"sinks": sinks, "meta": meta}
        with contextlib.suppress(OSError):
            run_dir.mkdir(parents=True, exist_ok=True)
        self.hdr[HEAD] = self.n
        self.factories = []
        for j, (spec, kwargs) in enumerate(sinks):
            s = sink_entry(spec, j)
            w.sinks.append(s)
            try:  # imported here, before any fork
                factory = sink_factory(spec)
            except Exception as exc:
                factory = None
                w.fail(s, exc, "open")
            self.factories.append((factory, kwargs))
        self.children = []  # (sink, pid, report fd, block fd)

    # ------------------------------------------------------------------ one sink
    def one(self, s: dict, ends) -> None:
        """Open the sink, write the rows up to each end in turn, flush and close."""
        w, rows, chunk_rows = self.w, self.rows, self.chunk_rows
        factory, kwargs = self.factories[s["index"]]
        if factory is not None:
            try:
                s["obj"] = factory(run_dir=self.run_dir, meta=self.meta, **kwargs)
            except Exception as exc:
                w.fail(s, exc, "open")
        done = 0
        for end in ends:
            for i in range(done, end, chunk_rows):
                part = rows[i:min(i + chunk_rows, end)]
                if s["obj"] is None:
                    s["lost"] += len(part)
                    continue
                try:
                    s["obj"].write(part)
                except Exception as exc:
                    s["lost"] += len(part)
                    w.fail(s, exc, "write")
                    continue
                s["rows"] += len(part)
                s["unflushed"] += len(part)
            done = max(done, end)
        w.flush_all(close=True, only=s)

    @staticmethod
    def _pipe_ends(fd: int):
        """A child's blocks: 8-byte ends until EOF."""
        with os.fdopen(fd, "rb") as f:
            while len(b := f.read(8)) == 8:
                yield int.from_bytes(b, "little")

    # ------------------------------------------------------------------ the whole batch
    def run(self, parallel, produce, block_rows: int) -> dict:
        if parallel not in PARALLEL:
            raise ValueError(f"write_all: parallel must be 'thread', 'fork' or False, not {parallel!r}")
        sinks = self.w.sinks
        threads = parallel in ("thread", True) and len(sinks) > 1
        forking = parallel == "fork" and len(sinks) > 1 and hasattr(os, "fork")
        for s in (sinks[:-1] if forking else ()):
            self._fork(s, produce)
        local = sinks[-1:] if forking else sinks
        failure = []
        if produce is None:
            for _, _, _, bw in self.children:
                os.close(bw)
            if threads:
                self._in_threads(local, lambda: [self.n])
            else:
                for s in local:
                    self.one(s, [self.n])
        else:
            self._with_producer(local, threads, produce, block_rows, failure)
        self._collect()
        if failure:
            raise failure[0]
        return self._finish()

    def _fork(self, s: dict, produce) -> None:
        """This sink in a forked child, its counts sent back through a pipe (and, with a producer, the blocks'
        ends sent to it through another)."""
        r, wr = os.pipe()
        br, bw = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: this sink only, its counts back through the pipe
            code = 0
            try:
                os.close(r)
                os.close(bw)
                for _, _, _, other in self.children:
                    os.close(other)
                self.one(s, self._pipe_ends(br) if produce is not None else [self.n])
                os.write(wr, json.dumps({k: s[k] for k in _CHILD_KEYS}).encode())
            except BaseException:  # never return into the parent's code
                code = 1
            finally:
                os._exit(code)
        os.close(wr)
        os.close(br)
        self.children.append((s, pid, r, bw))

    def _in_threads(self, local: list, ends_of) -> None:
        """Each local sink in a thread of its own, over the ends ends_of() gives."""
        ts = [threading.Thread(target=self.one, args=(s, ends_of()), name=f"teleop-write-all-{s['index']}")
              for s in local]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    def _with_producer(self, local: list, threads: bool, produce, block_rows: int, failure: list) -> None:
        """produce(begin, end) fills the rows block by block in a thread of its own; the sinks write each block
        as it is ready (the children get its end through their pipe)."""
        n, children = self.n, self.children
        cond = threading.Condition()
        state = {"ready": 0, "done": False}

        def producer() -> None:
            try:
                for begin in range(0, n, block_rows):
                    end = min(n, begin + block_rows)
                    produce(begin, end)
                    for _, _, _, bw in children:
                        with contextlib.suppress(OSError):
                            os.write(bw, end.to_bytes(8, "little"))
                    with cond:
                        state["ready"] = end
                        cond.notify_all()
            except BaseException as exc:  # raised in the caller's thread (run)
                failure.append(exc)
            finally:
                for _, _, _, bw in children:
                    with contextlib.suppress(OSError):
                        os.close(bw)
                with cond:
                    state["done"] = True
                    cond.notify_all()

        def local_ends():
            seen = 0
            while True:
                with cond:
                    while state["ready"] == seen and not state["done"]:
                        cond.wait()
                    ready, done = state["ready"], state["done"]
                if ready > seen:
                    seen = ready
                    yield ready
                elif done:
                    return

        thread = threading.Thread(target=producer, name="teleop-write-all-producer")
        thread.start()
        try:
            if threads:
                self._in_threads(local, local_ends)
            elif len(local) == 1:
                self.one(local[0], local_ends())
            else:  # no fork: the sinks one after the other, once every row is there
                for _ in local_ends():
                    pass
                for s in local:
                    self.one(s, [state["ready"]])
        finally:
            thread.join()

    def _collect(self) -> None:
        """Each child's counts, from its pipe; a child that died has its sink's rows counted lost."""
        hdr, n = self.hdr, self.n
        for s, pid, r, _ in self.children:
            with os.fdopen(r, "rb") as f:
                data = f.read()
            os.waitpid(pid, 0)
            if data:
                s.update(json.loads(data))
                if s["error"]:  # the child's w.fail counted it there
                    hdr[SINK_ERRORS] += 1
                    base = SINK0 + SINK_FIELDS * s["index"]
                    hdr[base:base + SINK_FIELDS] = (s["rows"], s["lost"], 1, s["errno"] or -1)
                    if not hdr[ERROR]:
                        hdr[ERROR] = s["errno"] or -1
            else:
                s["lost"], s["rows"] = n - s["rows"], 0
                s["error"], s["errno"] = "write: the sink's process died", -1
                hdr[SINK_ERRORS] += 1

    def _finish(self) -> dict:
        w, hdr, n = self.w, self.hdr, self.n
        w.tail = n
        hdr[TAIL] = w.tail
        w.shm = NoSegment()
        w.finish("stop")
        return {"exit": "stop", "accepted": n, "written": n, "drops": 0,
                "sink_errors": int(hdr[SINK_ERRORS]),
                "sinks": [{k: s[k] for k in ("sink", "rows", "lost", "error", "errno")} for s in w.sinks],
                "exitcode": None}
