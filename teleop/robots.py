"""Named robot presets, and the start pose rule.

A preset names an arm's URDF (inside the installed example-robot-data wheel, or configs/robots/ of this repo),
its end-effector frame, the joints frozen (grippers), where its home pose comes from (a named state of the
package's SRDF, a hand-picked pose, or the automatic choice) and the size of its scripted demo trajectory. ``teleop robots`` lists
them; ``--robot NAME|PATH`` (and ``robot.urdf`` in a config) takes a preset name or a URDF path.

API (used by the runner, the CLI, compare, replay, tests):

- ``PRESETS``: {name: Preset}; ``resolve(name_or_path, ee=None) -> (path, ee, preset | None)``;
  ``load(name_or_path, ee=None) -> Robot``; ``load_preset(name_or_path, ee=None) -> (Robot, preset | None)``;
- ``start_pose(robot, preset=None, cond_slowdown=30.0, q0=None) -> StartPose`` (``q, reason = start_pose(...)``
  unpacks too); ``demo_amplitude_m(name_or_path)``; ``erd_robots_dir()``: the wheel's robots folder.

The start pose rule (docs/FORMATS.md, "Start pose"). A pose *passes* when it is within the joint limits and its
conditioning (``Robot.conditioning``: cond of the length-scaled end-effector Jacobian, the measure the controller's
``safety.cond_slowdown`` / ``cond_halt`` apply to) is at most ``COND_MARGIN * cond_slowdown`` (15 with the default
30): half-way to where the controller starts slowing down. In order:

1. ``robot.q0`` of the config, when given (used as is, clamped into the limits; the reason says if it fails the rule);
2. the preset's SRDF named state (``pinocchio.loadReferenceConfigurations`` on the full model, then mapped onto the
   reduced one by joint name), when it passes; then the preset's hand-picked ``home_q``, when it passes;
3. the middle of the joint ranges (``Robot.middle()``), when it passes: arm7 and planar2 start there, as always;
4. else the best of ``SAMPLES`` seeded samples (``SEED``), each joint drawn uniformly inside its range shrunk by
   ``LIMIT_MARGIN`` of it at both ends (unbounded angles in [-pi, pi)): the lowest conditioning, near-ties (within
   ``TIE_FRACTION`` of the best) broken toward the middle of the ranges. Deterministic, a few ms, nothing cached.

The same rule holds for a user's own URDF (steps 1, 3, 4). The choice and why it was made (e.g. "xarm7: SRDF state
'home' has conditioning 3.54e+16 > 15; chose the middle of the joint ranges, conditioning 14.6 <= 15") is printed by
``teleop run`` and stored in its summary under ``start_pose``.
"""

from __future__ import annotations

import importlib.metadata
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path, PurePosixPath

import numpy as np

from teleop.errors import InputError, RobotModelError
from teleop.robot import Robot

REPO_ROOT = Path(__file__).resolve().parents[1]
ERD_DIST = "example-robot-data"       # the distribution that ships the arms' files (131 MB, no Python module)
ERD_EXTRA = "robots"                  # the install extra that pins it: pip install -e '.[robots]'
_ERD_ROBOTS = ("share", "example-robot-data", "robots")  # where its files are, under its cmeel prefix

COND_MARGIN = 0.5       # a start pose passes when conditioning <= COND_MARGIN * safety.cond_slowdown
LIMIT_MARGIN = 0.1      # the automatic samples keep this fraction of each joint's range clear of both limits
SAMPLES = 256           # seeded samples the automatic choice draws when the middle of the ranges fails
SEED = 0                # their seed: the choice is deterministic
TIE_FRACTION = 0.1      # samples within this fraction of the best conditioning count as tied
PATH_DEMO_AMPLITUDE_M = 0.1  # scripted demo size of a URDF given by path (source.amplitude_m / radius_m = 0)


@dataclass(frozen=True)
class Preset:
    """A named arm. ``urdf`` / ``srdf``: relative to example-robot-data's robots folder (``package`` ERD_DIST), or
    to this repository (``package`` "teleop"); ``home_state``: the SRDF group state tried first as the start pose;
    ``home_q``: a hand-picked pose tried next, one joint angle per DoF (rad, or m; a continuous joint's angle
    becomes its (cos, sin)); neither, or both failing the rule: the automatic choice; ``demo_amplitude_m``: the
    scripted figure-8 / line amplitude and circle radius (m) when the config leaves them at 0, checked reachable
    from the home pose (tests/e2e/test_robots.py)."""

    name: str
    urdf: str
    ee: str
    freeze: tuple[str, ...] = ()
    srdf: str | None = None
    home_state: str | None = None
    home_q: tuple[float, ...] | None = None
    demo_amplitude_m: float = 0.1
    package: str = ERD_DIST
    description: str = ""

    def urdf_path(self) -> Path:
        return self._file(self.urdf)

    def srdf_path(self) -> Path | None:
        return None if self.srdf is None else self._file(self.srdf)

    def _file(self, rel: str) -> Path:
        base = REPO_ROOT if self.package == "teleop" else erd_robots_dir(what=f"robot preset {self.name!r}")
        path = base / rel
        if not path.is_file():
            raise RobotModelError(f"robot preset {self.name!r}: {path} is missing from {self.package}")
        return path


_P = Preset
_H = math.pi / 2
_UR_HOME = (0.0, -_H, _H, -_H, -_H, 0.0)  # the UR arms' usual elbow-up pose, tool pointing down
PRESETS: dict[str, Preset] = {p.name: p for p in (
    _P("arm7", "configs/robots/arm7.urdf", "ee", package="teleop", demo_amplitude_m=0.1,
       description="this repo's 7-DoF test arm (a continuous joint, frozen branches); the default robot"),
    _P("planar2", "configs/robots/planar2.urdf", "ee", package="teleop", demo_amplitude_m=0.1,
       description="this repo's 2-link planar arm"),
    _P("panda", "panda_description/urdf/panda.urdf", "panda_hand_tcp",
       freeze=("panda_finger_joint1", "panda_finger_joint2"), srdf="panda_description/srdf/panda.srdf",
       home_state="default", demo_amplitude_m=0.1, description="Franka Emika Panda, 7 DoF"),
    _P("ur3", "ur_description/urdf/ur3_robot.urdf", "tool0", home_q=_UR_HOME, demo_amplitude_m=0.08,
       description="Universal Robots UR3"),
    _P("ur5", "ur_description/urdf/ur5_robot.urdf", "tool0", home_q=_UR_HOME, demo_amplitude_m=0.1,
       description="Universal Robots UR5"),
    _P("ur10", "ur_description/urdf/ur10_robot.urdf", "tool0", home_q=_UR_HOME, demo_amplitude_m=0.15,
       description="Universal Robots UR10"),
    _P("kinova", "kinova_description/robots/kinova.urdf", "j2s6s200_end_effector",
       srdf="kinova_description/srdf/kinova.srdf", home_state="arm_up",
       home_q=(4.8046852, 2.92482, 1.002, 4.2031852, 1.4458, 1.3233), demo_amplitude_m=0.08,
       description="Kinova Jaco2 j2s6s200, 6 DoF (three continuous joints)"),
    _P("z1", "z1_description/urdf/z1.urdf", "gripperMover", freeze=("jointGripper",),
       srdf="z1_description/srdf/z1.srdf", home_state="home", demo_amplitude_m=0.08, description="Unitree Z1, 6 DoF"),
    _P("so100", "so_arm_description/urdf/so100.urdf", "gripper", freeze=("gripper",), demo_amplitude_m=0.04,
       description="SO-ARM100, 5 DoF (the jaw frozen)"),
    _P("so101", "so_arm_description/urdf/so101.urdf", "gripper_frame_link", freeze=("gripper",),
       demo_amplitude_m=0.04, description="SO-101, 5 DoF (the jaw frozen)"),
    _P("xarm7", "xarm_description/urdf/xarm7.urdf", "link_eef", srdf="xarm_description/srdf/xarm7.srdf",
       home_state="home", demo_amplitude_m=0.05, description="UFactory xArm7, 7 DoF"),
)}


# ---------------------------------------------------------------------------- where the files are
def missing_extra_message(what: str, dist: str = ERD_DIST) -> str:
    return (f"{what} needs the {dist} package, which is not installed: it is teleop's {ERD_EXTRA!r} extra "
            f"(pip install -e '.[{ERD_EXTRA}]', or pip install 'teleop[{ERD_EXTRA}]'); or give a URDF path instead")


@lru_cache(maxsize=4)
def _robots_dir(dist: str) -> Path | None:
    try:
        d = importlib.metadata.distribution(dist)
    except importlib.metadata.PackageNotFoundError:
        return None
    n = len(_ERD_ROBOTS)
    for f in d.files or ():
        parts = PurePosixPath(str(f)).parts
        for i in range(len(parts) - n):
            if parts[i:i + n] == _ERD_ROBOTS:
                path = Path(str(d.locate_file(PurePosixPath(*parts[:i + n]))))
                if path.is_dir():
                    return path
    return None


def erd_robots_dir(dist: str = ERD_DIST, what: str = "this") -> Path:
    """The installed example-robot-data wheel's robots folder (found through the distribution's file list:
    the wheel has no importable module), or a RobotModelError naming the install extra."""
    path = _robots_dir(dist)
    if path is None:
        raise RobotModelError(missing_extra_message(what, dist))
    return path


def erd_available(dist: str = ERD_DIST) -> bool:
    return _robots_dir(dist) is not None


# ---------------------------------------------------------------------------- names and paths
def _is_path(text: str) -> bool:
    return "/" in text or "\\" in text or text.lower().endswith((".urdf", ".xml")) or text.startswith(("~", "."))


def find_urdf(text: str) -> Path:
    """A URDF path: as given when absolute or found from the CWD, else relative to the repo root."""
    p = Path(text).expanduser()
    for cand in (p,) if p.is_absolute() else (p, REPO_ROOT / p):
        if cand.is_file():
            return cand
    raise RobotModelError(f"robot {text!r}: no such URDF file (looked in the CWD and {REPO_ROOT})")


def resolve(name_or_path: str | Path, ee: str | None = None) -> tuple[Path, str, Preset | None]:
    """(URDF path, ee frame, preset or None) of a preset name or a URDF path. ee: the frame, default the preset's
    (for a path: "ee"). An unknown name is an InputError listing the presets."""
    text = str(name_or_path).strip()
    if text in PRESETS:
        preset = PRESETS[text]
        return preset.urdf_path(), ee or preset.ee, preset
    if isinstance(name_or_path, Path) or _is_path(text) or Path(text).expanduser().is_file():
        return find_urdf(text), ee or "ee", None
    import difflib

    close = difflib.get_close_matches(text, list(PRESETS), n=1)
    raise InputError(f"robot {text!r}: not a preset{f' (did you mean {close[0]!r}?)' if close else ''} and not a "
                     f"URDF file; presets: {', '.join(PRESETS)} (teleop robots), or give a path to a .urdf")


def load_preset(name_or_path, ee: str | None = None) -> tuple[Robot, Preset | None]:
    path, frame, preset = resolve(name_or_path, ee)
    return Robot.from_urdf(path, frame, freeze=preset.freeze if preset else ()), preset


def load(name_or_path, ee: str | None = None) -> Robot:
    """The Robot of a preset name (its URDF, ee frame, frozen joints) or a URDF path (ee default "ee")."""
    return load_preset(name_or_path, ee)[0]


def demo_amplitude_m(name_or_path) -> float:
    """The scripted demo size (m) of a preset, PATH_DEMO_AMPLITUDE_M for a URDF path (no file is read)."""
    preset = PRESETS.get(str(name_or_path).strip())
    return preset.demo_amplitude_m if preset else PATH_DEMO_AMPLITUDE_M


# ---------------------------------------------------------------------------- the start pose
@dataclass(frozen=True)
class StartPose:
    """The start configuration and why. source: "robot.q0", "srdf:NAME", "preset" (its home_q), "middle" or
    "sample I/N"; limit: COND_MARGIN * cond_slowdown; passes: within the limits and conditioning <= limit."""

    q: np.ndarray
    source: str
    conditioning: float
    limit: float
    passes: bool
    reason: str

    def __iter__(self):  # q0, reason = start_pose(...)
        return iter((self.q, self.reason))

    def as_dict(self) -> dict:
        c = self.conditioning
        return {"q": [float(x) for x in self.q], "source": self.source,
                "conditioning": c if math.isfinite(c) else None, "limit": self.limit, "passes": self.passes,
                "reason": self.reason}


def cond_limit(cond_slowdown: float = 30.0) -> float:
    """The conditioning a start pose may have at most: COND_MARGIN * cond_slowdown."""
    return COND_MARGIN * float(cond_slowdown)


def srdf_state(robot: Robot, srdf_path: Path, state: str) -> np.ndarray:
    """The SRDF group state `state` as a q of `robot`: read on the full model (before joints are frozen) by
    pinocchio.loadReferenceConfigurations, mapped onto the robot's joints by name (joints the state does not
    name keep the full model's neutral value)."""
    import pinocchio as pin

    from teleop.robot import strip_urdf

    full = pin.buildModelFromXML(strip_urdf(robot.urdf_text))
    try:
        pin.loadReferenceConfigurations(full, str(srdf_path), False)
    except (RuntimeError, ValueError) as exc:
        raise RobotModelError(f"{srdf_path}: Pinocchio could not read its group states: {exc}") from None
    names = [e.key() for e in full.referenceConfigurations]
    if state not in names:
        raise RobotModelError(f"{srdf_path}: no group state {state!r} (it has {', '.join(names) or 'none'})")
    q_full = np.asarray(full.referenceConfigurations[state], float)
    q = np.empty(robot.nq)
    for j in range(1, robot.model.njoints):
        jm, fj = robot.model.joints[j], full.joints[full.getJointId(robot.model.names[j])]
        q[jm.idx_q:jm.idx_q + jm.nq] = q_full[fj.idx_q:fj.idx_q + fj.nq]
    return q


def q_from_angles(robot: Robot, angles) -> np.ndarray:
    """The q of one joint value per DoF (rad or m): a continuous joint's angle a becomes (cos a, sin a)."""
    a = np.asarray(angles, float).reshape(-1)
    if a.shape != (robot.nv,):
        raise RobotModelError(f"a home pose of {a.size} joint values for a robot with {robot.nv} DoF")
    q = np.empty(robot.nq)
    for j in range(1, robot.model.njoints):
        jm = robot.model.joints[j]
        v = a[jm.idx_v]
        q[jm.idx_q:jm.idx_q + jm.nq] = (math.cos(v), math.sin(v)) if jm.nq == 2 else (v,)
    return q


def angles_from_q(robot: Robot, q) -> np.ndarray:
    """One joint value per DoF (rad or m) of a q: a continuous joint's (cos, sin) becomes its angle."""
    out = np.empty(robot.nv)
    for j in range(1, robot.model.njoints):
        jm = robot.model.joints[j]
        i = jm.idx_q
        out[jm.idx_v] = math.atan2(q[i + 1], q[i]) if jm.nq == 2 else q[i]
    return out


def _limit_violation(robot: Robot, q: np.ndarray) -> str | None:
    """None, or which joint of q is outside its limits."""
    for j in range(1, robot.model.njoints):
        for i in range(robot.model.joints[j].idx_q, robot.model.joints[j].idx_q + robot.model.joints[j].nq):
            if not (robot.lower[i] - 1e-12 <= q[i] <= robot.upper[i] + 1e-12):
                return (f"{robot.model.names[j]} = {q[i]:.4g} is outside [{robot.lower[i]:.4g}, "
                        f"{robot.upper[i]:.4g}]")
    return None


def _norm_distance(robot: Robot, q: np.ndarray, mid: np.ndarray) -> float:
    """RMS distance from the middle of the ranges, per joint in units of its half range (angles of unbounded
    joints in units of pi)."""
    d = robot.difference(mid, q)
    half = np.full(robot.nv, math.pi)
    for j in range(1, robot.model.njoints):
        jm = robot.model.joints[j]
        if jm.nq == 1 and robot.bounded[jm.idx_q]:
            half[jm.idx_v] = 0.5 * (robot.upper[jm.idx_q] - robot.lower[jm.idx_q])
    return float(np.sqrt(np.mean((d / half) ** 2)))


def _sample(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    """A q drawn uniformly inside the limits shrunk by LIMIT_MARGIN of each range; unbounded angles in [-pi, pi)."""
    q = np.empty(robot.nq)
    for j in range(1, robot.model.njoints):
        jm = robot.model.joints[j]
        i = jm.idx_q
        if jm.nq == 2:  # continuous: (cos, sin)
            a = rng.uniform(-math.pi, math.pi)
            q[i:i + 2] = (math.cos(a), math.sin(a))
        elif robot.bounded[i]:
            m = LIMIT_MARGIN * (robot.upper[i] - robot.lower[i])
            q[i] = rng.uniform(robot.lower[i] + m, robot.upper[i] - m)
        else:
            q[i] = rng.uniform(-math.pi, math.pi)
    return q


def automatic_pose(robot: Robot, limit: float) -> StartPose:
    """Steps 3 and 4 of the rule (the module docstring): the middle of the ranges when it passes, else the best
    of SAMPLES seeded samples."""
    mid = robot.middle()
    c_mid = robot.conditioning(mid)
    if c_mid <= limit:
        return StartPose(mid, "middle", c_mid, limit, True,
                         f"the middle of the joint ranges, conditioning {c_mid:.3g} <= {limit:g}")
    rng = np.random.default_rng(SEED)
    qs = [_sample(robot, rng) for _ in range(SAMPLES)]
    conds = np.array([robot.conditioning(q) for q in qs])
    best = float(np.min(conds))
    tied = [i for i in range(SAMPLES) if conds[i] <= best * (1.0 + TIE_FRACTION)]
    i = min(tied, key=lambda k: (_norm_distance(robot, qs[k], mid), k))
    c = float(conds[i])
    ok = c <= limit
    why = (f"the middle of the joint ranges has conditioning {c_mid:.3g} > {limit:g}; chose sample {i} of {SAMPLES} "
           f"(seed {SEED}, {int(100 * LIMIT_MARGIN)} % inside each range), conditioning {c:.3g}")
    if not ok:
        why += f", which also fails the rule (> {limit:g}): no sample passes, the controller will slow down there"
    return StartPose(qs[i], f"sample {i}/{SAMPLES}", c, limit, ok, why)


def start_pose(robot: Robot, preset: Preset | None = None, cond_slowdown: float = 30.0, q0=None) -> StartPose:
    """The start configuration of `robot` by the rule of the module docstring (q0: robot.q0 of the config, or
    None/empty). Its reason starts with the preset's name (or the URDF's robot name)."""
    limit = cond_limit(cond_slowdown)
    label = preset.name if preset else (robot.model.name or "robot")
    if q0 is not None and len(q0):
        q = robot.clamp(robot.check_q(np.asarray(q0, float)))
        c = robot.conditioning(q)
        ok = c <= limit
        return StartPose(q, "robot.q0", c, limit, ok, f"{label}: robot.q0 of the config, conditioning {c:.3g}"
                         + ("" if ok else f" > {limit:g} (fails the start pose rule: the controller slows down "
                                          "near singular poses)"))
    rejected = []
    named = []
    if preset is not None and preset.home_state:
        named.append((f"srdf:{preset.home_state}", f"SRDF state {preset.home_state!r}",
                      lambda: srdf_state(robot, preset.srdf_path(), preset.home_state)))
    if preset is not None and preset.home_q is not None:
        named.append(("preset", "the preset's home pose", lambda: q_from_angles(robot, preset.home_q)))
    for source, what, make in named:
        q = make()
        c = robot.conditioning(q)
        bad = _limit_violation(robot, q)
        if bad is None and c <= limit:
            pre = "".join(f"{r}; chose " for r in rejected)
            return StartPose(q, source, c, limit, True, f"{label}: {pre}{what}, conditioning {c:.3g} <= {limit:g}")
        rejected.append(f"{what} " + (f"is outside the joint limits ({bad})" if bad else
                                      f"has conditioning {c:.3g} > {limit:g}"))
    auto = automatic_pose(robot, limit)
    reason = "; ".join([*rejected, ("chose " if rejected and auto.source == "middle" else "") + auto.reason])
    return StartPose(auto.q, auto.source, auto.conditioning, limit, auto.passes, f"{label}: {reason}")


# ---------------------------------------------------------------------------- the table of `teleop robots`
def describe(name: str, cond_slowdown: float = 30.0) -> dict:
    """One preset for `teleop robots`: name, files, DoF, ee frame, home pose and its conditioning, demo size.
    A preset whose package is missing is listed with available False and the error."""
    p = PRESETS[name]
    d = {"name": p.name, "description": p.description, "package": p.package, "urdf": p.urdf, "ee": p.ee,
         "freeze": list(p.freeze), "srdf": p.srdf, "home_state": p.home_state,
         "demo_amplitude_m": p.demo_amplitude_m}
    try:
        path = p.urdf_path()
        robot = Robot.from_urdf(path, p.ee, freeze=p.freeze)
        home = start_pose(robot, p, cond_slowdown)
    except RobotModelError as exc:
        return d | {"available": False, "error": str(exc)}
    version = None if p.package == "teleop" else importlib.metadata.version(p.package)
    return d | {"available": True, "path": str(path), "version": version, "nq": robot.nq, "dof": robot.nv,
                "joints": robot.joint_names, "length_scale_m": robot.length_scale,
                "home": home.as_dict() | {"angles": [float(a) for a in angles_from_q(robot, home.q)]}}


def table(cond_slowdown: float = 30.0) -> list[dict]:
    return [describe(n, cond_slowdown) for n in PRESETS]


def format_table(rows: list[dict]) -> str:
    lines = [f"{'name':<8} {'DoF':>3} {'ee frame':<22} {'home (conditioning)':<28} {'demo m':>6}  files"]
    for r in rows:
        if not r["available"]:
            lines.append(f"{r['name']:<8} {'-':>3} {r['ee']:<22} {'-':<28} {r['demo_amplitude_m']:>6g}  "
                         f"NOT AVAILABLE: {r['error']}")
            continue
        h = r["home"]
        home = f"{h['source']} ({'inf' if h['conditioning'] is None else format(h['conditioning'], '.3g')})"
        where = r["package"] + (f" {r['version']}" if r.get("version") else "") + f": {r['urdf']}"
        lines.append(f"{r['name']:<8} {r['dof']:>3} {r['ee']:<22} {home:<28} {r['demo_amplitude_m']:>6g}  {where}")
        lines.append(f"{'':<8}     joints = [{', '.join(f'{x:.3f}' for x in h['angles'])}]")
        lines.append(f"{'':<8}     {h['reason']}")
    lines.append(f"start pose rule: SRDF state, else the middle of the ranges, else the best of {SAMPLES} seeded "
                 f"samples; a pose passes at conditioning <= {COND_MARGIN:g} x safety.cond_slowdown")
    return "\n".join(lines)
