"""Issue 6 §6-7: a soak at replay speed (RSS flat, no NaN, statistics consistent), a sender allowlist,
log file permissions, and no pickle / eval / exec on anything that crosses a trust boundary."""

import ast
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from teleop.control.controller import Controller, ControllerParams, Status
from teleop.control.pipeline import Pipeline
from teleop.pose import pq_from_se3
from teleop.sim import SimulatedArm
from teleop.target import Target
from teleop.sources.udp import UdpSource
from teleop.stream import encode_target

ROOT = Path(__file__).resolve().parents[2]
SOAK_TICKS = int(os.environ.get("TELEOP_SOAK_TICKS", "120000"))   # `make soak`: 1 000 000


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


def test_soak_at_replay_speed(arm7, tmp_path):
    """SOAK_TICKS ticks of random (reachable, unreachable, singular) targets through the whole pipeline
    as fast as the CPU allows, recorded to MCAP: RSS growth <= 5 MiB from tick N/10 to the end, nothing
    NaN, and the statistics (status counts, ticks) equal those read back from the log."""
    from teleop.record.recorder import Recorder
    from teleop.record.rows import RowFiller
    from teleop.schema import row_dtype
    from teleop.record.log import load_log

    dt = 0.001
    pipe = Pipeline(Controller(arm7, ControllerParams(dt=dt, resume_distance_m=10.0, resume_angle_rad=10.0)),
                    SimulatedArm(arm7, arm7.middle(), dt))
    meta = {"urdf_text": arm7.urdf_text, "joint_names": arm7.joint_names, "nq": arm7.nq, "nv": arm7.nv,
            "ee_frame": arm7.ee_frame, "rate_hz": 1000.0, "method": "dls", "config": {}, "seeds": {},
            "q0": [float(x) for x in arm7.middle()], "t0_unix_ns": 0}
    rec = Recorder(row_dtype(arm7.nq, arm7.nv), tmp_path, [("teleop.record.mcap_sink:McapSink", {})],
                   capacity=1 << 16, meta=meta).start()
    filler = RowFiller(arm7.nq, arm7.nv, "dls", 0.0, 1_700_000_000_000_000_000)
    rng = np.random.default_rng(7)
    counts = np.zeros(len(Status), np.int64)
    rss_start = None
    seq, p, quat = 0, None, None
    finite = True
    for k in range(SOAK_TICKS):
        t = k * dt
        if k % 500 == 0:
            kind = rng.integers(3)
            if kind == 0:
                p, quat = pq_from_se3(arm7.fk(arm7.random_q(rng)))
            elif kind == 1:
                p, quat = rng.normal(size=3) * 2.0, np.array([0.0, 0.0, 0.0, 1.0])
            else:
                q = np.zeros(7)
                q[3] = -0.07
                p, quat = pq_from_se3(arm7.fk(q))
        target = None
        if k % 17 == 0:
            seq += 1
            target = Target("soak", seq, t, t, "absolute", True, p, quat)
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        counts[status] += 1
        row = filler.fill(k, k, t, 0.0, 0.0, target, ref, pipe.state, q, q_cmd, status)
        while not rec.put(row):       # replay speed may outrun the writer: wait rather than drop
            time.sleep(0.001)
        if k % 1000 == 0:
            finite &= bool(np.all(np.isfinite(q_cmd)) and np.all(np.isfinite(pipe.state.v)))
        if k == SOAK_TICKS // 10:
            rss_start = _rss_bytes()
    growth = _rss_bytes() - rss_start
    report = rec.stop()
    log = load_log(tmp_path / "run.mcap")
    assert len(log.tick) == SOAK_TICKS == report["written"]
    assert np.array_equal(np.bincount(log.status, minlength=len(Status)), counts)
    assert np.all(np.isfinite(log.q_cmd_joint))
    print(f"\nsoak: {SOAK_TICKS} ticks, RSS growth {growth / 2**20:.3f} MiB from tick {SOAK_TICKS // 10}, "
          f"finite {finite}, status counts " + ", ".join(f"{Status(i).label} {c}" for i, c in enumerate(counts) if c))
    assert finite and arm7.within_limits(pipe.q, tol=1e-9)
    assert counts.sum() == SOAK_TICKS
    assert growth <= 5 * 2**20, f"RSS grew {growth / 2**20:.2f} MiB"


def test_sender_allowlist():
    src = UdpSource(port=0, allow=["127.0.0.2"])
    try:
        port = src.address[1]
        good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        good.bind(("127.0.0.2", 0))
        bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bad.bind(("127.0.0.1", 0))
        for seq in range(5):
            bad.sendto(encode_target("x", seq, 0.0, [0.3, 0, 0.5], [0, 0, 0, 1]), ("127.0.0.1", port))
        good.sendto(encode_target("x", 10, 0.0, [0.3, 0, 0.5], [0, 0, 0, 1]), ("127.0.0.1", port))
        got = None
        for _ in range(200):
            got = src.poll() or got
            if src.counters.read == 6:
                break
            time.sleep(0.01)
        c = src.counters
        assert c.read == 6 and c.rejected["not-allowed"] == 5 and c.accepted == 1 and got.seq == 10
        assert c.read == c.accepted + sum(c.rejected.values())
        good.close()
        bad.close()
    finally:
        src.close()


def test_log_files_are_not_group_or_world_writable(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-c", "import os, sys; os.umask(0); from teleop.cli import main; "
                          f"sys.exit(main(['run', '--set', 'loop.realtime=false', '--duration', '0.5', '--json', "
                          f"'--out', {str(out)!r}]))"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["record"]["written"] > 0
    files = [f for f in out.iterdir() if f.is_file()]
    assert {f.name for f in files} >= {"run.mcap", "run.rrd", "config.toml", "summary.json", "recorder.json"}
    for f in files:
        assert f.stat().st_mode & 0o022 == 0, f"{f.name} mode {oct(f.stat().st_mode)}"


UNSAFE = {("pickle", "load"), ("pickle", "loads"), ("marshal", "loads"), ("marshal", "load"),
          ("yaml", "load"), ("shelve", "open"), ("dill", "loads"), ("dill", "load")}


def test_no_pickle_eval_or_exec_in_the_package():
    """Nothing teleop reads (network input, logs, configs) is unpickled or evaluated: no such call exists."""
    found = []
    for path in sorted((ROOT / "teleop").rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) else [])
                if any(n and n.split(".")[0] in ("pickle", "marshal", "shelve", "dill", "cPickle") for n in names):
                    found.append(f"{path.name}:{node.lineno} imports {names}")
            if isinstance(node, ast.Call):
                f = node.func
                if isinstance(f, ast.Name) and f.id in ("eval", "exec", "compile", "__import__"):
                    found.append(f"{path.name}:{node.lineno} calls {f.id}")
                if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and (f.value.id, f.attr) in UNSAFE:
                    found.append(f"{path.name}:{node.lineno} calls {f.value.id}.{f.attr}")
                if isinstance(f, ast.Attribute) and f.attr == "load" and any(
                        k.arg == "allow_pickle" and getattr(k.value, "value", False) for k in node.keywords):
                    found.append(f"{path.name}:{node.lineno} np.load(allow_pickle=True)")
    assert not found, found
