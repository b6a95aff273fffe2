"""Every preset, live, and the arms with fewer than 6 joints (issue 17, points 4 and 6).

- The live chain (`teleop compare`: shaping -> Controller.tick -> SimulatedArm, beside placo on the same stream)
  from each preset's home pose on its scripted figure-8: pinv, dls and the closed form that fits track with a
  mean position error <= 1.5 x placo's (+ 1 um, below which both are the lag of the same stream), and no tick of
  theirs is in singular-halt.
- The task the controller runs: `ik.task = auto` is the pose task on arms with 6 or more joints, weighted-pose on
  fewer; a 5-joint arm (SO-101) then tracks its position to a fraction of a millimetre where the pose task
  missed by centimetres, and keeps its orientation far closer than the position task (which ignores it).
- weighted-pose's step is the weighted least-squares step (numpy's lstsq on W J, W e), on both code paths; its
  offline solve ends at a stationary point of the weighted error.
- A run on it records the task and the frame of /ik/error, and replays bit-identically.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from conftest import NO_RT
from helpers import TELEOP
from teleop import robots
from teleop.compare import compare
from teleop.config import load
from teleop.control.controller import ORIENTATION_WEIGHT_FRACTION, Controller, ControllerParams, resolve_task
from teleop.errors import InputError
from teleop.ik import kernel as K
from teleop.ik.methods import StepState, get_method
from teleop.ik.solve import solve
from teleop.ik.tasks import make_task

DURATION_S = 6.0
FLOOR_M = 1e-6


def _closed_forms(nv: int) -> list[str]:
    return (["left-pinv"] if nv <= 6 else []) + (["right-pinv"] if nv >= 6 else [])


def _compare(name: str, methods: str, **over):
    cfg = load(None, {"robot.urdf": name, **over})
    return compare("scripted:figure8", methods=methods, config=cfg, duration_s=DURATION_S)


@pytest.mark.parametrize("name", sorted(robots.PRESETS))
def test_live_chain_from_home_tracks_like_placo(name):
    robot = robots.load(name)
    methods = ["pinv", "dls", *_closed_forms(robot.nv)]
    d = _compare(name, ",".join(methods))
    placo = d["methods"]["placo"]["pos_err_m"]["mean"]
    means = {m: d["methods"][m]["pos_err_m"]["mean"] for m in methods}
    for m in methods:
        assert means[m] <= 1.5 * placo + FLOOR_M, (name, m, means, placo)
        assert "singular-halt" not in d["methods"][m]["status"], (name, m, d["methods"][m]["status"])
    assert d["task"] == ("pose" if robot.nv >= 6 else "weighted-pose")


@pytest.mark.parametrize("name", sorted(robots.PRESETS))
def test_the_auto_task_fits_the_arm(name):
    robot = robots.load(name)
    task, w = resolve_task(robot, "auto")
    if robot.nv >= 6:
        assert (task, w) == ("pose", 0.0)
    else:
        assert task == "weighted-pose" and w == ORIENTATION_WEIGHT_FRACTION * robot.length_scale
    assert resolve_task(robot, "weighted-pose", 0.2) == ("weighted-pose", 0.2)
    assert resolve_task(robot, "position", 0.2) == ("position", 0.0)


def test_an_unknown_or_offline_only_task_is_a_clear_error(arm7):
    for task in ("planar", "nope"):
        with pytest.raises(InputError, match="the controller runs the tasks pose, position, weighted-pose"):
            Controller(arm7, ControllerParams(task=task))
    with pytest.raises(InputError, match="positive, finite orientation weight"):
        make_task("weighted-pose", -1.0)


def test_a_five_joint_arm_tracks_position_first():
    """SO-101 on its figure-8 (the start orientation held: out of a 5-joint arm's reach as the target moves
    sideways). The pose task trades metres against radians one for one: centimetres of position error. The auto
    task (weighted-pose) tracks the position like a 6-joint arm tracks its pose, and keeps the orientation far
    better than the position task, which leaves it free."""
    res = {t: _compare("so101", "dls", **{"ik.task": t})["methods"]["dls"] for t in ("pose", "auto", "position")}
    pos = {t: r["pos_err_m"]["mean"] for t, r in res.items()}
    rot = {t: r["rot_err_rad"]["mean"] for t, r in res.items()}
    assert pos["pose"] > 5e-3, pos                      # 12.6 mm measured
    assert pos["auto"] < 0.2e-3 and pos["position"] < 0.2e-3, pos   # 0.044 / 0.030 mm
    assert rot["auto"] < 0.5 * rot["position"], rot     # 30 vs 121 mrad
    for r in res.values():
        assert "singular-halt" not in r["status"]


@pytest.mark.parametrize("method", ["pinv", "dls", "left-pinv"])
def test_the_weighted_step_is_the_weighted_least_squares_step(method):
    robot = robots.load("so101")
    rng = np.random.default_rng(3)
    task = make_task("weighted-pose", 0.03)
    W = np.diag(task.row_weights)
    m, st = get_method(method), StepState(damping=1e-9, rcond=1e-12, lm_weight=0.0)
    for _ in range(20):
        q, qt = robot.random_q(rng), robot.random_q(rng)
        T, Jl = robot.fk_jacobian(q)
        e0, J0 = task.evaluate_raw(T, Jl, robot.fk(qt))
        e, J = task.evaluate(T, Jl, robot.fk(qt))
        assert np.array_equal(e, W @ e0) and np.array_equal(J, W @ J0)
        dq = m.step(J, e, st, None)
        ref = np.linalg.lstsq(W @ J0, W @ e0, rcond=None)[0]
        assert np.allclose(dq, ref, rtol=1e-6, atol=1e-9 * (1 + np.abs(ref).max())), (method, dq, ref)


def test_the_offline_weighted_solve_ends_at_a_weighted_optimum():
    """A 6-D target off the SO-101's reachable set (a reachable pose turned 0.5 rad about its x axis): the
    weighted solve ends where J_w^T e_w = 0, closer in position than the pose task's optimum."""
    import pinocchio as pin
    robot = robots.load("so101")
    q = robots.start_pose(robot, robots.PRESETS["so101"]).q
    T = robot.fk(q)
    tgt = pin.SE3(T.rotation @ pin.exp3(np.array([0.5, 0.0, 0.0])), T.translation)
    res = {t: solve(robot, tgt, method="dls", task=make_task(t, 0.03) if t == "weighted-pose" else t, q0=q,
                    restarts=0, kernel="off") for t in ("pose", "weighted-pose")}
    w = res["weighted-pose"]
    e, J = make_task("weighted-pose", 0.03).error_jacobian(robot, w.q, tgt)
    assert np.linalg.norm(J.T @ e) <= 1e-6, np.linalg.norm(J.T @ e)
    assert w.pos_err < 0.1 * res["pose"].pos_err, (w.pos_err, res["pose"].pos_err)


@pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")
@pytest.mark.parametrize("task", ["position", "weighted-pose"])
@pytest.mark.parametrize("method", ["dls", "pinv", "transpose"])
def test_every_live_task_in_lockstep_on_both_paths(task, method):
    from teleop.control.shaping import ShapingState, shape
    from teleop.sim import SimulatedArm
    from helpers import circle_source

    robot = robots.load("so101")
    q0 = robots.start_pose(robot, robots.PRESETS["so101"]).q
    now = [0.0]
    ca = Controller(robot, ControllerParams(method=method, kernel="off", task=task))
    cb = Controller(robot, ControllerParams(method=method, kernel="on", task=task))
    assert (ca.path, cb.path, ca.task.name) == ("numpy", "compiled", task)
    sa, sb = ca.initial_state(), cb.initial_state()
    arm, src = SimulatedArm(robot, q0, 0.001), circle_source(robot, q0, lambda: now[0], radius=0.05)
    sh = ShapingState()
    for k in range(2000):
        now[0] = t = k * 0.001
        sh, ref = shape(sh, src.poll() if k < 1500 else None, t)
        q = arm.q
        sa, qa, ta = ca.tick(sa, q, ref, t)
        sb, qb, tb = cb.tick(sb, q, ref, t)
        assert ta == tb, (k, ta, tb)
        assert np.abs(qa - qb).max() <= 1e-12, k
        assert np.array_equal(np.asarray(sa.err), np.asarray(sb.err)), k
        assert sa.err_rot_rad == pytest.approx(sb.err_rot_rad, abs=1e-12, nan_ok=True)
        arm.step(qa)
    if task == "position":
        assert np.all(np.asarray(sa.err)[3:] == 0.0)


@pytest.mark.parametrize("task", ["auto", "position"])
def test_a_five_joint_run_records_its_task_and_replays_bit_identically(tmp_path, task):
    from mcap.reader import make_reader

    out = subprocess.run(TELEOP + ["run", "--robot", "so101", "--duration", "0.4", *NO_RT, "--set",
                                   f"ik.task={task}", "--json", "--out", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    want = "weighted-pose" if task == "auto" else "position"
    assert s["task"] == want and (s["orientation_weight"] > 0) == (want == "weighted-pose")
    assert f"task {want}" in out.stderr
    with open(tmp_path / "run" / "run.mcap", "rb") as f:
        md = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["teleop"]
    ee = robots.PRESETS["so101"].ee
    assert json.loads(md["task"]) == want
    assert json.loads(md["orientation_weight"]) == s["orientation_weight"]
    assert json.loads(md["error_frame"]) == (ee if want == "weighted-pose" else json.loads(md["root_frame"]))
    rep = subprocess.run(TELEOP + ["replay", str(tmp_path / "run"), "--strict", "--json"], capture_output=True,
                         text=True, timeout=180)
    assert rep.returncode == 0, rep.stdout[-2000:] + rep.stderr


@pytest.mark.parametrize("kernel", ["off", "on"] if K.available() else ["off"])
def test_the_position_task_is_not_halted_by_a_wrist_singularity(kernel):
    """UR5 with its wrist singular (q5 = 0: the pose measure is 2e16) and its position well conditioned (3.1): the
    position task measures the linear rows only, so a reachable position target 5 cm away is reached without a
    singular slowdown or halt; the pose task, from the same start and with the same target, halts."""
    import pinocchio as pin
    from teleop.control.controller import Status
    from teleop.control.pipeline import Pipeline
    from teleop.sim import SimulatedArm
    from teleop.target import Target

    robot = robots.load("ur5")
    q0 = np.array([0.0, -1.2, 1.6, -1.9, 0.0, 0.0])
    assert robot.conditioning(q0) > 1e12
    T0 = robot.fk(q0)
    quat = pin.Quaternion(T0.rotation).coeffs().copy()
    seen, reached, first = {}, {}, {}
    for task in ("position", "pose"):
        ctl = Controller(robot, ControllerParams(task=task, kernel=kernel, resume_distance_m=1.0))
        pipe = Pipeline(ctl, SimulatedArm(robot, q0, 0.001))
        statuses = []
        for k in range(3000):  # the target slides 5 cm sideways over 1 s, then stays
            t = k * 0.001
            p = T0.translation + np.array([0.0, 0.05 * min(1.0, k / 1000), 0.0])
            target = Target("s", k // 16, t, t, "absolute", True, p, quat) if k % 16 == 0 else None
            statuses.append(pipe.step(target, t)[2])
            if k == 0:
                first[task] = pipe.state.cond_prev  # the measure at the singular start, on the first tracked tick
        seen[task] = set(statuses)
        reached[task] = float(np.linalg.norm(robot.fk(pipe.q).translation - p))
    # numpy: the measure itself; the kernel: it, or below the thresholds its certified upper bound (METHODS)
    c3 = _cond3(robot, q0)
    if kernel == "off":
        assert first["position"] == pytest.approx(c3, rel=1e-9), first
    assert c3 * (1 - 1e-9) <= first["position"] < ControllerParams().cond_slowdown, (c3, first)
    assert first["pose"] == float("inf"), first
    assert reached["position"] <= 1e-4, reached
    assert not {Status.SINGULAR_SLOWDOWN, Status.SINGULAR_HALT} & seen["position"], seen["position"]
    assert Status.SINGULAR_HALT in seen["pose"], seen["pose"]


def _cond3(robot, q) -> float:
    """The condition number of the length-scaled linear rows of the end-effector Jacobian at q."""
    s = np.linalg.svd(robot.scaled_jacobian(robot.fk_jacobian(q)[1])[:3], compute_uv=False)
    return float(s[0] / s[-1])
