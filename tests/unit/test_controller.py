"""Controller + shaping + simulated arm in simulated time (no wall clock, so no timing in the asserts):
tracking of a 60 Hz circle, limits on every tick under hostile targets, hold / halt / resume, the clutch."""

import math

import numpy as np
import pinocchio as pin
import pytest

from helpers import circle_source
from teleop.control.controller import HALT, HOLD, TRACK, Controller, ControllerParams, Status
from teleop.control.pipeline import Pipeline
from teleop.control.safety import ee_speed_excess
from teleop.pose import pose_errors, pq_from_se3
from teleop.sim import SimulatedArm
from teleop.target import Target

DT = 0.001


def _start(robot):
    q0 = robot.middle()
    if robot.model.name == "panda":
        q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    return q0


class Sim:
    """Source -> shaping -> controller -> arm, stepped in simulated time t = k dt."""

    def __init__(self, robot, method="dls", q0=None, **params):
        self.robot = robot
        self.q0 = _start(robot) if q0 is None else q0
        self.ctl = Controller(robot, ControllerParams(dt=DT, method=method, **params))
        self.pipe = Pipeline(self.ctl, SimulatedArm(robot, self.q0, DT))
        self.k = 0
        self.now = 0.0

    def clock(self):
        return self.now

    @property
    def q(self):
        return self.pipe.q

    @property
    def state(self):
        return self.pipe.state

    def step(self, target):
        t = self.k * DT
        self.now = t
        self.k += 1
        return self.pipe.step(target, t)


def _track_circle(robot, method, seconds=4.0):
    sim = Sim(robot, method)
    src = circle_source(robot, sim.q0, sim.clock)
    errs, statuses = [], []
    for k in range(int(seconds / DT)):
        sim.now = k * DT
        ref, _, status = sim.step(src.poll())
        statuses.append(status)
        if k * DT > 1.0:
            errs.append(pose_errors(robot.fk(sim.q), ref.T_world_ref))
    return np.array(errs), statuses


@pytest.mark.parametrize("method", ["pinv", "dls", "right-pinv"])
@pytest.mark.parametrize("robot_name", ["arm7", "panda"])
def test_circle_is_tracked_after_one_second(robot_name, method, request):
    robot = request.getfixturevalue(robot_name)
    errs, statuses = _track_circle(robot, method)
    assert errs[:, 0].max() <= 2e-3, f"position error {errs[:, 0].max() * 1e3:.3f} mm"
    assert errs[:, 1].max() <= 0.01, f"rotation error {errs[:, 1].max():.4f} rad"
    assert Status.HALTED not in statuses[1000:]


def _check_limits(robot, ctl, q_prev, q, v_prev, v):
    """Every limit on the final command v (q_prev: the measured q it was computed at, q: the next measured q).
    Returns 1 when the end-effector speed is over its limit on a tick where that is allowed (v_prev itself was
    over it at q_prev, and the excess shrank), else 0; any other excess fails."""
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(v))
    assert robot.within_limits(q, tol=1e-9)
    assert np.all(np.abs(v) <= ctl.v_max * (1 + 1e-9) + 1e-12)
    assert np.all(np.abs(v - v_prev) <= ctl.dv_max * (1 + 1e-9) + 1e-12)
    v_meas = robot.difference(q_prev, q) / DT
    assert np.all(np.abs(v_meas) <= ctl.v_max * (1 + 1e-6) + 1e-9)
    J = robot.fk_jacobian(q_prev)[1]  # the twist J(q) v at the tick's measured q
    lin, ang = ctl.p.max_ee_speed_mps, ctl.p.max_ee_angular_speed_radps
    ex, ex_prev = ee_speed_excess(J @ v, lin, ang), ee_speed_excess(J @ v_prev, lin, ang)
    if ex <= 1.0 + 1e-9:
        return 0
    assert ex_prev > 1.0 and ex < ex_prev, f"end-effector speed {ex:.6f} x the limit (previous command {ex_prev:.6f})"
    return 1


@pytest.mark.parametrize("kernel", ["off", "on"])
def test_limits_hold_on_every_tick_under_random_unreachable_and_singular_targets(arm7, kernel):
    """60 000 ticks: every 0.3 s a new target drawn from reachable, unreachable (up to 3 m away) and
    singular (arm stretched) poses, in random orientations, absolute mode. Every limit on every final command,
    the end-effector speed included (before the final pullback: 352 ticks over it, by up to 2.7 %)."""
    robot = arm7
    sim = Sim(robot, "dls", resume_distance_m=10.0, resume_angle_rad=10.0, kernel=kernel)
    assert sim.ctl.path == ("compiled" if kernel == "on" else "numpy")
    rng = np.random.default_rng(42)
    q_stretched = np.zeros(7)
    q_stretched[3] = -0.0698
    seq, target = 0, None
    q_prev, v_prev = sim.q, np.zeros(robot.nv)
    counts = np.zeros(len(Status), int)
    over = 0
    for k in range(60_000):
        t = k * DT
        if k % 300 == 0:
            kind = k // 300 % 3
            if kind == 0:
                T = robot.fk(robot.random_q(rng))
            elif kind == 1:
                d = rng.normal(size=3)
                T = pin.SE3(pin.exp3(rng.normal(size=3)), 3.0 * d / np.linalg.norm(d))
            else:
                T = robot.fk(robot.clamp(q_stretched + rng.normal(scale=0.01, size=7)))
            p, quat = pq_from_se3(T)
        if k % 17 == 0:  # ~60 Hz stream of the current target
            seq += 1
            target = Target("s", seq, t, t, "absolute", True, p, quat)
        else:
            target = None
        _, q_cmd, status = sim.step(target)
        counts[status] += 1
        v = sim.state.v
        assert robot.within_limits(q_cmd, tol=1e-9)
        over += _check_limits(robot, sim.ctl, q_prev, sim.q, v_prev, v)
        q_prev, v_prev = sim.q, v.copy()
    assert over == sim.state.ee_speed_over == 0  # v_prev over at the new q happens, but braking always sufficed
    # the hostile targets were really hostile: the safety layer acted
    assert counts[Status.VELOCITY_CLAMPED] + counts[Status.JOINT_LIMIT] > 1000
    assert counts[Status.SINGULAR_SLOWDOWN] + counts[Status.SINGULAR_HALT] > 0


@pytest.mark.parametrize("kernel", ["off", "on"])
def test_a_command_far_over_the_ee_speed_limit_brakes_at_the_acceleration_limit(arm7, kernel):
    """From a previous command far over the end-effector speed limit (set by hand: every joint at 95 % of its speed
    limit, signed to add up along x), the limit cannot be met in one tick: every tick brakes at the full acceleration limit,
    the excess shrinks each tick until it is met, each such tick counts in ee_speed_over, and after it every
    tick meets the limit."""
    robot = arm7
    sim = Sim(robot, "dls", kernel=kernel)
    p0, quat0 = pq_from_se3(robot.fk(sim.q0))
    J = robot.fk_jacobian(sim.q0)[1]
    v0 = 0.95 * sim.ctl.v_max * np.sign(J[0])
    lin, ang = sim.ctl.p.max_ee_speed_mps, sim.ctl.p.max_ee_angular_speed_radps
    assert ee_speed_excess(J @ v0, lin, ang) > 2.0
    sim.step(_target(1, 0.0, p0, quat0))
    assert sim.state.mode == TRACK
    sim.state.v[:] = v0  # the state's own array (the kernel's too)
    q_prev, v_prev = sim.q, sim.state.v.copy()
    over, shrinking = 0, True
    for k in range(1, 400):
        _, _, status = sim.step(_target(k + 1, k * DT, p0, quat0) if k % 17 == 0 else None)
        v = sim.state.v.copy()
        if _check_limits(robot, sim.ctl, q_prev, sim.q, v_prev, v):
            over += 1
            assert status >= Status.VELOCITY_CLAMPED
            # braked at the full acceleration limit: some joint changed by exactly its bound
            assert np.max(np.abs(v - v_prev) / sim.ctl.dv_max) == pytest.approx(1.0, rel=1e-9)
            shrinking = shrinking and over == k  # the over ticks come first, one run of them
        q_prev, v_prev = sim.q, v
    assert shrinking and 3 <= over == sim.state.ee_speed_over < 400


def _target(seq, t, p, quat, mode="absolute", engaged=True, session="s"):
    return Target(session, seq, t, t, mode, engaged, np.asarray(p, float), np.asarray(quat, float))


def test_hold_then_halt_then_resume_only_near_the_arm(arm7):
    sim = Sim(arm7, "dls")
    p0, quat0 = pq_from_se3(arm7.fk(sim.q0))
    seq = 0
    # starts halted; a far target is refused, a near one resumes tracking
    ref, _, status = sim.step(_target(seq := seq + 1, 0.0, p0 + [0.2, 0, 0], quat0))
    assert sim.state.mode == HALT and status == Status.REJECTED_INPUT
    for _ in range(50):
        sim.step(None)
    assert sim.state.mode == HALT
    sim.step(_target(seq := seq + 1, sim.k * DT, p0 + [0.005, 0, 0], quat0))
    assert sim.state.mode == TRACK
    # stream a slow line for 1 s, then stop sending
    for i in range(1000):
        tg = _target(seq := seq + 1, sim.k * DT, p0 + [0.005 + 0.05 * i / 1000, 0, 0], quat0) if i % 16 == 0 else None
        sim.step(tg)
    assert sim.state.mode == TRACK
    modes = []
    for _ in range(700):
        _, _, status = sim.step(None)
        modes.append((sim.state.mode, status))
    t_hold = next(i for i, (m, _) in enumerate(modes) if m == HOLD)
    t_halt = next(i for i, (m, _) in enumerate(modes) if m == HALT)
    assert 90 <= t_hold <= 120 and 480 <= t_halt <= 520       # hold_after 0.1 s, halt_after 0.5 s
    assert all(s == Status.STALE_HOLD for m, s in modes[t_hold:t_halt] if m == HOLD)
    # halted: decelerates to rest within the acceleration limit and stays
    for _ in range(500):
        sim.step(None)
    assert np.allclose(sim.state.v, 0.0) and sim.state.mode == HALT
    q_rest = sim.q.copy()
    # a fresh target far away does not resume; one at the end-effector does
    sim.step(_target(seq := seq + 1, sim.k * DT, p0 + [0.3, 0.2, 0], quat0))
    assert sim.state.mode == HALT and np.allclose(sim.q, q_rest)
    p_now, q_now = pq_from_se3(arm7.fk(sim.q))
    sim.step(_target(seq := seq + 1, sim.k * DT, p_now, q_now))
    assert sim.state.mode == TRACK


def test_deadman_release_holds(arm7):
    sim = Sim(arm7, "dls")
    p0, quat0 = pq_from_se3(arm7.fk(sim.q0))
    for i in range(200):
        sim.step(_target(i + 1, sim.k * DT, p0 + [0.0001 * i, 0, 0], quat0) if i % 16 == 0 else None)
    assert sim.state.mode == TRACK
    sim.step(_target(1000, sim.k * DT, p0 + [0.1, 0, 0], quat0, engaged=False))
    assert sim.state.mode == HOLD
    goal = sim.state.goal
    for _ in range(50):
        _, _, status = sim.step(None)
        assert status == Status.STALE_HOLD
    assert np.allclose(sim.state.goal.translation, goal.translation)   # the released target is not applied


def test_clutch_applies_operator_motion_since_engage_without_lurch(arm7):
    sim = Sim(arm7, "pinv")
    T_ee0 = arm7.fk(sim.q0)
    op0 = np.array([5.0, -3.0, 2.0])                 # the operator's device lives elsewhere
    quat_id = np.array([0.0, 0.0, 0.0, 1.0])
    seq = 0
    # engage: nothing moves even though the operator pose is metres from the arm
    for i in range(100):
        tg = _target(seq := seq + 1, sim.k * DT, op0, quat_id, mode="relative") if i % 16 == 0 else None
        sim.step(tg)
    assert sim.state.mode == TRACK
    assert np.abs(arm7.difference(sim.q0, sim.q)).max() < 1e-6
    # move the operator 3 cm along y: the arm follows by 3 cm along y
    for i in range(1500):
        d = min(i / 1000, 1.0) * 0.03
        tg = _target(seq := seq + 1, sim.k * DT, op0 + [0, d, 0], quat_id, mode="relative") if i % 16 == 0 else None
        sim.step(tg)
    dp = arm7.fk(sim.q).translation - T_ee0.translation
    assert np.allclose(dp, [0, 0.03, 0], atol=2e-4)
    # release, move the device back (ignored), re-engage: the arm stays where it is (no lurch)
    sim.step(_target(seq := seq + 1, sim.k * DT, op0 + [0, 0.03, 0], quat_id, mode="relative", engaged=False))
    for i in range(200):
        tg = _target(seq := seq + 1, sim.k * DT, op0, quat_id, mode="relative", engaged=False) if i % 16 == 0 else None
        sim.step(tg)
    q_before = sim.q.copy()
    for i in range(300):
        tg = _target(seq := seq + 1, sim.k * DT, op0, quat_id, mode="relative") if i % 16 == 0 else None
        sim.step(tg)
    assert sim.state.mode == TRACK
    p_b, p_a = arm7.fk(q_before).translation, arm7.fk(sim.q).translation
    assert np.linalg.norm(p_a - p_b) < 1e-3


def test_replay_from_the_same_inputs_is_bit_identical(arm7):
    def once():
        sim = Sim(arm7, "gd-bb")
        src = circle_source(arm7, sim.q0, sim.clock)
        out = []
        for k in range(1500):
            sim.now = k * DT
            _, q_cmd, status = sim.step(src.poll())
            out.append((q_cmd.tobytes(), int(status)))
        return out

    assert once() == once()


def test_other_methods_track_measured(arm7):
    """transpose, gd and gd-bb are measured, not held to the 2 mm goal: one partial step per tick of a
    first-order method lags a moving reference (see docs/METHODS.md, "In the loop")."""
    for method in ("transpose", "gd", "gd-bb"):
        errs, _ = _track_circle(arm7, method, seconds=2.0)
        assert np.all(np.isfinite(errs)) and errs[:, 0].max() < 0.05


@pytest.mark.parametrize("kernel", ["off", "on"])
def test_an_exactly_singular_start_can_be_left_and_a_stretch_halts_then_backs_out(ur5, kernel):
    """UR5 from all zeros (arm straight out: conditioning 4.5e16). Before the look-ahead rule the arm never moved
    (status singular-halt on every tick: the rule compared cond with the previous tick's, which never changes at a
    standstill). Now any motion from an exactly singular pose leads away: a reachable target is reached. Then the
    target is pushed 0.8 m out along the arm: the arm slows, then halts near cond_halt; the target retracts 10 cm
    with the arm's own orientation: the halt is left on the first retracted target and the measure falls."""
    robot = ur5
    assert robot.conditioning(np.zeros(6)) > 1e12
    sim = Sim(robot, "dls", q0=np.zeros(6), kernel=kernel, resume_distance_m=10.0, resume_angle_rad=10.0)
    q_goal = np.array([0.0, -0.6, 1.2, -0.6, 0.6, 0.0])  # conditioning 13.9
    T_goal = robot.fk(q_goal)
    seq, statuses = 0, []
    for k in range(4000):  # an operator's smooth 2 s move, from the singular pose to the goal
        p, quat = pq_from_se3(robot.fk(min(1.0, k / 2000) * q_goal))
        _, _, s = sim.step(_target(seq := seq + 1, sim.k * DT, p, quat) if k % 16 == 0 else None)
        statuses.append(s)
    err = pose_errors(robot.fk(sim.q), T_goal)
    assert err[0] <= 1e-3 and err[1] <= 1e-2, err
    # halted (a standstill at a singular pose) while the target is still at the arm, and on a few ticks of the
    # way out where the command would deepen the singularity; never for good
    n_halt = statuses.count(Status.SINGULAR_HALT)
    assert n_halt <= 200 and Status.SINGULAR_HALT not in statuses[-1000:], n_halt
    p0, quat0 = pq_from_se3(robot.fk(sim.q))
    out = p0 / np.linalg.norm(p0)
    push = []
    for i in range(3000):
        pt = p0 + min(1.0, i / 1500) * 0.8 * out
        push.append(sim.step(_target(seq := seq + 1, sim.k * DT, pt, quat0) if i % 16 == 0 else None)[2])
    slow, halt = push.index(Status.SINGULAR_SLOWDOWN), push.index(Status.SINGULAR_HALT)
    assert slow < halt and push[-500:] == [Status.SINGULAR_HALT] * 500
    cond_halted = robot.conditioning(sim.q)
    assert 90 <= cond_halted <= 1.1 * sim.ctl.p.cond_halt, cond_halted
    p_h, quat_h = pq_from_se3(robot.fk(sim.q))
    back = []
    for i in range(1000):
        pt = p_h - min(1.0, i / 500) * 0.1 * out
        back.append(sim.step(_target(seq := seq + 1, sim.k * DT, pt, quat_h) if i % 16 == 0 else None)[2])
    assert Status.SINGULAR_HALT not in back[16:], back[:40]
    assert robot.conditioning(sim.q) < 0.5 * cond_halted
