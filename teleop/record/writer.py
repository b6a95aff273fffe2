"""The recorder's writer process: batches of rows from the shared-memory ring (teleop.record.ring) to the sinks;
signals, the parent's death, sink failures and the final report as teleop.record.recorder's docstring says.
Also the sink bookkeeping Recorder.write_all shares (sink_entry, sink_factory, Writer)."""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path


from teleop.record.ring import (CRASHED, DONE, DRAINING, DROPS, ERROR, HEAD, HEARTBEAT, REPORT_BYTES, REPORT_LEN,
                                REPORT_OFF, RUNNING, SINK0, SINK_ERRORS, SINK_FIELDS, STATUS, STOP, TAIL, WRITER_PID,
                                close_segment, dtype_from_json, open_segment, ring_views, take_rows, unlink_segment)

_FAIL_LOCK = threading.Lock()  # Writer.fail: write_all's sink threads share the header's counters

# ------------------------------------------------------------------------------------- the writer process

_flags = {"signal": None, "parent_pid": None}


def _on_signal(signum, frame) -> None:
    _flags["signal"] = _flags["signal"] or signal.Signals(signum).name


def writer_interrupted() -> bool:
    """In the writer process: True once SIGTERM/SIGHUP arrived or the parent is gone. For a sink that
    has to wait for something (it must not hold the writer forever)."""
    return bool(_flags["signal"]) or (_flags["parent_pid"] is not None and os.getppid() != _flags["parent_pid"])


def writer_main(config_json: str) -> None:
    """Entry point of the writer process (spawned; its one argument is a JSON string)."""
    # A process group of its own: a SIGKILL (or Ctrl-C) sent to the run's process group must not take
    # the writer with it, or nobody would finalize the log and unlink the segment. It learns of the
    # parent's death from os.getppid() instead, and of a stop from the STOP flag.
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGHUP, _on_signal)
    cfg = json.loads(config_json)
    _flags["parent_pid"] = int(cfg["parent_pid"])
    try:
        w = Writer(cfg)
    except BaseException:
        unlink_segment(cfg["shm"])
        raise
    try:
        w.run()
    except BaseException:
        w.hdr[STATUS] = CRASHED
        raise  # multiprocessing prints the traceback; the exit code is 1
    finally:
        w.release()


def sink_entry(spec: str, index: int) -> dict:
    """A sink's bookkeeping in the writer (and in Recorder.write_all)."""
    return {"sink": spec, "obj": None, "rows": 0, "lost": 0, "unflushed": 0, "error": None, "errno": None,
            "index": index}


def sink_factory(spec: str):
    """The class (or callable) named by a sink spec "module:Class" (or "module:Outer.Inner")."""
    module, _, cls = spec.partition(":")
    factory = importlib.import_module(module)
    for part in cls.split("."):
        factory = getattr(factory, part)
    return factory


class NoSegment:
    """write_all's stand-in for the shared segment: Writer.finish stores its report there."""

    buf = bytearray(REPORT_OFF + REPORT_BYTES)


class Writer:
    def __init__(self, cfg: dict):
        self.cfg = cfg
        self.parent_pid = int(cfg["parent_pid"])
        self.dtype = dtype_from_json(cfg["dtype"])
        self.cap = int(cfg["capacity"])
        self.shm = open_segment(cfg["shm"])
        self.hdr, self.seq, self.slots = ring_views(self.shm.buf, self.cap, self.dtype.itemsize)
        self.hdr[WRITER_PID] = os.getpid()
        self.tail = int(self.hdr[TAIL])
        self.run_dir = Path(cfg["run_dir"])
        self.sinks: list[dict] = []

    def parent_gone(self) -> bool:
        return os.getppid() != self.parent_pid  # an orphan is re-parented (to init or a subreaper)

    def stop_reason(self) -> str | None:
        if self.hdr[STOP]:
            return "stop"
        if _flags["signal"]:
            return _flags["signal"]
        if self.parent_gone():
            return "parent died"
        return None

    def run(self) -> None:
        with contextlib.suppress(OSError):
            self.run_dir.mkdir(parents=True, exist_ok=True)  # else the sinks fail and say why
        for j, (spec, kwargs) in enumerate(self.cfg["sinks"]):
            s = sink_entry(spec, j)
            self.sinks.append(s)
            try:
                s["obj"] = sink_factory(spec)(run_dir=self.run_dir, meta=self.cfg["meta"], **kwargs)
            except Exception as exc:
                self.fail(s, exc, "open")
        self.hdr[STATUS] = RUNNING
        flush_s, poll_s = float(self.cfg["flush_s"]), float(self.cfg["poll_s"])
        last_flush = time.monotonic()
        while (reason := self.stop_reason()) is None:
            n = self.drain(int(self.hdr[HEAD]))
            self.hdr[HEARTBEAT] += 1
            now = time.monotonic()
            if now - last_flush >= flush_s:
                self.flush_all()
                last_flush = now
            if n < max(1, self.cap // 4):  # not far behind: let a batch build up
                time.sleep(poll_s)
        self.hdr[STATUS] = DRAINING
        # The parent can no longer write when it is gone: every published seq is a complete row
        # (also one whose HEAD store it did not live to make).
        self.drain(self.tail + self.cap if reason == "parent died" else int(self.hdr[HEAD]))
        self.flush_all(close=True)
        self.finish(reason)

    def drain(self, limit: int) -> int:
        total = 0
        while True:
            batch = take_rows(self.seq, self.slots, self.tail, limit)
            k = len(batch)
            if k == 0:
                return total
            self.tail += k
            self.hdr[TAIL] = self.tail  # frees the slots: the copy is ours
            total += k
            rows = batch.view(self.dtype)
            for s in self.sinks:
                if s["obj"] is None:
                    s["lost"] += k
                    self.hdr[SINK0 + SINK_FIELDS * s["index"] + 1] = s["lost"]
                    continue
                try:
                    s["obj"].write(rows)
                except Exception as exc:
                    s["lost"] += k
                    self.fail(s, exc, "write")
                    continue
                s["rows"] += k
                s["unflushed"] += k
                self.hdr[SINK0 + SINK_FIELDS * s["index"]] = s["rows"]

    def flush_all(self, close: bool = False, only: dict | None = None) -> None:
        for s in self.sinks if only is None else (only,):
            if s["obj"] is None or not (close or s["unflushed"]):
                continue
            try:
                s["obj"].flush()
                s["unflushed"] = 0
                if close:
                    obj, s["obj"] = s["obj"], None
                    if getattr(obj, "accepts_stats", False):  # e.g. McapSink records the ring's drops
                        obj.close({"drops": int(self.hdr[DROPS]), "accepted": int(self.hdr[HEAD])})
                    else:
                        obj.close()
            except Exception as exc:  # what was not known to be flushed is lost
                s["rows"] -= s["unflushed"]
                s["lost"] += s["unflushed"]
                s["unflushed"] = 0
                self.fail(s, exc, "close" if close else "flush")

    def fail(self, s: dict, exc: Exception, where: str) -> None:
        """A sink raised: report it, close it best effort, give it no more rows (under a lock: write_all's
        sink threads share the header's counters)."""
        with _FAIL_LOCK:
            self._fail(s, exc, where)

    def _fail(self, s: dict, exc: Exception, where: str) -> None:
        obj, s["obj"] = s["obj"], None
        if obj is not None:
            with contextlib.suppress(Exception):
                obj.close()
        code = exc.errno if isinstance(exc, OSError) and exc.errno else -1
        s["error"] = f"{where}: {type(exc).__name__}: {exc}"[:400]
        s["errno"] = code
        base = SINK0 + SINK_FIELDS * s["index"]
        self.hdr[base:base + SINK_FIELDS] = (s["rows"], s["lost"], 1, code)
        if not self.hdr[ERROR]:
            self.hdr[ERROR] = code
        self.hdr[SINK_ERRORS] += 1
        print(f"teleop recorder: sink {s['sink']} failed ({s['error']}) after {s['rows']} rows; its later "
              f"rows are counted as lost", file=sys.stderr, flush=True)

    def finish(self, reason: str) -> None:
        report = {"exit": reason, "accepted": max(int(self.hdr[HEAD]), self.tail), "written": self.tail,
                  "drops": int(self.hdr[DROPS]), "sink_errors": int(self.hdr[SINK_ERRORS]),
                  "sinks": [{k: s[k] for k in ("sink", "rows", "lost", "error", "errno")} for s in self.sinks]}
        data = json.dumps(report).encode()
        if len(data) > REPORT_BYTES:  # cannot happen with <= 8 sinks and 400-character errors
            data = json.dumps({k: v for k, v in report.items() if k != "sinks"}).encode()
        self.shm.buf[REPORT_OFF:REPORT_OFF + len(data)] = data
        self.hdr[REPORT_LEN] = len(data)  # published after the bytes
        with contextlib.suppress(OSError):
            tmp = self.run_dir / ".recorder.json.tmp"
            tmp.write_text(json.dumps(report, indent=2) + "\n")
            os.replace(tmp, self.run_dir / "recorder.json")
        self.hdr[STATUS] = DONE

    def release(self) -> None:
        for s in self.sinks:  # only after a crash of the writer itself
            if s["obj"] is not None:
                with contextlib.suppress(Exception):
                    s["obj"].close()
        unlink_segment(self.cfg["shm"])
        self.hdr = self.seq = self.slots = None
        close_segment(self.shm)
