"""MujocoArm: a physics-simulated arm (MuJoCo) with the interface of teleop.sim.SimulatedArm.

The model is built from the same URDF text the controller's Robot was loaded from (``robot.urdf_text``), through
``mujoco.MjSpec``, so the two agree joint for joint (tests/unit/test_physics.py holds MuJoCo's end-effector pose
to ``Robot.fk`` at 1e-9):

- Collision geometry: the URDF's <collision> primitives, and its meshes where the file resolves (package://PKG/...
  in the nearest folder named PKG above the URDF: example-robot-data's own layout; ``resolve_mesh``) in a format
  MuJoCo reads (MESH_FORMATS; as convex hulls of at most MESH_HULL_VERTICES); a link without any gets capsules
  from its frame to each child link's frame (radius CAPSULE_RADIUS_FRACTION x ``robot.length_scale``). All of it
  massless (the URDF's inertials are the dynamics) and in contact with the scene only, never with the arm itself.
  Visuals are dropped.
- The joints the Robot locked (frozen joints, branches that do not move the end-effector, mimic joints) become
  fixed joints at the value Pinocchio locked them at, so MuJoCo holds them exactly.
- Static links are kept as bodies (``fusestatic="false"``); the end-effector frame is the site EE_SITE on the
  body of its link. Inertias are balanced (``balanceinertia``); a moving link without an <inertial> (or with a
  mass <= 0) is an InputError naming it.
- Timestep ``dt / substeps`` (dt: the loop period, s), the ``implicitfast`` integrator (the PD's damping term
  is integrated implicitly: stable for stiff gains).

Actuation, like a position-controlled arm (docs/METHODS.md, "The physics arm (MuJoCo)"): one general actuator
per moving joint, force = Kp (ctrl - q) - Kd v with ctrl = q_ref + (Kd / Kp) v_ref, i.e. the PD
tau = Kp (q_ref - q) + Kd (v_ref - v), computed by MuJoCo inside mj_step. Gravity compensation is MuJoCo's
``gravcomp`` on every arm body with ``actuatorgravcomp`` on its joints: the gravity part of qfrc_bias at the
current q, added to the actuator force, and the joint's total clipped to the URDF's effort limit
(``actuatorfrcrange``; DEFAULT_EFFORT where the URDF gives none). Why actuators and not a motor torque computed in
Python: the same sum, but evaluated at each substep's own state in C (no Python per substep) and with the damping
term in the implicit integrator.

Default gains, from the joint-space mass matrix M at the start pose, for a bandwidth f (Hz) and a damping ratio
zeta: Kp_i = M_ii w^2, Kd_i = 2 zeta M_ii w, w = 2 pi f (each joint as if decoupled, with its own inertia).

Command integration: the reference integrates from the previous COMMAND, q_ref_k = q_ref_{k-1} +
difference(q_cmd_{k-1}, q_cmd_k) (so q_ref = q_cmd on bounded joints, an unwrapped angle on continuous ones), and
the command's velocity is fed forward, v_ref = difference(q_cmd_{k-1}, q_cmd_k) / dt. Over a step the reference
moves from q_ref_{k-1} to q_ref_k (each MuJoCo (sub)step starts from the reference at its own start), so at a
constant commanded speed the measured q lands on q_cmd_k at the step's end, as the kinematic arm's does; the servo
lags where the command accelerates. ``step`` returns the measured q, which the IK uses. Why not q_ref = q_measured
+ v dt (the IK's increment on the measured q): the PD then sees an error of only v dt, and without the velocity
term it reaches 5.9 % of the commanded speed (arm7, 20 Hz, after 1 s); with it, the speed depends on the arm's
own lag (92-102 % per joint there). Integrating from the previous command tracks the commanded trajectory itself.

State: MuJoCo's (``model``, ``data``: public, MuJoCo's own objects), the reference, the last command. No clock;
deterministic for the same inputs on the same mujoco build.
"""

from __future__ import annotations

import hashlib
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin

from teleop.errors import InputError, TeleopError
from teleop.robot import Robot, strip_urdf

DEFAULT_BANDWIDTH_HZ = 20.0   # the PD's bandwidth f, Hz (Kp = M_ii (2 pi f)^2)
DEFAULT_DAMPING_RATIO = 1.0   # zeta (Kd = 2 zeta M_ii 2 pi f): critically damped
DEFAULT_EFFORT = 100.0        # N m or N: the effort limit of a joint whose URDF gives none (or 0)
CAPSULE_RADIUS_FRACTION = 0.03  # collision capsules' radius, as a fraction of the arm's length scale
EE_SITE = "teleop_ee"         # the site at the end-effector frame
SCENE_PREFIX = "scene/"       # the names of a scene's elements in the model
ARM_CONTYPE, ARM_CONAFFINITY = 2, 1  # arm geoms: contact with the scene's (1, 1), never with each other
SCENES_DIR = Path(__file__).resolve().parents[1] / "configs" / "scenes"
MESH_FORMATS = (".stl", ".obj", ".msh")  # collision meshes MuJoCo reads; others (.dae, ...) become capsules
MESH_HULL_VERTICES = 64       # a collision mesh is its convex hull (MuJoCo's), capped at this many vertices
COMMANDS = ("position", "increment")  # what step's q_command is: the reference itself, or measured q + v dt
FOLLOWING_ERROR_S = 0.05      # "increment": the reference stays within velocity_limit x this of the measured q


def _mujoco():
    try:
        import mujoco
    except ImportError:
        raise InputError("the MuJoCo arm needs the mujoco package: teleop's 'physics' extra "
                         "(pip install -e '.[physics]')") from None
    return mujoco


def mujoco_version() -> str:
    return _mujoco().__version__


def scene_path(scene: str | Path) -> Path:
    """A scene's MJCF file: a name of configs/scenes/ (without .xml) or a path."""
    p = Path(scene)
    cand = p if p.suffix == ".xml" else SCENES_DIR / f"{scene}.xml"
    if not cand.is_file():
        names = sorted(f.stem for f in SCENES_DIR.glob("*.xml"))
        raise InputError(f"unknown scene {str(scene)!r}: not a file, and not one of {names}")
    return cand


# ---------------------------------------------------------------------------- the URDF for MuJoCo
def mujoco_urdf(robot: Robot, meshes: bool = True) -> tuple[str, dict[str, float], set[str]]:
    """The URDF text MuJoCo loads for `robot`, {moving joint: effort limit (N m or N)}, and the links that kept
    collision geometry.

    Visuals dropped; collision meshes kept where their file resolves and MuJoCo reads its format (MESH_FORMATS;
    `meshes` False: none kept), collision primitives kept; the Robot's locked joints made fixed at their locked
    value; MuJoCo's compiler options added. An InputError names the moving links without an inertial."""
    root = ET.fromstring(robot.urdf_text)
    joints = {j.get("name"): j for j in root.findall("joint")}
    _fix_locked(robot, joints)
    links = {link.get("name"): link for link in root.findall("link")}
    with_geometry = {name for name, link in links.items() if _keep_collisions(link, robot.urdf_path, meshes)}
    massless, efforts = [], {}
    for name in robot.joint_names:
        j = joints[name]
        child = j.find("child").get("link")
        mass = links[child].find("inertial/mass") if child in links else None
        if mass is None or not float(mass.get("value", "0")) > 0:
            massless.append(child)
        lim = j.find("limit")
        effort = float(lim.get("effort", "0")) if lim is not None else 0.0
        efforts[name] = effort if math.isfinite(effort) and effort > 0 else DEFAULT_EFFORT
    if massless:
        raise InputError(f"the MuJoCo arm needs an <inertial> with a mass > 0 on every moving link; "
                         f"{robot.model.name!r} has none on {massless}")
    mj = ET.Element("mujoco")
    ET.SubElement(mj, "compiler", fusestatic="false", balanceinertia="true", discardvisual="true",
                  strippath="false")
    root.insert(0, mj)
    return ET.tostring(root, encoding="unicode"), efforts, with_geometry


def resolve_mesh(filename: str, urdf_path: Path | None) -> Path | None:
    """The file a URDF mesh names: package://PKG/REST in the nearest folder named PKG above the URDF (as
    example-robot-data's package://example-robot-data/robots/... and ROS's package://NAME_description/...),
    file:// or absolute paths as they are, a relative path beside the URDF; None when it is not there."""
    if filename.startswith("package://"):
        pkg, _, rest = filename[len("package://"):].partition("/")
        if urdf_path is None:
            return None
        base = next((d for d in Path(urdf_path).resolve().parents if d.name == pkg), None)
        path = None if base is None else base / rest
    else:
        name = filename.removeprefix("file://")
        path = Path(name) if Path(name).is_absolute() else (None if urdf_path is None else Path(urdf_path).parent / name)
    return path if path is not None and path.is_file() else None


def _keep_collisions(link: ET.Element, urdf_path: Path | None, meshes: bool) -> bool:
    """Drop the link's visuals and the collisions MuJoCo cannot load (their mesh paths made absolute); True when
    some collision geometry is left."""
    for el in link.findall("visual"):
        link.remove(el)
    kept = False
    for col in link.findall("collision"):
        mesh = col.find("geometry/mesh")
        path = None if mesh is None or not meshes else resolve_mesh(mesh.get("filename", ""), urdf_path)
        if mesh is not None and (path is None or path.suffix.lower() not in MESH_FORMATS):
            link.remove(col)
            continue
        if mesh is not None:
            mesh.set("filename", str(path))
        kept = True
    return kept


def _fix_locked(robot: Robot, joints: dict[str, ET.Element]) -> None:
    """Make the Robot's locked joints fixed, their origin moved by the value Pinocchio locked them at."""
    if not robot.locked:
        return
    full = pin.buildModelFromXML(strip_urdf(robot.urdf_text))
    data = full.createData()
    pin.forwardKinematics(full, data, robot.q_ref_full)
    for name in robot.locked:
        j = joints[name]
        parent = full.frames[full.getFrameId(j.find("parent").get("link"), pin.FrameType.BODY)]
        # parent link -> child link at the locked value (liMi is from the parent JOINT, past any fixed joints)
        T = parent.placement.inverse() * data.liMi[full.getJointId(name)]
        for tag in ("axis", "limit", "mimic", "dynamics", "calibration", "safety_controller", "origin"):
            for el in j.findall(tag):
                j.remove(el)
        j.set("type", "fixed")
        xyz = " ".join(repr(float(x)) for x in T.translation)
        rpy = " ".join(repr(float(x)) for x in pin.rpy.matrixToRpy(T.rotation))
        j.insert(0, ET.Element("origin", xyz=xyz, rpy=rpy))


# ---------------------------------------------------------------------------- the model
def _arm_geoms(mujoco, spec, radius: float, with_geometry: set[str]) -> None:
    """The URDF's collision geoms massless and in contact with the scene only; capsules from each body without
    them to each child body's frame."""
    for mesh in spec.meshes:
        mesh.maxhullvert = MESH_HULL_VERTICES
    for geom in spec.geoms:
        geom.density, geom.mass = 0.0, 0.0
        geom.contype, geom.conaffinity, geom.group = ARM_CONTYPE, ARM_CONAFFINITY, 3
    for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
        if body.name in with_geometry:
            continue
        for child in body.bodies:
            seg = np.asarray(child.pos, float)
            if np.linalg.norm(seg) > 1e-6:
                body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0.0, 0.0, 0.0, *seg],
                              size=[radius, 0.0, 0.0], density=0.0, contype=ARM_CONTYPE,
                              conaffinity=ARM_CONAFFINITY, group=3, rgba=[0.7, 0.7, 0.7, 0.4])


def _ee_site(spec, robot: Robot) -> None:
    """The site EE_SITE at the end-effector frame, on the body of the nearest link frame above it."""
    model = robot.model
    target = model.frames[robot.ee_frame_id]
    bodies = {b.name for b in spec.bodies}
    fid = robot.ee_frame_id
    while not (model.frames[fid].type == pin.FrameType.BODY and model.frames[fid].name in bodies):
        parent = model.frames[fid].parentFrame
        if fid == 0 or model.frames[parent].parentJoint != target.parentJoint:
            raise InputError(f"the MuJoCo arm: no link body found above the end-effector frame {robot.ee_frame!r}")
        fid = parent
    f = model.frames[fid]
    rel = f.placement.inverse() * target.placement  # both relative to the same joint
    q = pin.Quaternion(rel.rotation)
    spec.body(f.name).add_site(name=EE_SITE, pos=rel.translation.tolist(), quat=[q.w, q.x, q.y, q.z])


def build_spec(robot: Robot, timestep_s: float, scene: str | Path | None = None, gravity_comp: bool = True,
               meshes: bool = True) -> tuple[object, dict[str, float]]:
    """The MjSpec of `robot` (capsules, the ee site, gravity compensation, effort limits; no actuators yet),
    with `scene` attached, and the effort limits per moving joint."""
    mujoco = _mujoco()
    text, efforts, with_geometry = mujoco_urdf(robot, meshes)
    try:
        spec = mujoco.MjSpec.from_string(text)
    except ValueError as exc:
        raise InputError(f"MuJoCo could not read {robot.model.name!r}'s URDF: {exc}") from None
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    _arm_geoms(mujoco, spec, CAPSULE_RADIUS_FRACTION * robot.length_scale, with_geometry)
    _ee_site(spec, robot)
    for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.gravcomp = 1.0 if gravity_comp else 0.0
    for name, effort in efforts.items():
        j = spec.joint(name)
        j.actgravcomp = bool(gravity_comp)
        j.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.actfrcrange = [-effort, effort]
    if scene is not None:
        path = scene_path(scene)
        try:
            child = mujoco.MjSpec.from_file(str(path))
        except ValueError as exc:
            raise InputError(f"scene {path}: MuJoCo could not read it: {exc}") from None
        spec.attach(child, prefix=SCENE_PREFIX, frame=spec.worldbody.add_frame())
    return spec, efforts


def default_gains(M_diag: np.ndarray, bandwidth_hz: float, damping_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Kp_i = M_ii w^2, Kd_i = 2 zeta M_ii w with w = 2 pi bandwidth_hz (N m/rad and N m s/rad; N/m, N s/m)."""
    w = 2.0 * math.pi * bandwidth_hz
    return M_diag * w * w, 2.0 * damping_ratio * M_diag * w


# ---------------------------------------------------------------------------- the arm
class MujocoArm:
    """The physics-simulated robot. robot: the controller's Robot; q0: initial configuration (nq), also where the
    default gains are computed; dt: the loop period, s; substeps: MuJoCo steps per dt (timestep dt / substeps);
    scene: None (the arm alone), a name of configs/scenes/ or an MJCF path; bandwidth_hz, damping_ratio: the
    default gains' (ignored where kp / kd are given: nv gains each, N m/rad, N m s/rad; the velocity feed-forward
    goes through Kp, so a joint with Kp = 0 has none); gravity_comp: MuJoCo's
    gravity compensation through the actuators (counted against the effort limits); velocity_feedforward: the
    Kd v_ref term (off: a plain PD on the position reference); meshes: the URDF's collision meshes where they
    resolve (off: capsules on every link); command: "position" (q_command is the servos' reference) or
    "increment" (q_command is the measured q plus one period of commanded motion, as teleop's controller and
    placo's step make it: the reference moves by that increment from where it was, so the servos track the
    commanded trajectory instead of chasing the measured q; it stays within FOLLOWING_ERROR_S of travel of the
    measured q, so a blocked arm does not wind it up)."""

    def __init__(self, robot: Robot, q0, dt: float, substeps: int = 1, scene: str | Path | None = None,
                 bandwidth_hz: float = DEFAULT_BANDWIDTH_HZ, damping_ratio: float = DEFAULT_DAMPING_RATIO,
                 gravity_comp: bool = True, kp=None, kd=None, velocity_feedforward: bool = True,
                 meshes: bool = True, command: str = "position"):
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"MujocoArm: dt must be a finite number of seconds > 0, got {dt!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise InputError(f"MujocoArm: substeps must be a whole number >= 1, got {substeps!r}")
        if not (math.isfinite(bandwidth_hz) and bandwidth_hz > 0 and math.isfinite(damping_ratio)
                and damping_ratio >= 0):
            raise InputError(f"MujocoArm: bandwidth_hz must be > 0 and damping_ratio >= 0, got {bandwidth_hz!r}, "
                             f"{damping_ratio!r}")
        if command not in COMMANDS:
            raise InputError(f"MujocoArm: command must be one of {COMMANDS}, got {command!r}")
        self.command = command
        mujoco = self._mujoco = _mujoco()
        self.robot, self.dt, self.substeps = robot, float(dt), int(substeps)
        self.scene = None if scene is None else str(scene)
        spec, efforts = build_spec(robot, self.dt / self.substeps, scene, gravity_comp, meshes)
        for name in robot.joint_names:  # their gains once the mass matrix is known (one compile: meshes cost)
            spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                              gaintype=mujoco.mjtGain.mjGAIN_FIXED, biastype=mujoco.mjtBias.mjBIAS_AFFINE)
        self.spec, self.model = spec, spec.compile()
        self.data = mujoco.MjData(self.model)
        self._map_joints(mujoco, self.model)
        self.effort_limit = np.array([efforts[n] for n in robot.joint_names])
        q0 = robot.clamp(robot.check_q(q0))
        kp_d, kd_d = default_gains(self._mass_diag(q0), bandwidth_hz, damping_ratio)
        self.kp = self._gain(kp, kp_d, "kp")
        self.kd = self._gain(kd, kd_d, "kd")
        for name, kp_i, kd_i in zip(robot.joint_names, self.kp, self.kd):
            gain, bias = [kp_i] + [0.0] * 9, [0.0, -kp_i, -kd_i] + [0.0] * 7
            spec.actuator(name).gainprm, spec.actuator(name).biasprm = gain, bias  # what to_xml() writes
            a = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            self.model.actuator_gainprm[a], self.model.actuator_biasprm[a] = gain, bias
        buf = np.zeros(mujoco.mj_sizeModel(self.model), np.uint8)
        mujoco.mj_saveModel(self.model, None, buf)
        self.model_hash = hashlib.sha256(buf.tobytes()).hexdigest()  # the compiled model, as MuJoCo saves it
        self.mujoco_version = mujoco.__version__
        self._site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        # ctrl = q_ref + (Kd / Kp) v_ref makes the actuator's Kp ctrl - Kp q - Kd v the PD with feed-forward
        self._ff = np.where(self.kp > 0, self.kd / np.where(self.kp > 0, self.kp, 1.0), 0.0)
        if not velocity_feedforward:
            self._ff[:] = 0.0
        self._ff_dt = self._ff / self.dt
        self._follow = robot.velocity_limit * FOLLOWING_ERROR_S
        self._objects = self._free_bodies(mujoco)
        self.reset(q0)

    def _gain(self, given, default: np.ndarray, what: str) -> np.ndarray:
        if given is None:
            return default
        g = np.asarray(given, float)
        if g.shape != (self.robot.nv,) or not np.all(np.isfinite(g) & (g >= 0)):
            raise InputError(f"MujocoArm: {what} must be {self.robot.nv} finite gains >= 0, got {given!r}")
        return g.copy()

    def _map_joints(self, mujoco, model) -> None:
        """Index arrays between Pinocchio's q (nq) / v (nv) and MuJoCo's qpos / qvel, joint by joint (by name)."""
        robot = self.robot
        qadr, dadr, one_q, one_k, cont_q, cont_k = [], [], [], [], [], []
        for j in range(1, robot.model.njoints):
            jm, name = robot.model.joints[j], robot.model.names[j]
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0 or int(model.jnt_type[jid]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                raise InputError(f"the MuJoCo model of {robot.model.name!r} has no hinge or slide joint {name!r}")
            qadr.append(model.jnt_qposadr[jid])
            dadr.append(model.jnt_dofadr[jid])
            (one_q if jm.nq == 1 else cont_q).append(jm.idx_q)
            (one_k if jm.nq == 1 else cont_k).append(jm.idx_v)
        self._qadr, self._dadr = np.array(qadr, int), np.array(dadr, int)
        self._one_q, self._one_k = np.array(one_q, int), np.array(one_k, int)
        self._cont_q, self._cont_k = np.array(cont_q, int), np.array(cont_k, int)
        # one coordinate per joint, in order: MuJoCo's coordinates are q itself (no mapping per step)
        self._identity = not cont_q and one_q == list(range(robot.nq)) and one_k == list(range(robot.nv))

    def _mass_diag(self, q0: np.ndarray) -> np.ndarray:
        """diag of the joint-space mass matrix at q0, the arm's joints in Pinocchio's v order (kg m^2 or kg)."""
        mujoco, model, data = self._mujoco, self.model, self.data
        data.qpos[self._qadr] = self._angles(q0, np.zeros(self.robot.nv))
        mujoco.mj_forward(model, data)
        M = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, M)
        return M[self._dadr, self._dadr].copy()

    def to_xml(self) -> str:
        """The model as MJCF (MuJoCo's MjSpec.to_xml: the URDF as MuJoCo read it, the capsules, the actuators,
        the scene)."""
        return self.spec.to_xml()

    def _free_bodies(self, mujoco) -> dict[str, tuple[int, int]]:
        """{scene body name (prefix dropped): (body id, qpos address)} of the bodies with a free joint."""
        m, out = self.model, {}
        for jid in range(m.njnt):
            if int(m.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_FREE):
                b = int(m.jnt_bodyid[jid])
                out[m.body(b).name.removeprefix(SCENE_PREFIX)] = (b, int(m.jnt_qposadr[jid]))
        return out

    # ---------------------------------------------------------------- coordinates
    def _angles(self, q: np.ndarray, near: np.ndarray) -> np.ndarray:
        """MuJoCo joint coordinates (nv, Pinocchio's v order) of q; continuous angles unwrapped to within pi of
        `near` (rad)."""
        th = np.empty(self.robot.nv)
        th[self._one_k] = q[self._one_q]
        if self._cont_k.size:
            a = np.arctan2(q[self._cont_q + 1], q[self._cont_q])
            n = near[self._cont_k]
            th[self._cont_k] = n + np.remainder(a - n + math.pi, 2.0 * math.pi) - math.pi
        return th

    def _q_of(self, th: np.ndarray) -> np.ndarray:
        q = np.empty(self.robot.nq)
        q[self._one_q] = th[self._one_k]
        if self._cont_k.size:
            a = th[self._cont_k]
            q[self._cont_q], q[self._cont_q + 1] = np.cos(a), np.sin(a)
        return q

    # ---------------------------------------------------------------- the SimulatedArm interface
    @property
    def q(self) -> np.ndarray:
        """Measured configuration (nq), read-only."""
        return self._q

    @property
    def v(self) -> np.ndarray:
        """Measured velocity (nv, rad/s or m/s), a copy."""
        return self.data.qvel[self._dadr]

    @property
    def efforts(self) -> np.ndarray:
        """Joint efforts of the last step (nv, N m or N): the actuators' PD plus gravity compensation, as clipped
        to the effort limits (MuJoCo's qfrc_actuator), a copy."""
        return self.data.qfrc_actuator[self._dadr]

    def reset(self, q, v=None) -> None:
        """Put the arm at q (clamped into the limits), at rest unless v (nv) is given; the scene back to its
        initial state; the reference at q."""
        mujoco, robot = self._mujoco, self.robot
        q = robot.clamp(robot.check_q(q))
        if v is None:
            v = np.zeros(robot.nv)
        v = np.asarray(v, float)
        if v.shape != (robot.nv,) or not np.all(np.isfinite(v)):
            raise InputError(f"MujocoArm.reset: v must be {robot.nv} finite numbers, got {v!r}")
        mujoco.mj_resetData(self.model, self.data)
        self._th_ref = self._angles(q, np.zeros(robot.nv))
        self.data.qpos[self._qadr] = self._th_ref
        self.data.qvel[self._dadr] = v
        self.data.ctrl[:] = self._th_ref  # efforts after reset: the hold at q (and gravity compensation)
        mujoco.mj_forward(self.model, self.data)
        q = self._q_of(self._th_ref)
        q.flags.writeable = False
        self._q = q

    def step(self, q_command) -> np.ndarray:
        """Advance one dt with the reference moved to q_command (nq); returns the measured q (read-only, new each
        step)."""
        robot, data = self.robot, self.data
        q_cmd = np.asarray(q_command, dtype=float)
        if q_cmd.shape != (robot.nq,) or not math.isfinite(q_cmd.sum()):  # a NaN or inf makes the sum so
            robot.check_q(q_cmd)  # raises InputError naming the problem (or passes: finite, but huge)
        q_cmd = np.minimum(np.maximum(q_cmd, robot.lower), robot.upper)
        th_prev = self._th_ref
        if self.command == "increment":  # the controller's command: measured q + v dt; the reference integrates v dt
            th = th_prev + robot.difference(self._q, q_cmd)
            th_meas = data.qpos[self._qadr]
            np.clip(th, th_meas - self._follow, th_meas + self._follow, out=th)  # no wind-up against a contact
            if self._identity:
                np.clip(th, robot.lower, robot.upper, out=th)
        else:
            th = q_cmd if self._identity else self._angles(q_cmd, th_prev)
        dth = th - th_prev
        ff = dth * self._ff_dt  # (Kd / Kp) v_ref
        ctrl = data.ctrl  # the reference at each (sub)step's start: it reaches th at the step's end
        if self.substeps == 1:
            np.add(th_prev, ff, out=ctrl)
            self._mujoco.mj_step(self.model, data)
        else:
            for k in range(self.substeps):
                np.add(th_prev + dth * (k / self.substeps), ff, out=ctrl)
                self._mujoco.mj_step(self.model, data)
        self._th_ref = th
        q = data.qpos[self._qadr]  # a new array (fancy indexing)
        if not self._identity:
            q = self._q_of(q)
        q.flags.writeable = False
        self._q = q
        return q

    # ---------------------------------------------------------------- the compiled chain
    def kernel_ready(self) -> bool:
        """Whether the compiled chain can step this arm in C++ (teleop/ik/kernel/physics_arm.hpp: "increment"
        commands, MuJoCo's coordinates = q, i.e. no continuous joint)."""
        return self.command == "increment" and self._identity

    def kernel_args(self) -> tuple:
        """The kernel Pipeline's set_physics arguments: libmujoco's path (the one this mujoco loaded), the model's
        and data's addresses, MuJoCo's qpos and ctrl arrays, the joints' qpos addresses, the reference, the
        measured q, the limits, the following-error bound, (Kd / Kp) / dt, the substeps, and self (kept alive).
        While the compiled chain steps it, this object is not stepped and its model and data belong to it."""
        if not self.kernel_ready():
            raise TeleopError("MujocoArm: the compiled chain steps only command='increment' arms without continuous "
                              "joints")
        folder = Path(self._mujoco.__file__).parent
        libs = sorted(folder.glob(f"libmujoco.so.{self.mujoco_version}")) or sorted(folder.glob("libmujoco.so*"))
        if not libs:
            raise TeleopError(f"MujocoArm: no libmujoco.so in {folder}")
        f64 = lambda a: np.ascontiguousarray(a, dtype=float)  # noqa: E731
        return (str(libs[0]), int(self.model._address), int(self.data._address), self.data.qpos, self.data.ctrl,
                [int(i) for i in self._qadr], f64(self._th_ref), f64(self._q), f64(self.robot.lower),
                f64(self.robot.upper), f64(self._follow), f64(self._ff_dt), int(self.substeps), self)

    # ---------------------------------------------------------------- the scene
    def object_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{name: (position (3, m), quaternion xyzw)} of the scene's free bodies, in the world (root) frame."""
        out = {}
        for name, (_, adr) in self._objects.items():
            p = self.data.qpos[adr:adr + 3].copy()
            w, x, y, z = self.data.qpos[adr + 3:adr + 7]
            out[name] = (p, np.array([x, y, z, w]))
        return out

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's end-effector pose (the site EE_SITE) at the last step's start, forward kinematics of the
        current state when called after reset: (position (3, m), rotation (3 x 3)) in the world frame."""
        return self.data.site_xpos[self._site].copy(), self.data.site_xmat[self._site].reshape(3, 3).copy()

    def forward(self) -> None:
        """Recompute MuJoCo's derived quantities (poses, contacts) at the current state (mj_forward)."""
        self._mujoco.mj_forward(self.model, self.data)
