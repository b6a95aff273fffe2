"""The lanes: our chain (Pipeline) per method and placo (PlacoReference) beside it, and the passes that run
them tick by tick (see teleop.compare's docstring)."""

from __future__ import annotations

import dataclasses
import gc
import math
import time

import numpy as np
import pinocchio as pin

from teleop.compare.streams import Stream
from teleop.control.controller import Controller, ControllerState, Status
from teleop.control.pipeline import Pipeline
from teleop.ik.reference import PLACO
from teleop.pose import pose_errors
from teleop.runner import controller_params, make_arm

_VEL_TOL = 1e-6                   # placo's |dq_i| >= (1 - tol) v_max dt counts as velocity-bound
_LIM_TOL = 1e-9                   # q_i within this of a limit counts as at the limit (rad or m)
POSTURE_MAPPING = "null-space"    # PlacoReference's posture: the same null-space pull per step as ours
PLACO_METHOD_INDEX = 255          # the /teleop/tick "method" of placo's log (not an index into METHODS)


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
        self.name, self.robot, self.dt = name, robot, stream.dt
        self.goals = _Goals(goal_ctl)
        self.q = np.empty((n, robot.nq))           # measured q at each tick (before its command)
        self.err_p = np.full(n, np.nan)
        self.err_r = np.full(n, np.nan)
        self.times = np.zeros(n, np.int64)
        self.status = np.zeros(n, np.int16)
        self.p_ee = np.full((n, 3), np.nan)        # the measured end-effector position, m
        self.p_goal = np.full((n, 3), np.nan)      # the goal's position (NaN before the first), m
        self.effort = np.full(n, np.nan)            # a physics arm's peak |effort| / effort limit after each tick

    def after_step(self, k: int, arm, q_cmd) -> None:
        """What the arm did with tick k's command: a physics arm's peak effort ratio."""
        limit = getattr(arm, "effort_limit", None)
        if limit is not None:
            self.effort[k] = float(np.max(np.abs(arm.efforts) / limit))

    def measure(self, k: int, q, ref):
        T = self.robot.fk(q)
        self.q[k] = q
        goal = self.goals.update(ref, T)
        self.p_ee[k] = T.translation
        if goal is not None:
            self.p_goal[k] = goal.translation
            self.err_p[k], self.err_r[k] = pose_errors(T, goal)
        return T, goal


class _OurLane(_Lane):
    def __init__(self, name: str, stream: Stream, goal_ctl: Controller, rows: bool = False):
        super().__init__(name, stream, goal_ctl)
        cfg = dataclasses.replace(stream.cfg, ik=dataclasses.replace(stream.cfg.ik, method=name))
        self.ctl = Controller(stream.robot, controller_params(cfg), q_rest=stream.q_rest)
        self.timed = _TimedController(self.ctl)

        arm = make_arm(stream.robot, stream.q0, stream.dt, cfg.sim)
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
        self.after_step(k, pipe.arm, q_cmd)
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
        self.arm = make_arm(robot, stream.q0, stream.dt, cfg.sim)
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
        self.after_step(k, self.arm, q_next)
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


def run_passes(stream: Stream, refs: list, names: list[str], goal_ctl: Controller, *, logs: bool,
               rrd_lane: str | None, say, progress: bool) -> list:
    """One pass per method, each beside its own placo (placo alone when no method fits); returns their lanes.
    Lanes keep their rows when `logs`, and the lane of method `rrd_lane` does."""
    passes = [[_OurLane(name, stream, goal_ctl, rows=logs or name == rrd_lane),
               _PlacoLane(stream, goal_ctl, rows=logs and i == 0)] for i, name in enumerate(names)] \
        or [[_PlacoLane(stream, goal_ctl, rows=logs)]]
    for i, lanes in enumerate(passes):
        what = ", ".join(lane.name for lane in lanes)
        say(f"pass {i + 1}/{len(passes)} ({what}), {stream.n} ticks")
        _run_pass(stream, refs, lanes, (lambda m, i=i: say(f"pass {i + 1}/{len(passes)}: {m}")) if progress else None)
    return passes
