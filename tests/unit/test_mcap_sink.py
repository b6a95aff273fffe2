"""The MCAP sink: real files, decoded with mcap-ros2-support (not our code), checked with the rerun CLI.

Counts and values only, never timing (the throughput test prints, it does not assert).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from teleop.record import cdr
from teleop.record.fingerprint import KEYS as FINGERPRINT_KEYS
from teleop.record.fingerprint import fingerprint
from teleop.record.mcap_sink import CHANNELS, PER_TICK_TOPICS, McapSink
from teleop.schema import empty_row, row_dtype
from teleop.robot import Robot

ROOT = Path(__file__).resolve().parents[2]
ARM7 = ROOT / "configs" / "robots" / "arm7.urdf"
MESSY = ROOT / "tests" / "urdf" / "messy.urdf"
RERUN = Path(sys.executable).parent / "rerun"
T0_NS = 1_760_000_000_123_456_789
N = 2000
TARGET_EVERY = 17  # a target every 17th tick (about 60 Hz at 1 kHz)

import mcap.reader as mcap_reader  # noqa: E402
import mcap_ros2.decoder as mcap_ros2_decoder  # noqa: E402
from mcap.exceptions import EndOfFile  # noqa: E402
from mcap.stream_reader import StreamReader  # noqa: E402
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic  # noqa: E402


# ------------------------------------------------------------------------------------------ data
def _unit_quats(rng, n):
    x = rng.normal(size=(n, 4))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def make_rows(robot: Robot, n: int, seed: int = 0, target_every: int = TARGET_EVERY,
              first_tick: int = 0) -> np.ndarray:
    """n plausible rows: q within limits, the ee pose by fk, targets every few ticks from two sessions
    (the second with a multi-byte UTF-8 character), NaN reference/goal before the first target."""
    rng = np.random.default_rng(seed)
    rows = np.zeros(n, row_dtype(robot.nq, robot.nv))
    rows[:] = empty_row(robot.nq, robot.nv)
    k = np.arange(n) + first_tick
    rows["tick"] = k
    rows["deadline_index"] = k + k // 400            # a missed deadline every 400 ticks
    rows["deadline_s"] = 1234.5 + rows["deadline_index"] * 1e-3
    rows["stamp_ns"] = T0_NS + rows["deadline_index"] * 1_000_000
    rows["lateness_s"] = rng.exponential(20e-6, n)
    rows["compute_s"] = rng.exponential(60e-6, n)
    rows["status"] = rng.integers(0, 10, n)
    rows["ctl_mode"] = rng.integers(0, 3, n)
    rows["ref_kind"] = rng.integers(0, 4, n)
    rows["method"] = 3
    rows["iterations"] = rng.integers(1, 5, n)
    has = (k % target_every) == 5
    nt = int(has.sum())
    rows["has_target"] = has
    rows["session"] = np.where(has, np.where(k < first_tick + n // 2, b"3f9c2a71b0de", "sess-\u00e9-b".encode()), b"")
    rows["seq"] = np.where(has, np.cumsum(has) + 100, -1)
    rows["recv_s"] = np.where(has, rows["deadline_s"] - rng.uniform(0, 1e-3, n), np.nan)
    rows["target_mode"] = has & (k > first_tick + n // 2)
    rows["engaged"] = has & (rng.random(n) < 0.9)
    rows["target_p"][has] = rng.normal(0.4, 0.2, (nt, 3))
    rows["target_quat"][has] = _unit_quats(rng, nt)
    first = int(np.argmax(has))
    rows["ref_p"][first:] = rng.normal(0.4, 0.2, (n - first, 3))
    rows["ref_quat"][first:] = _unit_quats(rng, n - first)
    rows["goal_p"][first:] = rows["ref_p"][first:]
    rows["goal_quat"][first:] = rows["ref_quat"][first:]
    rows["err"][first:] = rng.normal(0, 1e-2, (n - first, 6))
    rows["err_pos_m"] = np.linalg.norm(rows["err"][:, :3], axis=1)
    rows["err_rot_rad"] = np.linalg.norm(rows["err"][:, 3:], axis=1)
    for i in range(n):
        q = robot.random_q(rng)
        rows["q"][i] = q
        rows["q_cmd"][i] = robot.integrate(q, rng.normal(0, 1e-3, robot.nv))
        rows["v_cmd"][i] = rng.normal(0, 0.2, robot.nv)
        T = robot.fk(q)
        rows["ee_p"][i] = T.translation
        rows["ee_quat"][i] = pin.Quaternion(T.rotation).coeffs()
    return rows


def make_meta(robot: Robot, **kw) -> dict:
    meta = dict(urdf_text=robot.urdf_text, joint_names=list(robot.joint_names), nq=robot.nq, nv=robot.nv,
                ee_frame=robot.ee_frame, rate_hz=1000.0, method="dls",
                config={"loop": {"rate_hz": 1000.0}, "ik": {"method": "dls", "damping": 0.003}},
                q0=[0.1, -0.2, 1 / 3, -1.5708, 2 ** -40, 1.8675, -0.0][:robot.nq] + [0.0] * max(0, robot.nq - 7),
                seeds={"source": 7, "restarts": 11}, t0_unix_ns=T0_NS)
    meta.update(kw)
    return meta


def write_log(run_dir: Path, robot: Robot, rows: np.ndarray, batches: int = 7, **kw) -> McapSink:
    sink = McapSink(run_dir, make_meta(robot), **kw)
    for b in np.array_split(rows, batches):
        sink.write(b)
        sink.flush()
    sink.close({"drops": 0, "ring_slots": 4096})
    return sink


def read_all(path: Path):
    """{topic: [(log_time, publish_time, sequence, decoded)]}, schemas by topic, metadata by name."""
    msgs = defaultdict(list)
    schemas = {}
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            msgs[channel.topic].append((message.log_time, message.publish_time, message.sequence, decoded,
                                        message.data))
            schemas[channel.topic] = schema
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        summary = reader.get_summary()
    return msgs, schemas, metadata, summary


@pytest.fixture(scope="module")
def arm7():
    return Robot.from_urdf(ARM7, "ee")


@pytest.fixture(scope="module")
def arm7_rows(arm7):
    return make_rows(arm7, N)


@pytest.fixture(scope="module")
def arm7_log(tmp_path_factory, arm7, arm7_rows):
    run = tmp_path_factory.mktemp("run")
    write_log(run, arm7, arm7_rows)
    return run / "run.mcap"


@pytest.fixture(scope="module")
def arm7_read(arm7_log):
    return read_all(arm7_log)


@pytest.fixture(scope="session")
def rerun_cli():
    assert RERUN.exists(), f"no rerun CLI at {RERUN} (it comes with rerun-sdk, a dependency)"
    subprocess.run([str(RERUN), "analytics", "disable"], capture_output=True, timeout=60)
    return str(RERUN)


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _bits(a) -> np.ndarray:
    return np.asarray(a, np.float64).view(np.uint64)


def _same_bits(a, b) -> bool:
    return np.array_equal(_bits(a), _bits(b))


# ------------------------------------------------------------------------------------ counts / order
def test_per_tick_channels_have_exactly_n_messages_in_order(arm7_read, arm7_rows):
    msgs, _, _, summary = arm7_read
    rows = arm7_rows
    has = rows["has_target"] != 0
    expected = {t: N for t in PER_TICK_TOPICS}
    expected |= {"/target_pose": int(has.sum()), "/teleop/input": int(has.sum()),
                 "/tf": int(np.count_nonzero(rows["tick"] % 10 == 0)), "/tf_static": 1, "/robot_description": 1}
    assert {t: len(v) for t, v in msgs.items()} == expected
    assert set(expected) == {t for t, _ in CHANNELS}
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == expected
    for topic in PER_TICK_TOPICS:
        log = np.array([m[0] for m in msgs[topic]], np.int64)
        assert np.array_equal(log, rows["stamp_ns"]), topic                 # in tick order, one per tick
        assert [m[1] for m in msgs[topic]] == list(log)                      # publish time = log time
        assert [m[2] for m in msgs[topic]] == list(range(N))                 # sequence per channel
        assert all(_stamp_ns(m[3].header) == t for m, t in zip(msgs[topic], log))
    ticks = np.array([m[3].tick for m in msgs["/teleop/tick"]])
    assert np.array_equal(ticks, np.arange(N))                               # contiguous executed ticks
    for topic in ("/target_pose", "/teleop/input"):
        assert np.array_equal([m[0] for m in msgs[topic]], rows["stamp_ns"][has])
    assert np.array_equal([m[3].recv_tick for m in msgs["/teleop/input"]], rows["tick"][has])
    assert np.array_equal([m[0] for m in msgs["/tf"]], rows["stamp_ns"][rows["tick"] % 10 == 0])
    assert msgs["/robot_description"][0][0] == msgs["/tf_static"][0][0] == rows["stamp_ns"][0]


def test_file_order_is_log_time_order(arm7_log):
    """Within and across chunks the records are in log-time order (a streaming reader sees ticks in order)."""
    times = [r.log_time for r in StreamReader(str(arm7_log)).records if type(r).__name__ == "Message"]
    assert len(times) > N and times == sorted(times)


# ---------------------------------------------------------------------------------- decoded values
def test_decoded_values_are_bit_exact(arm7_read, arm7_rows, arm7):
    msgs, _, _, _ = arm7_read
    rows = arm7_rows
    has = rows["has_target"] != 0
    names = list(arm7.joint_names)

    js = msgs["/joint_states"]
    assert all(m[3].name == names and m[3].header.frame_id == "" for m in js)
    assert _same_bits([m[3].position for m in js], rows["q"])
    assert all(len(m[3].velocity) == 0 and len(m[3].effort) == 0 for m in js)
    jc = msgs["/joint_command"]
    assert all(m[3].name == names for m in jc)
    assert _same_bits([m[3].position for m in jc], rows["q_cmd"])
    assert _same_bits([m[3].velocity for m in jc], rows["v_cmd"])

    def poses(topic):
        ms = [m[3] for m in msgs[topic]]
        assert all(m.header.frame_id == "link0" for m in ms)
        p = [[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in ms]
        q = [[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w] for m in ms]
        return np.array(p), np.array(q)

    for topic, pf, qf, sel in (("/ee_pose", "ee_p", "ee_quat", slice(None)),
                               ("/reference_pose", "ref_p", "ref_quat", slice(None)),
                               ("/target_pose", "target_p", "target_quat", has)):
        p, q = poses(topic)
        assert _same_bits(p, rows[pf][sel]) and _same_bits(q, rows[qf][sel]), topic
    assert np.isnan(poses("/reference_pose")[0][0]).all()  # NaN before the first target, kept as is

    err = [m[3] for m in msgs["/ik/error"]]
    assert all(m.header.frame_id == "ee" for m in err)
    lin = [[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z] for m in err]
    ang = [[m.twist.angular.x, m.twist.angular.y, m.twist.angular.z] for m in err]
    assert _same_bits(lin, rows["err"][:, :3]) and _same_bits(ang, rows["err"][:, 3:])

    tk = [m[3] for m in msgs["/teleop/tick"]]
    for f in ("tick", "deadline_index", "status", "ctl_mode", "ref_kind", "method", "iterations"):
        assert np.array_equal([getattr(m, f) for m in tk], rows[f]), f
    for f in ("deadline_s", "lateness_s", "compute_s", "err_pos_m", "err_rot_rad"):
        assert _same_bits([getattr(m, f) for m in tk], rows[f]), f
    assert [m.has_target for m in tk] == list(has)
    assert _same_bits([[m.goal.position.x, m.goal.position.y, m.goal.position.z] for m in tk], rows["goal_p"])
    assert _same_bits([[m.goal.orientation.x, m.goal.orientation.y, m.goal.orientation.z, m.goal.orientation.w]
                       for m in tk], rows["goal_quat"])

    inp = [m[3] for m in msgs["/teleop/input"]]
    r = rows[has]
    assert [m.session.encode() for m in inp] == list(r["session"])
    assert {m.session for m in inp} == {"3f9c2a71b0de", "sess-\u00e9-b"}
    assert np.array_equal([m.seq for m in inp], r["seq"])
    assert _same_bits([m.recv_s for m in inp], r["recv_s"])
    assert np.array_equal([m.mode for m in inp], r["target_mode"])
    assert [m.engaged for m in inp] == list(r["engaged"] != 0)
    assert _same_bits([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in inp], r["target_p"])
    assert _same_bits([[m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
                       for m in inp], r["target_quat"])

    assert msgs["/robot_description"][0][3].data == arm7.urdf_text


def test_tf_matches_pinocchio(arm7_read, arm7_rows, arm7):
    """/tf: each moving joint's parent link -> child link transform at the measured q (Pinocchio's
    oMf[parent]^-1 oMf[child]); /tf_static: the fixed joints."""
    msgs, _, _, _ = arm7_read
    model, data = arm7.model, arm7.model.createData()
    fid = {f.name: i for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY}
    rows = arm7_rows[arm7_rows["tick"] % 10 == 0]
    expect_edges = [(f"link{i}", f"link{i + 1}") for i in range(7)]
    for (log, _, _, m, _), row in zip(msgs["/tf"], rows):
        assert [(t.header.frame_id, t.child_frame_id) for t in m.transforms] == expect_edges
        pin.framesForwardKinematics(model, data, row["q"])
        for t in m.transforms:
            assert _stamp_ns(t.header) == log == row["stamp_ns"]
            T = data.oMf[fid[t.header.frame_id]].inverse() * data.oMf[fid[t.child_frame_id]]
            tr, rq = t.transform.translation, t.transform.rotation
            assert np.allclose([tr.x, tr.y, tr.z], T.translation, atol=1e-12)
            R = pin.Quaternion(rq.w, rq.x, rq.y, rq.z).toRotationMatrix()
            assert np.allclose(R, T.rotation, atol=1e-12) and rq.w >= 0
    st = msgs["/tf_static"][0][3].transforms
    assert [(t.header.frame_id, t.child_frame_id) for t in st] == [("link7", "flange"), ("flange", "ee")]
    assert np.isclose(st[0].transform.translation.z, 0.107) and np.isclose(st[1].transform.translation.z, 0.1034)


# ------------------------------------------------------------------ our CDR == mcap-ros2-support's
def _header(stamp, frame=""):
    return {"stamp": {"sec": int(stamp) // 1_000_000_000, "nanosec": int(stamp) % 1_000_000_000}, "frame_id": frame}


def _pose(p, q):
    return {"position": dict(zip("xyz", map(float, p))), "orientation": dict(zip("xyzw", map(float, q)))}


def test_bulk_cdr_equals_mcap_ros2_bytes(arm7_read, arm7_rows, arm7):
    """For every message in the file: the bytes mcap-ros2-support's encoder makes from the row's values
    (dicts built here, not from our decoder) equal ours."""
    msgs, schemas, _, _ = arm7_read
    rows = arm7_rows
    has = rows["has_target"] != 0
    names = list(arm7.joint_names)
    enc = {}
    for topic, schema in schemas.items():
        assert schema.encoding == "ros2msg" and schema.data.decode() == cdr.schema_text(schema.name)
        enc[topic] = serialize_dynamic(schema.name, schema.data.decode())[schema.name]

    def check(topic, dicts):
        ours = [m[4] for m in msgs[topic]]
        assert len(ours) == len(dicts)
        for i, (b, d) in enumerate(zip(ours, dicts)):
            assert b == enc[topic](d), (topic, i)

    st = rows["stamp_ns"]
    check("/joint_states", [{"header": _header(s), "name": names, "position": list(map(float, q)),
                             "velocity": [], "effort": []} for s, q in zip(st, rows["q"])])
    check("/joint_command", [{"header": _header(s), "name": names, "position": list(map(float, q)),
                              "velocity": list(map(float, v)), "effort": []}
                             for s, q, v in zip(st, rows["q_cmd"], rows["v_cmd"])])
    check("/ee_pose", [{"header": _header(s, "link0"), "pose": _pose(p, q)}
                       for s, p, q in zip(st, rows["ee_p"], rows["ee_quat"])])
    check("/reference_pose", [{"header": _header(s, "link0"), "pose": _pose(p, q)}
                              for s, p, q in zip(st, rows["ref_p"], rows["ref_quat"])])
    check("/target_pose", [{"header": _header(r["stamp_ns"], "link0"), "pose": _pose(r["target_p"], r["target_quat"])}
                           for r in rows[has]])
    check("/ik/error", [{"header": _header(s, "ee"), "twist": {"linear": dict(zip("xyz", map(float, e[:3]))),
                                                               "angular": dict(zip("xyz", map(float, e[3:])))}}
                        for s, e in zip(st, rows["err"])])
    check("/teleop/tick", [{"header": _header(r["stamp_ns"], "link0"), **{f: r[f].item() for f in (
        "tick", "deadline_index", "deadline_s", "lateness_s", "compute_s", "status", "ctl_mode", "ref_kind",
        "method", "iterations", "err_pos_m", "err_rot_rad")}, "has_target": bool(r["has_target"]),
        "goal": _pose(r["goal_p"], r["goal_quat"])} for r in rows])
    check("/teleop/input", [{"header": _header(r["stamp_ns"], "link0"), "session": r["session"].decode(),
                             "seq": int(r["seq"]), "recv_s": float(r["recv_s"]), "recv_tick": int(r["tick"]),
                             "mode": int(r["target_mode"]), "engaged": bool(r["engaged"]),
                             "pose": _pose(r["target_p"], r["target_quat"])} for r in rows[has]])
    check("/robot_description", [{"data": arm7.urdf_text}])
    # TF: transforms from the decoded message (values checked against Pinocchio above), bytes from
    # mcap-ros2-support
    for topic in ("/tf", "/tf_static"):
        check(topic, [{"transforms": [{"header": _header(_stamp_ns(t.header), t.header.frame_id),
                                       "child_frame_id": t.child_frame_id,
                                       "transform": {"translation": vars_xyz(t.transform.translation),
                                                     "rotation": vars_xyzw(t.transform.rotation)}}
                                      for t in m[3].transforms]} for m in msgs[topic]])


def vars_xyz(v):
    return {"x": v.x, "y": v.y, "z": v.z}


def vars_xyzw(v):
    return {"x": v.x, "y": v.y, "z": v.z, "w": v.w}


def test_codecs_against_mcap_ros2_edge_cases():
    """Unit level: empty joint lists, long frame ids (alignment after odd string lengths), empty sessions."""
    rng = np.random.default_rng(3)
    st = np.array([0, 1, 999_999_999, 1_000_000_000, T0_NS])
    for names in ([], ["a"], ["j1", "joint_22", "xyz"], ["n" * k for k in range(1, 9)]):
        for vel in (False, True):
            c = cdr.JointStateCodec(names, frame_id="f" * len(names), with_velocity=vel)
            k = len(names)
            pos, v = rng.normal(size=(len(st), k)), rng.normal(size=(len(st), k))
            b = c.pack(st, pos, v)
            e = serialize_dynamic(c.schema_name, c.schema)[c.schema_name]
            for i, s in enumerate(st):
                d = {"header": _header(s, "f" * len(names)), "name": names, "position": list(pos[i]),
                     "velocity": list(v[i]) if vel else [], "effort": []}
                assert b[i].tobytes() == e(d)
    for frame in ("", "a", "abc", "world_frame_7"):
        c = cdr.PoseStampedCodec(frame)
        p, q = rng.normal(size=(5, 3)), rng.normal(size=(5, 4))
        b = c.pack(st, p, q)
        e = serialize_dynamic(c.schema_name, c.schema)[c.schema_name]
        assert all(b[i].tobytes() == e({"header": _header(s, frame), "pose": _pose(p[i], q[i])})
                   for i, s in enumerate(st))
    c = cdr.InputCodec("w")
    rows = np.zeros(3, row_dtype(1, 1))
    rows["session"] = [b"", b"x", b"y" * 32]
    rows["stamp_ns"] = st[:3]
    b, widths = c.pack(rows)
    e = serialize_dynamic(c.schema_name, c.schema)[c.schema_name]
    for i, r in enumerate(rows):
        d = {"header": _header(r["stamp_ns"], "w"), "session": r["session"].decode(), "seq": 0, "recv_s": 0.0,
             "recv_tick": 0, "mode": 0, "engaged": False, "pose": _pose(np.zeros(3), np.zeros(4))}
        assert b[i, :widths[i]].tobytes() == e(d)
    assert cdr.sanitize_sessions(np.array(["ab\u00e9".encode()[:3]], "S32"))[0] == b"ab"


def test_schema_texts_parse_with_mcap_ros2():
    for name in ("sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TwistStamped",
                 "tf2_msgs/msg/TFMessage", "std_msgs/msg/String", "teleop_msgs/msg/Tick", "teleop_msgs/msg/Input"):
        text = cdr.schema_text(name)
        assert name in generate_dynamic(name, text)
        assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in text or name == "std_msgs/msg/String"


# -------------------------------------------------------------------------------------- metadata
def test_metadata_records(arm7_read, arm7):
    _, _, md, summary = arm7_read
    assert set(md) == {"teleop", "fingerprint", "recorder"}
    t = {k: json.loads(v) for k, v in md["teleop"].items()}
    meta = make_meta(arm7)
    assert t["config"] == meta["config"] and t["seeds"] == meta["seeds"]
    assert t["method"] == "dls" and t["rate_hz"] == 1000.0 and t["nq"] == 7 and t["nv"] == 7
    assert t["joint_names"] == arm7.joint_names and t["ee_frame"] == "ee" and t["root_frame"] == "link0"
    import hashlib
    assert t["urdf_sha256"] == hashlib.sha256(arm7.urdf_text.encode()).hexdigest()
    q0 = np.array(meta["q0"], "<f8")
    assert _same_bits(t["q0"], q0)                                           # JSON repr floats: exact
    assert _same_bits(np.frombuffer(bytes.fromhex(t["q0_f64_hex"]), "<f8"), q0)
    assert np.signbit(t["q0"][6])                                            # even -0.0
    assert t["t0_unix_ns"] == T0_NS and t["tf_every"] == 10
    assert t["tf_joints"] == [f"joint{i}" for i in range(1, 8)] and t["tf_static_joints"] == ["flange_joint", "ee_joint"]
    assert t["status_codes"]["0"] == "ok" and t["methods"][3] == "dls"
    fp = {k: json.loads(v) for k, v in md["fingerprint"].items()}
    assert set(fp) == set(FINGERPRINT_KEYS)
    rec = {k: json.loads(v) for k, v in md["recorder"].items()}
    assert rec["rows_written"] == N and rec["rows_lost"] == 0 and rec["drops"] == 0 and rec["ring_slots"] == 4096
    assert rec["first_tick"] == 0 and rec["last_tick"] == N - 1 and rec["ticks_missing"] == 0
    assert summary.statistics.metadata_count == 3 and len(summary.metadata_indexes) == 3


def test_fingerprint_keys():
    fp = fingerprint()
    assert set(fp) == set(FINGERPRINT_KEYS)
    assert set(fp["packages"]) >= {"numpy", "pin", "placo", "mcap", "rerun-sdk", "teleop"}
    assert fp["packages"]["numpy"] == np.__version__ and fp["packages"]["mcap"] == "1.6.0"
    assert fp["python"] and fp["platform"] and fp["os_kernel"] and fp["ik_kernel"] in ("compiled", "numpy")
    if Path("/proc/cpuinfo").exists():
        assert fp["cpu_model"] and fp["cpu_flags"]
    assert fp["blas"] is None or isinstance(fp["blas"], dict)
    from teleop.control.safety import ARITHMETIC_VERSION
    assert fp["arithmetic_version"] == ARITHMETIC_VERSION
    json.dumps(fp)


def test_fingerprint_names_the_kernels_openblas_picked_at_runtime():
    """numpy's OpenBLAS (a DYNAMIC_ARCH build) picks its kernels per CPU, and two choices can round differently
    with the same build: the fingerprint's blas_core is that choice, as OPENBLAS_CORETYPE overrides it."""
    import platform
    import re

    assert "openblas" in json.dumps(fingerprint()["blas"]).lower()  # numpy's wheels, as `make setup` installs
    code = "from teleop.record.fingerprint import fingerprint; print('blas_core', fingerprint()['blas_core'])"
    generic = {"x86_64": "Prescott", "aarch64": "ARMV8"}[platform.machine()]  # the baseline kernels
    cores = []
    for override in (None, generic):
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
        env["OPENBLAS_VERBOSE"] = "2"  # OpenBLAS itself prints "Core: NAME" when it loads
        if override:
            env["OPENBLAS_CORETYPE"] = override
        p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        said = re.findall(r"^Core: (\S+)$", p.stdout + p.stderr, re.M)
        got = re.findall(r"^blas_core (\S+)$", p.stdout, re.M)
        assert len(said) == 1 and got == said, p.stdout + p.stderr
        cores.append(got[0])
    assert cores[0] != cores[1], cores  # this CPU's kernels are not the baseline ones


# ----------------------------------------------------------------------------------------- rerun
def test_rerun_mcap_check(arm7_log, rerun_cli):
    for extra in ([], ["--full"]):
        r = subprocess.run([rerun_cli, "mcap", "check", *extra, str(arm7_log)], capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stdout + r.stderr
        status = [ln.split()[0] for ln in r.stdout.splitlines() if ln.strip().startswith(("ok", "warn", "error"))]
        assert status and set(status) == {"ok"}, r.stdout


def test_rerun_convert_verify_and_robot_moves(arm7_log, rerun_cli, arm7, arm7_rows, tmp_path):
    rrd = tmp_path / "run.rrd"
    r = subprocess.run([rerun_cli, "mcap", "convert", str(arm7_log), "-o", str(rrd)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([rerun_cli, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    from rerun.chunk import RrdReader
    entities = set()
    tf = defaultdict(list)      # child frame -> [(log time, quaternion)]
    urdf_texts = []
    ticks = []                  # our own message, decoded by rerun's ros2 reflection from the schema
    for ch in RrdReader(rrd).stream():
        entities.add(ch.entity_path)
        rb = ch.to_record_batch()
        cols = rb.schema.names
        if ch.entity_path == "/tf" and "Transform3D:child_frame" in cols:
            for child, t, q in zip(rb.column("Transform3D:child_frame").to_pylist(),
                                   rb.column("message_log_time").cast("int64").to_pylist(),
                                   rb.column("Transform3D:quaternion").to_pylist()):
                tf[child[0]].append((t, tuple(q[0])))
        if ch.entity_path == "/robot_description" and "TextDocument:text" in cols:
            urdf_texts += rb.column("TextDocument:text").to_pylist()
        if ch.entity_path == "/teleop/tick" and "teleop_msgs.msg.Tick:message" in cols:
            ticks += [m[0]["tick"] for m in rb.column("teleop_msgs.msg.Tick:message").to_pylist()]
    assert "/arm7" in entities                       # the URDF decoder built the robot from /robot_description
    assert sorted(ticks) == list(range(N))
    assert [t[0] if isinstance(t, list) else t for t in urdf_texts] == [arm7.urdf_text]
    n_tf = int(np.count_nonzero(arm7_rows["tick"] % 10 == 0))
    assert set(tf) == {f"link{i}" for i in range(1, 8)}
    for child, series in tf.items():                 # every joint: one transform per /tf message, moving
        assert len(series) == n_tf, child
        assert len({t for t, _ in series}) == n_tf
        assert len({q for _, q in series}) > n_tf // 2, child


# ----------------------------------------------------------------------------------- crash safety
def test_streaming_reader_recovers_everything_up_to_the_last_flush(tmp_path, arm7, arm7_rows):
    """A copy of the file taken after a flush and before close() (what a SIGKILL leaves): a streaming
    reader gets every message of the flushed rows, none garbled; the rows written after the flush are
    not there (nor half there)."""
    sink = McapSink(tmp_path / "run", make_meta(arm7), chunk_rows=100_000)
    flushed = 1500
    for b in np.array_split(arm7_rows[:flushed], 6):
        sink.write(b)
        sink.flush()
    sink.write(arm7_rows[flushed:])                  # queued, not flushed
    crash = tmp_path / "crash.mcap"
    shutil.copyfile(sink.path, crash)
    sink.close()

    rows = arm7_rows[:flushed]
    dec = mcap_ros2_decoder.DecoderFactory()
    schemas, channels = {}, {}
    got = defaultdict(list)
    with open(crash, "rb") as f:
        reader = StreamReader(f)
        records = reader.records
        with pytest.raises(Exception):               # the file ends where the footer would be: EOF
            for r in records:
                kind = type(r).__name__
                if kind == "Schema":
                    schemas[r.id] = r
                elif kind == "Channel":
                    channels[r.id] = r
                elif kind == "Message":
                    ch = channels[r.channel_id]
                    got[ch.topic].append(dec.decoder_for(ch.message_encoding, schemas[ch.schema_id])(r.data))
                assert kind not in ("Footer", "DataEnd")
    for topic in PER_TICK_TOPICS:
        assert len(got[topic]) == flushed
        assert [_stamp_ns(m.header) for m in got[topic]] == list(rows["stamp_ns"])
    assert [m.tick for m in got["/teleop/tick"]] == list(range(flushed))
    assert _same_bits([m.position for m in got["/joint_states"]], rows["q"])
    assert len(got["/teleop/input"]) == int(np.count_nonzero(rows["has_target"]))

    from teleop.info import info
    d = info(crash)
    assert not d["finalized"] and not d["truncated"] and d["ticks"] == flushed and d["drops"] is None
    assert d["channels"]["/joint_states"]["messages"] == flushed
    d = info(sink.path)
    assert d["finalized"] and d["ticks"] == N


def test_torn_file_yields_only_whole_messages(tmp_path, arm7, arm7_rows):
    """Cut the file at arbitrary byte offsets (a write torn by a crash): what a streaming reader yields
    before it stops at the end of the data is whole, correct messages, exactly those of the chunks that end
    before the cut (counted from the whole file's chunk index); info() reports the complete chunks."""
    sink = write_log(tmp_path / "run", arm7, arm7_rows[:600], batches=6)
    data = sink.path.read_bytes()
    stamps = set(arm7_rows["stamp_ns"][:600].tolist())
    chunks = []  # (end offset, messages) of each chunk, from the finalized file's summary
    for ci in mcap_reader.make_reader(io.BytesIO(data)).get_summary().chunk_indexes:
        end = ci.chunk_start_offset + ci.chunk_length
        k, inside = 0, StreamReader(io.BytesIO(data[ci.chunk_start_offset:end]), skip_magic=True).records
        with pytest.raises(EndOfFile):  # the chunk record alone: read whole, then the end of the data
            for r in inside:
                k += type(r).__name__ == "Message"
        chunks.append((end, k))
    assert len(chunks) == 6 and all(k > 0 for _, k in chunks)
    whole = set()
    for cut in np.random.default_rng(1).integers(200, len(data), 12):
        torn = data[:cut]
        dec = mcap_ros2_decoder.DecoderFactory()
        schemas, channels, n = {}, {}, 0
        # the reader stops only at the end of the data: no byte left for the next record (EndOfFile) or fewer
        # than a fixed-size field needs (struct.error, a record cut inside its header or its fields)
        with pytest.raises((EndOfFile, struct.error)):
            for r in StreamReader(io.BytesIO(torn)).records:
                kind = type(r).__name__
                if kind == "Schema":
                    schemas[r.id] = r
                elif kind == "Channel":
                    channels[r.id] = r  # (was r.channel_id: an AttributeError the old except swallowed)
                elif kind == "Message":
                    ch = channels[r.channel_id]
                    m = dec.decoder_for(ch.message_encoding, schemas[ch.schema_id])(r.data)
                    if hasattr(m, "header"):
                        assert _stamp_ns(m.header) in stamps
                    n += 1
        assert n == sum(k for end, k in chunks if end <= cut), cut
        whole.add(sum(end <= cut for end, _ in chunks))
        p = tmp_path / "torn.mcap"
        p.write_bytes(torn)
        from teleop.info import info
        d = info(p)
        assert not d["finalized"]
        assert d["ticks"] % 100 == 0 and d["ticks"] <= 600     # whole chunks of 100 rows only
    assert len(whole) >= 4  # the cuts keep different numbers of whole chunks


def test_write_failure_is_reported_and_counted(tmp_path):
    """A full disk (RLIMIT_FSIZE in a child process): a clear OSError naming the file, lost rows counted,
    the file cut back to its last whole chunk (a valid prefix)."""
    script = textwrap.dedent(f"""
        import resource, sys, json
        sys.path.insert(0, {str(ROOT / 'tests' / 'unit')!r})
        from test_mcap_sink import make_rows, make_meta
        from teleop.robot import Robot
        from teleop.record.mcap_sink import McapSink
        robot = Robot.from_urdf({str(ARM7)!r}, "ee")
        rows = make_rows(robot, 3000)
        sink = McapSink({str(tmp_path / 'run')!r}, make_meta(robot), compression=None)
        resource.setrlimit(resource.RLIMIT_FSIZE, (1_500_000, 1_500_000))
        errors = []
        for b in range(0, 3000, 300):
            try:
                sink.write(rows[b:b + 300]); sink.flush()
            except OSError as e:
                errors.append(str(e))
        sink.close()
        print(json.dumps({{"errors": errors, "lost": sink.rows_lost, "written": sink.rows_written}}))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(out["errors"]) == 1 and "run.mcap" in out["errors"][0] and "rows lost" in out["errors"][0]
    assert out["written"] > 0 and out["written"] + out["lost"] == 3000
    from teleop.info import info
    d = info(tmp_path / "run")
    assert not d["finalized"] and not d["truncated"] and d["ticks"] == out["written"]


# --------------------------------------------------------------------------------- other robots
def test_continuous_joint_robot(tmp_path):
    """nq != nv (a continuous joint): JointState position holds its angle atan2(sin, cos); /tf still
    matches Pinocchio; frozen joints go to /tf_static."""
    robot = Robot.from_urdf(MESSY, "tool")
    assert robot.nq == robot.nv + 1
    rows = make_rows(robot, 300)
    sink = write_log(tmp_path / "run", robot, rows, batches=3, tf_every=7)
    msgs, _, md, _ = read_all(sink.path)
    assert {t: len(msgs[t]) for t in PER_TICK_TOPICS} == {t: 300 for t in PER_TICK_TOPICS}
    pos = np.array([m[3].position for m in msgs["/joint_states"]])
    assert pos.shape == (300, robot.nv) and [m[3].name for m in msgs["/joint_states"]][0] == robot.joint_names
    assert np.array_equal(pos[:, 0], np.arctan2(rows["q"][:, 1], rows["q"][:, 0]))
    assert _same_bits(pos[:, 1:], rows["q"][:, 2:])
    assert len(msgs["/tf"]) == int(np.count_nonzero(rows["tick"] % 7 == 0))
    model, data = robot.model, robot.model.createData()
    fid = {f.name: i for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY}
    for (_, _, _, m, _), row in zip(msgs["/tf"], rows[rows["tick"] % 7 == 0]):
        pin.framesForwardKinematics(model, data, row["q"])
        for t in m.transforms:
            T = data.oMf[fid[t.header.frame_id]].inverse() * data.oMf[fid[t.child_frame_id]]
            tr, rq = t.transform.translation, t.transform.rotation
            assert np.allclose([tr.x, tr.y, tr.z], T.translation, atol=1e-12)
            assert np.allclose(pin.Quaternion(rq.w, rq.x, rq.y, rq.z).toRotationMatrix(), T.rotation, atol=1e-12)
    static = {(t.header.frame_id, t.child_frame_id) for t in msgs["/tf_static"][0][3].transforms}
    assert static == {("world", "base"), ("tool", "finger_a"), ("tool", "finger_b"), ("base", "camera")}
    assert json.loads(md["teleop"]["root_frame"]) == "world"
    assert msgs["/ee_pose"][0][3].header.frame_id == "world"


def test_error_frame_follows_the_task(tmp_path, arm7, arm7_rows):
    sink = McapSink(tmp_path / "r", make_meta(arm7, task="position"))
    sink.write(arm7_rows[:20])
    sink.close()
    msgs, _, md, _ = read_all(sink.path)
    assert {m[3].header.frame_id for m in msgs["/ik/error"]} == {"link0"}
    assert json.loads(md["teleop"]["task"]) == "position" and json.loads(md["teleop"]["error_frame"]) == "link0"


def test_sink_rejects_bad_input(tmp_path, arm7, arm7_rows):
    with pytest.raises(ValueError, match="meta lacks"):
        McapSink(tmp_path, {"urdf_text": arm7.urdf_text})
    with pytest.raises(ValueError, match="does not match"):
        McapSink(tmp_path, make_meta(arm7, joint_names=["a"]))
    sink = McapSink(tmp_path / "r", make_meta(arm7))
    with pytest.raises(ValueError, match="dtype"):
        sink.write(np.zeros(3, row_dtype(2, 2)))
    sink.write(arm7_rows[10:20])
    sink.flush()
    sink.write(arm7_rows[5:8])
    with pytest.raises(ValueError, match="increasing tick"):
        sink.flush()
    sink.write(arm7_rows[3:4])
    with pytest.raises(ValueError, match="increasing tick"):
        sink.close()                                 # raises, but the file is finalized
    from teleop.info import info
    d = info(sink.path)
    assert d["finalized"] and d["ticks"] == 10 and d["first_tick"] == 10
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(OSError):                     # the run folder cannot be made (even as root)
        McapSink(blocker / "run", make_meta(arm7))
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):               # an unwritable folder (not for root)
            with pytest.raises(PermissionError):
                McapSink(ro, make_meta(arm7))
    finally:
        ro.chmod(0o700)


def test_info(arm7_log, arm7_rows):
    from teleop.info import format_info, info
    d = info(arm7_log)
    rows = arm7_rows
    assert d["finalized"] and d["ticks"] == N and d["first_tick"] == 0 and d["last_tick"] == N - 1
    assert d["ticks_missing"] == 0 and d["drops"] == 0 and d["rows_lost"] == 0
    assert d["deadlines_missed"] == int(rows["deadline_index"][-1] - rows["deadline_index"][0] + 1 - N)
    assert d["duration_s"] == (rows["stamp_ns"][-1] - rows["stamp_ns"][0]) / 1e9
    assert d["channels"]["/joint_states"] == {"schema": "sensor_msgs/msg/JointState", "messages": N}
    assert d["channels"]["/teleop/input"]["messages"] == int(rows["has_target"].sum())
    assert d["lateness_us"]["max"] == pytest.approx(rows["lateness_s"].max() * 1e6)
    assert d["lateness_us"]["p99"] == pytest.approx(np.percentile(rows["lateness_s"], 99) * 1e6)
    names = json.loads(json.dumps(d["teleop"]["status_codes"]))
    u, c = np.unique(rows["status"], return_counts=True)
    assert d["status_counts"] == {names[str(k)]: int(n) for k, n in zip(u, c)}
    goal = np.isfinite(rows["goal_p"][:, 0])
    assert d["error_pos_m"]["max"] == rows["err_pos_m"][goal].max()
    assert d["method"] == "dls" and d["rate_hz"] == 1000.0
    assert set(d["fingerprint"]) == set(FINGERPRINT_KEYS)
    text = format_info(d)
    assert "ticks 2000" in text and "/teleop/tick" in text and "drops      0" in text
    json.dumps(d)


# --------------------------------------------------------------------------------- throughput
def test_throughput_report(tmp_path, arm7, arm7_rows, capsys):
    """Offline writer throughput with bulk chunks (printed, not asserted: timing is not a test)."""
    reps = 25
    rows = np.concatenate([arm7_rows] * reps)
    rows["tick"] = np.arange(len(rows))
    rows["stamp_ns"] = T0_NS + rows["tick"] * 1_000_000
    report = []
    for label, batch, flush in (("bulk chunks (4096 rows)", 4096, False), ("flush every 250 rows", 250, True)):
        sink = McapSink(tmp_path / label.split()[0], make_meta(arm7))
        t = time.perf_counter()
        for i in range(0, len(rows), batch):
            sink.write(rows[i:i + batch])
            if flush:
                sink.flush()
        sink.close()
        dt = time.perf_counter() - t
        size = sink.path.stat().st_size
        report.append(f"McapSink {label}: {len(rows) / dt:,.0f} ticks/s, {size / len(rows):.0f} bytes/tick "
                      f"({sink.chunks_written} chunks)")
        assert sink.rows_written == len(rows)
        from teleop.info import info
        d = info(sink.path)
        assert d["ticks"] == len(rows) and d["ticks_missing"] == 0
        assert {t: c["messages"] for t, c in d["channels"].items() if t in PER_TICK_TOPICS} == \
            {t: len(rows) for t in PER_TICK_TOPICS}
        assert d["channels"]["/robot_description"]["messages"] == d["channels"]["/tf_static"]["messages"] == 1
    with capsys.disabled():
        print("\n" + "\n".join(report))
