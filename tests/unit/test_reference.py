"""placo's KinematicsSolver behind our interfaces (real placo, no mocks): the joint mapping, the offline
solve judged with our measure, and the per-tick step with its velocity and joint limits."""

from pathlib import Path

import numpy as np
import pytest

from teleop.errors import InputError
from teleop.ik.reference import PlacoReference, placo_urdf
from teleop.pose import pose_errors
from teleop.robot import Robot

MESSY = Path(__file__).resolve().parents[1] / "urdf" / "messy.urdf"  # continuous, unbounded, name clash, mimic


def _near(robot, rng, q, radius=0.3):
    return robot.clamp(robot.integrate(q, rng.uniform(-radius, radius, robot.nv)))


@pytest.mark.parametrize("name", ["arm7", "panda", "ur5"])
def test_mapping_placo_frame_equals_our_fk(name, request):
    robot = request.getfixturevalue(name)
    ref = PlacoReference(robot)
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = robot.random_q(rng)
        ref.set_q(q)
        assert np.allclose(ref.wrapper.get_T_world_frame(robot.ee_frame), robot.fk(q).homogeneous,
                           atol=1e-12)
        assert np.array_equal(ref.get_q(), q)
        assert np.array_equal(ref.from_placo(ref.to_placo(q)), q)


@pytest.mark.parametrize("ee", ["tool", "wrist"])
def test_mapping_on_a_messy_urdf(ee):
    robot = Robot.from_urdf(MESSY, ee)
    ref = PlacoReference(robot, task="position")
    assert set(ref.frozen) >= {"camera_pan", "finger_a_joint", "finger_b_joint"}
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = robot.random_q(rng)
        ref.set_q(q)
        assert np.allclose(ref.wrapper.get_T_world_frame(ee), robot.fk(q).homogeneous, atol=1e-12)


def test_placo_urdf_renames_a_joint_named_like_a_link():
    text = ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
            '<joint name="b" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>'
            '<limit lower="-1" upper="1" velocity="1" effort="1"/></joint>'
            '<joint name="j2" type="prismatic"><parent link="b"/><child link="c"/><axis xyz="1 0 0"/>'
            '<limit lower="0" upper="1" velocity="1" effort="1"/><mimic joint="b"/></joint></robot>')
    out, rename = placo_urdf(text)
    assert rename == {"b": "b__joint"}
    assert 'name="b__joint"' in out and 'joint="b__joint"' in out and 'link name="b"' in out


def test_solve_reaches_arm7_targets_to_our_tolerances(arm7):
    ref = PlacoReference(arm7)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q_true = arm7.random_q(rng)
        target = arm7.fk(q_true)
        res = ref.solve(target, _near(arm7, rng, q_true), tol_pos=1e-6, tol_rot=1e-5)
        assert res.converged and res.status == "converged" and res.method == "placo"
        assert 0 < res.iterations <= 100
        pe, re = pose_errors(arm7.fk(res.q), target)  # the result, judged by our fk
        assert (pe, re) == (res.pos_err, res.rot_err)
        assert pe <= 1e-6 and re <= 1e-5
        assert arm7.within_limits(res.q, tol=1e-9)


def test_solve_counts_iterations_like_ours(arm7):
    ref = PlacoReference(arm7)
    q = arm7.middle()
    res = ref.solve(arm7.fk(q), q)
    assert res.converged and res.iterations == 0
    res = ref.solve(arm7.fk(arm7.random_q(np.random.default_rng(3))), q, max_iters=1)
    assert res.iterations <= 1


def test_solve_position_task(arm7, planar2):
    for robot in (arm7, planar2):
        ref = PlacoReference(robot, task="position")
        rng = np.random.default_rng(4)
        for _ in range(10):
            q_true = robot.random_q(rng)
            p = robot.fk(q_true).translation
            res = ref.solve(p, _near(robot, rng, q_true))
            assert res.converged and res.rot_err == 0.0
            assert np.linalg.norm(robot.fk(res.q).translation - p) <= 1e-6


def test_panda_with_its_fingers(panda):
    assert panda.nq == 7  # ours froze the fingers
    ref = PlacoReference(panda, dt=0.01)
    assert sorted(ref.frozen) == ["panda_finger_joint1", "panda_finger_joint2"]
    fingers = [ref.wrapper.get_joint_offset(n) for n in ref.frozen]
    rng = np.random.default_rng(5)
    for _ in range(10):
        q_true = panda.random_q(rng)
        res = ref.solve(panda.fk(q_true), _near(panda, rng, q_true))
        assert res.converged
        pe, re = pose_errors(panda.fk(res.q), panda.fk(q_true))
        assert pe <= 1e-6 and re <= 1e-5
        assert np.all(ref.wrapper.state.q[fingers] == 0.0)  # held at neutral, as in ours
    q = panda.middle()
    for _ in range(50):
        q = ref.step(q, panda.fk(q_true))
    assert np.all(ref.wrapper.state.q[fingers] == 0.0)


@pytest.mark.parametrize("name", ["arm7", "panda", "ur5"])
def test_step_moves_toward_target_within_velocity_and_joint_limits(name, request):
    robot = request.getfixturevalue(name)
    dt = 0.01
    ref = PlacoReference(robot, dt=dt)
    rng = np.random.default_rng(6)
    vmax = robot.velocity_limit * dt
    for _ in range(3):
        q_goal = _near(robot, rng, robot.middle(), radius=0.8)
        target = robot.fk(q_goal)
        q = robot.middle()
        err0 = sum(pose_errors(robot.fk(q), target))
        saturated = False
        for _ in range(300):
            q_next = ref.step(q, target)
            dq = np.abs(robot.difference(q, q_next))
            assert np.all(dq <= vmax + 1e-9)
            saturated |= bool(np.any(dq >= vmax - 1e-9))
            assert robot.within_limits(q_next, tol=1e-9)
            q = q_next
        assert saturated  # a 0.8 rad move in 10 ms ticks: the velocity limit was active
        pe, re = pose_errors(robot.fk(q), target)
        assert pe + re < 1e-3 * err0 and pe < 1e-5 and re < 1e-4


TWO_LINK = """<robot name="two"><link name="base"/><link name="l1"/><link name="l2"/><link name="ee"/>
<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
 <limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="1 0 0"/><axis xyz="0 0 1"/>
 <limit lower="-2" upper="2" velocity="2" effort="1"/></joint>
<joint name="e" type="fixed"><parent link="l2"/><child link="ee"/><origin xyz="1 0 0"/></joint></robot>"""


def test_step_stops_at_a_joint_limit():
    robot = Robot.from_urdf_string(TWO_LINK, "ee")
    ref = PlacoReference(robot, task="position", dt=0.01)
    # |p| = 2 cos(q2 / 2): q2 = 2.5 is closer to the base than |q2| <= 2 can bring the end-effector.
    target = np.array([1.0 + np.cos(2.5), np.sin(2.5), 0.0])
    q = np.array([0.0, 1.0])
    for _ in range(300):
        q_next = ref.step(q, target)
        assert robot.within_limits(q_next, tol=1e-9)
        assert np.all(np.abs(q_next - q) <= 2 * 0.01 + 1e-9)
        q = q_next
    assert q[1] == pytest.approx(2.0, abs=1e-9)  # held at its upper limit, as close as it can get


def test_posture_pulls_the_null_space_toward_rest(arm7):
    rng = np.random.default_rng(8)
    q_rest = arm7.middle()
    q_true = _near(arm7, rng, q_rest, radius=0.6)
    p = arm7.fk(q_true).translation
    start = _near(arm7, rng, q_true, radius=0.6)
    plain = PlacoReference(arm7, task="position").solve(p, start)
    # A soft posture also pulls on the task (the fixed point has J^T e = -w d): a loose tolerance.
    post = PlacoReference(arm7, task="position", posture_weight=1e-4, q_rest=q_rest).solve(
        p, start, tol_pos=1e-3, max_iters=300)
    assert plain.converged and post.converged
    assert np.linalg.norm(post.q - q_rest) < 0.8 * np.linalg.norm(plain.q - q_rest)


def test_bad_arguments(arm7):
    with pytest.raises(InputError):
        PlacoReference(arm7, task="planar")
    with pytest.raises(InputError):
        PlacoReference(arm7).step(arm7.middle(), arm7.fk(arm7.middle()))  # no dt
    with pytest.raises(InputError):
        PlacoReference(arm7, dt=-1.0)


def test_bench_ik_compares_with_placo_on_the_same_poses(arm7):
    import json

    from teleop.bench import bench_ik, format_ik_table

    d = bench_ik(arm7, n=4, methods=["dls", "placo"], start="near", json=True, progress=False)
    json.dumps(d)  # plain data
    from teleop.ik import kernel
    lanes = {"dls", "dls (numpy)"} if kernel.available() else {"dls (numpy)"}
    assert set(d["methods"]) == lanes | {"placo"}
    assert d["methods"]["placo"]["median_time_vs_placo"] == 1.0
    for name in lanes:
        assert len(d["methods"][name]["samples"]["time_s"]) == 4
        assert d["methods"][name]["success_rate"] == 1.0  # warm starts, every pose reachable
    assert "placo" in format_ik_table(d) and d["machine"]["versions"]["placo"]
