"""UdpSource: targets from target-stream-v1 datagrams (teleop.stream) on a non-blocking UDP socket."""

from __future__ import annotations

import ipaddress
import os
import math
import select
import socket
import struct
import sys
import time
import warnings

from teleop.errors import InputError, TeleopError
from teleop.target import Target
from teleop.stream import (MAX_DATAGRAM_BYTES, MAX_POSITION_M, SessionGate, StreamCounters, admit_payload,
                           parse_udp_url)

DEFAULT_RCVBUF_BYTES = 256 * 1024  # Linux doubles it and caps it at net.core.rmem_max
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
# Kernel receive timestamps (struct timespec, CLOCK_REALTIME) on each datagram: Linux's SO_TIMESTAMPNS.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


class UdpSource:
    """Newest valid target from the datagrams queued since the last poll.

    host, port: where to bind (port 0: the OS picks; see `.address`). Binding a non-loopback
      address warns: the stream is unauthenticated.
    max_per_poll: at most this many datagrams are read per poll(); the rest stay in the kernel
      queue and `counters.flood` counts the polls that hit the cap.
    clock: () -> seconds, read once per poll() and stamped as Target.receive_time_s.
    session: pin this session id; any other is rejected as "wrong-session".
    rcvbuf_bytes: requested SO_RCVBUF.
    allow: optional allowlist of sender addresses or networks ("127.0.0.1", "10.0.0.0/24", "::1"); a
      datagram from any other address is read and rejected as "not-allowed" (None: any sender).
    max_position_m: the position bound (teleop.stream.SessionGate): a target farther than this from the
      origin (relative mode: from the session's engage position) is rejected as "out-of-range".
    Receive times: with the default clock (time.monotonic) on Linux, each datagram's receive_time_s is
    the kernel's receive timestamp (SO_TIMESTAMPNS) mapped onto time.monotonic, so the delay between a
    datagram's arrival and the tick that applies it is measured, not hidden by the poll; otherwise (an
    injected clock, for tests and replay) it is the clock read at the poll. `last_poll_s` is that read.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, max_per_poll: int = 64,
                 clock=time.monotonic, session: str | None = None,
                 rcvbuf_bytes: int = DEFAULT_RCVBUF_BYTES, allow=None, max_position_m: float = MAX_POSITION_M):
        if type(port) is not int or not 0 <= port <= 65535:
            raise InputError(f"port must be an int in 0..65535, got {port!r}")
        if type(max_per_poll) is not int or max_per_poll < 1:
            raise InputError(f"max_per_poll must be an int >= 1, got {max_per_poll!r}")
        gate = SessionGate(pinned=session, max_position_m=max_position_m)  # checks the bound before binding
        try:
            family, _, _, _, sockaddr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        except socket.gaierror as exc:
            raise InputError(f"cannot resolve UDP host {host!r}: {exc}") from None
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise TeleopError(f"cannot bind UDP {host}:{port}: {exc}") from exc
        self._sock.setblocking(False)
        self._anc_size = 0
        if _SO_RXQ_OVFL is not None and hasattr(self._sock, "recvmsg"):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
                self._anc_size = socket.CMSG_SPACE(4)
            except OSError:
                pass
        self._kernel_stamps = False
        if clock is time.monotonic and _SO_TIMESTAMPNS is not None and self._anc_size:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._anc_size += socket.CMSG_SPACE(16)
                self._kernel_stamps = True
            except OSError:
                pass
        self._stamp = None  # the last datagram's kernel receive time (CLOCK_REALTIME s), if any
        self.last_poll_s = math.nan
        self.address: tuple[str, int] = self._sock.getsockname()[:2]
        if not ipaddress.ip_address(self.address[0].split("%")[0]).is_loopback:
            warnings.warn(f"UdpSource bound to non-loopback {self.address[0]}: anyone who can "
                          "reach this port can move the arm", stacklevel=2)
        self.max_per_poll = max_per_poll
        try:
            self._allow = None if not allow else tuple(ipaddress.ip_network(a, strict=False) for a in allow)
        except ValueError as exc:
            raise InputError(f"bad sender allowlist entry: {exc}") from None
        self._sender = None
        self.counters = StreamCounters()
        self._gate = gate
        self._clock = clock
        self._bufsize = MAX_DATAGRAM_BYTES + 1  # a longer datagram arrives truncated to this: oversized
        self._closed = False

    @classmethod
    def from_url(cls, url: str, **kwargs) -> UdpSource:
        """UdpSource.from_url("udp://127.0.0.1:9000", max_per_poll=...)."""
        host, port = parse_udp_url(url)
        return cls(host=host, port=port, **kwargs)

    @property
    def session(self) -> str | None:
        """The current session id (None before the first valid datagram)."""
        return self._gate.session

    @property
    def rcvbuf_bytes(self) -> int:
        """SO_RCVBUF as the kernel set it."""
        return self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def poll(self) -> Target | None:
        """Read up to max_per_poll queued datagrams; return the newest accepted one, or None."""
        if self._closed:
            raise TeleopError("UdpSource.poll() after close()")
        c = self.counters
        now = self._clock()
        self.last_poll_s = now
        to_mono = now - time.time() if self._kernel_stamps else 0.0
        newest: Target | None = None
        n = 0
        while n < self.max_per_poll:
            try:
                data = self._recv()
            except (BlockingIOError, ConnectionError):  # empty queue (or a stray ICMP error)
                break
            n += 1
            c.read += 1
            if self._allow is not None and not self._allowed(self._sender):
                c.rejected["not-allowed"] += 1
                self._stamp = None
                continue
            t_recv = now
            if self._stamp is not None:
                t_recv = min(now, self._stamp + to_mono)
                self._stamp = None
            newest = admit_payload(data, t_recv, self._gate, c, newest)
        if n == self.max_per_poll:
            c.flood += 1
        if newest is not None:
            c.returned += 1
        return newest

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is queued or timeout_s passes (the native loop's feeder thread). True: one is."""
        if self._closed:
            return False
        try:
            return bool(select.select([self._sock], [], [], timeout_s)[0])
        except (OSError, ValueError):  # closed under us
            return False

    def _allowed(self, addr) -> bool:
        try:
            ip = ipaddress.ip_address(addr[0].split("%")[0])
        except (TypeError, ValueError, IndexError):
            return False
        return any(ip in net for net in self._allow)

    def _recv(self) -> bytes:
        if not self._anc_size:
            data, self._sender = self._sock.recvfrom(self._bufsize)
            return data
        data, ancdata, _flags, self._sender = self._sock.recvmsg(self._bufsize, self._anc_size)
        for level, kind, value in ancdata:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(value) >= 16:
                sec, nsec = struct.unpack("qq", value[:16])
                self._stamp = sec + nsec * 1e-9
            elif level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
                # cumulative drops of this socket when the datagram was queued
                self.counters.kernel_drops = max(self.counters.kernel_drops,
                                                 int.from_bytes(value[:4], sys.byteorder))
        return data

    def read_kernel_drops(self) -> int | None:
        """Current kernel drop count of this socket from /proc/net/udp[6] (Linux), or None.

        Unlike the per-datagram SO_RXQ_OVFL value it also counts drops after the last datagram
        read. Updates counters.kernel_drops. Costs a file read: call it for reports, not per tick.
        """
        if self._closed:
            return None
        inode = str(os.fstat(self._sock.fileno()).st_ino)
        for name in ("/proc/net/udp", "/proc/net/udp6"):
            try:
                with open(name) as f:
                    for line in f:
                        cols = line.split()
                        if len(cols) >= 13 and cols[9] == inode:
                            drops = int(cols[12])
                            self.counters.kernel_drops = max(self.counters.kernel_drops, drops)
                            return drops
            except OSError:
                continue
        return None

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if not self._closed:
            self._closed = True
            self._sock.close()

    def __enter__(self) -> UdpSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
