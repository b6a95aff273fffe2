"""TRAC-IK (the ``pytracik`` package, optional extra ``bench``) as an offline IK reference for benchmarks.

``TracIkReference(robot).solve(target, q0)`` solves the same problem as ``teleop.ik.solve.solve`` and
``PlacoReference.solve``: a full pose target ``T_world_target`` (pin.SE3; "world" = the URDF's root link,
as ``robot.fk``) for ``robot.ee_frame``, from q0 (default ``robot.middle()``), and returns an IKResult whose
errors are OUR measure (``teleop.pose.pose_errors`` on ``robot.fk`` of the returned q). A result counts as
converged only when that measure is within (tol_pos m, tol_rot rad) and q is within our joint limits,
whatever TRAC-IK said. ``bench_tracik`` runs it over a list of targets and starts.

What TRAC-IK is given (``tracik_urdf``): the URDF reduced to its links and joints (no visual, collision or
inertial elements: kinematics only, and KDL refuses an inertia on the root link); base = the root link,
tip = the link of ``robot.ee_frame``; every joint our Robot moves becomes a revolute or prismatic joint with
explicit limits (a continuous or unbounded revolute joint gets [-pi, pi], which covers every pose; an
unbounded prismatic joint is refused); every joint our Robot froze (mimic, gripper, ``freeze=``, off-chain)
becomes a fixed joint at the value our Robot froze it at (Pinocchio's neutral clipped into its limits),
folded into its origin. TRAC-IK reads limits from the URDF as 32-bit floats, so after construction the exact
limits (float64) are set again with ``set_joint_limits``. A forward-kinematics cross-check at construction
(TRAC-IK's KDL chain against ``robot.fk``) guards the joint order and the frozen offsets.

Conventions of pytracik 0.0.3 (its C++ ``ik(solver, seed, x, y, z, qx, qy, qz, qw)`` builds
``KDL::Rotation::Quaternion(qx, qy, qz, qw)``): position in m in the base link's frame, quaternion
(x, y, z, w), as ours (``teleop.pose``); joint values one per chain joint, root to tip, in rad or m (our q
maps to it by ``to_chain``/``from_chain``: a continuous joint's (cos, sin) is its angle). Its return
``r[0] >= 0`` means found (``r[1:]`` is then the solution; on failure ``r[1:]`` is not written).

Tolerance. TRAC-IK stops when every component of the twist ``diffRelative(target, current)`` (3 position
components in m, 3 of the rotation vector in rad) is within one epsilon, so a stop means
|dp| <= sqrt(3) eps and angle <= sqrt(3) eps. With eps = min(tol_pos, tol_rot) / sqrt(3)
(``tracik_epsilon``: 5.77e-7 for 1e-6 m / 1e-5 rad) each TRAC-IK solution meets our tolerances.
TRAC-IK's own default (1e-5 per component) would not: up to 1.7e-5 m.

TRAC-IK runs two solvers (KDL's Newton with random restarts, NLopt's SLSQP) in two threads per call until
the first solution ("Speed") or ``timeout`` s; the restarts use C ``rand()``, so results are not
bit-reproducible. TRAC-IK does not report iterations: ``iterations`` counts TRAC-IK calls (0 when q0 already
meets the tolerances, else 1), ``time_s`` is the time of that call.
"""

from __future__ import annotations

import importlib.metadata
import math
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from teleop.errors import InputError, RobotModelError
from teleop.ik.solve import IKResult
from teleop.ik.tasks import make_task
from teleop.pose import pose_errors
from teleop.robot import Robot, strip_urdf
from teleop.stats import percentile as _pct

TOL_POS, TOL_ROT = 1e-6, 1e-5  # m, rad: the tolerances of teleop.ik.solve and bench_ik
DEFAULT_TIMEOUT = 0.005        # s per solve: TRAC-IK's own default
UNBOUNDED_ANGLE = math.pi      # a continuous / unbounded revolute joint gets [-pi, pi]
FK_CHECK_TOL = 1e-9            # m and rotation-matrix entries: TRAC-IK's chain against robot.fk
METHOD = "trac-ik"
INSTALL_HINT = "pytracik is not installed: pip install -e '.[bench]' (make bench does)"

_PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")


def available() -> bool:
    """True when pytracik (the extra "bench") is installed."""
    import importlib.util
    return importlib.util.find_spec("pytracik") is not None


def tracik_epsilon(tol_pos: float = TOL_POS, tol_rot: float = TOL_ROT) -> float:
    """TRAC-IK's per-component epsilon for our tolerances (m, rad): min(tol_pos, tol_rot) / sqrt(3)."""
    if not (tol_pos > 0 and tol_rot > 0 and math.isfinite(tol_pos) and math.isfinite(tol_rot)):
        raise InputError(f"tolerances must be positive numbers, got {tol_pos}, {tol_rot}")
    return min(tol_pos, tol_rot) / math.sqrt(3.0)


@dataclass
class TracIkResult(IKResult):
    time_s: float = 0.0   # the pytracik.ik call alone, s (0 when q0 already met the tolerances)

    def as_dict(self) -> dict:
        return {**super().as_dict(), "time_s": self.time_s}


def _floats(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _origin(joint: ET.Element) -> pin.SE3:
    o = joint.find("origin")
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()] if o is not None else [0.0] * 3
    rpy = [float(v) for v in o.get("rpy", "0 0 0").split()] if o is not None else [0.0] * 3
    return pin.SE3(pin.rpy.rpyToMatrix(*rpy), np.array(xyz))


def _axis(joint: ET.Element) -> np.ndarray:
    a = joint.find("axis")
    v = np.array([float(x) for x in a.get("xyz").split()]) if a is not None else np.array([1.0, 0.0, 0.0])
    return v / np.linalg.norm(v)


def _frozen_values(text: str) -> dict[str, float]:
    """Per 1-dof joint of the full URDF model: the value our Robot freezes it at (rad or m), as
    Robot.from_urdf_string does: Pinocchio's neutral clipped into the joint's limits."""
    full = pin.buildModelFromXML(strip_urdf(text))
    q = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
    out = {}
    for j in range(1, full.njoints):
        jm = full.joints[j]
        if jm.nv == 1:
            out[full.names[j]] = float(q[jm.idx_q]) if jm.nq == 1 else math.atan2(q[jm.idx_q + 1], q[jm.idx_q])
    return out


def tracik_limits(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) per chain joint (rad or m), root to tip: our limits; [-pi, pi] for a continuous or
    unbounded revolute joint. An unbounded prismatic joint is a RobotModelError (TRAC-IK draws its random
    restarts within the limits)."""
    lo, hi = np.empty(robot.nv), np.empty(robot.nv)
    for j in range(1, robot.model.njoints):
        jm, k = robot.model.joints[j], j - 1
        if jm.nq == 1 and robot.bounded[jm.idx_q]:
            lo[k], hi[k] = robot.lower[jm.idx_q], robot.upper[jm.idx_q]
        elif jm.shortname() in _PRISMATIC:
            raise RobotModelError(f"TRAC-IK needs finite limits: prismatic joint {robot.joint_names[k]!r} "
                                  "has none")
        else:
            lo[k], hi[k] = -UNBOUNDED_ANGLE, UNBOUNDED_ANGLE
    return lo, hi


def tracik_urdf(robot: Robot) -> tuple[str, str, str]:
    """(URDF text, base link, tip link) for TRAC-IK: see the module docstring."""
    root = ET.fromstring(robot.urdf_text)
    for el in list(root):
        if el.tag not in ("link", "joint"):
            root.remove(el)  # transmissions, gazebo, materials
    links = [link.get("name") for link in root.findall("link")]
    for link in root.findall("link"):
        for el in list(link):
            link.remove(el)  # visual, collision, inertial
    joints = root.findall("joint")
    children = {j.find("child").get("link") for j in joints}
    roots = [n for n in links if n not in children]
    if len(roots) != 1:
        raise RobotModelError(f"TRAC-IK needs one root link, the URDF has {roots}")
    if robot.ee_frame in links:
        tip = robot.ee_frame
    else:  # a joint frame: its child link has the same placement
        by_name = {j.get("name"): j for j in joints}
        if robot.ee_frame not in by_name:
            raise RobotModelError(f"frame {robot.ee_frame!r} is neither a link nor a joint of the URDF")
        tip = by_name[robot.ee_frame].find("child").get("link")

    ours = {name: j for j, name in enumerate(robot.joint_names, start=1)}
    lower, upper = tracik_limits(robot)
    frozen = None
    for joint in joints:
        name, kind = joint.get("name"), joint.get("type")
        if kind == "fixed":
            continue
        for tag in ("mimic", "safety_controller", "calibration"):  # safety limits would narrow ours
            for el in joint.findall(tag):
                joint.remove(el)
        if name in ours:
            j = ours[name]
            jm = robot.model.joints[j]
            joint.set("type", "prismatic" if jm.shortname() in _PRISMATIC else "revolute")
            lim = joint.find("limit")
            effort = lim.get("effort", "1") if lim is not None else "1"
            if lim is not None:
                joint.remove(lim)
            ET.SubElement(joint, "limit", lower=repr(float(lower[j - 1])), upper=repr(float(upper[j - 1])),
                          effort=effort, velocity=repr(float(robot.velocity_limit[jm.idx_v])))
            continue
        # frozen by our Robot: a fixed joint at the frozen value, folded into the origin
        frozen = _frozen_values(robot.urdf_text) if frozen is None else frozen
        value, M = frozen.get(name, 0.0), _origin(joint)
        if kind in ("revolute", "continuous"):
            M = M * pin.SE3(pin.exp3(_axis(joint) * value), np.zeros(3))
        elif kind == "prismatic":
            M = M * pin.SE3(np.eye(3), _axis(joint) * value)
        for tag in ("origin", "axis", "limit", "dynamics"):
            for el in joint.findall(tag):
                joint.remove(el)
        joint.set("type", "fixed")
        ET.SubElement(joint, "origin", xyz=_floats(M.translation), rpy=_floats(pin.rpy.matrixToRpy(M.rotation)))
    return ET.tostring(root, encoding="unicode"), roots[0], tip


class TracIkReference:
    """TRAC-IK for one Robot and its end-effector frame, full pose task only ("Speed" solve type).

    One pytracik solver per (epsilon, timeout), built on first use (its epsilon and time limit are fixed
    at construction); ``solve`` as ``PlacoReference.solve`` with ``timeout`` (s) in place of max_iters.
    """

    def __init__(self, robot: Robot):
        try:
            import pytracik  # optional dependency: the extra "bench"
        except ImportError:
            raise ImportError(INSTALL_HINT) from None
        self._pytracik = pytracik
        self.robot, self.task = robot, make_task("pose")
        self.urdf, self.base_link, self.tip_link = tracik_urdf(robot)
        self.lower, self.upper = tracik_limits(robot)
        self._solvers: dict[tuple[float, float], object] = {}
        self._joints = [robot.model.joints[j] for j in range(1, robot.model.njoints)]
        self._wrap = np.array([jm.nq == 1 and not robot.bounded[jm.idx_q] and jm.shortname() not in _PRISMATIC
                               for jm in self._joints])  # unbounded revolute: seed wrapped into [-pi, pi)
        self._check_chain(self.solver(TOL_POS, TOL_ROT, DEFAULT_TIMEOUT))

    # ---------------------------------------------------------------- mapping
    def to_chain(self, q: np.ndarray) -> np.ndarray:
        """TRAC-IK's joint values (rad or m, root to tip) for our q; unbounded angles wrapped into [-pi, pi)."""
        th = np.empty(len(self._joints))
        for k, jm in enumerate(self._joints):
            i = jm.idx_q
            th[k] = q[i] if jm.nq == 1 else math.atan2(q[i + 1], q[i])
        th[self._wrap] = (th[self._wrap] + math.pi) % (2 * math.pi) - math.pi
        return th

    def from_chain(self, th) -> np.ndarray:
        """Our q for TRAC-IK's joint values."""
        q = np.empty(self.robot.nq)
        for k, jm in enumerate(self._joints):
            i = jm.idx_q
            if jm.nq == 1:
                q[i] = th[k]
            else:
                q[i], q[i + 1] = math.cos(th[k]), math.sin(th[k])
        return q

    def solver(self, tol_pos: float, tol_rot: float, timeout: float):
        """The pytracik solver for these tolerances (m, rad) and time limit (s), built once."""
        if not (timeout > 0 and math.isfinite(timeout)):
            raise InputError(f"timeout must be a positive number of seconds, got {timeout}")
        key = (tracik_epsilon(tol_pos, tol_rot), float(timeout))
        s = self._solvers.get(key)
        if s is None:
            p = self._pytracik
            s = p.TRAC_IK(self.base_link, self.tip_link, self.urdf, key[1], key[0], p.SolveType.Speed)
            n = p.get_num_joints(s)
            if n != len(self._joints):
                raise RobotModelError(f"TRAC-IK's chain {self.base_link!r} -> {self.tip_link!r} has {n} joints, "
                                      f"our robot {len(self._joints)}")
            p.set_joint_limits(s, self.lower.tolist(), self.upper.tolist())  # float64, not the URDF's float32
            self._solvers[key] = s
        return s

    def _check_chain(self, s) -> None:
        rng = np.random.default_rng(0)
        for q in (self.robot.middle(), self.robot.random_q(rng), self.robot.random_q(rng)):
            H = np.asarray(self._pytracik.fk(s, self.to_chain(q)))
            if H.shape != (4, 4) or not np.allclose(H, self.robot.fk(q).homogeneous, atol=FK_CHECK_TOL):
                raise RobotModelError("TRAC-IK's KDL chain does not match our model's forward kinematics")

    # ---------------------------------------------------------------- offline solve
    def solve(self, target, q0=None, tol_pos: float = TOL_POS, tol_rot: float = TOL_ROT,
              timeout: float = DEFAULT_TIMEOUT) -> TracIkResult:
        """One TRAC-IK call from q0 (default robot.middle()) to T_world_target (pin.SE3), at most `timeout`
        s. Status: converged (our measure within tol_pos m / tol_rot rad, q within our limits) | timeout
        (TRAC-IK found nothing in time; q is q0) | rejected (TRAC-IK's answer fails our check)."""
        tgt = self.task.target(target)
        q0 = self.robot.check_q(self.robot.middle() if q0 is None else q0)
        q, calls, dt = q0, 0, 0.0
        pe, re = pose_errors(self.robot.fk(q0), tgt)
        status = "converged" if pe <= tol_pos and re <= tol_rot else None
        if status is None:
            s = self.solver(tol_pos, tol_rot, timeout)
            p, (x, y, z, w) = tgt.translation, pin.Quaternion(tgt.rotation).coeffs()  # Eigen order: x y z w
            seed = self.to_chain(q0)
            t0 = time.perf_counter()
            r = self._pytracik.ik(s, seed, p[0], p[1], p[2], x, y, z, w)
            dt, calls = time.perf_counter() - t0, 1
            if r[0] >= 0:
                q = self.from_chain(r[1:])
                pe, re = pose_errors(self.robot.fk(q), tgt)
                ok = pe <= tol_pos and re <= tol_rot and self.robot.within_limits(q)
                status = "converged" if ok else "rejected"
            else:
                status = "timeout"
        e, J = self.task.error_jacobian(self.robot, q, tgt)
        return TracIkResult(q=q, converged=status == "converged", iterations=calls, pos_err=pe, rot_err=re,
                            grad_norm=float(np.linalg.norm(J.T @ e)), restarts_used=0, status=status,
                            method=METHOD, task=self.task.name, time_s=dt)


def bench_tracik(robot: Robot, targets, starts, tol=(TOL_POS, TOL_ROT), timeout: float = DEFAULT_TIMEOUT,
                 ref: TracIkReference | None = None) -> dict:
    """TRAC-IK on targets[i] (pin.SE3, T_world_target) from starts[i] (our q), tolerances tol = (m, rad).

    One warm-up solve (targets[0], not recorded), then each pose timed with time.perf_counter around the
    whole ``solve`` (target in, q out, our check included), as bench_ik times every method. The dict has
    bench_ik's row keys (success_rate, converged, iterations, time_s, pos_err_m, rot_err_rad, status,
    max_iters) plus time_s p99 and max, ``tracik_time_s`` (the pytracik call alone), n, the TRAC-IK
    epsilon and timeout (s), and pytracik's version. ``iterations`` counts TRAC-IK calls (0 or 1).
    """
    targets, starts = list(targets), list(starts)
    if not targets or len(starts) != len(targets):
        raise InputError(f"need as many starts as targets (at least one), got {len(starts)} and {len(targets)}")
    tol_pos, tol_rot = (float(t) for t in tol)
    ref = ref if ref is not None else TracIkReference(robot)
    ref.solve(targets[0], starts[0], tol_pos, tol_rot, timeout)  # warm-up: first-call costs
    conv, calls, times, native, pe, re, status = [], [], [], [], [], [], {}
    for T, q0 in zip(targets, starts):
        t0 = time.perf_counter()
        res = ref.solve(T, q0, tol_pos, tol_rot, timeout)
        times.append(time.perf_counter() - t0)
        native.append(res.time_s)
        conv.append(res.converged)
        calls.append(res.iterations)
        pe.append(res.pos_err)
        re.append(res.rot_err)
        status[res.status] = status.get(res.status, 0) + 1
    return {"method": METHOD, "n": len(targets), "success_rate": float(np.mean(conv)), "converged": int(np.sum(conv)),
            "iterations": {"median": _pct(calls, 50), "p95": _pct(calls, 95), "max": int(max(calls))},
            "time_s": {"median": _pct(times, 50), "p95": _pct(times, 95), "p99": _pct(times, 99),
                       "mean": float(np.mean(times)), "max": float(max(times))},
            "tracik_time_s": {"median": _pct(native, 50), "p99": _pct(native, 99)},
            "pos_err_m": {"median": _pct(pe, 50), "max": float(max(pe))},
            "rot_err_rad": {"median": _pct(re, 50), "max": float(max(re))},
            "status": status, "max_iters": 1, "timeout_s": float(timeout),
            "epsilon": tracik_epsilon(tol_pos, tol_rot), "solve_type": "Speed",
            "version": importlib.metadata.version("pytracik")}
