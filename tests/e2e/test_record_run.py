"""Recording a live `teleop run` (real processes, real files, validated with tools we did not write):
per-tick channels complete, crash safety, signals, a full disk and an unwritable folder."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import NO_RT
from helpers import wait_first_tick
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

TELEOP = [sys.executable, "-m", "teleop.cli"]
RERUN = str(Path(sys.executable).parent / "rerun")
PER_TICK = ("/teleop/tick", "/joint_states", "/joint_command", "/ee_pose", "/reference_pose", "/ik/error")


def _segments(pid):
    """The recorder segments created by process `pid` (named teleop_rec_<pid>_…): other runs on the machine
    (a parallel test session) do not count."""
    if not os.path.isdir("/dev/shm"):
        return set()
    return {p for p in os.listdir("/dev/shm") if p.startswith(f"teleop_rec_{pid}_")}


def _start(out, *args, preexec=None, new_group=False):
    proc = subprocess.Popen(TELEOP + ["run", *NO_RT, "--json", "--out", str(out), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=preexec, start_new_session=new_group)
    proc.early_stderr = wait_first_tick(proc)
    return proc


def _counts(path):
    with open(path, "rb") as f:
        counts = {}
        for _, ch, _ in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    return counts


def test_every_tick_on_every_per_tick_channel_in_order(tmp_path):
    proc = subprocess.Popen(TELEOP + ["run", *NO_RT, "--duration", "2", "--json", "--out", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    s = json.loads(stdout)
    n = s["ticks"]
    assert s["record"]["rows"] == s["record"]["written"] == n and s["record"]["drops"] == 0
    mcap = tmp_path / "run" / "run.mcap"
    counts = _counts(mcap)
    for topic in PER_TICK:
        assert counts[topic] == n, topic
    assert counts["/robot_description"] == 1 and counts["/tf_static"] == 1
    assert counts["/teleop/input"] == counts["/target_pose"] == s["source"]["returned"]
    ticks = []
    with open(mcap, "rb") as f:
        for _, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/teleop/tick"]):
            ticks.append(msg.tick)
    assert ticks == list(range(n))
    assert subprocess.run([RERUN, "mcap", "check", str(mcap)], capture_output=True).returncode == 0
    assert subprocess.run([RERUN, "rrd", "verify", str(tmp_path / "run" / "run.rrd")],
                          capture_output=True).returncode == 0
    info = subprocess.run(TELEOP + ["info", str(tmp_path / "run"), "--json"], capture_output=True, text=True)
    assert info.returncode == 0 and json.loads(info.stdout)["ticks"] == n
    assert not _segments(proc.pid)


def _recover(path):
    """Every message a streaming reader gets from a possibly unfinalized file (stops at the cut)."""
    n_tick, garbled = 0, 0
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if type(rec).__name__ == "Message" and rec.channel_id is not None:
                    n_tick += 1
        except Exception:  # the truncated tail of a crashed file
            pass
    return n_tick


@pytest.mark.parametrize("group", [False, True], ids=["loop", "process-group"])
def test_sigkill_leaves_a_recoverable_log(tmp_path, group):
    proc = _start(tmp_path / "run", "--duration", "0", new_group=group)
    time.sleep(3.0)
    if group:
        os.killpg(proc.pid, signal.SIGKILL)
    else:
        proc.kill()
    proc.wait(timeout=30)
    mcap = tmp_path / "run" / "run.mcap"
    deadline = time.monotonic() + 20       # the writer (its own process) drains and finalizes, or dies too
    while time.monotonic() < deadline and _segments(proc.pid):
        time.sleep(0.1)
    assert not _segments(proc.pid), "shared memory left behind"
    info = json.loads(subprocess.run(TELEOP + ["info", str(mcap), "--json"], capture_output=True,
                                     text=True).stdout)
    assert info["duration_s"] >= 2.5, info["duration_s"]       # >= 2.5 s of ticks recovered
    assert info.get("ticks_missing", 0) == 0                    # contiguous, nothing garbled
    if not group:                                                # the writer survived: a finalized file
        assert info["finalized"]
        assert subprocess.run([RERUN, "mcap", "check", str(mcap)], capture_output=True).returncode == 0


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signals_leave_a_finalized_log(tmp_path, sig):
    proc = _start(tmp_path / "run", "--duration", "0")
    time.sleep(1.0)
    proc.send_signal(getattr(signal, sig))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    s = json.loads(out)
    assert s["stopped_by"] == sig and s["record"]["written"] == s["ticks"] and s["record"]["drops"] == 0
    counts = _counts(tmp_path / "run" / "run.mcap")
    assert counts["/teleop/tick"] == s["ticks"]
    assert not _segments(proc.pid)


@pytest.fixture
def tiny_fs(tmp_path):
    """A real 400 KB filesystem (tmpfs): a full disk made deterministic. Needs root (CI runs as root)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)])


def test_full_disk_holds_the_arm_and_counts_lost_records(tiny_fs):
    proc = _start(tiny_fs / "run", "--duration", "3")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1                                  # the job ran, the log is incomplete
    s = json.loads(out)
    rec = s["record"]
    assert rec["sink_errors"] >= 1, json.dumps(rec)
    info = json.loads(subprocess.run(TELEOP + ["info", str(tiny_fs / "run" / "run.mcap"), "--json"],
                                     capture_output=True, text=True).stdout)
    assert info.get("ticks_missing", 0) == 0                                  # a clean, readable prefix
    # every row is accounted for, whenever the disk filled: delivered to a sink or counted as lost
    if rec["sinks"]:                     # the writer reported: per sink, with the OS's error
        assert any(x["error"] and "No space" in x["error"] for x in rec["sinks"]), json.dumps(rec)
        for x in rec["sinks"]:
            assert x["rows"] + x["lost"] == rec["rows"], x
        assert info["ticks"] <= next(x for x in rec["sinks"] if x["sink"] == "McapSink")["rows"]
    else:                                # the writer died of the full disk (Rerun's writer may abort)
        assert rec["written"] + rec["lost"] == rec["rows"] and rec["lost"] > 0, json.dumps(rec)
        assert any("writer process died" in e for e in s["errors"])
        assert info["ticks"] <= rec["written"]
    assert s["ticks"] + s["missed_deadlines"] == s["deadlines"] and s["ticks"] > 2000   # the loop stayed alive
    assert s["status_counts"].get("stale-hold", 0) > 0          # the arm held once the log failed
    assert "log is incomplete" in err


def test_unwritable_run_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = _start(blocker / "run", "--duration", "1")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 1
    s = json.loads(out)
    assert s["record"]["sink_errors"] == 2 and all(x["lost"] == s["ticks"] for x in s["record"]["sinks"])
    assert any("cannot write the run folder" in e for e in s["errors"])
    assert "Not a directory" in proc.early_stderr                # said clearly, at once
    assert s["ticks"] > 500 and s["status_counts"].get("stale-hold", 0) + s["status_counts"].get("halted", 0) > 0
