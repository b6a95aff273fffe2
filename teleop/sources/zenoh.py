"""ZenohSource: targets from target-stream-v1 payloads (teleop.stream) published on one zenoh key.

The same format, checks, session rule and counters as UdpSource (teleop.stream.admit_payload is the one
accounting path of both); only the transport differs.

Threads. zenoh delivers samples on a thread of its own. The subscriber callback does the least it can: it
copies the payload (at most MAX_DATAGRAM_BYTES + 1 bytes of it; a longer one is kept as its length only,
and rejected as "oversized" by the poll), stamps it, numbers it and appends it to a bounded deque that
holds the newest `max_per_poll` payloads. No parsing there, and no lock of ours: deque.append and
deque.popleft are atomic, so the only lock the two threads share is the GIL, which the callback holds for
a few microseconds. poll() (the tick) pops what is queued without blocking and runs every payload through
the checks, as UdpSource does with its socket queue; the newest accepted one wins.

Accounting. The deque is this source's receive buffer: when a burst fills it, the oldest payloads are
pushed out before a poll reads them. They are counted in `counters.kernel_drops` (the UDP kernel buffer's
counter, whose role this is), exactly: each payload carries its arrival number, so a gap in the numbers
poll() pops is the number pushed out. A poll that reads `max_per_poll` payloads counts one `flood`.
Between polls, read == accepted + sum(rejected) and accepted == returned + superseded, as over UDP; after
close(), read + kernel_drops == every payload zenoh delivered.

Receive times: with the default clock (time.monotonic) each payload's receive_time_s is the callback's
monotonic stamp (the moment zenoh handed it to Python); with an injected clock it is the clock read at the
poll (tests, replay), as for UdpSource. `last_poll_s` is that read. There is no sender address per sample,
so there is no allowlist: restrict who can reach the run with the listen endpoints (loopback by default)
or zenoh's own access control.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from teleop.errors import InputError, TeleopError
from teleop.target import Target
from teleop.stream import MAX_DATAGRAM_BYTES, MAX_POSITION_M, SessionGate, StreamCounters, admit_payload
from teleop.net.session import Endpoints, check_key, open_session, parse_zenoh_url


class ZenohSource:
    """Newest valid target from the payloads published on `key` since the last poll.

    key: the key expression (no wildcards), e.g. "teleop/arm/target".
    session: an open zenoh.Session (the run's, teleop.net.session.ZenohNode.session); close() undeclares the
      subscriber and leaves the session to its owner. ZenohSource.open(key, endpoints) opens its own.
    max_per_poll: the receive buffer (newest payloads kept) and the most read per poll().
    clock, session_id (pin one sender session id; others are "wrong-session"), max_position_m (the position
      bound: beyond it "out-of-range"): as UdpSource.
    """

    def __init__(self, key: str, session, max_per_poll: int = 64, clock=time.monotonic,
                 session_id: str | None = None, max_position_m: float = MAX_POSITION_M):
        import zenoh

        if type(max_per_poll) is not int or max_per_poll < 1:
            raise InputError(f"max_per_poll must be an int >= 1, got {max_per_poll!r}")
        self.key = check_key(key, "zenoh target key")
        self.max_per_poll = max_per_poll
        self.counters = StreamCounters()
        self._gate = SessionGate(pinned=session_id, max_position_m=max_position_m)
        self._clock = clock
        self._stamp = clock is time.monotonic
        self._queue: deque = deque(maxlen=max_per_poll)
        self._ready = threading.Event()  # set by the callback: wait() returns
        self._arrived = 0  # written by the callback only
        self._popped = 0  # arrival number of the last payload poll() took
        self.last_poll_s = math.nan
        self._session = session
        self._own_session = False
        self._closed = False
        try:
            self._sub = session.declare_subscriber(self.key, zenoh.handlers.Callback(self._on_sample, indirect=True))
        except zenoh.ZError as exc:
            raise TeleopError(f"cannot subscribe to zenoh key {self.key!r}: {exc}") from None

    @classmethod
    def open(cls, key: str, endpoints: Endpoints, **kwargs) -> ZenohSource:
        """A source with a session of its own (closed by close())."""
        z = open_session(endpoints, who="ZenohSource")
        try:
            src = cls(key, z, **kwargs)
        except BaseException:
            z.close()
            raise
        src._own_session = True
        return src

    @classmethod
    def from_url(cls, url: str, session, **kwargs) -> ZenohSource:
        """ZenohSource.from_url("zenoh:teleop/arm/target", session, max_per_poll=...)."""
        return cls(parse_zenoh_url(url), session, **kwargs)

    @property
    def delivered(self) -> int:
        """Payloads zenoh has handed to this source so far (read, queued, or pushed out unread)."""
        return self._arrived

    @property
    def session(self) -> str | None:
        """The current sender session id (None before the first valid payload)."""
        return self._gate.session

    def _on_sample(self, sample) -> None:  # zenoh's thread: copy, stamp, number, append; nothing else
        t = time.monotonic() if self._stamp else math.nan
        payload = sample.payload
        n = len(payload)
        data = payload.to_bytes() if n <= MAX_DATAGRAM_BYTES else n  # an oversized one: its length only
        self._arrived += 1
        self._queue.append((self._arrived, t, data))
        self._ready.set()

    def wait(self, timeout_s: float) -> bool:
        """Block until a payload arrived or timeout_s passes (the native loop's feeder thread). True: one did."""
        ok = self._ready.wait(timeout_s)
        self._ready.clear()  # before the poll that follows: a payload after this sets it again
        return ok

    def poll(self) -> Target | None:
        """Take up to max_per_poll queued payloads; return the newest accepted one, or None. Never blocks."""
        if self._closed:
            raise TeleopError("ZenohSource.poll() after close()")
        c = self.counters
        now = self._clock()
        self.last_poll_s = now
        newest: Target | None = None
        q = self._queue
        n = 0
        while n < self.max_per_poll:
            try:
                i, stamp, data = q.popleft()
            except IndexError:
                break
            n += 1
            c.kernel_drops += i - self._popped - 1  # pushed out of the full buffer before we read them
            self._popped = i
            c.read += 1
            if type(data) is int:  # too long to copy: rejected on its length, as decode_datagram would
                c.rejected["oversized"] += 1
                continue
            t_recv = min(now, stamp) if stamp == stamp else now
            newest = admit_payload(data, t_recv, self._gate, c, newest)
        if n == self.max_per_poll:
            c.flood += 1
        if newest is not None:
            c.returned += 1
        return newest

    def close(self) -> None:
        """Undeclare the subscriber (and close an own session); count what arrived unread as dropped.
        Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._sub.undeclare()
        except Exception:  # the session was closed under us: nothing more can arrive anyway
            pass
        if self._own_session:
            self._session.close()
        self.counters.kernel_drops += self._arrived - self._popped  # never read: pushed out or left queued
        self._queue.clear()

    def __enter__(self) -> ZenohSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
