"""Keyboard teleop: the pure key handling, and run_keyboard end to end in a real pseudo-terminal
sending real UDP datagrams to a real UdpSource on 127.0.0.1. No mocks, no timing assertions:
every wait is a bounded poll, and only counts and values are checked."""

from __future__ import annotations

import json
import math
import os
import pty
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from teleop.errors import InputError
from teleop.net.keyboard import KeyState, apply_key, format_status, quat_to_rpy, run_keyboard, split_keys
from teleop.sources.udp import UdpSource

ROOT = Path(__file__).resolve().parents[2]
STEP_M = 0.005
STEP_RAD = 0.05
START_P = (0.3, 0.0, 0.5)
START_Q = (1.0, 0.0, 0.0, 0.0)  # x y z w: 180 deg about x
WAIT_S = 10.0


def _rot(q_xyzw) -> np.ndarray:
    x, y, z, w = q_xyzw
    return pin.Quaternion(w, x, y, z).toRotationMatrix()


def _start() -> KeyState:
    return KeyState.start(START_P, START_Q)


# ------------------------------------------------------------------ apply_key (pure)
MOVES = {"w": (0, +1), "s": (0, -1), "a": (1, +1), "d": (1, -1), "r": (2, +1), "f": (2, -1)}
ROTATIONS = {"i": (0, +1), "k": (0, -1), "j": (1, +1), "l": (1, -1), "u": (2, +1), "o": (2, -1)}


@pytest.mark.parametrize("key", sorted(MOVES))
def test_move_keys_move_by_exactly_one_step(key):
    s0 = _start()
    s1 = apply_key(s0, key, STEP_M, STEP_RAD)
    axis, sign = MOVES[key]
    expected = np.array(START_P)
    expected[axis] += sign * STEP_M
    assert np.allclose(s1.position_m, expected, rtol=0, atol=1e-15)
    assert s1.quat_xyzw == s0.quat_xyzw
    assert (s1.engaged, s1.quit) == (s0.engaged, s0.quit)
    assert apply_key(s0, key.upper(), STEP_M, STEP_RAD) == s1  # case-insensitive
    assert apply_key(s0, key.encode(), STEP_M, STEP_RAD) == s1  # bytes work too


@pytest.mark.parametrize("key", sorted(ROTATIONS))
def test_rotation_keys_rotate_by_exactly_one_step_about_the_current_axes(key):
    # start from a generic orientation, so "about the current (tool) axis" is really tested
    q0 = pin.Quaternion(pin.rpy.rpyToMatrix(0.3, -0.7, 1.1)).coeffs()  # x y z w
    s0 = KeyState.start(START_P, q0)
    s1 = apply_key(s0, key, STEP_M, STEP_RAD)
    axis, sign = ROTATIONS[key]
    omega = np.zeros(3)
    omega[axis] = sign * STEP_RAD
    expected = _rot(s0.quat_xyzw) @ pin.exp3(omega)  # composed on the right: R * Rot(axis, step)
    assert np.allclose(_rot(s1.quat_xyzw), expected, rtol=0, atol=1e-12)
    relative = _rot(s0.quat_xyzw).T @ _rot(s1.quat_xyzw)
    assert np.linalg.norm(pin.log3(relative)) == pytest.approx(STEP_RAD, abs=1e-12)
    assert math.hypot(*s1.quat_xyzw) == pytest.approx(1.0, abs=1e-15)
    assert s1.position_m == s0.position_m
    # the opposite key undoes it
    opposite = {"i": "k", "k": "i", "j": "l", "l": "j", "u": "o", "o": "u"}[key]
    back = apply_key(s1, opposite, STEP_M, STEP_RAD)
    assert np.allclose(_rot(back.quat_xyzw), _rot(s0.quat_xyzw), rtol=0, atol=1e-12)


def test_many_rotations_keep_a_unit_quaternion():
    s = _start()
    keys = "ijuklo" * 300 + "iiiiuuuujjj" * 50
    for key in keys:
        s = apply_key(s, key, STEP_M, STEP_RAD)
        assert abs(math.hypot(*s.quat_xyzw) - 1.0) < 1e-12
    assert s.position_m == START_P


def test_space_toggles_engaged_and_starts_released():
    s0 = _start()
    assert s0.engaged is False
    s1 = apply_key(s0, " ", STEP_M, STEP_RAD)
    s2 = apply_key(s1, " ", STEP_M, STEP_RAD)
    assert (s1.engaged, s2.engaged) == (True, False)
    assert s1.position_m == s2.position_m == s0.position_m
    assert s1.quat_xyzw == s2.quat_xyzw == s0.quat_xyzw


def test_c_recentres_to_the_start_pose_and_releases():
    s = _start()
    for key in " wwwaarrikkju":
        s = apply_key(s, key, STEP_M, STEP_RAD)
    assert s.engaged and s.position_m != START_P and s.quat_xyzw != START_Q
    c = apply_key(s, "c", STEP_M, STEP_RAD)
    assert c.position_m == START_P
    assert c.quat_xyzw == START_Q
    assert c.engaged is False and c.quit is False


@pytest.mark.parametrize("key", ["q", "Q", "\x03", "\x04"])
def test_quit_keys_set_quit_and_change_nothing_else(key):
    s0 = apply_key(_start(), "w", STEP_M, STEP_RAD)
    s1 = apply_key(s0, key, STEP_M, STEP_RAD)
    assert s1.quit is True
    assert (s1.position_m, s1.quat_xyzw, s1.engaged) == (s0.position_m, s0.quat_xyzw, s0.engaged)


@pytest.mark.parametrize("key", ["x", "1", "\r", "\x1b", "", "ww", None])
def test_unknown_keys_leave_the_state_unchanged(key):
    s0 = _start()
    assert apply_key(s0, key, STEP_M, STEP_RAD) is s0


def test_split_keys_drops_escape_sequences():
    # arrow up (CSI A), F1 (SS3 P), Alt+w, a UTF-8 'é', then plain keys
    keys, ignored = split_keys(b"\x1b[A\x1bOP\x1bw\xc3\xa9w a\x03")
    assert keys == ["w", " ", "a", "\x03"]
    assert ignored == 5  # 3 escape sequences + 2 non-ASCII bytes


def test_rpy_readout_matches_pinocchio():
    for rpy in [(0.0, 0.0, 0.0), (0.3, -0.7, 1.1), (-2.9, 1.2, -0.4)]:
        q = pin.Quaternion(pin.rpy.rpyToMatrix(*rpy)).coeffs()
        assert np.allclose(quat_to_rpy(q), pin.rpy.matrixToRpy(_rot(q)), rtol=0, atol=1e-12)
    text = format_status(_start(), 7, 60.0)
    assert "p=[+0.300 +0.000 +0.500] m" in text and "+180.0" in text
    assert "released" in text and "seq=7" in text and "60.0 Hz" in text


# ------------------------------------------------------------------ not a terminal
def test_not_a_tty_is_an_input_error_and_sends_nothing():
    with UdpSource("127.0.0.1", 0) as src:
        url = f"udp://127.0.0.1:{src.address[1]}"
        r, w = os.pipe()
        try:
            with pytest.raises(InputError, match="not a TTY"):
                run_keyboard(url, input_fd=r, max_duration_s=1.0)
        finally:
            os.close(r)
            os.close(w)
        with open(os.devnull, "rb") as devnull:
            with pytest.raises(InputError, match="not a TTY"):
                run_keyboard(url, input_fd=devnull.fileno(), max_duration_s=1.0)
        assert src.poll() is None
        assert src.counters.read == 0


def test_stdin_not_a_tty_in_a_subprocess_is_an_input_error():
    code = ("import sys\nfrom teleop.errors import InputError\nfrom teleop.net.keyboard import run_keyboard\n"
            "try:\n    run_keyboard('udp://127.0.0.1:9', max_duration_s=1.0)\n"
            "except InputError as e:\n    print('INPUTERROR', e)\n    sys.exit(2)\n")
    proc = subprocess.run([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout.startswith("INPUTERROR") and "not a TTY" in proc.stdout


@pytest.mark.parametrize("kwargs", [{"rate_hz": 0}, {"rate_hz": float("nan")}, {"step_m": -0.01},
                                    {"step_rad": 0}, {"mode": "sideways"},
                                    {"start_quat_xyzw": (0, 0, 0, 2)}, {"start_position": (1, 2)},
                                    {"max_duration_s": -1}])
def test_bad_arguments_are_input_errors(kwargs):
    with pytest.raises(InputError):
        run_keyboard("udp://127.0.0.1:9", **kwargs)


# ------------------------------------------------------------------ end to end in a real pty
class PtyChild:
    """`python -c code` with stdin/stdout/stderr on the slave of a fresh pty; a thread drains the
    master into `self.output` (so the child never blocks on a full pty buffer)."""

    def __init__(self, code: str):
        self.master, self.slave = os.openpty()
        self.attrs_before = termios.tcgetattr(self.slave)
        self._buf = bytearray()
        self._lock = threading.Lock()
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=self.slave,
                                     stdout=self.slave, stderr=self.slave, cwd=ROOT,
                                     start_new_session=True, close_fds=True)
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self):
        while True:
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                self._buf += data

    @property
    def output(self) -> str:
        with self._lock:
            return self._buf.decode("utf-8", "replace")

    def write(self, text: str) -> None:
        os.write(self.master, text.encode())

    def wait_output(self, needle: str, timeout: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if needle in self.output:
                return True
            if self.proc.poll() is not None:  # exited: give the drain thread a moment
                time.sleep(0.1)
                return needle in self.output
            time.sleep(0.01)
        return needle in self.output

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for fd in (self.slave, self.master):
            try:
                os.close(fd)
            except OSError:
                pass
        self._reader.join(timeout=5)


class Receiver:
    """Polls a UdpSource and keeps every target it returns."""

    def __init__(self, src: UdpSource):
        self.src = src
        self.targets = []

    def pump(self):
        while (t := self.src.poll()) is not None:
            self.targets.append(t)

    def wait_for(self, pred, timeout: float = WAIT_S):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump()
            if self.targets and pred(self.targets[-1]):
                return self.targets[-1]
            time.sleep(0.005)
        return None


def _child_code(port: int, **extra) -> str:
    kwargs = dict(rate_hz=60.0, step_m=STEP_M, step_rad=STEP_RAD, start_position=START_P,
                  start_quat_xyzw=START_Q, mode="relative", max_duration_s=30.0) | extra
    args = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
    return ("import json, sys\nfrom teleop.net.keyboard import run_keyboard\n"
            f"r = run_keyboard('udp://127.0.0.1:{port}', {args})\n"
            "sys.stdout.write('RESULT ' + json.dumps(r) + '\\n')\n")


def _result(output: str) -> dict:
    line = next(ln for ln in output.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def _is_raw(attrs) -> bool:
    lflag = attrs[3]
    return not lflag & (termios.ICANON | termios.ECHO | termios.ISIG)


@pytest.fixture
def receiver():
    with UdpSource("127.0.0.1", 0) as src:
        yield Receiver(src)


def test_keys_in_a_real_pty_drive_the_streamed_target(receiver):
    x0, y0, z0 = START_P
    child = PtyChild(_child_code(receiver.src.address[1]))
    try:
        assert _is_raw(child.attrs_before) is False
        assert child.wait_output("space engage"), child.output  # the help line: raw mode is on
        assert _is_raw(termios.tcgetattr(child.slave))

        first = receiver.wait_for(lambda t: True)
        assert first is not None, child.output
        assert np.allclose(first.position_m, START_P, rtol=0, atol=1e-12)
        assert np.allclose(first.quat_xyzw, START_Q, rtol=0, atol=1e-12)
        assert (first.mode, first.engaged) == ("relative", False)

        child.write("www")
        moved = receiver.wait_for(lambda t: abs(t.position_m[0] - (x0 + 3 * STEP_M)) < 1e-9)
        assert moved is not None, child.output
        assert moved.engaged is False
        assert np.allclose(moved.position_m[1:], (y0, z0), rtol=0, atol=1e-12)
        assert np.allclose(moved.quat_xyzw, START_Q, rtol=0, atol=1e-12)

        child.write(" ")
        engaged = receiver.wait_for(lambda t: t.engaged)
        assert engaged is not None, child.output
        assert np.allclose(engaged.position_m, (x0 + 3 * STEP_M, y0, z0), rtol=0, atol=1e-9)
        assert child.wait_output("ENGAGED"), child.output  # the status line shows it

        child.write("q")
        assert child.proc.wait(timeout=WAIT_S) == 0, child.output
        assert child.wait_output("RESULT "), child.output
        # the terminal mode is back to exactly what it was before the run
        assert termios.tcgetattr(child.slave) == child.attrs_before
        result = _result(child.output)
        receiver.wait_for(lambda t: t.seq == result["last_seq"])
        receiver.pump()
    finally:
        child.close()

    out = child.output
    assert "w/s" in out and "\r" in out and "seq=" in out and "Hz" in out
    assert (result["quit"], result["keys"], result["ignored"]) == ("key", 5, 0)
    assert (result["engages"], result["releases"], result["recentres"]) == (1, 0, 0)
    assert result["send_errors"] == 0
    assert np.allclose(result["position_m"], (x0 + 3 * STEP_M, y0, z0), rtol=0, atol=1e-9)

    targets = receiver.targets
    c = receiver.src.counters
    assert c.rejected_total == 0 and c.consistent() and c.session_changes == 0
    drops = receiver.src.read_kernel_drops() or 0
    assert c.read + drops == result["sent"] == result["last_seq"] + 1
    assert {t.session for t in targets} == {result["session"]}
    assert [t.seq for t in targets] == sorted({t.seq for t in targets})
    # x only ever takes the values 0..3 steps, in order; y, z and the orientation never change
    steps = [round((t.position_m[0] - x0) / STEP_M, 6) for t in targets]
    assert set(steps) <= {0.0, 1.0, 2.0, 3.0} and steps == sorted(steps)
    assert all(np.allclose(t.quat_xyzw, START_Q, rtol=0, atol=1e-12) for t in targets)
    # engaged went False -> True once, and the last datagram (sent on quit) releases
    flags = [t.engaged for t in targets]
    assert flags[0] is False and True in flags and flags[-1] is False
    changes = sum(a != b for a, b in zip(flags, flags[1:]))
    assert changes == 2
    assert targets[-1].seq == result["last_seq"]


def test_ctrl_c_in_raw_mode_quits_cleanly_and_restores_the_terminal(receiver):
    child = PtyChild(_child_code(receiver.src.address[1], mode="absolute"))
    try:
        assert child.wait_output("space engage"), child.output
        assert receiver.wait_for(lambda t: True) is not None, child.output
        child.write("\x1b[Ad ")  # an arrow key (ignored), -y, then engage
        moved = receiver.wait_for(lambda t: t.engaged and abs(t.position_m[1] + STEP_M) < 1e-9)
        assert moved is not None, child.output
        assert moved.mode == "absolute"
        child.write("\x03")
        assert child.proc.wait(timeout=WAIT_S) == 0, child.output
        assert child.wait_output("RESULT "), child.output
        assert termios.tcgetattr(child.slave) == child.attrs_before
        result = _result(child.output)
        last = receiver.wait_for(lambda t: t.seq == result["last_seq"])
    finally:
        child.close()
    assert result["quit"] == "key" and result["ignored"] == 1
    assert result["engages"] == 1 and result["keys"] == 3  # d, space, Ctrl-C
    assert last is not None and last.engaged is False
