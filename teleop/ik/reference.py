"""placo's KinematicsSolver (a QP per step, eiquadprog) behind teleop's interfaces: the comparison side.

`PlacoReference(robot)` builds a placo model from the same (mesh-stripped) URDF text as `robot` and offers
- ``solve(target, q0) -> IKResult``: placo's one-QP-step ``solver.solve(True)`` repeated from q0 until our
  tolerances hold, measured with OUR measure (``teleop.pose.pose_errors`` on ``robot.fk`` of the mapped q),
  iterations counted as in ``teleop.ik.solve`` (steps taken; 0 when q0 already meets the tolerances);
- ``step(q, target) -> q_next``: one QP per control tick, with velocity limits ``|dq| <= v_max * dt``.

The QP (placo's soft tasks; cost ``weight * |A dq - b|^2``):
- "pose": a frame task on ``robot.ee_frame`` (position weight 1 per m, orientation weight 1 per rad). placo's
  error is the world-frame position error and ``log3(R_target R_ee^T)`` in world axes (not our SE(3) log in
  the end-effector frame); both vanish at the same solutions, and every result is measured our way.
- "position": a position task (world axes).
- regularisation ``regularization * |dq|^2``; the default, ``StepState().damping**2``, is our dls's lambda^2;
- posture (``posture_weight > 0``): a soft joints task ``w_p * |dq - d|^2``, d = q_rest - q, toward
  ``q_rest`` (default ``robot.middle()``; continuous joints have no posture target), its weight w_p chosen
  by ``posture_mapping`` ("null-space": so that it pulls as our posture term does; see "Posture mapping").
- joint limits: hard ``lower <= q + dq <= upper`` (placo's default; unbounded joints get +-1e10);
- velocity limits (``step`` only): hard ``|dq| <= dt * v_max`` with ``robot.velocity_limit``.

Posture mapping. Our posture_weight w is a null-space pull: pinv / dls add (I - J# J) w d, i.e. in a
direction n of the null space of J (J n = 0) a step of w d_n, the fraction w of the way to rest per IK step,
and in a task direction of singular value s (dls, damping lambda) lambda^2 / (s^2 + lambda^2) w d_s, nearly
nothing. placo's QP per step (its Problem: cost weight * |A dq - b|^2 per soft task, plus its internal
isotropic eps |dq|^2, eps = ``solver.problem.regularization`` = 1e-8) is, in the SVD basis of J (e the
task error, r = lambda^2 + eps the whole regularisation, w_p the joints task weight),
    min_dq  |J dq - e|^2 + r |dq|^2 + w_p |dq - d|^2   =>   dq_s = (s e_s + w_p d_s) / (s^2 + r + w_p).
In the null space (s = 0) it moves w_p / (r + w_p) of the way to rest; equal to ours when
    w_p = r w / (1 - w)                                                     (``posture_task_weight``)
(w = 1e-3, lambda = 3e-3: w_p = 9.0e-9). Then in a task direction the pull is w_p / (s^2 + r + w_p) d_s ~=
r w / (s^2 + r) d_s, dls's own to first order in w, and the task part s e_s / (s^2 + r + w_p) is dls's with
lambda^2 grown by w_p (a relative change of w / (1 - w)): placo tracks as we do and rests where we rest. The
former mapping w_p = w (1e-3, about 1e5 times more) pulls a task direction of s^2 ~ 1e-3 half-way to rest
every step, against the frame task: on the 0.1 m, 10 s circle placo then lagged by up to 3.75 mm (0.82 mrad)
where dls lags 0.07 mm; with this mapping placo's error is dls's (0.07 mm) and its arm stays within 1e-4 rad.
w >= 1 (a full projection for us) is capped at w_p = r / POSTURE_MIN_REST (placo's soft task cannot be
infinite). ``posture_mapping="null-space"`` selects this mapping (teleop compare does); the default,
"weight", keeps the raw w_p = w (a posture that competes with the task) for existing callers.

Configuration mapping: placo always adds a floating base (7 leading q entries, 6 v entries; masked with
``mask_fbase(True)``) and keeps every joint of the URDF (a joint named like a link is renamed, see
placo_urdf). Our q entries sit at ``get_joint_offset(name)``; the joints our Robot froze (e.g. the Panda's
fingers) are masked (``mask_dof``) and held at the value our reduced model froze them at (Pinocchio's
neutral, clipped into the limits).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin

from teleop.errors import InputError, RobotModelError
from teleop.ik.methods import StepState
from teleop.ik.solve import IKResult
from teleop.ik.tasks import make_task
from teleop.pose import pose_errors
from teleop.robot import Robot, strip_urdf

PLACO = "placo"  # its name as a method in reports (bench, compare)
POSTURE_MAPPINGS = ("null-space", "weight")
POSTURE_MIN_REST = 1e-9  # w >= 1 is capped at 1 - this in the null-space mapping
UNBOUNDED_LIMIT = 1e10  # placo needs finite bounds; a joint our Robot leaves unbounded gets these (rad or m)
JOINT_SUFFIX = "__joint"


def placo_urdf(text: str) -> tuple[str, dict[str, str]]:
    """The URDF text placo gets, and the joint renames in it: no <visual>/<collision> (placo would load
    meshes), and a joint named like a link renamed to name + JOINT_SUFFIX, because placo looks frames up
    by name only and fails on "Several frames match"."""
    root = ET.fromstring(strip_urdf(text))
    links = {link.get("name") for link in root.iter("link")}
    names = {j.get("name") for j in root.iter("joint")}
    rename = {}
    for j in root.iter("joint"):
        n = j.get("name")
        if n in links:
            new = n + JOINT_SUFFIX
            while new in names or new in links:
                new += "_"
            rename[n] = new
            j.set("name", new)
    for m in root.iter("mimic"):
        if m.get("joint") in rename:
            m.set("joint", rename[m.get("joint")])
    return ET.tostring(root, encoding="unicode"), rename


def posture_task_weight(posture_weight: float, regularization: float, mapping: str = "null-space") -> float:
    """placo's joints task weight for our posture_weight w: "null-space": r w / (1 - w), r = the QP's whole
    |dq|^2 weight (regularisation task + placo's internal one), so that the null-space pull per step is w
    (module docstring); "weight": w itself."""
    w = float(posture_weight)
    if mapping == "weight" or w <= 0.0:
        return w
    return float(regularization) * min(w, 1.0 - POSTURE_MIN_REST) / max(1.0 - w, POSTURE_MIN_REST)


class PlacoReference:
    """placo's KinematicsSolver for one Robot and its end-effector frame.

    Parameters: `task` "pose" (target a pin.SE3, T_world_target), "weighted-pose" (the same, the orientation's
    weight `orientation_weight` m/rad as in teleop.ik.tasks: placo's orientation weight is its square) or
    "position" (a 3-vector in m, world axes, or a pin.SE3 whose translation is used), or a teleop.ik.tasks.Task; `posture_weight` and `q_rest` as in our dls (with
    posture_mapping="null-space");
    `dt` the control period in s, needed by `step` (velocity limits); `regularization` the weight of |dq|^2;
    `posture_mapping` "null-space" (the joints task weight that pulls as our posture term does, see the
    module docstring; what teleop compare uses) or "weight" (the default, kept for existing callers: the
    joints task weight is posture_weight itself); ``posture_task_weight`` holds the weight used.
    """

    def __init__(self, robot: Robot, task="pose", posture_weight: float = 0.0, q_rest=None,
                 dt: float | None = None, regularization: float | None = None,
                 posture_mapping: str = "weight", orientation_weight: float = 0.0):
        import placo  # optional dependency: only the comparison needs it

        if not isinstance(task, str):  # a Task object (teleop.ik.tasks): its name and weight
            task, orientation_weight = task.name, getattr(task, "weight", 0.0)
        if task not in ("pose", "position", "weighted-pose"):
            raise InputError(f"PlacoReference supports the tasks 'pose', 'weighted-pose' and 'position', not {task!r}")
        if posture_mapping not in POSTURE_MAPPINGS:
            raise InputError(f"posture_mapping must be one of {', '.join(POSTURE_MAPPINGS)}, got {posture_mapping!r}")
        self.robot, self.task = robot, make_task(task, orientation_weight)
        text, rename = placo_urdf(robot.urdf_text)
        self.wrapper = w = placo.RobotWrapper("", 0, text)  # a path is needed, even unused: ""
        if robot.ee_frame not in set(w.frame_names()):
            raise RobotModelError(f"placo does not know the frame {robot.ee_frame!r}")
        self.solver = s = placo.KinematicsSolver(w)
        s.mask_fbase(True)
        pm, ours = w.model, robot.model

        # Where our q entries live in placo's q; the frozen joints' values in placo's q.
        self._iq = np.empty(robot.nq, int)
        self.placo_names = [rename.get(n, n) for n in robot.joint_names]  # ours, in placo's naming
        for j in range(1, ours.njoints):
            name, jm = self.placo_names[j - 1], ours.joints[j]
            if not pm.existJointName(name):
                raise RobotModelError(f"placo's model has no joint {name!r}")
            pj = pm.joints[pm.getJointId(name)]
            if (pj.nq, pj.nv) != (jm.nq, jm.nv) or w.get_joint_offset(name) != pj.idx_q \
                    or w.get_joint_v_offset(name) != pj.idx_v:
                raise RobotModelError(f"joint {name!r}: placo's layout differs from Pinocchio's")
            self._iq[jm.idx_q:jm.idx_q + jm.nq] = np.arange(pj.idx_q, pj.idx_q + pj.nq)
            w.set_velocity_limit(name, float(robot.velocity_limit[jm.idx_v]))
            if jm.nq == 1 and not robot.bounded[jm.idx_q]:
                w.set_joint_limits(name, -UNBOUNDED_LIMIT, UNBOUNDED_LIMIT)
        if np.array_equal(self._iq, np.arange(self._iq[0], self._iq[0] + robot.nq)):
            self._iq = slice(int(self._iq[0]), int(self._iq[0]) + robot.nq)  # the usual case: faster
        self.frozen = [n for n in list(pm.names)[2:] if n not in set(self.placo_names)]  # placo's names
        for name in self.frozen:
            s.mask_dof(name)
        self._q_full = np.clip(pin.neutral(pm), pm.lowerPositionLimit, pm.upperPositionLimit)
        self._q_full[:7] = (0, 0, 0, 0, 0, 0, 1)  # the floating base at the origin: world = URDF root

        if self.task.has_rotation:  # placo's cost weight * |e|^2 per part: our row weight w is weight w^2
            self.ee_task = s.add_frame_task(robot.ee_frame, np.eye(4))
            self.ee_task.configure("ee", "soft", 1.0, getattr(self.task, "weight", 1.0) ** 2)
        else:
            self.ee_task = s.add_position_task(robot.ee_frame, np.zeros(3))
            self.ee_task.configure("ee", "soft", 1.0)
        reg = StepState().damping ** 2 if regularization is None else float(regularization)
        self.regularization_task = s.add_regularization_task(reg) if reg > 0 else None
        self.posture_task = None
        self.posture_mapping = posture_mapping
        self.posture_task_weight = 0.0
        if posture_weight > 0.0:
            q_rest = robot.middle() if q_rest is None else robot.check_q(q_rest)
            self.posture_task_weight = posture_task_weight(posture_weight, reg + float(s.problem.regularization),
                                                           posture_mapping)
            self.posture_task = s.add_joints_task()
            self.posture_task.set_joints({self.placo_names[j - 1]: float(q_rest[ours.joints[j].idx_q])
                                          for j in range(1, ours.njoints) if ours.joints[j].nq == 1})
            self.posture_task.configure("posture", "soft", self.posture_task_weight)
        self.dt = None
        if dt is not None:
            if not (dt > 0 and np.isfinite(dt)):
                raise InputError(f"dt must be a positive number of seconds, got {dt}")
            self.dt = s.dt = float(dt)
        self._velocity_limits = False
        self._started = False  # step() has written the whole state once

    # ---------------------------------------------------------------- state mapping
    def to_placo(self, q: np.ndarray) -> np.ndarray:
        """placo's q (floating base at the origin, frozen joints at their values) for our q."""
        qp = self._q_full.copy()
        qp[self._iq] = q
        return qp

    def from_placo(self, q_placo: np.ndarray) -> np.ndarray:
        """Our q from placo's q."""
        return np.array(q_placo, dtype=float)[self._iq]

    def set_q(self, q: np.ndarray, full: bool = True) -> None:
        """Put our q into placo's state (in place) and update its kinematics. With full=False only our
        joints' entries are written: the masked base and frozen joints never move once set."""
        state_q = self.wrapper.state.q  # a view on placo's vector (fetch anew: solve(True) replaces it)
        if full:
            state_q[:] = self._q_full
        state_q[self._iq] = q
        self.wrapper.update_kinematics()

    def get_q(self) -> np.ndarray:
        """Our q from placo's state (a copy)."""
        return self.wrapper.state.q[self._iq].copy()

    def set_target(self, target) -> None:
        """T_world_target (pin.SE3) for "pose"; a position (m, world axes) or an SE3 for "position"."""
        if self.task.has_rotation:
            self.ee_task.T_world_frame = target.homogeneous
        else:
            self.ee_task.target_world = target.translation if isinstance(target, pin.SE3) else target

    def _use_velocity_limits(self, on: bool) -> None:
        if on != self._velocity_limits:
            self.solver.enable_velocity_limits(on)
            self._velocity_limits = on

    def errors(self, q: np.ndarray, target) -> tuple[float, float]:
        """(position error m, rotation error rad) at our q, our measure; rotation 0 for "position"."""
        T = self.robot.fk(q)
        if self.task.has_rotation:
            return pose_errors(T, target)
        p = target.translation if isinstance(target, pin.SE3) else target
        return float(np.linalg.norm(p - T.translation)), 0.0

    # ---------------------------------------------------------------- offline solve
    def solve(self, target, q0=None, tol_pos: float = 1e-6, tol_rot: float = 1e-5,
              max_iters: int = 100) -> IKResult:
        """Repeat placo's QP step from q0 (default robot.middle()) until pos <= tol_pos (m) and
        rot <= tol_rot (rad), or max_iters steps. Status: converged | max-iters | stalled (placo's QP
        raised, e.g. infeasible from a start outside the joint limits)."""
        tgt = self.task.target(target)
        q = self.robot.check_q(self.robot.middle() if q0 is None else q0)
        self._use_velocity_limits(False)
        self.set_q(q)
        self.set_target(tgt)
        status, it = "max-iters", 0
        while True:
            pe, re = self.errors(q, tgt)
            if pe <= tol_pos and re <= tol_rot:
                status = "converged"
                break
            if it >= max_iters:
                break
            try:
                self.solver.solve(True)
            except RuntimeError:
                status = "stalled"
                break
            self.wrapper.update_kinematics()
            q = self.get_q()
            it += 1
        e, J = self.task.error_jacobian(self.robot, q, tgt)
        return IKResult(q=q, converged=status == "converged", iterations=it, pos_err=pe, rot_err=re,
                        grad_norm=float(np.linalg.norm(J.T @ e)), restarts_used=0, status=status,
                        method="placo", task=self.task.name)

    # ---------------------------------------------------------------- per tick
    def step(self, q: np.ndarray, target) -> np.ndarray:
        """One control tick: our q (nq) and a target (not validated: a pin.SE3 for "pose", a position for
        "position") in, the next q out, with |dq| <= v_max * dt and q within the joint limits. placo raises
        RuntimeError when the QP is infeasible (q outside its joint limits)."""
        if self.dt is None:
            raise InputError("PlacoReference.step needs dt (the loop period in s)")
        self._use_velocity_limits(True)
        self.set_q(q, full=not self._started)
        self._started = True
        self.set_target(target)
        self.solver.solve(True)
        return self.wrapper.state.q[self._iq].copy()
