"""Target stream format v1: one JSON object per UDP datagram (see docs/FORMATS.md).

`decode_datagram` checks one datagram on its own (size, syntax, types, finiteness, quaternion);
`SessionGate` applies the stateful session / sequence rules across datagrams, then the position bound
(which in relative mode is about the session's engage position). Both reject by raising `StreamReject`,
whose `reason` is one of `REJECT_REASONS`. Neither ever raises anything else, whatever the bytes.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import asdict, dataclass, field
from urllib.parse import urlsplit

import numpy as np

from teleop.errors import InputError, TeleopError
from teleop.target import Target

FORMAT_VERSION = 1
MAX_DATAGRAM_BYTES = 1024  # larger datagrams are rejected as "oversized" before parsing
MAX_SESSION_CHARS = 64  # UTF-8 bytes (the log keeps the id whole)
MAX_FRAME_CHARS = 64
MAX_SEQ = 2**63 - 1
QUAT_NORM_TOL = 1e-3  # |‖q‖ − 1| above this is "bad-quaternion"; within it q is normalised
MODES = ("absolute", "relative")
MAX_POSITION_M = 10.0  # the default of source.max_position_m (teleop.config): the bound on |p| (see SessionGate)
RELATIVE_FRAME_FACTOR = 1000.0  # relative mode: |p| itself (the sender's own coordinates) up to this x the bound

REJECT_REASONS = (
    "oversized",
    "malformed",
    "version",
    "non-finite",
    "bad-quaternion",
    "stale-seq",
    "duplicate",
    "wrong-session",
    "not-allowed",  # the sender's address is not in the source's allowlist (UdpSource(allow=...))
    "out-of-range",  # |p| (relative mode: |p - p at engage|) over the bound (SessionGate(max_position_m=...))
)

_REQUIRED = ("v", "session", "seq", "t", "mode", "engaged", "p", "q")
_ALLOWED = frozenset(_REQUIRED + ("frame",))


class StreamReject(TeleopError, ValueError):
    """A datagram the stream refuses; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass
class StreamCounters:
    """Datagram accounting of a stream source. Between calls to poll() it always holds that
    read == accepted + sum(rejected.values()) and accepted == returned + superseded.

    read: datagrams taken from the socket. accepted: passed every check. rejected: per reason.
    superseded: accepted but not returned because a newer one came in the same poll.
    returned: handed to the caller. flood: polls that stopped at max_per_poll (more may be queued).
    session_changes: times a new session id replaced the current one (sender restarts).
    kernel_drops: datagrams the kernel dropped on a full receive buffer (Linux; 0 if unknown).
    """

    read: int = 0
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REJECT_REASONS, 0))
    superseded: int = 0
    returned: int = 0
    flood: int = 0
    session_changes: int = 0
    kernel_drops: int = 0

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def consistent(self) -> bool:
        """True when both accounting identities hold."""
        return (self.read == self.accepted + self.rejected_total
                and self.accepted == self.returned + self.superseded)

    def as_dict(self) -> dict:
        return asdict(self)


def encode_target(session: str, seq: int, sender_time_s: float, position_m, quat_xyzw,
                  mode: str = "absolute", engaged: bool = True, frame: str = "world") -> bytes:
    """One v1 datagram (compact UTF-8 JSON). Raises InputError for anything decode would reject.

    position_m: [x, y, z] metres; quat_xyzw: unit quaternion (sent as given, not normalised).
    """
    p = [float(x) for x in np.asarray(position_m, dtype=np.float64).reshape(-1)]
    q = [float(x) for x in np.asarray(quat_xyzw, dtype=np.float64).reshape(-1)]
    if len(p) != 3 or len(q) != 4:
        raise InputError(f"position_m needs 3 values and quat_xyzw 4, got {len(p)} and {len(q)}")
    if not all(math.isfinite(x) for x in p + q) or not math.isfinite(sender_time_s):
        raise InputError(f"non-finite value in target: p={p} q={q} t={sender_time_s}")
    if abs(math.hypot(*q) - 1.0) > QUAT_NORM_TOL:
        raise InputError(f"quat_xyzw {q} is not unit norm (tolerance {QUAT_NORM_TOL})")
    if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= seq <= MAX_SEQ:
        raise InputError(f"seq must be an int in [0, 2**63-1], got {seq!r}")
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    _check_name("session", session, MAX_SESSION_CHARS, InputError)
    _check_name("frame", frame, MAX_FRAME_CHARS, InputError)
    obj = {"v": FORMAT_VERSION, "session": session, "seq": int(seq), "t": float(sender_time_s),
           "mode": mode, "engaged": bool(engaged), "p": p, "q": q}
    if frame != "world":
        obj["frame"] = frame
    data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8")
    if len(data) > MAX_DATAGRAM_BYTES:
        raise InputError(f"encoded datagram is {len(data)} bytes > {MAX_DATAGRAM_BYTES}")
    return data


def decode_datagram(data: bytes, receive_time_s: float,
                    max_bytes: int = MAX_DATAGRAM_BYTES) -> Target:
    """Parse and check one datagram (stateless). Raises StreamReject, and nothing else.

    Checks in order: oversized, malformed (UTF-8, JSON, object, keys, types), version,
    non-finite (t, p, q), bad-quaternion. A quaternion within QUAT_NORM_TOL is normalised.
    receive_time_s: local clock reading (seconds) stamped into the Target.
    """
    try:
        return _decode(data, receive_time_s, max_bytes)
    except StreamReject:
        raise
    except Exception as exc:  # never crash on input: anything unexpected is "malformed"
        raise StreamReject("malformed", f"{type(exc).__name__}: {exc}") from None


def _decode(data, receive_time_s, max_bytes) -> Target:
    if len(data) > max_bytes:
        raise StreamReject("oversized", f"{len(data)} bytes > {max_bytes}")
    try:
        obj = json.loads(bytes(data).decode("utf-8"), object_pairs_hook=_no_duplicate_keys)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise StreamReject("malformed", f"not UTF-8 JSON ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise StreamReject("malformed", f"top level is {type(obj).__name__}, not an object")
    v = obj.get("v")
    if type(v) is not int:
        raise StreamReject("malformed", f"'v' must be an integer, got {v!r}")
    if v != FORMAT_VERSION:
        raise StreamReject("version", f"version {v} (this reader speaks {FORMAT_VERSION})")
    missing = [k for k in _REQUIRED if k not in obj]
    if missing:
        raise StreamReject("malformed", f"missing {missing}")
    extra = obj.keys() - _ALLOWED
    if extra:
        raise StreamReject("malformed", f"unknown keys {sorted(extra)}")
    session = _check_name("session", obj["session"], MAX_SESSION_CHARS, _malformed)
    frame = _check_name("frame", obj.get("frame", "world"), MAX_FRAME_CHARS, _malformed)
    seq = obj["seq"]
    if type(seq) is not int or not 0 <= seq <= MAX_SEQ:
        raise StreamReject("malformed", f"'seq' must be an int in [0, 2**63-1], got {seq!r:.40}")
    mode = obj["mode"]
    if mode not in MODES:  # a non-string compares unequal
        raise StreamReject("malformed", f"'mode' must be one of {MODES}, got {mode!r:.40}")
    engaged = obj["engaged"]
    if type(engaged) is not bool:
        raise StreamReject("malformed", f"'engaged' must be true/false, got {engaged!r:.40}")
    t = _number("t", obj["t"])
    p = _vector("p", obj["p"], 3)
    q = _vector("q", obj["q"], 4)
    if not all(math.isfinite(x) for x in (t, *p, *q)):
        raise StreamReject("non-finite", "NaN or infinity in t/p/q")
    norm = math.hypot(*q)
    if not abs(norm - 1.0) <= QUAT_NORM_TOL:  # also catches norm == 0 and overflow to inf
        raise StreamReject("bad-quaternion", f"|q| = {norm:.6g}")
    position = np.array(p, dtype=np.float64)
    quat = np.array(q, dtype=np.float64) / norm
    position.flags.writeable = False
    quat.flags.writeable = False
    return Target(session=session, seq=seq, sender_time_s=t, receive_time_s=receive_time_s,
                  mode=mode, engaged=engaged, position_m=position, quat_xyzw=quat, frame=frame)


def _no_duplicate_keys(pairs):
    obj = dict(pairs)
    if len(obj) != len(pairs):
        raise ValueError("duplicate key")
    return obj


def _malformed(msg: str) -> StreamReject:
    return StreamReject("malformed", msg)


def _check_name(key, value, max_bytes, error):
    if not isinstance(value, str) or not value or len(value) > max_bytes or len(value.encode()) > max_bytes:
        raise error(f"'{key}' must be a string of 1..{max_bytes} UTF-8 bytes, got {value!r:.80}")
    return value


def _number(key, x) -> float:
    if type(x) is float:
        return x
    if type(x) is int:  # bool is excluded by the exact type test
        try:
            return float(x)
        except OverflowError:
            raise StreamReject("non-finite", f"'{key}' integer too large for a float") from None
    raise StreamReject("malformed", f"'{key}' must be a number, got {type(x).__name__}")


def _vector(key, xs, n) -> list[float]:
    if type(xs) is not list or len(xs) != n:
        raise StreamReject("malformed", f"'{key}' must be a list of {n} numbers")
    return [_number(key, x) for x in xs]


def admit_payload(data: bytes, receive_time_s: float, gate: "SessionGate", counters: StreamCounters,
                  newest: Target | None) -> Target | None:
    """One payload a source has read (already counted in counters.read): checked (decode_datagram), put
    through the session rule and the position bound (gate) and counted (accepted, or rejected by reason; a
    newer accepted one supersedes `newest`). Returns the newest accepted target so far: the new one, or
    `newest` unchanged. The one accounting path of every stream source (UdpSource, ZenohSource)."""
    try:
        target = decode_datagram(data, receive_time_s)
        if gate.admit(target):
            counters.session_changes += 1
    except StreamReject as rej:
        counters.rejected[rej.reason] += 1
        return newest
    counters.accepted += 1
    if newest is not None:  # the gate only admits newer targets: this one supersedes
        counters.superseded += 1
    return target


class SessionGate:
    """The stateful session and sequence rules (see docs/FORMATS.md, "Session rule"), then the position
    bound (docs/FORMATS.md, "Position bound").

    pinned=None: the first accepted datagram fixes the session; a datagram with a session id never
    seen before is a sender restart: it replaces the session and restarts the seq rule; a datagram
    with a session id that was already replaced is "wrong-session". pinned="id": only that session
    is accepted, any other is "wrong-session". Within the current session, seq must increase
    strictly: lower than the newest accepted is "stale-seq", equal is "duplicate".
    The `remember` most recent replaced ids are kept (older ones are forgotten).

    Position bound, on a datagram that passed the session rule, with B = max_position_m: absolute mode,
    |p| <= B. Relative mode, the offset from the session's engage position: |p - engage_p| <= B, where
    engage_p is the position of the relative datagram that engaged (the first engaged relative one of a
    session, or after a released one, or after absolute-mode ones: where the controller's clutch
    captures); that datagram itself, released ones and every other relative one are held to
    |p| <= RELATIVE_FRAME_FACTOR * B (the sender's own coordinates: anything reasonable). Beyond the bound:
    "out-of-range". A rejected datagram changes no state (session, newest seq, engage position).
    """

    def __init__(self, pinned: str | None = None, remember: int = 64, max_position_m: float = MAX_POSITION_M):
        if (isinstance(max_position_m, bool) or not isinstance(max_position_m, (int, float))
                or not 0 < max_position_m < math.inf):
            raise InputError(f"max_position_m must be a finite number > 0, got {max_position_m!r}")
        self.pinned = pinned
        self.max_position_m = float(max_position_m)
        self.session: str | None = pinned
        self.newest_seq: int | None = None
        self.engage_p: tuple[float, float, float] | None = None  # relative mode: p of the engaging datagram
        self._retired: deque[str] = deque(maxlen=remember)

    def admit(self, target: Target) -> bool:
        """Accept `target` or raise StreamReject. Returns True when it replaced the session."""
        sid = target.session
        if sid == self.session:
            newest = self.newest_seq
            if newest is not None:
                if target.seq < newest:
                    raise StreamReject("stale-seq", f"seq {target.seq} < newest {newest}")
                if target.seq == newest:
                    raise StreamReject("duplicate", f"seq {target.seq} already accepted")
            self.engage_p = self._in_range(target, self.engage_p)
            self.newest_seq = target.seq
            return False
        if self.pinned is not None:
            raise StreamReject("wrong-session", f"session {sid!r} is not the pinned one")
        if sid in self._retired:
            raise StreamReject("wrong-session", f"session {sid!r} was already replaced")
        self.engage_p = self._in_range(target, None)  # a new session engages afresh
        changed = self.session is not None
        if changed:
            self._retired.append(self.session)
        self.session, self.newest_seq = sid, target.seq
        return changed

    def _in_range(self, target: Target, engage_p):
        """Raise "out-of-range" unless target's position is within the bound; return the session's engage
        position after it (None outside an engaged relative stretch)."""
        x, y, z = (float(v) for v in target.position_m)
        bound = self.max_position_m
        r = math.hypot(x, y, z)
        if target.mode != "relative":
            if not r <= bound:
                raise StreamReject("out-of-range", f"|p| = {r:.6g} m > {bound:g} m")
            return None
        if not r <= RELATIVE_FRAME_FACTOR * bound:
            raise StreamReject("out-of-range", f"relative mode |p| = {r:.6g} m > {RELATIVE_FRAME_FACTOR * bound:g} m")
        if not target.engaged:
            return None
        if engage_p is None:
            return (x, y, z)  # this datagram engages
        d = math.hypot(x - engage_p[0], y - engage_p[1], z - engage_p[2])
        if not d <= bound:
            raise StreamReject("out-of-range", f"|p - p at engage| = {d:.6g} m > {bound:g} m")
        return engage_p


def parse_udp_url(url: str) -> tuple[str, int]:
    """'udp://HOST:PORT' → (host, port). IPv6 hosts in brackets: 'udp://[::1]:9000'."""
    try:
        parts = urlsplit(url)
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise InputError(f"bad UDP url {url!r}: {exc}") from None
    if parts.scheme != "udp" or not host or port is None or parts.path not in ("", "/"):
        raise InputError(f"expected udp://HOST:PORT, got {url!r}")
    return host, port
