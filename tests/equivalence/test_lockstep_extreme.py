"""The numpy controller and the compiled one in lockstep on extreme but accepted targets (issue 15, point 5).

Before the position bound, a target at p = 1e160 m was accepted and the two paths parted: the numpy tick raised
LinAlgError in `_cond` (halted with a fault), the kernel went to singular-halt without one. Now such a target is
rejected at admission (`out-of-range`, tests/unit/test_stream_format.py); on everything admission accepts the two
paths must agree. Hypothesis writes operator streams: absolute targets near the end effector (to resume on) or
anywhere within the bound (up to |p| = 10 m, exactly at it, tiny: 5e-324 m), relative sessions whose engage
position is far from the origin (up to 1000 x the bound) with offsets up to the bound, arbitrary unit
quaternions, near-antipodal sign flips and 180 degree turns, engage / release toggles, sender restarts, and
silences that end just before, at, or just after hold_after_s and halt_after_s. Each datagram goes through the
real admission (encode_target, admit_payload with the configured bound), the accepted ones through the real
shaping, and the one reference of each tick to both controllers, which get the same measured q (the numpy one's
command drives the arm, as in tests/equivalence/test_kernel.py). Every tick: commands within 1e-12, equal statuses, modes,
iteration counts and fault counts. The divergences it found are pinned as @example (see their comments): each was a
decision taken by rounding noise, fixed in both paths by teleop.control.safety's ERROR_FLOOR, STATUS_TOL and
COND_DEADBAND; none needed an extreme target.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from teleop.config import load
from teleop.control.controller import Controller
from teleop.control.shaping import ShapingState, shape
from teleop.ik import kernel as K
from teleop.runner import controller_params
from teleop.sim import SimulatedArm
from teleop.stream import SessionGate, StreamCounters, admit_payload, encode_target

pytestmark = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")

CFG = load()  # a default run: its position bound (10 m), controller parameters and shaping
BOUND = CFG.source.max_position_m
PARAMS = controller_params(CFG)
DT, HOLD, HALT = PARAMS.dt, PARAMS.hold_after_s, PARAMS.halt_after_s
SHAPING = CFG.shaping.to_shaping_config()

# ------------------------------------------------------------------ positions (3-vectors within the bound)
_unit = st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda v: 1e-3 < math.hypot(*v)).map(
    lambda v: np.array(v) / math.hypot(*v))
_exact = st.sampled_from([(BOUND, 0.0, 0.0), (0.0, -BOUND, 0.0), (0.0, 0.0, BOUND),
                          (0.6 * BOUND, 0.8 * BOUND, 0.0), (0.0, -0.6 * BOUND, -0.8 * BOUND)])  # |p| = B exactly
_tiny = st.sampled_from([(0.0, 0.0, 0.0), (5e-324, 0.0, 0.0), (0.0, -1e-300, 1e-300), (1e-12, 1e-12, -1e-12)])
_radius = st.one_of(st.floats(0.0, BOUND), st.sampled_from([BOUND, BOUND * (1 - 2**-52), 1e-9, 1e-150]))
_vector = st.one_of(_exact.map(np.array), _tiny.map(np.array),
                    st.tuples(_unit, _radius).map(lambda ur: ur[0] * ur[1]))
# where the arm is: absolute targets to resume on (the arm starts halted), small offsets from the ee
_near = st.tuples(*[st.floats(-0.01, 0.01)] * 3).map(np.array)
_base = st.one_of(st.just(np.zeros(3)),  # a relative sender's own frame: anything within 1000 x the bound
                  st.tuples(_unit, st.sampled_from([1.0, 100.0, 0.5e3 * BOUND, 1e3 * BOUND - BOUND]))
                  .map(lambda ur: ur[0] * ur[1]))

# ------------------------------------------------------------------ orientations
_quat = st.one_of(
    st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda v: math.hypot(*v) > 1e-3).map(("any", ).__add__),
    st.sampled_from([("ee",), ("negated",), ("negated-eps",), ("flip-x",), ("flip-z",), ("flip-random",),
                     ("identity",), ("minus-identity",)]))


def _quaternion(spec, prev: np.ndarray, ee: np.ndarray) -> np.ndarray:
    """A unit quaternion (x, y, z, w) from its spec; `prev` is the previous datagram's, `ee` the end effector's."""
    kind = spec[0]
    if kind == "any":
        q = np.array(spec[1:])
    elif kind == "ee":
        q = ee
    elif kind == "negated":  # the same rotation, the other sign: near-antipodal on the sphere
        q = -prev
    elif kind == "negated-eps":
        q = -prev + np.array([1e-9, -1e-9, 0.0, 0.0])
    elif kind in ("flip-x", "flip-z", "flip-random"):  # 180 degrees away from the previous one
        axis = {"flip-x": [1.0, 0.0, 0.0], "flip-z": [0.0, 0.0, 1.0]}.get(kind, prev[:3] + [0.3, -0.5, 0.7])
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        R = pin.Quaternion(prev[3], *prev[:3]).normalized().toRotationMatrix() @ pin.exp3(math.pi * axis)
        q = pin.Quaternion(R).coeffs().copy()
    elif kind == "identity":
        q = np.array([0.0, 0.0, 0.0, 1.0])
    else:
        q = np.array([0.0, 0.0, 0.0, -1.0])
    return q / np.linalg.norm(q)


# ------------------------------------------------------------------ the operator's stream
_silence = st.one_of(st.just(0.0), st.sampled_from(
    [HOLD - 1e-3, HOLD - 1e-12, HOLD, HOLD + 1e-12, HOLD + 1e-3, HALT - 1e-3, HALT - 1e-12, HALT, HALT + 1e-12,
     HALT + 1e-3, 2 * HALT]))
_step = st.fixed_dictionaries({
    "mode": st.sampled_from(["absolute", "relative"]),
    "engaged": st.sampled_from([True, True, True, False]),  # False: released (the deadman, or the clutch)
    "where": st.one_of(st.tuples(st.just("near"), _near), st.tuples(st.just("far"), _vector)),
    "quat": _quat,
    "restart": st.booleans(),  # a sender restart: a new session id before this datagram
    "ticks": st.integers(1, 12),  # ticks run after it (it arrives at the first)
    "silence": _silence,  # then no datagram for this long (s): ticks at that age, the next datagram after them
})
# The step methods that fit every robot here (6 x nv, nv = 2 ... 7); the closed forms (left-pinv, right-pinv) fit
# only one shape each and, beyond cond 1e8, fault on both paths alike (SingularJacobianError).
METHODS = ["dls", "dls", "pinv", "transpose", "gd", "gd-bb"]
_program = st.fixed_dictionaries({"start": st.sampled_from(["middle", "random"]), "seed": st.integers(0, 2**16),
                                  "method": st.sampled_from(METHODS), "base": _base,
                                  "steps": st.lists(_step, min_size=1, max_size=10)})

ROBOTS = ["arm7", "planar2", "panda", "ur5"]


def _run_lockstep(robot, program):
    """Drive both controllers through the program; returns what it covered (statuses, modes, accepted)."""
    method = program.get("method", "dls")
    rng = np.random.default_rng(program["seed"])
    q0 = robot.middle() if program["start"] == "middle" else robot.random_q(rng)
    T0 = robot.fk(q0)
    ee_p, ee_q = T0.translation.copy(), pin.Quaternion(T0.rotation).coeffs().copy()
    ca = Controller(robot, dataclasses.replace(PARAMS, method=method, kernel="off"))
    cb = Controller(robot, dataclasses.replace(PARAMS, method=method, kernel="on"))
    assert (ca.path, cb.path) == ("numpy", "compiled")
    sa, sb = ca.initial_state(), cb.initial_state()
    arm = SimulatedArm(robot, q0, DT)
    gate, counters = SessionGate(max_position_m=BOUND), StreamCounters()
    sh = ShapingState()
    session, seq, prev_q = 0, 0, ee_q
    t = 0.0
    seen = {"status": set(), "mode": set(), "accepted": 0, "rejected": 0, "ticks": 0}
    for k, step in enumerate(program["steps"]):
        if step["restart"]:
            session, seq = session + 1, 0
        kind, v = step["where"]
        if step["mode"] == "relative":  # offsets from the sender's frame origin: engage-relative within 2 B
            p = program["base"] + v
        else:
            p = ee_p + v if kind == "near" else v
        quat = _quaternion(step["quat"], prev_q, ee_q)
        data = encode_target(f"s{session}", seq, t, p, quat, mode=step["mode"], engaged=step["engaged"])
        seq += 1
        counters.read += 1
        target = admit_payload(data, t, gate, counters, None)
        if target is not None:
            prev_q = target.quat_xyzw
            seen["accepted"] += 1
        else:
            seen["rejected"] += 1
        t_sent = t
        times = [t_sent + j * DT for j in range(step["ticks"])]
        if step["silence"]:  # then nothing more: three ticks whose reference is that old (and 1, 2 ms older)
            times += [t_sent + step["silence"] + j * DT for j in range(3)]
        for j, t in enumerate(times):
            sh, ref = shape(sh, target if j == 0 else None, t, SHAPING)
            q = arm.q
            sa, qa, ta = ca.tick(sa, q, ref, t)
            sb, qb, tb = cb.tick(sb, q, ref, t)
            where = (f"step {k} tick {j} t={t!r} ref {ref.kind} age {ref.age_s!r}: status {ta.label} / {tb.label}, "
                     f"mode {sa.mode} / {sb.mode}, cond {sa.cond_prev!r} / {sb.cond_prev!r}, |dq_cmd| "
                     f"{np.abs(qa - qb).max()!r} (numpy / compiled); numpy fault {sa.fault}")
            assert ta == tb, where
            assert np.abs(qa - qb).max() <= 1e-12, where
            assert sa.mode == sb.mode and sa.iterations == sb.iterations and sa.faults == sb.faults, where
            seen["status"].add(ta)
            seen["mode"].add(sa.mode)
            seen["ticks"] += 1
            arm.step(qa)
        t += DT
    assert counters.read == counters.accepted + counters.rejected_total
    assert counters.rejected_total == counters.rejected["out-of-range"]  # the only reason this stream can meet
    assert sa.faults == 0, sa.fault
    return seen


def _near_step(ticks=1, mode="absolute", offset=(0.0, 0.0, 0.0), quat=("ee",), restart=False):
    return {"mode": mode, "engaged": True, "where": ("near", np.array(offset)), "quat": quat, "restart": restart,
            "ticks": ticks, "silence": 0.0}


def _far_step(ticks=1):
    return {"mode": "absolute", "engaged": True, "where": ("far", np.array([BOUND, 0.0, 0.0])), "quat": ("ee",),
            "restart": False, "ticks": ticks, "silence": 0.0}


# Divergences hypothesis found (each failed before the guards of teleop.control.safety: (1) COND_DEADBAND, (2)
# STATUS_TOL, (3) ERROR_FLOOR). None needs an extreme target; each is a decision taken on a comparison that
# rounding noise decides, which the two paths' last bits decided differently.
# (1) The singularity hysteresis `moving_away = cond < cond_prev`: with the arm (nearly) at rest and cond(J) in
# the slowdown band, the numpy and the compiled condition numbers differ in their last bits (1e-13 relative), so
# one path sees cond falling (moving away: the doubled range) and the other rising; scales, statuses and
# commands part.
# UR5 from its random q (seed 1), holding a target exactly at its end effector: cond = 51.04343899937 at rest;
# tick 6 is singular-slowdown on numpy (cond rising by 7e-12), ok on the kernel (falling by 8e-12).
HOLD_AT_EE = {"start": "random", "seed": 1, "method": "dls", "base": np.zeros(3), "steps": [_near_step(ticks=7)]}
# arm7 (gd) from its random q (seed 0), an operator engaging in relative mode and keeping still: cond = 52.3926545539;
# tick 3 is singular-slowdown on numpy, ok on the kernel.
ENGAGED_AND_STILL = {"start": "random", "seed": 0, "method": "gd", "base": np.zeros(3),
                     "steps": [_near_step(ticks=5, mode="relative")]}
# planar2 pulled toward |p| = 10 m and back (a relative engage, absolute targets): cond ~ 60.0498 while the arm
# is held; at step 4, tick 4 numpy's cond rose (60.04979715439847 -> ...40164: range [30, 100], k_s = 0.571) and
# the kernel's fell (...40459 -> ...40004: [60, 200], k_s = 0.9996): commands 4.4e-10 apart.
PULLED_AND_HELD = {"start": "middle", "seed": 0, "method": "dls", "base": np.array([-100.0, 0.0, 0.0]), "steps": [
    _near_step(mode="relative", quat=("any", 0.0, 0.0, 0.0, 1.0)), _far_step(),
    _near_step(mode="relative", offset=(0.0, 0.0078125, 0.0)), _near_step(), _far_step(ticks=5)]}
# (2) The acceleration-limit status `k_a < 1`: one tick accelerating from rest at the acceleration limit leaves
# |v_1| = dv_max_1 = 0.0075 to an ulp (numpy 0.0075, the kernel 0.007499999999999999); the next tick's goal is
# the end effector itself (a relative engage), so braking compares |v_des - v| with dv_max exactly at the
# boundary: numpy's v_des is exactly 0 (|dv| = 0.0075, not over: interpolated), the kernel's is 1.7e-13 on
# joint 0 (over: velocity-clamped). Commands 2.2e-16 apart, statuses not.
# arm7 (transpose) from its random q (seed 2): step 1, tick 0.
BRAKE_AT_THE_LIMIT = {"start": "random", "seed": 2, "method": "transpose", "base": np.zeros(3), "steps": [
    _near_step(offset=(0.0, 0.01, 0.0)), _near_step(ticks=2, mode="relative", restart=True)]}
# (3) gd-bb's Barzilai-Borwein memory started on a rounding-level step: a relative engage resets it with the goal
# at the end effector, so the first step is taken on |e| ~ 1e-16 (numpy's and the kernel's e differ by 5.6e-17
# there, their v by 2.9e-14: the whole step is noise); the next ticks' BB step sizes s.s / s.y are ratios of that
# noise, and with the goal then 10 m away (|e| clipped to max_error_m) the commands part, from the middle q:
# arm7 9.5e-12 and Panda 3.0e-11 at step 1, tick 2, growing (1.7e-6 on a variant).
BB_AFTER_ENGAGE = {"start": "middle", "seed": 0, "method": "gd-bb", "base": np.zeros(3), "steps": [
    _near_step(quat=("negated-eps",)),
    {"mode": "relative", "engaged": True, "where": ("far", np.array([BOUND, 0.0, 0.0])), "quat": ("ee",),
     "restart": False, "ticks": 3, "silence": 0.0}]}


@pytest.mark.parametrize("robot_name", ROBOTS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(program=_program)
@example(program=HOLD_AT_EE)
@example(program=ENGAGED_AND_STILL)
@example(program=PULLED_AND_HELD)
@example(program=BRAKE_AT_THE_LIMIT)
@example(program=BB_AFTER_ENGAGE)
def test_both_paths_agree_on_every_accepted_input(robot_name, request, program):
    _run_lockstep(request.getfixturevalue(robot_name), program)


def _s(mode="absolute", where=("near", (0.0, 0.0, 0.0)), quat=("ee",), engaged=True, restart=False, ticks=12,
       silence=0.0):
    return {"mode": mode, "engaged": engaged, "where": (where[0], np.array(where[1], float)), "quat": quat,
            "restart": restart, "ticks": ticks, "silence": silence}


# A fixed stream through every regime, the absurd targets of the issue among them (rejected: out-of-range).
# It starts at a random q (seed 0): UR5's middle is singular.
FIXED = {"start": "random", "seed": 0, "base": np.array([0.0, -BOUND * 998.0, 0.0]), "steps": [
    _s(where=("near", (0.004, 0.0, -0.003))),                         # resume on it, track
    _s(where=("far", (BOUND, 0.0, 0.0)), ticks=40),                   # exactly at the bound: stretch toward it
    _s(where=("far", (1e160, 0.0, 0.0)), ticks=3),                    # the target: out-of-range
    _s(where=("far", (0.0, 0.0, -BOUND * (1 + 2**-50))), ticks=3),    # just beyond: out-of-range
    _s(where=("far", (0.0, 0.0, 5e-324)), quat=("flip-x",), ticks=20, silence=HOLD),  # tiny, turned: then a hold
    _s(where=("far", (0.6 * BOUND, 0.8 * BOUND, 0.0)), quat=("negated",), ticks=20, silence=HALT + 1e-3),
    _s(mode="relative", where=("far", (0.0, 0.0, 0.0)), restart=True),  # engages 9.98 km from the origin
    _s(mode="relative", where=("far", (0.0, BOUND, 0.0)), quat=("flip-random",), ticks=30),  # offset = B
    _s(mode="relative", where=("far", (0.0, -2 * BOUND, 0.0)), ticks=3),  # 2 B from the engage: out-of-range
    _s(mode="relative", where=("far", (0.0, 0.0, 0.0)), engaged=False, ticks=5),  # released
    _s(mode="relative", where=("far", (0.0, -BOUND, 0.0)), quat=("negated-eps",), ticks=20),  # re-engages here
    _s(mode="relative", where=("far", (0.0, -BOUND, -BOUND)), ticks=20, silence=HALT),  # offset B again
    _s(mode="relative", where=("far", (0.0, -BOUND, -BOUND)), quat=("any", 0.3, -0.2, 0.9, 0.1), ticks=20),
]}


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_a_fixed_extreme_stream_covers_every_regime_in_lockstep(robot_name, request):
    """The fixed stream: the issue's 1e160 target and its kin are rejected, everything else is accepted and
    both paths agree through tracking, singular slowdown or halt, holds, halts, relative (re-)engages."""
    from teleop.control.controller import Status

    seen = _run_lockstep(request.getfixturevalue(robot_name), FIXED)
    assert seen["rejected"] == 3 and seen["accepted"] == len(FIXED["steps"]) - 3
    assert seen["mode"] == {"track", "hold", "halt"}, seen
    assert {Status.VELOCITY_CLAMPED, Status.REJECTED_INPUT, Status.STALE_HOLD, Status.HALTED} <= seen["status"], seen
    if robot_name != "planar2":  # its 6 x 2 pose Jacobian keeps rank 2 everywhere (the wz row): never singular
        assert {Status.SINGULAR_SLOWDOWN, Status.SINGULAR_HALT} & seen["status"], seen  # the singular regime
