"""MujocoArm (teleop/physics.py): real MuJoCo on real URDFs — arm7 of this repo, and the Panda, UR5, SO-101 and
Kinova (continuous joints) of example-robot-data as teleop.robots finds them. The model builds with its ee frame;
MuJoCo's joint order and kinematics are Pinocchio's (1e-9); a constant command is reached and held against
gravity; a ramp is followed with a measured lag; efforts stay within the effort limits; two runs are bit-identical;
a scripted push through the table_cube scene moves the cube without anything sinking into the table."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleop.errors import InputError
from teleop.ik.solve import solve
from teleop.robot import Robot
from teleop.robots import load_preset, start_pose

mujoco = pytest.importorskip("mujoco")  # the [physics] extra (make test installs it)
from teleop.physics import ARM_CONTYPE, EE_SITE, MujocoArm, mujoco_urdf, resolve_mesh  # noqa: E402

DT = 1e-3
ARMS = ("arm7", "panda", "ur5", "so101", "kinova")
PENETRATION_TOL_M = 1e-3  # MuJoCo's soft contacts let a resting 0.2 kg cube sink ~0.1 mm; a push a little more


@pytest.fixture(scope="module", params=ARMS)
def arm_robot(request):
    robot, preset = load_preset(request.param)
    return robot, start_pose(robot, preset).q


def effort_limits(robot: Robot) -> np.ndarray:
    """The URDF's <limit effort> per moving joint, read here independently of teleop.physics."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(robot.urdf_text)
    eff = {j.get("name"): float(j.find("limit").get("effort")) for j in root.findall("joint")
           if j.find("limit") is not None}
    return np.array([eff[n] for n in robot.joint_names])


def run(arm: MujocoArm, commands) -> np.ndarray:
    return np.array([arm.step(c) for c in commands])


# ---------------------------------------------------------------------------- the model
def test_builds_with_the_ee_site_the_static_links_and_the_urdf_effort_limits(arm_robot):
    robot, q0 = arm_robot
    arm = MujocoArm(robot, q0, DT)
    m = arm.model
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, EE_SITE) >= 0
    assert m.nu == robot.nv and m.opt.timestep == DT
    hinge_or_slide = [n for n in (m.joint(i).name for i in range(m.njnt))]
    assert hinge_or_slide == robot.joint_names  # the locked joints are not MuJoCo joints: held exactly
    np.testing.assert_array_equal(arm.effort_limit, effort_limits(robot))
    assert len(arm.model_hash) == 64 and arm.mujoco_version == mujoco.__version__


def test_static_links_are_kept_as_bodies(arm7):
    arm = MujocoArm(arm7, arm7.middle(), DT, substeps=4)
    names = {arm.model.body(i).name for i in range(arm.model.nbody)}
    assert {"flange", "ee", "link0"} <= names  # fused away by MuJoCo's default
    assert arm.model.opt.timestep == DT / 4


def test_joint_order_and_kinematics_match_pinocchio(arm_robot):
    robot, q0 = arm_robot
    arm = MujocoArm(robot, q0, DT)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = robot.random_q(rng)
        arm.reset(q)
        np.testing.assert_allclose(arm.q, q, atol=1e-12)
        p, R = arm.ee_pose()
        T = robot.fk(q)
        np.testing.assert_allclose(p, T.translation, atol=1e-9)
        np.testing.assert_allclose(R, T.rotation, atol=1e-9)


def test_every_link_is_where_pinocchio_puts_it(arm_robot):
    """Each MuJoCo body that is a URDF link (the locked ones too: the Panda's fingers, placed past fixed joints)
    at Pinocchio's pose of that link's frame."""
    robot, q0 = arm_robot
    arm = MujocoArm(robot, q0, DT, meshes=False)
    q = robot.random_q(np.random.default_rng(11))
    arm.reset(q)
    pin.framesForwardKinematics(robot.model, robot.data, q)
    checked = 0
    for b in range(1, arm.model.nbody):
        name = arm.model.body(b).name
        if not robot.model.existFrame(name, pin.FrameType.BODY):
            continue
        T = robot.data.oMf[robot.model.getFrameId(name, pin.FrameType.BODY)]
        np.testing.assert_allclose(arm.data.xpos[b], T.translation, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(arm.data.xmat[b].reshape(3, 3), T.rotation, atol=1e-9, err_msg=name)
        checked += 1
    assert checked >= robot.nv + 1


def test_a_frozen_joint_is_fixed_where_pinocchio_locked_it():
    from conftest import ROBOTS

    robot = Robot.from_urdf(ROBOTS / "arm7.urdf", "ee", freeze=("joint4",))  # locked at -0.0698 (0 is outside)
    assert robot.nv == 6 and abs(robot.q_ref_full[3] + 0.0698) < 1e-12
    arm = MujocoArm(robot, robot.middle(), DT)
    q = robot.random_q(np.random.default_rng(1))
    arm.reset(q)
    p, R = arm.ee_pose()
    np.testing.assert_allclose(p, robot.fk(q).translation, atol=1e-9)
    np.testing.assert_allclose(R, robot.fk(q).rotation, atol=1e-9)


def geom_types(arm: MujocoArm) -> list[int]:
    m = arm.model
    return [int(m.geom_type[i]) for i in range(m.ngeom)]


def test_collision_meshes_resolve_through_the_package_else_capsules():
    """The Panda's package://example-robot-data/... STL meshes are found through the installed package; Kinova's
    (.dae, which MuJoCo does not read) and meshes=False give capsules between the link frames. Either way the
    geometry adds no mass: the URDF's inertials are the dynamics."""
    MESH, CAPSULE = int(mujoco.mjtGeom.mjGEOM_MESH), int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    panda, preset = load_preset("panda")
    q0 = start_pose(panda, preset).q
    with_meshes, without = MujocoArm(panda, q0, DT), MujocoArm(panda, q0, DT, meshes=False)
    assert geom_types(with_meshes).count(MESH) >= 8 and CAPSULE not in geom_types(with_meshes)
    assert MESH not in geom_types(without) and geom_types(without).count(CAPSULE) >= 7
    np.testing.assert_array_equal(with_meshes.model.body_mass, without.model.body_mass)
    assert with_meshes.model_hash != without.model_hash
    kinova, preset = load_preset("kinova")
    arm = MujocoArm(kinova, start_pose(kinova, preset).q, DT)
    assert MESH not in geom_types(arm) and CAPSULE in geom_types(arm)
    urdf = panda.urdf_path
    assert resolve_mesh("package://example-robot-data/robots/panda_description/meshes/collision/link0.stl", urdf)
    assert resolve_mesh("package://no_such_package/link0.stl", urdf) is None
    assert resolve_mesh("package://example-robot-data/robots/panda_description/meshes/collision/link0.stl",
                        None) is None  # a URDF given as text: nothing to resolve against


def test_collision_geometry_of_a_link_without_an_inertial_adds_no_mass():
    text = """<robot name="tipped"><link name="base"/>
      <link name="arm"><inertial><mass value="2"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>
        </inertial></link>
      <link name="tip"><collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision></link>
      <joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 1 0"/>
        <limit lower="-1" upper="1" velocity="1" effort="10"/></joint>
      <joint name="t" type="fixed"><parent link="arm"/><child link="tip"/><origin xyz="0.5 0 0"/></joint></robot>"""
    robot = Robot.from_urdf_string(text, "tip")
    arm = MujocoArm(robot, robot.middle(), DT)
    assert arm.model.body_mass.sum() == 2.0
    assert int(mujoco.mjtGeom.mjGEOM_BOX) in geom_types(arm)  # the URDF's primitive kept


def test_a_moving_link_without_an_inertial_is_named():
    text = """<robot name="bare"><link name="base"/><link name="arm"/>
      <joint name="j" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
      <limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>"""
    robot = Robot.from_urdf_string(text, "arm")
    with pytest.raises(InputError, match=r"inertial.*\['arm'\]"):
        mujoco_urdf(robot)


# ---------------------------------------------------------------------------- the servo
def test_a_constant_command_is_reached_and_held_against_gravity(arm_robot):
    robot, q0 = arm_robot
    arm = MujocoArm(robot, q0, DT)
    q1 = robot.clamp(robot.integrate(q0, np.full(robot.nv, 0.1)))
    qs = run(arm, [q1] * 2000)
    err = np.array([np.abs(robot.difference(q, q1)).max() for q in qs[-500:]])
    assert err.max() < 1e-6, err.max()  # the last 0.5 s: on the command, held (gravity compensated)
    assert np.abs(arm.v).max() < 1e-5
    assert not any(w.number for w in arm.data.warning)


def test_without_gravity_compensation_the_arm_sags(arm7):
    q0 = arm7.middle()
    sag = []
    for comp in (True, False):
        arm = MujocoArm(arm7, q0, DT, gravity_comp=comp)
        q = run(arm, [q0] * 1000)[-1]
        sag.append(np.abs(arm7.difference(q, q0)).max())
    assert sag[0] < 1e-9 < 1e-5 < sag[1]  # with it the hold is exact; without, the PD's error is gravity / Kp


def ramp(robot: Robot, q0: np.ndarray, speed: float, n: int) -> list[np.ndarray]:
    return [robot.integrate(q0, np.full(robot.nv, speed * k * DT)) for k in range(1, n + 1)]


def test_a_ramp_is_followed_with_a_lag(arm7):
    """From rest, the command moves every joint at 0.3 rad/s: the arm trails it while it accelerates (the servo
    lag, measured as the least-squares time shift of q behind the command, > 0), then moves at the commanded
    speed (the velocity feed-forward)."""
    q0, speed = arm7.middle(), 0.3
    arm = MujocoArm(arm7, q0, DT)
    cmds = ramp(arm7, q0, speed, 1000)
    qs = run(arm, cmds)
    e = np.array([arm7.difference(q, c) for q, c in zip(qs, cmds)])  # command - measured, rad
    lag_s = float((e * speed).sum() / (speed * speed * e.size))
    peak_lag_s = float(e.max() / speed)
    assert 0.0 < lag_s < peak_lag_s < 2.0 / (2 * math.pi * 20.0), (lag_s, peak_lag_s)
    np.testing.assert_allclose(arm.v, speed, rtol=1e-3)


def test_a_command_built_on_the_measured_q_barely_moves_a_plain_pd(arm7):
    """Why the reference integrates from the previous command (module docstring): q_cmd = q_measured + v dt
    gives a PD without the velocity term an error of v dt, and the arm a few % of the speed."""
    q0, speed = arm7.middle(), 0.3
    arm = MujocoArm(arm7, q0, DT, velocity_feedforward=False)
    q = q0
    for _ in range(1000):
        q = arm.step(arm7.integrate(q, np.full(arm7.nv, speed * DT)))
    assert np.all(arm.v < 0.1 * speed)
    arm.reset(q0)
    run(arm, ramp(arm7, q0, speed, 1000))  # the same PD on the commanded trajectory
    np.testing.assert_allclose(arm.v, speed, rtol=1e-2)


def test_increment_commands_move_the_arm_at_the_commanded_speed(arm7):
    """command="increment" (what `--sim mujoco` uses: teleop's controller commands q_measured + v dt): the reference
    integrates the increments, so even a plain PD (no velocity term) reaches the commanded speed, where the same
    stream as "position" commands barely moves it (the test above); and a blocked arm does not wind the reference
    up beyond FOLLOWING_ERROR_S of travel."""
    from teleop.physics import FOLLOWING_ERROR_S

    q0, speed = arm7.middle(), 0.3
    arm = MujocoArm(arm7, q0, DT, velocity_feedforward=False, command="increment")
    q = q0
    for _ in range(1000):
        q = arm.step(arm7.integrate(q, np.full(arm7.nv, speed * DT)))
    np.testing.assert_allclose(arm.v, speed, rtol=2e-2)
    follow = arm7.velocity_limit * FOLLOWING_ERROR_S
    assert np.all(np.abs(arm._th_ref - arm.data.qpos[arm._qadr]) <= follow + 1e-12)
    weak = MujocoArm(arm7, q0, DT, kp=np.full(arm7.nv, 1e-3), kd=np.full(arm7.nv, 1e-3), command="increment")
    q = q0
    for _ in range(300):  # servos too weak to move: the increments pile up only to the following-error bound
        q = weak.step(arm7.integrate(q, np.full(arm7.nv, 1.0 * DT)))
    lead = weak._th_ref - weak.data.qpos[weak._qadr]
    assert np.all(lead <= follow + 1e-12) and np.any(lead > 0.9 * follow)
    with pytest.raises(InputError, match="command"):
        MujocoArm(arm7, q0, DT, command="velocity")


@pytest.mark.parametrize("name", ["panda", "so101"])
def test_efforts_never_exceed_the_effort_limits(name):
    robot, preset = load_preset(name)
    q0 = start_pose(robot, preset).q
    arm = MujocoArm(robot, q0, DT)
    limit = effort_limits(robot)
    rng = np.random.default_rng(3)
    peak = np.zeros(robot.nv)
    for _ in range(3):  # far steps: the PD asks for far more than the limits
        q1 = robot.random_q(rng)
        for _ in range(300):
            arm.step(q1)
            peak = np.maximum(peak, np.abs(arm.efforts))
    assert np.all(peak <= limit * (1 + 1e-12)), peak / limit
    assert np.any(peak >= limit * (1 - 1e-9))  # the limits were reached (saturation happened)


def test_continuous_joints_are_followed_across_pi():
    """Kinova's continuous joints (Pinocchio: cos, sin): a command turning one through +-pi is followed smoothly,
    the reference unwrapped (a 2 pi jump would saturate the joint)."""
    robot, preset = load_preset("kinova")
    q0 = start_pose(robot, preset).q
    j = next(j for j in range(1, robot.model.njoints) if robot.model.joints[j].nq == 2)
    iq, iv = robot.model.joints[j].idx_q, robot.model.joints[j].idx_v
    a0 = math.atan2(q0[iq + 1], q0[iq])
    turn = np.zeros(robot.nv)
    turn[iv] = math.pi - a0 - 0.2  # 0.2 rad short of pi
    q_start = robot.integrate(q0, turn)
    arm = MujocoArm(robot, q_start, DT)
    dq = np.zeros(robot.nv)
    dq[iv] = 0.4 * DT  # 0.4 rad/s for 1 s: through pi
    cmds, q = [], q_start
    for _ in range(1000):
        q = robot.integrate(q, dq)
        cmds.append(q)
    qs = run(arm, cmds)
    err = max(np.abs(robot.difference(m, c)).max() for m, c in zip(qs, cmds))
    assert err < 1e-2, err  # the start transient; a 2 pi jump in the reference would be 6.28
    assert np.abs(arm.efforts[iv]) < 0.5 * arm.effort_limit[iv]


# ---------------------------------------------------------------------------- determinism and the scene
def push_commands(robot: Robot, q_seed: np.ndarray, z: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """The tool pointing down at height z (m), swept along +x from 0.35 to 0.65 m at 0.1 m/s through the cube of
    table_cube (at x = 0.5, its top at z = 0.26): IK waypoints every cm, joint-space interpolation between them."""
    R_down = np.diag([1.0, -1.0, -1.0])
    qs, seed = [], q_seed
    for x in np.arange(0.35, 0.6501, 0.01):
        r = solve(robot, pin.SE3(R_down, np.array([x, 0.0, z])), q0=seed, restarts=5)
        assert r.converged, r
        qs.append(seed := r.q)
    cmds = [qa + (qb - qa) * (k / 100) for qa, qb in zip(qs, qs[1:]) for k in range(1, 101)]
    return qs[0], cmds + [qs[-1]] * 300


# arm7: capsules (its tool capsule's tip 3.3 cm under the ee); the Panda: its STL hulls (the fingers end at the TCP)
PUSHES = {"arm7": 0.25, "panda": 0.24}


@pytest.fixture(scope="module", params=sorted(PUSHES))
def push(request):
    robot, preset = load_preset(request.param)
    q_start, cmds = push_commands(robot, start_pose(robot, preset).q, PUSHES[request.param])
    return robot, q_start, cmds


def test_two_runs_are_bit_identical(push):
    robot, q_start, cmds = push
    runs = []
    for _ in range(2):
        arm = MujocoArm(robot, q_start, DT, scene="table_cube")
        qs = run(arm, cmds[:1500])
        runs.append((qs, arm.efforts, arm.object_poses()["cube"][0]))
    arm.reset(q_start)  # and a reset arm
    runs.append((run(arm, cmds[:1500]), arm.efforts, arm.object_poses()["cube"][0]))
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            assert np.array_equal(a, b)


def test_a_push_through_the_cube_moves_it_and_nothing_sinks_into_the_table(push):
    robot, q_start, cmds = push
    arm = MujocoArm(robot, q_start, DT, scene="table_cube")
    m, d = arm.model, arm.data
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "scene/table_top")
    p0 = arm.object_poses()["cube"][0]
    worst, arm_on_table = 0.0, 0
    for c in cmds:
        arm.step(c)
        for i in range(d.ncon):  # this step's contacts (found at its start)
            con = d.contact[i]
            if table in (con.geom1, con.geom2):
                worst = min(worst, con.dist)
                arm_on_table += m.geom_contype[con.geom2 if con.geom1 == table else con.geom1] == ARM_CONTYPE
    p1, quat = arm.object_poses()["cube"]
    assert not any(w.number for w in d.warning), [(i, w.number) for i, w in enumerate(d.warning)]  # MuJoCo's own
    assert p1[0] - p0[0] > 0.05, (p0, p1)  # pushed along +x
    assert -worst < PENETRATION_TOL_M, worst
    assert arm_on_table == 0  # the arm passes above the table (a wrongly placed link would hit it)
    assert p1[2] > 0.23 - PENETRATION_TOL_M  # still on the table top (z = 0.20 m, half size 0.03 m)
    assert abs(np.linalg.norm(quat) - 1.0) < 1e-9


def test_substeps_follow_the_same_commands(arm7):
    q0 = arm7.middle()
    cmds = ramp(arm7, q0, 0.3, 500) + [ramp(arm7, q0, 0.3, 500)[-1]] * 500
    ends = []
    for n in (1, 4):
        arm = MujocoArm(arm7, q0, DT, substeps=n)
        qs = run(arm, cmds)
        ends.append(qs)
        assert np.abs(arm7.difference(qs[-1], cmds[-1])).max() < 1e-6
    assert np.abs(ends[0] - ends[1]).max() < 1e-3  # the same servo, finer steps


def test_the_model_hash_names_the_model(arm7):
    q0 = arm7.middle()
    a, b = MujocoArm(arm7, q0, DT), MujocoArm(arm7, q0, DT)
    assert a.model_hash == b.model_hash
    assert MujocoArm(arm7, q0, DT, bandwidth_hz=10.0).model_hash != a.model_hash
    assert MujocoArm(arm7, q0, DT, scene="table_cube").model_hash != a.model_hash
    assert MujocoArm(arm7, q0, DT / 2).model_hash != a.model_hash


def test_bad_inputs_are_named(arm7):
    q0 = arm7.middle()
    arm = MujocoArm(arm7, q0, DT)
    with pytest.raises(InputError, match="non-finite"):
        arm.step(np.full(arm7.nq, np.nan))
    with pytest.raises(InputError, match="shape"):
        arm.step(q0[:-1])
    with pytest.raises(InputError, match="unknown scene 'no_such'.*table_cube"):
        MujocoArm(arm7, q0, DT, scene="no_such")
    with pytest.raises(InputError, match="substeps"):
        MujocoArm(arm7, q0, DT, substeps=0)
    with pytest.raises(InputError, match="kp"):
        MujocoArm(arm7, q0, DT, kp=np.ones(3))
    big = q0 * 0 + 1e200  # finite but huge: clamped into the limits, not refused
    assert arm7.within_limits(arm.step(big), tol=1e-2)
