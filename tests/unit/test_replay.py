"""Replay of real recorded runs (`teleop run` in a subprocess, scripted and over UDP with jitter, loss,
duplicates and reordering): the log reads back complete, the replay with the recorded config is bit for
bit the recording, what-ifs report both sides, strict mode and fingerprint mismatches, crashed logs.
Counts and values only, never timing."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from teleop.errors import ReplayError
from teleop.record.fingerprint import compare_fingerprints
from teleop.record.log import _load_log, input_records, load_log
from teleop.record.mcap_reader import FastReader, NotFast, Reader
from teleop.replay import ReplayMismatch, replay
from teleop.replay_compiled import run_args
from teleop.replay_report import format_report, report_json
from teleop.sources.replay import ReplaySource

TELEOP = [sys.executable, "-m", "teleop.cli"]
REPLAY = [sys.executable, "-m", "teleop.replay"]
RERUN = str(Path(sys.executable).parent / "rerun")


# ----------------------------------------------------------------------------------------- fixtures
def _run_start(out: Path, *args) -> subprocess.Popen:
    proc = subprocess.Popen(TELEOP + ["run", "--set", "loop.realtime=false", "--json", "--out", str(out), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    assert "first tick" in line, line + proc.stderr.read()
    proc.first_line = line
    return proc


def _finish(proc: subprocess.Popen, timeout: float = 120) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two real logs: the scripted source (2 s), and UDP fed by `teleop stream` with jitter, loss,
    duplicates and reordering (3 s run, 2 s stream)."""
    base = tmp_path_factory.mktemp("replay_logs")
    scripted = base / "scripted"
    p = subprocess.run(TELEOP + ["run", "--set", "loop.realtime=false", "--duration", "2", "--json", "--out",
                                 str(scripted)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    s_summary = json.loads(p.stdout)

    udp = base / "udp"
    proc = _run_start(udp, "--source", "udp://127.0.0.1:0", "--duration", "3")
    m = re.search(r"udp://127\.0\.0\.1:(\d+)", proc.first_line)
    assert m, proc.first_line
    st = subprocess.run(TELEOP + ["stream", "--to", f"udp://127.0.0.1:{m.group(1)}", "--duration", "2",
                                  "--jitter", "0.003", "--loss", "0.1", "--duplicate", "0.1", "--reorder", "0.05",
                                  "--seed", "3", "--json"], capture_output=True, text=True, timeout=60)
    assert st.returncode == 0, st.stderr
    u_summary = _finish(proc)
    assert u_summary["source"]["accepted"] > 50  # the stream reached the run
    return {"scripted": (scripted, s_summary), "udp": (udp, u_summary), "stream": json.loads(st.stdout)}


@pytest.fixture(scope="module")
def logs(runs):
    return {k: load_log(runs[k][0]) for k in ("scripted", "udp")}


def _oracle_inputs(path: Path) -> list:
    """/teleop/input decoded by mcap + mcap-ros2-support (tools we did not write)."""
    with open(path, "rb") as f:
        return [msg for _, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/teleop/input"])]


def _oracle_joint(path: Path, topic: str) -> np.ndarray:
    with open(path, "rb") as f:
        return np.array([list(msg.position) for _, _, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[topic])])


# ----------------------------------------------------------------------------------------- load_log
@pytest.mark.parametrize("kind", ["scripted", "udp"])
def test_load_log_round_trip(runs, logs, kind):
    path, summary = runs[kind]
    log = logs[kind]
    n = summary["ticks"]
    assert log.finalized and not log.truncated and log.warnings == []
    assert log.ticks == n and log.contiguous
    assert np.array_equal(log.tick, np.arange(n))
    assert np.all(np.diff(log.deadline_index) >= 1)
    oracle = _oracle_inputs(path / "run.mcap")
    assert len(log.inputs) == len(oracle) == int(log.has_target.sum())
    src_count = summary["source"]["returned"]
    assert len(log.inputs) == src_count
    for msg in oracle:  # bit for bit the recorded target
        t = log.inputs[msg.recv_tick]
        assert t.session == msg.session and t.seq == msg.seq
        assert t.receive_time_s == msg.recv_s and t.sender_time_s == msg.recv_s
        assert t.mode == ("relative" if msg.mode else "absolute") and t.engaged == msg.engaged
        p, o = msg.pose.position, msg.pose.orientation
        assert np.array_equal(t.position_m, [p.x, p.y, p.z])
        assert np.array_equal(t.quat_xyzw, [o.x, o.y, o.z, o.w])
    assert np.array_equal(log.q_joint, _oracle_joint(path / "run.mcap", "/joint_states"))
    assert np.array_equal(log.q_cmd_joint, _oracle_joint(path / "run.mcap", "/joint_command"))
    # initial q: bit for bit the metadata's, and the first recorded measured q
    assert log.q0.tobytes().hex() == log.meta["q0_f64_hex"]
    assert np.array_equal(log.q[0], log.q0)
    assert log.config.ik.method == "dls" and log.config.source.kind == kind
    assert log.fingerprint["packages"]["numpy"] == np.__version__
    assert log.urdf_text.lstrip().startswith("<")


def test_udp_log_saw_loss_duplicates_and_reordering(runs, logs):
    stream = runs["stream"]
    assert stream["dropped_by_loss"] > 0 and stream["duplicated"] > 0
    log = logs["udp"]
    seqs = [log.inputs[k].seq for k in sorted(log.inputs)]
    assert len(seqs) < stream["generated"]  # losses (and duplicates/stale datagrams rejected by the source)
    assert len({log.inputs[k].session for k in log.inputs}) == 1


def test_teleop_replay_re_exports_the_log_api():
    """The log's API lives in teleop.record.log (and teleop.errors, teleop.replay_report); teleop.replay re-exports it."""
    import teleop.replay as R
    from teleop.record import log as L

    assert R.load_log is L.load_log and R.Log is L.Log and R.ReplayError is ReplayError
    assert R.format_report is format_report and R.report_json is report_json and R.replay is replay


# ----------------------------------------------------------------------------------------- ReplaySource
@pytest.mark.parametrize("kind", ["scripted", "udp"])
def test_replay_source_hands_out_the_recorded_targets_at_their_ticks(logs, kind):
    log = logs[kind]
    src = ReplaySource(log)
    got = {}
    for n in range(log.ticks):
        assert src.tick == n and src.t == log.deadline_s[n]
        t = src.poll()
        if t is not None:
            got[n] = t
    assert src.done and src.poll() is None
    assert got.keys() == log.inputs.keys() and all(got[k] is log.inputs[k] for k in got)
    assert src.counters.returned == len(log.inputs) and src.counters.empty == log.ticks - len(log.inputs)
    assert sorted(got) == list(log.input_ticks)


def test_replay_source_from_a_path(runs):
    src = ReplaySource(runs["scripted"][0])
    assert len(src) == runs["scripted"][1]["ticks"]


# ----------------------------------------------------------------------------------------- bit-identical
@pytest.mark.parametrize("kind", ["scripted", "udp"])
def test_replay_with_the_recorded_config_is_bit_identical(logs, kind):
    log = logs[kind]
    r = replay(log)
    assert r["ticks"] == log.ticks
    assert r["bit_identical"] is True
    assert r["max_abs_dq_cmd"] == 0.0 and r["max_abs_dq"] == 0.0 and r["max_abs_dv_cmd"] == 0.0
    assert r["first_diff_tick"] is None
    assert all(f["differing_ticks"] == 0 for f in r["fields"].values())
    assert r["fingerprint"]["match"] and r["fingerprint"]["differs"] == []
    assert not r["what_if"] and r["config_changes"] == {} and r["differences"] == []
    # the replayed arrays themselves, bit for bit
    assert np.array_equal(r["per_tick"]["q_cmd"].view(np.uint64), log.q_cmd.view(np.uint64))
    assert np.array_equal(r["per_tick"]["q"].view(np.uint64), log.q.view(np.uint64))
    assert np.array_equal(r["per_tick"]["status"]["replayed"], log.status)
    c = r["comparison"]
    assert c["recorded"] == c["replayed"] and c["joint_distance"]["max"] == 0.0
    assert "bit-identical: yes" in format_report(r)
    json.dumps(report_json(r, per_tick=True))


def test_replay_writes_a_run_folder_that_replays_again(logs, tmp_path):
    log = logs["udp"]
    out = tmp_path / "replayed"
    r = replay(log, out_dir=out)
    assert r["bit_identical"] and r["record"]["drops"] == 0 and r["record"]["written"] == log.ticks
    for f in ("run.mcap", "run.rrd", "config.toml", "replay.json"):
        assert (out / f).stat().st_size > 0, f
    back = load_log(out)
    assert back.finalized and back.ticks == log.ticks
    assert np.array_equal(back.q_cmd_joint.view(np.uint64), log.q_cmd_joint.view(np.uint64))
    assert np.array_equal(back.q_joint.view(np.uint64), log.q_joint.view(np.uint64))
    assert np.array_equal(back.stamp_ns, log.stamp_ns) and np.array_equal(back.deadline_index, log.deadline_index)
    assert np.isnan(back.lateness_s).all() and np.isnan(back.compute_s).all()
    assert back.inputs.keys() == log.inputs.keys()
    assert back.meta["replay_of"] == str(log.path)
    assert json.loads((out / "replay.json").read_text())["bit_identical"] is True
    assert replay(back)["bit_identical"]
    assert subprocess.run([RERUN, "rrd", "verify", str(out / "run.rrd")], capture_output=True).returncode == 0


# ----------------------------------------------------------------------------------------- what-if
@pytest.mark.parametrize("kind", ["scripted", "udp"])
def test_what_if_method_pinv(logs, kind):
    log = logs[kind]
    r = replay(log, ["ik.method=pinv"])
    assert r["what_if"] and r["config_changes"] == {"ik.method": ["dls", "pinv"]}
    assert r["method"] == {"recorded": "dls", "replayed": "pinv"}
    assert not r["bit_identical"] and r["max_abs_dq_cmd"] > 0 and r["first_diff_tick"] is not None
    c = r["comparison"]
    assert c["joint_distance"]["max"] > 0 and c["joint_distance"]["mean"] > 0
    for side in ("recorded", "replayed"):
        assert c[side]["error_pos_m"]["max"] is not None and c[side]["error_rot_rad"]["mean"] is not None
        assert sum(c[side]["status_counts"].values()) == log.ticks
        assert sum(c[side]["ctl_mode_counts"].values()) == log.ticks
    assert c["recorded"]["error_pos_m"]["max"] == pytest.approx(np.nanmax(np.where(
        np.isfinite(log.goal_p[:, 0]), log.err_pos_m, np.nan)))
    pt = r["per_tick"]
    assert len(pt["joint_distance"]) == log.ticks and pt["joint_distance"].max() == c["joint_distance"]["max"]
    assert np.array_equal(pt["err_pos_m"]["recorded"], log.err_pos_m, equal_nan=True)
    text = format_report(r)
    assert "recorded" in text and "replayed" in text and "joint-space distance" in text and "dls -> pinv" in text


def test_what_if_alpha_and_cli(runs, logs, tmp_path):
    log = logs["scripted"]
    r = replay(log, ["ik.alpha=0.5"])
    assert r["what_if"] and not r["bit_identical"] and r["comparison"]["joint_distance"]["max"] > 0
    # the CLI: --alpha with --json, and --config with a TOML what-if
    p = subprocess.run(REPLAY + [str(runs["scripted"][0]), "--alpha", "0.5", "--json"], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["config_changes"] == {"ik.alpha": [0.0, 0.5]} and d["max_abs_dq_cmd"] == r["max_abs_dq_cmd"]
    toml = tmp_path / "whatif.toml"
    toml.write_text("[ik]\nmethod = \"pinv\"\n")
    p = subprocess.run(REPLAY + [str(runs["scripted"][0]), "--config", str(toml), "--json"], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["method"] == {"recorded": "dls", "replayed": "pinv"}


def test_inert_override_is_not_a_what_if(logs):
    r = replay(logs["scripted"], ["record.tf_every=5", "source.rate_hz=30"])
    assert r["bit_identical"] and not r["what_if"] and set(r["config_changes"]) == {"record.tf_every",
                                                                                     "source.rate_hz"}


# ----------------------------------------------------------------------------------------- strict
def test_strict_passes_on_identical_and_fails_on_any_difference(runs, logs):
    log = logs["scripted"]
    assert replay(log, strict=True)["strict_failed"] is False
    with pytest.raises(ReplayMismatch) as exc:
        replay(log, ["ik.method=pinv"], strict=True)
    assert exc.value.report["strict_failed"] and not exc.value.report["bit_identical"]
    path = str(runs["scripted"][0])
    ok = subprocess.run(REPLAY + [path, "--strict"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert "bit-identical: yes" in ok.stdout
    bad = subprocess.run(REPLAY + [path, "--strict", "--method", "pinv"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1, bad.stderr
    assert "strict: FAILED" in bad.stdout


# ----------------------------------------------------------------------------------------- fingerprint
def test_edited_fingerprint_is_reported_and_replay_still_runs(logs):
    log = logs["scripted"]
    saved = json.loads(json.dumps(log.fingerprint))
    try:
        log.fingerprint["packages"]["numpy"] = "1.0.0"
        log.fingerprint["cpu_flags"] = "fpu sse"
        log.fingerprint["executable"] = "/somewhere/else/python"  # a path: ignored
        r = replay(log)
        fp = r["fingerprint"]
        assert not fp["match"] and fp["differs"] == ["packages.numpy", "cpu_flags"]
        assert fp["details"]["packages.numpy"] == {"recorded": "1.0.0", "current": np.__version__}
        assert "executable" in fp["ignored_differences"]
        assert r["bit_identical"] and r["max_abs_dq"] == 0.0  # it replays all the same
        assert any("packages.numpy" in w for w in r["warnings"])
        assert "fingerprint: WARNING" in format_report(r) and "packages.numpy" in format_report(r)
        with pytest.raises(ReplayMismatch, match="fingerprint differs: packages.numpy, cpu_flags"):
            replay(log, strict=True)
    finally:
        log.fingerprint.clear()
        log.fingerprint.update(saved)
    assert compare_fingerprints(log.fingerprint)["match"]


def test_edited_fingerprint_in_the_file_strict_cli(runs, tmp_path):
    src = runs["scripted"][0] / "run.mcap"
    data = src.read_bytes()
    m = re.search(rb'\\?"numpy\\?": \\?"([0-9.]+)\\?"', data)
    assert m, "numpy version not found in the fingerprint metadata"
    fake = b"9" * len(m.group(1))  # same length: the file stays a valid MCAP
    edited = tmp_path / "edited.mcap"
    edited.write_bytes(data[:m.start(1)] + fake + data[m.end(1):])
    log = load_log(edited)
    assert log.fingerprint["packages"]["numpy"] == fake.decode()
    p = subprocess.run(REPLAY + [str(edited)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "fingerprint: WARNING" in p.stdout and "packages.numpy" in p.stdout and "bit-identical: yes" in p.stdout
    p = subprocess.run(REPLAY + [str(edited), "--strict", "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    d = json.loads(p.stdout)
    assert d["fingerprint"]["differs"] == ["packages.numpy"] and d["bit_identical"] and d["strict_failed"]
    assert "warning" in p.stderr


def test_only_package_versions_and_the_blas_are_named_as_libraries():
    """libraries_differ: the fingerprint differences that come from another library (each package version, the
    BLAS build and the kernels OpenBLAS picked for the CPU); the platform, OS, machine, CPU, numpy's SIMD and
    python are differences, not libraries."""
    from teleop.control.safety import ARITHMETIC_VERSION
    from teleop.record.fingerprint import fingerprint

    cur = fingerprint(ik_kernel="numpy")
    rec = json.loads(json.dumps(cur, default=str))
    for k, v in (("python", "3.0"), ("platform", "Linux-other"), ("os_kernel", "Linux 1.0"), ("machine", "aarch64"),
                 ("cpu_model", "another CPU"), ("cpu_flags", "fpu sse"), ("numpy_simd", {"found": []})):
        rec[k] = v
    fp = compare_fingerprints(rec, cur)
    assert fp["differs"] == ["python", "platform", "os_kernel", "machine", "cpu_model", "cpu_flags", "numpy_simd"]
    assert fp["libraries_differ"] == [] and not fp["match"]
    assert fp["arithmetic_version"] == {"recorded": ARITHMETIC_VERSION, "current": ARITHMETIC_VERSION}
    rec["packages"]["pin"], rec["blas"], rec["blas_core"] = "0.0", {"blas": {"name": "reference"}}, "Prescott"
    fp = compare_fingerprints(rec, cur)
    assert fp["libraries_differ"] == ["packages.pin", "blas", "blas_core"]
    assert fp["differs"] == ["packages.pin", "python", "platform", "os_kernel", "machine", "cpu_model", "cpu_flags",
                             "blas", "blas_core", "numpy_simd"]


def test_a_log_without_the_arithmetic_version_is_controller_arithmetic_v1(logs):
    """The fingerprint carries the controller arithmetic's version; a log without it (made before it existed)
    counts as v1: a fingerprint difference the report states in words, and --strict fails on it."""
    from teleop.control.safety import ARITHMETIC_VERSION

    log = logs["scripted"]
    assert log.fingerprint["arithmetic_version"] == ARITHMETIC_VERSION >= 2
    saved = json.loads(json.dumps(log.fingerprint))
    note = f"the recording was made with controller arithmetic v1, this code is v{ARITHMETIC_VERSION}"
    try:
        del log.fingerprint["arithmetic_version"]
        r = replay(log)
        fp = r["fingerprint"]
        assert fp["arithmetic_version"] == {"recorded": 1, "current": ARITHMETIC_VERSION}
        assert not fp["match"] and fp["differs"] == ["arithmetic_version"] and fp["libraries_differ"] == []
        assert r["bit_identical"]  # made by this very code: only the stated version differs
        assert sum(note in w for w in r["warnings"]) == 1 and note in format_report(r)
        assert any(note in d for d in r["differences"])
        with pytest.raises(ReplayMismatch, match=note):
            replay(log, strict=True)
    finally:
        log.fingerprint.clear()
        log.fingerprint.update(saved)
    r = replay(log)
    assert r["fingerprint"]["match"] and r["fingerprint"]["arithmetic_version"] == {"recorded": ARITHMETIC_VERSION,
                                                                                  "current": ARITHMETIC_VERSION}
    assert not any("controller arithmetic" in w for w in r["warnings"])
    assert f"controller arithmetic v{ARITHMETIC_VERSION})" in format_report(r)


def test_an_unversioned_log_file_strict_cli(runs, tmp_path):
    """The same through `teleop replay` on a file whose fingerprint has no arithmetic_version (the key renamed
    in place, same length): the text says v1 against this code's, --strict --json exits 1 and carries both."""
    from teleop.control.safety import ARITHMETIC_VERSION

    data = (runs["scripted"][0] / "run.mcap").read_bytes()
    key = b"arithmetic_version"
    entry = struct.pack("<I", len(key)) + key + struct.pack("<I", 1) + str(ARITHMETIC_VERSION).encode()  # a map entry
    assert data.count(entry) == 1
    edited = tmp_path / "unversioned.mcap"
    edited.write_bytes(data.replace(entry, entry.replace(key, b"arithmetic_versioX")))
    assert "arithmetic_version" not in load_log(edited).fingerprint
    note = f"the recording was made with controller arithmetic v1, this code is v{ARITHMETIC_VERSION}"
    p = subprocess.run(REPLAY + [str(edited)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert note in p.stdout and f"arithmetic_version (1 -> {ARITHMETIC_VERSION})" in p.stdout and "bit-identical: yes" in p.stdout
    p = subprocess.run(REPLAY + [str(edited), "--strict", "--json"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    d = json.loads(p.stdout)
    assert d["fingerprint"]["arithmetic_version"] == {"recorded": 1, "current": ARITHMETIC_VERSION}
    assert d["fingerprint"]["differs"] == ["arithmetic_version"] and d["bit_identical"] and d["strict_failed"]
    assert any(note in x for x in d["differences"]) and note in p.stderr


# ----------------------------------------------------------------------------------------- crashed logs
def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _wait_size(path: Path, size: int, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if path.exists() and path.stat().st_size >= size:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not grow to {size} bytes")


def test_replay_of_a_copy_taken_while_the_run_is_live(tmp_path):
    out = tmp_path / "live"
    proc = _run_start(out, "--duration", "0")
    try:
        _wait_size(out / "run.mcap", 150_000)
        shutil.copy(out / "run.mcap", tmp_path / "copy.mcap")
    finally:
        proc.send_signal(signal.SIGINT)
        summary = _finish(proc)
    log = load_log(tmp_path / "copy.mcap")
    assert not log.finalized and any("not finalized" in w for w in log.warnings)
    assert log.ticks > 0 and log.contiguous and log.ticks < summary["ticks"]
    r = replay(log)
    assert r["ticks"] == log.ticks and r["bit_identical"] and r["max_abs_dq_cmd"] == 0.0
    assert not r["finalized"] and "NOT finalized" in format_report(r)
    full = load_log(out)  # the recovered ticks are a prefix of the finished log
    assert full.finalized and full.ticks == summary["ticks"]
    n = log.ticks
    assert np.array_equal(full.q_cmd_joint[:n].view(np.uint64), log.q_cmd_joint.view(np.uint64))
    assert {k: v for k, v in full.inputs.items() if k < n}.keys() == log.inputs.keys()


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_replay_after_sigkill_of_run_and_writer(tmp_path):
    out = tmp_path / "killed"
    proc = _run_start(out, "--duration", "0")
    try:
        _wait_size(out / "run.mcap", 150_000)
        writers = [pid for pid in _children(proc.pid) if "spawn_main" in _cmdline(pid)]
        assert len(writers) == 1, [_cmdline(p) for p in _children(proc.pid)]
        os.kill(writers[0], signal.SIGKILL)  # the recorder's writer, which would otherwise finalize the file
    finally:
        proc.kill()
        proc.communicate(timeout=60)
        for seg in Path("/dev/shm").glob(f"teleop_rec_{proc.pid}_*"):  # nobody is left to unlink it
            seg.unlink(missing_ok=True)
    log = load_log(out)
    assert not log.finalized and log.recorder is None
    assert log.ticks > 0 and log.contiguous
    r = replay(log)
    assert r["bit_identical"] and r["ticks"] == log.ticks


def test_replay_of_truncated_files_at_any_cut(runs, tmp_path):
    path = runs["udp"][0] / "run.mcap"
    data = path.read_bytes()
    full = load_log(path)
    seen = set()
    for frac in (0.15, 0.4, 0.55, 0.8, 0.97):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[:int(len(data) * frac)])
        log = load_log(cut)
        assert not log.finalized and log.contiguous
        n = log.ticks
        seen.add(n)
        if n == 0:
            with pytest.raises(ReplayError):
                replay(log)
            continue
        assert np.array_equal(log.q_cmd_joint.view(np.uint64), full.q_cmd_joint[:n].view(np.uint64))
        assert log.inputs.keys() == {k for k in full.inputs if k < n}
        assert replay(log)["bit_identical"]
    assert len(seen) >= 3  # different amounts recovered


# ----------------------------------------------------------------------------------------- bad input
def test_bad_input_exits_2_with_a_message(runs, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    cases = [([str(tmp_path / "nothing")], "no such log"), ([str(junk)], "not an MCAP"),
             ([str(runs["scripted"][0]), "--set", "ik.nope=1"], "unknown key"),
             ([str(runs["scripted"][0]), "--method", "nonsense"], "ik.method"),
             ([str(runs["scripted"][0]), "--set", "robot.ee=link3"], "another robot")]
    for argv, msg in cases:
        p = subprocess.run(REPLAY + argv, capture_output=True, text=True, timeout=300)
        assert p.returncode == 2, (argv, p.stdout, p.stderr)
        assert msg in p.stderr and "teleop replay: error:" in p.stderr, (argv, p.stderr)
    with pytest.raises(ReplayError):
        load_log(junk)


# ----------------------------------------------------------------------------------------- other robots, CLI
def test_continuous_joint_robot_is_bit_identical(tmp_path):
    """The messy URDF: a continuous joint (nq != nv), whose JointState position is atan2(sin, cos): the
    comparison is made in that representation, bit for bit."""
    out = tmp_path / "messy"
    p = subprocess.run(TELEOP + ["run", "--duration", "1.5", "--json", "--out", str(out), "--set",
                                 "robot.urdf=tests/urdf/messy.urdf", "--set", "robot.ee=tool", "--set",
                                 "source.trajectory=circle", "--set", "source.radius_m=0.02", "--set",
                                 "loop.realtime=false"],
                       capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert p.returncode == 0, p.stderr
    log = load_log(out)
    assert log.nq == log.nv + 1 and not log.q_exact
    assert np.ptp(log.q_joint[:, 0]) > 0  # the continuous joint moved
    r = replay(log)
    assert r["bit_identical"] and r["max_abs_dq"] == 0.0 and r["max_abs_dq_cmd"] == 0.0
    assert np.allclose(r["per_tick"]["q"], log.q, atol=1e-12)  # log.q is rebuilt from the angles


def test_teleop_replay_subcommand(runs):
    p = subprocess.run(TELEOP + ["replay", str(runs["scripted"][0]), "--json"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["bit_identical"] is True


# ----------------------------------------------------------------------------------------- imperfect logs
def _per_tick_fields(log):
    import dataclasses
    n = log.ticks
    return [f.name for f in dataclasses.fields(log)
            if isinstance(getattr(log, f.name), np.ndarray) and len(getattr(log, f.name)) == n
            and f.name not in ("q0", "input_ticks")]


def test_log_with_lost_rows_replays_and_diverges_at_the_gap(logs):
    import dataclasses
    log = logs["scripted"]
    keep = np.r_[0:1000, 1010:log.ticks]
    gappy = dataclasses.replace(log, **{k: getattr(log, k)[keep] for k in _per_tick_fields(log)},
                                inputs={k: v for k, v in log.inputs.items() if not 1000 <= k < 1010},
                                warnings=[])
    assert not gappy.contiguous and gappy.ticks == log.ticks - 10
    r = replay(gappy)
    assert r["ticks"] == log.ticks - 10 and not r["contiguous"]
    assert any("missing" in w for w in r["warnings"])
    assert not r["bit_identical"] and r["first_diff_tick"] == 1010


def test_inhibit_recorded_in_summary_json_is_replayed(runs, tmp_path):
    """A live run whose log failed inhibits fresh targets after the failing tick (summary.json events):
    replay does the same from that tick on."""
    folder = tmp_path / "run"
    folder.mkdir()
    shutil.copy(runs["scripted"][0] / "run.mcap", folder / "run.mcap")
    (folder / "summary.json").write_text(json.dumps({"events": {"log_failed_tick": 1024}}))
    log = load_log(folder)
    assert log.inhibit_tick == 1024
    r = replay(log)
    assert any("inhibited" in w for w in r["warnings"])
    assert r["first_diff_tick"] == 1025  # the recording did not inhibit: identical up to the tick after it
    assert r["comparison"]["replayed"]["ctl_mode_counts"].get("hold", 0) > 0


# ----------------------------------------------------------------------------------------- the log reader
# load_log reads with FastReader (chunks decompressed in threads into windows, one gather per field span)
# and falls back to the reference reader (Reader, chunk by chunk) for anything it does not read as that
# one does: the logs below are real logs rewritten with other chunkings, cut short and damaged; both
# readers must give the same Log, or the same error.
MAGIC = b"\x89MCAP0\r\n"
OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 0x05, 0x06, 0x07


def _top_records(data: bytes):
    """([(opcode, body)], the bytes after the last whole record) of an MCAP file."""
    pos, out = len(MAGIC), []
    while pos + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + ln > len(data):
            break
        out.append((op, data[pos + 9:pos + 9 + ln]))
        pos += 9 + ln
    return out, data[pos:]


def _inner_records(body: bytes) -> list[bytes]:
    """The records of a Chunk record (each with its opcode and length)."""
    (usize,) = struct.unpack_from("<Q", body, 16)
    (n,) = struct.unpack_from("<I", body, 28)
    compression = body[32:32 + n].decode()
    (m,) = struct.unpack_from("<Q", body, 32 + n)
    raw = body[40 + n:40 + n + m]
    data = {"zstd": lambda: zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize),
            "lz4": lambda: lz4.frame.decompress(raw), "": lambda: raw}[compression]()
    out, pos = [], 0
    while pos < len(data):
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        out.append(data[pos:pos + 9 + ln])
        pos += 9 + ln
    return out


def _channel_id(path: Path, topic: str) -> int:
    for op, body in _top_records(path.read_bytes())[0]:
        if op == 0x04 and body[8:8 + struct.unpack_from("<I", body, 4)[0]].decode() == topic:
            return struct.unpack_from("<H", body, 0)[0]
    raise AssertionError(topic)


def _record_positions(data: bytes, op: int) -> list[int]:
    """Where the top-level records with this opcode start."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        o, ln = struct.unpack_from("<BQ", data, pos)
        if o == op:
            out.append(pos)
        pos += 9 + ln
    return out


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _chunk_records(records: list[bytes], compression: str, indexes: bool, with_crc: bool = True,
                   damage=None) -> bytes:
    """A Chunk record holding `records` (+ a Message Index record per channel); damage(kind, value) may
    change the uncompressed bytes ("data"), the index entries ({cid: [(log_time, offset)]}: "index") or the
    CRC ("crc")."""
    data, entries, pos = b"".join(records), {}, 0
    for r in records:
        if r[0] == OP_MESSAGE:
            cid, = struct.unpack_from("<H", r, 9)
            log_time, = struct.unpack_from("<Q", r, 15)
            entries.setdefault(cid, []).append((log_time, pos))
        pos += len(r)
    if damage:
        data = damage("data", data)
        entries = damage("index", entries)
    crc = (damage("crc", zlib.crc32(data)) if damage else zlib.crc32(data)) if with_crc else 0
    packed = {"zstd": lambda: zstandard.ZstdCompressor().compress(data), "lz4": lambda: lz4.frame.compress(data),
              "": lambda: data}[compression]()
    t = [struct.unpack_from("<Q", r, 15)[0] for r in records if r[0] == OP_MESSAGE] or [0]
    body = (struct.pack("<QQQI", min(t), max(t), len(data), crc)
            + struct.pack("<I", len(compression)) + compression.encode() + struct.pack("<Q", len(packed)) + packed)
    out = _rec(OP_CHUNK, body)
    if indexes:
        for cid, e in entries.items():
            out += _rec(OP_MESSAGE_INDEX, struct.pack("<HI", cid, 16 * len(e)) + b"".join(struct.pack("<QQ", *x)
                                                                                     for x in e))
    return out


def _rechunk(src: Path, dst: Path, per_chunk: int = 7, compression: str = "zstd", indexes: bool = True,
             outside: bool = False, crc: bool = True, whole_ticks: bool = False, edit=None, damage=None) -> Path:
    """A copy of a run.mcap with its messages re-packed: per_chunk records a chunk (with whole_ticks: the
    records of per_chunk ticks, as the live writer's chunks hold whole ticks; compression "zstd", "lz4" or ""
    for none; with message indexes or without), or every message outside chunks; the other records (header,
    schemas, channels, metadata, summary, footer) kept, in order. edit(record) -> record may change a message
    record; damage(chunk number, kind, value) a chunk's bytes or index (see _chunk_records)."""
    records, tail = _top_records(src.read_bytes())
    out, pending, n_chunks = [MAGIC], [], [0]

    def groups():
        if not whole_ticks:
            return [pending[i:i + per_chunk] for i in range(0, len(pending), per_chunk)]
        runs, last = [], None  # runs of records of one log time (a tick's messages)
        for r in pending:
            t = struct.unpack_from("<Q", r, 15)[0] if r[0] == OP_MESSAGE else last
            if t != last or not runs:
                runs.append([])
            runs[-1].append(r)
            last = t
        return [sum(runs[i:i + per_chunk], []) for i in range(0, len(runs), per_chunk)]

    def flush():
        for group in groups():
            if outside:
                out.extend(group)
            else:
                k = n_chunks[0]
                out.append(_chunk_records(group, compression, indexes, crc,
                                          (lambda kind, v: damage(k, kind, v)) if damage else None))
                n_chunks[0] += 1
        pending.clear()

    for op, body in records:
        if op == OP_CHUNK:
            pending.extend(edit(r) if edit and r[0] == OP_MESSAGE else r for r in _inner_records(body))
        elif op != OP_MESSAGE_INDEX:
            flush()
            out.append(_rec(op, body))
    flush()
    dst.write_bytes(b"".join(out) + tail)
    return dst


def _bits_of(a) -> bytes:
    return np.ascontiguousarray(a).view(np.uint8).tobytes()


def _assert_same_log(a, b, ignore=("path", "read_s", "chunks"), pickled=False):
    """Every Log field the same: arrays bit for bit (dtype, shape, layout), inputs key for key (order too),
    Target field for field, their arrays read-only (but in a's when unpickled: pickle does not keep that)."""
    for f in dataclasses.fields(a):
        if f.name in ignore or f.name == "inputs":
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert (x.dtype, x.shape, x.flags.c_contiguous, x.flags.writeable) == \
                (y.dtype, y.shape, y.flags.c_contiguous, y.flags.writeable), f.name
            assert _bits_of(x) == _bits_of(y), f.name
        else:
            assert x == y, f.name
    assert list(a.inputs) == list(b.inputs)
    for k, s in a.inputs.items():
        t = b.inputs[k]
        for n in ("session", "seq", "sender_time_s", "receive_time_s", "mode", "engaged", "frame"):
            assert (type(getattr(s, n)), getattr(s, n)) == (type(getattr(t, n)), getattr(t, n)), (k, n)
        for n in ("position_m", "quat_xyzw"):
            x, y = getattr(s, n), getattr(t, n)
            assert (x.dtype, x.shape) == (y.dtype, y.shape) and _bits_of(x) == _bits_of(y)
            assert not y.flags.writeable and (pickled or not x.flags.writeable)


def _outcome(fn):
    """("log", Log) or ("error", exception type, message)."""
    try:
        return ("log", fn())
    except Exception as exc:  # noqa: BLE001  (what the reader raises is the point)
        return ("error", type(exc), str(exc))


def _assert_same_outcome(path: Path):
    """load_log(path) and the reference reader: the same Log, or the same error."""
    a, b = _outcome(lambda: load_log(path)), _outcome(lambda: _load_log(path, Reader))
    assert a[0] == b[0], (a, b)
    if a[0] == "log":
        _assert_same_log(a[1], b[1], ignore=("path", "read_s"))
    else:
        assert a[1:] == b[1:]
    return a


@pytest.mark.parametrize("variant", ["zstd-7", "lz4-50", "none-1000", "zstd-no-indexes", "outside-chunks",
                                     "zstd-no-crc-3"])
def test_other_chunkings_read_the_same_rows(runs, logs, tmp_path, variant):
    """The UDP log re-packed in many small chunks (7 records each: thousands of chunks), lz4, uncompressed,
    without message indexes (every chunk walked), with every message outside chunks, without CRCs: the same Log
    as the original (but its chunk count), read by the fast reader itself, as by the reference reader."""
    src = runs["udp"][0] / "run.mcap"
    kw = {"zstd-7": dict(per_chunk=7), "lz4-50": dict(per_chunk=50, compression="lz4"),
          "none-1000": dict(per_chunk=1000, compression=""), "zstd-no-indexes": dict(per_chunk=40, indexes=False),
          "outside-chunks": dict(outside=True), "zstd-no-crc-3": dict(per_chunk=3, crc=False)}[variant]
    path = _rechunk(src, tmp_path / "re.mcap", **kw)
    fast, ref = _load_log(path, FastReader), _load_log(path, Reader)
    _assert_same_log(fast, ref, ignore=("path", "read_s"))
    _assert_same_log(fast, logs["udp"])
    assert fast.finalized and fast.bad_chunks == 0 and fast.warnings == []
    if variant == "outside-chunks":
        assert fast.chunks == 0
    else:
        assert fast.chunks > logs["udp"].chunks
    assert replay(fast)["bit_identical"]


def test_cut_short_anywhere_both_readers_agree(runs, logs, tmp_path):
    """A log of small chunks cut at 60 points (inside records, chunks, indexes, the summary): the same Log or
    error from load_log as from the reference reader; the recovered ticks a prefix of the whole log (chunks of
    whole ticks), or an error for the tick a chunk boundary cut in two."""
    full = logs["scripted"]
    for whole_ticks, per_chunk in ((True, 25), (False, 200)):  # chunks of whole ticks (as live), or not
        data = _rechunk(runs["scripted"][0] / "run.mcap", tmp_path / "re.mcap", per_chunk=per_chunk,
                        whole_ticks=whole_ticks).read_bytes()
        seen, errors = set(), 0
        for i, frac in enumerate(np.linspace(0.02, 0.999, 60)):
            cut = tmp_path / f"cut{i}.mcap"
            cut.write_bytes(data[:int(len(data) * frac)])
            outcome = _assert_same_outcome(cut)
            if outcome[0] == "log":
                log = outcome[1]
                assert not log.finalized and log.contiguous
                assert _bits_of(log.q_cmd_joint) == _bits_of(full.q_cmd_joint[:log.ticks])
                seen.add(log.ticks)
            elif "no \"teleop\" metadata" in outcome[2]:  # cut inside the "teleop" metadata record (a short file)
                assert int(len(data) * frac) < data.find(b"\x0b\x00\x00\x00fingerprint"), outcome[2]
            else:  # a chunk ending inside a tick: its last tick incomplete
                assert "messages for" in outcome[2]
                errors += 1
        assert len(seen) >= (40 if whole_ticks else 10) and (errors == 0) == whole_ticks


def _damage(name: str):
    """damage(chunk number, kind, value) for _rechunk: the 5th chunk damaged as `name` says, always on its first
    channel's first message (whatever the live run's timing put first in the chunk)."""
    def damage(k, kind, v):
        if k != 5:
            return v
        if kind == "crc" and name == "bad-crc":
            return v ^ 1
        if kind == "data" and name.startswith("length-"):
            # the record length of the first message of the chunk's first channel (/teleop/tick: every tick has
            # one, and the readers read it; the chunk's first record may be of a channel they skip, e.g. /tf)
            at, pos = {}, 0
            while pos < len(v):
                if v[pos] == OP_MESSAGE:
                    at.setdefault(struct.unpack_from("<H", v, pos + 9)[0], pos)
                pos += 9 + struct.unpack_from("<Q", v, pos + 1)[0]
            p = at[min(at)]
            ln = {"length-past-end": 10 ** 6, "length-short": 5, "length-huge": 1 << 62,
                  "length-negative": (1 << 64) - 1}[name]
            return v[:p + 1] + struct.pack("<Q", ln) + v[p + 9:]
        if kind == "index" and name.startswith("index-"):  # an index entry of the first channel
            cid = min(v)
            off = {"index-outside": 1 << 40, "index-negative": (1 << 64) - 8,
                   "index-not-a-message": v[cid][0][1] + 1}[name]
            v[cid][0] = (v[cid][0][0], off)
        return v
    return damage


@pytest.mark.parametrize("name", ["bad-crc", "corrupt-frame", "index-outside", "index-negative",
                                  "index-not-a-message", "length-past-end", "length-short", "length-huge",
                                  "length-negative"])
def test_damaged_chunks_both_readers_agree(runs, tmp_path, name):
    """A damaged chunk: a CRC that does not match (a corrupt chunk: counted and skipped), its zstd frame damaged, a
    message index entry outside its chunk, 'negative', or inside it but not at a message, a message length past
    the end of its chunk, shorter than a message header, huge or 'negative': load_log gives the reference
    reader's Log or error (the fast reader declines what it would read otherwise)."""
    src = runs["scripted"][0] / "run.mcap"
    path = tmp_path / "bad.mcap"
    if name == "corrupt-frame":  # bytes of the 5th chunk's compressed records zeroed (and no CRC to check)
        data = bytearray(_rechunk(src, tmp_path / "re.mcap", per_chunk=500, crc=False).read_bytes())
        at = _record_positions(bytes(data), OP_CHUNK)[5] + 9 + 44 + 30
        data[at:at + 20] = bytes(20)
        path.write_bytes(bytes(data))
    else:
        _rechunk(src, path, per_chunk=500, damage=_damage(name))
    outcome = _assert_same_outcome(path)
    if name in ("bad-crc", "corrupt-frame"):
        ref, fast = Reader(path).read(), FastReader(path).read()
        assert (fast.chunks, fast.bad_chunks) == (ref.chunks, ref.bad_chunks) and ref.chunks > 5
        assert ref.bad_chunks == 1
    if name in ("index-outside", "length-past-end", "length-huge"):
        assert outcome[0] == "error" and outcome[1] is ReplayError
        assert "outside its chunk" in outcome[2] or "past the end of its chunk" in outcome[2]
        with pytest.raises(NotFast):
            FastReader(path).read()


def test_unfinalized_log_of_small_chunks_walks_its_last_chunk(runs, logs, tmp_path):
    """Cut inside a chunk's message indexes (a writer dying mid-flush): that chunk is walked record by record
    (its indexes may be incomplete); the fast reader gives the reference reader's Log, and the ticks up to it."""
    data = _rechunk(runs["udp"][0] / "run.mcap", tmp_path / "re.mcap", per_chunk=40, whole_ticks=True).read_bytes()
    index = _record_positions(data, OP_MESSAGE_INDEX)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:index[len(index) // 2] + 5])
    fast, ref = _load_log(cut, FastReader), _load_log(cut, Reader)
    _assert_same_log(fast, ref, ignore=("path", "read_s"))
    assert not fast.finalized and fast.truncated and fast.ticks > 0
    assert _bits_of(fast.q_joint) == _bits_of(logs["udp"].q_joint[:fast.ticks])


# ----------------------------------------------------------------------------------------- lazy inputs
def _eager_inputs(log) -> dict:
    """log.inputs as load_log built them before they were lazy: a Target per decoded record, in file order."""
    from teleop.target import Target
    out = {}
    for rec in log.__dict__["_input_records"]:
        p, q = np.array(rec["p"], dtype=np.float64), np.array(rec["q"], dtype=np.float64)
        p.flags.writeable = q.flags.writeable = False
        mode = int(rec["mode"])
        out[int(rec["recv_tick"])] = Target(
            session=bytes(rec["session"]).decode("utf-8", "replace"), seq=int(rec["seq"]),
            sender_time_s=float(rec["recv_s"]), receive_time_s=float(rec["recv_s"]),
            mode=("absolute", "relative")[mode] if mode < 2 else "absolute", engaged=bool(rec["engaged"]),
            position_m=p, quat_xyzw=q)
    return out


def test_inputs_are_built_on_first_access_as_they_were_eagerly(runs):
    log = load_log(runs["udp"][0])
    assert "inputs" not in log.__dict__ and log.input_count == len(log.input_ticks) > 50
    eager = _eager_inputs(log)
    inputs = log.inputs
    assert inputs is log.inputs and log.input_count == len(inputs)
    assert list(inputs) == list(eager) == [int(k) for k in log.input_ticks]
    for k, t in eager.items():
        u = inputs[k]
        assert (u.session, u.seq, u.sender_time_s, u.receive_time_s, u.mode, u.engaged, u.frame) == \
            (t.session, t.seq, t.sender_time_s, t.receive_time_s, t.mode, t.engaged, t.frame)
        assert type(u.seq) is int and type(u.receive_time_s) is float and type(u.engaged) is bool
        for n in ("position_m", "quat_xyzw"):
            assert _bits_of(getattr(u, n)) == _bits_of(getattr(t, n)) and not getattr(u, n).flags.writeable
    # a copy, a pickle and dataclasses.replace see the same inputs (built or not)
    fresh = load_log(runs["udp"][0])
    for other, pickled in ((pickle.loads(pickle.dumps(fresh)), True),
                           (dataclasses.replace(fresh, warnings=["x"]), False), (pickle.loads(pickle.dumps(log)), True)):
        _assert_same_log(other, log, ignore=("path", "read_s", "warnings"), pickled=pickled)


# ----------------------------------------------------------------------------------------- _run_args
def _edited_inputs(root: str, cid: int):
    """edit(record) for _rechunk: the /teleop/input messages (channel cid) given other sessions (of other lengths,
    not valid UTF-8, two byte strings decoding to the same text, empty, 32 bytes, two of 48 alike in their first
    32, 64: the stream's limit) and modes (1, and 7: unknown, read as absolute), in turn."""
    from teleop.record.cdr import InputCodec
    from teleop.record.log import _session_offset
    codec, soff = InputCodec(root), _session_offset(root)
    sessions = [b"op", b"second-op", b"\xff\xfe", b"op", b"\xfe\xff", b"", b"s" * 32, b"second-op",
                b"s" * 32 + b"-a" * 8, b"s" * 32 + b"-b" * 8, b"x" * 64]
    count = [0]

    def edit(r: bytes) -> bytes:
        if struct.unpack_from("<H", r, 9)[0] != cid:
            return r
        payload = r[31:]
        old = np.frombuffer(payload, codec._codec(struct.unpack_from("<I", payload, soff)[0] - 1).dtype)[0]
        i = count[0] = count[0] + 1
        s = sessions[(i // 7) % len(sessions)]
        buf, rec = codec._codec(len(s)).new(1)
        for name in ("sec", "nanosec", "seq", "recv_s", "recv_tick", "engaged", "p", "q"):
            rec[name] = old[name]
        rec["mode"] = (0, 1, 7)[(i // 11) % 3]
        if s:
            rec["session"] = s
        return _rec(OP_MESSAGE, r[9:31] + buf.tobytes())
    return edit


def _kernel_parts(log):
    from teleop.control.controller import Controller
    from teleop.replay import resolve_config
    from teleop.robot import Robot
    from teleop.runner import controller_params
    from teleop.sim import SimulatedArm
    cfg, _ = resolve_config(log)
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(log.freeze))
    ctl = Controller(robot, controller_params(cfg), q_rest=np.asarray(cfg.ik.q_rest or log.q0, float))
    sim = SimulatedArm(robot, log.q0.copy(), 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
    return cfg, robot, ctl, sim


def _rows_and_args(log):
    """(the compiled replay's rows, _run_args' arrays, the session ids registered in order) for log."""
    from teleop.control.pipeline import kernel_pipeline
    cfg, robot, ctl, sim = _kernel_parts(log)
    pl, offsets, template, dt = kernel_pipeline(ctl, sim, cfg.shaping.to_shaping_config())
    pl.set_rows(offsets, template, float(log.deadline_s[0]), int(log.stamp_ns[0]))
    args = run_args(pl, log)
    rows = np.empty(log.ticks, dt)
    assert pl.run(*args, rows) == log.ticks
    return rows, args


def test_run_args_from_the_records_are_the_target_based_ones(runs, tmp_path):
    """_run_args straight from the decoded records (load_log's inputs, built or not) and from the Targets (an
    inputs dict of one's own): the same arrays bit for bit, the same sessions registered in the same order
    (the rows carry the session bytes), the same replayed rows; on the UDP log and on it with 9 sessions (other
    lengths up to 64 bytes, not valid UTF-8, two decoding alike: 8 sessions, empty) and an unknown mode, in
    many small chunks."""
    from teleop.ik import kernel as K
    if not K.available():
        pytest.skip(f"the kernel is not built: {K.UNAVAILABLE}")
    src = runs["udp"][0] / "run.mcap"
    base = load_log(src)
    path = _rechunk(src, tmp_path / "sessions.mcap", per_chunk=9,
                    edit=_edited_inputs(base.root_frame, _channel_id(src, "/teleop/input")))
    unbuilt, built = load_log(path), load_log(path)
    raw = built.__dict__["_input_records"]["session"]
    assert len(set(raw.tolist())) == 9 and len({t.session for t in built.inputs.values()}) == 8  # 2 alike
    assert {"s" * 32 + "-a" * 8, "s" * 32 + "-b" * 8, "x" * 64} <= {t.session for t in built.inputs.values()}
    assert "inputs" not in unbuilt.__dict__
    assert {t.mode for t in built.inputs.values()} == {"absolute", "relative"}
    assert set(built.__dict__["_input_records"]["mode"].tolist()) == {0, 1, 7}
    for log in (unbuilt, built, base):
        assert input_records(log) is not None
        rows_r, args_r = _rows_and_args(log)
        own = dataclasses.replace(log, inputs=dict(log.inputs))  # the Targets' path
        assert input_records(own) is None
        rows_t, args_t = _rows_and_args(own)
        assert len(args_r) == len(args_t) == 12
        for a, b in zip(args_r, args_t):
            if isinstance(a, np.ndarray):
                assert (a.dtype, a.shape) == (b.dtype, b.shape) and _bits_of(a) == _bits_of(b)
            else:
                assert a == b
        assert rows_r.tobytes() == rows_t.tobytes()
    assert len(set(rows_r["session"][rows_r["has_target"] != 0].tolist())) == 1  # base: one session
    rows, args = _rows_and_args(built)
    assert len(set(rows["session"][rows["has_target"] != 0].tolist())) == 8  # whole: 64 bytes, as recorded
    assert b"x" * 64 in set(rows["session"].tolist())
    ids = args[2]  # session ids, registered in order of first appearance (by tick)
    assert [int(np.argmax(ids == k)) for k in range(8)] == sorted(int(np.argmax(ids == k)) for k in range(8))
    assert sorted(set(ids.tolist())) == list(range(8))
    # inputs changed once built: the Targets' path, which sees the change
    gone = int(built.input_ticks[3])
    built.inputs.pop(gone)
    assert input_records(built) is None
    rows, args = _rows_and_args(built)
    assert len(args[0]) == len(built.input_ticks) - 1 and args[7][gone] == -1
