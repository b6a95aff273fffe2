"""Robot loading and kinematics: the lecture's closed forms on planar2, Jacobians against finite
differences on arm7 and real arms, messy URDFs, and clear errors on bad input."""

import math

import numpy as np
import pinocchio as pin
import pytest

from teleop.errors import InputError, RobotModelError
from teleop.ik.tasks import TASKS, make_task
from teleop.robot import Robot

L1, L2 = 1.0, 0.7
MESSY = "tests/urdf/messy.urdf"


def test_planar2_fk_and_jacobian_match_the_lecture(planar2):
    rng = np.random.default_rng(0)
    task = make_task("planar")
    for _ in range(200):
        q = planar2.random_q(rng)
        c1, s1 = math.cos(q[0]), math.sin(q[0])
        c12, s12 = math.cos(q[0] + q[1]), math.sin(q[0] + q[1])
        p = planar2.fk(q).translation
        assert p[0] == pytest.approx(L1 * c1 + L2 * c12, abs=1e-12)
        assert p[1] == pytest.approx(L1 * s1 + L2 * s12, abs=1e-12)
        assert p[2] == pytest.approx(0.0, abs=1e-12)
        J_lecture = np.array([[-L1 * s1 - L2 * s12, -L2 * s12], [L1 * c1 + L2 * c12, L2 * c12]])
        _, J = task.error_jacobian(planar2, q, np.zeros(2))
        assert J.shape == (2, 2)
        assert np.allclose(J, J_lecture, atol=1e-12)


def _fd_frame_jacobian(robot, q, h=1e-6):
    J = np.zeros((6, robot.nv))
    for i in range(robot.nv):
        d = np.zeros(robot.nv)
        d[i] = h
        Tm, Tp = robot.fk(robot.integrate(q, -d)), robot.fk(robot.integrate(q, d))
        J[:, i] = pin.log6(Tm.actInv(Tp)).vector / (2 * h)   # LOCAL frame of the end-effector
    return J


@pytest.mark.parametrize("name", ["arm7", "panda", "ur5", "messy"])
def test_jacobian_against_finite_differences(name, request):
    robot = Robot.from_urdf(MESSY, "tool") if name == "messy" else request.getfixturevalue(name)
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = robot.random_q(rng)
        assert np.allclose(robot.jacobian(q), _fd_frame_jacobian(robot, q), atol=1e-7)
        # world-aligned: linear rows are the origin's velocity in world axes
        R = robot.fk(q).rotation
        Jl = robot.jacobian(q)
        Jw = robot.jacobian(q, world_aligned=True)
        assert np.allclose(Jw[:3], R @ Jl[:3], atol=1e-12) and np.allclose(Jw[3:], R @ Jl[3:], atol=1e-12)


@pytest.mark.parametrize("name", ["arm7", "panda", "ur5"])
@pytest.mark.parametrize("task_name", ["pose", "position"])
def test_task_jacobian_against_finite_differences_of_the_error(name, task_name, request):
    """de/dq = -J for the task error e = t - K(q) (the lecture's J = J_K)."""
    robot = request.getfixturevalue(name)
    task = make_task(task_name)
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(10):
        q = robot.random_q(rng)
        T = robot.fk(robot.random_q(rng))
        tgt = task.target(T if task_name == "pose" else T.translation)
        _, J = task.error_jacobian(robot, q, tgt)
        Jfd = np.zeros_like(J)
        for i in range(robot.nv):
            d = np.zeros(robot.nv)
            d[i] = h
            ep, _ = task.error_jacobian(robot, robot.integrate(q, d), tgt)
            em, _ = task.error_jacobian(robot, robot.integrate(q, -d), tgt)
            Jfd[:, i] = -(ep - em) / (2 * h)
        assert np.allclose(J, Jfd, atol=1e-6)


@pytest.mark.parametrize("task_name", ["planar", "planar-pose"])
def test_planar_task_jacobians_against_finite_differences(planar2, task_name):
    task = make_task(task_name)
    rng = np.random.default_rng(3)
    tgt = task.target(np.array([0.5, 0.9, 0.3][: task.dim]))
    assert set(TASKS) >= {"pose", "position", "planar", "planar-pose"}
    for _ in range(20):
        q = planar2.random_q(rng)
        _, J = task.error_jacobian(planar2, q, tgt)
        assert J.shape == (task.dim, 2)
        Jfd = np.zeros_like(J)
        for i in range(2):
            d = np.zeros(2)
            d[i] = 1e-6
            ep, _ = task.error_jacobian(planar2, q + d, tgt)
            em, _ = task.error_jacobian(planar2, q - d, tgt)
            Jfd[:, i] = -(ep - em) / 2e-6
        assert np.allclose(J, Jfd, atol=1e-6)


def test_limits_read_from_the_urdf(arm7):
    assert arm7.nq == arm7.nv == 7
    assert arm7.lower[3] == pytest.approx(-3.0718) and arm7.upper[5] == pytest.approx(3.7525)
    assert arm7.velocity_limit[0] == pytest.approx(2.175) and arm7.velocity_limit[6] == pytest.approx(2.61)
    assert np.allclose(arm7.acceleration_limit, [15, 7.5, 10, 12.5, 15, 20, 20])
    rng = np.random.default_rng(0)
    assert all(arm7.within_limits(arm7.random_q(rng)) for _ in range(100))


def test_messy_urdf_continuous_same_name_unlimited_mimic_and_branches():
    r = Robot.from_urdf(MESSY, "tool")
    # finger joints (mimic and not on the ee's chain) and the camera branch are frozen
    assert r.joint_names == ["turntable", "shoulder", "wrist", "roll"]
    assert (r.nq, r.nv) == (5, 4)                       # the continuous turntable has cos, sin
    assert list(r.bounded) == [False, False, True, False, True]   # continuous and the limitless wrist
    rng = np.random.default_rng(0)
    q = r.random_q(rng)
    assert np.isclose(q[0] ** 2 + q[1] ** 2, 1.0)
    assert -math.pi <= q[3] <= math.pi                   # the limitless joint samples within +-pi
    q2 = r.integrate(q, np.full(4, 0.3))
    assert np.isclose(q2[0] ** 2 + q2[1] ** 2, 1.0)     # integrate keeps the unit circle
    assert np.allclose(r.difference(q, q2), 0.3)
    # "wrist" is both a link and a joint: the link is taken for the end-effector
    w = Robot.from_urdf(MESSY, "wrist")
    assert w.model.frames[w.ee_frame_id].type == pin.FrameType.BODY
    assert w.joint_names == ["turntable", "shoulder", "wrist"]


def test_bad_input_raises_clear_errors(arm7):
    with pytest.raises(RobotModelError, match="URDF not found"):
        Robot.from_urdf("no/such/robot.urdf", "ee")
    with pytest.raises(RobotModelError, match="unknown end-effector frame 'hand'"):
        Robot.from_urdf("configs/robots/arm7.urdf", "hand")
    with pytest.raises(RobotModelError, match="not valid URDF"):
        Robot.from_urdf_string("<robot", "ee")
    with pytest.raises(InputError, match=r"shape \(6,\)"):
        arm7.fk(np.zeros(6))
    with pytest.raises(InputError, match="non-finite"):
        arm7.jacobian(np.array([0, 0, 0, np.nan, 0, 0, 0.0]))
