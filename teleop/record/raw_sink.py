"""RawSink: rows appended to a file as raw bytes, behind one JSON header line. For tests and debugging.

File layout: one line of JSON, ``{"format": "teleop.raw", "version": 1, "dtype": <dtype_to_json>,
"meta": {...}}`` + ``\\n``, then the rows' bytes (dtype.itemsize each, in tick order). The header is
written with the first batch (a sink learns the dtype from its rows); a file closed without rows gets
``"dtype": null``. The file is unbuffered: after write() returns, the rows are in the kernel (they survive
the process); flush() adds os.fsync when fsync=True. A write that fails part-way is cut back to the last
whole row, so the file always holds whole rows. ``read_raw(path) -> (meta, rows)`` reads it (no pickle).

Test helpers (importable by the writer process): ``max_bytes`` makes RawSink raise OSError(ENOSPC) once
the file would exceed that size; StallingRawSink waits before each write; FsizeLimitedRawSink sets
RLIMIT_FSIZE on the (writer) process, so a real write fails with EFBIG.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import time
from pathlib import Path

import numpy as np

from teleop.record.ring import dtype_from_json, dtype_to_json
from teleop.record.writer import writer_interrupted

FORMAT = "teleop.raw"


class RawSink:
    """Append rows to run_dir/filename (see the module docstring). fsync: flush() also fsyncs;
    max_bytes: raise OSError(ENOSPC) once the file would exceed this many bytes (a deterministic full disk)."""

    def __init__(self, run_dir, meta: dict, filename: str = "rows.bin", fsync: bool = False,
                 max_bytes: int | None = None):
        self.path = Path(run_dir) / filename
        self.meta, self.fsync = meta, bool(fsync)
        self.max_bytes = None if max_bytes is None else int(max_bytes)
        self.dtype: np.dtype | None = None
        self.rows = 0
        self._size = 0
        self._f = open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def _header(self, dtype) -> bytes:
        desc = None if dtype is None else dtype_to_json(dtype)
        return (json.dumps({"format": FORMAT, "version": 1, "dtype": desc, "meta": self.meta}) + "\n").encode()

    def write(self, rows: np.ndarray) -> None:
        if self.dtype is None:
            self._append(self._header(rows.dtype))
            self.dtype = rows.dtype
        elif rows.dtype != self.dtype:
            raise TypeError(f"rows of {rows.dtype}, the file holds {self.dtype}")
        self._append(np.ascontiguousarray(rows).view(np.uint8))
        self.rows += len(rows)

    def _append(self, data) -> None:
        view, good = memoryview(data).cast("B"), self._size
        try:
            while view:
                n = len(view)
                if self.max_bytes is not None:
                    n = min(n, self.max_bytes - self._size)
                    if n <= 0:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
                n = self._f.write(view[:n])
                self._size += n
                view = view[n:]
        except OSError:
            try:  # back to the last whole row (or to empty, when the header itself failed)
                os.ftruncate(self._f.fileno(), good)
                self._f.seek(good)
                self._size = good
            except OSError:
                pass
            raise

    def flush(self) -> None:
        if self.fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if self._f.closed:
            return
        try:
            if self.dtype is None and self._size == 0:
                self._append(self._header(None))
            self.flush()
        finally:
            self._f.close()


class StallingRawSink(RawSink):
    """A RawSink that sleeps stall_s before each write and, with gate=path, waits until that file exists
    (or the writer is interrupted: SIGTERM, or its parent gone)."""

    def __init__(self, run_dir, meta: dict, stall_s: float = 0.0, gate: str | None = None, **kwargs):
        super().__init__(run_dir, meta, **kwargs)
        self.stall_s, self.gate = float(stall_s), gate

    def write(self, rows: np.ndarray) -> None:
        while self.gate is not None and not os.path.exists(self.gate) and not writer_interrupted():
            time.sleep(0.001)
        if self.stall_s > 0:
            time.sleep(self.stall_s)
        super().write(rows)


class FsizeLimitedRawSink(RawSink):
    """A RawSink whose process may not write files larger than fsize_bytes (RLIMIT_FSIZE, process-wide:
    meant for the writer process of a test). SIGXFSZ is ignored, so the write raises EFBIG instead."""

    def __init__(self, run_dir, meta: dict, fsize_bytes: int, **kwargs):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(fsize_bytes), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        super().__init__(run_dir, meta, **kwargs)


def read_raw(path) -> tuple[dict, np.ndarray]:
    """(meta, rows) of a RawSink file; a partial last row (a write cut short by a crash) is left out."""
    data = Path(path).read_bytes()
    end = data.find(b"\n")
    if end < 0:
        raise ValueError(f"{path}: no header line yet")
    head = json.loads(data[:end])
    if head.get("format") != FORMAT or head.get("version") != 1:
        raise ValueError(f"{path}: not a {FORMAT} v1 file")
    if head["dtype"] is None:
        return head["meta"], np.empty(0, np.dtype([]))
    dt = dtype_from_json(head["dtype"])
    body = memoryview(data)[end + 1:]
    n = len(body) // dt.itemsize
    # bytearray, not .copy(): numpy copies a structured dtype field by field, leaving the padding undefined
    return head["meta"], np.frombuffer(bytearray(body[:n * dt.itemsize]), dt)
