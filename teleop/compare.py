"""`teleop compare`: the same target stream through every IK method's full chain and through placo.

    d = compare("scripted:circle", methods=["pinv", "dls"], config=cfg, out_plots="plots", rrd_path="c.rrd")
    print(format_table(d))

The stream. ``scripted:NAME``: the configured trajectory NAME (``cfg.source``: radius / amplitude, period,
rate, jitter), centred on the initial end-effector pose as in ``teleop run`` (runner.scripted_trajectory),
polled by a ScriptedSource through a simulated clock at every tick t = n dt for ``duration_s`` (default
``cfg.run.duration_s``): the targets it hands each tick. A LOG (a run folder or its run.mcap, read with
``teleop.record.log.load_log``): the targets the run accepted, at the ticks it accepted them, with the
recorded tick times, q0, config and URDF (a ``config`` given here replaces the recorded one: a what-if).

Each method. Our whole chain, as live (teleop.control.pipeline.Pipeline: shaping -> Controller.tick ->
SimulatedArm) in simulated time, with the config's parameters and ``ik.method`` = the method.

placo. ``PlacoReference(robot, posture_weight=ik.posture_weight, q_rest=<our q_rest>, dt=<our dt>,
regularization=ik.damping**2, posture_mapping="null-space")`` (its joints task weighted so that it pulls
toward q_rest by the same fraction per step in the null space as our posture term, and so barely biases
the tracking: see teleop.ik.reference, "Posture mapping"): one QP per tick, ``step(q, T_goal)`` with the velocity limits
|dq| <= v_max dt (v_max = the URDF's limits times safety.velocity_scale, as our controller's) and the
joint limits; T_goal is the shaped reference of that tick (the shaping run once on the stream, with the
config's shaping parameters); placo's q goes through its own SimulatedArm (same lag, same velocity,
acceleration and position limits) and placo gets the arm's measured q back, as our controller does.
Before the first target placo holds the initial end-effector pose. placo has no status codes; its "status"
counts the ticks where a bound was active in its solution: "velocity-clamped" (some |dq_i| at
v_max_i dt), "joint-limit" (some q_i + dq_i at a joint limit, ranked above), "qp-failed" (placo raised; the
arm is then commanded to stay).

Goals and errors, the same for everyone: the world goal of a tick is the shaped reference in absolute mode,
and in relative (clutch) mode the reference applied to the end-effector pose captured at engage, exactly as
Controller does it (its goal logic, on the lane's own measured pose); until a new goal the last one holds.
Per tick, at the tick's MEASURED q (before its command), ``teleop.pose.pose_errors(fk(q), goal)``: the
position error (m) and the rotation angle (rad). Statistics over the ticks from ``settle_s`` on (default 1 s:
the arm first has to reach the stream). Joint-space distance to placo: |robot.difference(q_method, q_placo)|
(rad, the tangent-space norm) between the measured q of the two arms at the same tick, same window.

Timing: time.perf_counter_ns around Controller.tick only (inside the Pipeline; the shaping and the arm are
outside) and around placo's step only, "q and target in -> command out". Lanes run tick by tick,
interleaved, the order alternating every tick, one pass per method each beside its own placo (as
``teleop bench tick``'s "pairs": placo's C++ step slows down when many Python lanes run between two of its
calls); gc is collected then disabled during a pass. ``median_vs_placo``: the method's median / placo's
median in the same pass (> 1: slower than placo). placo's row pools its passes (every pass computes the
same trajectory: ``placo.identical_passes`` checks it).

Outputs: ``out_dir`` (``--out DIR``, a folder): every lane's ticks as a run folder DIR/NAME (run.mcap
written by teleop.record.mcap_sink.McapSink from teleop.record.rows rows, exactly as ``teleop run`` records,
plus config.toml), for each method and for placo (the first pass's), and DIR/compare.json (the result
dict, with ``logs``: {name: folder}) and DIR/compare.txt (the table); ``teleop info`` and
teleop.record.log.load_log read them. A method's log holds its Pipeline's rows (targets, shaped reference,
goal, measured q, q_cmd, status, iterations; deadline_s = the stream's t, lateness NaN, compute_s = the
previous tick's Controller.tick time); its err_pos_m / err_rot_rad are the Controller's own, the same
formula on the same measured q and goal as compare's measure (bit for bit, absolute mode), and ``teleop
replay`` of it is bit-identical (the lanes are the live chain). placo's log: its measured q, its command
q_cmd (v_cmd = the step / dt), compare's measure as err_pos_m / err_rot_rad, the goal, pin.log6 of the
error as err, iterations 1 (0 when its QP failed), method index PLACO_METHOD_INDEX (255) with "method":
"placo" in the metadata, and its codes as teleop statuses (ok, velocity-clamped, joint-limit; qp-failed ->
halted); its config.toml is the stream's (placo's parameters under "compare_placo" in the metadata). The
table's error statistics over ticks >= ``settle_ticks`` and joint distances recompute from these logs.
``out_plots`` (a folder): PNGs with matplotlib's Agg backend (position error, rotation error and
joint distance to placo over time, one line per method; tick-time distributions as a box plot).
``rrd_path``: a Rerun recording of one method (``rrd_method``, default dls) written by
teleop.record.rerun_sink.RerunSink (the robot, its /tf, frames, series) plus placo's arm as a ghost: the
same URDF under ``/placo`` with the frame prefix ``placo/`` (``/placo/tf``: its joint transforms, in
columns, batch by batch, at the same ticks as /tf), an orange translucent skeleton, attached to our root
link by a static transform (``ghost_offset_m``, default 0: overlaid), and placo's errors beside ours under
/series/error/placo/.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from teleop.config import TRAJECTORY_NAMES, Config, load as load_config
from teleop.control.controller import Controller, ControllerState, Status, resolve_task
from teleop.control.pipeline import Pipeline
from teleop.control.shaping import ShapingState, shape
from teleop.errors import InputError, TeleopError
from teleop.ik.methods import methods_for
from teleop.ik.reference import PLACO
from teleop.pose import pose_errors
from teleop.record.fingerprint import machine_info
from teleop.robot import Robot
from teleop.robots import load_preset, start_pose
from teleop.runner import TRAJ_PARAM, controller_params, scripted_trajectory
from teleop.sim import SimulatedArm
from teleop.sources.scripted import ScriptedSource
from teleop.stats import tick_stats

SCRIPTED = "scripted:"
SETTLE_S = 1.0
RRD_BATCH = 1000                  # ticks per send_columns batch of the Rerun recording
GHOST_PREFIX = "placo"           # entity path prefix of placo's arm, and its frame prefix (+ "/")
GHOST_COLOR = (255, 140, 0, 110)  # RGBA: orange, translucent
PLOT_FILES = ("position_error.png", "rotation_error.png", "joint_distance.png", "tick_time.png")
CLAMPS = ("velocity-clamped", "joint-limit")
_VEL_TOL = 1e-6                   # placo's |dq_i| >= (1 - tol) v_max dt counts as velocity-bound
_LIM_TOL = 1e-9                   # q_i within this of a limit counts as at the limit (rad or m)
POSTURE_MAPPING = "null-space"    # PlacoReference's posture: the same null-space pull per step as ours
PLACO_METHOD_INDEX = 255          # the /teleop/tick "method" of placo's log (not an index into METHODS)


# ---------------------------------------------------------------------------- the stream
@dataclasses.dataclass
class Stream:
    """What every lane is fed: the robot, q0 and q_rest, the config, and per executed tick n its time
    t[n] (s) and the target handed to it (inputs[n], absent: none)."""

    robot: Robot
    cfg: Config
    q0: np.ndarray
    q_rest: np.ndarray
    t: np.ndarray
    inputs: dict
    source: dict            # description, JSON-able
    t0_unix_ns: int

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def dt(self) -> float:
        return 1.0 / self.cfg.loop.rate_hz


def _as_config(config) -> Config:
    if config is None:
        return load_config(None)
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, Path)):
        return load_config(config)
    if isinstance(config, dict):  # a Config.to_dict(), e.g. from a log's metadata
        flat = {f"{s}.{k}": v for s, tbl in config.items() for k, v in tbl.items()}
        return load_config(None, flat)
    raise InputError(f"config must be None, a Config, a TOML path or a Config.to_dict(), got {type(config).__name__}")


def _with_overrides(cfg: Config, overrides) -> Config:
    """cfg with ["key=value", ...] (or {key: value}) applied on top, checked as `--set` is."""
    if not overrides:
        return cfg
    if isinstance(overrides, (list, tuple)):
        if bad := [item for item in overrides if "=" not in item]:
            raise InputError(f"--set {bad[0]}: expected key=value")
        overrides = dict(tuple(x.strip() for x in item.split("=", 1)) for item in overrides)
    flat = {f"{s}.{k}": v for s, tbl in cfg.to_dict().items() for k, v in tbl.items()}
    return load_config(None, {**flat, **overrides})


def _q0_rest(robot: Robot, cfg: Config, q0=None, preset=None) -> tuple[np.ndarray, np.ndarray]:
    """q0 and q_rest as Run.build makes them (q0: given, else the start pose rule of teleop.robots: robot.q0 of the
    config, else the preset's home, else the middle of the ranges, else the best seeded sample)."""
    if q0 is None:
        q0 = start_pose(robot, preset, cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None).q
    else:
        q0 = robot.clamp(robot.check_q(np.asarray(q0, float)))
    q_rest = np.asarray(cfg.ik.q_rest, float) if cfg.ik.q_rest else q0
    return q0, robot.check_q(q_rest)


def scripted_stream(name: str, config=None, duration_s: float | None = None, seed: int = 0,
                    overrides=None) -> Stream:
    """The scripted stream NAME: cfg.source's parameters (rate, jitter, size, period), placed at the initial
    ee pose, polled at t = n / loop.rate_hz for duration_s (default cfg.run.duration_s) simulated seconds."""
    if name not in TRAJECTORY_NAMES:
        raise InputError(f"scripted:{name}: unknown trajectory; known: {', '.join(TRAJECTORY_NAMES)}")
    cfg = _with_overrides(_as_config(config), overrides)
    cfg = dataclasses.replace(cfg, source=dataclasses.replace(cfg.source, kind="scripted", trajectory=name))
    duration = cfg.run.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"compare needs a positive, finite duration in s, got {duration!r} "
                         "(run.duration_s = 0 means 'until Ctrl-C': give --duration)")
    robot, preset = load_preset(cfg.robot.urdf, cfg.robot.ee or None)
    q0, q_rest = _q0_rest(robot, cfg, preset=preset)
    dt = 1.0 / cfg.loop.rate_hz
    n = max(1, int(round(duration / dt)))
    now = [0.0]
    sc = cfg.source
    loss = float(getattr(sc, "loss", 0.0))  # a source.loss key, once the config has one (ScriptedSource's loss)
    traj = scripted_trajectory(cfg, robot.fk(q0))
    src = ScriptedSource(traj, rate_hz=sc.rate_hz, jitter_s=sc.jitter_s, clock=lambda: now[0], seed=seed, loss=loss)
    t = np.arange(n) * dt
    inputs = {}
    for k in range(n):
        now[0] = float(t[k])
        target = src.poll()
        if target is not None:
            inputs[k] = target
    params = {p: getattr(traj, p) for p in TRAJ_PARAM.get(name, ())}  # as used (a size of 0: the robot's)
    desc = {"kind": "scripted", "trajectory": name, **params, "rate_hz": sc.rate_hz, "jitter_s": sc.jitter_s,
            "seed": seed, "duration_s": n * dt, "placed": "centred on the initial ee pose (absolute mode)",
            "targets": len(inputs), **({"loss": loss, "lost": src.counters.lost} if loss else {})}
    return Stream(robot, cfg, q0, q_rest, t, inputs, desc, time.time_ns())


def log_stream(path, config=None, duration_s: float | None = None, overrides=None) -> Stream:
    """The recorded stream of a run (folder or run.mcap), via teleop.record.log.load_log: per recorded executed
    tick n, its time deadline_s[n] and the target accepted at it (inputs[tick[n]]), as replay feeds them;
    the robot (URDF text, frozen joints), q0 and config as recorded (config / overrides: a what-if)."""
    try:
        from teleop.record.log import load_log
    except ImportError as exc:
        raise TeleopError(f"compare LOG needs teleop.record.log.load_log, which is not available ({exc}); "
                          f"use --source scripted:NAME meanwhile") from None
    log = load_log(path)
    cfg = _with_overrides(_as_config(config if config is not None else log.config), overrides)
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(getattr(log, "freeze", ()) or ()))
    q0, q_rest = _q0_rest(robot, cfg, log.q0)
    t = np.asarray(log.deadline_s, float).reshape(-1)
    ticks = np.asarray(getattr(log, "tick", np.arange(t.size)), np.int64).reshape(-1)
    if duration_s is not None and t.size:
        keep = t - t[0] <= float(duration_s) + 1e-12
        t, ticks = t[keep], ticks[keep]
    if t.size == 0:
        raise InputError(f"{path}: the log has no ticks")
    recorded = dict(log.inputs)
    inputs = {n: recorded[int(k)] for n, k in enumerate(ticks) if int(k) in recorded}
    desc = {"kind": "log", "path": str(path), "ticks_recorded": int(np.asarray(log.deadline_s).size),
            "first_tick": int(ticks[0]), "duration_s": float(t[-1] - t[0]) + 1.0 / cfg.loop.rate_hz,
            "targets": len(inputs), "recorded_method": getattr(log, "method", None),
            "config": ("given" if config is not None else "recorded") + (" with --set" if overrides else ""),
            "warnings": list(getattr(log, "warnings", []) or [])}
    stamp = getattr(log, "stamp_ns", None)
    t0 = int(np.asarray(stamp)[0]) if stamp is not None and len(stamp) else time.time_ns()
    return Stream(robot, cfg, q0, q_rest, t, inputs, desc, t0)


def shaped_references(stream: Stream) -> list:
    """The shaped reference of every tick, the shaping run once on the stream (what placo is fed)."""
    shcfg = stream.cfg.shaping.to_shaping_config()
    sh, refs = ShapingState(), []
    for k in range(stream.n):
        sh, ref = shape(sh, stream.inputs.get(k), float(stream.t[k]), shcfg)
        refs.append(ref)
    return refs


# ---------------------------------------------------------------------------- lanes
class _Goals:
    """The world goal a reference stands for, tick by tick, with Controller's own goal logic (absolute:
    the reference; relative: the clutch on the lane's measured pose); the last goal holds until a new one."""

    def __init__(self, ctl: Controller):
        # the goal logic is the numpy controller's (Controller._goal) on a state of its own, whatever path
        # the lane's controller runs on
        self.ctl, self.st, self.goal = ctl, ControllerState(v=np.zeros(ctl.robot.nv)), None

    def update(self, ref, T_ee):
        goal, _, _ = self.ctl._goal(self.st, ref, T_ee, Status.OK)
        if goal is not None:
            self.goal = goal
        return self.goal


class _TimedController:
    """Controller.tick with perf_counter_ns around it (and nothing else): the Pipeline calls this."""

    def __init__(self, ctl: Controller):
        self.ctl, self.last_ns = ctl, 0
        self._clock = time.perf_counter_ns

    def initial_state(self):
        return self.ctl.initial_state()

    def tick(self, state, q, reference, t):
        clock = self._clock
        t0 = clock()
        out = self.ctl.tick(state, q, reference, t)
        t1 = clock()
        self.last_ns = t1 - t0
        return out

    def __getattr__(self, name):
        return getattr(self.ctl, name)


class _Lane:
    def __init__(self, name: str, stream: Stream, goal_ctl: Controller):
        n, robot = stream.n, stream.robot
        self.name, self.robot = name, robot
        self.goals = _Goals(goal_ctl)
        self.q = np.empty((n, robot.nq))           # measured q at each tick (before its command)
        self.err_p = np.full(n, np.nan)
        self.err_r = np.full(n, np.nan)
        self.times = np.zeros(n, np.int64)
        self.status = np.zeros(n, np.int16)

    def measure(self, k: int, q, ref):
        T = self.robot.fk(q)
        self.q[k] = q
        goal = self.goals.update(ref, T)
        if goal is not None:
            self.err_p[k], self.err_r[k] = pose_errors(T, goal)
        return T, goal


class _OurLane(_Lane):
    def __init__(self, name: str, stream: Stream, goal_ctl: Controller, rows: bool = False):
        super().__init__(name, stream, goal_ctl)
        cfg = dataclasses.replace(stream.cfg, ik=dataclasses.replace(stream.cfg.ik, method=name))
        self.ctl = Controller(stream.robot, controller_params(cfg), q_rest=stream.q_rest)
        self.timed = _TimedController(self.ctl)

        arm = SimulatedArm(stream.robot, stream.q0, stream.dt, cfg.sim.lag_tau_s)
        self.pipe = Pipeline(self.timed, arm, cfg.shaping.to_shaping_config())
        self.ref_mismatch = 0
        self.rows = self.filler = None
        if rows:
            from teleop.record.rows import RowFiller
            from teleop.schema import row_dtype

            self.rows = np.zeros(stream.n, row_dtype(stream.robot.nq, stream.robot.nv))
            self.filler = RowFiller(stream.robot.nq, stream.robot.nv, name, float(stream.t[0]), stream.t0_unix_ns)

    def tick(self, k: int, t: float, target, ref) -> None:
        pipe = self.pipe
        q = pipe.q
        self.measure(k, q, ref)
        ref_used, q_cmd, status = pipe.step(target, t)
        st = pipe.state
        if st.goal is not None:
            # the same measure (|p_goal - p_ee|, angle) at the same q, as the lane's controller computed it in
            # its tick and wrote it to the log (the C++ kernel's FK and goal rotation round in their own bits)
            self.err_p[k], self.err_r[k] = st.err_pos_m, st.err_rot_rad
        self.times[k] = self.timed.last_ns
        self.status[k] = status
        if ref_used.kind != ref.kind or (ref.position_m is not None and not (
                np.array_equal(ref_used.position_m, ref.position_m)
                and np.array_equal(ref_used.quat_xyzw, ref.quat_xyzw))):
            self.ref_mismatch += 1  # the Pipeline restarted its shaping (while halted): another reference
        if self.rows is not None:
            prev = self.times[k - 1] * 1e-9 if k else math.nan  # the row's compute_s: the previous tick's
            self.rows[k] = self.filler.fill(k, k, t, math.nan, prev, target, ref_used, pipe.state, q, q_cmd,
                                            status)


class _PlacoLane(_Lane):
    VEL, LIM, FAIL, OK = 1, 2, 3, 0
    LABELS = {0: "ok", 1: "velocity-clamped", 2: "joint-limit", 3: "qp-failed"}
    # placo's codes as teleop Status values in its written log (qp-failed: the arm was told to stay)
    AS_STATUS = {0: Status.OK, 1: Status.VELOCITY_CLAMPED, 2: Status.JOINT_LIMIT, 3: Status.HALTED}

    def __init__(self, stream: Stream, goal_ctl: Controller, rows: bool = False):
        from teleop.ik.reference import PlacoReference

        super().__init__(PLACO, stream, goal_ctl)
        cfg, robot = stream.cfg, stream.robot
        self.placo = pr = PlacoReference(robot, task=goal_ctl.task, posture_weight=cfg.ik.posture_weight,
                                         q_rest=stream.q_rest, dt=stream.dt, regularization=cfg.ik.damping ** 2,
                                         posture_mapping=POSTURE_MAPPING)
        self.v_max = robot.velocity_limit * cfg.safety.velocity_scale  # as our controller's
        if cfg.safety.velocity_scale != 1.0:
            m = robot.model
            for j in range(1, m.njoints):
                pr.wrapper.set_velocity_limit(pr.placo_names[j - 1], float(self.v_max[m.joints[j].idx_v]))
        self._dq_max = self.v_max * stream.dt * (1.0 - _VEL_TOL)
        self._iq = robot.limit_q_idx
        self._lo, self._hi = robot.lower[self._iq] + _LIM_TOL, robot.upper[self._iq] - _LIM_TOL
        self.arm = SimulatedArm(robot, stream.q0, stream.dt, cfg.sim.lag_tau_s)
        self.hold = robot.fk(stream.q0)  # placo's target before the first goal
        self.errors: list[str] = []
        self.rows = self.filler = self._st = None
        if rows:
            from types import SimpleNamespace

            from teleop.control.controller import TRACK
            from teleop.record.rows import RowFiller
            from teleop.schema import row_dtype

            self.rows = np.zeros(stream.n, row_dtype(robot.nq, robot.nv))
            self.filler = RowFiller(robot.nq, robot.nv, "dls", float(stream.t[0]), stream.t0_unix_ns)
            self.filler.f["method"][...] = PLACO_METHOD_INDEX
            self._st = SimpleNamespace(goal=None, v=np.zeros(robot.nv), T_ee=None, err=np.zeros(6),
                                       err_pos_m=math.nan, err_rot_rad=math.nan, iterations=1, mode=TRACK)

    def tick(self, k: int, t: float, target, ref) -> None:
        q = self.arm.q
        T_ee, goal = self.measure(k, q, ref)
        T = self.hold if goal is None else goal
        clock = time.perf_counter_ns
        try:
            t0 = clock()
            q_next = self.placo.step(q, T)
            t1 = clock()
        except RuntimeError as exc:
            t1 = clock()
            q_next, code = q, self.FAIL
            if len(self.errors) < 5:
                self.errors.append(f"tick {k}: {exc}")
        else:
            qi = q_next[self._iq]
            if np.any(qi <= self._lo) or np.any(qi >= self._hi):
                code = self.LIM
            elif np.any(np.abs(self.robot.difference(q, q_next)) >= self._dq_max):
                code = self.VEL
            else:
                code = self.OK
        self.times[k] = t1 - t0
        self.status[k] = code
        self.arm.step(q_next)
        if self.rows is not None:
            self._row(k, t, target, ref, goal, T_ee, q, q_next, code)

    def _row(self, k, t, target, ref, goal, T_ee, q, q_next, code) -> None:
        """The tick as a record row: compare's measure (err_pos_m / err_rot_rad, the table's), placo's
        command, its goal, and its code as a teleop Status (AS_STATUS)."""
        st = self._st
        st.goal, st.T_ee = goal, T_ee
        st.err_pos_m, st.err_rot_rad = float(self.err_p[k]), float(self.err_r[k])
        st.err = np.zeros(6) if goal is None else pin.log6(T_ee.actInv(goal)).vector
        st.v = self.robot.difference(q, q_next) / self.arm.dt if code != self.FAIL else np.zeros(self.robot.nv)
        st.iterations = 0 if code == self.FAIL else 1
        prev = self.times[k - 1] * 1e-9 if k else math.nan
        self.rows[k] = self.filler.fill(k, k, t, math.nan, prev, target, ref, st, q, q_next,
                                        self.AS_STATUS[code])


def _run_pass(stream: Stream, refs: list, lanes: list, say=None) -> None:
    """Every lane over every tick, tick by tick, the order alternating; gc off meanwhile."""
    n, nl = stream.n, len(lanes)
    t, inputs = stream.t, stream.inputs
    every = max(1, n // 4)
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for k in range(n):
            tk, target, ref = float(t[k]), inputs.get(k), refs[k]
            for i0 in range(nl):
                lanes[(i0 + k) % nl].tick(k, tk, target, ref)
            if say is not None and ((k + 1) % every == 0 or k + 1 == n):
                say(f"{k + 1}/{n} ticks")
    finally:
        if gc_was:
            gc.enable()


# ---------------------------------------------------------------------------- statistics
def _err_stats(x) -> dict:
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    s = tick_stats(a)
    return {"mean": s["mean"], "p99": s["p99"], "max": s["max"]}


def _time_stats(ns) -> dict:
    s = tick_stats(np.asarray(ns, float), 1e-3)
    return {"median": s["median"], "p99": s["p99"], "mean": s["mean"], "max": s["max"]}


def _joint_distance(robot: Robot, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.array([float(np.linalg.norm(robot.difference(a, b))) for a, b in zip(qa, qb)])


def _row(lane: _Lane, settle: int) -> dict:
    return {"pos_err_m": _err_stats(lane.err_p[settle:]), "rot_err_rad": _err_stats(lane.err_r[settle:]),
            "error_samples": int(np.isfinite(lane.err_p[settle:]).sum()),
            "tick_us": _time_stats(lane.times), "timed_ticks": int(lane.times.size)}


def _our_status(codes: np.ndarray) -> dict:
    c = np.bincount(codes.astype(np.int64), minlength=len(Status))
    return {st.label: int(c[st]) for st in Status if c[st]}


# ---------------------------------------------------------------------------- compare
def _method_names(robot: Robot, methods, task: str = "pose") -> list[str]:
    return methods_for((3 if task == "position" else 6, robot.nv), methods, skip=(PLACO,))


def compare(source, methods=None, config=None, out_plots=None, rrd_path=None, *, duration_s: float | None = None,
            settle_s: float = SETTLE_S, rrd_method: str | None = None, seed: int = 0,
            tf_every: int | None = None, ghost_offset_m=(0.0, 0.0, 0.0), overrides=None,
            out_dir=None, progress: bool = False) -> dict:
    """Run the stream `source` ("scripted:NAME", or a run folder / run.mcap) through every method's chain
    and through placo (see the module docstring); returns a JSON-able dict (``format_table`` prints it).

    methods: names or "a,b" (placo always runs; default every method fitting the 6 x nv pose Jacobian);
    config: None (defaults; for a LOG the recorded config), a Config, a TOML path or a Config.to_dict();
    duration_s: scripted length (default cfg.run.duration_s), for a LOG a cut; settle_s: errors and joint
    distances count from t >= settle_s; out_plots: a folder for the PNGs (needs matplotlib); rrd_path: the
    Rerun recording of ``rrd_method`` (default dls when run, else the first method) with placo's ghost;
    tf_every: transforms every this many ticks in it (default cfg.record.tf_every); seed: scripted jitter;
    overrides: ["key=value", ...] applied on top of the config (as `--set`); out_dir: a folder for the
    per-lane logs (NAME/run.mcap, NAME/config.toml, compare.json; see the module docstring).
    """
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise InputError(f"settle_s must be >= 0 s, got {settle_s!r}")
    if isinstance(source, str) and source.startswith(SCRIPTED):
        stream = scripted_stream(source[len(SCRIPTED):], config, duration_s, seed, overrides)
        label = source
    else:
        stream = log_stream(source, config, duration_s, overrides)
        label = str(source)
    robot, cfg = stream.robot, stream.cfg
    task = resolve_task(robot, cfg.ik.task, cfg.ik.orientation_weight)
    names = _method_names(robot, methods, task[0])
    if rrd_path is not None:
        if rrd_method is None:
            rrd_method = "dls" if "dls" in names or not names else names[0]
        if rrd_method not in names:
            raise InputError(f"rrd_method {rrd_method!r} is not among the methods compared ({', '.join(names)})")
    if out_plots is not None:
        _matplotlib()  # fail before the long part

    def say(msg: str) -> None:
        if progress:
            print(f"compare: {msg}", file=sys.stderr, flush=True)

    refs = shaped_references(stream)
    goal_ctl = Controller(robot, controller_params(cfg), q_rest=stream.q_rest)
    settle = min(stream.n, int(np.searchsorted(stream.t - stream.t[0], settle_s - 1e-9)))

    logs = out_dir is not None
    passes = [[_OurLane(name, stream, goal_ctl, rows=logs or (rrd_path is not None and name == rrd_method)),
               _PlacoLane(stream, goal_ctl, rows=logs and i == 0)] for i, name in enumerate(names)] \
        or [[_PlacoLane(stream, goal_ctl, rows=logs)]]
    for i, lanes in enumerate(passes):
        what = ", ".join(lane.name for lane in lanes)
        say(f"pass {i + 1}/{len(passes)} ({what}), {stream.n} ticks")
        _run_pass(stream, refs, lanes, (lambda m, i=i: say(f"pass {i + 1}/{len(passes)}: {m}")) if progress else None)

    placos = [lanes[-1] for lanes in passes]
    placo = placos[0]
    rows, series = {}, {"t": stream.t - stream.t[0]}
    for lanes in passes:
        if len(lanes) < 2:
            continue
        lane, pl = lanes
        row = _row(lane, settle)
        dist = _joint_distance(robot, lane.q, pl.q)
        row["joint_dist_to_placo_rad"] = {"mean": _err_stats(dist[settle:])["mean"],
                                          "max": _err_stats(dist[settle:])["max"]}
        t_placo = float(np.median(pl.times)) * 1e-3
        row["placo_median_us"] = t_placo
        row["median_vs_placo"] = row["tick_us"]["median"] / t_placo if t_placo > 0 else None
        status = _our_status(lane.status)
        row["clamps"] = {c: status.get(c, 0) for c in CLAMPS}
        row["status"] = status
        row["alpha"] = lane.ctl.alpha
        row["ref_mismatch_ticks"] = lane.ref_mismatch
        rows[lane.name] = row
        series[lane.name] = {"pos": lane.err_p, "rot": lane.err_r, "dist": dist, "us": lane.times * 1e-3}
    pooled = np.concatenate([p.times for p in placos])
    prow = _row(placo, settle)
    prow["tick_us"] = _time_stats(pooled)
    prow["timed_ticks"] = int(pooled.size)
    prow["joint_dist_to_placo_rad"] = {"mean": 0.0, "max": 0.0}
    prow["placo_median_us"] = float(np.median(pooled)) * 1e-3
    prow["median_vs_placo"] = 1.0
    counts = np.bincount(placo.status.astype(np.int64), minlength=4)
    prow["status"] = {_PlacoLane.LABELS[c]: int(counts[c]) for c in range(4) if counts[c]}
    prow["clamps"] = {c: prow["status"].get(c, 0) for c in CLAMPS}
    prow["passes"] = len(placos)
    prow["median_us_per_pass"] = [float(np.median(p.times)) * 1e-3 for p in placos]
    prow["identical_passes"] = all(np.array_equal(p.q, placo.q) for p in placos)
    if placo.errors:
        prow["qp_errors"] = placo.errors
    rows[PLACO] = prow
    series[PLACO] = {"pos": placo.err_p, "rot": placo.err_r, "dist": np.zeros(stream.n),
                     "us": pooled * 1e-3}

    ik, sf = cfg.ik, cfg.safety
    d = {"compare": label, "source": stream.source, "robot": robot.model.name, "task": task[0],
         "orientation_weight": task[1],
         "urdf": str(robot.urdf_path or ""), "ee": robot.ee_frame, "nq": robot.nq, "nv": robot.nv,
         "rate_hz": cfg.loop.rate_hz, "dt_s": stream.dt, "ticks": stream.n, "settle_s": float(settle_s),
         "settle_ticks": settle, "q0": [float(x) for x in stream.q0],
         "controller": "teleop.control.pipeline.Pipeline (shaping -> Controller.tick -> SimulatedArm), "
                       "the config's parameters, ik.method varied",
         "placo": {"posture_weight": ik.posture_weight, "regularization": ik.damping ** 2,
                   "posture_mapping": placo.placo.posture_mapping,
                   "posture_task_weight": placo.placo.posture_task_weight,
                   "q_rest": [float(x) for x in stream.q_rest], "dt_s": stream.dt,
                   "velocity_scale": sf.velocity_scale,
                   "how": "PlacoReference.step(q, T_goal) per tick, |dq| <= v_max dt, joint limits; its q "
                          "through the same SimulatedArm"},
         "timer": "time.perf_counter_ns around Controller.tick / PlacoReference.step only; each method beside "
                  "its own placo, order alternating per tick; gc disabled",
         "error": "pose_errors(fk(q measured), goal of the tick) from t >= settle_s; goal = the shaped reference "
                  "(relative mode: applied to the clutch pose)",
         "config": cfg.to_dict(), "machine": machine_info(), "methods": rows}
    if out_plots is not None:
        d["plots"] = write_plots(series, out_plots, d)
        say(f"plots in {out_plots}")
    if out_dir is not None:
        d["logs"] = write_logs(out_dir, stream, [lanes[0] for lanes in passes if len(lanes) > 1] + [placo],
                               tf_every or cfg.record.tf_every, d)
        say(f"logs in {out_dir}")
    if rrd_path is not None:
        lane = next(lanes[0] for lanes in passes if lanes[0].name == rrd_method)
        pl = next(lanes[1] for lanes in passes if lanes[0].name == rrd_method)
        d["rrd"] = write_rrd(rrd_path, stream, lane, pl, tf_every or cfg.record.tf_every, ghost_offset_m)
        d["rrd_method"] = rrd_method
        say(f"Rerun recording {d['rrd']}")
    if out_dir is not None:
        (Path(out_dir) / "compare.json").write_text(json.dumps(d, indent=1) + "\n")
        (Path(out_dir) / "compare.txt").write_text(format_table(d) + "\n")
    return d


# ---------------------------------------------------------------------------- table
def format_table(d: dict) -> str:
    """The comparison as a text table: one row per method, placo last; mm, mrad, rad, us."""
    def f(x, scale=1.0, fmt="{:.3g}"):
        return "-" if x is None else fmt.format(x * scale)

    src, m, v = d["source"], d["machine"], d["machine"]["versions"]
    if src["kind"] == "scripted":
        size = ", ".join(f"{k} {src[k]:g}" for k in ("radius", "amplitude", "period_s") if k in src)
        what = (f"scripted {src['trajectory']} ({size}) at {src['rate_hz']:g} Hz +-{1e3 * src['jitter_s']:g} ms, "
                f"centred on the initial ee pose, seed {src['seed']}")
    else:
        what = f"log {src['path']} ({src['targets']} targets, {src['config']} config)"
    p = d["placo"]
    lines = [
        f"Compare: {what}; {d['ticks']} ticks at {d['rate_hz']:g} Hz over {src['duration_s']:.4g} s; "
        f"{d['robot']} ({d['ee']}); errors and joint distances from t >= {d['settle_s']:g} s",
        f"placo: one QP per tick, posture weight {p['posture_weight']:g} toward q_rest"
        + (f" (as a null-space pull: joints task weight {p['posture_task_weight']:.3g})"
           if p.get("posture_mapping") == "null-space" and p['posture_weight'] > 0 else "") + ", regularization "
        f"{p['regularization']:.3g}, |dq| <= v_max dt (x{p['velocity_scale']:g}), joint limits, its q through the "
        f"same simulated arm",
        f"timer: perf_counter_ns around Controller.tick / placo's step only, each method beside its own placo, "
        f"gc off; machine: {m['cpu']} x{m['cpu_count']}, python {m['python']}, pin {v['pin']}, placo {v['placo']}",
        "",
        f"{'':<11} {'position error mm':^26} {'rotation error mrad':^26} {'|q - q_placo| rad':^17} "
        f"{'tick us':^14} {'vs':>6} {'clamps':^11}",
        f"{'method':<11} {'mean':>8} {'p99':>8} {'max':>8} {'mean':>8} {'p99':>8} {'max':>8} {'mean':>8} {'max':>8} "
        f"{'median':>7} {'p99':>6} {'placo':>6} {'vel':>5} {'lim':>5}  status",
    ]
    for name, r in d["methods"].items():
        pe, re_, jd, t = r["pos_err_m"], r["rot_err_rad"], r["joint_dist_to_placo_rad"], r["tick_us"]
        ratio = r.get("median_vs_placo")
        st = ", ".join(f"{k} {c}" for k, c in r["status"].items())
        lines.append(
            f"{name:<11} {f(pe['mean'], 1e3):>8} {f(pe['p99'], 1e3):>8} {f(pe['max'], 1e3):>8} "
            f"{f(re_['mean'], 1e3):>8} {f(re_['p99'], 1e3):>8} {f(re_['max'], 1e3):>8} "
            f"{f(jd['mean']):>8} {f(jd['max']):>8} {f(t['median'], fmt='{:.1f}'):>7} {f(t['p99'], fmt='{:.1f}'):>6} "
            f"{'-' if ratio is None else f'{ratio:.2f}x':>6} {r['clamps']['velocity-clamped']:>5} "
            f"{r['clamps']['joint-limit']:>5}  {st}")
    pl = d["methods"].get(PLACO, {})
    notes = [f"vs placo: median tick time / placo's median in the same pass (> 1: slower); placo's row pools "
             f"{pl.get('passes', 1)} passes (medians " + " ".join(f"{x:.1f}" for x in pl.get("median_us_per_pass", []))
             + f" us{'' if pl.get('identical_passes', True) else '; the passes DIFFER'})",
             "clamps: ticks with status velocity-clamped / joint-limit (placo: ticks where its velocity / joint-limit "
             "bound was active)"]
    mismatch = {n: r["ref_mismatch_ticks"] for n, r in d["methods"].items() if r.get("ref_mismatch_ticks")}
    if mismatch:
        notes.append("shaping restarted while halted (reference differs from placo's) at ticks: "
                     + ", ".join(f"{n} {c}" for n, c in mismatch.items()))
    if d.get("plots"):
        notes.append("plots: " + " ".join(d["plots"]))
    if d.get("rrd"):
        notes.append(f"Rerun: {d['rrd']} ({d['rrd_method']}; placo's arm as the ghost under /{GHOST_PREFIX})")
    return "\n".join(lines + notes)


# ---------------------------------------------------------------------------- logs
def write_logs(out_dir, stream: Stream, lanes: list, tf_every: int, d: dict) -> dict:
    """Every lane's ticks as a run folder OUT/NAME (run.mcap through teleop.record.mcap_sink.McapSink, as
    ``teleop run`` writes it, and config.toml); returns {name: folder}. See the module docstring."""
    from teleop.config import dump
    from teleop.record.fingerprint import fingerprint
    from teleop.record.mcap_sink import McapSink

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot, fp, paths = stream.robot, fingerprint(), {}
    for lane in lanes:
        cfg = stream.cfg if lane.name == PLACO else \
            dataclasses.replace(stream.cfg, ik=dataclasses.replace(stream.cfg.ik, method=lane.name))
        folder = out / lane.name
        extra = {"compare_lane": lane.name, "compare_source": stream.source, "compare_settle_ticks":
                 d["settle_ticks"], "compare_settle_s": d["settle_s"]}
        if lane.name == PLACO:
            extra["compare_placo"] = {k: d["placo"][k] for k in ("posture_weight", "posture_mapping",
                                                                "posture_task_weight", "regularization")}
        meta = {"urdf_text": robot.urdf_text, "urdf_path": str(robot.urdf_path or ""),
                "joint_names": robot.joint_names, "nq": robot.nq, "nv": robot.nv, "ee_frame": robot.ee_frame,
                "freeze": list(robot.locked), "rate_hz": cfg.loop.rate_hz, "method": lane.name, "config": cfg.to_dict(),
                "q0": [float(x) for x in stream.q0], "seeds": {"scripted_jitter": int(stream.source.get("seed", 0))},
                "t0_unix_ns": int(stream.t0_unix_ns), "task": d["task"], "orientation_weight": d["orientation_weight"],
                "fingerprint": fp, "extra": extra}
        sink = McapSink(folder, meta, tf_every=tf_every)
        try:
            sink.write(lane.rows)
        finally:
            sink.close()
        dump(cfg, folder / "config.toml")
        paths[lane.name] = str(folder)
    return paths


# ---------------------------------------------------------------------------- plots
def _matplotlib():
    try:
        import matplotlib
    except ImportError:
        raise TeleopError("--plots needs matplotlib (pip install matplotlib)") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def write_plots(series: dict, out_dir, d: dict) -> list[str]:
    """The PNGs (PLOT_FILES) in out_dir; returns their paths."""
    plt = _matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = series["t"]
    names = [k for k in series if k != "t"]
    title = f"{d['compare']}: {d['robot']} at {d['rate_hz']:g} Hz"
    paths = []

    def lines(key: str, scale: float, ylabel: str, fname: str, skip_placo: bool = False) -> None:
        fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
        for name in names:
            if skip_placo and name == PLACO:
                continue
            y = np.asarray(series[name][key], float) * scale
            ax.plot(t, y, lw=1.6 if name == PLACO else 1.0, color="black" if name == PLACO else None,
                    ls="--" if name == PLACO else "-", label=name)
        ax.axvline(d["settle_s"], color="grey", lw=0.8, ls=":", label=f"settle {d['settle_s']:g} s")
        ax.set_yscale("symlog", linthresh=1e-3)  # linear near 0 (exact tracking), logarithmic above
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, ncol=4)
        fig.tight_layout()
        path = out / fname
        fig.savefig(path)
        plt.close(fig)
        paths.append(str(path))

    lines("pos", 1e3, "position error (mm)", PLOT_FILES[0])
    lines("rot", 1e3, "rotation error (mrad)", PLOT_FILES[1])
    lines("dist", 1.0, "|q - q_placo| (rad)", PLOT_FILES[2], skip_placo=True)

    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
    data = [np.asarray(series[n]["us"], float) for n in names]
    ax.boxplot(data, tick_labels=names, whis=(1, 99), showfliers=False)
    ax.set_yscale("log")
    ax.set_ylabel("compute per tick (us): Controller.tick / placo step")
    ax.set_title(f"{title}: tick time (box: quartiles, whiskers p1-p99)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    path = out / PLOT_FILES[3]
    fig.savefig(path)
    plt.close(fig)
    paths.append(str(path))
    return paths


# ---------------------------------------------------------------------------- Rerun
def write_rrd(path, stream: Stream, lane: _OurLane, placo: _PlacoLane, tf_every: int = 10,
              ghost_offset_m=(0.0, 0.0, 0.0)) -> str:
    """Our lane's recording (RerunSink) plus placo's arm as a ghost (see the module docstring)."""
    import pyarrow as pa
    import rerun as rr
    from rerun.urdf import UrdfTree

    from teleop.record.rerun_sink import RerunSink, _entity_name, _Joint, _repeat

    path = Path(path)
    robot, cfg = stream.robot, stream.cfg
    meta = {"urdf_text": robot.urdf_text, "ee_frame": robot.ee_frame, "nq": robot.nq, "nv": robot.nv,
            "joint_names": robot.joint_names, "urdf_path": str(robot.urdf_path or ""), "freeze": list(robot.locked),
            "run_id": f"compare {lane.name} vs placo ({path.stem})", "method": lane.name,
            "rate_hz": cfg.loop.rate_hz, "q0": [float(x) for x in stream.q0], "config": cfg.to_dict()}
    sink = RerunSink(path.parent, meta, filename=path.name, transform_every=tf_every)
    rec, root = sink.rec, sink.root_frame
    fp = GHOST_PREFIX + "/"
    try:
        # ---- the ghost, static: its model with prefixed frames, attached to our root, and a skeleton
        with RerunSink._urdf_file(robot.urdf_text, meta["urdf_path"]) as src:
            tree = UrdfTree.from_file_path(src, entity_path_prefix=GHOST_PREFIX, frame_prefix=fp,
                                           static_transform_entity_path=f"/{GHOST_PREFIX}/tf_static")
            try:
                tree.log_urdf_to_recording(rec)
            except Exception:  # e.g. meshes that cannot be resolved: the skeleton alone shows the ghost
                pass
        ghost_root = fp + tree.root_link().name
        rec.log(f"/{GHOST_PREFIX}/attach", rr.Transform3D(translation=np.asarray(ghost_offset_m, float),
                                                          parent_frame=root, child_frame=ghost_root), static=True)
        joints = [_Joint(j) for j in tree.joints()]
        by_name = {j.name: j for j in joints}
        model = robot.model
        moving = [(by_name[model.names[j]], model.joints[j].idx_q, model.joints[j].nq) for j in range(1, model.njoints)]
        driven = {j.name for j, _, _ in moving}
        frozen = [j for j in joints if j.kind in ("revolute", "continuous", "prismatic") and j.name not in driven]
        children: dict[str, list] = {}
        for j in joints:
            children.setdefault(j.parent, []).append(j.xyz)
        reach = float(sum(np.linalg.norm(x) for xs in children.values() for x in xs)) or 1.0
        radius = max(0.002, 0.012 * reach)
        used = set()
        for link in [tree.root_link().name] + [j.child for j in joints]:
            ent = _entity_name(link)
            while ent in used:
                ent += "_"
            used.add(ent)
            p = f"/{GHOST_PREFIX}/skeleton/{ent}"
            rec.log(p, rr.CoordinateFrame(fp + link), static=True)
            rec.log(p, rr.Points3D([[0.0, 0.0, 0.0]], radii=1.6 * radius, colors=[GHOST_COLOR]), static=True)
            strips = [[[0.0, 0.0, 0.0], [float(x) for x in xyz]] for xyz in children.get(link, []) if np.any(xyz)]
            if strips:
                rec.log(p, rr.LineStrips3D(strips, radii=radius, colors=[GHOST_COLOR]), static=True)
        rec.log(f"/series/error/{GHOST_PREFIX}/position_m", rr.SeriesLines(names="placo position error (m)",
                                                                           colors=[GHOST_COLOR[:3]]), static=True)
        rec.log(f"/series/error/{GHOST_PREFIX}/rotation_rad", rr.SeriesLines(names="placo rotation error (rad)",
                                                                             colors=[GHOST_COLOR[:3]]), static=True)
        rec.log("/series/error/joint_distance_to_placo_rad",
                rr.SeriesLines(names=f"|q_{lane.name} - q_placo| (rad)"), static=True)
        rec.log(f"/series/timing/{GHOST_PREFIX}_step_us", rr.SeriesLines(names="placo step, previous tick (µs)",
                                                                        colors=[GHOST_COLOR[:3]]), static=True)
        parents = tuple(fp + j.parent for j, _, _ in moving)
        childs = tuple(fp + j.child for j, _, _ in moving)
        dist = _joint_distance(robot, lane.q, placo.q)
        prev_us = np.concatenate(([math.nan], placo.times[:-1] * 1e-3))

        # ---- per batch: our rows through the sink, the ghost's columns beside them
        frozen_pending = bool(frozen)
        for a in range(0, stream.n, RRD_BATCH):
            b = min(stream.n, a + RRD_BATCH)
            rows = lane.rows[a:b]
            sink.write(rows)
            tick = np.ascontiguousarray(rows["tick"], np.int64)
            stamp = np.ascontiguousarray(rows["stamp_ns"], np.int64).view("datetime64[ns]")

            def index(at=None, tick=tick, stamp=stamp):
                tt, ss = (tick, stamp) if at is None else (tick[at], stamp[at])
                return [rr.TimeColumn("tick", sequence=tt), rr.TimeColumn("time", timestamp=ss)]

            for ent, values in ((f"/series/error/{GHOST_PREFIX}/position_m", placo.err_p[a:b]),
                                (f"/series/error/{GHOST_PREFIX}/rotation_rad", placo.err_r[a:b]),
                                ("/series/error/joint_distance_to_placo_rad", dist[a:b]),
                                (f"/series/timing/{GHOST_PREFIX}_step_us", prev_us[a:b])):
                rec.send_columns(ent, indexes=index(), columns=rr.Scalars.columns(
                    scalars=np.ascontiguousarray(values, np.float64)))
            pos = np.arange(b - a) if tf_every == 1 else np.flatnonzero(tick % tf_every == 0)
            if not len(pos):
                continue
            q = placo.q[a:b][pos]
            m, nj = len(pos), len(moving)
            trans, quat = np.empty((m, nj, 3)), np.empty((m, nj, 4))
            for k, (joint, iq, nqj) in enumerate(moving):
                values = q[:, iq] if nqj == 1 else np.arctan2(q[:, iq + 1], q[:, iq])
                trans[:, k], quat[:, k] = joint.transforms(values)
            quat *= np.where(quat[..., 3:] < 0, -1.0, 1.0)
            rec.send_columns(f"/{GHOST_PREFIX}/tf", indexes=index(np.repeat(pos, nj)), columns=rr.Transform3D.columns(
                translation=np.ascontiguousarray(trans.reshape(-1, 3), np.float32),
                quaternion=np.ascontiguousarray(quat.reshape(-1, 4), np.float32),
                parent_frame=_repeat(parents, m * nj), child_frame=_repeat(childs, m * nj)))
            if frozen_pending:
                tq = [j.transforms([j.locked_value()]) for j in frozen]
                rec.send_columns(f"/{GHOST_PREFIX}/tf", indexes=index(np.repeat(pos[:1], len(frozen))),
                                 columns=rr.Transform3D.columns(
                                     translation=np.concatenate([t for t, _ in tq]).astype(np.float32),
                                     quaternion=np.concatenate([r for _, r in tq]).astype(np.float32),
                                     parent_frame=pa.array([fp + j.parent for j in frozen], pa.utf8()),
                                     child_frame=pa.array([fp + j.child for j in frozen], pa.utf8())))
                frozen_pending = False
            sink.flush()
    finally:
        sink.close()
    return str(path)


# ---------------------------------------------------------------------------- CLI
def add_compare_parser(sub) -> argparse.ArgumentParser:
    """`teleop compare LOG | --source scripted:NAME [...]` on an argparse subparsers object."""
    s = sub.add_parser("compare", help="every IK method's chain and placo on the same target stream: errors, "
                                       "joint distance to placo, tick time, clamps")
    s.add_argument("log", nargs="?", help="a run folder or its run.mcap (the recorded targets)")
    s.add_argument("--source", help="scripted:NAME (circle, figure8, line, waypoints, hold) instead of a LOG")
    s.add_argument("--methods", help="comma-separated (default: every method that fits); placo always runs")
    s.add_argument("--robot", help="scripted: a robot preset (teleop robots) or a URDF path (robot.urdf); a LOG "
                                   "keeps its recorded robot")
    s.add_argument("--ee", help="scripted: end-effector frame (robot.ee; default: the preset's, 'ee' for a path)")
    s.add_argument("--config", help="TOML config (default: built-in defaults; for a LOG the recorded one)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any config key (repeatable)")
    s.add_argument("--duration", type=float, help="scripted: simulated seconds (default run.duration_s); "
                                                  "LOG: compare only this much")
    s.add_argument("--settle", type=float, default=SETTLE_S, help="errors count from this time on, s (default 1)")
    s.add_argument("--seed", type=int, default=0, help="scripted: the jitter's seed")
    s.add_argument("--plots", metavar="DIR", help="write PNG plots (matplotlib) into DIR")
    s.add_argument("--rrd", metavar="PATH", help="write a Rerun recording: one method's arm, placo's as a ghost")
    s.add_argument("--rrd-method", help="the method in --rrd (default dls)")
    s.add_argument("--out", metavar="DIR", help="write every lane's ticks as DIR/NAME/run.mcap (+ config.toml; "
                                                "placo too) and DIR/compare.json, DIR/compare.txt")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(fn=cmd_compare)
    return s


def cmd_compare(args) -> int:
    if bool(args.log) == bool(args.source):
        raise InputError("compare needs exactly one of LOG or --source scripted:NAME")
    if args.source and not args.source.startswith(SCRIPTED):
        raise InputError(f"--source {args.source!r}: expected scripted:NAME (a recorded run goes as LOG)")
    sets = list(args.set or [])
    if args.robot or args.ee:
        if args.log:
            raise InputError("compare LOG keeps the robot it was recorded with: --robot / --ee are for --source")
        sets += [f"robot.urdf={args.robot}"] * bool(args.robot) + [f"robot.ee={args.ee}"] * bool(args.ee)
    cfg = load_config(args.config) if args.config else None
    d = compare(args.source or args.log, methods=args.methods, config=cfg, out_plots=args.plots,
                rrd_path=args.rrd, duration_s=args.duration, settle_s=args.settle, rrd_method=args.rrd_method,
                seed=args.seed, overrides=sets or None, out_dir=args.out, progress=True)
    print(json.dumps(d) if args.json else format_table(d))
    return 0
