"""Bulk ROS 2 CDR packing for the few fixed message types teleop logs, a whole batch per call.

ROS 2 serializes messages as classic CDR (XCDR1), little-endian: a 4-byte encapsulation header
``00 01 00 00``, then the fields in order, each primitive aligned to its own size (8 for float64/int64)
relative to the first byte AFTER the header; a string is a uint32 length (bytes + 1) then the UTF-8
bytes and a NUL; a sequence is a uint32 count then its elements. mcap-ros2-support's encoder
(``mcap_ros2._dynamic.serialize_dynamic``) writes exactly this, and the tests check our bytes against it.

For a message whose strings and sequence lengths are fixed for a channel (frame ids, joint names, link
names), every message has the same size and layout. A codec here computes that layout once as a numpy
structured dtype with explicit offsets plus a byte template holding the constant parts (lengths,
strings, padding); packing a batch is one template broadcast and one column assignment per field, so
the cost per message is a few strided copies, not a Python call. Every ``pack`` returns a C-contiguous
``(n, width)`` uint8 array, row i the CDR payload of message i (header included).

`teleop_msgs/msg/Tick` and `teleop_msgs/msg/Input` are ours (``TICK_MSG``, ``INPUT_MSG``); the
others are the standard ROS 2 definitions. ``schema_text(name)`` gives the ros2msg schema text of a
type with its dependencies appended the way rosbag2 and mcap-ros2-support write them (a line of 80 "="
then ``MSG: pkg/Name`` before each dependency, depth first in order of first use).
"""

from __future__ import annotations

import re

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR_LE, options 0
NS_PER_S = 1_000_000_000

TICK_MSG = """\
# teleop_msgs/msg/Tick: one per executed control tick (loop timing, IK statistics, status).
std_msgs/Header header      # stamp = the tick's deadline (ns since the Unix epoch); frame_id = the URDF root link
int64 tick                  # executed-tick index, 0, 1, 2, ... contiguous
int64 deadline_index        # the loop's deadline index (skips missed deadlines)
float64 deadline_s          # the deadline on the loop's monotonic clock, s
float64 lateness_s          # wake time - deadline, s
float64 compute_s           # compute time of the PREVIOUS tick, s
uint8 status                # teleop.control.controller.Status
uint8 ctl_mode              # 0 track, 1 hold, 2 halt
uint8 ref_kind              # 0 none, 1 interpolated, 2 extrapolated, 3 held
uint8 method                # index into teleop.ik.methods.METHODS
uint16 iterations           # IK steps taken this tick
bool has_target             # a target was accepted at this tick
float64 err_pos_m           # |p_goal - p_ee|, m
float64 err_rot_rad         # angle(R_ee^T R_goal), rad
geometry_msgs/Pose goal     # the controller's goal (after the clutch), root frame; NaN without a goal
"""

INPUT_MSG = """\
# teleop_msgs/msg/Input: one accepted operator target, logged at the tick that accepted it.
std_msgs/Header header      # stamp = that tick's deadline (ns since the Unix epoch); frame_id = the URDF root link
string session              # sender session id (UTF-8, at most 64 bytes)
int64 seq                   # its sequence number
float64 recv_s              # local receive time, monotonic s (the kernel's stamp for UDP)
int64 recv_tick             # the executed tick that accepted it
uint8 mode                  # 0 absolute, 1 relative (clutch)
bool engaged                # deadman / clutch
geometry_msgs/Pose pose     # as received: position m, quaternion xyzw
"""

MSGDEFS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/String": "string data\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/PoseStamped": "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist\n",
    "geometry_msgs/Transform": "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/TransformStamped": ("std_msgs/Header header\nstring child_frame_id\n"
                                       "geometry_msgs/Transform transform\n"),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                               "float64[] velocity\nfloat64[] effort\n"),
    "teleop_msgs/Tick": TICK_MSG,
    "teleop_msgs/Input": INPUT_MSG,
}

_SEPARATOR = "=" * 80
_FIELD_TYPE = re.compile(r"^\s*([A-Za-z_][\w]*/[A-Za-z_]\w*)(\[\d*\])?\s+\w+", re.MULTILINE)


def _short(name: str) -> str:
    """'sensor_msgs/msg/JointState' -> 'sensor_msgs/JointState'."""
    parts = name.split("/")
    return f"{parts[0]}/{parts[-1]}"


def _deps(short: str, seen: list[str]) -> None:
    for m in _FIELD_TYPE.finditer(MSGDEFS[short]):
        dep = m.group(1)
        if dep not in seen:
            seen.append(dep)
            _deps(dep, seen)


def schema_text(name: str) -> str:
    """The ros2msg schema text of `name` ("pkg/msg/Name" or "pkg/Name") with its dependencies."""
    short = _short(name)
    deps: list[str] = []
    _deps(short, deps)
    parts = [MSGDEFS[short].rstrip("\n")]
    for d in deps:
        parts.append(f"{_SEPARATOR}\nMSG: {d}\n{MSGDEFS[d].rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


# ----------------------------------------------------------------------------------------- layout
class Layout:
    """A fixed CDR layout under construction: named fields at aligned offsets, constants in a template.

    Offsets count from the start of the payload (the encapsulation header is bytes 0..3); alignment is
    relative to byte 4, as CDR wants.
    """

    def __init__(self):
        self.pos = 0                       # relative to the byte after the encapsulation header
        self.names: list[str] = []
        self.formats: list = []
        self.offsets: list[int] = []
        self.consts: list[tuple[int, bytes]] = [(0, ENCAPSULATION)]

    def align(self, n: int) -> None:
        self.pos += (-self.pos) % n

    def field(self, name: str, fmt: str, shape: tuple[int, ...] = ()) -> None:
        dt = np.dtype(fmt)
        self.align(dt.itemsize)
        self.names.append(name)
        self.formats.append((dt, shape) if shape else dt)
        self.offsets.append(4 + self.pos)
        self.pos += dt.itemsize * int(np.prod(shape, dtype=np.int64))

    def const(self, fmt: str, value) -> None:
        dt = np.dtype(fmt)
        self.align(dt.itemsize)
        self.consts.append((4 + self.pos, np.array(value, dt).tobytes()))
        self.pos += dt.itemsize

    def string(self, s: str | bytes) -> None:
        """A constant string."""
        b = s.encode() if isinstance(s, str) else s
        self.const("<u4", len(b) + 1)
        self.consts.append((4 + self.pos, b + b"\0"))
        self.pos += len(b) + 1

    def string_field(self, name: str, nbytes: int) -> None:
        """A variable string of exactly `nbytes` bytes (the length and the NUL are constants)."""
        self.const("<u4", nbytes + 1)
        if nbytes:
            self.names.append(name)
            self.formats.append(np.dtype(f"S{nbytes}"))
            self.offsets.append(4 + self.pos)
        self.pos += nbytes + 1  # the NUL stays 0 from the template

    def f64_seq(self, name: str, k: int) -> None:
        self.const("<u4", k)
        if k:
            self.field(name, "<f8", (k,))

    def header(self, frame_id: str, prefix: str = "") -> None:
        self.field(prefix + "sec", "<i4")
        self.field(prefix + "nanosec", "<u4")
        self.string(frame_id)

    def vec3(self, name: str) -> None:
        self.field(name, "<f8", (3,))

    def quat(self, name: str) -> None:
        self.field(name, "<f8", (4,))

    @property
    def width(self) -> int:
        return 4 + self.pos

    def build(self) -> tuple[np.dtype, np.ndarray]:
        dtype = np.dtype({"names": self.names, "formats": self.formats, "offsets": self.offsets,
                          "itemsize": self.width})
        template = np.zeros(self.width, np.uint8)
        for off, b in self.consts:
            template[off:off + len(b)] = np.frombuffer(b, np.uint8)
        return dtype, template


def split_stamp(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ns since the epoch -> (sec int32, nanosec uint32), nanosec in [0, 1e9) as builtin_interfaces wants."""
    stamp_ns = np.asarray(stamp_ns, np.int64)
    sec, ns = np.divmod(stamp_ns, NS_PER_S)
    return sec.astype(np.int32), ns.astype(np.uint32)


class Codec:
    """A fixed-layout message type: `dtype` (structured, explicit offsets) and its constant `template`."""

    schema_name: str

    def __init__(self, layout: Layout):
        self.dtype, self.template = layout.build()
        self.width = layout.width

    @property
    def schema(self) -> str:
        return schema_text(self.schema_name)

    def new(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(buf (n, width) uint8 filled with the template, the same memory as n structured records)."""
        buf = np.empty((n, self.width), np.uint8)
        buf[:] = self.template
        return buf, buf.view(self.dtype).reshape(n)

    def decode(self, data: bytes | np.ndarray) -> np.ndarray:
        """Payloads of this exact layout back to structured records (a view, no copy)."""
        return np.frombuffer(data, self.dtype)

    def _stamp(self, rec: np.ndarray, stamp_ns, prefix: str = "") -> None:
        sec, ns = split_stamp(stamp_ns)
        rec[prefix + "sec"] = sec
        rec[prefix + "nanosec"] = ns


# ----------------------------------------------------------------------------------------- codecs
class JointStateCodec(Codec):
    """sensor_msgs/msg/JointState with fixed joint names; position always, velocity optional (k or 0)."""

    schema_name = "sensor_msgs/msg/JointState"

    def __init__(self, names: list[str], frame_id: str = "", with_velocity: bool = False):
        lay = Layout()
        lay.header(frame_id)
        lay.const("<u4", len(names))
        for nm in names:
            lay.string(nm)
        k = len(names)
        lay.f64_seq("position", k)
        lay.f64_seq("velocity", k if with_velocity else 0)
        lay.f64_seq("effort", 0)
        super().__init__(lay)
        self.names, self.k, self.with_velocity, self.frame_id = list(names), k, with_velocity, frame_id

    def pack(self, stamp_ns, position, velocity=None) -> np.ndarray:
        buf, rec = self.new(len(stamp_ns))
        self._stamp(rec, stamp_ns)
        if self.k:
            rec["position"] = position
            if self.with_velocity:
                rec["velocity"] = velocity
        return buf


class PoseStampedCodec(Codec):
    """geometry_msgs/msg/PoseStamped in a fixed frame."""

    schema_name = "geometry_msgs/msg/PoseStamped"

    def __init__(self, frame_id: str):
        lay = Layout()
        lay.header(frame_id)
        lay.vec3("p")
        lay.quat("q")
        super().__init__(lay)
        self.frame_id = frame_id

    def pack(self, stamp_ns, p, quat_xyzw) -> np.ndarray:
        buf, rec = self.new(len(stamp_ns))
        self._stamp(rec, stamp_ns)
        rec["p"] = p
        rec["q"] = quat_xyzw
        return buf


class TwistStampedCodec(Codec):
    """geometry_msgs/msg/TwistStamped in a fixed frame."""

    schema_name = "geometry_msgs/msg/TwistStamped"

    def __init__(self, frame_id: str):
        lay = Layout()
        lay.header(frame_id)
        lay.vec3("linear")
        lay.vec3("angular")
        super().__init__(lay)
        self.frame_id = frame_id

    def pack(self, stamp_ns, linear, angular) -> np.ndarray:
        buf, rec = self.new(len(stamp_ns))
        self._stamp(rec, stamp_ns)
        rec["linear"] = linear
        rec["angular"] = angular
        return buf


class TFMessageCodec(Codec):
    """tf2_msgs/msg/TFMessage with a fixed list of (parent frame, child frame) transforms, one stamp."""

    schema_name = "tf2_msgs/msg/TFMessage"

    def __init__(self, edges: list[tuple[str, str]]):
        lay = Layout()
        lay.const("<u4", len(edges))
        for i, (parent, child) in enumerate(edges):
            lay.header(parent, prefix=f"{i}_")
            lay.string(child)
            lay.vec3(f"{i}_t")
            lay.quat(f"{i}_q")
        super().__init__(lay)
        self.edges = list(edges)

    def pack(self, stamp_ns, translation, rotation_xyzw) -> np.ndarray:
        """translation (n, m, 3), rotation (n, m, 4) for the m edges."""
        buf, rec = self.new(len(stamp_ns))
        sec, ns = split_stamp(stamp_ns)
        for i in range(len(self.edges)):
            rec[f"{i}_sec"] = sec
            rec[f"{i}_nanosec"] = ns
            rec[f"{i}_t"] = translation[:, i]
            rec[f"{i}_q"] = rotation_xyzw[:, i]
        return buf


class TickCodec(Codec):
    """teleop_msgs/msg/Tick (TICK_MSG)."""

    schema_name = "teleop_msgs/msg/Tick"

    def __init__(self, frame_id: str):
        lay = Layout()
        lay.header(frame_id)
        for name, fmt in (("tick", "<i8"), ("deadline_index", "<i8"), ("deadline_s", "<f8"),
                          ("lateness_s", "<f8"), ("compute_s", "<f8"), ("status", "u1"),
                          ("ctl_mode", "u1"), ("ref_kind", "u1"), ("method", "u1"),
                          ("iterations", "<u2"), ("has_target", "u1"), ("err_pos_m", "<f8"),
                          ("err_rot_rad", "<f8")):
            lay.field(name, fmt)
        lay.vec3("goal_p")
        lay.quat("goal_q")
        super().__init__(lay)
        self.frame_id = frame_id

    def pack(self, rows: np.ndarray) -> np.ndarray:
        """From teleop.schema rows directly."""
        buf, rec = self.new(len(rows))
        self._stamp(rec, rows["stamp_ns"])
        for name in ("tick", "deadline_index", "deadline_s", "lateness_s", "compute_s", "status",
                     "ctl_mode", "ref_kind", "method", "iterations", "err_pos_m", "err_rot_rad"):
            rec[name] = rows[name]
        rec["has_target"] = rows["has_target"] != 0
        rec["goal_p"] = rows["goal_p"]
        rec["goal_q"] = rows["goal_quat"]
        return buf


class InputCodec:
    """teleop_msgs/msg/Input (INPUT_MSG). The session string makes the size vary: one fixed layout per
    session length, and `pack` returns (buf (n, max width), lengths (n,))."""

    schema_name = "teleop_msgs/msg/Input"

    def __init__(self, frame_id: str, max_session_bytes: int = 64):
        self.frame_id = frame_id
        self.max_session_bytes = max_session_bytes
        self._codecs: dict[int, Codec] = {}
        self.max_width = self._codec(max_session_bytes).width

    @property
    def schema(self) -> str:
        return schema_text(self.schema_name)

    def _codec(self, nbytes: int) -> Codec:
        c = self._codecs.get(nbytes)
        if c is None:
            lay = Layout()
            lay.header(self.frame_id)
            lay.string_field("session", nbytes)
            lay.field("seq", "<i8")
            lay.field("recv_s", "<f8")
            lay.field("recv_tick", "<i8")
            lay.field("mode", "u1")
            lay.field("engaged", "u1")
            lay.vec3("p")
            lay.quat("q")
            c = self._codecs[nbytes] = Codec(lay)
        return c

    def width(self, nbytes: int) -> int:
        return self._codec(nbytes).width

    def pack(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """From teleop.schema rows (those with a target)."""
        n = len(rows)
        sessions = sanitize_sessions(rows["session"])
        lens = np.char.str_len(sessions).astype(np.int64) if n else np.zeros(0, np.int64)
        out = np.zeros((n, self.max_width), np.uint8)
        widths = np.empty(n, np.int64)
        for nb in np.unique(lens):
            sel = np.flatnonzero(lens == nb)
            c = self._codec(int(nb))
            buf, rec = c.new(len(sel))
            r = rows[sel]
            c._stamp(rec, r["stamp_ns"])
            if nb:
                rec["session"] = sessions[sel]
            rec["seq"] = r["seq"]
            rec["recv_s"] = r["recv_s"]
            rec["recv_tick"] = r["tick"]
            rec["mode"] = r["target_mode"]
            rec["engaged"] = r["engaged"] != 0
            rec["p"] = r["target_p"]
            rec["q"] = r["target_quat"]
            out[sel, :c.width] = buf
            widths[sel] = c.width
        return out, widths


def sanitize_sessions(sessions: np.ndarray) -> np.ndarray:
    """Session ids (S64, truncated to 64 bytes by the recorder) as valid UTF-8: a multi-byte character
    cut by the truncation is dropped, so every decoder can read the string. Usually a no-op."""
    sessions = np.asarray(sessions)
    uniq = np.unique(sessions)
    fixed = {}
    for s in uniq:
        b = bytes(s)
        try:
            b.decode("utf-8")
        except UnicodeDecodeError:
            fixed[b] = b.decode("utf-8", "ignore").encode("utf-8")
    if not fixed:
        return sessions
    out = sessions.copy()
    for b, good in fixed.items():
        out[sessions == b] = good
    return out


def pack_string(text: str) -> bytes:
    """std_msgs/msg/String, one message."""
    b = text.encode("utf-8")
    return ENCAPSULATION + np.array(len(b) + 1, "<u4").tobytes() + b + b"\0"


STRING_SCHEMA_NAME = "std_msgs/msg/String"
