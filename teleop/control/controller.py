"""Controller.tick: one (or k) partial IK steps toward the shaped reference, then the safety layer.

    state, q_command, status = controller.tick(state, q_measured, reference, t)

No clock reads and no I/O: time and the reference are arguments, the memory is the explicit
ControllerState, so a replay from the same inputs is bit-identical.

Each tick, working from the MEASURED q:
1. Goal. Absolute mode: the reference pose. Relative mode (clutch): while engaged, the operator's motion
   since engaging is applied to the end-effector pose captured at engage (position added in world axes,
   rotation R_op R_op,engage^T applied on the world side). Fresh = the newest target is younger than
   hold_after_s and engaged.
2. Mode. TRACK follows the goal. HOLD (no fresh target for hold_after_s, or the deadman released) keeps
   converging to the last valid goal. HALT (no fresh target for halt_after_s) decelerates to rest within
   the acceleration limit and stays; it resumes only when a fresh target lies within resume_distance_m and
   resume_angle_rad of the end-effector, or on re-engaging in relative mode (the clutch re-captures the
   pose, so there is never a lurch). A target beyond that distance while halted is refused
   (status rejected-input).
3. IK: k = steps_per_tick partial steps q <- q + alpha dq of the configured method (posture term on
   redundant arms), the task error clipped to max_error_m; v_des = (q_ik - q) / dt.
4. Safety, in this order: joint velocity limit (one factor for all joints, keeping direction); Cartesian
   end-effector speed limit (one factor); singularity scaling (the measure: the condition number of the end-effector
   Jacobian with its linear rows over the arm's length scale, unit-free; speed scaled down as it rises from
   cond_slowdown to cond_halt, halting once it has cut the speed to SINGULAR_SNAP, halt above — unless the
   command leads away from the singularity, judged one tick ahead: the measure at q + v dt below this tick's
   (_leads_away); such a command always passes, so an arm at an exactly singular pose (any motion leads away)
   can always leave it; hysteresis: a singular halt is left only below cond_slowdown or by a command that
   leads away); joint
   acceleration limit (the change of velocity scaled by one factor, keeping its direction); joint position
   limits with a margin (each joint's speed limited so that it can still stop before lower + margin /
   upper - margin at its acceleration limit, and within its acceleration bound); the end-effector speed
   limit again on the final command (blending in v_prev, whose twist at this q can be over the limit, or a
   position limit's clipping, may have raised it): pulled back toward an anchor that meets every limit
   (_ee_speed_pullback); NaN guard (a non-finite command is replaced by braking).
   The acceleration limit comes after the scalings (which all shrink v), and the pullback keeps every joint
   limit (each is a convex set holding both ends of its segment), so every limit holds at once — except the
   end-effector speed where v_prev itself is over it at this q by more than one tick of braking at the full
   acceleration limit removes: then the excess shrinks at that rate and the tick counts in ee_speed_over.
5. Status: one code per tick, the most important that applied (see Status).
Faults: an exception raised anywhere in the IK part of the tick (the method's step, the task, the
kinematics, the condition number) is never swallowed silently: the tick halts (mode HALT, v_des = 0, so
the safety layer brakes within the acceleration limit; status HALTED), the step memory is reset, and the
traceback text is kept in ControllerState.fault (the first one) with ControllerState.faults counting them;
the caller (teleop.runner) prints it. The halt is not left before the arm has come to rest (v = 0); then
the HALT rules above apply (a fresh target near the end-effector, or re-engaging in relative mode); a
method that keeps raising keeps the arm halted.
"""

from __future__ import annotations

import dataclasses
import math
import traceback
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import pinocchio as pin

from teleop.control.safety import (COND_DEADBAND, COND_SINGULAR, ERROR_FLOOR, STATUS_TOL, ee_speed_excess,
                                   segment_fraction, singularity_scale, stopping_speed, uniform_scale)
from teleop.errors import InputError
from teleop.ik import kernel as kernel_mod
from teleop.ik.methods import StepState, check_fits, get_method
from teleop.ik.tasks import LIVE_TASKS, make_task
from teleop.params import ControllerParams  # declared once there: dt and the [ik] and [safety] config sections
from teleop.robot import Robot


ORIENTATION_WEIGHT_FRACTION = 0.05  # weighted-pose's default weight: this fraction of the arm's length scale, m/rad


class Status(IntEnum):
    """Per-tick status, ordered from least to most important (the highest that applied is reported)."""

    OK = 0
    INTERPOLATED = 1
    EXTRAPOLATED = 2
    VELOCITY_CLAMPED = 3
    SINGULAR_SLOWDOWN = 4
    JOINT_LIMIT = 5
    REJECTED_INPUT = 6
    STALE_HOLD = 7
    SINGULAR_HALT = 8
    HALTED = 9

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", "-")


TRACK, HOLD, HALT = "track", "hold", "halt"
# the step methods' parameters that ControllerParams declares (the [ik] section's damping, rcond, posture_weight)
_STEP_PARAMS = tuple(f.name for f in dataclasses.fields(StepState)
                     if not f.metadata.get("memory") and f.name in {g.name for g in dataclasses.fields(ControllerParams)})


@dataclass
class ControllerState:
    """The controller's whole memory (explicit, so replays are exact)."""

    mode: str = HALT                 # start at rest until a target near the arm arrives
    v: np.ndarray | None = None      # last commanded joint velocity (nv)
    goal: pin.SE3 | None = None      # last valid goal pose (world)
    engaged: bool = False
    session: str | None = None
    clutch_ee: pin.SE3 | None = None  # relative mode: ee pose at engage
    clutch_op: pin.SE3 | None = None  # relative mode: operator pose at engage
    cond_prev: float = 1.0
    singular_halt: bool = False
    step: StepState = field(default_factory=StepState)
    err_pos_m: float = math.nan      # |p_goal - p_ee| at this tick's measured q (nan without a goal)
    err_rot_rad: float = math.nan    # angle(R_ee^T R_goal)
    err: np.ndarray = field(default_factory=lambda: np.zeros(6))  # task error e at q (v, w), ee frame; 0 when no IK step ran
    T_ee: pin.SE3 | None = None      # end-effector pose at this tick's measured q
    iterations: int = 0              # IK steps taken this tick
    captured: bool = False           # relative mode: the clutch was (re)captured at this tick
    inhibit: bool = False            # set by the caller (e.g. the log failed): no target is fresh -> hold, halt
    fault: str | None = None         # traceback text of the first exception raised in the IK part of a tick
    faults: int = 0                  # ticks whose IK part raised (each one halted the arm)
    fault_braking: bool = False      # a fault halted the arm: no resume before it has come to rest
    ee_speed_over: int = 0           # ticks whose command stayed over the end-effector speed limits (v_prev was
                                     # over them at the new q by more than one tick of braking removes)


def _se3(p, quat_xyzw) -> pin.SE3:
    x, y, z, w = quat_xyzw
    return pin.SE3(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix(), np.asarray(p, float))


class Controller:
    """The per-tick controller for one robot and one parameter set."""

    def __init__(self, robot: Robot, params: ControllerParams = ControllerParams(), q_rest=None):
        self.robot, self.p = robot, params
        self.task = make_task(*resolve_task(robot, params.task, params.orientation_weight))
        self.method = get_method(params.method)
        check_fits(self.method, (self.task.dim, robot.nv))
        self.alpha = params.alpha or self.method.alpha
        self.q_rest = robot.middle() if q_rest is None or len(q_rest) == 0 else robot.check_q(q_rest)
        self.v_max = robot.velocity_limit * params.velocity_scale
        self.a_max = robot.acceleration_limit * params.acceleration_scale
        self.dv_max = self.a_max * params.dt
        iq, iv = robot.limit_q_idx, robot.limit_v_idx
        self._iq, self._iv = iq, iv
        self._lo_q = robot.lower[iq] + params.position_margin_rad
        self._hi_q = robot.upper[iq] - params.position_margin_rad
        self._a_lim = self.a_max[iv]
        self._a_lim2 = np.concatenate((self._a_lim, self._a_lim))
        self.kernel = None  # the compiled tick (teleop.ik.kernel), or None for this module's numpy tick
        if kernel_mod.resolve(params.kernel) and (params.kernel == "on" or kernel_mod.has_method(params.method)):
            self.kernel = _KernelTick(self)
            self.tick = self.kernel.tick

    @property
    def task_label(self) -> str:
        """The task it runs, e.g. "pose" or "weighted-pose (orientation weight 0.0239 m/rad)"."""
        w = getattr(self.task, "weight", None)
        return self.task.name + ("" if w is None else f" (orientation weight {w:.3g} m/rad)")

    @property
    def path(self) -> str:
        """The IK code path: "compiled" (the C++ kernel) or "numpy"."""
        return kernel_mod.path_name(self.kernel is not None)

    def initial_state(self) -> ControllerState:
        if self.kernel is not None:
            return KernelState(self.kernel.k.initial_state())
        return ControllerState(v=np.zeros(self.robot.nv),
                               step=self._step_state())

    def _step_state(self) -> StepState:
        """A fresh StepState: the step parameters ControllerParams declares (damping, rcond, posture_weight) copied
        by name, StepState's defaults for the others."""
        return StepState(**{name: getattr(self.p, name) for name in _STEP_PARAMS})

    # ------------------------------------------------------------------ the tick
    def tick(self, state: ControllerState, q, reference, t: float):
        """Advance the controller by one tick at time t (s) from the measured q. The state is updated in
        place and returned (copy it first to keep the old one). The steps of the module docstring: the goal,
        the mode, the IK toward the goal, the safety layer (the kernel's tick has the same parts)."""
        p, robot = self.p, self.robot
        st = state
        status = Status.OK
        T_ee, J_local = robot.fk_jacobian(q)
        T_ee = pin.SE3(T_ee)
        st.T_ee = T_ee
        st.iterations = 0
        goal, fresh, status = self._goal(st, reference, T_ee, status)
        rejected = self._transition(st, reference, goal, fresh, T_ee)
        v_des, cond, status = self._ik_toward_goal(st, q, T_ee, J_local, status)
        v, status = self._safety(st, q, J_local, v_des, cond, status)
        st.v = v
        q_cmd = robot.clamp(robot.integrate(q, v * p.dt))
        return st, q_cmd, (Status.REJECTED_INPUT if rejected else status)

    def _transition(self, st: ControllerState, reference, goal, fresh: bool, T_ee: pin.SE3) -> bool:
        """The mode transitions (TRACK, HOLD, HALT and the resume rule); the goal kept while tracking. Returns
        whether a fresh target was refused (too far from the arm to resume on)."""
        p = self.p
        age = reference.age_s if reference is not None and reference.kind != "none" else math.inf
        rejected = False
        if st.mode == HALT:
            if st.fault_braking:  # after a fault the brake to rest completes before any resume
                st.fault_braking = bool(np.any(st.v))
            if not st.fault_braking and fresh and goal is not None:
                dp, dr = _distance(T_ee, goal)
                # relative mode: a (re-)engage re-captured the clutch at the ee this tick: goal == ee
                if st.captured or (dp <= p.resume_distance_m and dr <= p.resume_angle_rad):
                    st.mode = TRACK
                elif reference.new_target:
                    rejected = True  # a fresh target too far from the arm to resume on
        elif age > p.halt_after_s:
            st.mode = HALT
        elif not fresh:
            st.mode = HOLD
        else:
            st.mode = TRACK
        if st.mode == TRACK and goal is not None:
            st.goal = goal
            if reference.new_target and self.method.name == "gd-bb":
                st.step.reset()  # Barzilai-Borwein's memory is about one target
        return rejected

    def _ik_toward_goal(self, st: ControllerState, q, T_ee: pin.SE3, J_local, status: Status):
        """steps_per_tick partial steps of the method toward the goal from the measured q (or braking): (v_des,
        the singularity measure at q, status). A fault in it halts (module docstring, "Faults")."""
        p, robot = self.p, self.robot
        v_des = np.zeros(robot.nv)
        cond = st.cond_prev
        if st.goal is not None:
            st.err_pos_m, st.err_rot_rad = _distance(T_ee, st.goal)
        st.err[:] = 0.0  # filled below when an IK step runs
        if st.mode != HALT and st.goal is not None:
            try:
                q_ik = q
                J_local_k = J_local  # J_local stays the Jacobian at the measured q (the speed limit's)
                for k in range(p.steps_per_tick):
                    if k:
                        T_ee_k, J_local_k = robot.fk_jacobian(q_ik)
                    else:
                        T_ee_k = T_ee
                    e, J = self.task.evaluate_raw(T_ee_k, J_local_k, st.goal)
                    if k == 0:
                        st.err[:e.size] = e  # unweighted; a position task's in world axes, the rest 0
                    if float(e @ e) <= ERROR_FLOOR * ERROR_FLOOR:
                        e = np.zeros(e.size)  # at the goal to rounding: no step (the step of noise is noise)
                    st.iterations = k + 1
                    n = math.sqrt(float(e[:3] @ e[:3]))
                    if n > p.max_error_m:
                        e = e * (p.max_error_m / n)
                    e, J = self.task.weigh(e, J)
                    if k == 0:  # the singularity measure: the length-scaled Jacobian at the measured q
                        cond = self._measure(J_local)
                    d_post = robot.difference(q_ik, self.q_rest) if p.posture_weight > 0 else None
                    dq = self.method.step(J, e, st.step, d_post)
                    q_next = robot.integrate(q_ik, self.alpha * dq)
                    st.step.took_step(robot.difference(q_ik, q_next))
                    q_ik = q_next
                v_des = robot.difference(q, q_ik) / p.dt
                if st.mode == HOLD:
                    status = max(status, Status.STALE_HOLD)
            except Exception:  # a bug or a numerical failure in the IK part: halt, never swallow it
                st.faults += 1
                if st.fault is None:
                    st.fault = traceback.format_exc()
                st.mode = HALT
                st.fault_braking = True
                st.step.reset()
                st.iterations = 0
                v_des = np.zeros(robot.nv)
                cond = st.cond_prev
                status = max(status, Status.HALTED)
        else:
            status = max(status, Status.HALTED)
        return v_des, cond, status

    def _safety(self, st: ControllerState, q, J_local, v_des, cond: float, status: Status):
        """The safety layer on v_des, in the module docstring's order: (the command v, status)."""
        p = self.p
        k_v = uniform_scale(v_des, self.v_max)
        v_des *= k_v
        tw = J_local @ v_des  # ee twist in its own axes: the norms are the same in world axes
        lin, ang = float(tw[:3] @ tw[:3]), float(tw[3:] @ tw[3:])
        k_c = min(1.0, p.max_ee_speed_mps / math.sqrt(max(lin, 1e-300)),
                  p.max_ee_angular_speed_radps / math.sqrt(max(ang, 1e-300)))
        v_des *= k_c
        if k_v < 1.0 - STATUS_TOL or k_c < 1.0 - STATUS_TOL:
            status = max(status, Status.VELOCITY_CLAMPED)
        if st.mode != HALT and st.goal is not None:
            moving_away = cond > p.cond_slowdown and self._leads_away(q, v_des, cond)
            k_s = 1.0 if moving_away else singularity_scale(cond, p.cond_slowdown, p.cond_halt)
            if st.singular_halt and cond > p.cond_slowdown and not moving_away:
                k_s = 0.0  # hysteresis: stay halted until below cond_slowdown or the command leads away
            st.singular_halt = k_s == 0.0
            if k_s < 1.0:
                v_des *= k_s
                status = max(status, Status.SINGULAR_HALT if k_s == 0.0 else Status.SINGULAR_SLOWDOWN)
            st.cond_prev = cond
        v_prev = st.v
        dv = v_des - v_prev
        k_a = uniform_scale(dv, self.dv_max)
        v = v_prev + k_a * dv
        if k_a < 1.0 - STATUS_TOL and status < Status.VELOCITY_CLAMPED:
            status = Status.VELOCITY_CLAMPED
        if self._iq.size:
            v, hit = self._position_limits(q, v, v_prev)
            if hit:
                status = max(status, Status.JOINT_LIMIT)
        tw = J_local @ v  # the final command's end-effector speed: blending in v_prev may have raised it
        excess = ee_speed_excess(tw, p.max_ee_speed_mps, p.max_ee_angular_speed_radps)
        if excess > 1.0:
            v, over = self._ee_speed_pullback(J_local, q, v, v_prev, tw)
            st.ee_speed_over += over
            if excess > 1.0 + STATUS_TOL:
                status = max(status, Status.VELOCITY_CLAMPED)
        if not np.all(np.isfinite(v)):
            v = v_prev - np.clip(v_prev, -self.dv_max, self.dv_max)  # NaN guard: brake
            status = max(status, Status.REJECTED_INPUT)
        return v, status

    # ------------------------------------------------------------------ helpers
    def _leads_away(self, q, v, cond: float) -> bool:
        """Whether the command v leads away from the singularity: the measure one tick ahead, at q + v dt, is
        below this tick's by more than COND_DEADBAND (a standstill never leads away)."""
        if not np.all(np.isfinite(v)) or not np.any(v):
            return False
        J_next = self.robot.fk_jacobian(self.robot.integrate(q, v * self.p.dt))[1]
        return self._measure(J_next) < cond * (1.0 - COND_DEADBAND)

    def _measure(self, J_local) -> float:
        """The singularity measure at an end-effector Jacobian (LOCAL): the condition number of its length-scaled
        rows (Robot.scaled_jacobian), the linear rows only for the position task (the rotation is free)."""
        Js = self.robot.scaled_jacobian(J_local)
        return _cond(Js[:3] if self.task.dim == 3 else Js)

    def _goal(self, st: ControllerState, ref, T_ee: pin.SE3, status: Status):
        """(goal pose or None, fresh, status) from the reference, updating the clutch."""
        st.captured = False
        if ref is None or ref.kind == "none" or ref.position_m is None:
            return None, False, status
        if ref.kind == "interpolated":
            status = Status.INTERPOLATED
        elif ref.kind == "extrapolated":
            status = Status.EXTRAPOLATED
        fresh = ref.engaged and ref.age_s <= self.p.hold_after_s and not st.inhibit
        T_op = _se3(ref.position_m, ref.quat_xyzw)
        if ref.mode != "relative":
            st.engaged, st.clutch_ee = ref.engaged, None
            return (T_op if ref.engaged else None), fresh, status
        # relative mode: (re)capture on engage or on a new session
        if ref.engaged and (not st.engaged or st.clutch_ee is None or ref.session != st.session):
            st.clutch_ee, st.clutch_op = T_ee, T_op
            st.captured = True
            st.step.reset()
        st.engaged, st.session = ref.engaged, ref.session
        if not ref.engaged or st.clutch_ee is None:
            return None, False, status
        R = T_op.rotation @ st.clutch_op.rotation.T @ st.clutch_ee.rotation
        p = st.clutch_ee.translation + (T_op.translation - st.clutch_op.translation)
        return pin.SE3(R, p), fresh, status

    def _position_box(self, q, v_prev):
        """Per bounded joint (limit_v_idx): the speeds [lo, hi] from which it can still stop before its limit
        (minus the margin), widened to stay within its acceleration bound around v_prev; lo <= 0 <= hi."""
        iq, iv = self._iq, self._iv
        qi = q[iq]
        room = stopping_speed(np.concatenate((self._hi_q - qi, qi - self._lo_q)), self._a_lim2, self.p.dt)
        m = qi.size
        # never demand more deceleration than the limit allows: the bound moves at most a dt per tick
        hi = np.maximum(room[:m], v_prev[iv] - self.dv_max[iv])
        lo = np.minimum(-room[m:], v_prev[iv] + self.dv_max[iv])
        return lo, hi

    def _position_limits(self, q, v, v_prev):
        """Each bounded joint's speed clipped to its _position_box. Returns (v, whether any joint was limited by
        more than STATUS_TOL of its acceleration bound: the status's)."""
        iv = self._iv
        lo, hi = self._position_box(q, v_prev)
        vi = v[iv]
        clipped = np.clip(vi, lo, hi)
        change = np.abs(clipped - vi)
        if np.any(change):
            v = v.copy()
            v[iv] = clipped
        return v, bool(np.any(change > STATUS_TOL * self.dv_max[iv]))

    def _ee_speed_pullback(self, J, q, v, v_prev, tw):
        """The final command v (within every joint limit) is over the end-effector speed limits at this q.
        Pull it back along the segment toward an anchor that meets every joint limit and the speed limits: v_prev
        kept inside the position box (the speed limits hold on the segment, the norms being convex), or else
        v_prev braked at the full acceleration limit (one factor, keeping its direction). Where neither anchor
        meets the speed limits (v_prev itself is over them at this q by more than one tick of braking removes),
        the braked anchor is taken (or v, when it is less over) and the tick counts as over: the excess shrinks
        at the full acceleration limit. Returns (v, 1 when still over the limits, else 0)."""
        p, iv = self.p, self._iv
        lin, ang = p.max_ee_speed_mps, p.max_ee_angular_speed_radps
        lo, hi = self._position_box(q, v_prev) if iv.size else (None, None)

        def into_box(u):
            if lo is not None:
                u[iv] = np.clip(u[iv], lo, hi)
            return u

        a = into_box(v_prev.copy())
        ta = J @ a
        if ee_speed_excess(ta, lin, ang) > 1.0:
            a = into_box(v_prev - uniform_scale(v_prev, self.dv_max) * v_prev)
            ta = J @ a
            ex = ee_speed_excess(ta, lin, ang)
            if ex > 1.0:
                return (v, 1) if ee_speed_excess(tw, lin, ang) <= ex else (a, 1)
        d = tw - ta
        s = min(segment_fraction(ta[:3], d[:3], lin), segment_fraction(ta[3:], d[3:], ang))
        return a + s * (v - a), 0


_MODES = (TRACK, HOLD, HALT)  # the kernel's mode codes
_TASK_IDS = {name: i for i, name in enumerate(LIVE_TASKS)}  # the kernel's task codes (its enum Task)
_KINDS = {"interpolated": 0, "extrapolated": 1, "held": 2, "none": 3}
_STATUSES = tuple(Status)


def _se3_of(M: np.ndarray) -> pin.SE3:
    return pin.SE3(M[:3, :3].copy(), M[:3, 3].copy())


class KernelState:
    """ControllerState's interface over the kernel's state (a C++ object): the same fields, read from it.
    ``copy()`` gives an independent state."""

    __slots__ = ("c", "_M")

    def __init__(self, c):
        self.c, self._M = c, np.empty((4, 4))

    def copy(self) -> "KernelState":
        return KernelState(self.c.copy())

    @property
    def mode(self) -> str:
        return _MODES[self.c.mode]

    @mode.setter
    def mode(self, value: str) -> None:
        self.c.mode = _MODES.index(value)

    @property
    def goal(self) -> pin.SE3 | None:
        if not self.c.has_goal:
            return None
        self.c.goal(self._M)
        return _se3_of(self._M)

    @property
    def T_ee(self) -> pin.SE3 | None:
        if not self.c.has_T_ee:
            return None
        self.c.T_ee(self._M)
        return _se3_of(self._M)

    @property
    def inhibit(self) -> bool:
        return self.c.inhibit

    @inhibit.setter
    def inhibit(self, value: bool) -> None:
        self.c.inhibit = bool(value)

    def write_poses(self, out: np.ndarray) -> bool:
        """goal and end-effector poses into out (14: p, quat xyzw of each) for a log row; True with a goal."""
        return self.c.write_poses(out)

    def __getattr__(self, name):  # v, err, err_pos_m, err_rot_rad, iterations, captured, fault, faults, ...
        return getattr(self.c, name)


# ControllerParams fields that the kernel's ControllerParams does not hold: each reaches the kernel another way.
# Every other field is copied by name (_KernelTick), so a new one that the kernel lacks fails at once.
KERNEL_PARAMS_ELSEWHERE = {
    "damping": "step",  # the step methods' parameters: kp.step, a StepParams (step_params of the StepState)
    "rcond": "step",
    "posture_weight": "step",
    "position_margin_rad": "constructor",  # the position limits' margin: a Controller constructor argument
    "velocity_scale": "constructor",  # applied in Controller.v_max, passed to the kernel's constructor
    "acceleration_scale": "constructor",  # applied in Controller.a_max, likewise
    "kernel": "choice",  # the choice of this code path itself
}


class _KernelTick:
    """Controller.tick on the C++ kernel: the same contract, one call into C++ per tick."""

    def __init__(self, ctl: "Controller"):
        """Build the kernel's Controller for `ctl`: its ControllerParams filled field by field from ctl.p (the
        values the kernel holds in its own form: the method and task as ids, alpha and the orientation weight
        resolved; the rest by name, units as declared in teleop.params), plus the robot's length scale (m)
        and the step parameters.

        Args:
            ctl: the Controller whose tick this runs (its robot, params, resolved task and limits).
        """
        from teleop.ik.kernel import _kernel as k, robot_args, step_params
        robot, p = ctl.robot, ctl.p
        kp = k.ControllerParams()
        resolved = {"method": k.method_id(p.method), "alpha": ctl.alpha, "task": _TASK_IDS[ctl.task.name],
                    "orientation_weight": getattr(ctl.task, "weight", 0.0)}
        for f in dataclasses.fields(p):
            if f.name in KERNEL_PARAMS_ELSEWHERE:
                continue
            if not hasattr(kp, f.name):
                raise TypeError(f"ControllerParams.{f.name} has no counterpart in the kernel's ControllerParams "
                                 "(teleop/ik/kernel/kernel.cpp): add it there, or to KERNEL_PARAMS_ELSEWHERE")
            setattr(kp, f.name, resolved.get(f.name, getattr(p, f.name)))
        kp.length_scale = robot.length_scale  # the kernel's own fields: the robot's, and the step parameters
        kp.step = step_params(ctl._step_state())
        c = np.ascontiguousarray
        self.k = k.Controller(*robot_args(robot), kp, c(ctl.q_rest, float), c(ctl.v_max, float),
                              c(ctl.a_max, float), c(robot.lower, float), c(robot.upper, float),
                              [int(i) for i in robot.limit_q_idx], [int(i) for i in robot.limit_v_idx],
                              float(p.position_margin_rad))
        self._kernel, self._TickReference = k, k.TickReference
        self._ref, self._none = k.TickReference(), k.TickReference()  # the latter: kind 3, no reference
        self._sessions: dict = {}
        self._step = self.k.step

    def reference(self, reference, out=None):
        """The kernel's form (a TickReference) of a teleop.control.shaping.Reference (None: no reference);
        into `out` when given. Relative-mode sessions get an id each, stable for this controller."""
        if reference is None or reference.position_m is None or reference.kind == "none":
            return None
        r = self._kernel.TickReference() if out is None else out
        rel = reference.mode == "relative"
        session = -1
        if rel:
            session = self._sessions.setdefault(reference.session, len(self._sessions))
        r.set(_KINDS[reference.kind], reference.age_s, reference.new_target, reference.position_m,
              reference.quat_xyzw, rel, reference.engaged, session)
        return r

    def tick(self, state: KernelState, q, reference, t: float):
        """Controller.tick(state, q, reference, t) -> (state, q_command, status) on the kernel. `reference`: a
        teleop.control.shaping.Reference, None, or already in the kernel's form (a TickReference, as the
        compiled shaping hands it over; a default one is "no reference"): then the call goes straight into C++."""
        if type(reference) is not self._TickReference:
            reference = self.reference(reference, self._ref)
            if reference is None:
                reference = self._none
        q_cmd, code = self._step(state.c, q, reference)
        return state, q_cmd, _STATUSES[code]


def resolve_task(robot: Robot, task: str, orientation_weight: float = 0.0) -> tuple[str, float]:
    """(task, orientation weight m/rad) the controller runs. "auto": the pose task on an arm with 6 or more joints,
    else weighted-pose (a 6-D target is out of a 5-joint arm's reach in general: position first, orientation as
    far as the arm allows). A weight of 0 on weighted-pose: ORIENTATION_WEIGHT_FRACTION of the arm's length scale."""
    if task == "auto":
        task = "pose" if robot.nv >= 6 else "weighted-pose"
    if task not in LIVE_TASKS:
        raise InputError(f"the controller runs the tasks {', '.join(LIVE_TASKS)} (or auto), not {task!r}")
    w = float(orientation_weight)
    if task == "weighted-pose" and w == 0.0:
        w = ORIENTATION_WEIGHT_FRACTION * robot.length_scale
    return task, (w if task == "weighted-pose" else 0.0)


def _distance(T_a: pin.SE3, T_b: pin.SE3) -> tuple[float, float]:
    d = T_b.translation - T_a.translation
    w = pin.log3(T_a.rotation.T @ T_b.rotation)
    return math.sqrt(float(d @ d)), math.sqrt(float(w @ w))


def _cond(J: np.ndarray) -> float:
    """Condition number of J from its singular values (accurate to eps cond; the Gram matrix's eigenvalues are only
    to eps cond^2); infinite above COND_SINGULAR, where it is rounding noise (the kernel's rule too)."""
    s = np.linalg.svd(J, compute_uv=False)
    if s[-1] <= 0.0:
        return math.inf
    c = float(s[0] / s[-1])
    return math.inf if c > COND_SINGULAR else c
