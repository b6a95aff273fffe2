"""Reliability (issue 6), end to end and in process. Every assertion is a count or a state read back from
the run's own summary and its recorded MCAP log (teleop.replay.load_log), never a timing.

1. A live `teleop run` fed 10 000 hostile datagrams interleaved with a slow valid line: exit 0, exact
   accounting (against a mirror of the stream rules), every accepted input is one of the valid targets,
   the reference never leaves the segment of the valid poses.
2. Stream faults in relative mode (duplicates, reordering, loss bursts, sender clock jumps, a re-engage
   after a halt, a sender restart, a flood at 100 x the loop rate): limits and the hold / halt / resume
   rules re-derived and checked on every recorded tick.
3. Bad targets (far outside the workspace, singular, 180 degree flips): no NaN, limits on every tick, the
   task error non-increasing while an unreachable target is held.
4. An exception inside a method's step: the arm brakes within the acceleration limit and stays halted,
   the traceback is kept (ControllerState.fault) and printed once by the runner.
Two defects these tests found in relative mode (a restart or a halt made the goal jump) are fixed; their
tests are at the end (see docs/RELIABILITY.md).

`make soak` runs the long variants: TELEOP_SOAK_S (seconds of hostile stream, default off) and
TELEOP_SOAK_FLOOD_S (seconds of flood, default off).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from conftest import NO_RT, NO_RT_SET
from helpers import TELEOP, free_udp_port, wait_first_tick
from teleop.control.controller import HALT, HOLD, TRACK, Controller, ControllerParams, Status
from teleop.control.pipeline import Pipeline
from teleop.control.safety import ee_speed_excess
from teleop.ik.methods import METHODS, Method, step_dls
from teleop.pose import pq_from_se3
from teleop.record.log import load_log
from teleop.robot import Robot
from teleop.sim import SimulatedArm
from teleop.target import Target
from teleop.stream import REJECT_REASONS, SessionGate, StreamReject, decode_datagram, encode_target

ROOT = Path(__file__).resolve().parents[2]
SOAK_S = float(os.environ.get("TELEOP_SOAK_S", "0") or 0)
SOAK_FLOOD_S = float(os.environ.get("TELEOP_SOAK_FLOOD_S", "0") or 0)
MODE_CODE = {TRACK: 0, HOLD: 1, HALT: 2}
CODE_MODE = {v: k for k, v in MODE_CODE.items()}
REL_TOL = 1e-9


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot.from_urdf(ROOT / "configs" / "robots" / "arm7.urdf", "ee")


# ============================================================================ process and socket helpers

def _start_run(port: int, duration: float, out: Path, *extra: str) -> subprocess.Popen:
    """`teleop run` on udp://127.0.0.1:port, recording MCAP only; returns once its first tick ran."""
    proc = subprocess.Popen(TELEOP + ["run", "--source", f"udp://127.0.0.1:{port}", "--duration", str(duration),
                                      "--json", "--out", str(out), "--set", "record.rerun=false", *NO_RT, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_first_tick(proc)
    if _udp_queue(port) is None:  # the sender paces itself on /proc/net/udp (Linux)
        proc.kill()
        proc.communicate()
        pytest.skip("needs Linux's /proc/net/udp to pace the sender")
    return proc


def _finish(proc: subprocess.Popen, timeout: float = 300) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


def _udp_queue(port: int) -> tuple[int, int] | None:
    """(receive-queue bytes, kernel drops) of the UDP socket bound to 127.0.0.1:port (Linux), or None."""
    key = f"0100007F:{port:04X}"
    try:
        with open("/proc/net/udp") as f:
            for line in f:
                cols = line.split()
                if len(cols) >= 13 and cols[1] == key:
                    return int(cols[4].split(":")[1], 16), int(cols[12])
    except OSError:
        return None
    return None


class Tx:
    """One UDP socket to the run. With pace=True it never overflows the receiver's buffer: after about
    64 KiB of datagrams it waits until the receive queue (read from /proc/net/udp) is below 192 KiB (the
    run asks for 256 KiB, which Linux doubles), so no datagram is lost and the receiver sees the exact send
    order; the test then asserts kernel_drops == 0."""

    def __init__(self, port: int, pace: bool = True):
        self.port, self.pace = port, pace
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sent = 0
        self._since = 0
        self.waits = 0

    def send(self, data: bytes) -> None:
        if self.pace:
            self._since += len(data) + 2048  # roughly the kernel's per-datagram accounting
            if self._since > 64 * 1024:
                self.throttle(192 * 1024)
        self.sock.sendto(data, self.addr)
        self.sent += 1

    def throttle(self, limit: int) -> None:
        deadline = time.monotonic() + 30.0
        while True:
            q = _udp_queue(self.port)
            if q is None or q[0] < limit:
                break
            if time.monotonic() > deadline:
                raise AssertionError("the run stopped draining its socket")
            self.waits += 1
            time.sleep(0.0005)
        self._since = 0

    def drained(self, timeout: float = 10.0) -> bool:
        """True once the run has read every queued datagram (and its socket is still open)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            q = _udp_queue(self.port)
            if q is None:
                return False
            if q[0] == 0:
                return True
            time.sleep(0.002)
        return False

    def close(self) -> None:
        self.sock.close()


def _sleep_until(t: float) -> None:
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)


# ============================================================================ checks on the recorded log
def _limits(robot: Robot, cfg):
    dt = 1.0 / cfg.loop.rate_hz
    v_max = robot.velocity_limit * cfg.safety.velocity_scale
    dv_max = robot.acceleration_limit * cfg.safety.acceleration_scale * dt
    return dt, v_max, dv_max


def check_every_tick(log, robot: Robot) -> dict:
    """Limits and finiteness on every recorded tick; returns the violation counts (all must be 0)."""
    cfg = log.config
    dt, v_max, dv_max = _limits(robot, cfg)
    assert log.finalized and log.contiguous and log.ticks > 0
    for name in ("q", "q_cmd", "v_cmd", "ee_p", "ee_quat", "err"):
        a = getattr(log, name)
        assert np.all(np.isfinite(a)), f"non-finite {name} at ticks {np.where(~np.isfinite(a).all(axis=1))[0][:5]}"
    V = log.v_cmd
    V_prev = np.vstack([np.zeros((1, robot.nv)), V[:-1]])  # the controller starts at rest
    iq = robot.limit_q_idx
    lo, hi = robot.lower[iq], robot.upper[iq]
    q_meas_v = np.diff(log.q, axis=0) / dt
    out = {
        "ticks": log.ticks,
        "velocity": int(np.sum(np.any(np.abs(V) > v_max * (1 + REL_TOL), axis=1))),
        "acceleration": int(np.sum(np.any(np.abs(V - V_prev) > dv_max * (1 + REL_TOL), axis=1))),
        "position": int(np.sum(np.any((log.q_cmd[:, iq] < lo - 1e-9) | (log.q_cmd[:, iq] > hi + 1e-9), axis=1))),
        "measured_velocity": int(np.sum(np.any(np.abs(q_meas_v) > v_max * (1 + 1e-6), axis=1))),
    }
    # the end-effector speed J(q) v of every command at its tick's measured q: within the limits, except where the
    # previous command was already over them at this q (then the excess must shrink); those are counted
    lin, ang = cfg.safety.max_ee_speed_mps, cfg.safety.max_ee_angular_speed_radps
    ee_over = ee_not_shrinking = 0
    for i in range(log.ticks):
        J = robot.fk_jacobian(log.q[i])[1]
        ex = ee_speed_excess(J @ V[i], lin, ang)
        if ex > 1.0 + REL_TOL:
            ee_over += 1
            ee_not_shrinking += not ex < ee_speed_excess(J @ V_prev[i], lin, ang)
    out["ee_speed_over"], out["ee_speed_not_shrinking"] = ee_over, ee_not_shrinking
    assert out["velocity"] == out["acceleration"] == out["position"] == out["measured_velocity"] == 0, out
    assert ee_not_shrinking == 0 and ee_over <= log.ticks // 1000, out
    return out


def _angle(qa: np.ndarray, qb: np.ndarray) -> float:
    d = min(1.0, abs(float(np.dot(qa, qb))) / (np.linalg.norm(qa) * np.linalg.norm(qb)))
    return 2.0 * math.acos(d)


def expected_modes(log) -> tuple[np.ndarray, np.ndarray]:
    """The controller's mode on every tick re-derived from the recorded inputs, receive times and poses,
    by the rules of the loop issue, starting halted: TRACK while a fresh (engaged, younger than
    hold_after_s) target exists; HOLD when none is fresh; HALT once the newest is older than halt_after_s;
    from HALT, resume only on a fresh target within resume_distance_m / resume_angle_rad of the ee
    (absolute mode) or on (re-)engaging in relative mode (the previous input was released, of another
    session, or absent). Returns (expected mode codes, mask of the ticks where the rule is decided
    unambiguously, i.e. not within 1e-9 of a threshold). Uses the recorded previous mode, so one
    disagreement does not cascade."""
    s = log.config.safety
    n = log.ticks
    exp = np.full(n, -1, np.int64)
    sure = np.ones(n, bool)
    newest = None
    prev = MODE_CODE[HALT]
    for i in range(n):
        tg = log.inputs.get(int(log.tick[i]))
        before = newest
        if tg is not None:
            newest = tg
        t = float(log.deadline_s[i])
        age = math.inf if newest is None else t - newest.receive_time_s
        fresh = newest is not None and newest.engaged and age <= s.hold_after_s
        if min(abs(age - s.hold_after_s), abs(age - s.halt_after_s)) < 1e-9:
            sure[i] = False
        if prev == MODE_CODE[HALT]:
            if not fresh:
                e = HALT
            elif newest.mode == "relative":
                engage = before is None or not before.engaged or before.session != newest.session
                e = TRACK if engage else HALT
            else:
                dp = float(np.linalg.norm(log.ref_p[i] - log.ee_p[i]))
                dr = _angle(log.ref_quat[i], log.ee_quat[i])
                if abs(dp - s.resume_distance_m) < 1e-9 or abs(dr - s.resume_angle_rad) < 1e-6:
                    sure[i] = False
                e = TRACK if dp <= s.resume_distance_m and dr <= s.resume_angle_rad else HALT
        elif age > s.halt_after_s:
            e = HALT
        elif not fresh:
            e = HOLD
        else:
            e = TRACK
        exp[i] = MODE_CODE[e]
        prev = int(log.ctl_mode[i])
    return exp, sure


def check_modes(log) -> dict:
    exp, sure = expected_modes(log)
    bad = np.where(sure & (exp != log.ctl_mode))[0]
    assert bad.size == 0, [(int(i), CODE_MODE[int(exp[i])], CODE_MODE[int(log.ctl_mode[i])]) for i in bad[:10]]
    m = log.ctl_mode
    trans = {"hold": int(np.sum((m[1:] == 1) & (m[:-1] != 1))), "halt": int(np.sum((m[1:] == 2) & (m[:-1] != 2))),
             "resume": int(np.sum((m[1:] == 0) & (m[:-1] != 0)) + (m[0] == 0))}
    return {"mode_mismatches": 0, "undecided_ticks": int((~sure).sum()), "transitions": trans}


def check_accounting(src: dict, sent: int) -> None:
    assert src["read"] + src["kernel_drops"] == sent, (src, sent)
    assert src["read"] == src["accepted"] + sum(src["rejected"].values()), src
    assert src["accepted"] == src["returned"] + src["superseded"], src


def _figures(name: str, **kw) -> None:
    print(f"\nRELIABILITY {name}: " + json.dumps(kw, default=str))


# ============================================================================ 1. hostile datagrams
BIG_SEQ = 10**12  # hostile datagrams that get as far as the seq rule carry seqs far above the valid ones


def _raw(obj: dict, **raw: str) -> bytes:
    """JSON of obj with the given keys' values replaced by raw JSON text (NaN, 1e999, nesting, ...)."""
    o = dict(obj)
    for k in raw:
        o[k] = f"@@{k}@@"
    text = json.dumps(o, separators=(",", ":"))
    for k, v in raw.items():
        text = text.replace(json.dumps(f"@@{k}@@"), v)
    return text.encode()


def hostile_datagram(rng: np.random.Generator, i: int, t: float, newest_valid: bytes, newest_seq: int,
                     far_p, far_q) -> tuple[str, bytes, str]:
    """(kind, datagram, the reason it must be rejected for). Every one would move the arm far away if it
    were accepted (far_p / far_q, session "good", a fresh seq)."""
    base = {"v": 1, "session": "good", "seq": BIG_SEQ + i, "t": t, "mode": "absolute", "engaged": True,
            "p": list(far_p), "q": list(far_q)}
    dumps = lambda o: json.dumps(o, separators=(",", ":")).encode()  # noqa: E731
    pick = lambda xs: xs[int(rng.integers(len(xs)))]  # noqa: E731
    kind = pick(("random", "truncated", "huge", "non-finite", "types", "quaternion", "oversized", "nested",
                 "version", "session", "duplicate", "stale"))
    if kind == "random":
        data = rng.bytes(int(rng.integers(0, 1400)))
        return kind, data, "oversized" if len(data) > 1024 else "malformed"
    if kind == "truncated":
        d = dumps(base)
        return kind, d[:int(rng.integers(0, len(d)))], "malformed"
    if kind == "huge":
        key, text, reason = pick((("p", "[1e999,0,0]", "non-finite"), ("t", "-1e999", "non-finite"),
                                  ("p", "[1" + "0" * 400 + ",0,0]", "non-finite"), ("t", "1" + "0" * 400, "non-finite"),
                                  ("seq", str(2**64), "malformed"), ("seq", "1" + "0" * 30, "malformed"),
                                  ("q", "[1e300,0,0,0]", "bad-quaternion"),
                                  ("q", "[1e200,1e200,1e200,1e200]", "bad-quaternion"),
                                  ("q", "[1e-300,0,0,1e-300]", "bad-quaternion"),
                                  ("p", "[1e160,0,0]", "out-of-range"), ("p", "[0,-7,7.5]", "out-of-range")))
        return kind, _raw(base, **{key: text}), reason
    if kind == "non-finite":
        key, text = pick((("p", "[NaN,0,0]"), ("p", "[0,-Infinity,0]"), ("q", "[0,0,0,Infinity]"),
                          ("q", "[NaN,NaN,NaN,NaN]"), ("t", "NaN"), ("t", "-Infinity")))
        return kind, _raw(base, **{key: text}), "non-finite"
    if kind == "types":
        which = int(rng.integers(26))
        if which < 20:
            key, text = (("p", '"abc"'), ("p", "[0,0]"), ("q", "[0,0,0,1,0]"), ("seq", "1.5"), ("seq", '"7"'),
                         ("seq", "true"), ("seq", "-1"), ("engaged", "1"), ("engaged", '"true"'), ("mode", '"abs"'),
                         ("mode", "3"), ("session", "5"), ("session", '""'), ("session", json.dumps("x" * 65)),
                         ("p", "[true,0,0]"), ("q", "null"), ("p", '{"x":1}'), ("frame", "5"), ("t", '"now"'),
                         ("t", "[1]"))[which]
            return kind, _raw(base, **{key: text}), "malformed"
        extra = (b"[1,2,3]", b'"good"', b"null", b"42",
                 dumps({k: v for k, v in base.items() if k != "seq"}),
                 dumps(base)[:-1] + b',"evil":1}')
        if which - 20 < len(extra):
            return kind, extra[which - 20], "malformed"
        return kind, b'{"v":1,' + dumps(base)[1:], "malformed"  # a duplicated key
    if kind == "quaternion":
        q = pick(([0, 0, 0, 0], [0, 0, 0, 2], [0, 0, 0, 0.99], [1, 1, 1, 1], [0, 0, 0, -1.01], [0.5, 0.5, 0.5, 0.4]))
        return kind, dumps(base | {"q": q}), "bad-quaternion"
    if kind == "oversized":
        d = dumps(base)
        size = 60000 if rng.random() < 0.02 else int(rng.integers(1025, 8000))
        return kind, d[:-1] + b" " * (size - len(d)) + b"}", "oversized"
    if kind == "nested":
        which = int(rng.integers(5))
        if which == 0:
            return kind, b"[" * 1024, "malformed"
        if which == 1:
            return kind, b"[" * 500 + b"]" * 500, "malformed"
        if which == 2:
            return kind, b'{"a":' * 150 + b"1" + b"}" * 150, "malformed"
        if which == 3:
            return kind, _raw(base, p="[" * 300 + "0" + "]" * 300), "malformed"
        return kind, b"[" * 5000 + b"]" * 5000, "oversized"
    if kind == "version":
        v = pick((0, 2, 3, -1, 99, 2**31, "1.0", '"1"', "true", "null"))
        if isinstance(v, int):
            return kind, dumps(base | {"v": v}), "version"
        return kind, _raw(base, v=v), "malformed"
    if kind == "session":
        return kind, dumps(base | {"session": pick(("evil", "GOOD", "good ", "goo", "g" * 64))}), "wrong-session"
    if kind == "duplicate":
        return kind, newest_valid, "duplicate"
    return kind, dumps(base | {"seq": int(rng.integers(0, newest_seq))}), "stale-seq"


def test_hostile_stream_never_changes_the_reference(tmp_path, robot):
    """10 000 hostile datagrams (twelve kinds) interleaved with a slow valid line near the initial ee pose
    (absolute mode, session pinned to "good"), against a live `teleop run`."""
    seconds = SOAK_S or 2.0
    n_valid = int(seconds * 200)                       # a valid target every 5 ms
    per_valid = 25 if not SOAK_S else 25
    port = free_udp_port()
    out = tmp_path / "run"
    proc = _start_run(port, seconds + 2.5, out, "--set", "source.session=good")
    q0 = robot.middle()
    p0, quat0 = pq_from_se3(robot.fk(q0))
    axis, length = np.array([1.0, 0.0, 0.0]), 0.03
    far_p = (p0 + [0.4, 0.3, -0.2]).tolist()
    far_q = pq_from_se3(robot.fk(q0) * pin.SE3(pin.exp3(np.array([0.0, 0.0, 2.5])), np.zeros(3)))[1].tolist()
    rng = np.random.default_rng(6)
    mirror = SessionGate(pinned="good")
    expected = dict.fromkeys(REJECT_REASONS, 0)
    kinds: dict[str, int] = {}
    valid: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    tx = Tx(port)
    n_hostile = 0
    try:
        start = time.monotonic()
        newest, newest_seq = b"", 0
        for k in range(n_valid):
            _sleep_until(start + 0.005 * k)
            # a triangle wave along the segment p0 .. p0 + length * axis (one sweep in the short run)
            ph = (k / max(n_valid - 1, 1)) if not SOAK_S else (k % 800) / 400.0
            s = ph if ph <= 1.0 else 2.0 - ph
            seq = 5000 + k
            p = p0 + s * length * axis
            newest = encode_target("good", seq, time.monotonic(), p, quat0)
            decoded = decode_datagram(newest, 0.0)
            mirror.admit(decoded)                   # raises if the mirror would reject a valid target
            valid[seq] = (decoded.position_m.copy(), decoded.quat_xyzw.copy())
            newest_seq = seq
            tx.send(newest)
            for _ in range(per_valid):
                kind, data, reason = hostile_datagram(rng, n_hostile, time.monotonic(), newest, newest_seq,
                                                      far_p, far_q)
                try:
                    mirror.admit(decode_datagram(data, 0.0))
                    got = "accepted"
                except StreamReject as rej:
                    got = rej.reason
                assert got == reason, (kind, data[:200], got, reason)
                expected[reason] += 1
                kinds[kind] = kinds.get(kind, 0) + 1
                tx.send(data)
                n_hostile += 1
        assert tx.drained(), "the run ended (or stalled) before it had read every datagram"
        sent = tx.sent
    finally:
        tx.close()
    s = _finish(proc)
    src = s["source"]
    assert n_hostile == n_valid * per_valid and (SOAK_S or n_hostile == 10_000)
    check_accounting(src, sent)
    assert src["kernel_drops"] == 0 and src["read"] == sent
    assert src["rejected"] == expected, (src["rejected"], expected)
    assert src["accepted"] == n_valid and src["session_changes"] == 0
    assert s["faults"] == 0
    rec = s["record"]
    assert rec["rows"] == rec["written"] == s["ticks"] and rec["drops"] == 0 and rec["lost"] == 0

    log = load_log(out)
    limits = check_every_tick(log, robot)
    modes = check_modes(log)
    # every input that reached the controller is one of the valid targets, bit for bit
    assert len(log.inputs) == src["returned"]
    for tk, tg in log.inputs.items():
        assert tg.session == "good" and tg.seq in valid, (tk, tg.session, tg.seq)
        p, q = valid[tg.seq]
        assert np.array_equal(tg.position_m, p) and np.allclose(tg.quat_xyzw, q, rtol=0, atol=1e-12)
    # every valid target was applied (handed to the controller) or counted as superseded
    assert len({tg.seq for tg in log.inputs.values()}) + src["superseded"] == n_valid
    # the reference never left the segment of the valid poses (nor turned), and never jumped
    has_ref = log.ref_kind != 0
    first = int(np.argmax(has_ref))
    assert has_ref[first:].all()
    rp, rq = log.ref_p[first:], log.ref_quat[first:]
    assert np.all(np.isfinite(rp)) and np.all(np.isfinite(rq))
    d = rp - p0
    along = d @ axis
    off = np.linalg.norm(d - np.outer(along, axis), axis=1)
    # past the newest target the shaping may extrapolate (a late target), by at most max_extrapolation_m
    overshoot = log.config.shaping.max_extrapolation_m + 1e-9
    assert off.max() <= 1e-9, off.max()
    assert along.min() >= -overshoot and along.max() <= length + overshoot, (along.min(), along.max())
    assert max(_angle(q, quat0) for q in rq[:: max(1, len(rq) // 5000)]) <= 1e-6
    assert np.abs(np.abs(rq @ quat0) - 1.0).max() <= 1e-9
    # per loop deadline (a missed deadline is skipped, so one executed tick may span several)
    step = (np.linalg.norm(np.diff(rp, axis=0), axis=1) / np.diff(log.deadline_index[first:])).max()
    assert step <= 1e-3, step                          # the line moves 7.5e-5 m per 5 ms target
    gp = log.goal_p[np.isfinite(log.goal_p).all(axis=1)]
    g_along = (gp - p0) @ axis
    assert g_along.min() >= -overshoot and g_along.max() <= length + overshoot
    _figures("hostile", sent=sent, valid=n_valid, hostile=n_hostile, kinds=kinds, read=src["read"],
             accepted=src["accepted"], rejected={k: v for k, v in src["rejected"].items() if v},
             returned=src["returned"], superseded=src["superseded"], kernel_drops=src["kernel_drops"],
             flood=src["flood"], sender_waits=tx.waits, ticks=s["ticks"], missed=s["missed_deadlines"],
             limit_violations=limits, modes=modes, ref_off_line_max_m=float(off.max()),
             ref_along=[float(along.min()), float(along.max())], ref_step_max_m=float(step),
             record_lost=rec["lost"], record_drops=rec["drops"])


# ============================================================================ 2. stream faults
def _phase(tg: Target) -> str:
    s, k = tg.session, tg.seq
    if s == "faults-1":
        return "P1" if k < 1000 else "P3" if k < 2000 else "P5"
    return "P6" if k < 1000 else "P7" if k < 200_000 else "P8"


def test_stream_faults_checked_on_every_tick(tmp_path, robot):
    """Relative mode (clutch), 100 Hz, one run:
    P1 0.6 s with duplicates and adjacent reorderings; P2 a 0.3 s loss burst (hold, no halt);
    P3 0.6 s with the sender's clock jumping +1000 s then -1000 s; P4 a 0.8 s loss burst (hold, then halt);
    P5 the operator moved 5 cm meanwhile: released, then re-engaged (resume by re-capture, no lurch);
    P6 a sender restart (new session id, device elsewhere); P7 a flood at 100 x the loop rate for 1 s;
    P8 0.5 s of normal stream; then silence to the end (hold, halt)."""
    port = free_udp_port()
    out = tmp_path / "run"
    rate, flood_n = 100.0, 100_000
    op0, op_shift = np.array([5.0, -3.0, 2.0]), np.array([0.05, 0.0, 0.0])
    op1 = np.array([-4.0, 1.0, 0.0])
    quat_id = np.array([0.0, 0.0, 0.0, 1.0])
    quat1 = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    # the flood's datagrams, prepared before the run starts (a template with the seq spliced in)
    tmpl = encode_target("faults-2", 987654321, 0.0, op1 + [0.005, 0, 0], quat1, mode="relative")
    head, tail = tmpl.split(b"987654321")
    flood = [head + str(1000 + j).encode() + tail for j in range(flood_n)]
    proc = _start_run(port, 6.5, out)
    tx = Tx(port)
    n_dup = n_swap = 0
    p3_seqs = []
    try:
        T0 = time.monotonic()

        def send(session, seq, t_s, p, quat, engaged=True, t_field=None):
            _sleep_until(T0 + t_s)
            tx.send(encode_target(session, seq, t_s if t_field is None else t_field, p, quat, mode="relative",
                                  engaged=engaged))

        def op_at(t_s):
            return op0 + [0.0, 0.01 * t_s, 0.0]

        # P1: duplicates (the newest sent twice) and adjacent swaps (the older of the pair arrives stale)
        order = []
        i = 0
        while i < 60:
            if i % 11 == 5 and i + 1 < 60:
                order += [(i + 1, False), (i, False)]
                n_swap += 1
                i += 2
                continue
            order.append((i, i % 7 == 3))
            i += 1
        for i, dup in order:
            t_s = i / rate
            data = encode_target("faults-1", i, t_s, op_at(t_s), quat_id, mode="relative")
            _sleep_until(T0 + t_s)
            tx.send(data)
            if dup:
                tx.send(data)
                n_dup += 1
        # P2: nothing for 0.3 s. P3: the sender's clock jumps by +1000 s, then by -1000 s
        for i in range(60):
            t_s = 0.9 + i / rate
            p3_seqs.append(1000 + i)
            send("faults-1", 1000 + i, t_s, op_at(t_s), quat_id, t_field=t_s + (1000.0 if i < 30 else -1000.0))
        # P4: nothing for 0.8 s; the operator's device moved 5 cm meanwhile. P5: released, then re-engaged
        for i in range(50):
            t_s = 2.3 + i / rate
            send("faults-1", 2000 + i, t_s, op_at(t_s) + op_shift, quat_id, engaged=i >= 10)
        # P6: the sender restarts: a new session id, its device somewhere else entirely
        for i in range(50):
            t_s = 2.8 + i / rate
            send("faults-2", i, t_s, op1 + [0.01 * (t_s - 2.8), 0, 0], quat1)
        drops_before_flood = (_udp_queue(port) or (0, -1))[1]
        # P7: a flood at 100 x the loop rate for 1 s (no pacing: the kernel may drop, and counts it)
        tx.pace = False
        t_flood = time.monotonic()
        for j, data in enumerate(flood):
            if j % 100 == 0:
                _sleep_until(t_flood + j / flood_n)
            tx.send(data)
        flood_s = time.monotonic() - t_flood
        tx.pace = True
        t8 = time.monotonic() - T0 + 0.01
        # P8: a normal stream again (also carries the kernel's drop counter to the run)
        for i in range(50):
            t_s = t8 + i / rate
            send("faults-2", 200_000 + i, t_s, op1 + [0.005, 0, 0], quat1)
        assert tx.drained(), "the run ended before it had read every datagram"
        sent = tx.sent
    finally:
        tx.close()
    s = _finish(proc)
    src = s["source"]
    check_accounting(src, sent)
    rej = {k: v for k, v in src["rejected"].items() if v}
    assert rej == {"duplicate": n_dup, "stale-seq": n_swap}, rej
    assert src["session_changes"] == 1 and drops_before_flood == 0
    assert src["flood"] > 0 and src["read"] <= 64 * s["ticks"]        # bounded per-tick drain
    assert s["faults"] == 0 and s["record"]["lost"] == 0 and s["record"]["drops"] == 0

    log = load_log(out)
    limits = check_every_tick(log, robot)
    modes = check_modes(log)
    m = log.ctl_mode
    ticks = sorted(log.inputs)
    ph = {}
    for tk in ticks:
        ph.setdefault(_phase(log.inputs[tk]), []).append(tk)
    # P1 -> P3: a 0.3 s burst holds and never halts; P3 is tracked throughout
    gap = m[ph["P1"][-1] + 1:ph["P3"][0]]
    assert (gap == 1).sum() > 0 and (gap == 2).sum() == 0
    assert np.all(m[ph["P3"][0]:ph["P3"][-1] + 1] == 0)
    # sender clock jumps change nothing: no P3 datagram was rejected (the only rejections are the P1
    # duplicates and swaps, and the kernel dropped nothing before the flood), each was stamped with the
    # local receive time
    assert {log.inputs[tk].seq for tk in ph["P3"]} <= set(p3_seqs)
    for tk in ph["P3"]:
        assert abs(log.deadline_s[tk] - log.inputs[tk].receive_time_s) < 1.0
    # P3 -> P5: a 0.8 s burst holds, then halts
    gap = m[ph["P3"][-1] + 1:ph["P5"][0]]
    assert (gap == 1).sum() > 0 and (gap == 2).sum() > 0 and gap[-1] == 2
    # P5: halted while released; re-engaging resumes by re-capturing the clutch at the ee: no lurch
    p5 = ph["P5"]
    engaged = [tk for tk in p5 if log.inputs[tk].engaged]
    assert np.all(m[p5[0]:engaged[0]] == 2)
    ne = engaged[0]
    assert m[ne] == 0
    assert np.linalg.norm(log.goal_p[ne] - log.ee_p[ne]) <= 1e-12
    assert _angle(log.goal_quat[ne], log.ee_quat[ne]) <= 1e-6
    end5 = ph["P6"][0]
    # from there the goal moves exactly by the operator's motion since re-engaging
    dg = log.goal_p[ne:end5] - log.goal_p[ne]
    dr = log.ref_p[ne:end5] - log.ref_p[ne]
    assert np.abs(dg - dr).max() <= 1e-9
    moved = np.linalg.norm(log.ee_p[ne:end5] - log.ee_p[ne], axis=1).max()
    assert moved <= 0.006, moved                       # 0.5 s at 1 cm/s, not the 5 cm the device moved
    # P6: the restarted sender is accepted (its targets reach the controller)
    assert len(ph["P6"]) > 0 and all(log.inputs[tk].session == "faults-2" for tk in ph["P6"])
    ns = ph["P6"][0]
    restart_goal_jump = float(np.linalg.norm(log.goal_p[ns:ph["P7"][0]] - log.ee_p[ns], axis=1).max())
    # P7: the flood is tracked (fresh targets on every tick) within every limit
    assert np.all(m[ph["P7"][0]:ph["P8"][-1] + 1] == 0)
    # after the last target: hold, then halt, to the end
    tail_m = m[ph["P8"][-1] + 1:]
    assert (tail_m == 1).sum() > 0 and tail_m[-1] == 2
    _figures("stream-faults", sent=sent, read=src["read"], accepted=src["accepted"], rejected=rej,
             returned=src["returned"], superseded=src["superseded"], flood_polls=src["flood"],
             kernel_drops=src["kernel_drops"], session_changes=src["session_changes"], flood_sent=flood_n,
             flood_seconds=round(flood_s, 3), ticks=s["ticks"], missed=s["missed_deadlines"],
             limit_violations=limits, modes=modes, events=s["events"], re_engage_ee_moved_m=float(moved),
             restart_goal_jump_m=restart_goal_jump, status_counts=s["status_counts"])


# ============================================================================ 3. bad targets
def test_bad_targets_over_udp(tmp_path, robot):
    """Absolute mode at 100 Hz: near the arm (resume), then held far outside the workspace (2.5 m), 50 ms of
    absurd but finite positions (|p| ~ 1e160 m and 10.5 m: out-of-range, dropped), a singular pose (the arm
    stretched), a 180 degree flip and back, then far away and flipped at once."""
    q0 = robot.middle()
    T0 = robot.fk(q0)
    p0, quat0 = pq_from_se3(T0)
    q_str = np.zeros(robot.nq)
    q_str[3] = robot.upper[3]                              # elbow as straight as its limits allow
    ps, quats = pq_from_se3(robot.fk(robot.clamp(q_str)))
    flip = pq_from_se3(T0 * pin.SE3(pin.exp3(np.array([math.pi, 0.0, 0.0])), np.zeros(3)))[1]
    absurd = [np.array([1e160, -1e160, 1e160]), np.array([0.0, 10.5, 0.0])] * 3  # beyond source.max_position_m
    phases = [("near", p0, quat0, 0.3), ("far", p0 + [2.5, 0.0, 0.0], quat0, 1.0), ("absurd", absurd, quat0, 0.05),
              ("singular", ps, quats, 0.6), ("flip", p0, flip, 0.6), ("flip-back", p0, quat0, 0.6),
              ("far-flipped", p0 + [0.0, 0.0, 3.0], flip, 1.0)]
    port = free_udp_port()
    out = tmp_path / "run"
    proc = _start_run(port, sum(ph[3] for ph in phases) + 0.8, out)
    tx = Tx(port)
    seq_phase = {}
    try:
        T_start = time.monotonic()
        t_s, seq = 0.0, 0
        for name, p, q, dur in phases:
            for i in range(int(round(dur * 100))):
                _sleep_until(T_start + t_s)
                tx.send(encode_target("bad", seq, t_s, p[i] if name == "absurd" else p, q))
                seq_phase[seq] = name
                seq += 1
                t_s += 0.01
        assert tx.drained()
        sent = tx.sent
    finally:
        tx.close()
    s = _finish(proc)
    src = s["source"]
    check_accounting(src, sent)
    n_absurd = sum(1 for name in seq_phase.values() if name == "absurd")
    assert n_absurd == 5 and src["rejected"] == dict.fromkeys(REJECT_REASONS, 0) | {"out-of-range": n_absurd}
    assert src["accepted"] == sent - n_absurd and src["kernel_drops"] == 0 and s["faults"] == 0
    log = load_log(out)
    assert all(seq_phase[tg.seq] != "absurd" for tg in log.inputs.values())
    limits = check_every_tick(log, robot)
    modes = check_modes(log)
    # no NaN anywhere once a target (and a goal) exists
    first_in = min(log.inputs)
    for name in ("ref_p", "ref_quat", "goal_p", "goal_quat"):
        assert np.all(np.isfinite(getattr(log, name)[first_in:])), name
    assert np.all(np.isfinite(log.err_pos_m[first_in:])) and np.all(np.isfinite(log.err_rot_rad[first_in:]))
    # the targets were really hostile: the safety layer acted
    sc = s["status_counts"]
    assert sc.get("velocity-clamped", 0) > 0 and sc.get("singular-slowdown", 0) + sc.get("singular-halt", 0) > 0
    # while a constant unreachable target is held, once the reference has reached it and the arm has
    # settled (the ticks the acceleration limit needs to take out the velocity the arm had then), the task
    # error |e| never increases: smooth motion toward a local minimiser
    ticks = np.array(sorted(log.inputs))
    names = np.array([seq_phase[log.inputs[int(t)].seq] for t in ticks])
    enorm = np.linalg.norm(log.err, axis=1)
    mono = {}
    _, _, dv_max = _limits(robot, log.config)
    for name in ("far", "far-flipped"):
        sel = ticks[names == name]
        target_p, target_quat = log.inputs[int(sel[0])].position_m, log.inputs[int(sel[0])].quat_xyzw
        stop = int(sel[-1]) + 1 if name == "far" else log.ticks
        stop = min(stop, int(ticks[names == "singular"][0]) if name == "far" else stop)
        # reached: the reference's position AND orientation (far-flipped also turns by 180 degrees, which the
        # shaping may still be slewing when the position has arrived: a moving goal may raise the error)
        reached = [n for n in range(int(sel[0]), stop) if np.linalg.norm(log.ref_p[n] - target_p) <= 1e-9
                   and min(np.linalg.norm(log.ref_quat[n] - target_quat),
                           np.linalg.norm(log.ref_quat[n] + target_quat)) <= 1e-9]
        # settled: the acceleration limit has had the time to take out the motion the arm had before
        v0 = np.abs(log.v_cmd[reached[0]])
        a = reached[0] + int(np.ceil(np.max(v0 / dv_max))) + 1
        # the transient's last rise can come a few ticks later than that estimate (the velocity still turning
        # at the limit when the reference arrived: seen once every few runs on a loaded machine): start at the
        # error's peak within the next 50 ms, then it must never rise again
        a += int(np.argmax(enorm[a:a + 50]))
        seg = enorm[a:int(sel[-1]) + 1]
        rises = np.diff(seg) > REL_TOL * seg[1:] + 1e-12
        assert not rises.any(), (name, np.where(rises)[0][:5] + a, seg[np.where(rises)[0][:5]])
        assert np.all(log.ctl_mode[a:int(sel[-1]) + 1] == 0)
        mono[name] = {"settle_ticks": a - reached[0], "ticks_checked": int(seg.size),
                      "error_start": float(seg[0]), "error_end": float(seg[-1]),
                      "v_end": float(np.abs(log.v_cmd[int(sel[-1])]).max())}
    _figures("bad-targets", sent=sent, accepted=src["accepted"], ticks=s["ticks"], missed=s["missed_deadlines"],
             limit_violations=limits, modes=modes, status_counts=sc, monotone=mono)


# ============================================================================ 4. an exception in a method's step
DT = 0.001


class InjectedFault(RuntimeError):
    pass


@pytest.fixture
def raising_method(monkeypatch):
    """register(after, once=False) -> (name, calls): a method in teleop.ik.methods.METHODS that takes dls
    steps and raises InjectedFault from its step after `after` calls (on every later call, or only once).
    monkeypatch removes it (and its record index) after the test."""
    from teleop.record import rows

    def register(after: int, once: bool = False, name: str = "test-raises"):
        calls = {"n": 0}

        def step_raising(J, e, state, d_posture=None):
            calls["n"] += 1
            if calls["n"] > after and (not once or calls["n"] == after + 1):
                raise InjectedFault(f"injected fault in a method's step (call {calls['n']})")
            return step_dls(J, e, state, d_posture)

        monkeypatch.setitem(METHODS, name, Method(name, step_raising, frozenset({"square", "tall", "wide"}), 1.0,
                                                  100, "dls that raises after N calls (tests only)"))
        monkeypatch.setitem(rows._METHOD, name, len(rows._METHOD))  # the record's method index
        return name, calls

    return register


def _circle(robot, q0, clock):
    from teleop.sources.scripted import ScriptedSource, make_trajectory

    p0, quat0 = pq_from_se3(robot.fk(q0))
    probe = make_trajectory("circle", radius=0.1, period_s=4.0, quat_xyzw=tuple(quat0))
    tr = make_trajectory("circle", radius=0.1, period_s=4.0, centre=tuple(p0 - probe.offset(0.0)),
                         quat_xyzw=tuple(quat0))
    return ScriptedSource(tr, rate_hz=60.0, jitter_s=0.0, clock=clock, seed=0)


@pytest.mark.parametrize("once", [False, True], ids=["keeps-raising", "raises-once"])
def test_exception_in_a_step_halts_the_arm_within_limits(robot, raising_method, once):
    """Pipeline + SimulatedArm in simulated time, tracking a 60 Hz circle; the method raises from its 800th
    step on (or only at its 800th step)."""
    name, calls = raising_method(after=799, once=once)
    q0 = robot.middle()
    ctl = Controller(robot, ControllerParams(dt=DT, method=name))
    pipe = Pipeline(ctl, SimulatedArm(robot, q0, DT))
    now = {"t": 0.0}
    src = _circle(robot, q0, lambda: now["t"])
    n = 2500
    V = np.zeros((n, robot.nv))
    Q = np.zeros((n, robot.nq))
    modes, status, faults = [], [], []
    for k in range(n):
        now["t"] = k * DT
        _, _, st = pipe.step(src.poll(), k * DT)
        V[k], Q[k] = pipe.state.v, pipe.q
        modes.append(pipe.state.mode)
        status.append(st)
        faults.append(pipe.state.faults)
    faults = np.array(faults)
    kf = int(np.argmax(faults > 0))
    assert faults[kf - 1] == 0 and faults[kf] == 1 and calls["n"] >= 800
    # the traceback is kept, whole, never swallowed
    tb = pipe.state.fault
    assert tb.startswith("Traceback (most recent call last)") and "InjectedFault: injected fault" in tb
    assert "step_raising" in tb and "controller.py" in tb
    # the arm was moving when the fault hit, and halts at once
    assert modes[kf] == HALT and status[kf] == Status.HALTED
    assert np.abs(V[kf - 1]).max() > 1e-2
    # it brakes within the acceleration limit on every tick, monotonically, to rest
    _, v_max, dv_max = _limits(robot, type("C", (), {"loop": type("L", (), {"rate_hz": 1 / DT}),
                                                      "safety": ControllerParams()})())
    V_prev = np.vstack([np.zeros((1, robot.nv)), V[:-1]])
    assert np.all(np.abs(V - V_prev) <= dv_max * (1 + REL_TOL))
    assert np.all(np.abs(V) <= v_max * (1 + REL_TOL))
    at_rest = [k for k in range(kf, n) if np.all(V[k] == 0.0)]
    n_stop = at_rest[0]                                    # the first tick at rest
    assert n_stop <= kf + int(np.ceil(np.max(np.abs(V[kf - 1]) / dv_max)))  # as fast as the limit allows
    speed = np.abs(V[kf - 1:n_stop + 1]).max(axis=1)
    assert np.all(np.diff(speed) < 0.0)                    # every tick of the brake slows the arm down
    assert all(md == HALT for md in modes[kf:n_stop + 1])  # no resume before the arm is at rest
    if not once:
        # it stays halted and at rest to the end (each resume attempt raises again and halts again)
        assert all(md == HALT for md in modes[kf:])
        # halted, or (a fresh target too far from the halted arm) rejected-input
        assert set(status[kf:]) <= {Status.HALTED, Status.REJECTED_INPUT}, set(status[kf:])
        assert np.all(V[n_stop:] == 0.0) and np.all(Q[n_stop + 1:] == Q[n_stop + 1])
        assert faults[-1] >= 1 and pipe.state.fault == tb  # the first traceback is the one kept
    else:
        # one fault: halted, then resumed by the usual rule (a fresh target near the ee), tracking again
        assert faults[-1] == 1
        resumed = [k for k in range(n_stop, n) if modes[k] == TRACK]
        assert resumed and resumed[0] > n_stop and modes[-1] == TRACK


def test_runner_prints_a_fault_traceback_once(raising_method, capsys):
    """runner.run in process (scripted source, ~0.5 s, no recording) with the raising method selected."""
    from teleop.config import load
    from teleop.runner import format_summary, run

    name, calls = raising_method(after=100)
    cfg = load(None, ["run.duration_s=0.5", "record.mcap=false", "record.rerun=false", "source.jitter_s=0", NO_RT_SET])
    # ik.method is checked against the methods known when teleop.config was imported: select the test
    # method on the validated config
    cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, method=name))
    summary = run(cfg, out_dir=None, install_signals=False)
    err = capsys.readouterr().err
    assert calls["n"] > 100
    assert err.count("Traceback (most recent call last)") == 1 and err.count("controller fault at tick") == 1
    assert "InjectedFault: injected fault in a method's step (call 101)" in err
    assert summary["faults"] >= 1 and summary["fault_tick"] is not None
    assert summary["fault"].startswith("Traceback") and "call 101" in summary["fault"]
    assert summary["status_counts"].get("halted", 0) > 0 and summary["events"]["halt"] >= 1
    assert "controller faults:" in format_summary(summary)
    _figures("fault", faults=summary["faults"], fault_tick=summary["fault_tick"], ticks=summary["ticks"],
             status_counts=summary["status_counts"])


# ============================================================================ relative mode: restarts and halts (defects found here, fixed)
def _rel(seq, t, p, quat=(0.0, 0.0, 0.0, 1.0), session="s", engaged=True):
    return Target(session, seq, t - 0.0004, t - 0.0004, "relative", engaged, np.asarray(p, float),
                  np.asarray(quat, float))


def test_relative_restart_recaptures_without_lurch(robot):
    q0 = robot.middle()
    pipe = Pipeline(Controller(robot, ControllerParams(dt=DT)), SimulatedArm(robot, q0, DT))
    k = 0
    for i in range(300):
        pipe.step(_rel(i, k * DT, [5.0, -3.0, 2.0]) if i % 10 == 0 else None, k * DT)
        k += 1
    ee = robot.fk(pipe.q).translation.copy()
    worst = 0.0
    for i in range(300):
        pipe.step(_rel(i, k * DT, [-4.0, 1.0, 0.0], session="s2") if i % 10 == 0 else None, k * DT)
        k += 1
        worst = max(worst, float(np.linalg.norm(pipe.state.goal.translation - ee)))
    assert worst <= 1e-3, f"the goal moved {worst:.3f} m from the arm after the restart"


def test_relative_halt_resumes_only_on_re_engage(robot):
    q0 = robot.middle()
    pipe = Pipeline(Controller(robot, ControllerParams(dt=DT)), SimulatedArm(robot, q0, DT))
    op0 = np.array([5.0, -3.0, 2.0])
    k = 0
    for i in range(300):
        pipe.step(_rel(i, k * DT, op0) if i % 10 == 0 else None, k * DT)
        k += 1
    for _ in range(800):                                   # a loss burst past halt_after
        pipe.step(None, k * DT)
        k += 1
    assert pipe.state.mode == HALT
    ee = robot.fk(pipe.q).translation.copy()
    for i in range(500):                                    # the device moved 10 cm meanwhile, still engaged
        pipe.step(_rel(1000 + i, k * DT, op0 + [0.1, 0, 0]) if i % 10 == 0 else None, k * DT)
        k += 1
    moved = float(np.linalg.norm(robot.fk(pipe.q).translation - ee))
    assert pipe.state.mode == HALT or moved <= 1e-3, f"resumed without re-engage and moved {moved:.3f} m"


# ============================================================================ soak (make soak)
@pytest.mark.skipif(not SOAK_FLOOD_S, reason="long flood: set TELEOP_SOAK_FLOOD_S (make soak)")
def test_soak_long_flood(tmp_path, robot):
    """A flood at 100 x the loop rate for TELEOP_SOAK_FLOOD_S seconds, a valid target near the arm
    (relative mode, device still) in every datagram; then a normal stream. Accounting exact, limits and
    the mode rules on every tick, the flood counted, the per-tick drain bounded."""
    seconds = SOAK_FLOOD_S
    port = free_udp_port()
    out = tmp_path / "run"
    tmpl = encode_target("soak", 987654321, 0.0, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0], mode="relative")
    head, tail = tmpl.split(b"987654321")
    proc = _start_run(port, seconds + 3.0, out)
    tx = Tx(port, pace=False)
    try:
        t0 = time.monotonic()
        j = 0
        while time.monotonic() - t0 < seconds:
            _sleep_until(t0 + j / 100_000)
            for _ in range(100):
                tx.send(head + str(j).encode() + tail)
                j += 1
        tx.pace = True
        for i in range(50):
            _sleep_until(time.monotonic() + 0.01)
            tx.send(head + str(j + i).encode() + tail)
        assert tx.drained()
        sent = tx.sent
    finally:
        tx.close()
    s = _finish(proc, timeout=seconds * 10 + 300)
    src = s["source"]
    check_accounting(src, sent)
    assert sum(src["rejected"].values()) == 0 and src["flood"] > 0 and src["read"] <= 64 * s["ticks"]
    log = load_log(out)
    limits = check_every_tick(log, robot)
    modes = check_modes(log)
    _figures("soak-flood", seconds=seconds, sent=sent, read=src["read"], kernel_drops=src["kernel_drops"],
             superseded=src["superseded"], flood_polls=src["flood"], ticks=s["ticks"], missed=s["missed_deadlines"],
             limit_violations=limits, modes=modes, record_lost=s["record"]["lost"])
