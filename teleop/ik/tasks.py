"""IK tasks: the error e(q) = t - K(q) and the task Jacobian J with de/dq = -J (the lecture's J = J_K).

A Newton step is then dq = J+ e, applied as q <- integrate(q, alpha dq).

| task          | e (dim)                                              | J                                      |
|---------------|------------------------------------------------------|----------------------------------------|
| pose          | log6(T_ee^-1 T_target), in the ee frame (6: v, w)     | Jlog6(T_target^-1 T_ee) J_local        |
| position      | p_target - p_ee, world axes (3)                       | R_ee J_local[:3]                       |
| planar        | (x, y)_target - (x, y)_ee, world (2)                  | rows x, y of R_ee J_local[:3]          |
| planar-pose   | (x, y, wrap(phi_target - phi_ee)) (3)                 | rows x, y of R_ee J_local[:3]; z of R_ee J_local[3:] |
| weighted-pose | pose's, rotation rows times w (m/rad) (6)             | pose's, rotation rows times w          |

weighted-pose is the pose task in least squares with the rotation error weighted by w (a length, m per rad):
min |e_v - J_v dq|^2 + w^2 |e_w - J_w dq|^2. For an arm that cannot reach a 6-D target exactly (fewer than 6
joints) the least-squares optimum trades w^2 of squared orientation error against squared position error:
with w well below the arm's length, position first and orientation as far as the arm allows (docs/METHODS.md).
`evaluate_raw` gives the unweighted (e, J) (what is logged), `weigh` applies the row weights; `evaluate` is both.

The pose error is Pinocchio's convention (its inverse-kinematics example, and pink's): the SE(3) log of
the end-effector-to-target transform, expressed in the end-effector frame, with the Jlog6 correction.
Errors reported to users are the same for every solver: |p_target - p_ee| (m) and angle(R_ee^T R_target).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from teleop.errors import InputError
from teleop.pose import pose_errors


class Task:
    """Base class: `dim`, `target(x)` to validate a target, `evaluate(T, J_local, target) -> (e, J)`."""

    name = ""
    dim = 0
    has_rotation = False
    row_weights: np.ndarray | None = None  # None: every row weighs 1

    def target(self, x):
        raise NotImplementedError

    def evaluate_raw(self, T: pin.SE3, J_local: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
        """The unweighted task error and Jacobian."""
        raise NotImplementedError

    def weigh(self, e: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(W e, W J) for the task's row weights W (unchanged without weights)."""
        w = self.row_weights
        return (e, J) if w is None else (e * w, J * w[:, None])

    def evaluate(self, T: pin.SE3, J_local: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
        return self.weigh(*self.evaluate_raw(T, J_local, target))

    def errors(self, e: np.ndarray) -> tuple[float, float]:
        """(position error m, rotation error rad) from the task error."""
        raise NotImplementedError

    def error_jacobian(self, robot, q, target):
        """(e, J) at q for a validated target."""
        T, Jl = robot.fk_jacobian(robot.check_q(q))
        return self.evaluate(T, Jl, target)


def _as_se3(x) -> pin.SE3:
    if isinstance(x, pin.SE3):
        return x
    raise InputError(f"a pose target must be a pin.SE3 (see teleop.pose.se3_from_pq), got {type(x).__name__}")


def _vector(x, n: int, what: str) -> np.ndarray:
    if isinstance(x, pin.SE3):
        x = x.translation
    v = np.asarray(x, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise InputError(f"{what} target needs {n} numbers, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what} target has non-finite entries: {v}")
    return v


class PoseTask(Task):
    name, dim, has_rotation = "pose", 6, True

    def target(self, x):
        T = _as_se3(x)
        if not (np.all(np.isfinite(T.translation)) and np.all(np.isfinite(T.rotation))):
            raise InputError("pose target has non-finite entries")
        return T

    def evaluate_raw(self, T, J_local, target):
        M = T.actInv(target)  # T_ee^-1 T_target
        e = pin.log6(M).vector
        return e, pin.Jlog6(M.inverse()) @ J_local

    def errors(self, e):
        # |p_target - p_ee| equals |translation of M|; the rotation angle is |w| of the log.
        M = pin.exp6(e)
        return float(np.linalg.norm(M.translation)), float(np.linalg.norm(e[3:]))


class PositionTask(Task):
    name, dim = "position", 3

    def target(self, x):
        return _vector(x, 3, "position")

    def evaluate_raw(self, T, J_local, target):
        p = target.translation if isinstance(target, pin.SE3) else target  # the controller's goal is a pose
        return p - T.translation, T.rotation @ J_local[:3]

    def errors(self, e):
        return float(np.linalg.norm(e)), 0.0


class PlanarTask(Task):
    name, dim = "planar", 2

    def target(self, x):
        return _vector(x, 2, "planar (x, y)")

    def evaluate_raw(self, T, J_local, target):
        return target - T.translation[:2], (T.rotation[:2] @ J_local[:3])

    def errors(self, e):
        return float(np.linalg.norm(e)), 0.0


class PlanarPoseTask(Task):
    name, dim, has_rotation = "planar-pose", 3, True

    def target(self, x):
        if isinstance(x, pin.SE3):
            R = x.rotation
            x = (x.translation[0], x.translation[1], math.atan2(R[1, 0], R[0, 0]))
        return _vector(x, 3, "planar pose (x, y, phi)")

    def evaluate_raw(self, T, J_local, target):
        R = T.rotation
        phi = math.atan2(R[1, 0], R[0, 0])
        dphi = math.remainder(target[2] - phi, 2.0 * math.pi)
        e = np.array([target[0] - T.translation[0], target[1] - T.translation[1], dphi])
        J = np.vstack([R[:2] @ J_local[:3], R[2:3] @ J_local[3:]])
        return e, J

    def errors(self, e):
        return float(math.hypot(e[0], e[1])), abs(float(e[2]))


class WeightedPoseTask(PoseTask):
    """The pose task with its rotation rows weighted by `weight` (m/rad)."""

    name = "weighted-pose"

    def __init__(self, weight: float = 0.0):
        w = float(weight)
        if not (w > 0.0 and math.isfinite(w)):
            raise InputError(f"the weighted-pose task needs a positive, finite orientation weight (m/rad), got {weight!r}")
        self.weight = w
        self.row_weights = np.array([1.0, 1.0, 1.0, w, w, w])

    def errors(self, e):
        return super().errors(e / self.row_weights)


TASKS: dict[str, type[Task]] = {t.name: t for t in (PoseTask, PositionTask, PlanarTask, PlanarPoseTask,
                                                     WeightedPoseTask)}
LIVE_TASKS = ("pose", "position", "weighted-pose")  # the tasks the controller (numpy and kernel) runs


def make_task(task: str | Task, orientation_weight: float = 0.0) -> Task:
    """A task by name; "weighted-pose" takes `orientation_weight` (m/rad)."""
    if isinstance(task, Task):
        return task
    if task == WeightedPoseTask.name:
        return WeightedPoseTask(orientation_weight)
    try:
        return TASKS[task]()
    except KeyError:
        raise InputError(f"unknown task {task!r}; tasks are: {', '.join(TASKS)}") from None


__all__ = ["Task", "PoseTask", "PositionTask", "PlanarTask", "PlanarPoseTask", "WeightedPoseTask", "TASKS",
           "LIVE_TASKS", "make_task",
           "pose_errors"]
