"""End to end over 127.0.0.1 with the real CLI: `teleop run --source udp://…` fed by `teleop stream`
in another process. Asserts counts and states only."""

import json
import signal
import subprocess
import sys
import time

import pytest

from conftest import NO_RT
from helpers import TELEOP, free_udp_port
from teleop.net.sender import UdpSender




def _run(port, duration, *extra, out):
    return subprocess.Popen(TELEOP + ["run", *NO_RT, "--source", f"udp://127.0.0.1:{port}", "--duration", str(duration),
                                      "--json", "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_started(proc):
    line = proc.stderr.readline()           # "teleop run: first tick done; ..."
    assert "first tick" in line, line


def _stream(port, *args):
    out = subprocess.run(TELEOP + ["stream", "--to", f"udp://127.0.0.1:{port}", "--json", *args],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _finish(proc):
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return json.loads(out)


def _identity(src):
    assert src["read"] == src["accepted"] + sum(src["rejected"].values())
    assert src["accepted"] == src["returned"] + src["superseded"]


def test_stream_with_faults_is_accounted_for_exactly(tmp_path):
    port = free_udp_port()
    proc = _run(port, 0, out=tmp_path / "run")  # until SIGTERM: every datagram sent arrives while it runs
    _wait_started(proc)
    sent = _stream(port, "--trajectory", "circle", "--radius", "0.05", "--rate", "60", "--duration", "2",
                   "--loss", "0.1", "--duplicate", "0.1", "--reorder", "0.05", "--seed", "3")
    # a restarted sender (new session id) is accepted too
    again = _stream(port, "--trajectory", "circle", "--radius", "0.05", "--rate", "60", "--duration", "0.5")
    time.sleep(0.5)  # the last datagrams are in the socket buffer; the loop drains it within a few ticks
    proc.send_signal(signal.SIGTERM)
    s = _finish(proc)
    src = s["source"]
    _identity(src)
    assert src["read"] + src["kernel_drops"] == sent["sent"] + again["sent"]
    # a duplicated datagram that was also reordered can count as stale rather than duplicate
    assert src["rejected"]["duplicate"] + src["rejected"]["stale-seq"] == sent["duplicated"] + sent["reordered"]
    assert src["rejected"]["duplicate"] > 0 and src["rejected"]["stale-seq"] > 0
    assert src["session_changes"] >= 1 and again["session"] != sent["session"]
    assert s["ticks"] + s["missed_deadlines"] == s["deadlines"]
    assert s["events"]["resume"] >= 1
    assert (tmp_path / "run" / "config.toml").exists() and (tmp_path / "run" / "summary.json").exists()


def test_every_bad_kind_is_rejected_with_its_reason(tmp_path):
    port = free_udp_port()
    proc = _run(port, 2.0, "--set", "source.max_position_m=2", out=tmp_path / "run")
    _wait_started(proc)
    tx = UdpSender(f"udp://127.0.0.1:{port}", session="good")
    bad = {
        "oversized": b"{" + b" " * 5000 + b"}",
        "malformed": b"{not json",
        "version": json.dumps({"v": 2, "session": "good", "seq": 1, "t": 0.0, "mode": "absolute",
                               "engaged": True, "p": [0, 0, 0], "q": [0, 0, 0, 1]}).encode(),
        "non-finite": b'{"v":1,"session":"good","seq":1,"t":0,"mode":"absolute","engaged":true,'
                      b'"p":[NaN,0,0],"q":[0,0,0,1]}',
        "bad-quaternion": json.dumps({"v": 1, "session": "good", "seq": 1, "t": 0.0, "mode": "absolute",
                                      "engaged": True, "p": [0, 0, 0], "q": [0, 0, 0, 0]}).encode(),
        "out-of-range": json.dumps({"v": 1, "session": "good", "seq": 1, "t": 0.0, "mode": "absolute",
                                    "engaged": True, "p": [1e160, 0, 0], "q": [0, 0, 0, 1]}).encode(),
    }
    for payload in bad.values():
        tx.send(payload)
    tx.send_target(2, 0.0, [0.0, 1.5, 2.0], [1, 0, 0, 0])  # |p| = 2.5 > source.max_position_m: out-of-range
    tx.send_target(5, 0.0, [0.3, 0, 0.5], [1, 0, 0, 0])
    tx.send_target(5, 0.0, [0.3, 0, 0.5], [1, 0, 0, 0])   # duplicate
    tx.send_target(4, 0.0, [0.3, 0, 0.5], [1, 0, 0, 0])   # stale-seq
    s = _finish(proc)
    src = s["source"]
    _identity(src)
    for reason in list(bad) + ["duplicate", "stale-seq"]:
        assert src["rejected"][reason] == (2 if reason == "out-of-range" else 1), reason
    assert src["accepted"] == 1 and s["faults"] == 0


def test_a_flood_stays_within_the_per_tick_bound(tmp_path):
    port = free_udp_port()
    proc = _run(port, 3.0, "--set", "source.max_per_poll=4", out=tmp_path / "run")
    _wait_started(proc)
    tx = UdpSender(f"udp://127.0.0.1:{port}", session="flood")
    n = 20000                                   # far more than 4 per 1 ms tick can drain in the time
    t0 = time.monotonic()
    for seq in range(n):
        tx.send_target(seq, t0, [0.3, 0.0, 0.5], [1, 0, 0, 0])
    s = _finish(proc)
    src = s["source"]
    _identity(src)
    assert src["flood"] > 0
    assert src["read"] <= 4 * s["ticks"]
    assert src["read"] + src["kernel_drops"] <= n


def test_bad_config_exits_2_with_a_clear_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrat_hz = 100\n")
    out = subprocess.run(TELEOP + ["run", "--config", str(bad), "--duration", "0.1"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "loop.rat_hz" in out.stderr and "bad.toml" in out.stderr
    out = subprocess.run(TELEOP + ["run", "--method", "newton", "--duration", "0.1"], capture_output=True, text=True)
    assert out.returncode == 2 and "ik.method" in out.stderr


@pytest.mark.parametrize("cmd", [["ik", "--target", "0.4 0.1 0.5 1 0 0 0", "--json"], ["methods", "--json"]])
def test_reporting_commands_print_one_json_object(cmd):
    out = subprocess.run(TELEOP + cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert isinstance(obj, dict)


def test_python_dash_m_teleop_is_the_command():
    """`python -m teleop` runs the same CLI (its output and its exit codes)."""
    a = subprocess.run([sys.executable, "-m", "teleop", "methods", "--json"], capture_output=True, text=True, timeout=60)
    b = subprocess.run(TELEOP + ["methods", "--json"], capture_output=True, text=True, timeout=60)
    assert a.returncode == b.returncode == 0 and json.loads(a.stdout) == json.loads(b.stdout)
    bad = subprocess.run([sys.executable, "-m", "teleop", "ik", "--target", "1 2"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("teleop: error:")


def test_ik_bad_input_exits_2():
    for args in (["--target", "0 0 0 0 0 0 0"], ["--target", "1 2"], ["--method", "left-pinv", "--target", "0.4 0 0.5"],
                 ["--robot", "missing.urdf", "--target", "0.4 0 0.5"], ["--ee", "nope", "--target", "0.4 0 0.5"]):
        out = subprocess.run(TELEOP + ["ik", *args], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.startswith("teleop: error:"), out.stderr


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_stops_cleanly_with_a_summary(tmp_path, sig):
    import signal as _signal

    proc = subprocess.Popen(TELEOP + ["run", *NO_RT, "--duration", "0", "--json", "--out", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_started(proc)
    time.sleep(0.3)
    proc.send_signal(getattr(_signal, sig))
    s = _finish(proc)
    assert s["stopped_by"] == sig and s["ticks"] > 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["ticks"] == s["ticks"]


@pytest.mark.parametrize("args,needle", [
    (["--set", "loop.rate_hz=0"], "loop.rate_hz"),
    (["--rate", "20000"], "loop.rate_hz"),
    (["--alpha", "-1"], "ik.alpha"),
    (["--set", "ik.alpha=abc"], "ik.alpha"),
    (["--set", "robot.urdf=missing/robot.urdf"], "robot.urdf"),
    (["--set", "robot.ee=nope"], "nope"),
    (["--method", "left-pinv"], "left-pinv"),
    (["--source", "udp://127.0.0.1:0", "--set", "source.allow=not-an-ip"], "allowlist"),
    (["--source", "tcp://x"], "--source"),
])
def test_bad_run_input_exits_2_and_starts_nothing(tmp_path, args, needle):
    out = tmp_path / "run"
    res = subprocess.run(TELEOP + ["run", *NO_RT, "--duration", "0.2", "--out", str(out), *args], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert res.stderr.startswith("teleop: error:") and needle in res.stderr, res.stderr
    assert "first tick" not in res.stderr and not out.exists()
