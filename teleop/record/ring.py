"""The recorder's shared-memory ring: the header's fields, the segment's layout and life, and the consistent
read of published rows (the protocol is in teleop.record.recorder's docstring). Shared by the producer
(Recorder, in the loop's process) and the consumer (teleop.record.writer, in the writer process)."""

from __future__ import annotations

import contextlib
import sys
from multiprocessing import resource_tracker, shared_memory

import numpy as np


try:
    import _posixshmem
except ImportError:  # pragma: no cover - not POSIX
    _posixshmem = None

SEGMENT_PREFIX = "teleop_rec_"
MAX_SINKS = 8
HEAD, TAIL, DROPS, HEARTBEAT, STOP, STATUS, ERROR, SINK_ERRORS, REPORT_LEN, WRITER_PID = range(10)
SINK0, SINK_FIELDS = 16, 4  # per sink: rows delivered, rows lost, failed (0/1), errno
HEADER_LEN = 512
REPORT_OFF, REPORT_BYTES = HEADER_LEN * 8, 1 << 16
STATUSES = ("starting", "running", "draining", "done", "crashed")
STARTING, RUNNING, DRAINING, DONE, CRASHED = range(5)


def dtype_to_json(dt: np.dtype) -> dict:
    """A JSON-able description of a structured dtype (names, formats, shapes, offsets, itemsize, aligned)."""
    dt = np.dtype(dt)
    if dt.names is None or dt.hasobject:
        raise TypeError(f"a structured dtype without Python objects is required, got {dt}")
    fields = []
    for name in dt.names:
        f, off = dt.fields[name][:2]
        fmt = dtype_to_json(f.base) if f.base.names is not None else f.base.str
        fields.append([name, fmt, list(f.shape), off])
    return {"fields": fields, "itemsize": dt.itemsize, "aligned": bool(dt.isalignedstruct)}


def dtype_from_json(d: dict) -> np.dtype:
    """Inverse of dtype_to_json (the same layout, byte for byte)."""
    names, formats, offsets = [], [], []
    for name, fmt, shape, off in d["fields"]:
        base = dtype_from_json(fmt) if isinstance(fmt, dict) else np.dtype(fmt)
        names.append(name)
        formats.append((base, tuple(shape)) if shape else base)
        offsets.append(int(off))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": int(d["itemsize"]), "aligned": bool(d["aligned"])})


def ring_layout(capacity: int, itemsize: int) -> tuple[int, int, int]:
    """(seq offset, slots offset, total size) of the segment, bytes."""
    seq_off = REPORT_OFF + REPORT_BYTES
    slots_off = -(-(seq_off + 8 * capacity) // 64) * 64
    return seq_off, slots_off, slots_off + capacity * itemsize


def ring_views(buf, capacity: int, itemsize: int):
    seq_off, slots_off, _ = ring_layout(capacity, itemsize)
    return (np.ndarray((HEADER_LEN,), np.int64, buf, 0), np.ndarray((capacity,), np.int64, buf, seq_off),
            np.ndarray((capacity,), np.dtype((np.void, itemsize)), buf, slots_off))


def open_segment(name: str, size: int = 0) -> shared_memory.SharedMemory:
    """Create (size > 0) or attach, without leaving the segment to the resource tracker: we unlink it."""
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name, create=size > 0, size=size, track=False)
    shm = shared_memory.SharedMemory(name, create=size > 0, size=size)
    resource_tracker.unregister(shm._name, "shared_memory")  # 3.11 registers on create and on attach
    return shm


def unlink_segment(name: str) -> None:
    """Remove the segment's name (idempotent; never through the resource tracker)."""
    if _posixshmem is not None:
        with contextlib.suppress(FileNotFoundError):
            _posixshmem.shm_unlink("/" + name)


def close_segment(shm: shared_memory.SharedMemory) -> None:
    with contextlib.suppress(BufferError):  # a view still alive: the mapping goes with the process
        shm.close()


def take_rows(seq: np.ndarray, slots: np.ndarray, tail: int, limit: int) -> np.ndarray:
    """Copy the rows tail, tail+1, ... (< limit, up to the ring's end) whose seq is published before and
    after the copy; stops at the first slot that is not. Returns the accepted copies (slots' dtype)."""
    cap = len(seq)
    i0 = tail % cap
    m = min(limit - tail, cap - i0)
    if m <= 0:
        return slots[:0].copy()
    expected = np.arange(tail + 1, tail + m + 1, dtype=np.int64)
    before = seq[i0:i0 + m] == expected
    rows = slots[i0:i0 + m].copy()
    ok = before & (seq[i0:i0 + m] == expected)  # read again after the copy: it was not being rewritten
    k = m if ok.all() else int(np.argmin(ok))
    return rows[:k]


# ------------------------------------------------------------------------------------------ the producer

