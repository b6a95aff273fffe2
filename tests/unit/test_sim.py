"""SimulatedArm: exact following when feasible, velocity/acceleration/position limits, first-order lag,
continuous joints (nq != nv), determinism. Uses the `arm7` fixture of conftest.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleop.errors import InputError
from teleop.robot import Robot
from teleop.sim import SimulatedArm

DT = 1e-3

# A continuous joint (Pinocchio: 2 coordinates cos/sin, 1 velocity) then a bounded revolute joint.
WHEEL_URDF = """<?xml version="1.0"?>
<robot name="wheel2">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="ee"/>
  <joint name="spin" type="continuous">
    <parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit velocity="{v}" effort="1" acceleration="{a}"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.5" upper="1.5" velocity="{v}" effort="1" acceleration="{a}"/>
  </joint>
  <joint name="tip" type="fixed"><parent link="l2"/><child link="ee"/><origin xyz="0.4 0 0"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def wheel() -> Robot:
    return Robot.from_urdf_string(WHEEL_URDF.format(v=2.0, a=10.0), "ee")


def angle_of(q: np.ndarray) -> float:
    """The continuous joint's angle from its (cos, sin) coordinates."""
    return math.atan2(q[1], q[0])


def check_limits(robot: Robot, qs, vs):
    qs, vs = np.asarray(qs), np.asarray(vs)
    assert all(robot.within_limits(q, tol=0.0) for q in qs)
    assert np.all(np.abs(vs) <= robot.velocity_limit * (1 + 1e-12))
    dv = np.abs(np.diff(np.vstack([np.zeros(robot.nv), vs]), axis=0))
    assert np.all(dv <= robot.acceleration_limit * DT * (1 + 1e-9) + 1e-15)


def test_reachable_command_is_followed_exactly_in_one_step(arm7):
    q0 = arm7.middle()
    arm = SimulatedArm(arm7, q0, DT)
    dq = 0.5 * arm7.acceleration_limit * DT * DT * np.array([1, -1, 1, -1, 1, -1, 1])  # within a_max from rest
    q1 = arm.step(q0 + dq)
    assert np.allclose(q1, q0 + dq, atol=1e-15, rtol=0)
    assert np.allclose(arm.v, dq / DT, rtol=1e-9)
    # a moving command within the limits (ramped up, then cruising) is followed exactly every step
    arm.reset(q0)
    v_target = 0.5 * arm7.velocity_limit
    ramp = 0.5 * arm7.acceleration_limit
    cmd, v = q0.copy(), np.zeros(7)
    for k in range(1000):
        v = np.minimum(v + ramp * DT, v_target)
        cmd = cmd + v * DT
        q = arm.step(cmd)
        assert np.allclose(q, cmd, atol=1e-12, rtol=0), k
    assert np.allclose(arm.v, v_target)


def test_far_command_is_approached_within_velocity_and_acceleration_limits(arm7):
    q0 = arm7.middle()
    arm = SimulatedArm(arm7, q0, DT)
    cmd = q0 + np.array([1.5, -0.8, 0.3, 0.0, -1.0, 0.6, 0.2])
    qs, vs = [], []
    for _ in range(4000):
        qs.append(arm.step(cmd))
        vs.append(arm.v)
    check_limits(arm7, qs, vs)
    vs = np.array(vs)
    assert np.isclose(np.abs(vs[:, 0]).max(), arm7.velocity_limit[0])  # cruises at v_max
    e = np.array(qs) - cmd
    assert np.all(np.abs(e).max(axis=0) <= np.abs(cmd - q0) + 1e-12)
    overshoot = np.max(np.sign(cmd - q0) * e)  # past the command, in its direction
    assert overshoot <= 1e-12
    assert np.abs(qs[-1] - cmd).max() < 1e-12 and np.abs(vs[-1]).max() < 1e-9  # arrived and stopped


@pytest.mark.parametrize("name", ["arm7", "wheel"])
def test_limits_never_exceeded_over_random_commands(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(11)
    arm = SimulatedArm(robot, robot.middle(), DT)
    qs, vs = [], []
    cmd = robot.random_q(rng)
    for k in range(3000):
        if k % 150 == 0:  # jump somewhere, sometimes beyond the position limits
            cmd = robot.random_q(rng)
            bounded = np.isfinite(robot.lower)
            cmd[bounded] += rng.normal(0, 0.5, bounded.sum())
        elif k % 3 == 0:
            cmd = robot.integrate(cmd, rng.normal(0, 0.02, robot.nv))
        qs.append(arm.step(cmd))
        vs.append(arm.v)
    check_limits(robot, qs, vs)


def test_position_limit_is_approached_without_crossing_or_jerk(arm7):
    q0 = arm7.middle()
    q0[0] = arm7.upper[0] - 0.3
    arm = SimulatedArm(arm7, q0, DT)
    v0 = np.zeros(7)
    v0[0] = arm7.velocity_limit[0]
    arm.reset(q0, v0)  # already moving fast toward the limit
    cmd = q0.copy()
    qs, vs = [], []
    for k in range(1500):
        cmd = cmd + v0 * DT  # the command runs on past the limit
        qs.append(arm.step(cmd))
        vs.append(arm.v)
    qs, vs = np.array(qs), np.array(vs)
    assert np.all(qs[:, 0] <= arm7.upper[0])
    assert np.all(np.abs(np.diff(vs[:, 0])) <= arm7.acceleration_limit[0] * DT * (1 + 1e-9))
    assert math.isclose(qs[-1, 0], arm7.upper[0], abs_tol=1e-6) and abs(vs[-1, 0]) < 1e-6


def test_lag_is_first_order():
    robot = Robot.from_urdf_string(WHEEL_URDF.format(v=100.0, a=1e6), "ee")  # limits out of the way
    tau = 0.02
    q0 = np.array([1.0, 0.0, 0.0])
    arm = SimulatedArm(robot, q0, DT, lag_tau_s=tau)
    cmd = np.array([1.0, 0.0, 0.1])  # a 0.1 rad step of the elbow
    frac = []
    for _ in range(100):
        frac.append(arm.step(cmd)[2] / 0.1)
    frac = np.array(frac)
    n = round(tau / DT)
    assert math.isclose(frac[n - 1], 1 - math.exp(-1), abs_tol=1e-9)  # 63.2 % after tau
    assert math.isclose(frac[2 * n - 1], 1 - math.exp(-2), abs_tol=1e-9)
    assert np.all(np.diff(frac) > 0) and frac.max() < 1  # monotone, no overshoot
    assert math.isclose(arm.v[1], 0.1 * math.exp(-99 * DT / tau) * (-math.expm1(-DT / tau)) / DT, rel_tol=1e-6)


def test_continuous_joint_integrates_on_the_circle(wheel):
    assert (wheel.nq, wheel.nv) == (3, 2)
    a0, a1 = 3.0, -3.0  # the short way is +0.283 rad, through pi
    arm = SimulatedArm(wheel, np.array([math.cos(a0), math.sin(a0), 0.0]), DT)
    cmd = np.array([math.cos(a1), math.sin(a1), 0.0])
    angles, vs = [], []
    for _ in range(1000):
        q = arm.step(cmd)
        assert math.isclose(q[0] ** 2 + q[1] ** 2, 1.0, abs_tol=1e-12)
        angles.append(angle_of(q))
        vs.append(arm.v)
    unwrapped = np.unwrap(angles)
    assert np.all(np.diff(unwrapped) >= -1e-12)  # always forward, the short way
    assert math.isclose(unwrapped[-1], a0 + (2 * math.pi - 6.0), abs_tol=1e-9)
    assert np.allclose(arm.q, cmd, atol=1e-12)
    check_limits(wheel, [arm.q], vs)
    # a constant spin beyond 2 pi keeps integrating with v within the limit
    arm.reset(np.array([1.0, 0.0, 0.0]))
    total = 0.0
    for k in range(6000):
        total += 1.5 * DT
        arm.step(np.array([math.cos(total), math.sin(total), 0.0]))
    assert math.isclose(np.unwrap([0.0, angle_of(arm.q)])[-1] % (2 * math.pi), total % (2 * math.pi), abs_tol=1e-6)
    assert math.isclose(arm.v[0], 1.5, rel_tol=1e-9)


def test_state_reset_validation_and_determinism(arm7):
    q0 = arm7.middle()
    arm = SimulatedArm(arm7, q0, DT)
    assert np.array_equal(arm.q, q0) and np.array_equal(arm.v, np.zeros(7))
    q = arm.step(q0 + 0.1)
    with pytest.raises(ValueError):
        q[0] = 1.0  # measured q is read-only: the arm's state cannot be changed behind its back
    v = arm.v
    v[0] = 123.0
    assert arm.v[0] != 123.0
    with pytest.raises(InputError):
        arm.step(np.zeros(3))
    with pytest.raises(InputError):
        arm.step(np.full(7, np.nan))
    with pytest.raises(InputError):
        SimulatedArm(arm7, q0, 0.0)
    with pytest.raises(InputError):
        SimulatedArm(arm7, q0, DT, lag_tau_s=-1.0)
    far = arm7.upper + 1.0
    arm.reset(far)
    assert arm7.within_limits(arm.q) and np.array_equal(arm.v, np.zeros(7))
    rng = np.random.default_rng(5)
    cmds = [arm7.random_q(rng) for _ in range(300)]
    runs = []
    for _ in range(2):
        arm = SimulatedArm(arm7, q0, DT, lag_tau_s=0.01)
        runs.append(b"".join(arm.step(c).tobytes() + arm.v.tobytes() for c in cmds))
    assert runs[0] == runs[1]
