"""MCAP sink: batches of per-tick rows (teleop.schema) to ``RUN/run.mcap`` with ROS 2 schemas.

    sink = McapSink(run_dir, meta, filename="run.mcap", tf_every=10, compression="zstd")
    sink.write(rows)     # a batch of structured rows, tick-ordered (any size; copied)
    sink.flush()         # end the chunk in progress and flush the file: a crash loses nothing before here
    sink.close(stats)    # finalize: last chunk, "recorder" metadata, summary, indexes, footer

Chunks are built in bulk (no per-message Python): each channel's CDR is packed for the whole batch
(teleop.record.cdr), the MCAP Message records of every tick are laid out side by side in one frame
per tick, and a mask compacts the frames into the chunk, so the chunk's records are in tick order
(= log-time order) with the channels of a tick together. One Chunk per flush (or per `chunk_rows`
rows), zstd-compressed, followed by its Message Index records, written with one write call; the
summary (schemas, channels, statistics, chunk and metadata indexes) is written by close(). With the C++
kernel built, the frames are assembled by its FrameEncoder (encoder="auto"/"compiled"; ~10x faster than
numpy, which stays the reference, encoder="numpy" or TELEOP_MCAP_NUMPY=1): the sink compiles each channel's
CDR layout into a byte template and copy operations from the row's fields, and both write the same bytes
(tests/unit/test_mcap_frames.py); a chunk with a session that is not valid UTF-8 goes through numpy. An
unfinalized file (a crash) is a valid MCAP prefix that ends after the last flushed chunk: a streaming
reader (mcap.stream_reader.StreamReader, `rerun mcap convert --recover`) recovers every message up to
the last flush. The records' layouts, the channels and the chunk CRC are teleop.record.mcap_format's (which
teleop's readers share), the compiled frame program teleop.record.mcap_frames', the /tf transforms
teleop.record.urdf_links'.

Channels (message encoding "cdr", schema encoding "ros2msg", metadata {"offered_qos_profiles": rosbag2's YAML
text, "topic_type_hash": RIHS01} (teleop.record.bag_metadata: latched for /robot_description and /tf_static);
stamps and log/publish times = the row's ``stamp_ns``, ns since the Unix epoch, from the anchored tick
deadline; ROOT = the URDF root link):
    /teleop/tick       teleop_msgs/msg/Tick            every tick
    /joint_states      sensor_msgs/msg/JointState      every tick: name = joint names, position = q
    /joint_command     sensor_msgs/msg/JointState      every tick: position = q_cmd, velocity = v_cmd
    /ee_pose           geometry_msgs/msg/PoseStamped   every tick, frame ROOT
    /reference_pose    geometry_msgs/msg/PoseStamped   every tick, frame ROOT (NaN before the first target)
    /ik/error          geometry_msgs/msg/TwistStamped  every tick: linear = err[:3], angular = err[3:];
                       frame = the end-effector frame (pose task) or ROOT (position/planar tasks, whose
                       errors are in world axes); a task of fewer than 6 rows leaves the unused ones 0:
                       position (x,y,z) -> linear; planar (x,y) -> linear x,y; planar-pose (x,y,phi) ->
                       linear x,y and angular z
    /target_pose       geometry_msgs/msg/PoseStamped   ticks with has_target, frame ROOT
    /teleop/input      teleop_msgs/msg/Input           ticks with has_target
    /tf                tf2_msgs/msg/TFMessage          ticks whose index is a multiple of tf_every: one
                       transform per moving joint, parent link -> child link, from the measured q
    /tf_static         tf2_msgs/msg/TFMessage          once (first tick): fixed and frozen joints
    /robot_description std_msgs/msg/String             once (first tick): the URDF text
JointState positions hold one value per joint: q itself for revolute/prismatic joints; for a continuous
joint (two coordinates cos, sin in Pinocchio's q) its angle atan2(sin, cos) in (-pi, pi].

Metadata records (MCAP Metadata, string -> string; JSON where not a plain string):
    "teleop"      written at open: format, config, urdf_sha256, q0 (JSON, repr floats) and q0_f64_hex
                  (the float64 little-endian bytes, bit-exact), seeds, method, rate_hz, nq, nv,
                  joint_names, ee_frame, root_frame, t0_unix_ns, tf_every, task, error_frame, orientation_weight, tf_joints,
                  tf_static_joints, freeze,
                  methods, status_codes, ref_kinds, ctl_modes, target_modes, and meta["extra"] entries
    "fingerprint" written at open: teleop.record.fingerprint.fingerprint(), one key per entry (JSON)
    "recorder"    written by close(): rows_written, rows_lost, first_tick, last_tick, ticks_missing,
                  chunks, messages, plus close(stats) entries (e.g. the ring's drops)

`meta` (a dict) must hold:
    urdf_text (str), joint_names (list of str, the Robot's), nq, nv (int), ee_frame (str),
    rate_hz (float), method (str), config (JSON-able dict, the resolved config), q0 (list of float),
    seeds (JSON-able dict), t0_unix_ns (int)
and may hold: freeze (joint names frozen when the Robot was built, as Robot.from_urdf's `freeze`),
task ("pose" (default), "weighted-pose", "position", "planar", "planar-pose": sets the frame of /ik/error),
fingerprint (a precomputed fingerprint() dict), extra (dict of further "teleop" metadata entries).

close() then writes RUN/metadata.yaml, the folder as a ROS 2 bag (teleop.record.bag_metadata), from its counts.

Errors: an unwritable directory or file raises OSError from the constructor. A failed write (full disk,
RLIMIT_FSIZE) raises OSError once, naming the file; the file is truncated back to its last complete
chunk and the sink is then `failed`: later write()/flush() count their rows in `rows_lost` without
raising, and close() just closes the file (it stays a valid, unfinalized MCAP prefix).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import zstandard  # the chunks' default compression (a dependency of mcap)
from mcap.writer import __version__ as MCAP_VERSION

from teleop.record import cdr
from teleop.record.bag_metadata import channel_metadata, write_bag_metadata
from teleop.record.mcap_frames import encode_numpy, frame_encoder
from teleop.record.mcap_format import (CHANNELS, FORMAT, LZ4, MAGIC, MESSAGE_ENCODING, MESSAGE_HEADER, MSG_HEADER, NONE,
                                       OP_CHANNEL, OP_CHUNK_INDEX, OP_MESSAGE, OP_METADATA_INDEX, OP_SCHEMA,
                                       OP_STATISTICS, PER_TICK_TOPICS, PROFILE, SCHEMA_ENCODING, SPARSE, ZSTD,
                                       channel_record, chunk_head, chunk_index_record, crc32, data_end_record,
                                       header_record, message_index_record, message_record, meta_json,
                                       metadata_index_record, metadata_record, schema_record, statistics_record,
                                       summary_and_footer)
from teleop.schema import CTL_MODES, EE_FRAME_TASKS, REF_KINDS, TARGET_MODES, row_dtype
from teleop.record.urdf_links import LinkTransforms, urdf_root_link
from teleop.robot import Robot

ENCODE_ROWS = 2048  # rows encoded at a time (bounds the frame buffers: ~2 KB a row)

REQUIRED_META = ("urdf_text", "joint_names", "nq", "nv", "ee_frame", "rate_hz", "method", "config", "q0",
                 "seeds", "t0_unix_ns")


def _compressor(kind: str, given):
    """The chunks' compress function for kind ("zstd", "lz4"; None for "", uncompressed)."""
    if kind == ZSTD:
        return zstandard.ZstdCompressor(level=1).compress
    if kind == LZ4:
        import lz4.frame
        return lz4.frame.compress
    if kind == NONE:
        return None
    raise ValueError(f"McapSink: compression must be 'zstd', 'lz4' or None, not {given!r}")


# ------------------------------------------------------------------------------------------- sink
class McapSink:
    """Writes batches of rows to an MCAP file (see the module docstring for channels and metadata)."""

    accepts_stats = True  # the Recorder passes its counters (drops) to close(stats)

    def __init__(self, run_dir, meta: dict, filename: str = "run.mcap", tf_every: int = 10,
                 compression: str | None = "zstd", chunk_rows: int = 4096, fsync: bool = False,
                 encoder: str = "auto"):
        missing = [k for k in REQUIRED_META if k not in meta]
        if missing:
            raise ValueError(f"McapSink: meta lacks {', '.join(missing)}")
        if int(tf_every) < 1:
            raise ValueError(f"McapSink: tf_every must be >= 1, not {tf_every}")
        self.meta = meta
        self.tf_every = int(tf_every)
        self.chunk_rows = max(1, int(chunk_rows))
        self.fsync = fsync
        self.compression = compression or ""
        self._compress = _compressor(self.compression, compression)
        self._model_setup(meta)
        self.codecs = self._make_codecs()
        self._frame_setup()
        self._frames = frame_encoder(self, encoder)
        self._frame_buf: np.ndarray | None = None  # the compiled encoder's output, one chunk's (see _emit)
        self.encoder = "numpy" if self._frames is None else "compiled"
        self.path = Path(run_dir) / filename
        self._state_setup()

        Path(run_dir).mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            self._start()
        except OSError as exc:
            os.close(self._fd)
            raise OSError(exc.errno, f"{self.path}: cannot write the MCAP log: {exc.strerror}") from exc

    # ------------------------------------------------------------------ setup
    def _model_setup(self, meta: dict) -> None:
        """The robot from meta's URDF (checked against meta's joints), its row dtype, the /tf links, the error
        frame and the JointState positions' sources (q index per joint, the continuous joints)."""
        urdf = meta["urdf_text"]
        self.robot = Robot.from_urdf_string(urdf, meta["ee_frame"], freeze=tuple(meta.get("freeze", ())))
        nq, nv = int(meta["nq"]), int(meta["nv"])
        if (self.robot.nq, self.robot.nv) != (nq, nv) or list(meta["joint_names"]) != self.robot.joint_names:
            raise ValueError(f"McapSink: meta (nq={nq}, nv={nv}, joints {list(meta['joint_names'])}) does not "
                             f"match the URDF's model (nq={self.robot.nq}, nv={self.robot.nv}, "
                             f"joints {self.robot.joint_names})")
        self.dtype = row_dtype(nq, nv)
        self.root = urdf_root_link(urdf)
        self.links = LinkTransforms(self.robot, urdf)
        # the pose task's error is in the end-effector frame; position/planar tasks' in world axes
        self.task = str(meta.get("task", "pose"))
        self.error_frame = meta["ee_frame"] if self.task in EE_FRAME_TASKS else self.root
        m = self.robot.model
        self._pos_iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)], int)
        self._pos_cont = np.array([k for k, j in enumerate(range(1, m.njoints)) if m.joints[j].nq == 2], int)
        if len(self.robot.joint_names) != nv:
            raise ValueError("McapSink: only one-degree-of-freedom joints are supported")

    def _make_codecs(self) -> dict[str, cdr.Codec]:
        """Each channel's CDR codec."""
        names = self.robot.joint_names
        return {
            "/teleop/tick": cdr.TickCodec(self.root),
            "/joint_states": cdr.JointStateCodec(names),
            "/joint_command": cdr.JointStateCodec(names, with_velocity=True),
            "/ee_pose": cdr.PoseStampedCodec(self.root),
            "/reference_pose": cdr.PoseStampedCodec(self.root),
            "/ik/error": cdr.TwistStampedCodec(self.error_frame),
            "/target_pose": cdr.PoseStampedCodec(self.root),
            "/teleop/input": cdr.InputCodec(self.root),
            "/tf": cdr.TFMessageCodec(self.links.edges),
            "/tf_static": cdr.TFMessageCodec(self.links.static_edges),
        }

    def _state_setup(self) -> None:
        """The counters, the rows pending, the indexes and the file offsets of a sink that has written nothing."""
        self.rows_written = 0
        self.rows_lost = 0
        self.messages_written = 0
        self.chunks_written = 0
        self.first_tick: int | None = None
        self.last_tick: int | None = None
        self.ticks_missing = 0
        self.failed: OSError | None = None
        self.closed = False
        self._once_done = False  # /robot_description and /tf_static, before the first tick
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._seq = {t: 0 for t, _ in CHANNELS}
        self._counts: dict[int, int] = {}
        self._t_start: int | None = None
        self._t_end = 0
        self._chunk_indexes: list[tuple] = []
        self._metadata_index: list[tuple[int, int, str]] = []
        self._offset = 0
        self._good_offset = 0

    def _frame_setup(self) -> None:
        """Slots of the per-tick frame: each a Message record (31-byte header + CDR) at a fixed offset."""
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[str, int] = {}
        for topic, sname in CHANNELS:
            self._schema_ids.setdefault(sname, len(self._schema_ids) + 1)
            self._channel_ids[topic] = len(self._channel_ids) + 1
        self._library = f"teleop McapSink ({FORMAT}; records as mcap-python {MCAP_VERSION})"
        slot_topics = PER_TICK_TOPICS + tuple(t for t, _ in SPARSE)
        self._slots = []
        off = 0
        for topic in slot_topics:
            c = self.codecs[topic]
            w = c.max_width if isinstance(c, cdr.InputCodec) else c.width
            self._slots.append((topic, off, w))
            off += MSG_HEADER + w
        self._frame_width = off
        fields = {"names": [], "formats": [], "offsets": [], "itemsize": off}
        for topic, o, _ in self._slots:
            for name in MESSAGE_HEADER.names:
                fields["names"].append(f"{topic}:{name}")
                fields["formats"].append(MESSAGE_HEADER[name])
                fields["offsets"].append(o + MESSAGE_HEADER.fields[name][1])
        self._frame_dtype = np.dtype(fields)
        tmpl = np.zeros(1, self._frame_dtype)
        for topic, o, w in self._slots:
            tmpl[f"{topic}:op"] = OP_MESSAGE
            tmpl[f"{topic}:len"] = MSG_HEADER - 9 + w
            tmpl[f"{topic}:chan"] = self._channel_ids[topic]
        self._frame_template = tmpl.view(np.uint8).reshape(-1)
        mask = np.zeros(off, bool)
        for topic, o, w in self._slots:
            if topic in PER_TICK_TOPICS:
                mask[o:o + MSG_HEADER + w] = True
        self._mask_template = mask

    def _teleop_metadata(self) -> dict[str, str]:
        from teleop.control.controller import Status
        from teleop.ik.methods import METHODS
        meta = self.meta
        q0 = np.asarray(meta["q0"], dtype="<f8")
        d = {
            "format": FORMAT,
            "config": meta["config"],
            "urdf_sha256": hashlib.sha256(meta["urdf_text"].encode("utf-8")).hexdigest(),
            "q0": [float(x) for x in q0],          # JSON floats are repr: exact
            "q0_f64_hex": q0.tobytes().hex(),      # the same, as float64 little-endian bytes
            "seeds": meta["seeds"],
            "method": str(meta["method"]),
            "rate_hz": float(meta["rate_hz"]),
            "nq": int(meta["nq"]),
            "nv": int(meta["nv"]),
            "joint_names": list(meta["joint_names"]),
            "ee_frame": str(meta["ee_frame"]),
            "root_frame": self.root,
            "t0_unix_ns": int(meta["t0_unix_ns"]),
            "tf_every": self.tf_every,
            "task": self.task,
            "error_frame": self.error_frame,
            "orientation_weight": float(meta.get("orientation_weight", 0.0)),
            "tf_joints": self.links.joint_names,
            "tf_static_joints": self.links.static_joint_names,
            "freeze": list(meta.get("freeze", ())),
            "methods": list(METHODS),
            "status_codes": {str(s.value): s.name.lower().replace("_", "-") for s in Status},
            "ref_kinds": list(REF_KINDS),
            "ctl_modes": list(CTL_MODES),
            "target_modes": list(TARGET_MODES),
        }
        for k, v in (meta.get("extra") or {}).items():
            d[str(k)] = v
        return {k: meta_json(v) for k, v in d.items()}

    def _start(self) -> None:
        from teleop.record.fingerprint import fingerprint
        parts = [MAGIC, header_record(PROFILE, self._library)]
        self._offset = len(MAGIC) + len(parts[1])
        self._schema_recs, self._channel_recs = [], []
        for sname, sid in self._schema_ids.items():
            r = schema_record(sid, sname, SCHEMA_ENCODING, cdr.schema_text(sname).encode())
            self._schema_recs.append(r)
        for topic, sname in CHANNELS:
            r = channel_record(self._channel_ids[topic], self._schema_ids[sname], topic, MESSAGE_ENCODING,
                               channel_metadata(topic, sname))
            self._channel_recs.append(r)
        parts += self._schema_recs + self._channel_recs
        self._offset = sum(len(p) for p in parts)
        fp = self.meta.get("fingerprint") or fingerprint()
        for name, data in (("teleop", self._teleop_metadata()),
                           ("fingerprint", {k: meta_json(v) for k, v in fp.items()})):
            r = metadata_record(name, data)
            self._metadata_index.append((self._offset, len(r), name))
            parts.append(r)
            self._offset += len(r)
        self._write_all(b"".join(parts))
        self._good_offset = self._offset

    # ------------------------------------------------------------------ public
    def write(self, rows: np.ndarray) -> None:
        """Queue a batch of rows (copied); full chunks of `chunk_rows` rows are written at once."""
        rows = np.asarray(rows)
        if rows.ndim == 0:
            rows = rows.reshape(1)
        if rows.dtype != self.dtype:
            raise ValueError(f"McapSink.write: rows have dtype {rows.dtype}, expected row_dtype(nq, nv)")
        if self.closed:
            raise ValueError("McapSink.write: the sink is closed")
        if not len(rows):
            return
        if self.failed is not None:
            self.rows_lost += len(rows)
            return
        if self._n_pending + len(rows) < self.chunk_rows:
            self._pending.append(rows.copy())
            self._n_pending += len(rows)
            return
        # whole chunks now, straight from the caller's rows when nothing is queued (encoded before this
        # returns: nothing keeps them); what is left over is copied
        allrows = np.concatenate(self._pending + [rows]) if self._pending else rows
        self._pending, self._n_pending = [], 0
        n_full = len(allrows) // self.chunk_rows * self.chunk_rows
        for i in range(0, n_full, self.chunk_rows):
            try:
                self._emit(allrows[i:i + self.chunk_rows])
            except OSError:
                self.rows_lost += len(allrows) - (i + self.chunk_rows)  # the rows after the failed chunk
                raise
        if n_full < len(allrows):
            self._pending, self._n_pending = [allrows[n_full:].copy()], len(allrows) - n_full

    def flush(self) -> None:
        """Write the rows queued so far as one chunk and flush it to the OS (fsync too if asked)."""
        if self.closed:
            return
        if self._n_pending:
            allrows = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
            self._pending, self._n_pending = [], 0
            if self.failed is not None:
                self.rows_lost += len(allrows)
                return
            self._emit(allrows)
        if self.fsync and self.failed is None:
            os.fsync(self._fd)

    def close(self, stats: dict | None = None) -> None:
        """Finalize the file: the queued rows, a "recorder" metadata record (rows written and lost,
        ticks, chunks, messages, plus `stats`, e.g. {"drops": rows the ring dropped}), the summary and the
        footer; then RUN/metadata.yaml (teleop.record.bag_metadata). Idempotent. Raises (after closing the file) only on a new failure: an OSError while
        writing, or the ValueError of rows out of order (the file is finalized without them)."""
        if self.closed:
            return
        err: Exception | None = None
        try:
            self.flush()
        except (OSError, ValueError) as exc:
            err = exc
        if self.failed is None:
            try:
                self._finish(stats or {})
                if self.fsync:
                    os.fsync(self._fd)
            except OSError as exc:
                self.failed = exc
                err = OSError(exc.errno, f"{self.path}: finalizing the MCAP log failed: {exc.strerror}")
                try:  # back to the last whole chunk: still a valid (unfinalized) MCAP prefix
                    os.ftruncate(self._fd, self._good_offset)
                except OSError:
                    pass
        if self.failed is None:  # finalized: RUN/metadata.yaml beside it
            try:
                self._bag_metadata()
            except OSError as exc:
                err = exc
        self.closed = True
        os.close(self._fd)
        if err is not None:
            raise err

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ encoding
    def _joint_positions(self, q: np.ndarray) -> np.ndarray:
        pos = q[:, self._pos_iq]
        if len(self._pos_cont):
            iq = self._pos_iq[self._pos_cont]
            pos[:, self._pos_cont] = np.arctan2(q[:, iq + 1], q[:, iq])
        return pos

    def _once_records(self, stamps: np.ndarray, base: int) -> tuple[bytes, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """The once-only messages (/robot_description, /tf_static) just before the first tick's frame, at its
        log time: (their records, {topic: (log time, offset + base)}); nothing after the first call."""
        pre = b""
        index: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if self._once_done:
            return pre, index
        t0 = int(stamps[0])
        recs = [("/robot_description", cdr.pack_string(self.meta["urdf_text"]))]
        st = self.codecs["/tf_static"].pack(stamps[:1], self.links.static_t[None], self.links.static_q[None])
        recs.append(("/tf_static", st[0].tobytes()))
        self._once_done = True
        for topic, payload in recs:
            index[topic] = (np.array([t0], np.uint64), np.array([len(pre) + base], np.uint64))
            pre += message_record(self._channel_ids[topic], self._seq[topic], t0, payload)
            self._seq[topic] += 1
        return pre, index

    def _encode_compiled(self, rows: np.ndarray):
        """As _encode_numpy for a whole chunk (from offset 0), by the compiled frame assembler; None when a
        session is not valid UTF-8 (the numpy encoder sanitizes it). The records are a view of a buffer."""
        fe = self._frames
        rows = np.ascontiguousarray(rows)
        rb = rows.view(np.uint8).reshape(-1)
        if not fe.sessions_valid(rb):
            return None
        n = len(rows)
        stamps = rows["stamp_ns"]
        sel_tf = np.flatnonzero(rows["tick"] % self.tf_every == 0)
        m = len(self.links.edges)
        if len(sel_tf) and m:
            t, qr = self.links.compute(rows["q"][sel_tf])
            side = np.ascontiguousarray(np.concatenate([t, qr], axis=2).reshape(len(sel_tf), 7 * m))
        else:
            side = np.zeros((len(sel_tf), 7 * m))
        if len(self._pos_cont):  # the continuous joints' angles, q's then q_cmd's, as _joint_positions has them
            extra = np.ascontiguousarray(np.concatenate(
                [self._joint_positions(rows["q"])[:, self._pos_cont],
                 self._joint_positions(rows["q_cmd"])[:, self._pos_cont]], axis=1))
        else:
            extra = np.zeros((0, 0))
        pre, index = self._once_records(stamps, 0)
        need = len(pre) + n * fe.frame_max
        if self._frame_buf is None or len(self._frame_buf) < need:  # reused: its pages are faulted in once
            self._frame_buf = np.empty(need, np.uint8)
        out = self._frame_buf
        out[:len(pre)] = np.frombuffer(pre, np.uint8)
        starts = np.empty((n, len(self._slots)), np.int64)
        seq = np.array([self._seq[topic] for topic, _, _ in self._slots], np.uint64)
        end = fe.encode(rb, side, extra, seq, out, len(pre), starts, 0)
        log = stamps.astype("<u8")
        nmsg = len(index)
        for s, (topic, _, _) in enumerate(self._slots):
            self._seq[topic] = int(seq[s])
            col = starts[:, s]
            if topic in PER_TICK_TOPICS:
                index[topic] = (log, col.astype(np.uint64))
                nmsg += n
            else:
                sel = np.flatnonzero(col >= 0)
                if len(sel):
                    index[topic] = (log[sel], col[sel].astype(np.uint64))
                    nmsg += len(sel)
        return memoryview(out)[:end], index, nmsg

    def _encode_numpy(self, rows: np.ndarray, base: int = 0) -> tuple[bytes, dict[str, tuple[np.ndarray, np.ndarray]], int]:
        """The numpy encoder (teleop.record.mcap_frames.encode_numpy): the reference the compiled one matches."""
        return encode_numpy(self, rows, base)

    def _records(self, rows: np.ndarray) -> tuple:
        """A chunk's uncompressed records (a bytes-like object), {topic: (log times, offsets)} and the message
        count: from the compiled encoder where there is one (and the chunk's sessions are valid UTF-8), else
        from the numpy one in pieces that stay in the CPU cache (the frames are ~1-2 KB a tick), joined."""
        if self._frames is not None:
            got = self._encode_compiled(rows)
            if got is not None:
                return got
        parts, pieces, nmsg, base = [], [], 0, 0
        for i in range(0, len(rows), ENCODE_ROWS):
            rec, idx, k = self._encode_numpy(rows[i:i + ENCODE_ROWS], base)
            parts.append(rec)
            pieces.append(idx)
            nmsg += k
            base += len(rec)
        records = b"".join(parts) if len(parts) > 1 else parts[0]
        index = {}
        for topic, _ in CHANNELS:
            got = [p[topic] for p in pieces if topic in p]
            if got:
                index[topic] = (np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got]))
        return records, index, nmsg

    def _emit(self, rows: np.ndarray) -> None:
        """Encode rows into one chunk (+ message indexes) and write it."""
        ticks = rows["tick"]
        if np.any(np.diff(ticks) <= 0) or (self.last_tick is not None and ticks[0] <= self.last_tick):
            raise ValueError("McapSink.write: rows must be in strictly increasing tick order")
        records, index, nmsg = self._records(rows)
        t_start, t_end = int(rows["stamp_ns"].min()), int(rows["stamp_ns"].max())
        usize = len(records)
        crc = crc32(records)
        data = self._compress(records) if self._compress else records
        head = chunk_head(t_start, t_end, usize, crc, self.compression, len(data))
        chunk_len = len(head) + len(data)
        chunk_start = self._offset
        idx_parts, idx_offsets = [], {}
        pos = chunk_start + chunk_len
        for topic, _ in CHANNELS:
            if topic in index:
                cid = self._channel_ids[topic]
                r = message_index_record(cid, *index[topic])
                idx_offsets[cid] = pos
                pos += len(r)
                idx_parts.append(r)
        idx_len = pos - chunk_start - chunk_len
        try:
            self._write_all(b"".join([head, data, *idx_parts]))
        except OSError as exc:
            self.failed = exc
            self.rows_lost += len(rows)
            try:
                os.ftruncate(self._fd, self._good_offset)
                os.lseek(self._fd, self._good_offset, os.SEEK_SET)
            except OSError:
                pass
            self._offset = self._good_offset
            raise OSError(exc.errno, f"{self.path}: writing the MCAP log failed: {exc.strerror}; "
                          f"{len(rows)} rows lost") from exc
        self._offset = pos
        self._good_offset = pos
        self._chunk_indexes.append((t_start, t_end, chunk_start, chunk_len, idx_offsets, idx_len,
                                    len(data), usize))
        for topic, (lt, _) in index.items():
            cid = self._channel_ids[topic]
            self._counts[cid] = self._counts.get(cid, 0) + len(lt)
        self._t_start = t_start if self._t_start is None else min(self._t_start, t_start)
        self._t_end = max(self._t_end, t_end)
        self.messages_written += nmsg
        self.chunks_written += 1
        if self.first_tick is None:
            self.first_tick = int(ticks[0])
        else:
            self.ticks_missing += int(ticks[0]) - self.last_tick - 1
        self.ticks_missing += int(ticks[-1] - ticks[0] + 1) - len(ticks)
        self.last_tick = int(ticks[-1])
        self.rows_written += len(rows)

    # ------------------------------------------------------------------ file
    def _bag_metadata(self) -> None:
        """RUN/metadata.yaml (teleop.record.bag_metadata): the finalized file as a ROS 2 bag, counted as written."""
        counts = {topic: self._counts.get(self._channel_ids[topic], 0) for topic, _ in CHANNELS}
        try:
            write_bag_metadata(self.path.parent, self.path.name, CHANNELS, counts, self._t_start, self._t_end,
                               {"writer": "McapSink"})
        except OSError as exc:  # the MCAP itself is finalized
            raise OSError(exc.errno, f"{self.path.parent / 'metadata.yaml'}: cannot write it: {exc.strerror}") from exc

    def _write_all(self, b: bytes) -> None:
        mv = memoryview(b)
        while len(mv):
            k = os.write(self._fd, mv)
            mv = mv[k:]

    def _finish(self, stats: dict) -> None:
        rec = {"rows_written": self.rows_written, "rows_lost": self.rows_lost, "first_tick": self.first_tick,
               "last_tick": self.last_tick, "ticks_missing": self.ticks_missing, "chunks": self.chunks_written,
               "messages": self.messages_written, **{str(k): v for k, v in stats.items()}}
        rec = {k: meta_json(v) for k, v in rec.items()}
        r = metadata_record("recorder", rec)
        self._metadata_index.append((self._offset, len(r), "recorder"))
        parts = [r, data_end_record()]
        summary_start = self._offset + sum(len(p) for p in parts)
        groups: list[tuple[int, list[bytes]]] = [
            (OP_SCHEMA, self._schema_recs), (OP_CHANNEL, self._channel_recs)]
        groups.append((OP_STATISTICS, [statistics_record(
            self.messages_written, len(self._schema_ids), len(self._channel_ids), len(self._metadata_index),
            self.chunks_written, self._t_start or 0, self._t_end, self._counts)]))
        groups.append((OP_CHUNK_INDEX, [chunk_index_record(*c[:6], self.compression, *c[6:])
                                        for c in self._chunk_indexes]))
        groups.append((OP_METADATA_INDEX, [metadata_index_record(o, ln, nm) for o, ln, nm in self._metadata_index]))
        parts.append(summary_and_footer(groups, summary_start))
        self._write_all(b"".join(parts))
