"""Keyboard teleoperation: drive the target pose from a terminal (`teleop stream --keyboard`).

`run_keyboard` puts the terminal on `input_fd` into raw mode, reads keys without blocking
(select() with a timeout) and sends the current target with `send_target` of a UdpSender (a
ZenohSender for zenoh:KEY) at a fixed `rate_hz`, whether or not a key is pressed. One session id
for the whole run, seq 0, 1, 2, ..., sender time `t` = `time.monotonic()` at the send (so a receiver on the same host can compare it
with its own monotonic clock). A single status line, rewritten with '\\r', shows the position,
roll/pitch/yaw in degrees, the engaged flag, the last seq and the measured send rate.

Key map (letters are case-insensitive; arrow keys and other escape sequences are ignored):

    w / s      +x / -x      by step_m (metres, world axes)
    a / d      +y / -y
    r / f      +z / -z
    i / k      rotate +/- step_rad about x  } composed on the current orientation, i.e. about
    j / l      rotate +/- step_rad about y  } the target's own (tool) axes: q <- q * dq(axis, angle)
    u / o      rotate +/- step_rad about z  }
    space      toggle engaged (deadman / clutch). The run starts released. In relative mode the
               receiver applies the operator's motion since engaging; moving while released
               repositions the "hand" without moving the arm.
    c          re-centre: back to the start pose. It also releases the clutch, so the jump back is
               never applied to the arm; press space to engage again.
    q, Ctrl-C, Ctrl-D   quit

Quitting (and any other way out of the loop, including an exception) sends one last target with
engaged=false, so the receiver sees the operator let go, then restores the terminal mode. The
terminal is restored on every exit path: normal return, exceptions, SIGINT (KeyboardInterrupt),
SIGTERM and SIGHUP (handled as a quit while the run is in the main thread).

`apply_key` is the whole key handling as a pure function on an immutable `KeyState`, so it can be
tested without a terminal. When `input_fd` is not a TTY, `run_keyboard` raises
`teleop.errors.InputError` before anything is sent (the CLI turns it into exit code 2).
"""

from __future__ import annotations

import math
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

from teleop.errors import InputError
from teleop.pose import quat_mul
from teleop.net.sender import make_sender
from teleop.stream import MODES, QUAT_NORM_TOL

HELP = ("keys: w/s +x/-x  a/d +y/-y  r/f +z/-z  i/k j/l u/o rotate x/y/z  "
        "space engage/release  c re-centre  q quit")

_MOVES = {"w": (0, +1.0), "s": (0, -1.0), "a": (1, +1.0), "d": (1, -1.0),
          "r": (2, +1.0), "f": (2, -1.0)}
_ROTATIONS = {"i": (0, +1.0), "k": (0, -1.0), "j": (1, +1.0), "l": (1, -1.0),
              "u": (2, +1.0), "o": (2, -1.0)}
_QUIT = frozenset({"q", "\x03", "\x04"})  # q, Ctrl-C, Ctrl-D (raw mode: they arrive as bytes)
KEYS = frozenset(_MOVES) | frozenset(_ROTATIONS) | _QUIT | {" ", "c"}

STATUS_INTERVAL_S = 0.1  # the status line is rewritten this often, and at once when the target changes


@dataclass(frozen=True)
class KeyState:
    """The operator's target as the keys have left it. Immutable: apply_key returns a new one.

    position_m: (x, y, z) metres. quat_xyzw: unit quaternion, scalar last. engaged: the deadman /
    clutch flag. quit: a quit key was pressed. home_*: the start pose that 'c' returns to.
    """

    position_m: tuple[float, float, float]
    quat_xyzw: tuple[float, float, float, float]
    engaged: bool
    quit: bool
    home_position_m: tuple[float, float, float]
    home_quat_xyzw: tuple[float, float, float, float]

    @classmethod
    def start(cls, position_m=(0.3, 0.0, 0.5), quat_xyzw=(1.0, 0.0, 0.0, 0.0),
              engaged: bool = False) -> KeyState:
        """The state at the start pose (validated; the quaternion is normalised), released."""
        p = _check_position(position_m)
        q = _check_quat(quat_xyzw)
        return cls(p, q, bool(engaged), False, p, q)


def axis_angle_quat(axis: int, angle_rad: float) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation by angle_rad about basis axis 0/1/2."""
    half = 0.5 * angle_rad
    v = [0.0, 0.0, 0.0]
    v[axis] = math.sin(half)
    return (v[0], v[1], v[2], math.cos(half))


def quat_to_rpy(quat_xyzw) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, fixed axes x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    x, y, z, w = quat_xyzw
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    r10 = 2.0 * (x * y + w * z)
    r00 = 1.0 - 2.0 * (y * y + z * z)
    return (math.atan2(r21, r22), math.asin(max(-1.0, min(1.0, -r20))), math.atan2(r10, r00))


def apply_key(state: KeyState, key, step_m: float, step_rad: float) -> KeyState:
    """The state after one key press (see the module docstring for the map). Pure.

    key: a one-character str (or a one-byte bytes). Unknown keys return `state` unchanged.
    Moves add +/-step_m to one world coordinate; rotations compose +/-step_rad about one of the
    target's own axes on the right (q * dq) and renormalise, so the quaternion stays unit.
    """
    if isinstance(key, (bytes, bytearray)):
        key = bytes(key).decode("latin-1")
    if not isinstance(key, str) or len(key) != 1:
        return state
    k = key.lower() if key.isalpha() else key
    if k in _MOVES:
        axis, sign = _MOVES[k]
        p = list(state.position_m)
        p[axis] += sign * step_m
        return replace(state, position_m=tuple(p))
    if k in _ROTATIONS:
        axis, sign = _ROTATIONS[k]
        q = tuple(float(x) for x in quat_mul(state.quat_xyzw, axis_angle_quat(axis, sign * step_rad)))
        n = math.sqrt(sum(c * c for c in q))
        return replace(state, quat_xyzw=tuple(c / n for c in q))
    if k == " ":
        return replace(state, engaged=not state.engaged)
    if k == "c":
        return replace(state, position_m=state.home_position_m, quat_xyzw=state.home_quat_xyzw,
                       engaged=False)
    if k in _QUIT:
        return replace(state, quit=True)
    return state


def split_keys(data: bytes) -> tuple[list[str], int]:
    """(keys, ignored) from bytes read off a raw terminal: printable ASCII and control
    characters become one-character keys; escape sequences (arrow keys, function keys, Alt+key)
    and non-ASCII bytes are dropped and counted in `ignored`."""
    keys: list[str] = []
    ignored = 0
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == 0x1B:  # ESC: skip the whole sequence
            ignored += 1
            i += 1
            if i < n and data[i] == 0x5B:  # CSI: ESC [ params... final byte in 0x40..0x7E
                i += 1
                while i < n and not 0x40 <= data[i] <= 0x7E:
                    i += 1
                i += 1
            elif i < n and data[i] == 0x4F:  # SS3: ESC O x
                i += 2
            elif i < n:  # Alt+key: ESC x
                i += 1
            continue
        if b >= 0x80:
            ignored += 1
        else:
            keys.append(chr(b))
        i += 1
    return keys, ignored


def format_status(state: KeyState, seq: int | None, rate_hz: float) -> str:
    """The live readout line (without the leading '\\r')."""
    x, y, z = state.position_m
    roll, pitch, yaw = (math.degrees(a) for a in quat_to_rpy(state.quat_xyzw))
    seq_text = "-" if seq is None else str(seq)
    return (f"p=[{x:+.3f} {y:+.3f} {z:+.3f}] m  rpy=[{roll:+6.1f} {pitch:+6.1f} {yaw:+6.1f}] deg  "
            f"{'ENGAGED ' if state.engaged else 'released'}  seq={seq_text}  {rate_hz:5.1f} Hz")


class _Stop(Exception):
    """Raised by the SIGTERM / SIGHUP handler: leave the loop as a quit."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def run_keyboard(url: str, rate_hz: float = 60.0, step_m: float = 0.005, step_rad: float = 0.05,
                 start_position=(0.3, 0.0, 0.5), start_quat_xyzw=(1, 0, 0, 0),
                 mode: str = "relative", input_fd: int | None = None, output=None,
                 max_duration_s: float | None = None, endpoints=None) -> dict:
    """Stream keyboard-driven targets to udp://HOST:PORT (or zenoh:KEY, through the zenoh `endpoints`)
    until a quit key (or max_duration_s).

    rate_hz: send rate (a target every 1/rate_hz s, keys or not). step_m / step_rad: one key's
    move (m) / rotation (rad). start_position, start_quat_xyzw (x, y, z, w): the start pose, also
    the re-centre pose. mode: "relative" (clutch) or "absolute", sent in every target.
    input_fd: the terminal to read (default sys.stdin); it must be a TTY, else InputError.
    output: a text stream for the help line and status line (default sys.stdout).
    max_duration_s: stop after this many seconds (None: run until quit).

    Returns a dict: session, sent (datagrams, incl. the final release), last_seq, keys (recognised
    key presses), ignored (other bytes), engages / releases (engaged flag changes by key, incl.
    'c'), recentres, send_errors (OSError on send; the run goes on), overruns (ticks more than one
    period late, rescheduled instead of sent in a burst), duration_s, quit ("key", "interrupt",
    "signal", "eof" or "duration"), position_m and quat_xyzw (the final target).
    Raises InputError on bad arguments or when input_fd is not a terminal.
    """
    rate_hz, step_m, step_rad, max_duration_s = _checked(rate_hz, step_m, step_rad, mode, max_duration_s)
    state = KeyState.start(start_position, start_quat_xyzw)
    fd = _terminal_fd(input_fd)
    out = sys.stdout if output is None else output

    counts = {"session": None, "sent": 0, "last_seq": None, "keys": 0, "ignored": 0,
              "engages": 0, "releases": 0, "recentres": 0, "send_errors": 0, "overruns": 0,
              "duration_s": 0.0, "quit": None}
    with make_sender(url, endpoints=endpoints) as tx:
        counts["session"] = tx.session
        run = _Run(tx, mode, state, counts)
        with _raw_terminal(fd, out):
            start = time.monotonic()
            try:
                tty.setraw(fd, termios.TCSANOW)
                _write(out, f"teleop keyboard -> {url} ({mode}, {rate_hz:g} Hz, step {step_m:g} m / "
                            f"{step_rad:g} rad); released: press space to engage\r\n{HELP}\r\n")
                counts["quit"] = _loop(run, fd, out, 1.0 / rate_hz, start, max_duration_s, step_m, step_rad)
            except KeyboardInterrupt:
                counts["quit"] = "interrupt"
            except _Stop:
                counts["quit"] = "signal"
            finally:
                try:
                    run.send(False)  # the operator let go: the last word is always "released"
                finally:
                    counts["duration_s"] = time.monotonic() - start
    counts["position_m"] = list(run.state.position_m)
    counts["quat_xyzw"] = list(run.state.quat_xyzw)
    return counts


def _checked(rate_hz, step_m, step_rad, mode, max_duration_s):
    """run_keyboard's numbers, checked (InputError): (rate_hz, step_m, step_rad, max_duration_s)."""
    rate_hz = _positive("rate_hz", rate_hz)
    step_m = _positive("step_m", step_m)
    step_rad = _positive("step_rad", step_rad)
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    if max_duration_s is not None:
        max_duration_s = float(max_duration_s)
        if not (math.isfinite(max_duration_s) and max_duration_s >= 0):
            raise InputError(f"max_duration_s must be >= 0 or None, got {max_duration_s!r}")
    return rate_hz, step_m, step_rad, max_duration_s


class _Run:
    """One keyboard run's sending side: the sender, the next seq, the counters and the keys' current state."""

    def __init__(self, tx, mode: str, state: KeyState, counts: dict):
        self.tx, self.mode, self.state, self.counts = tx, mode, state, counts
        self.seq = 0

    def send(self, engaged: bool) -> None:
        """Send the current target (an OSError on send is counted; the run goes on)."""
        s = self.state
        try:
            self.tx.send_target(self.seq, time.monotonic(), s.position_m, s.quat_xyzw, mode=self.mode,
                                engaged=engaged)
        except OSError:
            self.counts["send_errors"] += 1
        else:
            self.counts["sent"] += 1
            self.counts["last_seq"] = self.seq
        self.seq += 1

    def keys(self, data: bytes, step_m: float, step_rad: float) -> bool:
        """Apply the keys read off the terminal, one at a time, counted; True when one of them quits."""
        c = self.counts
        keys, ignored = split_keys(data)
        c["ignored"] += ignored
        for key in keys:
            new = apply_key(self.state, key, step_m, step_rad)
            if key.lower() in KEYS:
                c["keys"] += 1
            else:
                c["ignored"] += 1
            if new.engaged != self.state.engaged:
                c["engages" if new.engaged else "releases"] += 1
            if key.lower() == "c":
                c["recentres"] += 1
            self.state = new
            if self.state.quit:
                return True
        return False


@contextmanager
def _raw_terminal(fd: int, out):
    """Around the run: the terminal's mode read (InputError if it cannot be), SIGTERM / SIGHUP as _Stop; on every
    way out the mode and the handlers restored and the status line ended."""
    try:
        old_attrs = termios.tcgetattr(fd)
    except termios.error as exc:
        raise InputError(f"cannot read the terminal mode of fd {fd}: {exc}") from None
    old_handlers = _install_stop_handlers()
    try:
        yield
    finally:
        try:
            termios.tcsetattr(fd, termios.TCSADRAIN, old_attrs)
        except termios.error:  # the terminal is gone (hang-up): nothing to restore
            pass
        _restore_handlers(old_handlers)
        try:
            _write(out, "\r\n")
        except (OSError, ValueError):
            pass


def _loop(run: _Run, fd: int, out, period: float, start: float, max_duration_s, step_m: float,
          step_rad: float) -> str:
    """Send at every tick, read keys between ticks, until a quit: returns why ("duration", "eof" or "key")."""
    sends: deque[float] = deque()
    status = _StatusLine(out)
    due = start
    while True:
        now = time.monotonic()
        if max_duration_s is not None and now - start >= max_duration_s:
            return "duration"
        if now >= due:  # a tick: send the current target
            run.send(run.state.engaged)
            sends.append(now)
            while sends and sends[0] <= now - 1.0:
                sends.popleft()
            due += period
            if due < now - period:  # far behind (suspended?): resync, no burst
                run.counts["overruns"] += 1
                due = now + period
            status.show(run.state, run.counts["last_seq"], sends, now)
            continue
        timeout = due - now
        if max_duration_s is not None:
            timeout = min(timeout, max(0.0, start + max_duration_s - now))
        ready, _, _ = select.select([fd], [], [], timeout)
        if not ready:
            continue
        try:
            data = os.read(fd, 1024)
        except OSError:  # EIO: the terminal hung up
            data = b""
        if not data:
            return "eof"
        if run.keys(data, step_m, step_rad):
            return "key"


class _StatusLine:
    """The status line, rewritten in place when the target changes, else every STATUS_INTERVAL_S."""

    def __init__(self, out):
        self.out = out
        self.last_t, self.last_shown, self.width = -math.inf, None, 0

    def show(self, state: KeyState, last_seq, sends: deque, now: float) -> None:
        shown = (state.position_m, state.quat_xyzw, state.engaged)
        if shown != self.last_shown or now - self.last_t >= STATUS_INTERVAL_S:
            text = format_status(state, last_seq, _measured_rate(sends, now))
            pad = " " * max(0, self.width - len(text))
            _write(self.out, "\r" + text + pad)
            self.last_t, self.last_shown, self.width = now, shown, len(text)


def _measured_rate(sends: deque, now: float) -> float:
    if len(sends) < 2:
        return 0.0
    span = now - sends[0]
    return (len(sends) - 1) / span if span > 0 else 0.0


def _write(out, text: str) -> None:
    out.write(text)
    out.flush()


def _terminal_fd(input_fd) -> int:
    if input_fd is None:
        stdin = sys.stdin
        try:
            input_fd = stdin.fileno()
        except (AttributeError, OSError, ValueError):
            raise InputError("keyboard teleop needs an interactive terminal on stdin, "
                             "but stdin has no file descriptor") from None
    if isinstance(input_fd, bool) or not isinstance(input_fd, int):
        raise InputError(f"input_fd must be a file descriptor (int), got {input_fd!r}")
    if not os.isatty(input_fd):
        raise InputError(f"keyboard teleop needs an interactive terminal, but fd {input_fd} is "
                         "not a TTY (run it in a terminal, not with piped or redirected stdin)")
    return input_fd


def _install_stop_handlers():
    """SIGTERM / SIGHUP -> _Stop while running (main thread only); returns what to restore."""
    if threading.current_thread() is not threading.main_thread():
        return []

    def handler(signum, _frame):
        raise _Stop(signum)

    saved = []
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None:
            saved.append((sig, signal.signal(sig, handler)))
    return saved


def _restore_handlers(saved) -> None:
    for sig, old in saved:
        signal.signal(sig, old if old is not None else signal.SIG_DFL)


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a positive number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a positive number, got {value!r}")
    return v


def _check_position(p) -> tuple[float, float, float]:
    try:
        a = np.asarray(p, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"start position must be 3 numbers, got {p!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"start position must be 3 finite numbers, got {p!r}")
    return tuple(float(x) for x in a)


def _check_quat(q) -> tuple[float, float, float, float]:
    try:
        a = np.asarray(q, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"start quaternion must be 4 numbers (x y z w), got {q!r}") from None
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise InputError(f"start quaternion must be 4 finite numbers (x y z w), got {q!r}")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise InputError(f"start quaternion {q!r} is not unit norm (|q| = {n:.6g}, "
                         f"tolerance {QUAT_NORM_TOL})")
    return tuple(float(x) / n for x in a)
