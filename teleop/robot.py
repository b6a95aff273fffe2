"""Robot: a URDF loaded with Pinocchio, reduced to the joints that move one end-effector frame.

Conventions (used everywhere in teleop):
- q is Pinocchio's configuration vector (nq entries; a continuous joint has two, cos and sin), v and dq
  are tangent vectors (nv entries). Update with ``robot.integrate(q, dq)``, never ``q + dq``.
- ``fk(q)`` is ``T_world_ee``, the pose of the end-effector frame in the URDF's root frame ("world").
- ``jacobian(q)`` is the 6 x nv frame Jacobian in the LOCAL frame of the end-effector (Pinocchio's
  ``ReferenceFrame.LOCAL``): rows (vx, vy, vz, wx, wy, wz) of the end-effector's spatial velocity
  expressed in its own axes, so that ``log6(fk(q)^-1 fk(integrate(q, dq))) ~= J dq`` for small dq.
  ``jacobian(q, world_aligned=True)`` gives ``LOCAL_WORLD_ALIGNED`` instead: the velocity of the frame's
  origin and its angular velocity, both in world axes.

What is not supported: floating, planar and spherical joints (an arm is a fixed-base chain); closed
loops. Joints that do not move the end-effector (grippers, other branches) and mimic joints are frozen.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from teleop.errors import InputError, RobotModelError

# Frame types tried in order when a name is looked up: a link and a joint may share a name.
_FRAME_TYPES = (pin.FrameType.BODY, pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT, pin.FrameType.JOINT)
_SUPPORTED_JOINTS = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
                     "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned",
                     "JointModelRUBX", "JointModelRUBY", "JointModelRUBZ", "JointModelRevoluteUnboundedUnaligned"}
DEFAULT_ACCEL_FACTOR = 5.0  # acceleration limit = this x velocity limit (1/s) when the URDF gives none


def strip_urdf(text: str) -> str:
    """The URDF text without <visual> and <collision> elements (placo loads meshes otherwise)."""
    root = ET.fromstring(text)
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    return ET.tostring(root, encoding="unicode")


def _urdf_joint_info(root: ET.Element) -> dict[str, dict]:
    """Per joint name: type, mimic flag, and the <limit> attributes that are present."""
    info = {}
    for j in root.findall("joint"):  # not iter(): <transmission> holds <joint> elements too
        lim = j.find("limit")
        attrs = {k: float(v) for k, v in (lim.attrib.items() if lim is not None else ())
                 if k in ("lower", "upper", "velocity", "acceleration")}
        info[j.get("name")] = {"type": j.get("type"), "mimic": j.find("mimic") is not None, **attrs}
    return info


class Robot:
    """A fixed-base arm: Pinocchio model and data, one end-effector frame, limits per joint."""

    def __init__(self, model: pin.Model, ee_frame: str, urdf_text: str, urdf_path: Path | None = None,
                 accel_limits: np.ndarray | None = None, bounded: np.ndarray | None = None,
                 locked: tuple[str, ...] = (), q_ref_full: np.ndarray | None = None):
        self.model = model
        # How the model was made from the URDF: the joints locked and the full model's q they were locked at
        # (the compiled kernel, teleop.ik.kernel, rebuilds the same reduced model from these).
        self.locked = tuple(locked)
        self.q_ref_full = np.zeros(0) if q_ref_full is None else np.asarray(q_ref_full, float)
        self.data = model.createData()
        self.urdf_text = urdf_text
        self.urdf_path = urdf_path
        self.ee_frame = ee_frame
        self.ee_frame_id = _find_frame(model, ee_frame)
        self.nq, self.nv = model.nq, model.nv
        self.joint_names = [model.names[i] for i in range(1, model.njoints)]
        # Position limits in q-space; a joint that is not bounded (continuous, or no limits in the URDF)
        # has -inf/+inf there, and `bounded` (per q entry) says which entries are clamped.
        self.bounded = np.ones(self.nq, bool) if bounded is None else bounded
        self.lower = np.where(self.bounded, model.lowerPositionLimit, -np.inf)
        self.upper = np.where(self.bounded, model.upperPositionLimit, np.inf)
        self.velocity_limit = np.array(model.velocityLimit, dtype=float)
        self.acceleration_limit = (DEFAULT_ACCEL_FACTOR * self.velocity_limit if accel_limits is None
                                   else np.asarray(accel_limits, float))
        # q and v indices of the bounded one-coordinate joints (revolute, prismatic): limits act there.
        self.limit_q_idx = np.array([model.joints[j].idx_q for j in range(1, model.njoints)
                                     if model.joints[j].nq == 1 and self.bounded[model.joints[j].idx_q]], int)
        self.limit_v_idx = np.array([model.joints[j].idx_v for j in range(1, model.njoints)
                                     if model.joints[j].nq == 1 and self.bounded[model.joints[j].idx_q]], int)

    # ---------------------------------------------------------------- loading
    @classmethod
    def from_urdf(cls, path: str | Path, ee_frame: str, freeze: tuple[str, ...] = ()) -> "Robot":
        """Load an arm from a URDF file. Meshes are never loaded (kinematics only).

        Joints that do not support `ee_frame`, mimic joints and the joints named in `freeze` are locked
        at their neutral value (clipped into their limits).
        """
        path = Path(path)
        if not path.is_file():
            raise RobotModelError(f"URDF not found: {path}")
        text = path.read_text()
        return cls.from_urdf_string(text, ee_frame, freeze=freeze, path=path)

    @classmethod
    def from_urdf_string(cls, text: str, ee_frame: str, freeze: tuple[str, ...] = (),
                         path: Path | None = None) -> "Robot":
        where = str(path) if path else "<string>"
        try:
            root = ET.fromstring(text)
        except ET.ParseError as exc:
            raise RobotModelError(f"{where}: not valid URDF XML: {exc}") from None
        info = _urdf_joint_info(root)
        try:
            full = pin.buildModelFromXML(strip_urdf(text))
        except (RuntimeError, ValueError) as exc:
            raise RobotModelError(f"{where}: Pinocchio could not build a model: {exc}") from None
        fid = _find_frame(full, ee_frame, where)
        support = set(full.supports[full.frames[fid].parentJoint])
        unknown = [n for n in freeze if not full.existJointName(n)]
        if unknown:
            raise RobotModelError(f"{where}: cannot freeze unknown joints {unknown}")
        lock = [j for j in range(1, full.njoints)
                if j not in support or info.get(full.names[j], {}).get("mimic") or full.names[j] in freeze]
        q_ref = pin.neutral(full)
        q_ref = np.clip(q_ref, full.lowerPositionLimit, full.upperPositionLimit)
        model = _reduce(full, lock, q_ref) if lock else full
        if model.njoints <= 1:
            raise RobotModelError(f"{where}: no joint moves frame {ee_frame!r}")
        bounded = np.ones(model.nq, bool)
        accel = np.empty(model.nv)
        for j in range(1, model.njoints):
            jm, name = model.joints[j], model.names[j]
            if jm.shortname() not in _SUPPORTED_JOINTS:
                raise RobotModelError(f"{where}: joint {name!r} is a {jm.shortname()}, which teleop does not "
                                      "support (only revolute, continuous and prismatic joints)")
            ji = info.get(name, {})
            has_limits = "lower" in ji and "upper" in ji and ji["upper"] > ji["lower"]
            if jm.nq != jm.nv or ji.get("type") == "continuous" or not has_limits:
                bounded[jm.idx_q:jm.idx_q + jm.nq] = False
            v = ji.get("velocity", model.velocityLimit[jm.idx_v])
            if not (math.isfinite(v) and v > 0):
                v = math.pi  # a URDF without a velocity limit: a conservative default, rad/s or m/s
            model.velocityLimit[jm.idx_v] = v
            accel[jm.idx_v] = ji.get("acceleration", DEFAULT_ACCEL_FACTOR * v)
        return cls(model, ee_frame, text, path, accel_limits=accel, bounded=bounded,
                   locked=tuple(full.names[j] for j in lock), q_ref_full=q_ref if lock else None)

    # ---------------------------------------------------------------- checks
    def check_q(self, q) -> np.ndarray:
        """q as a float64 array of nq entries, or a clear InputError."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise InputError(f"q has shape {q.shape}, robot {self.model.name!r} needs ({self.nq},)")
        if not np.all(np.isfinite(q)):
            raise InputError(f"q has non-finite entries: {q}")
        return q

    # ---------------------------------------------------------------- kinematics
    def fk(self, q) -> pin.SE3:
        """T_world_ee: the end-effector pose in the root frame, as a new pin.SE3."""
        q = self.check_q(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.SE3(self.data.oMf[self.ee_frame_id])

    def jacobian(self, q, world_aligned: bool = False) -> np.ndarray:
        """6 x nv frame Jacobian of the end-effector, LOCAL frame (or LOCAL_WORLD_ALIGNED)."""
        q = self.check_q(q)
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED if world_aligned else pin.ReferenceFrame.LOCAL
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame_id, rf).copy()

    def fk_jacobian(self, q: np.ndarray, world_aligned: bool = False) -> tuple[pin.SE3, np.ndarray]:
        """Both in one kinematics pass, without validating q (for inner loops). The SE3 is Pinocchio's
        own data (valid until the next call), the Jacobian a new array."""
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED if world_aligned else pin.ReferenceFrame.LOCAL
        pin.computeJointJacobians(self.model, self.data, q)  # also the joint placements (oMi)
        T = pin.updateFramePlacement(self.model, self.data, self.ee_frame_id)
        return T, pin.getFrameJacobian(self.model, self.data, self.ee_frame_id, rf)

    # ---------------------------------------------------------------- configuration space
    def integrate(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        return pin.integrate(self.model, q, dq)

    def difference(self, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
        """Tangent vector v with integrate(q0, v) == q1."""
        return pin.difference(self.model, q0, q1)

    def clamp(self, q: np.ndarray) -> np.ndarray:
        """q with every bounded entry clipped into [lower, upper] (unbounded entries untouched)."""
        return np.clip(q, self.lower, self.upper)

    def within_limits(self, q: np.ndarray, tol: float = 1e-12) -> bool:
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def neutral(self) -> np.ndarray:
        """Pinocchio's neutral configuration clipped into the limits."""
        return self.clamp(pin.neutral(self.model))

    def middle(self) -> np.ndarray:
        """The middle of each bounded joint's range; neutral for unbounded joints. The default IK start."""
        q = pin.neutral(self.model)
        mid = 0.5 * (np.where(self.bounded, self.lower, 0.0) + np.where(self.bounded, self.upper, 0.0))
        return np.where(self.bounded, mid, q)

    def random_q(self, rng: np.random.Generator) -> np.ndarray:
        """A configuration drawn uniformly within the limits; unbounded angles uniformly in [-pi, pi)."""
        q = np.empty(self.nq)
        for j in range(1, self.model.njoints):
            jm = self.model.joints[j]
            iq = jm.idx_q
            if jm.nq == 2:  # continuous joint: (cos, sin)
                a = rng.uniform(-math.pi, math.pi)
                q[iq:iq + 2] = (math.cos(a), math.sin(a))
            elif self.bounded[iq]:
                q[iq] = rng.uniform(self.lower[iq], self.upper[iq])
            else:
                q[iq] = rng.uniform(-math.pi, math.pi)
        return q

    # ---------------------------------------------------------------- conditioning (docs/METHODS.md)
    @property
    def length_scale(self) -> float:
        """The arm's characteristic length L (m): the length of its kinematic chain, the sum of the offsets between
        consecutive joints (the first joint's from the root excluded: it moves nothing) and of the end-effector
        frame from its joint. Independent of q; an upper bound of the reach. Dividing a Jacobian's linear rows by
        L makes its condition number unit-free (m/s over L is rad/s, like the angular rows)."""
        if getattr(self, "_length_scale", None) is None:
            m = self.model
            L = sum(float(np.linalg.norm(m.jointPlacements[j].translation)) for j in range(2, m.njoints))
            L += float(np.linalg.norm(m.frames[self.ee_frame_id].placement.translation))
            self._length_scale = L if L > 1e-9 else 1.0  # a chain without offsets: no length to scale by
        return self._length_scale

    def scaled_jacobian(self, J: np.ndarray) -> np.ndarray:
        """J (6 x nv, linear rows first) with its linear rows divided by length_scale: unit-free."""
        S = J.copy()
        S[:3] /= self.length_scale
        return S

    def conditioning(self, q) -> float:
        """cond of the length-scaled end-effector Jacobian at q (1 = isotropic, inf = singular): the measure the
        singularity rule and the start-pose choice use."""
        s = np.linalg.svd(self.scaled_jacobian(self.jacobian(q)), compute_uv=False)
        return math.inf if s[-1] <= 0.0 else float(s[0] / s[-1])

    def __repr__(self) -> str:
        return f"Robot({self.model.name!r}, ee={self.ee_frame!r}, nq={self.nq}, nv={self.nv})"


def _rename(model: pin.Model, old_to_new: dict[str, str]) -> None:
    """Rename joints (model.names) and their JOINT frames in place."""
    for j in range(model.njoints):
        if model.names[j] in old_to_new:
            model.names[j] = old_to_new[model.names[j]]
    for i, f in enumerate(model.frames):
        if f.type == pin.FrameType.JOINT and f.name in old_to_new:
            f.name = old_to_new[f.name]
            model.frames[i] = f


def _reduce(full: pin.Model, lock: list[int], q_ref: np.ndarray) -> pin.Model:
    """pin.buildReducedModel, working around its failure on a joint named like a link (common in
    real URDFs): such joints get a temporary name while the model is reduced."""
    links = {f.name for f in full.frames if f.type == pin.FrameType.BODY}
    clash = {n: n + "#joint" for n in full.names if n in links}
    if clash:
        full = full.copy()
        _rename(full, clash)
    model = pin.buildReducedModel(full, lock, q_ref)
    if clash:
        _rename(model, {v: k for k, v in clash.items()})
    return model


def _find_frame(model: pin.Model, name: str, where: str = "") -> int:
    for ft in _FRAME_TYPES:
        if model.existFrame(name, ft):
            return model.getFrameId(name, ft)
    names = sorted({f.name for f in model.frames if f.type in (pin.FrameType.BODY, pin.FrameType.OP_FRAME)})
    raise RobotModelError(f"{where + ': ' if where else ''}unknown end-effector frame {name!r}; "
                          f"links are: {', '.join(names)}")
