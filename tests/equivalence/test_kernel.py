"""The compiled kernel (teleop.ik.kernel) against the numpy reference, on identical inputs.

Per call: every method's step on planar2 (2x2 square, 3x2 tall), arm7 (6x7 and 3x7 wide), Panda and UR5.
Where cond(J) <= 1e6 and sigma_min >= 10 x the cutoff, |dq - dq_ref| <= 1e-10 (1 + |dq_ref|) for the methods
whose maths is well conditioned there; the closed forms (left-pinv, right-pinv) form the Gram matrix and
lose eps cond^2 by construction, in numpy as in C++, so they are held to that bound exactly where
eps cond^2 <= 1e-11 and to their own invariants (J dq = e for right-pinv) beyond it. Near and below the
cutoff: the Penrose conditions of the kernel's J+ (built column by column) to 1e-9, the residual of J dq
against the projected error, and the bound |dq| <= |e| / sigma_cut.
End to end: the tick in lockstep with the numpy tick (same measured q each tick), the offline solve from
the same starts, the path in a run's fingerprint, and the numpy fallback when the kernel is absent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from teleop.ik import kernel as K
from teleop.ik.methods import METHODS, StepState
from teleop.ik.solve import solve
from teleop.ik.tasks import make_task

pytestmark = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")
EPS = np.finfo(float).eps
ROBOTS = ["planar2", "arm7", "panda", "ur5"]


def _kstep(name, J, e, d_post, state, mem=None):
    from teleop.ik.kernel import _kernel as k
    mem = mem if mem is not None else k.StepMemory(J.shape[1])
    dq = np.empty(J.shape[1])
    err = k.step(name, np.ascontiguousarray(J), np.ascontiguousarray(e), d_post, K.step_params(state), mem, dq)
    return err, dq


def _cases(robot, n, seed):
    """(J, e, d_posture) of the tasks that fit the robot, at random q toward random reachable targets."""
    rng = np.random.default_rng(seed)
    tasks = ["planar", "planar-pose"] if robot.nv == 2 else ["pose", "position"]
    for _ in range(n):
        q, qt = robot.random_q(rng), robot.random_q(rng)
        for tname in tasks:
            task = make_task(tname)
            T = robot.fk(qt)
            tgt = task.target(T if tname in ("pose", "planar-pose") else T.translation[:task.dim])
            e, J = task.error_jacobian(robot, q, tgt)
            yield tname, J, e * rng.uniform(0.01, 1.0), robot.difference(q, robot.middle())


def _sigma(J):
    return np.linalg.svd(J, compute_uv=False)


@pytest.mark.parametrize("robot_name", ROBOTS)
def test_every_method_matches_the_numpy_step_per_call(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    checked, fits = {m: 0 for m in METHODS}, set()
    for tname, J, e, d in _cases(robot, 60, seed=3):
        w = _sigma(J)
        cond = w[0] / w[-1] if w[-1] > 0 else np.inf
        for name, m in METHODS.items():
            if not m.accepts(J.shape):
                err, _ = _kstep(name, J, e, None, StepState())
                assert err, f"{name} must refuse a {J.shape} Jacobian"
                continue
            fits.add(name)
            for post in (None, d):
                st = StepState(posture_weight=0.05 if post is not None else 0.0)
                if name in ("left-pinv", "right-pinv") and cond > 1e8:
                    err, _ = _kstep(name, J, e, post, st)
                    assert "condition number" in err
                    continue
                ref = m.step(J, e, st, post)
                err, dq = _kstep(name, J, e, post, st)
                assert err == ""
                if not (cond <= 1e6 and w[-1] >= 10 * st.rcond * w[0]):
                    continue
                if name in ("left-pinv", "right-pinv") and EPS * cond**2 > 1e-11:
                    continue  # the Gram matrix's own rounding; the invariants are checked below
                assert np.linalg.norm(dq - ref) <= 1e-10 * (1 + np.linalg.norm(ref)), (name, tname, cond)
                checked[name] += 1
    assert fits and all(checked[m] > 0 for m in fits), checked


def _kernel_pinv_matrix(J, rcond):
    """The kernel's J+ applied to the unit vectors, column by column."""
    st = StepState(rcond=rcond)
    cols = [_kstep("pinv", J, np.eye(J.shape[0])[i], None, st)[1] for i in range(J.shape[0])]
    return np.column_stack(cols)


@pytest.mark.parametrize("shape", [(6, 7), (3, 7), (2, 2), (3, 2), (6, 6)])
def test_pinv_near_and_below_the_cutoff_keeps_the_penrose_conditions(shape):
    rng = np.random.default_rng(11)
    rcond = 1e-6
    for scale in (1e-3, 1e-5, 0.5e-6, 1e-8, 0.0):   # the smallest singular value, relative to the largest
        U, _ = np.linalg.qr(rng.normal(size=(shape[0], shape[0])))
        V, _ = np.linalg.qr(rng.normal(size=(shape[1], shape[1])))
        k = min(shape)
        w = np.geomspace(1.0, max(scale, 1e-300), k) if scale > 0 else np.r_[np.geomspace(1.0, 0.1, k - 1), 0.0]
        A = U[:, :k] @ np.diag(w) @ V[:, :k].T
        P = _kernel_pinv_matrix(A, rcond)
        # Penrose conditions of the truncated A_k (the singular values at or below the cutoff dropped, which
        # is what W+ does), relative to the sizes involved (|A| = 1; |P| = 1 / sigma_kept_min)
        keep = w > rcond * w[0]
        Uk, Vk = U[:, :k][:, keep], V[:, :k][:, keep]
        Ak = Uk @ np.diag(w[keep]) @ Vk.T
        pn = max(1.0, np.linalg.norm(P, 2))
        assert np.linalg.norm(A @ P @ A - Ak) <= 1e-9 * pn
        assert np.linalg.norm(P @ A @ P - P) <= 1e-9 * pn * pn
        assert np.linalg.norm((A @ P).T - A @ P) <= 1e-9 * pn
        assert np.linalg.norm((P @ A).T - P @ A) <= 1e-9 * pn
        if keep.all():
            assert np.linalg.norm(A @ P @ A - A) <= 1e-9 * pn
        # the residual of A dq against the error projected on the kept range, and the bound on |dq|
        e = rng.normal(size=shape[0])
        dq = P @ e
        assert np.linalg.norm(A @ dq - Uk @ (Uk.T @ e)) <= 1e-9 * pn * np.linalg.norm(e)
        assert np.linalg.norm(dq) <= np.linalg.norm(e) / (rcond * w[0]) * (1 + 1e-9)
        assert np.all(np.isfinite(dq))


def test_closed_forms_beyond_gram_precision_still_solve_the_task(arm7):
    """Where eps cond^2 is past 1e-11 the two right-pinv implementations may differ by that much, but each
    solves J dq = e (a wide J of full rank), which is what the method promises."""
    rng = np.random.default_rng(4)
    task = make_task("pose")
    n = 0
    for _ in range(300):
        q = arm7.random_q(rng)
        e, J = task.error_jacobian(arm7, q, arm7.fk(arm7.random_q(rng)))
        w = _sigma(J)
        if w[0] / w[-1] < 300:
            continue
        err, dq = _kstep("right-pinv", J, e, None, StepState())
        assert err == ""
        assert np.linalg.norm(J @ dq - e) <= 1e-12 * (w[0] / w[-1]) ** 2 * np.linalg.norm(e)
        n += 1
    assert n > 0


@pytest.mark.parametrize("nonconvex_max", [False, True])
def test_gd_bb_memory_matches_over_a_sequence_of_steps(arm7, nonconvex_max):
    """ABBmin's memory (the last short steps, tau, alpha) equal step by step, from far targets (where
    s^T y <= 0 happens) as from near ones."""
    from teleop.ik.kernel import _kernel as k
    rng = np.random.default_rng(2)
    task = make_task("pose")
    for trial in range(6):
        tgt = arm7.fk(arm7.random_q(rng))
        q = arm7.random_q(rng)
        st, mem = StepState(bb_nonconvex_max=nonconvex_max), k.StepMemory(arm7.nv)
        for i in range(40):
            e, J = task.error_jacobian(arm7, q, tgt)
            ref = METHODS["gd-bb"].step(J, e, st, None)
            _, dq = _kstep("gd-bb", J, e, None, st, mem)
            assert np.linalg.norm(dq - ref) <= 1e-10 * (1 + np.linalg.norm(ref)), (trial, i)
            assert mem.bb_alpha == pytest.approx(st.bb_alpha, rel=1e-10)
            assert mem.bb_short == pytest.approx(list(st.bb_short), rel=1e-10)
            if st.bb_tau is not None:
                assert mem.bb_tau == pytest.approx(st.bb_tau, rel=1e-12)
            step = ref * min(1.0, 0.3 / max(1e-300, np.abs(ref).max()))  # bounded, as the solver's max_step
            q_new = arm7.integrate(q, step)
            s = arm7.difference(q, q_new)
            st.took_step(s)
            mem.took_step(s)
            q = q_new


@pytest.mark.parametrize("robot_name", ROBOTS[1:])
def test_kernel_kinematics_equal_pinocchio_python(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    kr = K.kernel_robot(robot)
    assert (kr.nq, kr.nv) == (robot.nq, robot.nv)
    assert kr.joint_names == robot.joint_names
    rng = np.random.default_rng(0)
    T, J = np.empty((4, 4)), np.empty((6, robot.nv))
    for _ in range(20):
        q = robot.random_q(rng)
        kr.fk_jacobian(q, T, J)
        Tp, Jp = robot.fk_jacobian(q)
        assert np.abs(T - Tp.homogeneous).max() <= 1e-14
        assert np.abs(J - Jp).max() <= 1e-14


@pytest.mark.parametrize("robot_name", ROBOTS[1:])
def test_kernel_tasks_and_singular_values_equal_the_numpy_ones(robot_name, request):
    """The kernel's pose and position task (e, J) equal teleop.ik.tasks' at the same q and target; its
    one-sided Jacobi singular values equal LAPACK's."""
    from teleop.ik.kernel import _kernel as k
    robot = request.getfixturevalue(robot_name)
    kr = K.kernel_robot(robot)
    rng = np.random.default_rng(6)
    for _ in range(20):
        q, T = robot.random_q(rng), robot.fk(robot.random_q(rng))
        for tname, dim in (("pose", 6), ("position", 3)):
            task = make_task(tname)
            e_ref, J_ref = task.error_jacobian(robot, q, T if tname == "pose" else T.translation)
            e, J = np.empty(dim), np.empty((dim, robot.nv))
            kr.task(tname, q, np.ascontiguousarray(T.homogeneous), e, J)
            assert np.abs(e - e_ref).max() <= 1e-12 and np.abs(J - J_ref).max() <= 1e-12
            sigma = np.empty(min(J.shape))
            assert k.jacobi_svd(J, sigma) >= 1
            ref = np.linalg.svd(J_ref, compute_uv=False)
            assert np.allclose(np.sort(sigma)[::-1], ref, rtol=1e-12, atol=1e-14 * ref[0])


def test_arrays_are_never_converted_silently(arm7):
    kr = K.kernel_robot(arm7)
    T, J = np.empty((4, 4)), np.empty((6, arm7.nv))
    with pytest.raises(TypeError):
        kr.fk_jacobian(arm7.middle().astype(np.float32), T, J)
    with pytest.raises(TypeError):
        kr.fk_jacobian(arm7.middle(), np.empty((4, 4), np.float32), J)
    with pytest.raises(TypeError):
        kr.fk_jacobian(arm7.middle(), T, np.empty((arm7.nv, 6)).T)  # not C-contiguous: would be a copy
    with pytest.raises(ValueError, match="expected 7 entries"):
        kr.fk_jacobian(np.zeros(6), T, J)


@pytest.mark.parametrize("method", ["dls", "pinv", "right-pinv", "transpose", "gd", "gd-bb"])
def test_tick_in_lockstep_with_the_numpy_tick(arm7, method):
    """Both controllers get the same measured q and reference every tick (the numpy one drives the arm):
    commands agree to rounding and every status is the same, through tracking, a hold and a halt."""
    from teleop.control.controller import Controller, ControllerParams
    from teleop.control.shaping import ShapingState, shape
    from teleop.sim import SimulatedArm
    from helpers import circle_source

    now = [0.0]
    q0 = arm7.middle()
    ca = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="off"))
    cb = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="on"))
    assert (ca.path, cb.path) == ("numpy", "compiled")
    sa, sb = ca.initial_state(), cb.initial_state()
    arm, src = SimulatedArm(arm7, q0, 0.001), circle_source(arm7, q0, lambda: now[0])
    sh = ShapingState()
    modes = set()
    for k in range(2500):
        now[0] = t = k * 0.001
        target = src.poll() if k < 1500 else None  # then the stream stops: hold, then halt
        sh, ref = shape(sh, target, t)
        q = arm.q
        sa, qa, ta = ca.tick(sa, q, ref, t)
        sb, qb, tb = cb.tick(sb, q, ref, t)
        assert ta == tb, (k, ta, tb)
        assert np.abs(qa - qb).max() <= 1e-12, k
        assert sa.mode == sb.mode and sa.iterations == sb.iterations
        assert np.abs(sa.v - sb.v).max() <= 1e-9
        assert sa.err_pos_m == pytest.approx(sb.err_pos_m, abs=1e-12, nan_ok=True)
        modes.add(sa.mode)
        arm.step(qa)
    assert modes == {"track", "hold", "halt"}
    row_goal = sb.goal
    assert row_goal is not None and np.allclose(row_goal.homogeneous, sa.goal.homogeneous, atol=1e-12)


@pytest.mark.parametrize("method", ["dls", "pinv", "transpose"])
def test_tick_in_lockstep_through_a_singular_stretch(arm7, method):
    """A target beyond reach while tracking: the arm stretches toward it, the condition number climbs
    through the slowdown range to the singular halt. Statuses and commands stay those of the numpy tick
    (the kernel computes the eigenvalues there; below the thresholds its certified bound stands in, which
    cond_bounded counts)."""
    import pinocchio as pin
    from teleop.control.controller import Controller, ControllerParams, Status
    from teleop.control.shaping import Reference
    from teleop.sim import SimulatedArm

    q0 = arm7.middle()
    T0 = arm7.fk(q0)
    quat = pin.Quaternion(T0.rotation).coeffs().copy()
    far = T0.translation + np.array([1.5, 0.4, 0.3])
    ca = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="off"))
    cb = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="on"))
    sa, sb = ca.initial_state(), cb.initial_state()
    arm = SimulatedArm(arm7, q0, 0.001)
    seen = set()
    for k in range(4000):
        t = k * 0.001
        u = min(1.0, max(0.0, (k - 200) / 2000))  # hold at the arm, then slide the target out of reach
        p = (1 - u) * T0.translation + u * far
        ref = Reference(kind="interpolated", t_s=t, position_m=p, quat_xyzw=quat, u=0.5, age_s=0.0,
                        new_target=k % 16 == 0, session="s", seq=k // 16, receive_time_s=t, mode="absolute",
                        engaged=True, frame="world")
        q = arm.q
        sa, qa, ta = ca.tick(sa, q, ref, t)
        sb, qb, tb = cb.tick(sb, q, ref, t)
        assert ta == tb, (k, ta, tb, sa.cond_prev, sb.cond_prev)
        assert np.abs(qa - qb).max() <= 1e-9, k
        seen.add(ta)
        arm.step(qa)
    assert Status.SINGULAR_SLOWDOWN in seen or Status.SINGULAR_HALT in seen, seen
    if method != "pinv":
        assert 0 < sb.cond_bounded < 4000


@pytest.mark.parametrize("method", ["dls", "right-pinv", "transpose"])
def test_cond_bound_is_certified_and_tight(arm7, method):
    """One tick from each of 300 random configurations toward a target near the end effector: where the
    kernel keeps its bound on cond(J) (cond_bounded counts it) the bound is certified (>= cond, from the numpy
    tick's eigenvalues), below the threshold (30), and within 6 cond (the trace bound; the Frobenius one it
    falls back to is within 6^(1/4) cond: docs/METHODS.md; dls's damping term adds under 1 % there); every tick
    whose cond is below the threshold over 6^(1/4) is one where the bound was kept; elsewhere the kernel's cond
    is the exact one."""
    import pinocchio as pin
    from teleop.control.controller import Controller, ControllerParams
    from teleop.control.shaping import Reference

    rng = np.random.default_rng(11)
    ca = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="off"))
    cb = Controller(arm7, ControllerParams(dt=0.001, method=method, kernel="on"))
    bounded = checked = 0
    for _ in range(300):
        q = arm7.random_q(rng)
        T = arm7.fk(q)
        ref = Reference(kind="interpolated", t_s=0.0, position_m=T.translation + rng.normal(0, 0.01, 3),
                        quat_xyzw=pin.Quaternion(T.rotation).coeffs().copy(), u=0.5, age_s=0.0, new_target=True,
                        session="s", seq=0, receive_time_s=0.0, mode="absolute", engaged=True, frame="world")
        sa, _, ta = ca.tick(ca.initial_state(), q, ref, 0.0)
        sb, _, tb = cb.tick(cb.initial_state(), q, ref, 0.0)
        assert ta == tb
        exact, got = sa.cond_prev, sb.cond_prev
        if not np.isfinite(exact) or exact == 1.0:  # no IK step ran
            continue
        checked += 1
        slack = 1.01 if method == "dls" else 1 + 1e-9
        factor = 6 ** 0.25 * slack
        if sb.cond_bounded:
            bounded += 1
            assert exact * (1 - 1e-9) <= got < 30.0 and got <= 6 * slack * exact, (exact, got)
        else:  # both from the eigenvalues of a Gram matrix: eps cond^2 apart
            assert got == pytest.approx(exact, rel=max(1e-9, 10 * EPS * exact ** 2))
            assert exact * factor >= 30.0, exact
    print(f"{method}: {checked} ticks with an IK step, cond bounded on {bounded}")
    assert checked >= 200 and bounded >= 100


def test_kernel_state_copies_are_independent(arm7):
    from teleop.control.controller import Controller, ControllerParams
    ctl = Controller(arm7, ControllerParams(kernel="on"))
    st = ctl.initial_state()
    cp = st.copy()
    st.inhibit = True
    assert cp.inhibit is False and st.inhibit is True
    assert st.mode == "halt" and st.goal is None and st.fault is None


@pytest.mark.parametrize("robot_name", ["arm7", "panda", "ur5"])
def test_offline_solve_matches_the_numpy_solve(robot_name, request):
    """The same iteration from the same starts: measured, on all 80 solves of each robot (dls and pinv), both
    paths converge, with the same status, restarts and iteration count, and |q - q_numpy| <= 1.9e-14 (asserted
    to 1e-12)."""
    robot = request.getfixturevalue(robot_name)
    rng = np.random.default_rng(7)
    worst = 0.0
    for i in range(40):
        qt = robot.random_q(rng)
        q0 = robot.clamp(robot.integrate(qt, rng.uniform(-0.3, 0.3, robot.nv)))
        T = robot.fk(qt)
        for method in ("dls", "pinv"):
            a = solve(robot, T, method=method, q0=q0, restarts=3, seed=i, kernel="off")
            b = solve(robot, T, method=method, q0=q0, restarts=3, seed=i, kernel="on")
            where = f"target {i}, {method}: numpy {a.status} ({a.restarts_used} restarts, {a.iterations} iterations), " \
                    f"kernel {b.status} ({b.restarts_used}, {b.iterations})"
            assert a.converged and b.converged, where
            assert (b.status, b.restarts_used, b.iterations) == (a.status, a.restarts_used, a.iterations), where
            assert b.pos_err <= 1e-6 and b.rot_err <= 1e-5 and robot.within_limits(b.q)
            worst = max(worst, float(np.abs(a.q - b.q).max()))
    assert worst <= 1e-12, worst


def test_position_task_and_restarts_in_the_kernel(arm7):
    rng = np.random.default_rng(9)
    ok = 0
    for i in range(30):
        p = arm7.fk(arm7.random_q(rng)).translation
        r = solve(arm7, p, method="dls", task="position", restarts=10, seed=i, kernel="on")
        ok += r.converged
        if r.converged:
            assert np.linalg.norm(arm7.fk(r.q).translation - p) <= 1e-6
    assert ok >= 29


def test_without_the_kernel_the_numpy_path_runs_and_says_so_once(tmp_path):
    """TELEOP_NO_KERNEL=1 hides the compiled module (as a failed build would): `teleop ik` still solves,
    and the fallback is announced exactly once."""
    env = dict(os.environ, TELEOP_NO_KERNEL="1")
    code = ("from teleop.ik import kernel as K; import teleop.ik.solve as s; from teleop.robot import Robot;"
            "r = Robot.from_urdf('configs/robots/arm7.urdf', 'ee');"
            "[s.solve(r, r.fk(r.middle()), kernel='auto') for _ in range(3)];"
            "print(K.available())")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
    assert out.stderr.count("compiled IK kernel is not available") == 1
    res = subprocess.run([sys.executable, "-m", "teleop.cli", "ik", "--robot", "configs/robots/arm7.urdf",
                          "--ee", "ee", "--task", "position", "--target", "0.4 0.1 0.5", "--json"],
                         env=env, capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["converged"] is True


def test_a_kernel_run_records_its_path_and_replays_bit_identically(tmp_path):
    """The run's fingerprint names the compiled path; the replay takes that path and is bit-identical; a
    replay forced onto the numpy path is a what-if (a changed config key), never silently the same."""
    from teleop.config import load
    from teleop.record.log import load_log
    from teleop.replay import replay
    from teleop.runner import run

    cfg = load(None, {"source.trajectory": "circle", "run.duration_s": 0.5, "record.rerun": False,
                      "loop.realtime": False})
    run(cfg, out_dir=tmp_path / "run", install_signals=False)
    log = load_log(tmp_path / "run")
    assert log.fingerprint["ik_kernel"] == "compiled" and log.config.ik.kernel == "auto"
    r = replay(log)
    assert r["bit_identical"] and r["fingerprint"]["match"], r["fingerprint"]
    off = replay(log, overrides=["ik.kernel=off"])
    assert off["what_if"] and "ik.kernel" in off["config_changes"]
    assert "ik_kernel" in off["fingerprint"]["differs"]


def test_the_kernel_reports_the_controller_arithmetic_version_of_the_python_code():
    """One number for both paths' arithmetic (teleop.control.safety.ARITHMETIC_VERSION, in every log's
    fingerprint): the C++ kernel states its own, which must be the same, so a change of either that alters a
    tick's bits bumps both."""
    from teleop.control.safety import ARITHMETIC_VERSION
    from teleop.record.fingerprint import fingerprint

    assert K._kernel.ARITHMETIC_VERSION == ARITHMETIC_VERSION
    assert fingerprint(ik_kernel="compiled")["arithmetic_version"] == ARITHMETIC_VERSION


def test_the_noise_guards_are_the_same_number_on_both_paths():
    """ERROR_FLOOR, STATUS_TOL and COND_DEADBAND (teleop.control.safety) are declared in Python and in the kernel:
    the two must agree, or the paths part on exactly the decisions the guards are for."""
    from teleop.control import safety

    for name in ("ERROR_FLOOR", "STATUS_TOL", "COND_DEADBAND", "COND_SINGULAR", "SINGULAR_SNAP"):
        assert getattr(K._kernel, name) == getattr(safety, name), name
