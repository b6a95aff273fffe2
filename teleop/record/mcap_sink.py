"""MCAP sink: batches of per-tick rows (teleop.record.schema) to ``RUN/run.mcap`` with ROS 2 schemas.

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
(tests/test_mcap_frames.py); a chunk with a session that is not valid UTF-8 goes through numpy. An
unfinalized file (a crash) is a valid MCAP prefix that ends after the last flushed chunk: a streaming
reader (mcap.stream_reader.StreamReader, `rerun mcap convert --recover`) recovers every message up to
the last flush.

Channels (message encoding "cdr", schema encoding "ros2msg"; stamps and log/publish times = the row's
``stamp_ns``, ns since the Unix epoch, from the anchored tick deadline; ROOT = the URDF root link):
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

Errors: an unwritable directory or file raises OSError from the constructor. A failed write (full disk,
RLIMIT_FSIZE) raises OSError once, naming the file; the file is truncated back to its last complete
chunk and the sink is then `failed`: later write()/flush() count their rows in `rows_lost` without
raising, and close() just closes the file (it stays a valid, unfinalized MCAP prefix).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np
import numpy.random  # noqa: F401 (LinkTransforms' check; numpy imports it lazily, in the middle of the work)
import pinocchio as pin
import zstandard  # the chunks' default compression (a dependency of mcap)
from mcap.writer import __version__ as MCAP_VERSION

from teleop.record import cdr
from teleop.record.schema import CTL_MODES, EE_FRAME_TASKS, REF_KINDS, TARGET_MODES, row_dtype
from teleop.robot import Robot

FORMAT = "teleop-mcap/1"
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_DATA_END, OP_SUMMARY_OFFSET = 0x0D, 0x0F, 0x0E
ENCODE_ROWS = 2048  # rows encoded at a time (bounds the frame buffers: ~2 KB a row)
MSG_HEADER = 31  # opcode u8, length u64, channel u16, sequence u32, log_time u64, publish_time u64

REQUIRED_META = ("urdf_text", "joint_names", "nq", "nv", "ee_frame", "rate_hz", "method", "config", "q0",
                 "seeds", "t0_unix_ns")

# (topic, schema name): the order here is the channel id order and the order within a tick
PER_TICK = (("/teleop/tick", "teleop_msgs/msg/Tick"),
            ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/joint_command", "sensor_msgs/msg/JointState"),
            ("/ee_pose", "geometry_msgs/msg/PoseStamped"),
            ("/reference_pose", "geometry_msgs/msg/PoseStamped"),
            ("/ik/error", "geometry_msgs/msg/TwistStamped"))
SPARSE = (("/target_pose", "geometry_msgs/msg/PoseStamped"),
          ("/teleop/input", "teleop_msgs/msg/Input"),
          ("/tf", "tf2_msgs/msg/TFMessage"))
ONCE = (("/robot_description", "std_msgs/msg/String"),
        ("/tf_static", "tf2_msgs/msg/TFMessage"))
CHANNELS = PER_TICK + SPARSE + ONCE
PER_TICK_TOPICS = tuple(t for t, _ in PER_TICK)


# ------------------------------------------------------------------------------------- kinematics
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) xyzw quaternions."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _se3_quat(M: pin.SE3) -> np.ndarray:
    c = pin.Quaternion(M.rotation).coeffs()  # x, y, z, w
    return np.array(c, float)


def urdf_joints(urdf_text: str) -> list[tuple[str, str, str, str]]:
    """(joint name, type, parent link, child link) for every URDF joint, in file order."""
    root = ET.fromstring(urdf_text)
    out = []
    for j in root.iter("joint"):
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            continue
        out.append((j.get("name"), j.get("type"), p.get("link"), c.get("link")))
    return out


def urdf_root_link(urdf_text: str) -> str:
    root = ET.fromstring(urdf_text)
    links = [lk.get("name") for lk in root.iter("link")]
    children = {c for _, _, _, c in urdf_joints(urdf_text)}
    roots = [lk for lk in links if lk not in children]
    return roots[0] if roots else (links[0] if links else "world")


class LinkTransforms:
    """Every URDF joint's transform T_parent_child (parent link -> child link), from q, in bulk.

    Moving joints (those of the Robot's model) give T = A · X(q_j) · B with constants A, B read from
    Pinocchio (the parent link's and child link's placements about the joints, and the joint placement)
    and X the joint motion about/along its axis; evaluated for a batch with numpy and checked against
    Pinocchio's forward kinematics at construction. Fixed joints and the joints the Robot froze are
    constant: `static` (from Pinocchio's kinematics at the neutral q).
    """

    def __init__(self, robot: Robot, urdf_text: str):
        model, data = robot.model, robot.model.createData()
        self.robot = robot
        moving_names = set(robot.joint_names)
        body = {}
        for link in {x for _, _, p, c in urdf_joints(urdf_text) for x in (p, c)}:
            if model.existFrame(link, pin.FrameType.BODY):
                body[link] = model.getFrameId(link, pin.FrameType.BODY)
        q_ref = robot.neutral()
        pin.framesForwardKinematics(model, data, q_ref)
        self.edges: list[tuple[str, str]] = []
        self.joint_names: list[str] = []
        self.static_edges: list[tuple[str, str]] = []
        self.static_joint_names: list[str] = []
        st_t, st_q = [], []
        A_R, A_t, A_q, B_t, B_q, axes, kinds, iqs = [], [], [], [], [], [], [], []
        for name, jtype, parent, child in urdf_joints(urdf_text):
            if parent not in body or child not in body:
                continue  # a link Pinocchio dropped (should not happen with URDFs it loads)
            fp, fc = model.frames[body[parent]], model.frames[body[child]]
            jid = model.getJointId(name) if model.existJointName(name) else model.njoints
            if name in moving_names and jid < model.njoints and jtype != "fixed":
                jm = model.joints[jid]
                if fc.parentJoint != jid or fp.parentJoint != model.parents[jid]:
                    raise ValueError(f"joint {name!r}: unexpected frame tree in the Pinocchio model")
                A = fp.placement.inverse() * model.jointPlacements[jid]
                B = fc.placement
                short = jm.shortname()
                kind = "P" if short.startswith("JointModelP") else ("U" if jm.nq == 2 else "R")
                theta0 = 0.7
                q = q_ref.copy()
                if kind == "U":
                    q[jm.idx_q:jm.idx_q + 2] = (math.cos(theta0), math.sin(theta0))
                else:
                    q[jm.idx_q] = theta0
                pin.forwardKinematics(model, data, q)
                X = model.jointPlacements[jid].inverse() * data.liMi[jid]
                axis = (X.translation if kind == "P" else pin.log3(X.rotation)) / theta0
                self.edges.append((parent, child))
                self.joint_names.append(name)
                A_R.append(A.rotation)
                A_t.append(A.translation)
                A_q.append(_se3_quat(A))
                B_t.append(B.translation)
                B_q.append(_se3_quat(B))
                axes.append(axis / np.linalg.norm(axis))
                kinds.append(kind)
                iqs.append(jm.idx_q)
            else:
                pin.framesForwardKinematics(model, data, q_ref)
                T = data.oMf[body[parent]].inverse() * data.oMf[body[child]]
                self.static_edges.append((parent, child))
                self.static_joint_names.append(name)
                st_t.append(T.translation.copy())
                st_q.append(_canon(_se3_quat(T)))
        m = len(self.edges)
        self.A_R = np.array(A_R).reshape(m, 3, 3)
        self.A_t, self.A_q = np.array(A_t).reshape(m, 3), np.array(A_q).reshape(m, 4)
        self.B_t, self.B_q = np.array(B_t).reshape(m, 3), np.array(B_q).reshape(m, 4)
        self.axes = np.array(axes).reshape(m, 3)
        self.kinds = np.array(kinds)
        self.iq = np.array(iqs, int)
        self.static_t = np.array(st_t).reshape(-1, 3)
        self.static_q = np.array(st_q).reshape(-1, 4)
        self._check(model)

    def angles(self, q: np.ndarray) -> np.ndarray:
        """(n, m) joint coordinate of each moving edge: angle (rad) or displacement (m)."""
        th = q[:, self.iq]
        u = np.flatnonzero(self.kinds == "U")
        if len(u):
            th[:, u] = np.arctan2(q[:, self.iq[u] + 1], q[:, self.iq[u]])
        return th

    def compute(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (n, nq) -> translations (n, m, 3) and rotations (n, m, 4, xyzw with w >= 0)."""
        q = np.asarray(q, float).reshape(-1, self.robot.nq)
        th = self.angles(q)                                    # (n, m)
        rev = (self.kinds != "P")[None, :]
        ang = np.where(rev, th, 0.0)
        k = self.axes[None]                                    # (1, m, 3)
        s, c = np.sin(ang)[..., None], np.cos(ang)[..., None]
        qx = np.concatenate([k * np.sin(ang / 2)[..., None], np.cos(ang / 2)[..., None]], axis=-1)
        v = np.broadcast_to(self.B_t, th.shape + (3,))
        kv = np.cross(np.broadcast_to(k, v.shape), v)
        kd = np.sum(k * v, axis=-1, keepdims=True)
        rv = v * c + kv * s + k * kd * (1.0 - c)               # R_X t_B (Rodrigues)
        rv = rv + np.where(rev, 0.0, th)[..., None] * k        # prismatic displacement
        t = self.A_t[None] + np.einsum("mij,nmj->nmi", self.A_R, rv)
        quat = _quat_mul(_quat_mul(np.broadcast_to(self.A_q, qx.shape), qx),
                         np.broadcast_to(self.B_q, qx.shape))
        return t, _canon(quat)

    def _check(self, model: pin.Model) -> None:
        if not self.edges:
            return
        data = model.createData()
        rng = np.random.default_rng(0)
        body = {lk: model.getFrameId(lk, pin.FrameType.BODY) for e in self.edges for lk in e}
        qs = np.array([self.robot.random_q(rng) for _ in range(3)])
        t, quat = self.compute(qs)
        for i, q in enumerate(qs):
            pin.framesForwardKinematics(model, data, q)
            for e, (parent, child) in enumerate(self.edges):
                T = data.oMf[body[parent]].inverse() * data.oMf[body[child]]
                R = pin.Quaternion(quat[i, e, 3], *quat[i, e, :3]).toRotationMatrix()
                if not (np.allclose(T.translation, t[i, e], atol=1e-9) and np.allclose(T.rotation, R, atol=1e-9)):
                    raise ValueError(f"link transform {parent}->{child}: bulk kinematics disagree with Pinocchio")


def _canon(q: np.ndarray) -> np.ndarray:
    """Quaternions with w >= 0 (q and -q are the same rotation; this makes the log deterministic)."""
    return np.where(q[..., 3:4] < 0, -q, q)


# ------------------------------------------------------------------------------------ mcap records
def _fast_crc32():
    """zlib.crc32, or the kernel's carry-less-multiplication CRC-32 (the same values, ~3x faster than the
    distribution's zlib) where the kernel is built and the CPU has PCLMULQDQ."""
    try:
        from teleop.ik import kernel as kernel_mod
        if kernel_mod.available() and getattr(kernel_mod._kernel, "CRC32_CLMUL", False):
            return kernel_mod._kernel.crc32
    except ImportError:  # pragma: no cover - a broken install: the numpy path
        pass
    return zlib.crc32


crc32 = _fast_crc32()  # chunk checksums, here and in teleop.replay's reader


def _merge_copies(ops: list[list[int]]) -> list[list[int]]:
    """Adjacent COPY operations (kind 0) whose source and destination both continue: one operation."""
    out: list[list[int]] = []
    for o in ops:
        p = out[-1] if out else None
        if p is not None and o[0] == 0 and p[0] == 0 and p[1] + p[3] == o[1] and p[2] + p[3] == o[2]:
            p[3] += o[3]
        else:
            out.append(list(o))
    return out


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _str(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _bytes4(b: bytes) -> bytes:
    return struct.pack("<I", len(b)) + b


def _map_ss(d: dict[str, str]) -> bytes:
    body = b"".join(_str(k) + _str(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _header_rec(profile: str, library: str) -> bytes:
    return _rec(OP_HEADER, _str(profile) + _str(library))


def _schema_rec(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return _rec(OP_SCHEMA, struct.pack("<H", sid) + _str(name) + _str(encoding) + _bytes4(data))


def _channel_rec(cid: int, sid: int, topic: str, encoding: str, metadata: dict[str, str]) -> bytes:
    return _rec(OP_CHANNEL, struct.pack("<HH", cid, sid) + _str(topic) + _str(encoding) + _map_ss(metadata))


def _metadata_rec(name: str, data: dict[str, str]) -> bytes:
    return _rec(OP_METADATA, _str(name) + _map_ss(data))


def _message_index_rec(cid: int, log_times: np.ndarray, offsets: np.ndarray) -> bytes:
    entries = np.empty((len(log_times), 2), "<u8")
    entries[:, 0] = log_times
    entries[:, 1] = offsets
    body = entries.tobytes()
    return _rec(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(body)) + body)


def _message_rec(cid: int, seq: int, log_time: int, data: bytes) -> bytes:
    return _rec(OP_MESSAGE, struct.pack("<HIQQ", cid, seq, log_time, log_time) + data)


_HDR = np.dtype([("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                 ("pub", "<u8")])  # packed: 31 bytes
assert _HDR.itemsize == MSG_HEADER


def _meta_json(v) -> str:
    """Every metadata value is a JSON text (strings quoted), so a reader never has to guess a type."""
    return json.dumps(v, sort_keys=True, default=str)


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
        if self.compression == "zstd":
            self._compress = zstandard.ZstdCompressor(level=1).compress
        elif self.compression == "lz4":
            import lz4.frame
            self._compress = lz4.frame.compress
        elif self.compression == "":
            self._compress = None
        else:
            raise ValueError(f"McapSink: compression must be 'zstd', 'lz4' or None, not {compression!r}")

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
        names = self.robot.joint_names
        m = self.robot.model
        self._pos_iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)], int)
        self._pos_cont = np.array([k for k, j in enumerate(range(1, m.njoints)) if m.joints[j].nq == 2], int)
        if len(names) != nv:
            raise ValueError("McapSink: only one-degree-of-freedom joints are supported")

        self.codecs = {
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
        self._frame_setup()
        self._frames = self._frame_encoder(encoder)
        self._frame_buf: np.ndarray | None = None  # the compiled encoder's output, one chunk's (see _emit)
        self.encoder = "numpy" if self._frames is None else "compiled"

        # state
        self.path = Path(run_dir) / filename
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

        Path(run_dir).mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            self._start()
        except OSError as exc:
            os.close(self._fd)
            raise OSError(exc.errno, f"{self.path}: cannot write the MCAP log: {exc.strerror}") from exc

    # ------------------------------------------------------------------ setup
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
            for name in _HDR.names:
                fields["names"].append(f"{topic}:{name}")
                fields["formats"].append(_HDR[name])
                fields["offsets"].append(o + _HDR.fields[name][1])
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

    def _frame_encoder(self, which: str):
        """The compiled frame assembler (teleop.ik.kernel's FrameEncoder) running this sink's frame as a program:
        per slot a payload template (the codec's constant bytes) and copy operations from the row's fields
        (or, for /tf, from its transforms computed in numpy); None for the numpy encoder ("numpy", or "auto"
        without the kernel or with TELEOP_MCAP_NUMPY=1). Both write the same bytes (tests/test_mcap_frames.py)."""
        if which not in ("auto", "numpy", "compiled"):
            raise ValueError(f"McapSink: encoder must be 'auto', 'numpy' or 'compiled', not {which!r}")
        if which == "numpy":
            return None
        from teleop.ik import kernel as kernel_mod

        if which == "auto" and kernel_mod.mcap_numpy():
            return None
        if not kernel_mod.available() or not hasattr(kernel_mod._kernel, "FrameEncoder"):
            if which == "compiled":
                raise ValueError("McapSink: encoder='compiled' needs the C++ kernel (teleop.ik.kernel)")
            return None
        K = kernel_mod._kernel
        ops = {name: i for i, name in enumerate(K.FRAME_OPS)}
        rf = self.dtype.fields
        fe = K.FrameEncoder(self.dtype.itemsize, rf["stamp_ns"][1], rf["tick"][1], rf["has_target"][1],
                            rf["session"][1], rf["session"][0].itemsize, self.tf_every)
        pos_iq, cont = self._pos_iq, set(int(k) for k in self._pos_cont)
        m = len(self.links.edges)

        def program(codec: cdr.Codec, topic: str, nb: int | None = None) -> list[list[int]]:
            """The codec's fields as operations; every field must be accounted for."""
            out: list[list[int]] = []
            done: set[str] = set()

            def row(field: str, name: str, byte0: int = 0, nbytes: int | None = None) -> None:
                """COPY of the row field's bytes [byte0, byte0 + nbytes) to the codec field `name`."""
                fdt, off = codec.dtype.fields[name][:2]
                rdt, roff = rf[field][:2]
                nbytes = fdt.itemsize if nbytes is None else nbytes
                if fdt.base != rdt.base or nbytes != fdt.itemsize or byte0 + nbytes > rdt.itemsize:
                    raise ValueError(f"McapSink: {topic}.{name} ({fdt}) cannot be copied from the row's {field} ({rdt})")
                out.append([ops["copy"], roff + byte0, off, nbytes])
                done.add(name)

            def op(kind: str, src: int, name: str, n: int = 0, also: tuple = ()) -> None:
                out.append([ops[kind], src, codec.dtype.fields[name][1], n])
                done.update((name,) + also)

            names = codec.dtype.names
            for name in names:
                if name.endswith("sec") and not name.endswith("nanosec"):  # a stamp: sec, nanosec follow
                    pre = name[:-3]
                    if codec.dtype.fields[pre + "nanosec"][1] != codec.dtype.fields[name][1] + 4:
                        raise ValueError(f"McapSink: {topic}: {pre}nanosec does not follow {name}")
                    op("stamp", rf["stamp_ns"][1], name, also=(pre + "nanosec",))
            if topic == "/teleop/tick":
                for name in names:
                    if name in done:
                        continue
                    if name == "has_target":
                        op("nonzero", rf["has_target"][1], name)
                    else:
                        row({"goal_q": "goal_quat"}.get(name, name), name)
            elif topic in ("/joint_states", "/joint_command"):
                src = "q" if topic == "/joint_states" else "q_cmd"
                if "position" in names:
                    p_off = codec.dtype.fields["position"][1]
                    for k, iq in enumerate(pos_iq):
                        if k in cont:  # the angle, from the extra row (numpy's arctan2 is not libm's)
                            e = 8 * (len(cont) * (src == "q_cmd") + sorted(cont).index(k))
                            out.append([ops["extra"], e, p_off + 8 * k, 8])
                        else:
                            out.append([ops["copy"], rf[src][1] + 8 * int(iq), p_off + 8 * k, 8])
                    done.add("position")
                if "velocity" in names:
                    row("v_cmd", "velocity")
            elif topic in ("/ee_pose", "/reference_pose", "/target_pose"):
                pre = {"/ee_pose": "ee", "/reference_pose": "ref", "/target_pose": "target"}[topic]
                row(pre + "_p", "p")
                row(pre + "_quat", "q")
            elif topic == "/ik/error":
                row("err", "linear", 0, 24)
                row("err", "angular", 24, 24)
            elif topic == "/tf":
                for i in range(m):
                    op("side", 56 * i, f"{i}_t", 24)
                    op("side", 56 * i + 24, f"{i}_q", 32)
            elif topic == "/teleop/input":
                if nb:
                    op("session", 0, "session", nb)
                for name, field in (("seq", "seq"), ("recv_s", "recv_s"), ("recv_tick", "tick"),
                                    ("mode", "target_mode"), ("p", "target_p"), ("q", "target_quat")):
                    row(field, name)
                op("nonzero", rf["engaged"][1], "engaged")
            missing = set(names) - done
            if missing:
                raise ValueError(f"McapSink: {topic}: no source for {sorted(missing)}")
            return _merge_copies(out)

        whens = {name: i for i, name in enumerate(K.FRAME_WHEN)}  # always / target / tf
        when = {"/target_pose": whens["target"], "/teleop/input": whens["target"], "/tf": whens["tf"]}
        for topic, _, _ in self._slots:
            c = self.codecs[topic]
            if isinstance(c, cdr.InputCodec):
                variants = [(c._codec(nb).template.tobytes(), program(c._codec(nb), topic, nb))
                            for nb in range(c.max_session_bytes + 1)]
            else:
                variants = [(c.template.tobytes(), program(c, topic))]
            fe.add_slot(when.get(topic, whens["always"]), self._channel_ids[topic], isinstance(c, cdr.InputCodec), variants)
        return fe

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
        return {k: _meta_json(v) for k, v in d.items()}

    def _start(self) -> None:
        from teleop.record.fingerprint import fingerprint
        parts = [MAGIC, _header_rec("ros2", self._library)]
        self._offset = len(MAGIC) + len(parts[1])
        self._schema_recs, self._channel_recs = [], []
        for sname, sid in self._schema_ids.items():
            r = _schema_rec(sid, sname, "ros2msg", cdr.schema_text(sname).encode())
            self._schema_recs.append(r)
        for topic, sname in CHANNELS:
            r = _channel_rec(self._channel_ids[topic], self._schema_ids[sname], topic, "cdr", {})
            self._channel_recs.append(r)
        parts += self._schema_recs + self._channel_recs
        self._offset = sum(len(p) for p in parts)
        fp = self.meta.get("fingerprint") or fingerprint()
        for name, data in (("teleop", self._teleop_metadata()),
                           ("fingerprint", {k: _meta_json(v) for k, v in fp.items()})):
            r = _metadata_rec(name, data)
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
        footer. Idempotent. Raises (after closing the file) only on a new failure: an OSError while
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
            pre += _message_rec(self._channel_ids[topic], self._seq[topic], t0, payload)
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
        """rows -> (uncompressed chunk records, {topic: (log times, offsets + base)}, message count): the numpy
        encoder, every channel packed for the whole batch (the reference for the compiled one)."""
        n = len(rows)
        stamps = rows["stamp_ns"]
        ticks = rows["tick"]
        C = self.codecs
        dense = {
            "/teleop/tick": C["/teleop/tick"].pack(rows),
            "/joint_states": C["/joint_states"].pack(stamps, self._joint_positions(rows["q"])),
            "/joint_command": C["/joint_command"].pack(stamps, self._joint_positions(rows["q_cmd"]), rows["v_cmd"]),
            "/ee_pose": C["/ee_pose"].pack(stamps, rows["ee_p"], rows["ee_quat"]),
            "/reference_pose": C["/reference_pose"].pack(stamps, rows["ref_p"], rows["ref_quat"]),
            "/ik/error": C["/ik/error"].pack(stamps, rows["err"][:, :3], rows["err"][:, 3:]),
        }
        has_t = rows["has_target"] != 0
        is_tf = (ticks % self.tf_every) == 0
        sel_t, sel_tf = np.flatnonzero(has_t), np.flatnonzero(is_tf)
        tr = rows[sel_t]
        sparse = {"/target_pose": (sel_t, C["/target_pose"].pack(tr["stamp_ns"], tr["target_p"], tr["target_quat"]), None)}
        ibuf, iwidth = C["/teleop/input"].pack(tr)
        sparse["/teleop/input"] = (sel_t, ibuf, iwidth)
        if len(sel_tf):
            t, qr = self.links.compute(rows["q"][sel_tf])
            sparse["/tf"] = (sel_tf, C["/tf"].pack(stamps[sel_tf], t, qr), None)
        else:
            sparse["/tf"] = (sel_tf, np.zeros((0, C["/tf"].width), np.uint8), None)

        F = np.empty((n, self._frame_width), np.uint8)
        F[:] = self._frame_template
        H = F.view(self._frame_dtype).reshape(n)
        M = np.empty((n, self._frame_width), bool)
        M[:] = self._mask_template
        nslots = len(self._slots)
        reclen = np.zeros((n, nslots), np.int64)
        log = stamps.astype("<u8")
        for s, (topic, o, w) in enumerate(self._slots):
            p0 = o + MSG_HEADER
            H[f"{topic}:log"] = log
            H[f"{topic}:pub"] = log
            if topic in dense:
                F[:, p0:p0 + w] = dense[topic]
                H[f"{topic}:seq"] = (self._seq[topic] + np.arange(n)).astype(np.uint64) & 0xFFFFFFFF
                reclen[:, s] = MSG_HEADER + w
                self._seq[topic] += n
                continue
            sel, buf, widths = sparse[topic]
            if not len(sel):
                continue
            F[sel, p0:p0 + w] = buf
            seq = (self._seq[topic] + np.arange(len(sel))).astype(np.uint64) & 0xFFFFFFFF
            self._seq[topic] += len(sel)
            H[f"{topic}:seq"][sel] = seq
            if widths is None:
                M[sel, o:o + MSG_HEADER + w] = True
                reclen[sel, s] = MSG_HEADER + w
            else:
                H[f"{topic}:len"][sel] = MSG_HEADER - 9 + widths
                M[sel, o:o + MSG_HEADER + w] = np.arange(MSG_HEADER + w)[None, :] < (MSG_HEADER + widths)[:, None]
                reclen[sel, s] = MSG_HEADER + widths
        body = F[M]

        pre, out = self._once_records(stamps, base)
        flat = reclen.reshape(-1)
        starts = (np.cumsum(flat) - flat).reshape(n, nslots) + (len(pre) + base)
        nmsg = len(out)
        for s, (topic, o, w) in enumerate(self._slots):
            if topic in dense:
                out[topic] = (log, starts[:, s].astype(np.uint64))
                nmsg += n
            else:
                sel = sparse[topic][0]
                if len(sel):
                    out[topic] = (log[sel], starts[sel, s].astype(np.uint64))
                    nmsg += len(sel)
        return pre + body.tobytes(), out, nmsg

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
        comp = _str(self.compression)
        chunk_body_len = 8 + 8 + 8 + 4 + len(comp) + 8 + len(data)
        chunk_head = struct.pack("<BQQQQI", OP_CHUNK, chunk_body_len, t_start, t_end, usize, crc) + comp + \
            struct.pack("<Q", len(data))
        chunk_len = len(chunk_head) + len(data)
        chunk_start = self._offset
        idx_parts, idx_offsets = [], {}
        pos = chunk_start + chunk_len
        for topic, _ in CHANNELS:
            if topic in index:
                cid = self._channel_ids[topic]
                r = _message_index_rec(cid, *index[topic])
                idx_offsets[cid] = pos
                pos += len(r)
                idx_parts.append(r)
        idx_len = pos - chunk_start - chunk_len
        try:
            self._write_all(b"".join([chunk_head, data, *idx_parts]))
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
    def _write_all(self, b: bytes) -> None:
        mv = memoryview(b)
        while len(mv):
            k = os.write(self._fd, mv)
            mv = mv[k:]

    def _finish(self, stats: dict) -> None:
        rec = {"rows_written": self.rows_written, "rows_lost": self.rows_lost, "first_tick": self.first_tick,
               "last_tick": self.last_tick, "ticks_missing": self.ticks_missing, "chunks": self.chunks_written,
               "messages": self.messages_written, **{str(k): v for k, v in stats.items()}}
        rec = {k: _meta_json(v) for k, v in rec.items()}
        r = _metadata_rec("recorder", rec)
        self._metadata_index.append((self._offset, len(r), "recorder"))
        parts = [r, _rec(OP_DATA_END, struct.pack("<I", 0))]
        summary_start = self._offset + sum(len(p) for p in parts)
        groups: list[tuple[int, list[bytes]]] = [
            (OP_SCHEMA, self._schema_recs), (OP_CHANNEL, self._channel_recs)]
        stats_body = struct.pack("<QHIIIIQQ", self.messages_written, len(self._schema_ids),
                                 len(self._channel_ids), 0, len(self._metadata_index), self.chunks_written,
                                 self._t_start or 0, self._t_end)
        counts = b"".join(struct.pack("<HQ", cid, c) for cid, c in sorted(self._counts.items()))
        groups.append((OP_STATISTICS, [_rec(OP_STATISTICS, stats_body + struct.pack("<I", len(counts)) + counts)]))
        ci = []
        for (t0, t1, start, length, offs, idx_len, csize, usize) in self._chunk_indexes:
            offb = b"".join(struct.pack("<HQ", cid, o) for cid, o in offs.items())
            ci.append(_rec(OP_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, start, length) + struct.pack("<I", len(offb))
                           + offb + struct.pack("<Q", idx_len) + _str(self.compression)
                           + struct.pack("<QQ", csize, usize)))
        groups.append((OP_CHUNK_INDEX, ci))
        groups.append((OP_METADATA_INDEX, [_rec(OP_METADATA_INDEX, struct.pack("<QQ", o, ln) + _str(nm))
                                           for o, ln, nm in self._metadata_index]))
        summary, offsets = [], []
        pos = summary_start
        for op, recs in groups:
            if not recs:
                continue
            blob = b"".join(recs)
            offsets.append(_rec(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, pos, len(blob))))
            summary.append(blob)
            pos += len(blob)
        summary_offset_start = pos
        summary_data = b"".join(summary + offsets)
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary_data))
        parts += [summary_data, footer_head, struct.pack("<I", crc), MAGIC]
        self._write_all(b"".join(parts))
