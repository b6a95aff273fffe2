"""Rerun sink: batches of per-tick rows (teleop.schema) -> a Rerun recording (``run.rrd``).

Used by the recorder's writer process, never by the tick. ``write(rows)`` takes a tick-ordered batch of
structured rows and sends it as columns: one ``send_columns`` per entity per batch, never one ``rr.log``
per tick. ``flush()`` blocks until the batch is in the file; ``close()`` writes the RRD footer (a
killed writer leaves a file without footer whose flushed chunks all read back). With ``live=True`` the
same recording also streams to a viewer, which can never hold the file up (see RerunSink). Only the
robot model, the link skeleton, the frames' axes, the series styles, the recording properties and the
blueprint are logged once, statically, when the sink opens. docs/FORMATS.md has the full contract.

Entity paths. Every temporal row is on two timelines: ``tick`` (sequence: the executed-tick index) and
``time`` (timestamp: the tick's deadline, ns since the Unix epoch). Frame ids are the URDF's link names;
the root link (e.g. ``link0``, ``world``) is the world frame of all poses.

    /robot/<robot name>          (static) Rerun's URDF loader (rerun.urdf.UrdfTree): the root link as its
                                 CoordinateFrame, and the links' visual geometry if the URDF has any
    /tf_static                   (static) the loader's joint transforms at zero (parent link -> child link)
    /tf                          Transform3D, parent link -> child link, of every joint the Robot moves,
                                 from the measured q (a continuous joint's (cos, sin) -> its angle): one row
                                 per joint per tick, joints in the Robot's order, quaternion w >= 0 (the
                                 layout Rerun's own MCAP importer gives a tf2_msgs/TFMessage on /tf).
                                 Joints the Robot freezes (other branches, mimic joints) get one row, at
                                 the first tick, at the value where the Robot locks them (0 clipped into
                                 the limits).
    /robot/skeleton/<link>       (static) the link as line segments from its origin to its child joints'
                                 origins and a point at its origin, in its own frame (CoordinateFrame =
                                 the link): the arm shows without meshes, moved by /tf
    /frames                      Transform3D root link -> frame ``teleop/<name>``, one row per frame per
                                 tick where it exists (tick-major; in each tick ee, target, reference,
                                 goal): ``teleop/ee`` every tick (the row's ee pose), ``teleop/target`` at
                                 ticks with an accepted target (the pose as received; in relative mode a
                                 delta, not a world pose), ``teleop/reference`` and ``teleop/goal`` where
                                 they are finite
    /frames/<name>/axes          (static) the frame's axes (x red, y green, z blue) and its name
    /series/error/position_m     |p_goal - p_ee| (m)      /series/error/rotation_rad   rotation error (rad)
    /series/timing/lateness_us   wake - deadline (µs)     /series/timing/compute_us    previous tick's compute (µs)
    /series/status/code          Status code              /series/status/iterations    IK steps this tick
    /series/status/ctl_mode      0 track, 1 hold, 2 halt
    /series/joints/q, /series/joints/q_cmd                measured / commanded q: nq scalars a row, one series
                                                          per q entry (named after its joint)
    /events/status               TextLog at each tick whose status differs from the previous tick's

Transforms are stored as float32 (Rerun's type); scalars as float64. With ``transform_every`` = k > 1,
/tf and /frames keep the ticks with tick % k == 0 only; the series keep every tick.

The blueprint opens on a 3-D view (target frame: the URDF's root link, Z up) beside the plots. The
recording's name is meta["run_id"] (default: the run folder's name); the recording property ``teleop``
holds urdf_sha256, ee_frame, joint_names, nq, nv and, when given, method, rate_hz, q0, config_json.

``meta`` keys: ``urdf_text`` and ``ee_frame`` (required); ``nq``, ``nv``, ``joint_names`` (checked against
the Robot built from the URDF and ``freeze``, the joints frozen beyond those Robot freezes itself); optional
``urdf_path`` (an existing file is loaded instead of the text, so
relative mesh paths resolve), ``run_id``, ``method``, ``rate_hz``, ``q0``, ``config`` (a dict or a string).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401 (the Rerun SDK imports it on its first send: ~50 ms in the middle of the work)
import rerun as rr
import rerun.blueprint as rrb
from rerun.urdf import UrdfTree

from teleop.record.rerun_parts import UrdfJoint, entity_name, repeat_utf8, status_labels
from teleop.robot import Robot, strip_urdf

APP_ID = "teleop"
ROBOT_PREFIX = "robot"
TF = "/tf"
TF_STATIC = "/tf_static"
FRAME_PREFIX = "teleop/"  # our frames' ids, so they never clash with a URDF link's name (e.g. "ee")
FRAMES_ENTITY = "/frames"
FRAMES = ("ee", "target", "reference", "goal")
_FRAME_FIELDS = (("ee", "ee_p", "ee_quat"), ("target", "target_p", "target_quat"),
                 ("reference", "ref_p", "ref_quat"), ("goal", "goal_p", "goal_quat"))
_FRAME_IDS = pa.array([FRAME_PREFIX + name for name, _, _ in _FRAME_FIELDS], pa.utf8())
_FRAME_COLORS = {"ee": (230, 230, 230), "target": (255, 140, 0), "reference": (0, 200, 255),
                 "goal": (255, 0, 200)}
_MOVING = ("revolute", "continuous", "prismatic")
SERIES = {  # entity -> (row field, scale, legend)
    "/series/error/position_m": ("err_pos_m", 1.0, "position error (m)"),
    "/series/error/rotation_rad": ("err_rot_rad", 1.0, "rotation error (rad)"),
    "/series/timing/lateness_us": ("lateness_s", 1e6, "wake lateness (µs)"),
    "/series/timing/compute_us": ("compute_s", 1e6, "compute, previous tick (µs)"),
    "/series/status/code": ("status", 1.0, "status code"),
    "/series/status/iterations": ("iterations", 1.0, "IK iterations"),
    "/series/status/ctl_mode": ("ctl_mode", 1.0, "mode (0 track, 1 hold, 2 halt)"),
}
JOINT_SERIES = {"/series/joints/q": "q", "/series/joints/q_cmd": "q_cmd"}


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def serve_url(serve: dict, host: str | None = None) -> str:
    """The page to open for a served run: the web viewer, told to connect to the run's gRPC server."""
    from urllib.parse import quote

    bind = str(serve.get("bind") or "127.0.0.1")
    h = _url_host(host or ("127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind))
    grpc = quote(f"rerun+http://{h}:{int(serve['grpc_port'])}/proxy", safe="")
    return f"http://{h}:{int(serve['web_port'])}/?url={grpc}"


class RerunSink:
    """Write tick rows into ``run_dir/filename`` as a Rerun recording (see the module docstring).

    live=True also streams to a viewer: the one at ``viewer_url`` (``rerun+http://host:port/proxy``),
    or else a viewer spawned on ``port``. The viewer gets its own stream of the same recording: if it
    cannot be opened, is closed or becomes unreachable, it is dropped and ``viewer_error`` says why; the
    file is never held up by it. ``transform_every`` = k keeps /tf and /frames at the ticks with
    tick % k == 0 only (the series keep every tick); 1, the default, keeps every tick.

    serve={"bind": HOST, "grpc_port": G, "web_port": W} (``teleop run --serve``) instead spawns Rerun's
    gRPC server and web viewer (``rerun --serve-web``, both bound to HOST: 127.0.0.1 unless told otherwise)
    and streams to it: a browser at ``serve_url(serve)`` shows the run live with its blueprint. The server
    buffers what it was sent (late viewers get it all, up to its memory limit) and is stopped at close().
    """

    def __init__(self, run_dir, meta: dict, filename: str = "run.rrd", live: bool = False, *,
                 viewer_url: str | None = None, port: int = 9876, transform_every: int = 1,
                 recording_id: str | None = None, batch_rows: int = 250, serve: dict | None = None):
        self.run_dir = Path(run_dir)
        # Rows are buffered and sent in batches of at least batch_rows (and at every flush): the live
        # writer hands over ~5 rows every 5 ms, and Rerun's per-call cost then dominates (measured:
        # ~490 us of CPU and ~3 KB per tick with 5-row batches, ~19 us and ~400 B with 250-row ones).
        self.batch_rows = max(1, int(batch_rows))
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self.path = self.run_dir / filename
        self.meta = meta
        self.transform_every = max(1, int(transform_every))
        self.rows_written = 0
        self._closed = False
        self._last_status: int | None = None
        self._frozen_pending = True
        # The served web viewer gets every viewer_every-th tick only (a Wasm viewer on a busy machine ingests
        # fewer than 1000 ticks/s and would fall ever further behind); the file and --viewer get every tick.
        self.viewer_every = max(1, int((serve or {}).get("every", 10))) if serve else 1
        self._to_file = self._to_viewer = True
        self._viewer_memo = (None, True)  # the viewer pass's own (last status, frozen joints pending)
        self._status_labels = status_labels()

        text = meta["urdf_text"]
        self.robot = Robot.from_urdf_string(text, meta["ee_frame"], freeze=tuple(meta.get("freeze", ())))
        for key, have in (("nq", self.robot.nq), ("nv", self.robot.nv)):
            if key in meta and int(meta[key]) != have:
                raise ValueError(f"meta[{key!r}] = {meta[key]} but the URDF's robot has {key} = {have}")
        if "joint_names" in meta and list(meta["joint_names"]) != self.robot.joint_names:
            raise ValueError(f"meta['joint_names'] {list(meta['joint_names'])} differ from the robot's "
                             f"{self.robot.joint_names}")
        self.nq, self.nv = self.robot.nq, self.robot.nv
        self.run_dir.mkdir(parents=True, exist_ok=True)

        self.recording_id = recording_id or str(uuid.uuid4())
        # The file and the viewer are two streams of one recording (same ids): a viewer that is closed
        # or unreachable is dropped (viewer_error says why) and can never block or cost the file.
        self.rec = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
        self.viewer: rr.RecordingStream | None = None
        self.viewer_error: str | None = None
        self.server: subprocess.Popen | None = None  # the served web viewer (serve=...), stopped at close()
        with self._urdf_file(text, self.meta.get("urdf_path")) as src:
            tree = UrdfTree.from_file_path(src, entity_path_prefix=ROBOT_PREFIX,
                                           static_transform_entity_path=TF_STATIC)
            self.root_frame = tree.root_link().name
            self._map_joints(tree)
            self.blueprint = self._make_blueprint()
            self.rec.save(self.path, default_blueprint=self.blueprint)
            if live or serve:
                try:
                    if serve:
                        viewer_url = self._serve(serve)
                    self._open_viewer(viewer_url, port)
                except Exception as exc:  # no viewer binary, no display...: record the file only
                    self.viewer, self.viewer_error = None, f"{type(exc).__name__}: {exc}"
                    self._stop_server()
            for rec in self._streams():
                rec.send_recording_name(str(meta.get("run_id", self.run_dir.name)))
                self._send_properties(rec, text)
                self._log_model(rec, tree, text)
                self._log_static(rec)

    # ------------------------------------------------------------------ opening
    class _urdf_file:
        """The URDF as a file for Rerun's loader: `path` when it exists (relative meshes resolve), else
        `text` in a temporary file, removed on exit."""

        def __init__(self, text: str, path=None):
            self.text, self.path, self.tmp = text, path, None

        def __enter__(self) -> Path:
            if self.path and Path(self.path).is_file():
                return Path(self.path)
            fd, name = tempfile.mkstemp(prefix=".robot-", suffix=".urdf")
            with os.fdopen(fd, "w") as f:
                f.write(self.text)
            self.tmp = Path(name)
            return self.tmp

        def __exit__(self, *exc) -> None:
            if self.tmp is not None:
                self.tmp.unlink(missing_ok=True)

    def _map_joints(self, tree: UrdfTree) -> None:
        """Which q entries drive which URDF joint: Pinocchio's reduced model (nq == 2: continuous)."""
        joints = [UrdfJoint(j) for j in tree.joints()]
        by_name = {j.name: j for j in joints}
        model = self.robot.model
        self._joints = joints
        self._moving: list[tuple[UrdfJoint, int, int]] = []
        for jid in range(1, model.njoints):
            name, jm = model.names[jid], model.joints[jid]
            if name not in by_name:
                raise ValueError(f"joint {name!r} of the robot is not in Rerun's URDF tree")
            self._moving.append((by_name[name], jm.idx_q, jm.nq))
        driven = {j.name for j, _, _ in self._moving}
        self._frozen = [j for j in joints if j.kind in _MOVING and j.name not in driven]
        self._tf_parents = tuple(j.parent for j, _, _ in self._moving)
        self._tf_children = tuple(j.child for j, _, _ in self._moving)

    def _serve(self, serve: dict) -> str:
        """Spawn `rerun --serve-web` (gRPC server + web viewer over HTTP, bound to serve["bind"]); returns the
        gRPC URL the recording stream connects to. The server is a process group of its own (the venv's
        `rerun` is a launcher that runs the real binary as its child): close() ends the group, which a writer
        that is SIGKILLed cannot do (the server then outlives it, as a --viewer window does)."""
        exe = Path(sys.executable).with_name("rerun")
        bind = str(serve.get("bind") or "127.0.0.1")
        grpc, web = int(serve["grpc_port"]), int(serve["web_port"])
        self.server = subprocess.Popen(
            [str(exe) if exe.is_file() else "rerun", "--serve-web", "--bind", bind, "--port", str(grpc),
             "--web-viewer-port", str(web), "--server-memory-limit", str(serve.get("memory_limit", "25%"))],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        local = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
        return f"rerun+http://{_url_host(local)}:{grpc}/proxy"

    def _stop_server(self) -> None:
        server, self.server = self.server, None
        if server is None:
            return
        try:
            os.killpg(server.pid, signal.SIGTERM)
            server.wait(timeout=5.0)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=5.0)

    def _open_viewer(self, viewer_url: str | None, port: int) -> None:
        if viewer_url is None:
            # Spawned by hand rather than rr.spawn: the viewer's server binds 0.0.0.0 by default, and
            # rr.spawn cannot pass --bind. Ours listens on the loopback only.
            exe = Path(sys.executable).with_name("rerun")  # the venv's viewer, whatever PATH says
            subprocess.Popen([str(exe) if exe.is_file() else "rerun", "--port", str(port), "--bind", "127.0.0.1",
                              "--memory-limit", "75%", "--hide-welcome-screen", "--expect-data-soon"],
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
            viewer_url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.viewer = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
        self.viewer.connect_grpc(viewer_url, default_blueprint=self.blueprint)

    def _streams(self) -> list[rr.RecordingStream]:
        return [self.rec] if self.viewer is None else [self.rec, self.viewer]

    def _send(self, entity: str, indexes, columns) -> None:
        if self._to_file:
            self.rec.send_columns(entity, indexes=indexes, columns=columns)
        if self._to_viewer and self.viewer is not None:
            self.viewer.send_columns(entity, indexes=indexes, columns=columns)

    def _drop_viewer(self, exc: BaseException) -> None:
        viewer, self.viewer = self.viewer, None
        self.viewer_error = f"{type(exc).__name__}: {exc}"
        try:
            viewer.disconnect()
        except Exception:
            pass

    def _send_properties(self, rec: rr.RecordingStream, text: str) -> None:
        m = self.meta
        props = dict(urdf_sha256=hashlib.sha256(text.encode()).hexdigest(), ee_frame=str(m["ee_frame"]),
                     joint_names=list(self.robot.joint_names), nq=self.nq, nv=self.nv)
        if m.get("method") is not None:
            props["method"] = str(m["method"])
        if m.get("rate_hz") is not None:
            props["rate_hz"] = float(m["rate_hz"])
        if m.get("q0") is not None:
            props["q0"] = np.asarray(m["q0"], np.float64)
        cfg = m.get("config")
        if cfg is not None:
            props["config_json"] = cfg if isinstance(cfg, str) else json.dumps(cfg, sort_keys=True, default=str)
        rec.send_property("teleop", rr.AnyValues(**props))

    def _log_model(self, rec: rr.RecordingStream, tree: UrdfTree, text: str) -> None:
        try:
            tree.log_urdf_to_recording(rec)
        except Exception:  # e.g. meshes that cannot be resolved: the model without its geometry
            with self._urdf_file(strip_urdf(text)) as bare:
                UrdfTree.from_file_path(bare, entity_path_prefix=ROBOT_PREFIX,
                                        static_transform_entity_path=TF_STATIC).log_urdf_to_recording(rec)

    def _log_static(self, rec: rr.RecordingStream) -> None:
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

        # The skeleton: static geometry in each link's own frame, moved by the joint transforms.
        children: dict[str, list[np.ndarray]] = {}
        for j in self._joints:
            children.setdefault(j.parent, []).append(j.xyz)
        reach = float(sum(np.linalg.norm(x) for xs in children.values() for x in xs)) or 1.0
        radius = max(0.002, 0.012 * reach)
        used: set[str] = set()
        for link in [self.root_frame] + [j.child for j in self._joints]:
            ent = entity_name(link)
            while ent in used:
                ent += "_"
            used.add(ent)
            path = f"/{ROBOT_PREFIX}/skeleton/{ent}"
            rec.log(path, rr.CoordinateFrame(link), static=True)
            rec.log(path, rr.Points3D([[0.0, 0.0, 0.0]], radii=1.6 * radius, colors=[(90, 90, 110)],
                                      labels=[link], show_labels=False), static=True)
            strips = [[[0.0, 0.0, 0.0], [float(v) for v in x]] for x in children.get(link, []) if np.any(x)]
            if strips:
                rec.log(path, rr.LineStrips3D(strips, radii=radius, colors=[(170, 170, 190)]), static=True)

        # Our frames' axes, drawn in each frame (the frames' Transform3Ds are logged per tick on /frames).
        length = 0.12 * reach
        for name in FRAMES:
            path = f"/frames/{name}/axes"
            rec.log(path, rr.CoordinateFrame(FRAME_PREFIX + name), static=True)
            rec.log(path, rr.Arrows3D(vectors=np.eye(3) * length, radii=0.05 * length,
                                      colors=[(255, 0, 0), (0, 255, 0), (0, 0, 255)]), static=True)
            rec.log(path, rr.Points3D([[0.0, 0.0, 0.0]], radii=0.1 * length, colors=[_FRAME_COLORS[name]],
                                      labels=[name]), static=True)

        q_names = []
        for j, _, nq in self._moving:
            q_names += [j.name] if nq == 1 else [f"{j.name}.cos", f"{j.name}.sin"]
        for path in JOINT_SERIES:
            rec.log(path, rr.SeriesLines(names=q_names), static=True)
        for path, (_, _, legend) in SERIES.items():
            rec.log(path, rr.SeriesLines(names=legend), static=True)

    def _eye(self) -> rrb.EyeControls3D:
        """The 3-D view's opening camera: looking at the middle of base and end-effector (at q0) from the
        front-right, above, at about the arm's reach, so the whole arm is in view."""
        try:
            ee = np.asarray(self.robot.fk(np.asarray(self.meta["q0"], float)).translation, float)
        except Exception:  # no (usable) q0 in the meta: mid-range
            ee = np.asarray(self.robot.fk(self.robot.middle()).translation, float)
        reach = float(sum(np.linalg.norm(j.xyz) for j in self._joints)) or 1.0
        target = 0.5 * ee
        eye = target + 1.15 * reach * np.array([0.62, -0.62, 0.48])
        return rrb.EyeControls3D(position=eye.tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, 1.0])

    def _make_blueprint(self) -> rrb.Blueprint:
        view3d = rrb.Spatial3DView(
            name="robot", origin="/", contents=["+ /**", "- /series/**", "- /events/**"],
            spatial_information=rrb.SpatialInformation(target_frame=self.root_frame, show_axes=True),
            eye_controls=self._eye())
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name="error", origin="/series/error"),
            rrb.TimeSeriesView(name="timing (µs)", origin="/series/timing"),
            rrb.TimeSeriesView(name="status", origin="/series/status"),
            rrb.Tabs(rrb.TimeSeriesView(name="q", origin="/series/joints/q"),
                     rrb.TimeSeriesView(name="q_cmd", origin="/series/joints/q_cmd"),
                     rrb.TextLogView(name="status changes", origin="/events")),
        )
        return rrb.Blueprint(rrb.Horizontal(view3d, plots, column_shares=[3, 2]), rrb.TimePanel(timeline="tick"))

    # ------------------------------------------------------------------ sink interface
    def write(self, rows: np.ndarray) -> None:
        """Queue a tick-ordered batch of rows (dtype teleop.schema.row_dtype(nq, nv)); they are sent
        as columns once batch_rows have gathered, or at the next flush()/close(). The batch is copied: the
        caller may reuse `rows` (e.g. a ring's memory) once this returns."""
        if self._closed:
            raise RuntimeError("RerunSink.write after close()")
        rows = np.asarray(rows)
        if rows.ndim == 0:
            rows = rows.reshape(1)
        if len(rows) == 0:
            return
        names = rows.dtype.names or ()
        if "q" not in names or rows.dtype["q"].shape != (self.nq,):
            raise ValueError(f"rows must have the tick-row dtype for nq={self.nq} (teleop.schema)")
        if not self._pending and len(rows) >= self.batch_rows:  # nothing queued: sent now (_write_rows copies)
            self._write_now(rows)
            return
        self._pending.append(rows.copy())
        self._pending_n += len(rows)
        if self._pending_n >= self.batch_rows:
            self._send_pending()

    def _send_pending(self) -> None:
        if not self._pending:
            return
        rows = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        self._pending, self._pending_n = [], 0
        self._write_now(rows)

    def _write_now(self, rows: np.ndarray) -> None:
        """Send a batch of rows as columns now: to the file and the viewer, or, with viewer_every = k > 1, all
        of them to the file and the rows with tick % k == 0 to the viewer (each with its own status-change
        and frozen-joint memory)."""
        if self.viewer is None or self.viewer_every == 1:
            self._write_rows(rows)
            return
        rows = np.asarray(rows).reshape(-1)
        try:
            self._to_viewer = False
            self._write_rows(rows)
            file_memo = (self._last_status, self._frozen_pending)
            sub = rows[rows["tick"] % self.viewer_every == 0]
            if len(sub):
                self._to_file, self._to_viewer = False, True
                self._last_status, self._frozen_pending = self._viewer_memo
                written = self.rows_written
                self._write_rows(sub)
                self.rows_written = written
                self._viewer_memo = (self._last_status, self._frozen_pending)
                self._last_status, self._frozen_pending = file_memo
        finally:
            self._to_file = self._to_viewer = True

    def _write_rows(self, rows: np.ndarray) -> None:
        """Send a batch of rows as columns now (to the streams _send is pointed at)."""
        rows = np.asarray(rows)
        if rows.ndim == 0:
            rows = rows.reshape(1)
        n = len(rows)
        if n == 0:
            return
        names = rows.dtype.names or ()
        if "q" not in names or rows.dtype["q"].shape != (self.nq,):
            raise ValueError(f"rows must have the tick-row dtype for nq={self.nq} (teleop.schema)")
        # nothing sent may alias the caller's buffer (Arrow can wrap numpy memory): every column is a copy of
        # its own (np.array copies; ascontiguousarray would not for a single row), the rows are not copied whole
        tick = np.array(rows["tick"], np.int64)
        stamp = np.array(rows["stamp_ns"], np.int64).view("datetime64[ns]")

        def index(at=None):
            """Both timelines at the rows `at` (a mask or row positions, repeats allowed; None: all)."""
            t, s = (tick, stamp) if at is None else (tick[at], stamp[at])
            return [rr.TimeColumn("tick", sequence=t), rr.TimeColumn("time", timestamp=s)]

        every = index()
        for path, (field, scale, _) in SERIES.items():
            values = np.array(rows[field], np.float64)
            self._send(path, every, rr.Scalars.columns(scalars=values * scale if scale != 1.0 else values))
        q = np.array(rows["q"], np.float64)
        for path, field in JOINT_SERIES.items():
            values = q if field == "q" else np.array(rows[field], np.float64)
            self._send(path, every, rr.Scalars.columns(scalars=values))
        self._write_status_events(rows["status"], index)

        # Row positions kept for /tf and /frames: every tick, or the ticks with tick % k == 0.
        pos = np.arange(n) if self.transform_every == 1 else np.flatnonzero(tick % self.transform_every == 0)
        if len(pos):
            self._write_tf(q[pos], pos, index)
            self._write_frames(rows[pos], pos, index)
        self.rows_written += n

    def _write_tf(self, q: np.ndarray, pos: np.ndarray, index) -> None:
        """/tf: one row per moving joint per tick (tick-major), plus the frozen joints once."""
        m, nj = len(q), len(self._moving)
        trans = np.empty((m, nj, 3))
        quat = np.empty((m, nj, 4))
        for k, (joint, iq, nqj) in enumerate(self._moving):
            values = q[:, iq] if nqj == 1 else np.arctan2(q[:, iq + 1], q[:, iq])
            trans[:, k], quat[:, k] = joint.transforms(values)
        quat *= np.where(quat[..., 3:] < 0, -1.0, 1.0)  # w >= 0, as on the MCAP's /tf
        self._send_transform(TF, index(np.repeat(pos, nj)), trans.reshape(-1, 3), quat.reshape(-1, 4),
                             repeat_utf8(self._tf_parents, m * nj), repeat_utf8(self._tf_children, m * nj))
        if self._frozen_pending and self._frozen:
            tq = [j.transforms([j.locked_value()]) for j in self._frozen]
            self._send_transform(TF, index(np.repeat(pos[:1], len(self._frozen))),
                                 np.concatenate([t for t, _ in tq]), np.concatenate([r for _, r in tq]),
                                 pa.array([j.parent for j in self._frozen], pa.utf8()),
                                 pa.array([j.child for j in self._frozen], pa.utf8()))
        self._frozen_pending = False

    def _send_transform(self, entity, indexes, translation, quaternion, parents, children) -> None:
        self._send(entity, indexes, rr.Transform3D.columns(
            translation=np.ascontiguousarray(translation, np.float32),
            quaternion=np.ascontiguousarray(quaternion, np.float32),
            parent_frame=parents, child_frame=children))

    def _write_frames(self, sub: np.ndarray, pos: np.ndarray, index) -> None:
        """/frames: root link -> teleop/<name>, one row per frame per tick where its pose is usable
        (finite, non-zero quaternion; target: only at ticks with an accepted target), tick-major."""
        at, ps, qs, which = [], [], [], []
        for k, (name, pf, qf) in enumerate(_FRAME_FIELDS):
            p, quat = sub[pf], sub[qf]
            norm = np.linalg.norm(quat, axis=1)
            ok = np.isfinite(p).all(axis=1) & np.isfinite(norm) & (norm > 1e-9)
            if name == "target":
                ok &= sub["has_target"] != 0
            i = np.flatnonzero(ok)
            at.append(i)
            ps.append(p[i])
            qs.append(quat[i] / norm[i, None])
            which.append(np.full(len(i), k))
        i = np.concatenate(at)
        if len(i) == 0:
            return
        order = np.argsort(i, kind="stable")  # tick-major; ee, target, reference, goal within a tick
        self._send_transform(FRAMES_ENTITY, index(pos[i[order]]), np.concatenate(ps)[order],
                             np.concatenate(qs)[order], repeat_utf8((self.root_frame,), len(i)),
                             _FRAME_IDS.take(pa.array(np.concatenate(which)[order])))

    def _write_status_events(self, status: np.ndarray, index) -> None:
        status = np.asarray(status, np.int64)
        prev = np.empty_like(status)
        prev[0] = -1 if self._last_status is None else self._last_status
        prev[1:] = status[:-1]
        changed = status != prev
        self._last_status = int(status[-1])
        if changed.any():
            codes = status[changed]
            self._send("/events/status", index(changed), rr.TextLog.columns(
                text=[f"status {c} {self._status_labels.get(int(c), '?')}" for c in codes],
                level=["WARN" if c >= 6 else "INFO" for c in codes]))

    def flush(self, timeout_s: float = 10.0) -> None:
        """Block until everything sent so far is written to the file; the viewer's flush is only
        started (never waited for)."""
        if self._closed:
            return
        self._send_pending()
        self.rec.flush(timeout_sec=timeout_s)
        if self.viewer is not None:
            try:
                self.viewer.flush(timeout_sec=0.0)
            except Exception as exc:  # the viewer was closed or is unreachable
                self._drop_viewer(exc)

    def close(self) -> None:
        """Flush and finalize the file (RRD footer), then let the viewer go. Idempotent."""
        if self._closed:
            return
        try:
            self._send_pending()
        finally:
            self._closed = True
        try:
            self.rec.flush(timeout_sec=30.0)
        finally:
            self.rec.disconnect()
            if self.viewer is not None:
                try:
                    self.viewer.flush(timeout_sec=2.0)
                except Exception as exc:
                    self._drop_viewer(exc)
                else:
                    self.viewer.disconnect()
                    self.viewer = None
            self._stop_server()

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
