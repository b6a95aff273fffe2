"""TRAC-IK reference (teleop/ik/tracik.py) with the real pytracik: reachable poses of arm7, the Panda and the
UR5 solved and verified with OUR forward kinematics and error measure; an unreachable pose ends "timeout",
not converged, without a crash. The URDF preparation is checked with Pinocchio alone (no pytracik needed).

pytracik comes with the extra "bench" (`make bench` installs it); `make test` installs only [dev], so the
solver tests skip there."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from teleop.errors import RobotModelError
from teleop.ik.tracik import TOL_POS, TOL_ROT, tracik_epsilon, tracik_limits, tracik_urdf
from teleop.pose import pose_errors
from teleop.robot import Robot

HAVE_PYTRACIK = importlib.util.find_spec("pytracik") is not None
needs_pytracik = pytest.mark.skipif(
    not HAVE_PYTRACIK, reason="pytracik is not installed (the extra 'bench': make bench installs it)")
ROOT = Path(__file__).resolve().parents[2]
ARM7 = ROOT / "configs" / "robots" / "arm7.urdf"
MESSY = Path(__file__).resolve().parents[1] / "urdf" / "messy.urdf"  # continuous, unbounded, name clash, mimic, branch
ROBOTS = ["arm7", "panda", "ur5"]
TIMEOUT = 0.5  # s: generous, so that a slow CI machine does not turn a hard pose into a failure


def _near(robot, rng, q, radius=0.3):
    return robot.clamp(robot.integrate(q, rng.uniform(-radius, radius, robot.nv)))


def _check_solution(robot, res, target):
    assert res.converged and res.status == "converged", res.status
    pe, re = pose_errors(robot.fk(res.q), target)  # our FK, our measure, independently of the result
    assert pe <= TOL_POS and re <= TOL_ROT
    assert (res.pos_err, res.rot_err) == (pe, re)
    assert robot.within_limits(res.q)
    assert res.iterations == 1 and res.time_s > 0 and res.method == "trac-ik"


# ---------------------------------------------------------------- the URDF TRAC-IK gets (no pytracik)
def _prepared_robot(robot):
    text, base, tip = tracik_urdf(robot)
    return Robot.from_urdf_string(text, tip), text, base, tip


def _angles_to_q(robot, prepared, q_prepared):
    """Our q for the prepared robot's q (there a continuous joint is revolute: one angle)."""
    q = np.empty(robot.nq)
    for j in range(1, robot.model.njoints):
        jm, i = robot.model.joints[j], prepared.model.joints[j].idx_q
        if jm.nq == 1:
            q[jm.idx_q] = q_prepared[i]
        else:
            q[jm.idx_q:jm.idx_q + 2] = (math.cos(q_prepared[i]), math.sin(q_prepared[i]))
    return q


@pytest.mark.parametrize("make", [
    lambda: Robot.from_urdf(ARM7, "ee"),
    lambda: Robot.from_urdf(ARM7, "ee", freeze=("joint4",)),  # frozen on the chain at -0.0698 rad
    lambda: Robot.from_urdf(MESSY, "tool"),
    lambda: Robot.from_urdf(MESSY, "wrist"),  # a link named like a joint
], ids=["arm7", "arm7-joint4-frozen", "messy-tool", "messy-wrist"])
def test_prepared_urdf_has_our_kinematics_and_explicit_limits(make):
    robot = make()
    prepared, text, base, tip = _prepared_robot(robot)
    assert prepared.joint_names == robot.joint_names  # the chain's movable joints are exactly ours
    root = pin.buildModelFromXML(text)
    assert list(root.names)[1:] == robot.joint_names  # frozen and off-chain joints are fixed now
    assert "<visual" not in text and "<collision" not in text and "<inertial" not in text and "<mimic" not in text
    lo, hi = tracik_limits(robot)
    assert np.array_equal(prepared.lower, lo) and np.array_equal(prepared.upper, hi)  # explicit, every joint
    assert prepared.bounded.all()
    rng = np.random.default_rng(3)
    for _ in range(20):
        qp = prepared.random_q(rng)
        q = _angles_to_q(robot, prepared, qp)
        assert np.allclose(prepared.fk(qp).homogeneous, robot.fk(q).homogeneous, atol=1e-12)


def test_prepared_urdf_of_a_messy_arm():
    robot = Robot.from_urdf(MESSY, "tool")
    _, text, base, tip = _prepared_robot(robot)
    assert (base, tip) == ("world", "tool")
    lo, hi = tracik_limits(robot)
    names = robot.joint_names
    assert (lo[names.index("turntable")], hi[names.index("turntable")]) == (-math.pi, math.pi)  # continuous
    assert (lo[names.index("wrist")], hi[names.index("wrist")]) == (-math.pi, math.pi)  # no lower/upper
    assert (lo[names.index("shoulder")], hi[names.index("shoulder")]) == (-2.0, 2.0)


def test_an_unbounded_prismatic_joint_is_refused():
    text = ('<robot name="p"><link name="a"/><link name="b"/><link name="c"/>'
            '<joint name="slide" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="1 0 0"/>'
            '<limit velocity="1" effort="1"/></joint>'
            '<joint name="turn" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 0 1"/>'
            '<limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>')
    with pytest.raises(RobotModelError, match="prismatic joint 'slide'"):
        tracik_limits(Robot.from_urdf_string(text, "c"))


def test_epsilon_bounds_our_norms():
    assert tracik_epsilon(1e-6, 1e-5) == pytest.approx(1e-6 / math.sqrt(3))
    assert math.sqrt(3) * tracik_epsilon() <= min(TOL_POS, TOL_ROT) * (1 + 1e-12)


# ---------------------------------------------------------------- real TRAC-IK
@needs_pytracik
@pytest.mark.parametrize("name", ROBOTS)
def test_reachable_poses_solved_and_verified_by_our_fk(name, request):
    from teleop.ik.tracik import TracIkReference

    robot = request.getfixturevalue(name)
    ref = TracIkReference(robot)
    rng = np.random.default_rng(11)
    for i in range(10):
        q_true = robot.random_q(rng)
        target = robot.fk(q_true)  # reachable; rotations are arbitrary, so x y z w vs w x y z would show
        q0 = robot.middle() if i % 2 == 0 else _near(robot, rng, q_true)
        _check_solution(robot, ref.solve(target, q0, timeout=TIMEOUT), target)


@needs_pytracik
@pytest.mark.parametrize("make", [
    lambda: Robot.from_urdf(MESSY, "tool"),  # a continuous joint (cos, sin) and an unbounded revolute
    lambda: Robot.from_urdf(ARM7, "ee", freeze=("joint4",)),
], ids=["messy", "arm7-joint4-frozen"])
def test_frozen_and_continuous_joints(make):
    from teleop.ik.tracik import TracIkReference

    robot = make()
    ref = TracIkReference(robot)  # its constructor cross-checks TRAC-IK's FK with ours
    rng = np.random.default_rng(12)
    for _ in range(10):
        q_true = robot.random_q(rng)
        target = robot.fk(q_true)
        res = ref.solve(target, _near(robot, rng, q_true, 0.1), timeout=TIMEOUT)
        _check_solution(robot, res, target)
        assert np.allclose(ref.from_chain(ref.to_chain(res.q)), res.q, atol=1e-15)


@needs_pytracik
def test_unreachable_pose_ends_in_timeout_not_a_crash(arm7):
    from teleop.ik.tracik import TracIkReference

    ref = TracIkReference(arm7)
    q0 = arm7.middle()
    far = pin.SE3(np.eye(3), np.array([5.0, 0.0, 0.0]))  # 5 m away: the arm reaches about 1 m
    res = ref.solve(far, q0, timeout=0.01)
    assert not res.converged and res.status == "timeout"
    assert np.array_equal(res.q, q0) and res.pos_err > 3.0
    assert res.time_s < 1.0
    # the solver still works afterwards
    target = arm7.fk(arm7.random_q(np.random.default_rng(13)))
    _check_solution(arm7, ref.solve(target, q0, timeout=TIMEOUT), target)


@needs_pytracik
def test_start_already_at_the_target_takes_no_call(arm7):
    from teleop.ik.tracik import TracIkReference

    q = arm7.random_q(np.random.default_rng(14))
    res = TracIkReference(arm7).solve(arm7.fk(q), q)
    assert res.converged and res.iterations == 0 and res.time_s == 0.0 and np.array_equal(res.q, q)


@needs_pytracik
def test_bench_tracik_reports_success_and_times(arm7):
    from teleop.ik.tracik import bench_tracik

    rng = np.random.default_rng(15)
    qs = [arm7.random_q(rng) for _ in range(5)]
    far = pin.SE3(np.eye(3), np.array([5.0, 0.0, 0.0]))
    d = bench_tracik(arm7, [arm7.fk(q) for q in qs] + [far], [arm7.middle()] * 6, timeout=TIMEOUT)
    assert d["n"] == 6 and d["converged"] == 5 and d["success_rate"] == pytest.approx(5 / 6)
    assert d["status"] == {"converged": 5, "timeout": 1}
    assert 0 < d["time_s"]["median"] <= d["time_s"]["p99"] <= d["time_s"]["max"]
    assert d["epsilon"] == tracik_epsilon() and d["version"] == "0.0.3"


@needs_pytracik
def test_bench_ik_adds_trac_ik_beside_placo_and_the_kernel(arm7):
    from teleop import bench

    d = bench.bench_ik(arm7, n=5, methods=["dls", "placo", "trac-ik"], start="near", progress=False,
                       paths=("numpy",))
    assert list(d["methods"]) == ["dls (numpy)", "placo", "trac-ik"]
    assert d["tracik_timeout_s"] == pytest.approx(0.005)
    for r in d["methods"].values():
        assert r["median_time_vs_tracik"] is not None and r["converged"] <= 5
    assert d["methods"]["trac-ik"]["median_time_vs_tracik"] == 1.0
    assert "vs trac-ik" in bench.format_ik_table(d)
