"""The sending side of target stream v1 (teleop.stream): UdpSender, ZenohSender, stream_trajectory and
stream_scenario.

stream_trajectory plays a trajectory to udp://HOST:PORT (or zenoh:KEY) at a fixed rate, optionally impaired
(jitter, loss, adjacent reordering, duplication) from a seeded RNG, so a receiver can be tested
against a known, reproducible mix. stream_scenario replays a scenario's scripted operator (its sensor
noise, bursts, loss and jitter included: `teleop stream --scenario`). Each call is a new sender start:
a new session id.
"""

from __future__ import annotations

import math
import socket
import time
import uuid
import warnings
from dataclasses import dataclass

import numpy as np

from teleop.errors import InputError
from teleop.stream import encode_target, parse_udp_url


def new_session_id() -> str:
    """A fresh random session id: 12 hex characters."""
    return uuid.uuid4().hex[:12]


class _TargetSender:
    """send_target on top of a subclass's send(bytes) and session."""

    session: str

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def send_target(self, seq: int, sender_time_s: float, position_m, quat_xyzw,
                    mode: str = "absolute", engaged: bool = True, frame: str = "world") -> bytes:
        """Encode one target of this sender's session and send it; returns the payload."""
        data = encode_target(self.session, seq, sender_time_s, position_m, quat_xyzw,
                             mode=mode, engaged=engaged, frame=frame)
        self.send(data)
        return data

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class UdpSender(_TargetSender):
    """Fire-and-forget datagrams to udp://HOST:PORT (unconnected socket: no receiver is fine)."""

    def __init__(self, url: str, session: str | None = None):
        host, port = parse_udp_url(url)
        try:
            family, _, _, _, self.address = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as exc:
            raise InputError(f"cannot resolve UDP host {host!r}: {exc}") from None
        self.url = url
        self.session = session if session is not None else new_session_id()
        self._sock = socket.socket(family, socket.SOCK_DGRAM)

    def send(self, data: bytes) -> None:
        """Send raw bytes as one datagram (no checks: tests use it to send bad datagrams)."""
        self._sock.sendto(data, self.address)

    def close(self) -> None:
        self._sock.close()


class ZenohSender(_TargetSender):
    """Target-stream-v1 payloads published on a zenoh key ("zenoh:KEY"): express (no batching), real-time
    priority, congestion control "drop" (a congested link loses targets, it never blocks the operator).

    endpoints: teleop.net.session.Endpoints (default: connect to tcp/127.0.0.1:7447, listen on nothing).
    wait_s: the constructor waits up to this long for a subscriber on the key (the run), so the first
      targets are not published to nobody; `matched` says whether one was there. Fire-and-forget after that.
    drop: False blocks a put while the link is congested instead of dropping it (`teleop bench zenoh`'s
      transport variant, which counts deliveries; an operator's stream keeps the default).
    send() raises OSError when zenoh refuses the put (as a socket error would).
    """

    def __init__(self, url: str, session: str | None = None, endpoints=None, wait_s: float = 5.0,
                 drop: bool = True):
        import zenoh

        from teleop.net.session import Endpoints, check_key, open_session, parse_zenoh_url

        self.url = url
        self.key = check_key(parse_zenoh_url(url), "zenoh target key")
        self.session = session if session is not None else new_session_id()
        self.endpoints = endpoints if endpoints is not None else Endpoints.client_side()
        self._z = open_session(self.endpoints, who="teleop stream")
        try:
            self._pub = self._z.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON, express=True,
                                                  priority=zenoh.Priority.REAL_TIME,
                                                  congestion_control=zenoh.CongestionControl.DROP if drop
                                                  else zenoh.CongestionControl.BLOCK)
        except BaseException:
            self._z.close()
            raise
        self._error = zenoh.ZError
        t_end = time.monotonic() + max(0.0, float(wait_s))
        while not self._pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.005)
        self.matched = bool(self._pub.matching_status.matching)
        if not self.matched:
            warnings.warn(f"teleop stream: no subscriber on zenoh key {self.key!r} after {wait_s:g} s ("
                          f"{self.endpoints.describe()}); is the run up and reachable? Sending anyway",
                          stacklevel=2)

    def send(self, data: bytes) -> None:
        """Publish raw bytes as one sample (no checks: tests use it to send bad payloads)."""
        try:
            self._pub.put(data)
        except self._error as exc:
            raise OSError(f"zenoh put on {self.key}: {exc}") from None

    def close(self) -> None:
        """Undeclare and close the session (what was put is flushed first)."""
        try:
            self._pub.undeclare()
        finally:
            self._z.close()


def make_sender(url: str, session: str | None = None, endpoints=None, drop: bool = True):
    """UdpSender for udp://HOST:PORT, ZenohSender for zenoh:KEY (endpoints, drop: zenoh only)."""
    if url.startswith("zenoh:"):
        return ZenohSender(url, session=session, endpoints=endpoints, drop=drop)
    return UdpSender(url, session=session)


@dataclass
class StreamStats:
    """What stream_trajectory did. sent == generated − dropped_by_loss + duplicated.

    generated: targets built (seq 0 .. generated−1). dropped_by_loss: never sent.
    reordered: adjacent swaps (the later seq went first; a receiver sees the earlier one as stale).
    duplicated: extra copies sent right after their original. sent: datagrams written.
    """

    session: str
    generated: int = 0
    dropped_by_loss: int = 0
    reordered: int = 0
    duplicated: int = 0
    sent: int = 0


def stream_trajectory(url: str, trajectory, rate_hz: float, duration_s: float,
                      jitter_s: float = 0.0, loss: float = 0.0, reorder: float = 0.0,
                      duplicate: float = 0.0, seed: int = 0, session: str | None = None,
                      mode: str = "absolute", engaged: bool = True, frame: str = "world",
                      clock=time.monotonic, sleep=time.sleep, endpoints=None) -> StreamStats:
    """Send floor(duration_s · rate_hz) targets; target k is due at start + k / rate_hz + u_k,
    u_k ~ U(−jitter_s, +jitter_s) (seconds), carries t = k / rate_hz + u_k and trajectory(t).

    trajectory: a callable t -> (position_m, quat_xyzw), or a registry name (teleop.sources.scripted).
    loss, reorder, duplicate: per-target probabilities in [0, 1]. A reordered target is held and
    sent right after the next surviving one; a duplicated datagram is sent twice in a row.
    seed fixes the jitter and the impairments. session: default a new random id per call.
    clock / sleep: injectable (seconds) so tests can run without real waiting.
    url may also be zenoh:KEY (ZenohSender; endpoints: teleop.net.session.Endpoints, default connect to
    tcp/127.0.0.1:7447); the schedule starts once the sender has found the run (or waited for it).
    """
    rate_hz, duration_s = float(rate_hz), float(duration_s)
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate_hz must be positive, got {rate_hz!r}")
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise InputError(f"duration_s must be >= 0, got {duration_s!r}")
    if not (math.isfinite(jitter_s) and 0.0 <= jitter_s < 0.5 / rate_hz):
        raise InputError(f"jitter_s must be in [0, {0.5 / rate_hz:.4g}) at {rate_hz} Hz, got {jitter_s!r}")
    for name, prob in (("loss", loss), ("reorder", reorder), ("duplicate", duplicate)):
        if not 0.0 <= prob <= 1.0:
            raise InputError(f"{name} must be a probability in [0, 1], got {prob!r}")
    if isinstance(trajectory, str):
        from teleop.sources.scripted import make_trajectory
        trajectory = make_trajectory(trajectory)

    rng = np.random.default_rng(seed)
    n = int(math.floor(duration_s * rate_hz + 1e-9))
    with make_sender(url, session=session, endpoints=endpoints) as tx:
        stats = StreamStats(session=tx.session)

        def emit(data: bytes, r_dup: float) -> None:
            tx.send(data)
            stats.sent += 1
            if r_dup < duplicate:
                tx.send(data)
                stats.sent += 1
                stats.duplicated += 1

        held = None  # (datagram, r_dup) waiting to go out after the next one
        start = clock()
        for k in range(n):
            u = rng.uniform(-jitter_s, jitter_s) if jitter_s > 0 else 0.0
            r_loss, r_reorder, r_dup = rng.random(3)  # always drawn: outcomes stay seed-stable
            t_k = max(0.0, k / rate_hz + u)
            wait = start + t_k - clock()
            if wait > 0:
                sleep(wait)
            position, quat = trajectory(t_k)
            data = encode_target(tx.session, k, t_k, position, quat, mode=mode,
                                 engaged=engaged, frame=frame)
            stats.generated += 1
            if r_loss < loss:
                stats.dropped_by_loss += 1
            elif held is not None:
                emit(data, r_dup)
                emit(*held)
                held = None
                stats.reordered += 1
            elif r_reorder < reorder:
                held = (data, r_dup)
            else:
                emit(data, r_dup)
        if held is not None:  # nothing came after it: it goes out late but in order
            emit(*held)
    return stats


def stream_scenario(url: str, cfg, duration_s: float, mode: str = "relative", session: str | None = None,
                    clock=time.monotonic, sleep=time.sleep) -> StreamStats:
    """Replay a scenario's scripted operator (cfg.source: trajectory, rate, jitter, loss, sensor noise, delivery
    bursts, seed; teleop.sources.scripted.ScriptedSource) over UDP for duration_s: every emission the scripted
    source would hand the loop is sent at the moment it would arrive, with its seq, sender time and (noisy)
    pose; a burst's targets go out back to back when it ends; a lost one is not sent (dropped_by_loss).
    Relative mode (default): the trajectory's motion from the origin (applied at the arm's pose on engage);
    absolute: placed at the initial end-effector pose of cfg's robot, as `teleop run` places it."""
    from teleop.runner import scripted_options, scripted_trajectory
    from teleop.sources.scripted import ScriptedSource

    duration_s = float(duration_s)
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise InputError(f"duration_s must be >= 0, got {duration_s!r}")
    T_ee0 = None
    if mode == "absolute":
        from teleop.robots import load_preset, start_pose

        robot, preset = load_preset(cfg.robot.urdf, cfg.robot.ee or None)
        T_ee0 = robot.fk(start_pose(robot, preset, cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None).q)
    src = ScriptedSource(scripted_trajectory(cfg, T_ee0, mode), mode=mode, clock=clock, **scripted_options(cfg))
    with UdpSender(url, session=session) as tx:
        stats = StreamStats(session=tx.session)
        start = clock()
        for arrival_s, target in src.emissions(duration_s):
            wait = start + arrival_s - clock()
            if wait > 0:
                sleep(wait)
            stats.generated += 1
            if target is None:
                stats.dropped_by_loss += 1
                continue
            tx.send_target(target.seq, target.sender_time_s, target.position_m, target.quat_xyzw, mode=mode)
            stats.sent += 1
    return stats
