"""`teleop replay LOG`: re-run a recorded run offline, bit for bit, or as a what-if.

    log = load_log("logs/RUN")                      # a run folder or its run.mcap (finalized or not)
    r = replay(log)                                 # the recorded config: r["bit_identical"]
    r = replay(log, ["ik.method=pinv"], out_dir="logs/RUN-pinv")   # a what-if, written as a run folder
    print(format_report(r))

Reading (``load_log``). The MCAP is read front to back with our own decoders (teleop.record.cdr's fixed
layouts, numpy, no per-message Python): every complete chunk up to the end of the file, so a file whose
writer died (not finalized, possibly cut in the middle of a record) gives every tick up to its last
complete chunk. A chunk is read through its Message Index records, or walked record by record when they
may be incomplete (the last chunk of an unfinalized file). The chunks are decompressed in two threads into
large buffers, each channel's messages located in a few numpy operations and gathered at once (_FastReader);
a file it would read otherwise than chunk by chunk (an index pointing outside its chunk, ...) is read
again by the reference reader (_Reader), whose results and errors are the definition. The schemas must be ours
(teleop.record.cdr.schema_text): replay reads logs written by teleop.record.mcap_sink only.
What a Log holds: the "teleop" metadata (``meta``), the resolved config (``config_dict`` and ``config``,
a teleop.config.Config), the URDF text (``/robot_description``, checked against ``urdf_sha256``), the
initial q bit for bit (``q0_f64_hex``), the recorded fingerprint, and per recorded executed tick (arrays
of length n, in tick order): tick, deadline_index, deadline_s, stamp_ns, status, ctl_mode, ref_kind,
method, iterations, has_target, err_pos_m, err_rot_rad, goal_p, goal_quat (``/teleop/tick``), q and q_cmd
as JointState positions (``q_joint``, ``q_cmd_joint``: one value per joint, atan2 angles for continuous
joints, bit-exact float64) and as Pinocchio configurations (``q``, ``q_cmd``: the same arrays when every
joint has one coordinate, else (cos, sin) rebuilt from the angle, not bit-exact), v_cmd, ee and reference
poses, the task error (6); and ``inputs``: {tick: Target} rebuilt bit for bit from ``/teleop/input``
(session, seq, mode, engaged, pose; receive_time_s = the recorded recv_s; sender_time_s = recv_s, the
sender's clock is not recorded), built when first read (the compiled replay reads the decoded records).

Replaying (``replay``). Robot, Controller, SimulatedArm and Pipeline are built exactly as
teleop.runner.Run.build does, from the log's URDF text, q0 and config (plus overrides); then for each
recorded executed tick n: t = deadline_s[n], target = the n-th poll of teleop.sources.replay.ReplaySource
(inputs.get(tick[n])), pipe.step(target, t) — no clock, no sleeping. The replayed q (the arm's measured
configuration at the start of the tick), q_cmd and v_cmd are compared with the recorded ones in the
JointState representation (bit for bit), and status, mode, iterations and error norms tick by tick. With
``out_dir`` every replayed tick is recorded like a live run (teleop.runner.make_recorder and RowFiller:
run.mcap and run.rrd with the recorded stamps; lateness and compute NaN), plus config.toml and
replay.json (the report). The report (a dict, JSON-able apart from ``per_tick``'s numpy arrays):
    ticks, first_tick, last_tick, contiguous, finalized, rate_hz, method {recorded, replayed}
    bit_identical      q, q_cmd, v_cmd, status, ctl_mode, iterations and error norms all equal bit for bit
    max_abs_dq_cmd, max_abs_dq, max_abs_dv_cmd   (rad or m; continuous joints wrapped into (-pi, pi])
    first_diff_tick    the first tick where any compared field differs (None when none does)
    fields             {field: {"differing_ticks", "first_tick"}} for each compared field
    fingerprint        {"match", "differs" [field names], "details" {field: {recorded, current}},
                        "ignored_differences", "libraries_differ" (the package versions and BLAS among
                        "differs"), "arithmetic_version" {recorded, current}} (teleop.record.fingerprint:
                        package versions, python, platform and kernel, machine, IK kernel, CPU model and
                        flags, BLAS/LAPACK and its runtime core, numpy's SIMD and the controller arithmetic's
                        version, 1 for a log without it; executable, cpu_count and cpu_affinity are ignored)
    what_if            True when the config (or q0) differs from the recorded one; config_changes
                       {key: [recorded, replayed]}
    comparison         recorded vs replayed side by side: tracking error (position m, rotation rad; mean,
                       p50, p99, max over the ticks with a goal, each run against its own goal),
                       joint_distance (|q_replayed - q_recorded| per tick in joint space: max, mean, p99),
                       iterations (total, mean, max), status_counts and ctl_mode_counts {label: count}
    per_tick           numpy arrays: tick, err_pos_m / err_rot_rad {recorded, replayed}, status,
                       iterations {recorded, replayed}, joint_distance, abs_dq_cmd (max over joints),
                       q and q_cmd (replayed, nq)
    warnings, speed {wall_s (the replay loop, and writing with out_dir), ticks_per_s, x_realtime, read_s
                       (load_log's time), x_realtime_with_reading, import_s (importing the sinks' modules,
                       before the timed region), path ("compiled": every tick in one C++
                       call, teleop.ik.kernel's Pipeline; "python": tick by tick)}, out (the run folder),
                       strict_failed
``strict=True`` raises ReplayMismatch (carrying the report, after writing out_dir) on any difference:
joints or fields not bit-identical, a fingerprint mismatch, or a changed config.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import mmap
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleop.errors import ConfigError, TeleopError
from teleop.info import decompress_chunk, json_values
from teleop.record.schema import EE_FRAME_TASKS
from teleop.sources.base import Target

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 0x07, 0x0C, 0x0F
MSG_HEADER = 31            # opcode u8, length u64, channel u16, sequence u32, log_time u64, publish_time u64
PER_TICK_TOPICS = ("/teleop/tick", "/joint_states", "/joint_command", "/ee_pose", "/reference_pose", "/ik/error")
INPUT_TOPIC = "/teleop/input"
URDF_TOPIC = "/robot_description"
READ_TOPICS = PER_TICK_TOPICS + (INPUT_TOPIC, URDF_TOPIC)
TARGET_MODES = ("absolute", "relative")
_WINDOW_BYTES = 64 << 20   # the fast reader's buffers of decompressed chunks (a 60 s, 1 kHz log: about one)

# fingerprint fields a bit-identical replay depends on; the others (paths, CPU count / affinity) do not
FINGERPRINT_FIELDS = ("packages", "python", "python_implementation", "platform", "os_kernel", "machine",
                      "ik_kernel", "cpu_model", "cpu_flags", "blas", "blas_core", "numpy_simd",
                      "arithmetic_version")
# the fields naming the libraries the arithmetic runs on: a difference there can change the bits without any
# change of ours (each package version, "packages.NAME", and the BLAS build and its runtime kernels)
LIBRARY_FIELDS = ("blas", "blas_core")
# a log whose fingerprint has no "arithmetic_version" was made before it existed: controller arithmetic v1
UNVERSIONED_ARITHMETIC = 1
FINGERPRINT_IGNORED = ("executable", "cpu_count", "cpu_affinity")
_BLAS_KEYS = ("name", "version", "found", "openblas configuration")  # not the include / lib directories
# config keys that do not change what the controller computes in a replay
INERT_PREFIXES = ("source.", "run.", "record.")
INERT_KEYS = ("loop.spin_margin_s", "loop.realtime", "loop.priority", "loop.cpu")
ROBOT_KEYS = ("robot.urdf", "robot.ee")


class ReplayError(TeleopError):
    """A log that cannot be replayed (not an MCAP, not teleop's layout, no ticks, bad overrides)."""


class ReplayMismatch(Exception):
    """strict replay found a difference; ``.report`` is the full report."""

    def __init__(self, report: dict):
        self.report = report
        super().__init__("replay differs from the recording: " + ", ".join(_difference_reasons(report)))


# =============================================================================================== reading
@dataclass
class Log:
    """A recorded run, as read by load_log (see the module docstring)."""

    path: Path
    finalized: bool
    truncated: bool
    meta: dict                       # the "teleop" metadata, JSON values decoded
    config_dict: dict                # the recorded resolved config
    config: object                   # teleop.config.Config rebuilt from it
    urdf_text: str
    ee_frame: str
    root_frame: str
    freeze: list
    joint_names: list
    nq: int
    nv: int
    rate_hz: float
    method: str
    q0: np.ndarray                   # (nq,) float64, bit-exact
    fingerprint: dict
    recorder: dict | None            # the "recorder" metadata (None when not finalized)
    # per recorded executed tick
    tick: np.ndarray
    deadline_index: np.ndarray
    deadline_s: np.ndarray
    stamp_ns: np.ndarray
    lateness_s: np.ndarray
    compute_s: np.ndarray
    status: np.ndarray
    ctl_mode: np.ndarray
    ref_kind: np.ndarray
    method_index: np.ndarray
    iterations: np.ndarray
    has_target: np.ndarray
    err_pos_m: np.ndarray
    err_rot_rad: np.ndarray
    goal_p: np.ndarray
    goal_quat: np.ndarray
    q_joint: np.ndarray              # (n, joints) /joint_states positions, bit-exact
    q_cmd_joint: np.ndarray          # (n, joints) /joint_command positions, bit-exact
    v_cmd: np.ndarray                # (n, nv)
    q: np.ndarray                    # (n, nq) Pinocchio q (bit-exact when nq == nv)
    q_cmd: np.ndarray                # (n, nq)
    ee_p: np.ndarray
    ee_quat: np.ndarray
    ref_p: np.ndarray
    ref_quat: np.ndarray
    err: np.ndarray                  # (n, 6)
    inputs: dict                     # {tick: Target} (load_log's: built on first access, see __getattr__)
    input_ticks: np.ndarray          # the ticks of /teleop/input, in order
    q_exact: bool                    # nq == nv: q and q_cmd are the recorded bits
    inhibit_tick: int | None = None  # summary.json: the tick after which the live run inhibited targets
    chunks: int = 0
    bad_chunks: int = 0
    config_dropped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    read_s: float = math.nan         # the time load_log took (s)

    def __post_init__(self):
        if isinstance(self.inputs, _LazyInputs):  # load_log's: the Targets are built when first read
            self.__dict__["_input_records"] = self.inputs.records
            del self.__dict__["inputs"]

    def __getattr__(self, name: str):
        # called only for an attribute not found: load_log's inputs, not built yet
        d = self.__dict__
        if name == "inputs" and "_input_records" in d:
            inputs = d["inputs"] = _targets(d["_input_records"])
            d["_input_targets"] = list(inputs.values())  # what _input_records(log) checks they still are
            return inputs
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def input_count(self) -> int:
        """len(inputs), without building them."""
        d = self.__dict__
        return len(d["inputs"]) if "inputs" in d else len(d["_input_records"])

    @property
    def ticks(self) -> int:
        return int(len(self.tick))

    @property
    def contiguous(self) -> bool:
        t = self.tick
        return bool(len(t) == 0 or (t[0] == 0 and np.all(np.diff(t) == 1)))


def _gather(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """(n, width) uint8: buf[o : o + width] for each offset o; the kernel's memcpy loop when it is built, else
    numpy's fancy indexing (the same bytes)."""
    from teleop.ik import kernel as kernel_mod

    if kernel_mod.available():
        return kernel_mod._kernel.gather(buf, np.ascontiguousarray(offsets, np.int64), width)
    return buf[offsets[:, None] + np.arange(width)]


_tls = threading.local()


def _crc32(data) -> int:
    """zlib.crc32 (teleop.record.mcap_sink.crc32: the kernel's carry-less-multiplication CRC where it has one)."""
    from teleop.record.mcap_sink import crc32

    return crc32(data)


def _decompress(compression: str, raw, usize: int) -> bytes:
    """teleop.info.decompress_chunk, with one ZstdDecompressor per thread, reused (it resets itself per call)."""
    if compression != "zstd":
        return decompress_chunk(compression, raw, usize)
    d = getattr(_tls, "zstd", None)
    if d is None:
        import zstandard
        d = _tls.zstd = zstandard.ZstdDecompressor()
    return d.decompress(raw, max_output_size=usize)


class _Block:
    """Messages of one channel with one payload length: their order keys (file order) and payloads, either
    gathered (``payload``, (n, width) uint8) or where they lie: payload i is buf[starts[i]:starts[i] + width]."""

    __slots__ = ("keys", "width", "payload", "buf", "starts")

    def __init__(self, keys: np.ndarray, width: int, payload=None, buf=None, starts=None):
        self.keys, self.width, self.payload, self.buf, self.starts = keys, width, payload, buf, starts

    def payloads(self) -> np.ndarray:
        return self.payload if self.payload is not None else _gather(self.buf, self.starts, self.width)

    def span(self, offset: int, nbytes: int) -> np.ndarray:
        """(n, nbytes) uint8, C-contiguous, our own: bytes offset .. offset + nbytes of every payload."""
        if self.payload is not None:
            return self.payload if (offset, nbytes) == (0, self.width) else \
                np.ascontiguousarray(self.payload[:, offset:offset + nbytes])
        return _gather(self.buf, self.starts + offset, nbytes)


class _Reader:
    """Schemas, channels, metadata and per-channel message payloads of an MCAP file: the reference reader,
    chunk by chunk (_FastReader reads well-formed files faster, with the same results)."""

    def __init__(self, path: Path):
        self.path = path
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, int]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.blocks: dict[int, list[_Block]] = {}
        self.finalized = self.truncated = False
        self.chunks = self.bad_chunks = 0
        self._order = 0

    # ------------------------------------------------------------------ records
    @staticmethod
    def _str(mv, pos: int) -> tuple[str, int]:
        (n,) = struct.unpack_from("<I", mv, pos)
        return bytes(mv[pos + 4:pos + 4 + n]).decode("utf-8", "replace"), pos + 4 + n

    def _record(self, op: int, body) -> None:
        if op == OP_SCHEMA:
            (sid,) = struct.unpack_from("<H", body, 0)
            name, p = self._str(body, 2)
            enc, p = self._str(body, p)
            (n,) = struct.unpack_from("<I", body, p)
            self.schemas[sid] = (name, enc, bytes(body[p + 4:p + 4 + n]))
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = self._str(body, 4)
            self.channels[cid] = (topic, sid)
        elif op == OP_METADATA:
            name, p = self._str(body, 0)
            (n,) = struct.unpack_from("<I", body, p)
            end, p, d = p + 4 + n, p + 4, {}
            while p < end:
                k, p = self._str(body, p)
                v, p = self._str(body, p)
                d[k] = v
            self.metadata[name] = d
        elif op == OP_MESSAGE:  # a message outside any chunk (not ours, but legal); a copy of our own (writable)
            (cid,) = struct.unpack_from("<H", body, 0)
            data = np.frombuffer(bytearray(body[22:]), np.uint8)[None]
            self.blocks.setdefault(cid, []).append(_Block(np.array([self._order], np.int64), data.shape[1], data))
            self._order += 1

    def _walk(self, data) -> dict[int, list[int]]:
        """The records of a chunk whose message indexes may be incomplete, one by one: message offsets per
        channel; the other records (schemas, channels, metadata) read as at the top level."""
        offs: dict[int, list[int]] = {}
        pos, size = 0, len(data)
        unpack = struct.unpack_from
        while pos + 9 <= size:
            op, ln = unpack("<BQ", data, pos)
            if pos + 9 + ln > size:
                break
            if op == OP_MESSAGE:
                (cid,) = unpack("<H", data, pos + 9)
                offs.setdefault(cid, []).append(pos)
            else:
                self._record(op, memoryview(data)[pos + 9:pos + 9 + ln])
            pos += 9 + ln
        return offs

    @classmethod
    def _chunk_header(cls, body) -> tuple[int, int, str, object]:
        """A Chunk record's (uncompressed size, CRC, compression, compressed records: a view of body)."""
        t0, t1, usize, crc = struct.unpack_from("<QQQI", body, 0)
        compression, p = cls._str(body, 28)
        (n,) = struct.unpack_from("<Q", body, p)
        return usize, crc, compression, body[p + 8:p + 8 + n]

    def _wanted(self) -> set[int]:
        """The channels read (READ_TOPICS) among those known so far."""
        return {cid for cid, (topic, _) in self.channels.items() if topic in READ_TOPICS}

    def _start_chunk(self, body):
        """At a Chunk record: what _chunk gets once its message indexes are read (here: the record itself)."""
        return body

    def _chunk(self, body, indexes: list[tuple[int, np.ndarray]] | None) -> None:
        """A chunk and its message indexes [(channel id, (log time, offset) pairs)], or None: walk its records."""
        usize, crc, compression, raw = self._chunk_header(body)
        try:
            data = _decompress(compression, bytes(raw), usize)
        except Exception:
            self.bad_chunks += 1
            return
        if len(data) != usize or (crc and _crc32(data) != crc):
            self.bad_chunks += 1
            return
        self.chunks += 1
        arr = np.frombuffer(data, np.uint8)
        if indexes is None:  # walk the records: message offsets per channel
            indexes = [(cid, np.array(o, np.int64)) for cid, o in self._walk(data).items()]
        else:
            indexes = [(cid, e[:, 1].astype(np.int64)) for cid, e in indexes]
        base = self._order
        self._order += len(data) + 1
        wanted = self._wanted()
        for cid, offs in indexes:
            if cid not in wanted or not len(offs):
                continue
            offs = np.sort(offs)
            if offs[-1] + MSG_HEADER > len(arr):
                raise ReplayError(f"{self.path}: a message index points outside its chunk")
            lens = _gather(arr, offs + 1, 8).view("<u8")[:, 0].astype(np.int64) - (MSG_HEADER - 9)
            for L in np.unique(lens):
                sel = offs[lens == L]
                if sel[-1] + MSG_HEADER + L > len(arr):
                    raise ReplayError(f"{self.path}: a message runs past the end of its chunk")
                payload = _gather(arr, sel + MSG_HEADER, int(L))
                self.blocks.setdefault(cid, []).append(_Block(base + sel, payload.shape[1], payload))

    def _end(self) -> None:
        """After the last record."""

    def read(self) -> "_Reader":
        path = self.path
        with open(path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise ReplayError(f"{path}: not an MCAP file")
            size = f.seek(0, 2)
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            mv = memoryview(mm)
            pos = len(MAGIC)
            pending = None            # (what _start_chunk gave, [(cid, entries)])
            while True:
                if pos + 9 > size:
                    self.truncated = pos != size
                    break
                op, ln = struct.unpack_from("<BQ", mv, pos)
                if pos + 9 + ln > size:
                    self.truncated = True
                    break
                body = mv[pos + 9:pos + 9 + ln]
                pos += 9 + ln
                if op == OP_MESSAGE_INDEX and pending is not None:
                    cid, nbytes = struct.unpack_from("<HI", body, 0)
                    pending[1].append((cid, np.frombuffer(bytes(body[6:6 + nbytes]), "<u8").reshape(-1, 2)))
                    continue
                if pending is not None:   # a record follows the chunk's indexes: they are complete
                    self._chunk(pending[0], pending[1] or None)
                    pending = None
                if op == OP_CHUNK:
                    pending = (self._start_chunk(body), [])
                elif op == OP_FOOTER:
                    self.finalized = bytes(mv[pos:pos + len(MAGIC)]) == MAGIC
                    break
                elif op in (OP_HEADER, OP_DATA_END):
                    pass
                else:
                    self._record(op, body)
            if pending is not None:  # the last chunk of an unfinalized file: its indexes may be cut short
                self._chunk(pending[0], None)
            pending = body = None
            self._end()
            mv = None
        finally:
            self._close()
            try:
                mm.close()
            except BufferError:
                pass
        return self

    def _close(self) -> None:
        """Before the file is closed (also after an error)."""

    # ------------------------------------------------------------------ channels
    def cid(self, topic: str) -> int | None:
        for cid, (t, _) in self.channels.items():
            if t == topic:
                return cid
        return None

    def check_schema(self, topic: str, expected_name: str) -> None:
        from teleop.record import cdr

        cid = self.cid(topic)
        if cid is None:
            return
        name, enc, data = self.schemas.get(self.channels[cid][1], ("", "", b""))
        if name != expected_name or data.decode("utf-8", "replace") != cdr.schema_text(expected_name):
            raise ReplayError(f"{self.path}: channel {topic} has schema {name!r} ({enc}) that is not teleop's "
                              f"{expected_name}: replay reads only logs written by teleop.record.mcap_sink")

    def _blocks(self, topic: str) -> list[_Block]:
        cid = self.cid(topic)
        return [] if cid is None else self.blocks.get(cid, [])

    def payloads(self, topic: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(order keys, (n, width) uint8 payloads)] of the topic's messages, a list entry per payload length
        and chunk (the fast reader: per window)."""
        return [(b.keys, b.payloads()) for b in self._blocks(topic)]

    def fixed(self, topic: str, codec, fields: tuple[str, ...] | None = None) -> np.ndarray | None:
        """The topic's messages, decoded with a fixed-layout codec, in file order (None: no channel): a record
        array of our own with the given fields (default: all), gathered as the byte span holding them."""
        blocks = self._blocks(topic)
        if self.cid(topic) is None:
            return None
        if not blocks:
            return np.zeros(0, codec.dtype)
        for b in blocks:
            if b.width != codec.width:
                raise ReplayError(f"{self.path}: {topic} messages of {b.width} bytes, expected {codec.width} "
                                  "(not teleop's layout for this robot)")
        names = fields or codec.dtype.names
        at = {name: codec.dtype.fields[name][:2] for name in names}
        lo = min(off for _, off in at.values())
        hi = max(off + dt.itemsize for dt, off in at.values())
        dtype = np.dtype({"names": list(names), "formats": [dt for dt, _ in at.values()],
                          "offsets": [off - lo for _, off in at.values()], "itemsize": hi - lo})
        if len(blocks) == 1:  # the fast reader's usual case
            keys, data = blocks[0].keys, blocks[0].span(lo, hi - lo)
        else:
            keys = np.concatenate([b.keys for b in blocks])
            data = np.concatenate([b.span(lo, hi - lo) for b in blocks])
        if np.any(keys[1:] < keys[:-1]):  # not in file order yet (a stable sort of ordered keys is a no-op)
            data = data[np.argsort(keys, kind="stable")]
        return data.view(dtype).reshape(len(data))


class _NotFast(Exception):
    """The fast reader does not read this file as the reference reader would (load_log then reads it again
    with the reference reader)."""


class _Window:
    """Decompressed chunks side by side in one buffer (the fast reader's)."""

    def __init__(self, size: int):
        self.buf = np.empty(size, np.uint8)
        self.used = 0
        self.chunks: list[_Chunk] = []


@dataclass(eq=False)
class _Chunk:
    window: _Window
    start: int                       # in window.buf
    usize: int
    crc: int
    compression: str
    raw: object                      # the compressed records (a view of the file), until decompressed
    base: int = 0                    # order key of its byte 0 (as the reference reader's)
    channels: list = field(default_factory=list)  # [(channel id, message count)] read, in _lengths' order
    done: object = None              # done.result(): _inflate_lengths'


class _Now:
    """A function's result, computed now (the fast reader's threads = 0)."""

    def __init__(self, fn, *args):
        self._r = fn(*args)

    def result(self):
        return self._r


def _inflate(ch: _Chunk) -> bool:
    """Decompress a chunk into its place in its window and check it as the reference reader does: False for a
    corrupt chunk. zstd, crc32 and numpy's copy release the GIL (the reader's threads run this)."""
    try:
        data = _decompress(ch.compression, ch.raw, ch.usize)
    except Exception:
        return False
    if len(data) != ch.usize or (ch.crc and _crc32(data) != ch.crc):
        return False
    ch.window.buf[ch.start:ch.start + ch.usize] = np.frombuffer(data, np.uint8)
    return True


def _lengths(ch: _Chunk, offsets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The record lengths of the (decompressed) chunk's messages at these offsets (index entries of the channels
    read, one channel after the other): (offsets, lengths), int64; _NotFast for an offset outside the chunk
    (the lengths are checked by _FastReader._flush)."""
    if not offsets:  # no message of a channel read in this chunk
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    offs = (np.concatenate(offsets) if len(offsets) > 1 else offsets[0]).astype(np.int64)
    if offs.min() < 0 or offs.max() > ch.usize - MSG_HEADER:
        raise _NotFast("a message index points outside its chunk")
    lens = _gather(ch.window.buf[ch.start:ch.start + ch.usize], offs + 1, 8)
    return offs, lens.view("<u8")[:, 0].astype(np.int64)


def _inflate_lengths(ch: _Chunk, offsets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """_inflate, then _lengths while the chunk is in the cache; None for a corrupt chunk."""
    return _lengths(ch, offsets) if _inflate(ch) else None


class _FastReader(_Reader):
    """The reference reader's results, read faster. While the records are walked, each chunk is decompressed
    (and checked) in a thread, from the file's own bytes, into a window (a buffer holding consecutive chunks),
    and the lengths of the messages its indexes point at are read there. The messages of a window are then
    checked and ordered per channel in a few numpy operations (not per chunk), and make one block per channel
    and payload length, gathered only when read (fixed: one gather per channel, of the byte span of the
    fields read). Anything the reference reader would treat otherwise than by reading the message (an index or
    a length pointing outside its chunk, ...) raises _NotFast (or whatever error): load_log then reads the
    file with _Reader, whose results and errors are the definition."""

    THREADS = 2                      # decompressing threads (0: in the reading thread)

    def __init__(self, path: Path):
        super().__init__(path)
        self._windows: list[_Window] = []
        self._pool = None

    def _run(self, fn, *args):
        if not self.THREADS:
            return _Now(fn, *args)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor
            self._pool = ThreadPoolExecutor(self.THREADS, thread_name_prefix="teleop-read")
        return self._pool.submit(fn, *args)

    def _start_chunk(self, body) -> _Chunk:
        usize, crc, compression, raw = self._chunk_header(body)
        w = self._windows[-1] if self._windows else None
        if w is None or w.used + usize > len(w.buf):
            if len(self._windows) >= 2:  # two windows at most: the last but one is read while the last fills
                self._flush(self._windows.pop(0))
            w = _Window(max(usize, _WINDOW_BYTES))
            self._windows.append(w)
        ch = _Chunk(w, w.used, usize, crc, compression, raw)
        w.used += usize
        w.chunks.append(ch)
        return ch

    def _chunk(self, ch: _Chunk, indexes: list[tuple[int, np.ndarray]] | None) -> None:
        ch.base = self._order
        self._order += ch.usize + 1  # keys of corrupt chunks are never used: the same order as the reference's
        walk = indexes is None
        if walk:  # walk the records now: they may add channels (and schemas, metadata)
            if not self._run(_inflate, ch).result():
                ch.done = _Now(lambda: None)
                return
            indexes = [(cid, np.array(o, np.uint64)) for cid, o in
                       self._walk(ch.window.buf[ch.start:ch.start + ch.usize]).items()]
        else:
            indexes = [(cid, e[:, 1]) for cid, e in indexes]
        wanted = self._wanted()
        indexes = [(cid, o) for cid, o in indexes if cid in wanted and len(o)]
        ch.channels = [(cid, len(o)) for cid, o in indexes]
        ch.done = _Now(_lengths, ch, [o for _, o in indexes]) if walk else \
            self._run(_inflate_lengths, ch, [o for _, o in indexes])

    def _flush(self, w: _Window) -> None:
        """Count the window's chunks (good or corrupt) and make the blocks of its good ones' messages: per
        channel, the checks and arithmetic of the reference reader's per chunk, in a few numpy operations."""
        per_cid: dict[int, list] = {}
        for ch in w.chunks:
            located = ch.done.result()  # (raises what _inflate_lengths raised)
            ch.raw = ch.done = None
            if located is None:
                self.bad_chunks += 1
                continue
            self.chunks += 1
            at = 0
            for cid, n in ch.channels:
                per_cid.setdefault(cid, []).append((ch, located[0][at:at + n], located[1][at:at + n]))
                at += n
        for cid, located in per_cid.items():
            counts = [len(o) for _, o, _ in located]
            offs = np.concatenate([o for _, o, _ in located])  # in their chunks
            lens = np.concatenate([n for _, _, n in located]) - (MSG_HEADER - 9)
            size = np.repeat(np.array([ch.usize for ch, _, _ in located], np.int64), counts)
            if np.any(lens < 0) or np.any(lens > size - MSG_HEADER - offs):  # (offsets: checked by _lengths)
                raise _NotFast("a message runs past the end of its chunk")
            pos = offs + np.repeat(np.array([ch.start for ch, _, _ in located], np.int64), counts)  # in the window
            keys = offs + np.repeat(np.array([ch.base for ch, _, _ in located], np.int64), counts)
            if np.any(pos[1:] < pos[:-1]):  # sorted by offset in each chunk, as the reference reader does
                o = np.argsort(pos, kind="stable")
                pos, keys, lens = pos[o], keys[o], lens[o]
            if lens.min() == lens.max():  # one payload length (the usual case): no selection
                groups = [(int(lens[0]), slice(None))]
            else:
                groups = [(int(L), lens == L) for L in np.unique(lens)]
            for L, sel in groups:  # gathered when read (fixed: only the fields read)
                self.blocks.setdefault(cid, []).append(_Block(keys[sel], L, buf=w.buf, starts=pos[sel] + MSG_HEADER))
        w.chunks.clear()
        w.buf = None

    def _end(self) -> None:
        while self._windows:
            self._flush(self._windows.pop(0))
        # /robot_description is read from the first of its blocks: with more than one message, which one that
        # is depends on the reference reader's blocks (one per chunk)
        if sum(len(b.keys) for b in self._blocks(URDF_TOPIC)) > 1:
            raise _NotFast("more than one /robot_description message")

    def _close(self) -> None:
        if self._pool is not None:  # after an error too: no thread reads the file any more when it is closed
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        for w in self._windows:
            for ch in w.chunks:
                ch.raw = None
        self._windows.clear()


def _flatten(cfg: dict) -> dict:
    return {f"{s}.{k}": v for s, table in cfg.items() if isinstance(table, dict) for k, v in table.items()}


def _config_from_dict(cfg: dict, extra: dict | None = None, where: str = "the log's config") -> tuple:
    """(Config, dropped keys): the recorded resolved config (+ extra overrides), keys unknown to this
    version of teleop dropped."""
    from teleop.config import FIELDS, load

    flat = _flatten(cfg)
    dropped = sorted(k for k in flat if k not in FIELDS)
    values = {k: v for k, v in flat.items() if k in FIELDS}
    if "ik" in cfg and "ik.task" not in flat:
        values["ik.task"] = "pose"  # written before ik.task existed: every run then ran the pose task
    values.update(extra or {})
    try:
        return load(None, values), dropped
    except ConfigError as exc:
        raise ReplayError(f"{where}: {exc}") from None


def _joint_layout(robot) -> tuple[np.ndarray, np.ndarray]:
    """(q index of each joint's first coordinate, indices of the continuous (cos, sin) joints), as the
    MCAP sink writes JointState positions."""
    m = robot.model
    pos_iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)], int)
    cont = np.array([k for k, j in enumerate(range(1, m.njoints)) if m.joints[j].nq == 2], int)
    return pos_iq, cont


def joint_positions(robot, q: np.ndarray) -> np.ndarray:
    """Pinocchio q (n, nq) -> JointState positions (n, joints), exactly as teleop.record.mcap_sink does."""
    pos_iq, cont = _joint_layout(robot)
    q = np.asarray(q, float)
    pos = q[:, pos_iq]
    if len(cont):
        iq = pos_iq[cont]
        pos[:, cont] = np.arctan2(q[:, iq + 1], q[:, iq])
    return pos


def _q_from_joints(robot, pos: np.ndarray) -> np.ndarray:
    pos_iq, cont = _joint_layout(robot)
    out = np.empty((len(pos), robot.nq))
    out[:, pos_iq] = pos
    if len(cont):
        iq = pos_iq[cont]
        out[:, iq] = np.cos(pos[:, cont])
        out[:, iq + 1] = np.sin(pos[:, cont])
    return out


def _session_offset(root: str) -> int:
    """Byte offset (payload, header included) of /teleop/input's session length field."""
    from teleop.record.cdr import Layout

    lay = Layout()
    lay.header(root)
    lay.align(4)
    return 4 + lay.pos


def _decode_inputs(rd: _Reader, root: str) -> np.ndarray:
    """/teleop/input records (session as bytes of any length up to SESSION_BYTES, 64), in file order."""
    from teleop.record.cdr import InputCodec
    from teleop.record.schema import SESSION_BYTES

    out_dtype = np.dtype([("session", f"S{SESSION_BYTES}"), ("seq", "<i8"), ("recv_s", "<f8"),
                          ("recv_tick", "<i8"), ("mode", "u1"), ("engaged", "u1"), ("p", "<f8", (3,)), ("q", "<f8", (4,)),
                          ("_key", "<i8")])
    blocks = rd.payloads(INPUT_TOPIC)
    if not blocks:
        return np.zeros(0, out_dtype)
    codec = InputCodec(root)
    soff = _session_offset(root)
    parts = []
    for keys, b in blocks:
        if b.shape[1] < soff + 4:
            raise ReplayError(f"{rd.path}: {INPUT_TOPIC} message too short ({b.shape[1]} bytes)")
        nb = b[:, soff:soff + 4].copy().view("<u4")[:, 0].astype(np.int64) - 1
        for k in np.unique(nb):
            if not 0 <= k <= codec.max_session_bytes:
                raise ReplayError(f"{rd.path}: {INPUT_TOPIC} session of {k} bytes (at most "
                                  f"{codec.max_session_bytes}): not teleop's layout")
            c = codec._codec(int(k))
            sel = nb == k
            if b.shape[1] != c.width:
                raise ReplayError(f"{rd.path}: {INPUT_TOPIC} message of {b.shape[1]} bytes, expected {c.width}")
            rec = c.decode(np.ascontiguousarray(b[sel]).tobytes())
            o = np.zeros(len(rec), out_dtype)
            for name in ("seq", "recv_s", "recv_tick", "mode", "engaged", "p", "q"):
                o[name] = rec[name]
            if k:
                o["session"] = rec["session"]
            o["_key"] = keys[sel]
            parts.append(o)
    allrec = np.concatenate(parts)
    return allrec[np.argsort(allrec["_key"], kind="stable")]


def _target_mode(code: int) -> str:
    return TARGET_MODES[code] if code < len(TARGET_MODES) else "absolute"


def _targets(rec: np.ndarray) -> dict:
    """{recv_tick: Target} from decoded /teleop/input records (_decode_inputs), in their order: session
    (UTF-8, invalid bytes replaced), seq, receive_time_s = sender_time_s = recv_s, mode, engaged, and the pose
    as read-only float64 (3,) and (4,) arrays (rows of one array each)."""
    if not len(rec):
        return {}
    p = np.array(rec["p"], np.float64)
    q = np.array(rec["q"], np.float64)
    p.flags.writeable = False
    q.flags.writeable = False
    names, session = np.unique(rec["session"], return_inverse=True)
    names = [bytes(s).decode("utf-8", "replace") for s in names]
    modes = [_target_mode(m) for m in range(256)]
    cols = (rec["recv_tick"].tolist(), session.tolist(), rec["seq"].tolist(), rec["recv_s"].tolist(),
            rec["mode"].tolist(), rec["engaged"].tolist())
    return {k: Target(names[s], seq, t, t, modes[m], e != 0, p[i], q[i])
            for i, (k, s, seq, t, m, e) in enumerate(zip(*cols))}


class _LazyInputs:
    """Log(inputs=_LazyInputs(records)): the Log builds its inputs from the records when they are first read."""

    __slots__ = ("records",)

    def __init__(self, records: np.ndarray):
        self.records = records


def _input_records(log) -> np.ndarray | None:
    """The decoded /teleop/input records (in file order) that log.inputs is, or will be, built from, while it
    holds exactly the Targets built from them (load_log's Log, its inputs not replaced or changed); else None."""
    d = getattr(log, "__dict__", {})
    rec = d.get("_input_records")
    if rec is None or "inputs" not in d:
        return rec
    inputs, built = d["inputs"], d.get("_input_targets", ())
    if len(inputs) != len(built) or any(inputs.get(k) is not t for k, t in zip(rec["recv_tick"].tolist(), built)):
        return None
    return rec


def _urdf(rd: _Reader, meta: dict, path: Path) -> str:
    blocks = rd.payloads(URDF_TOPIC)
    sha = meta.get("urdf_sha256")
    if blocks:
        b = blocks[0][1][0].tobytes()
        (n,) = struct.unpack_from("<I", b, 4)
        text = b[8:8 + n - 1].decode("utf-8")
        if sha and hashlib.sha256(text.encode("utf-8")).hexdigest() != sha:
            raise ReplayError(f"{path}: /robot_description does not match urdf_sha256 in the metadata")
        return text
    # no /robot_description (no chunk was flushed): the config's URDF file, if it is the same text
    try:
        from teleop.config import RobotConfig
        p = RobotConfig(urdf=meta.get("config", {}).get("robot", {}).get("urdf", "")).urdf_path()
        text = p.read_text()
    except (TeleopError, OSError):
        text = None
    if text is not None and sha and hashlib.sha256(text.encode("utf-8")).hexdigest() == sha:
        return text
    raise ReplayError(f"{path}: the log has no /robot_description (no tick was flushed?) and the config's "
                      "URDF file is missing or differs")


def load_log(path) -> Log:
    """Read a teleop run (a run folder holding run.mcap, or the .mcap file itself), finalized or not."""
    t_read = time.perf_counter()
    try:
        log = _load_log(path, _FastReader)
    except Exception:
        # not a file the fast reader reads as the reference reader does (or a bad log): read it again with the
        # reference reader, chunk by chunk, whose results and errors are the definition
        log = _load_log(path, _Reader)
    log.read_s = time.perf_counter() - t_read
    return log


def _load_log(path, reader: type[_Reader]) -> Log:
    from teleop.record import cdr
    from teleop.robot import Robot

    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if path.is_dir():
        path = path / "run.mcap"
    if not path.is_file():
        raise ReplayError(f"{path}: no such log (expected a run folder or a run.mcap)")
    try:
        rd = reader(path).read()
    except (OSError, struct.error, ValueError) as exc:
        if isinstance(exc, TeleopError):
            raise
        raise ReplayError(f"{path}: cannot read the MCAP log: {exc}") from None
    if "teleop" not in rd.metadata:
        raise ReplayError(f"{path}: no \"teleop\" metadata: not a log written by teleop run")
    meta = json_values(rd.metadata["teleop"])
    for key in ("config", "nq", "nv", "joint_names", "ee_frame", "rate_hz"):
        if key not in meta:
            raise ReplayError(f"{path}: the \"teleop\" metadata lacks {key!r}")
    fp = json_values(rd.metadata.get("fingerprint", {}))
    recorder = json_values(rd.metadata["recorder"]) if "recorder" in rd.metadata else None
    for topic, sname in (("/teleop/tick", "teleop_msgs/msg/Tick"), ("/joint_states", "sensor_msgs/msg/JointState"),
                         ("/joint_command", "sensor_msgs/msg/JointState"), ("/teleop/input", "teleop_msgs/msg/Input"),
                         ("/ee_pose", "geometry_msgs/msg/PoseStamped"),
                         ("/reference_pose", "geometry_msgs/msg/PoseStamped"),
                         ("/ik/error", "geometry_msgs/msg/TwistStamped")):
        rd.check_schema(topic, sname)
    urdf_text = _urdf(rd, meta, path)
    freeze = list(meta.get("freeze") or [])
    robot = Robot.from_urdf_string(urdf_text, meta["ee_frame"], freeze=tuple(freeze))
    names = list(meta["joint_names"])
    if (robot.nq, robot.nv, robot.joint_names) != (int(meta["nq"]), int(meta["nv"]), names):
        raise ReplayError(f"{path}: the URDF's model (nq={robot.nq}, nv={robot.nv}) does not match the metadata "
                          f"(nq={meta['nq']}, nv={meta['nv']})")
    from teleop.record.mcap_sink import urdf_root_link
    root = meta.get("root_frame") or urdf_root_link(urdf_text)
    error_frame = meta.get("error_frame") or (meta["ee_frame"] if meta.get("task", "pose") in EE_FRAME_TASKS else root)

    ticks = rd.fixed("/teleop/tick", cdr.TickCodec(root))
    if ticks is None:
        raise ReplayError(f"{path}: no /teleop/tick channel")
    n = len(ticks)
    # only the fields read below (without joints, JointState has no position field)
    js = rd.fixed("/joint_states", cdr.JointStateCodec(names), ("position",) if names else None)
    jc = rd.fixed("/joint_command", cdr.JointStateCodec(names, with_velocity=True),
                  ("position", "velocity") if names else None)
    ee = rd.fixed("/ee_pose", cdr.PoseStampedCodec(root), ("p", "q"))
    ref = rd.fixed("/reference_pose", cdr.PoseStampedCodec(root), ("p", "q"))
    er = rd.fixed("/ik/error", cdr.TwistStampedCodec(error_frame), ("linear", "angular"))
    for topic, arr in (("/joint_states", js), ("/joint_command", jc), ("/ee_pose", ee), ("/reference_pose", ref),
                       ("/ik/error", er)):
        if arr is None or len(arr) != n:
            raise ReplayError(f"{path}: {topic} has {0 if arr is None else len(arr)} messages for {n} ticks")
    tk = ticks["tick"].astype(np.int64)
    if n and np.any(np.diff(tk) <= 0):
        raise ReplayError(f"{path}: /teleop/tick is not in strictly increasing tick order")

    # q0, bit for bit
    if meta.get("q0_f64_hex"):
        q0 = np.frombuffer(bytes.fromhex(meta["q0_f64_hex"]), "<f8").astype(np.float64)
    else:
        q0 = np.asarray(meta.get("q0"), np.float64)
    if q0.shape != (robot.nq,):
        raise ReplayError(f"{path}: q0 has {q0.size} entries, the robot nq={robot.nq}")

    cfg, dropped = _config_from_dict(meta["config"], where=f"{path}: recorded config")
    warnings = []
    if dropped:
        warnings.append(f"recorded config keys unknown to this teleop, ignored: {', '.join(dropped)}")

    inp = _decode_inputs(rd, root)  # the Log's inputs: {tick: Target} built from them when first read
    input_ticks = inp["recv_tick"].astype(np.int64)
    tick_set, first = np.unique(input_ticks, return_index=True)
    if len(tick_set) < len(input_ticks):  # the first message (in file order) at a tick seen before
        again = np.ones(len(input_ticks), bool)
        again[first] = False
        raise ReplayError(f"{path}: two /teleop/input messages for tick {int(input_ticks[np.argmax(again)])}")
    has_t = ticks["has_target"].astype(bool)
    if not np.array_equal(tick_set, tk[has_t]):  # (both sorted sets: tk is strictly increasing)
        warnings.append("the ticks of /teleop/input differ from the ticks with has_target in /teleop/tick")

    q_joint = np.ascontiguousarray(js["position"]) if len(names) else np.zeros((n, 0))
    q_cmd_joint = np.ascontiguousarray(jc["position"]) if len(names) else np.zeros((n, 0))
    q_exact = robot.nq == robot.nv
    inhibit = None
    summ = folder / "summary.json"
    if summ.is_file() and path.name == "run.mcap":  # the run folder's summary, written by teleop run
        try:
            inhibit = json.loads(summ.read_text()).get("events", {}).get("log_failed_tick")
        except (OSError, ValueError, AttributeError):
            inhibit = None
    if not rd.finalized:
        warnings.append(f"the log is not finalized (the run crashed or is still running): {n} ticks recovered"
                        + (", the last record is cut short" if rd.truncated else ""))
    if rd.bad_chunks:
        warnings.append(f"{rd.bad_chunks} corrupt chunks skipped")
    stamp = ticks["sec"].astype(np.int64) * 1_000_000_000 + ticks["nanosec"].astype(np.int64)
    log = Log(
        path=path, finalized=rd.finalized, truncated=rd.truncated, meta=meta, config_dict=meta["config"],
        config=cfg, urdf_text=urdf_text, ee_frame=meta["ee_frame"], root_frame=root, freeze=freeze,
        joint_names=names, nq=robot.nq, nv=robot.nv, rate_hz=float(meta["rate_hz"]),
        method=str(meta.get("method", cfg.ik.method)), q0=q0, fingerprint=fp, recorder=recorder,
        tick=tk, deadline_index=ticks["deadline_index"].astype(np.int64), deadline_s=ticks["deadline_s"].copy(),
        stamp_ns=stamp, lateness_s=ticks["lateness_s"].copy(), compute_s=ticks["compute_s"].copy(),
        status=ticks["status"].astype(np.int64), ctl_mode=ticks["ctl_mode"].astype(np.int64),
        ref_kind=ticks["ref_kind"].astype(np.int64), method_index=ticks["method"].astype(np.int64),
        iterations=ticks["iterations"].astype(np.int64), has_target=has_t,
        err_pos_m=ticks["err_pos_m"].copy(), err_rot_rad=ticks["err_rot_rad"].copy(),
        goal_p=np.ascontiguousarray(ticks["goal_p"]), goal_quat=np.ascontiguousarray(ticks["goal_q"]),
        q_joint=q_joint, q_cmd_joint=q_cmd_joint, v_cmd=np.ascontiguousarray(jc["velocity"]) if len(names) else
        np.zeros((n, 0)), q=q_joint.copy() if q_exact else _q_from_joints(robot, q_joint),
        q_cmd=q_cmd_joint.copy() if q_exact else _q_from_joints(robot, q_cmd_joint),
        ee_p=np.ascontiguousarray(ee["p"]), ee_quat=np.ascontiguousarray(ee["q"]),
        ref_p=np.ascontiguousarray(ref["p"]), ref_quat=np.ascontiguousarray(ref["q"]),
        err=np.concatenate([er["linear"], er["angular"]], axis=1) if n else np.zeros((0, 6)),
        inputs=_LazyInputs(inp), input_ticks=input_ticks, q_exact=q_exact,
        inhibit_tick=None if inhibit is None else int(inhibit), chunks=rd.chunks, bad_chunks=rd.bad_chunks,
        config_dropped=dropped, warnings=warnings)
    return log


# =============================================================================================== fingerprint
def _fp_norm(name: str, v):
    if name == "blas" and isinstance(v, dict):
        return {lib: ({k: d.get(k) for k in _BLAS_KEYS} if isinstance(d, dict) else d) for lib, d in v.items()}
    return v


def _current_fingerprint(ik_path: str) -> dict:
    from teleop.record.fingerprint import fingerprint
    return fingerprint(ik_kernel=ik_path)


def compare_fingerprints(recorded: dict, current: dict | None = None) -> dict:
    """Which fields that matter for a bit-identical replay differ between the log's fingerprint and this
    process's (teleop.record.fingerprint.fingerprint()). Package versions are compared one by one
    ("packages.numpy"); BLAS by name, version and configuration (not its paths)."""
    from teleop.record.fingerprint import fingerprint

    if current is None:
        current = fingerprint()
    current = json.loads(json.dumps(current, sort_keys=True, default=str))  # as the log stores it
    recorded = recorded or {}
    if recorded and "arithmetic_version" not in recorded:
        recorded = {**recorded, "arithmetic_version": UNVERSIONED_ARITHMETIC}
    differs, details = [], {}
    for name in FINGERPRINT_FIELDS:
        a, b = _fp_norm(name, recorded.get(name)), _fp_norm(name, current.get(name))
        if name == "packages" and isinstance(a, dict) and isinstance(b, dict):
            for pkg in sorted(set(a) | set(b)):
                if a.get(pkg) != b.get(pkg):
                    differs.append(f"packages.{pkg}")
                    details[f"packages.{pkg}"] = {"recorded": a.get(pkg), "current": b.get(pkg)}
        elif a != b:
            differs.append(name)
            details[name] = {"recorded": a, "current": b}
    ignored = [k for k in FINGERPRINT_IGNORED if recorded.get(k) != current.get(k)]
    return {"match": not differs and bool(recorded), "recorded": bool(recorded), "differs": differs,
            "details": details, "ignored_differences": ignored,
            "libraries_differ": [k for k in differs if k.startswith("packages.") or k in LIBRARY_FIELDS],
            "arithmetic_version": {"recorded": recorded.get("arithmetic_version"),
                                   "current": current.get("arithmetic_version")}}


def arithmetic_note(fp: dict) -> str | None:
    """The sentence saying the log's controller arithmetic is not this code's (None when they are the same or
    the log has no fingerprint); fp: compare_fingerprints' result."""
    v = fp.get("arithmetic_version") or {}
    if not fp.get("recorded") or v.get("recorded") == v.get("current"):
        return None
    return (f"the recording was made with controller arithmetic v{v.get('recorded')}, this code is "
            f"v{v.get('current')}: the replay is not expected to be bit-identical (remake the recording)")


# =============================================================================================== replay
def resolve_config(log: Log, overrides=None, config_path=None):
    """(Config, {key: [recorded, replayed]}): the recorded config, then the TOML file at config_path (its
    keys only), then overrides (["key=value"] or {key: value})."""
    from teleop.config import FIELDS, read_keys
    from teleop.errors import ConfigError

    extra: dict = {}
    if config_path is not None:
        try:
            extra.update(read_keys(config_path))
        except ConfigError as exc:
            raise ReplayError(str(exc)) from None
    if isinstance(overrides, dict):
        extra.update(overrides)
    elif overrides:
        for item in overrides:
            if "=" not in item:
                raise ReplayError(f"--set {item}: expected key=value")
            k, v = (s.strip() for s in item.split("=", 1))
            if k not in FIELDS:
                from teleop.config import _hint
                raise ReplayError(f"--set {item}: unknown key {k!r}{_hint(k, FIELDS)}")
            extra[k] = v
    cfg, _ = _config_from_dict(log.config_dict, extra, where="replay config")
    a, b = _flatten(log.config.to_dict()), _flatten(cfg.to_dict())
    changes = {k: [a.get(k), b.get(k)] for k in b if a.get(k) != b.get(k)}
    bad = [k for k in ROBOT_KEYS if k in changes]
    if bad:
        raise ReplayError(f"cannot replay on another robot ({', '.join(bad)} changed): the recorded inputs are "
                          "for the recorded robot")
    return cfg, changes


def _effective(changes: dict) -> dict:
    return {k: v for k, v in changes.items() if not k.startswith(INERT_PREFIXES) and k not in INERT_KEYS}


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return {"mean": None, "p50": None, "p99": None, "max": None, "n": 0}
    p = np.percentile(x, [50, 99])
    return {"mean": float(x.mean()), "p50": float(p[0]), "p99": float(p[1]), "max": float(x.max()), "n": int(len(x))}


def _counts(values: np.ndarray, names: dict) -> dict:
    u, c = np.unique(np.asarray(values, np.int64), return_counts=True)
    return {names.get(int(k), str(int(k))): int(n) for k, n in zip(u, c)}


def _bits_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row: any element differs bit for bit (NaN == NaN when their bits are equal)."""
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    d = a.view(np.uint64) != b.view(np.uint64)
    return d.reshape(len(d), -1).any(axis=1) if d.ndim > 1 else d


def _first(mask: np.ndarray, ticks: np.ndarray):
    i = np.flatnonzero(mask)
    return None if not len(i) else int(ticks[i[0]])


def _difference_reasons(r: dict) -> list[str]:
    out = []
    if not r.get("bit_identical"):
        out.append(f"not bit-identical (max |dq_cmd| {r.get('max_abs_dq_cmd'):.3g}, first differing tick "
                   f"{r.get('first_diff_tick')})")
    fp = r.get("fingerprint") or {}
    if not fp.get("match"):
        out.append("fingerprint " + ("differs: " + ", ".join(fp.get("differs", [])) if fp.get("recorded")
                                     else "missing from the log"))
    note = arithmetic_note(fp)
    if note:
        out.append(note)
    if r.get("what_if"):
        out.append("config changed: " + ", ".join(r.get("config_changes", {})))
    return out


def _compiled_pipeline(ctl, sim, cfg, log, robot):
    """A function log -> (rows, produce) running the replay's ticks in C++ (teleop.ik.kernel's Pipeline: the
    compiled shaping, the kernel's tick and the simulated arm, operation for operation the Python chain's), or
    None where that chain is not available (the numpy path, a shaping option the compiled shaping lacks, or
    TELEOP_REPLAY_PYTHON=1): the Python loop then replays tick by tick."""
    from teleop.ik import kernel as kernel_mod

    if ctl.kernel is None or kernel_mod.replay_python():
        return None
    from teleop.control.shaping_kernel import params_of

    try:
        params_of(cfg.shaping.to_shaping_config())  # raises for an option the compiled shaping lacks
    except TeleopError:
        return None

    def prepare(log, shared: bool = False):
        """(rows, produce): produce(begin, end) fills rows[begin:end], blocks in order (the pipeline's state
        carries over); rows in shared memory when `shared` (for Recorder.write_all's children)."""
        from teleop.control.pipeline import kernel_pipeline
        from teleop.record.recorder import Recorder

        pl, offsets, template, dt = kernel_pipeline(ctl, sim, cfg.shaping.to_shaping_config())
        pl.set_rows(offsets, template, float(log.deadline_s[0]), int(log.stamp_ns[0]))
        n = len(log.tick)
        rows = Recorder.shared_rows(dt, n) if shared else np.empty(n, dt)
        args = _run_args(pl, log)

        def produce(begin: int, end: int) -> None:
            pl.run_range(*args, rows, begin, end)

        return rows, produce

    return prepare


def _run_args(pl, log) -> list:
    """Pipeline.run's arguments for a log (without the rows): its targets as columns, in tick order (sessions
    registered with pl in order of first appearance, modes as teleop.control.shaping_kernel.MODES), each
    tick's target index (-1: none), the deadlines, deadline indexes, ticks and the inhibit tick (-1: none).
    The columns come straight from the decoded records while log.inputs is load_log's (_input_records), else
    from the Targets of log.inputs: the same arrays either way."""
    rec = _input_records(log)
    target_ticks, cols = _target_columns(pl, log.inputs) if rec is None else _record_columns(pl, rec)
    index = np.full(len(log.tick), -1, np.int64)
    if len(target_ticks):
        ticks = np.asarray(log.tick, np.int64)
        i = np.minimum(np.searchsorted(target_ticks, ticks), len(target_ticks) - 1)
        hit = target_ticks[i] == ticks
        index[hit] = i[hit]
    return [*cols, index, np.ascontiguousarray(log.deadline_s, float),
            np.ascontiguousarray(log.deadline_index, np.int64), np.ascontiguousarray(log.tick, np.int64),
            -1 if log.inhibit_tick is None else int(log.inhibit_tick)]


def _target_columns(pl, inputs: dict) -> tuple[np.ndarray, list]:
    """(the target ticks, sorted; [recv, seq, session, mode, engaged, p, q]) from {tick: Target}."""
    from teleop.control.shaping_kernel import MODES
    from teleop.record.schema import SESSION_BYTES

    order = sorted(inputs)
    nt = len(order)
    recv, seq = np.empty(nt), np.empty(nt, np.int64)
    session, mode, engaged = np.empty(nt, np.int32), np.empty(nt, np.uint8), np.empty(nt, np.uint8)
    p, q = np.empty((nt, 3)), np.empty((nt, 4))
    ids: dict = {}
    for j, tick in enumerate(order):
        tg = inputs[tick]
        recv[j], seq[j] = tg.receive_time_s, tg.seq
        sid = ids.get(tg.session)
        if sid is None:
            sid = ids[tg.session] = pl.add_session(tg.session.encode()[:SESSION_BYTES])
        session[j] = sid
        mode[j] = MODES.get(tg.mode, len(MODES))
        engaged[j] = 1 if tg.engaged else 0
        p[j], q[j] = tg.position_m, tg.quat_xyzw
    return np.array(order, np.int64), [recv, seq, session, mode, engaged, p, q]


def _record_columns(pl, rec: np.ndarray) -> tuple[np.ndarray, list]:
    """_target_columns of the Targets _targets(rec) builds, from the records themselves (with numpy)."""
    from teleop.control.shaping_kernel import MODES
    from teleop.record.schema import SESSION_BYTES

    rec = rec[np.argsort(rec["recv_tick"], kind="stable")]  # tick order
    # sessions: one Python string per distinct recorded value (decoded as the Target's), registered with pl
    # in order of first appearance (two values decoding to the same string are one session, as Targets)
    values, first, inverse = np.unique(rec["session"], return_index=True, return_inverse=True)
    sid = np.empty(len(values), np.int32)
    ids: dict = {}
    for i in np.argsort(first, kind="stable"):
        s = bytes(values[i]).decode("utf-8", "replace")
        if s not in ids:
            ids[s] = pl.add_session(s.encode()[:SESSION_BYTES])
        sid[i] = ids[s]
    mode_code = np.array([MODES.get(_target_mode(m), len(MODES)) for m in range(256)], np.uint8)
    cols = [rec["recv_s"].astype(np.float64), rec["seq"].astype(np.int64), sid[inverse], mode_code[rec["mode"]],
            (rec["engaged"] != 0).astype(np.uint8), np.ascontiguousarray(rec["p"], np.float64),
            np.ascontiguousarray(rec["q"], np.float64)]
    return rec["recv_tick"].astype(np.int64), cols


def replay(log, overrides=None, out_dir=None, strict: bool = False, config_path=None) -> dict:
    """Re-run the log's ticks through shaping, controller and simulated arm in simulated time and compare
    with the recording (see the module docstring for the report). ``log``: a Log or a path."""
    from teleop.config import dump
    from teleop.control.controller import Controller, Status
    from teleop.control.pipeline import Pipeline
    from teleop.record.rows import RowFiller
    from teleop.robot import Robot
    from teleop.runner import Run, controller_params, make_recorder
    from teleop.sim import SimulatedArm
    from teleop.sources.replay import ReplaySource

    if not isinstance(log, Log):
        log = load_log(log)
    n = log.ticks
    if n == 0:
        raise ReplayError(f"{log.path}: the log holds no tick to replay")
    cfg, changes = resolve_config(log, overrides, config_path)
    if "ik.kernel" not in changes:  # the recorded IK code path, for a bit-identical replay
        path = (log.fingerprint or {}).get("ik_kernel")
        if path in ("compiled", "numpy"):
            from teleop.ik import kernel as kernel_mod
            use = "on" if path == "compiled" and kernel_mod.available() else "off"
            cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, kernel=use))
    eff = _effective(changes)
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(log.freeze))
    # the initial q: bit for bit the recorded one, unless robot.q0 is changed (then as Run.build does)
    if "robot.q0" in changes:
        from teleop.robots import PRESETS, start_pose

        q0 = start_pose(robot, PRESETS.get(cfg.robot.urdf), cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None).q
    else:
        q0 = log.q0.copy()
    q_rest = cfg.ik.q_rest or q0  # as Run.build
    try:
        ctl = Controller(robot, controller_params(cfg), q_rest=np.asarray(q_rest, float))
        sim = SimulatedArm(robot, q0, 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
    except (TeleopError, ValueError) as exc:
        raise ReplayError(f"cannot build the controller: {exc}") from None
    compiled = _compiled_pipeline(ctl, sim, cfg, log, robot)  # None: the Python loop, tick by tick
    src = ReplaySource(log) if compiled is None else None  # (it builds log.inputs; the compiled chain reads
    built = Run(cfg, robot, ctl, sim, src, q0)              # the records when it can: _run_args)
    pipe = Pipeline(ctl, sim, cfg.shaping.to_shaping_config())

    warnings = list(log.warnings)
    fpc = compare_fingerprints(log.fingerprint, _current_fingerprint(ctl.path))
    if not fpc["recorded"]:
        warnings.append("the log has no fingerprint: a bit-identical replay cannot be promised")
    elif fpc["differs"]:
        warnings.append("the environment differs from the recording's (" + ", ".join(fpc["differs"])
                        + "): the replay may differ bit for bit")
    if arithmetic_note(fpc):
        warnings.append(arithmetic_note(fpc))
    if not log.contiguous:
        warnings.append("executed ticks are missing from the log (lost rows): the targets of the missing ticks "
                        "are unknown, so the replay diverges from the first gap")
    if "loop.rate_hz" in changes:
        warnings.append("loop.rate_hz changed: the controller's dt changes, the ticks stay at the recorded deadlines")
    if log.inhibit_tick is not None:
        warnings.append(f"the live run's log failed at tick {log.inhibit_tick} (summary.json): targets are "
                        "inhibited after it, as live")

    nq, nv = robot.nq, robot.nv
    q_out = np.empty((n, nq))
    qc_out = np.empty((n, nq))
    v_out = np.empty((n, nv))
    ep = np.empty(n)
    er = np.empty(n)
    status = np.empty(n, np.int64)
    mode = np.empty(n, np.int64)
    iters = np.empty(n, np.int64)
    has_goal = np.empty(n, bool)
    ctl_code = {"track": 0, "hold": 1, "halt": 2}

    rec = filler = None
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        rec = make_recorder(built, out_dir)
        if rec is not None:
            rec.meta["t0_unix_ns"] = int(log.meta.get("t0_unix_ns", int(log.stamp_ns[0])))
            rec.meta["seeds"] = log.meta.get("seeds", rec.meta.get("seeds"))
            rec.meta["extra"] = {"replay_of": str(log.path), "replay_config_changes": changes,
                                 "replay_recorded_method": log.method}
            filler = RowFiller(nq, nv, cfg.ik.method, float(log.deadline_s[0]), int(log.stamp_ns[0]))
    ticks = log.tick
    dls = log.deadline_index
    inhibit_after = log.inhibit_tick
    nan = math.nan
    import_s = 0.0
    if rec is not None:  # the sinks' modules (the Rerun SDK: ~0.5 s) are start-up, not replay: imported before
        from teleop.record.recorder import sink_factory  # the timed region, their time reported as import_s

        t_imp = time.perf_counter()
        for spec, _ in rec.sinks:
            sink_factory(spec)
        import_s = time.perf_counter() - t_imp
    t_wall = time.perf_counter()
    rec_report = None
    if compiled is not None:  # every tick in C++ (in blocks while the sinks write them, with out_dir)
        rows, produce = compiled(log, shared=rec is not None)
        if rec is not None:
            rec_report = rec.write_all(rows, produce=produce)
        else:
            produce(0, len(rows))
        q_out[:] = rows["q"]
        qc_out[:] = rows["q_cmd"]
        v_out[:] = rows["v_cmd"]
        ep[:] = rows["err_pos_m"]
        er[:] = rows["err_rot_rad"]
        status[:] = rows["status"]
        mode[:] = rows["ctl_mode"]
        iters[:] = rows["iterations"]
        has_goal[:] = ~np.isnan(rows["goal_p"][:, 0])
        n_loop = 0
    else:
        n_loop = n
    deadlines = [float(t) for t in log.deadline_s] if n_loop else []
    try:
        if rec is not None and n_loop:
            rec.start()
            cap = rec.capacity
        for i in range(n_loop):
            target = src.poll()
            q = pipe.q
            t = deadlines[i]
            ref, q_cmd, st_code = pipe.step(target, t)
            st = pipe.state
            q_out[i] = q
            qc_out[i] = q_cmd
            v_out[i] = st.v
            ep[i] = st.err_pos_m
            er[i] = st.err_rot_rad
            status[i] = int(st_code)
            mode[i] = ctl_code[st.mode]
            iters[i] = st.iterations
            has_goal[i] = st.goal is not None
            if rec is not None:
                while rec.accepted - rec.written >= cap:  # back-pressure: never drop a replayed row
                    if not rec.alive:
                        break
                    time.sleep(0.0005)
                rec.put(filler.fill(i, int(dls[i]), t, nan, nan, target, ref, st, q, q_cmd, st_code))
            if inhibit_after is not None and int(ticks[i]) == inhibit_after and not st.inhibit:
                st.inhibit = True
    finally:
        if rec is not None and n_loop:
            rec_report = rec.stop()
    wall = time.perf_counter() - t_wall

    # ---------------------------------------------------------------- comparison
    qj = joint_positions(robot, q_out)
    qcj = joint_positions(robot, qc_out)
    _, cont = _joint_layout(robot)

    def absdiff(a, b):
        d = a - b
        if len(cont):
            d[:, cont] = (d[:, cont] + math.pi) % (2 * math.pi) - math.pi
        return np.abs(d)

    dq = absdiff(qj, log.q_joint)
    dqc = absdiff(qcj, log.q_cmd_joint)
    dv = np.abs(v_out - log.v_cmd)
    masks = {
        "q": _bits_differ(qj, log.q_joint),
        "q_cmd": _bits_differ(qcj, log.q_cmd_joint),
        "v_cmd": _bits_differ(v_out, log.v_cmd),
        "status": status != log.status,
        "ctl_mode": mode != log.ctl_mode,
        "iterations": iters != log.iterations,
        "err_pos_m": _bits_differ(ep, log.err_pos_m),
        "err_rot_rad": _bits_differ(er, log.err_rot_rad),
    }
    fields = {k: {"differing_ticks": int(m.sum()), "first_tick": _first(m, ticks)} for k, m in masks.items()}
    anyd = np.zeros(n, bool)
    for m in masks.values():
        anyd |= m
    identical = not anyd.any()
    dist = np.sqrt((dq ** 2).sum(axis=1))
    status_names = {int(k): v for k, v in (log.meta.get("status_codes") or {}).items()} or \
        {int(s): s.label for s in Status}
    mode_names = dict(enumerate(log.meta.get("ctl_modes") or ("track", "hold", "halt")))
    rec_goal = np.isfinite(log.goal_p[:, 0])

    def side(err_p, err_r, goal, it, stt, md):
        return {"error_pos_m": _stats(np.where(goal, err_p, np.nan)),
                "error_rot_rad": _stats(np.where(goal, err_r, np.nan)),
                "iterations": {"total": int(it.sum()), "mean": float(it.mean()), "max": int(it.max())},
                "status_counts": _counts(stt, status_names), "ctl_mode_counts": _counts(md, mode_names)}

    comparison = {
        "recorded": side(log.err_pos_m, log.err_rot_rad, rec_goal, log.iterations, log.status, log.ctl_mode),
        "replayed": side(ep, er, has_goal, iters, status, mode),
        "joint_distance": {"max": float(dist.max()), "mean": float(dist.mean()),
                           "p99": float(np.percentile(dist, 99))},
    }
    duration = float(log.deadline_s[-1] - log.deadline_s[0]) + 1.0 / log.rate_hz  # the recorded span
    report = {
        "log": str(log.path), "finalized": log.finalized, "ticks": n, "first_tick": int(ticks[0]),
        "last_tick": int(ticks[-1]), "contiguous": log.contiguous, "inputs": log.input_count,
        "rate_hz": cfg.loop.rate_hz,
        "method": {"recorded": log.method, "replayed": cfg.ik.method},
        "bit_identical": bool(identical),
        "max_abs_dq_cmd": float(dqc.max()), "max_abs_dq": float(dq.max()), "max_abs_dv_cmd": float(dv.max()),
        "first_diff_tick": _first(anyd, ticks), "fields": fields,
        "fingerprint": fpc,
        "what_if": bool(eff) or "robot.q0" in changes, "config_changes": changes,
        "comparison": comparison,
        "warnings": warnings,
        "speed": {"wall_s": wall, "ticks_per_s": n / wall if wall > 0 else None,
                  "x_realtime": duration / wall if wall > 0 else None,
                  "read_s": log.read_s, "import_s": import_s, "path": "compiled" if compiled is not None else "python",
                  "x_realtime_with_reading": duration / (wall + log.read_s) if wall + log.read_s > 0 else None},
        "out": None if out_dir is None else str(out_dir),
    }
    if rec_report is not None:
        report["record"] = {"written": rec_report.get("written"), "drops": rec_report.get("drops"),
                            "sink_errors": rec_report.get("sink_errors"),
                            "files": [str(out_dir / f) for f in ("run.mcap", "run.rrd") if (out_dir / f).exists()]}
        if rec_report.get("drops") or rec_report.get("sink_errors"):
            warnings.append(f"the replay's recording lost rows (drops {rec_report.get('drops')}, sink errors "
                            f"{rec_report.get('sink_errors')})")
    diff = _difference_reasons(report)
    report["differences"] = diff
    report["strict_failed"] = bool(strict and diff)
    if out_dir is not None:
        dump(cfg, out_dir / "config.toml")
        (out_dir / "replay.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    report["per_tick"] = {
        "tick": ticks.copy(), "deadline_s": log.deadline_s.copy(),
        "err_pos_m": {"recorded": log.err_pos_m.copy(), "replayed": ep},
        "err_rot_rad": {"recorded": log.err_rot_rad.copy(), "replayed": er},
        "status": {"recorded": log.status.copy(), "replayed": status},
        "ctl_mode": {"recorded": log.ctl_mode.copy(), "replayed": mode},
        "iterations": {"recorded": log.iterations.copy(), "replayed": iters},
        "joint_distance": dist, "abs_dq_cmd": dqc.max(axis=1), "abs_dq": dq.max(axis=1),
        "q": q_out, "q_cmd": qc_out, "v_cmd": v_out,
    }
    if strict and diff:
        raise ReplayMismatch(report)
    return report


# =============================================================================================== report
def _g(x, scale=1.0, fmt="{:.3g}") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x * scale)


def format_report(r: dict) -> str:
    """A human-readable report of replay()."""
    fp = r["fingerprint"]
    m = r["method"]
    lines = [f"replay of {r['log']}: {r['ticks']} ticks ({r['first_tick']}..{r['last_tick']}"
             + ("" if r["contiguous"] else ", with gaps") + f"), {r['inputs']} inputs, "
             + ("finalized" if r["finalized"] else "NOT finalized (recovered ticks)")
             + f"; {r['rate_hz']:g} Hz, method {m['recorded']}"
             + (f" -> {m['replayed']}" if m["replayed"] != m["recorded"] else "")]
    if r["bit_identical"]:
        lines.append(f"bit-identical: yes — max |Δq_cmd| = 0, max |Δq| = 0 over all {r['ticks']} ticks")
    else:
        lines.append(f"bit-identical: NO — max |Δq_cmd| = {r['max_abs_dq_cmd']:.3g}, max |Δq| = "
                     f"{r['max_abs_dq']:.3g}, first differing tick {r['first_diff_tick']}")
        bad = [f"{k} {v['differing_ticks']}" for k, v in r["fields"].items() if v["differing_ticks"]]
        lines.append("  differing ticks per field: " + ", ".join(bad))
    if fp["match"]:
        lines.append("fingerprint: matches the recording (packages, python, kernel, CPU, BLAS, controller "
                     f"arithmetic v{fp['arithmetic_version']['current']})")
    elif not fp["recorded"]:
        lines.append("fingerprint: WARNING: none in the log")
    else:
        det = []
        for k in fp["differs"]:
            d = fp["details"][k]
            a, b = d["recorded"], d["current"]
            det.append(f"{k} ({a} -> {b})" if isinstance(a, (str, int, float, type(None))) and
                       isinstance(b, (str, int, float, type(None))) and len(str(a)) + len(str(b)) < 80 else k)
        lines.append("fingerprint: WARNING: differs from the recording: " + ", ".join(det))
        if arithmetic_note(fp):
            lines.append("fingerprint: " + arithmetic_note(fp))
    if r["config_changes"]:
        lines.append("config: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in r["config_changes"].items())
                     + (" (what-if)" if r["what_if"] else " (no effect on the replay)"))
    if r["what_if"] or not r["bit_identical"]:
        c = r["comparison"]
        rec, rep = c["recorded"], c["replayed"]
        lines.append(f"{'':28s} {'recorded':>22s}   {'replayed':>22s}")

        def row(label, a, b):
            lines.append(f"{label:28s} {a:>22s}   {b:>22s}")

        for key, label, scale in (("error_pos_m", "position error mm", 1e3), ("error_rot_rad", "rotation error mrad", 1e3)):
            for s in ("mean", "p99", "max"):
                row(f"{label} {s}", _g(rec[key][s], scale), _g(rep[key][s], scale))
        row("iterations total / mean", f"{rec['iterations']['total']} / {rec['iterations']['mean']:.3g}",
            f"{rep['iterations']['total']} / {rep['iterations']['mean']:.3g}")
        labels = list(dict.fromkeys([*rec["status_counts"], *rep["status_counts"]]))
        for lb in labels:
            row(f"status {lb}", str(rec["status_counts"].get(lb, 0)), str(rep["status_counts"].get(lb, 0)))
        for lb in dict.fromkeys([*rec["ctl_mode_counts"], *rep["ctl_mode_counts"]]):
            row(f"mode {lb}", str(rec["ctl_mode_counts"].get(lb, 0)), str(rep["ctl_mode_counts"].get(lb, 0)))
        jd = c["joint_distance"]
        lines.append(f"joint-space distance from the recorded run: max {jd['max']:.3g}  mean {jd['mean']:.3g}  "
                     f"p99 {jd['p99']:.3g} (rad/m)")
    sp = r["speed"]
    lines.append(f"speed: {r['ticks']} ticks in {sp['wall_s']:.3g} s ({_g(sp['ticks_per_s'], 1, '{:.0f}')} ticks/s, "
                 f"{_g(sp['x_realtime'], 1, '{:.2f}')}x real time"
                 + (", writing included" if r.get("out") else "") + f", {sp.get('path', 'python')} chain); "
                 f"with reading the log ({_g(sp.get('read_s'), 1, '{:.3g}')} s): "
                 f"{_g(sp.get('x_realtime_with_reading'), 1, '{:.2f}')}x real time")
    if r.get("out"):
        lines.append(f"run folder: {r['out']}")
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    if r.get("strict_failed"):
        lines.append("strict: FAILED (" + "; ".join(r["differences"]) + ")")
    return "\n".join(lines)


def report_json(r: dict, per_tick: bool = False) -> dict:
    """The report as JSON-able values (per_tick arrays as lists only when asked)."""
    out = {k: v for k, v in r.items() if k != "per_tick"}
    if per_tick and "per_tick" in r:
        out["per_tick"] = json.loads(json.dumps(r["per_tick"], default=lambda a: np.asarray(a).tolist()))
    return json.loads(json.dumps(out, default=str))


# =============================================================================================== CLI
def add_replay_parser(sub) -> argparse.ArgumentParser:
    """`teleop replay` on an argparse subparsers object (cli.build_parser)."""
    s = sub.add_parser("replay", help="re-run a recorded log offline (bit-identical check, or a what-if)",
                       description="Re-run a recorded run's shaping, controller and simulated arm in simulated "
                                   "time from its MCAP log and compare with the recording.")
    s.add_argument("log", help="run folder or run.mcap")
    s.add_argument("--method", help="what-if: IK method (ik.method)")
    s.add_argument("--alpha", type=float, help="what-if: partial-step factor (ik.alpha)")
    s.add_argument("--config", help="what-if: TOML whose keys override the recorded config")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="what-if: override a config key (repeatable)")
    s.add_argument("--out", help="write the replay as a run folder (run.mcap, run.rrd, config.toml, replay.json)")
    s.add_argument("--strict", action="store_true", help="exit 1 on any difference (joints, fingerprint, config)")
    s.add_argument("--per-tick", action="store_true", help="--json: include the per-tick arrays")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_replay)
    return s


def cmd_replay(args) -> int:
    """0: replayed (and, with --strict, no difference); 1: --strict and a difference; 2: bad input."""
    sets = list(args.set or [])
    if args.method is not None:
        sets.append(f"ik.method={args.method}")
    if args.alpha is not None:
        sets.append(f"ik.alpha={args.alpha}")
    code = 0
    try:
        log = load_log(args.log)
        try:
            r = replay(log, sets, out_dir=args.out, strict=args.strict, config_path=args.config)
        except ReplayMismatch as exc:
            r, code = exc.report, 1
    except (TeleopError, OSError) as exc:
        print(f"teleop replay: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report_json(r, per_tick=args.per_tick)))
    else:
        print(format_report(r))
    if r["warnings"] and args.json:
        for w in r["warnings"]:
            print(f"teleop replay: warning: {w}", file=sys.stderr)
    return code


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="teleop")
    add_replay_parser(p.add_subparsers(dest="cmd", required=True))
    args = p.parse_args(["replay", *(sys.argv[1:] if argv is None else argv)])
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
