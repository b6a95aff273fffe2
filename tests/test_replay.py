"""Replay of real recorded runs (`teleop run` in a subprocess, scripted and over UDP with jitter, loss,
duplicates and reordering): the log reads back complete, the replay with the recorded config is bit for
bit the recording, what-ifs report both sides, strict mode and fingerprint mismatches, crashed logs.
Counts and values only, never timing."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from teleop.replay import (ReplayError, ReplayMismatch, compare_fingerprints, format_report, load_log, replay,
                           report_json)
from teleop.sources.replay import ReplaySource

TELEOP = [sys.executable, "-m", "teleop.cli"]
REPLAY = [sys.executable, "-m", "teleop.replay"]
RERUN = str(Path(sys.executable).parent / "rerun")


# ----------------------------------------------------------------------------------------- fixtures
def _run_start(out: Path, *args) -> subprocess.Popen:
    proc = subprocess.Popen(TELEOP + ["run", "--json", "--out", str(out), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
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
    p = subprocess.run(TELEOP + ["run", "--duration", "2", "--json", "--out", str(scripted)], capture_output=True,
                       text=True, timeout=120)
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
                                 "source.trajectory=circle", "--set", "source.radius_m=0.02"],
                       capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert p.returncode == 0, p.stderr
    log = load_log(out)
    assert log.nq == log.nv + 1 and not log.q_exact
    assert np.ptp(log.q_joint[:, 0]) > 0  # the continuous joint moved
    r = replay(log)
    assert r["bit_identical"] and r["max_abs_dq"] == 0.0 and r["max_abs_dq_cmd"] == 0.0
    assert np.allclose(r["per_tick"]["q"], log.q, atol=1e-12)  # log.q is rebuilt from the angles


def test_teleop_replay_subcommand_when_wired(runs):
    from teleop import cli

    try:
        parser = cli.build_parser()
        parser.parse_args(["replay", str(runs["scripted"][0])])
    except SystemExit:
        pytest.skip("teleop.cli does not have the replay subcommand yet")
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
