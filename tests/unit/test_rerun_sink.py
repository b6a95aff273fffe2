"""RerunSink: real recordings of arm7 (and the messy URDF) read back with Rerun's own tools.

`rerun rrd verify` accepts the file; the recording read back with rerun.chunk.RrdReader holds the robot
model, per-joint transforms on /tf for every tick on both timelines (equal to Rerun's own
UrdfJoint.compute_transform, and composing to Pinocchio's end-effector pose), the frames, every series
sample and the blueprint. No viewer is spawned and no connection is made (guarded below); the cost per
tick of write() is printed, never asserted.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pyarrow as pa
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader
from rerun.urdf import UrdfTree

from teleop.control.controller import Status
from teleop.pose import quat_mul
from teleop.record.rerun_sink import RerunSink
from teleop.schema import empty_row
from teleop.robot import Robot

ROOT = Path(__file__).resolve().parents[2]
ARM7 = ROOT / "configs" / "robots" / "arm7.urdf"
MESSY = ROOT / "tests" / "urdf" / "messy.urdf"
RERUN = shutil.which("rerun", path=str(Path(rr.__file__).parents[4] / "bin")) or shutil.which("rerun")
STAMP0 = 1_750_000_000_123_456_789  # ns since the epoch, not round: the time column must keep every ns
N = 2000
BATCHES = (1, 249, 300, 450, 500, 500)  # uneven; status changes on and between batch boundaries
SERIES = ("/series/error/position_m", "/series/error/rotation_rad", "/series/timing/lateness_us",
          "/series/timing/compute_us", "/series/status/code", "/series/status/iterations",
          "/series/status/ctl_mode")


@pytest.fixture(autouse=True)
def no_viewer_no_network(monkeypatch):
    """Any attempt to spawn a viewer or open a gRPC connection fails the test."""
    def refuse(*_a, **_k):
        raise AssertionError("a test tried to spawn a viewer or connect")
    for name in ("spawn", "connect_grpc", "serve_grpc", "GrpcSink"):
        monkeypatch.setattr(rr, name, refuse)
    for name in ("spawn", "connect_grpc", "serve_grpc"):
        monkeypatch.setattr(rr.RecordingStream, name, refuse)


# ---------------------------------------------------------------------- rows
def quat_xyzw(R) -> np.ndarray:
    return pin.Quaternion(np.asarray(R)).coeffs().copy()  # Pinocchio's coeffs() are (x, y, z, w)


def make_rows(robot: Robot, n: int, seed: int = 0) -> np.ndarray:
    """n tick rows of a moving arm: q sinusoids within the limits (continuous joints as cos/sin), the
    ee pose from Pinocchio, a target every 20 ticks from tick 100, reference/goal finite from tick 100."""
    rng = np.random.default_rng(seed)
    rows = np.repeat(empty_row(robot.nq, robot.nv)[None], n)
    k = np.arange(n)
    t = k * 1e-3
    rows["tick"] = k
    rows["deadline_index"] = k + (k // 700)
    rows["deadline_s"] = 100.0 + t
    rows["stamp_ns"] = STAMP0 + k * 1_000_000
    qs = np.empty((n, robot.nq))
    phase = rng.uniform(0, 2 * np.pi, robot.model.njoints)
    for j in range(1, robot.model.njoints):
        jm = robot.model.joints[j]
        wave = np.sin(2 * np.pi * 0.7 * t + phase[j])
        if jm.nq == 2:
            a = np.pi * wave
            qs[:, jm.idx_q], qs[:, jm.idx_q + 1] = np.cos(a), np.sin(a)
        elif robot.bounded[jm.idx_q]:
            lo, hi = robot.lower[jm.idx_q], robot.upper[jm.idx_q]
            qs[:, jm.idx_q] = 0.5 * (lo + hi) + 0.45 * (hi - lo) * wave
        else:
            qs[:, jm.idx_q] = 2.5 * wave
    rows["q"] = qs
    rows["q_cmd"] = qs + 1e-4
    rows["v_cmd"] = 0.01
    for i in range(n):
        T = robot.fk(qs[i])
        rows["ee_p"][i] = T.translation
        rows["ee_quat"][i] = quat_xyzw(T.rotation)
    live = k >= 100
    rows["ref_p"][live] = rows["ee_p"][live] + 0.01
    rows["ref_quat"][live] = rows["ee_quat"][live]
    rows["goal_p"][live] = rows["ee_p"][live] + 0.02
    rows["goal_quat"][live] = rows["ee_quat"][live]
    has = live & (k % 20 == 0)
    rows["has_target"] = has
    rows["seq"] = np.where(has, k // 20, -1)
    rows["target_p"][has] = rows["ee_p"][has] + 0.03
    rows["target_quat"][has] = rows["ee_quat"][has]
    rows["lateness_s"] = rng.uniform(1e-6, 60e-6, n)
    rows["compute_s"] = rng.uniform(5e-6, 40e-6, n)
    rows["err_pos_m"] = rng.uniform(0, 1e-3, n)
    rows["err_rot_rad"] = rng.uniform(0, 1e-2, n)
    rows["iterations"] = 1 + k % 3
    status = np.full(n, int(Status.HALTED))
    status[k >= 100] = int(Status.INTERPOLATED)
    status[k >= 250] = int(Status.OK)             # on a batch boundary
    status[(k >= 777) & (k < 1000)] = int(Status.VELOCITY_CLAMPED)
    status[k >= 1000] = int(Status.OK)            # on a batch boundary
    status[k >= 1600] = int(Status.STALE_HOLD)
    rows["status"] = status
    rows["ctl_mode"] = np.where(status == int(Status.STALE_HOLD), 1, np.where(status == int(Status.HALTED), 2, 0))
    rows["method"] = 3
    return rows


def meta_for(robot: Robot, **extra) -> dict:
    return dict(urdf_text=robot.urdf_text, joint_names=robot.joint_names, nq=robot.nq, nv=robot.nv,
                ee_frame=robot.ee_frame, rate_hz=1000.0, method="dls", config={"loop": {"rate_hz": 1000.0}},
                q0=robot.middle(), **extra)


def record(tmp_path: Path, robot: Robot, rows: np.ndarray, batches=BATCHES, **kw) -> Path:
    sink = RerunSink(tmp_path, meta_for(robot), **kw)
    start = 0
    for size in batches:
        sink.write(rows[start:start + size])
        start += size
        sink.flush()
    assert start == len(rows)
    sink.close()
    sink.close()  # idempotent
    return tmp_path / "run.rrd"


# ---------------------------------------------------------------------- reading back
class Recording:
    """An .rrd read with rerun.chunk.RrdReader: per entity, its static and temporal rows."""

    def __init__(self, path: Path):
        reader = RrdReader(path)
        self.blueprints = reader.blueprints()
        self.blueprint_batches = [c.to_record_batch() for c in reader.stream(store=self.blueprints[0])] \
            if self.blueprints else []
        self.static: dict[str, list[pa.RecordBatch]] = {}
        self.temporal: dict[str, list[pa.RecordBatch]] = {}
        self.timelines: dict[str, set[str]] = {}
        for chunk in reader.stream():
            rb = chunk.to_record_batch()
            (self.static if chunk.is_static else self.temporal).setdefault(chunk.entity_path, []).append(rb)
            if not chunk.is_static:
                self.timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)

    def static_column(self, entity: str, component: str) -> list:
        return [v for rb in self.static.get(entity, []) if component in rb.schema.names
                for v in rb.column(component).to_pylist()]

    def column(self, entity: str, name: str, width: int | None = None) -> np.ndarray:
        """A temporal column over all chunks, rows ordered by tick (stable): indexes as int64 (ns for
        `time`), data components flattened to (rows, width)."""
        parts = []
        for rb in self.temporal[entity]:
            col = rb.column(name)
            if pa.types.is_timestamp(col.type):
                parts.append(col.cast(pa.int64()).to_numpy())
            elif pa.types.is_integer(col.type):
                parts.append(col.to_numpy())
            else:
                flat = col.flatten()
                while pa.types.is_list(flat.type) or pa.types.is_fixed_size_list(flat.type):
                    flat = flat.flatten()
                values = np.asarray(flat.to_pylist() if pa.types.is_string(flat.type) else flat.to_numpy(
                    zero_copy_only=False))
                parts.append(values.reshape(len(col), -1) if width is None or width > 1 else values)
        out = np.concatenate(parts)
        return out[self.order(entity)]

    def order(self, entity: str) -> np.ndarray:
        ticks = np.concatenate([rb.column("tick").to_numpy() for rb in self.temporal[entity]])
        return np.argsort(ticks, kind="stable")

    def rows(self, entity: str) -> int:
        return sum(rb.num_rows for rb in self.temporal.get(entity, []))


def rerun_cli(*args: str) -> subprocess.CompletedProcess:
    assert RERUN, "the rerun CLI (rerun-sdk) is not installed"
    return subprocess.run([RERUN, *args], capture_output=True, text=True, timeout=120)


def compose(chain: list[tuple[np.ndarray, np.ndarray]]) -> pin.SE3:
    T = pin.SE3.Identity()
    for t, q in chain:
        x, y, z, w = (float(v) for v in q)
        T = T * pin.SE3(pin.Quaternion(w, x, y, z).normalized().matrix(), np.asarray(t, float))
    return T


def pose_at(rec: Recording, tick: int, root: str, frame: str) -> pin.SE3:
    """The pose of `frame` in `root` at `tick`, composed from /tf (latest row per child at or before the
    tick) over /tf_static (the loader's zero pose), like the viewer resolves it."""
    edges = {}
    for parent, child, t, q in zip(rec.static_column("/tf_static", "Transform3D:parent_frame"),
                                   rec.static_column("/tf_static", "Transform3D:child_frame"),
                                   rec.static_column("/tf_static", "Transform3D:translation"),
                                   rec.static_column("/tf_static", "Transform3D:quaternion")):
        edges[child[0]] = (parent[0], np.array(t[0]), np.array(q[0]))
    ticks = rec.column("/tf", "tick")
    parents, children = rec.column("/tf", "Transform3D:parent_frame"), rec.column("/tf", "Transform3D:child_frame")
    trans, quats = rec.column("/tf", "Transform3D:translation"), rec.column("/tf", "Transform3D:quaternion")
    for i in np.flatnonzero(ticks <= tick):
        edges[str(children[i, 0])] = (str(parents[i, 0]), trans[i], quats[i])
    chain, f = [], frame
    while f != root:
        parent, t, q = edges[f]
        chain.append((t, q))
        f = parent
    return compose(chain[::-1])


# ---------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def arm7_run(tmp_path_factory):
    robot = Robot.from_urdf(ARM7, "ee")
    rows = make_rows(robot, N)
    path = record(tmp_path_factory.mktemp("arm7"), robot, rows)
    return robot, rows, path, Recording(path)


def test_rrd_verify_and_stats_accept_the_file(arm7_run):
    _, _, path, _ = arm7_run
    res = rerun_cli("rrd", "verify", str(path))
    assert res.returncode == 0, res.stdout + res.stderr
    stats = rerun_cli("rrd", "stats", str(path))
    assert stats.returncode == 0, stats.stderr
    for entity in ("/tf", "/tf_static", "/robot/arm7", "/frames", *SERIES, "/series/joints/q"):
        assert f"\n{entity}:" in stats.stdout, entity
    for timeline in ("tick", "time"):
        assert f"\n{timeline}:" in stats.stdout
    assert not list(path.parent.glob(".robot-*")), "the temporary URDF was left behind"


def test_robot_model_and_skeleton_are_static(arm7_run):
    robot, _, _, rec = arm7_run
    assert rec.static_column("/robot/arm7", "CoordinateFrame:frame") == [["link0"]]
    children = [c[0] for c in rec.static_column("/tf_static", "Transform3D:child_frame")]
    assert children == ["link1", "link2", "link3", "link4", "link5", "link6", "link7", "flange", "ee"]
    for link in ("link0", "link1", "link7", "flange", "ee"):
        assert rec.static_column(f"/robot/skeleton/{link}", "CoordinateFrame:frame") == [[link]]
        assert rec.static_column(f"/robot/skeleton/{link}", "Points3D:positions")
    # link3 -> joint4 at (0.0825, 0, 0): the segment drawn in link3's frame
    strips = rec.static_column("/robot/skeleton/link3", "LineStrips3D:strips")
    assert np.allclose(strips[0][0], [[0, 0, 0], [0.0825, 0, 0]])
    assert not any(k.startswith("/robot/skeleton") for k in rec.temporal)
    for name in ("ee", "target", "reference", "goal"):
        assert rec.static_column(f"/frames/{name}/axes", "CoordinateFrame:frame") == [[f"teleop/{name}"]]


def test_joint_transforms_every_tick_on_both_timelines(arm7_run):
    robot, rows, _, rec = arm7_run
    nj = len(robot.joint_names)
    assert rec.rows("/tf") == N * nj
    assert rec.timelines["/tf"] == {"tick", "time"}
    ticks, stamps = rec.column("/tf", "tick"), rec.column("/tf", "time")
    assert np.array_equal(ticks, np.repeat(rows["tick"], nj))
    assert np.array_equal(stamps, np.repeat(rows["stamp_ns"], nj))
    children = rec.column("/tf", "Transform3D:child_frame")[:, 0]
    parents = rec.column("/tf", "Transform3D:parent_frame")[:, 0]
    assert list(children[:nj]) == [f"link{i}" for i in range(1, 8)]
    assert list(parents[:nj]) == [f"link{i}" for i in range(0, 7)]
    trans = rec.column("/tf", "Transform3D:translation")
    quats = rec.column("/tf", "Transform3D:quaternion")
    assert (quats[:, 3] >= 0).all()  # w >= 0, as on the MCAP's /tf
    tree = UrdfTree.from_file_path(ARM7)
    for j, name in enumerate(robot.joint_names):
        mine = children == tree.get_joint_by_name(name).child_link
        assert mine.sum() == N  # one row per tick for every joint
        # equal to Rerun's own joint transform at the measured angle (float32)
        for k in (0, 1, 999, 1000, N - 1):
            want = tree.get_joint_by_name(name).compute_transform(float(rows["q"][k, j]), clamp=False)
            t_want = np.asarray(want.translation.as_arrow_array().to_pylist()[0])
            q_want = np.asarray(want.quaternion.as_arrow_array().to_pylist()[0])
            assert np.allclose(trans[mine][k], t_want, atol=1e-6)
            assert np.allclose(quats[mine][k], q_want, atol=1e-6) or np.allclose(quats[mine][k], -q_want, atol=1e-6)
        # the robot moves: this joint's rotation takes many distinct values
        assert len(np.unique(np.round(quats[mine], 5), axis=0)) > N // 4


def test_joint_transforms_compose_to_pinocchios_end_effector(arm7_run):
    robot, rows, _, rec = arm7_run
    for k in (0, 437, 1000, N - 1):
        T = pose_at(rec, k, "link0", "ee")
        T_ref = robot.fk(rows["q"][k])
        assert np.allclose(T.translation, T_ref.translation, atol=2e-6)
        assert np.allclose(T.rotation, T_ref.rotation, atol=2e-6)


def test_frames(arm7_run):
    _, rows, _, rec = arm7_run
    k = rows["tick"]
    child = rec.column("/frames", "Transform3D:child_frame")[:, 0]
    ticks, stamps = rec.column("/frames", "tick"), rec.column("/frames", "time")
    trans, quats = rec.column("/frames", "Transform3D:translation"), rec.column("/frames", "Transform3D:quaternion")
    assert rec.timelines["/frames"] == {"tick", "time"}
    assert set(rec.column("/frames", "Transform3D:parent_frame")[:, 0]) == {"link0"}
    ee = child == "teleop/ee"
    assert ee.sum() == N and np.array_equal(ticks[ee], k) and np.array_equal(stamps[ee], rows["stamp_ns"])
    assert np.allclose(trans[ee], rows["ee_p"], atol=1e-6)
    assert np.allclose(np.abs(np.sum(quats[ee] * rows["ee_quat"], axis=1)), 1.0, atol=1e-6)
    has = rows["has_target"] == 1
    tg = child == "teleop/target"
    assert tg.sum() == has.sum() > 0
    assert np.array_equal(ticks[tg], k[has])
    assert np.allclose(trans[tg], rows["target_p"][has], atol=1e-6)
    for name, field in (("reference", "ref_p"), ("goal", "goal_p")):
        finite = np.isfinite(rows[field]).all(axis=1)
        mine = child == f"teleop/{name}"
        assert mine.sum() == finite.sum() == N - 100
        assert np.array_equal(stamps[mine], rows["stamp_ns"][finite])
        assert np.allclose(trans[mine], rows[field][finite], atol=1e-6)
    assert rec.rows("/frames") == N + has.sum() + 2 * (N - 100)


def test_series_hold_every_sample(arm7_run):
    robot, rows, _, rec = arm7_run
    want = {"/series/error/position_m": rows["err_pos_m"], "/series/error/rotation_rad": rows["err_rot_rad"],
            "/series/timing/lateness_us": rows["lateness_s"] * 1e6,
            "/series/timing/compute_us": rows["compute_s"] * 1e6,
            "/series/status/code": rows["status"], "/series/status/iterations": rows["iterations"],
            "/series/status/ctl_mode": rows["ctl_mode"]}
    for entity, values in want.items():
        assert rec.rows(entity) == N, entity
        assert rec.timelines[entity] == {"tick", "time"}
        assert np.array_equal(rec.column(entity, "tick"), rows["tick"])
        assert np.array_equal(rec.column(entity, "time"), rows["stamp_ns"])
        assert np.array_equal(rec.column(entity, "Scalars:scalars", width=1), values.astype(np.float64)), entity
    q = rec.column("/series/joints/q", "Scalars:scalars")
    assert q.shape == (N, robot.nq) and np.array_equal(q, rows["q"])
    assert np.array_equal(rec.column("/series/joints/q_cmd", "Scalars:scalars"), rows["q_cmd"])
    assert rec.static_column("/series/joints/q", "SeriesLines:names") == [robot.joint_names]


def test_status_changes_are_text_events(arm7_run):
    _, rows, _, rec = arm7_run
    status = rows["status"].astype(int)
    changed = np.r_[True, status[1:] != status[:-1]]
    assert rec.rows("/events/status") == changed.sum() == 6
    assert np.array_equal(rec.column("/events/status", "tick"), rows["tick"][changed])
    texts = list(rec.column("/events/status", "TextLog:text")[:, 0])
    assert texts == [f"status {int(s)} {Status(int(s)).label}" for s in status[changed]]


def test_blueprint_opens_on_3d_view_beside_plots_and_properties(arm7_run):
    _, _, _, rec = arm7_run
    assert len(rec.blueprints) == 1
    parts: dict[str, dict] = {}
    for rb in rec.blueprint_batches:
        entity = rb.schema.metadata[b"rerun:entity_path"].decode().lstrip("/")
        for name in rb.schema.names:
            if ":" in name:
                parts.setdefault(entity, {})[name] = rb.column(name).to_pylist()[-1]
    views = {e: p for e, p in parts.items() if "ViewBlueprint:class_identifier" in p}
    kinds = [p["ViewBlueprint:class_identifier"][0] for p in views.values()]
    assert kinds.count("3D") == 1 and kinds.count("TimeSeries") >= 4
    view3d = next(e for e, p in views.items() if p["ViewBlueprint:class_identifier"] == ["3D"])
    assert parts[f"{view3d}/SpatialInformation"]["SpatialInformation:target_frame"] == ["link0"]
    # the viewport's root: a horizontal container, the 3-D view first, the plots beside it
    root_uuid = bytes(parts["viewport"]["ViewportBlueprint:root_container"][0]).hex()
    root = next(p for e, p in parts.items() if e.replace("-", "").endswith(root_uuid))
    assert root["ContainerBlueprint:container_kind"] == [rrb.components.ContainerKind.Horizontal.value]
    first, second = root["ContainerBlueprint:contents"]
    assert first == view3d
    plots = parts[second]
    assert plots["ContainerBlueprint:container_kind"] == [rrb.components.ContainerKind.Vertical.value]
    props = {name: rec.static_column("/__properties/teleop", name)
             for rb in rec.static.get("/__properties/teleop", []) for name in rb.schema.names}
    assert props["method"] == [["dls"]] and props["rate_hz"] == [[1000.0]]
    assert props["ee_frame"] == [["ee"]] and len(props["urdf_sha256"][0][0]) == 64


def test_transform_decimation_keeps_every_series_sample(tmp_path):
    robot = Robot.from_urdf(ARM7, "ee")
    n = 600
    rows = make_rows(robot, n)
    rec = Recording(record(tmp_path, robot, rows, batches=(250, 250, 100), transform_every=10))
    assert rec.rows("/tf") == (n // 10) * 7
    assert np.array_equal(np.unique(rec.column("/tf", "tick")), np.arange(0, n, 10))
    kept = rows[rows["tick"] % 10 == 0]
    assert rec.rows("/frames") == len(kept) + kept["has_target"].sum() + 2 * (kept["tick"] >= 100).sum() == 185
    assert np.array_equal(np.unique(rec.column("/frames", "tick")), np.arange(0, n, 10))
    assert rec.rows("/series/error/position_m") == n


def test_sent_columns_never_alias_the_callers_rows(tmp_path):
    """As from the ring: one-row and full batches from a buffer the caller overwrites right after each write
    (batch_rows=1: sent at once, nothing queued). Every value in the file is the row's, not the garbage."""
    robot = Robot.from_urdf(ARM7, "ee")
    n = 40
    rows = make_rows(robot, n)
    sink = RerunSink(tmp_path, meta_for(robot), batch_rows=1, transform_every=1)
    buf = np.empty(8, rows.dtype)
    k = 0
    for size in [1] * 30 + [8, 2]:
        part = buf[:size]
        part[:] = rows[k:k + size]
        sink.write(part)
        part[:] = rows[::-1][:size]   # overwritten at once
        part["q"] = np.nan
        part["tick"] = -1
        k += size
    sink.close()
    assert k == n
    rec = Recording(tmp_path / "run.rrd")
    assert np.array_equal(rec.column("/series/joints/q", "Scalars:scalars"), rows["q"])
    assert np.array_equal(rec.column("/series/error/position_m", "tick"), rows["tick"])
    assert np.array_equal(rec.column("/series/error/position_m", "Scalars:scalars", width=1), rows["err_pos_m"])
    assert rec.rows("/tf") == n * 7 and np.array_equal(np.unique(rec.column("/tf", "tick")), rows["tick"])


def test_messy_urdf_continuous_and_frozen_joints(tmp_path):
    """nq != nv (a continuous joint as cos/sin), a `world` root, a joint named like a link, and joints
    the Robot freezes (mimic finger, side branch): logged once at the first tick at their locked value."""
    robot = Robot.from_urdf(MESSY, "tool")
    assert robot.nq == robot.nv + 1
    n = 300
    rows = make_rows(robot, n, seed=3)
    rec = Recording(record(tmp_path, robot, rows, batches=(120, 180)))
    assert rec.static_column("/robot/messy", "CoordinateFrame:frame") == [["world"]]
    children = rec.column("/tf", "Transform3D:child_frame")[:, 0]
    ticks = rec.column("/tf", "tick")
    moving = {"l1", "l2", "wrist", "tool"}
    for child in moving:
        assert (children == child).sum() == n
    for child in ("finger_a", "finger_b", "camera"):  # frozen: one row, at the first tick
        assert (children == child).sum() == 1 and ticks[children == child][0] == 0
    for k in (0, 151, n - 1):
        T = pose_at(rec, k, "world", "tool")
        T_ref = robot.fk(rows["q"][k])
        assert np.allclose(T.translation, T_ref.translation, atol=2e-6)
        assert np.allclose(T.rotation, T_ref.rotation, atol=2e-6)
    assert rerun_cli("rrd", "verify", str(tmp_path / "run.rrd")).returncode == 0


def test_panda_with_unresolvable_meshes(tmp_path, panda):
    """example-robot-data's Panda: package:// meshes the loader cannot resolve (a warning, not an error),
    frozen fingers; the skeleton and /tf still compose to Pinocchio's end-effector pose."""
    rows = make_rows(panda, 200, seed=5)
    rec = Recording(record(tmp_path, panda, rows, batches=(200,)))
    assert rec.rows("/tf") == 200 * 7 + 2  # 7 arm joints every tick, the 2 fingers once
    assert rec.static_column("/robot/skeleton/panda_link3", "CoordinateFrame:frame") == [["panda_link3"]]
    T = pose_at(rec, 123, "panda_link0", panda.ee_frame)
    assert np.allclose(T.translation, panda.fk(rows["q"][123]).translation, atol=2e-6)
    assert rerun_cli("rrd", "verify", str(tmp_path / "run.rrd")).returncode == 0


CRASH = """
import os, sys
sys.path.insert(0, {tests!r})
from test_rerun_sink import ARM7, make_rows, meta_for
from teleop.robot import Robot
from teleop.record.rerun_sink import RerunSink
robot = Robot.from_urdf(ARM7, "ee")
rows = make_rows(robot, 1000)
sink = RerunSink({run_dir!r}, meta_for(robot))
for k in range(0, 1000, 250):
    sink.write(rows[k:k + 250])
    sink.flush()
os._exit(3)  # killed: no close(), no footer
"""


def test_a_killed_writer_leaves_every_flushed_tick_readable(tmp_path):
    import sys
    res = subprocess.run([sys.executable, "-c", CRASH.format(tests=str(Path(__file__).resolve().parent), run_dir=str(tmp_path))],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 3, res.stderr
    path = tmp_path / "run.rrd"
    assert rerun_cli("rrd", "verify", str(path)).returncode != 0  # no footer...
    assert rerun_cli("rrd", "verify", "--check-footers", "false", str(path)).returncode == 0  # ...but sound
    with pytest.warns(Warning, match="footer"):
        reader = RrdReader(path)
    counts: dict[str, int] = {}
    for chunk in reader.stream():
        if not chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    assert counts["/series/error/position_m"] == 1000 and counts["/tf"] == 7000


def test_bad_input_is_refused(tmp_path):
    robot = Robot.from_urdf(ARM7, "ee")
    with pytest.raises(ValueError, match="nq"):
        RerunSink(tmp_path / "a", {**meta_for(robot), "nq": 6})
    with pytest.raises(ValueError, match="joint_names"):
        RerunSink(tmp_path / "b", {**meta_for(robot), "joint_names": ["x"] * 7})
    sink = RerunSink(tmp_path / "c", meta_for(robot))
    sink.write(make_rows(robot, 0))  # an empty batch is nothing
    with pytest.raises(ValueError, match="dtype"):
        sink.write(np.zeros(3, np.dtype([("tick", "<i8")])))
    sink.close()
    with pytest.raises(RuntimeError):
        sink.write(make_rows(robot, 1))
    assert rerun_cli("rrd", "verify", str(tmp_path / "c" / "run.rrd")).returncode == 0


def test_quaternion_product_matches_pinocchio():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = pin.Quaternion(*rng.normal(size=4)).normalized(), pin.Quaternion(*rng.normal(size=4)).normalized()
        assert np.allclose(quat_mul(a.coeffs(), b.coeffs()), (a * b).coeffs())


@pytest.mark.parametrize("transform_every", [1, 10])
def test_cost_per_tick_of_write(tmp_path, capsys, transform_every):
    """Printed, not asserted: µs per tick of write() on batches of 250 rows (arm7), median and mean
    over the batches, and the file's bytes per tick."""
    robot = Robot.from_urdf(ARM7, "ee")
    n = 8000
    rows = make_rows(robot, n)
    sink = RerunSink(tmp_path, meta_for(robot), transform_every=transform_every)
    sink.write(rows[:250])  # warm-up (first calls build caches)
    per_batch = []
    for start in range(250, n, 250):
        t0 = time.perf_counter()
        sink.write(rows[start:start + 250])
        per_batch.append(time.perf_counter() - t0)
    t1 = time.perf_counter()
    sink.close()
    close_s = time.perf_counter() - t1
    us = np.array(per_batch) / 250 * 1e6
    size = (tmp_path / "run.rrd").stat().st_size
    with capsys.disabled():
        print(f"\nRerunSink.write, arm7, batches of 250, transform_every={transform_every}: "
              f"{np.median(us):.1f} µs/tick median, {us.mean():.1f} mean, {us.min():.1f} min over {len(us)} "
              f"batches; close {close_s * 1e3:.1f} ms; {size / n:.0f} bytes/tick in run.rrd")
