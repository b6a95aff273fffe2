"""solve()'s defaults (issue 17, points 5 and 6): the compiled kernel where built, seeded random restarts that stop
at the first attempt meeting the tolerances, the reason the solve stopped, and no numpy error out of solve().

The success goal (docs/METHODS.md, "The offline solver"; docs/BENCHMARKS.md, "Offline IK on every preset"): on
N_POSES random reachable poses per preset (T = fk(q) of q uniform within the limits, so every pose is exactly
reachable, the 5-joint arms included), solve(robot, T) at its defaults must succeed, judged by our own FK (position
<= 1e-4 m, rotation <= 1e-3 rad, q within the limits), on >= 99.5 % of them for every arm with >= 6 joints and
>= 99 % for the 5-joint ones. Measured with this seed: 100 % on every arm but ur3, so100 and so101 (99.9 %); before
(the numpy path, no restarts): 80-93 %; the kernel with 20 restarts under the old rule (a least-squares optimum
stopped them): so100 98.2 %, so101 93.9 %. On the kernel the 1000 poses of all ten presets take ~6 s; without it
that test is skipped (counted in the kernel summary line) and the numpy path is held to the goal on 100 poses.
"""

from collections import Counter

import numpy as np
import pinocchio as pin
import pytest

from teleop import robots
from teleop.ik import kernel as K
from teleop.ik.solve import DEFAULT_RESTARTS, STOP_REASONS, solve
from teleop.pose import se3_from_pq

N_POSES = 1000
POSE_SEED = 17
SUCCESS_POS_M, SUCCESS_ROT_RAD = 1e-4, 1e-3
ARMS = [name for name in robots.PRESETS if name != "planar2"]  # planar2 has no 6-D pose to reach
needs_kernel = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")


def _fk_errors(robot, T, q) -> tuple[float, float]:
    M = robot.fk(q)
    return (float(np.linalg.norm(T.translation - M.translation)),
            float(np.linalg.norm(pin.log3(M.rotation.T @ T.rotation))))


def _reachable(robot, n, seed):
    rng = np.random.default_rng(seed)
    return [robot.fk(robot.random_q(rng)) for _ in range(n)]


@needs_kernel
@pytest.mark.parametrize("name", ARMS)
def test_defaults_solve_random_reachable_poses_on_every_preset(name):
    robot = robots.load(name)
    assert robot.nv >= 5, (name, robot.nv)
    goal = 0.995 if robot.nv >= 6 else 0.99
    failed, stops, statuses = [], Counter(), Counter()
    for i, T in enumerate(_reachable(robot, N_POSES, POSE_SEED)):
        r = solve(robot, T)
        pe, re = _fk_errors(robot, T, r.q)
        assert r.pos_err == pytest.approx(pe, rel=1e-6, abs=1e-12) and r.rot_err == pytest.approx(re, rel=1e-6,
                                                                                                  abs=1e-12), i
        stops[r.stop_reason] += 1
        statuses[r.status] += 1
        assert 1 <= r.attempts <= DEFAULT_RESTARTS + 1 and r.restarts_used < r.attempts, (i, r.attempts)
        if r.stop_reason == "converged":  # stopped at the first attempt within the tolerances
            assert r.converged and r.pos_err <= 1e-6 and r.rot_err <= 1e-5 and r.restarts_used == r.attempts - 1, i
        else:
            assert r.stop_reason == "restarts-exhausted" and r.attempts == DEFAULT_RESTARTS + 1, (i, r.stop_reason)
        if not (pe <= SUCCESS_POS_M and re <= SUCCESS_ROT_RAD and robot.within_limits(r.q)):
            failed.append((i, r.status, f"{pe:.2e} m", f"{re:.2e} rad"))
    ok = N_POSES - len(failed)
    print(f"{name}: {ok}/{N_POSES} succeeded; stop reasons {dict(stops)}; statuses {dict(statuses)}")
    assert set(stops) <= set(STOP_REASONS)
    assert ok >= goal * N_POSES, (f"{name} ({robot.nv} joints): {ok}/{N_POSES} < {goal:.1%}", failed[:10])


@needs_kernel
def test_the_default_path_is_the_kernel(ur5):
    for T in _reachable(ur5, 20, 3):
        a, b = solve(ur5, T), solve(ur5, T, kernel="on")
        assert (a.status, a.stop_reason, a.attempts, a.iterations) == (b.status, b.stop_reason, b.attempts,
                                                                       b.iterations)
        assert np.array_equal(a.q, b.q)


@pytest.mark.parametrize("name", ["ur5", "so101"])
def test_numpy_path_defaults_solve_reachable_poses(name):
    """Without the kernel (kernel="off": the numpy reference, the same iteration), the same defaults: fewer poses,
    it is ~100x slower."""
    robot = robots.load(name)
    n = 100
    res = [solve(robot, T, kernel="off") for T in _reachable(robot, n, POSE_SEED + 1)]
    ok = sum(r.converged and r.pos_err <= 1e-6 and r.rot_err <= 1e-5 and robot.within_limits(r.q) for r in res)
    assert ok >= n - 1, ok
    assert all(r.stop_reason in STOP_REASONS for r in res)


def test_right_pinv_at_a_singular_point_ends_singular_instead_of_a_numpy_error(ur5):
    """UR5, 200 poses drawn with default_rng(1), method right-pinv from the middle (q = 0, a singular pose): the
    119th led to a Gram matrix J J^T whose smallest eigenvalue eigvalsh put just above the 1e-16 relative cutoff
    (8.9e-16 of 5.9) although the matrix was exactly singular, and numpy's LinAlgError "Singular matrix" came out
    of solve(). Now the closed form fails cleanly: SingularJacobianError inside, that attempt ends "singular"."""
    targets = _reachable(ur5, 200, 1)
    r = solve(ur5, targets[119], method="right-pinv", kernel="off", restarts=0)
    assert r.status == "singular" and not r.converged and r.attempts == 1
    assert np.all(np.isfinite(r.q)) and ur5.within_limits(r.q)
    one = Counter(solve(ur5, T, method="right-pinv", kernel="off", restarts=0).status for T in targets)
    assert one["singular"] >= 1 and sum(one.values()) == 200, one
    # at the defaults the restarts leave the singular start behind
    ok = sum(solve(ur5, T, method="right-pinv").converged for T in targets)
    assert ok >= 199, ok


def test_stop_reasons(arm7):
    T = _reachable(arm7, 1, 5)[0]
    r = solve(arm7, T)
    assert r.stop_reason == "converged" and r.converged and r.attempts == r.restarts_used + 1
    far = se3_from_pq([2.0, 0.0, 0.5], [0, 0, 0, 1])  # out of reach
    for kernel in ("auto", "off"):
        r = solve(arm7, far, restarts=3, kernel=kernel, max_iters=20)
        assert (r.stop_reason, r.attempts, r.converged) == ("restarts-exhausted", 4, False), kernel
        # a zero budget is spent by the first iteration of the first attempt, on either path
        r0 = solve(arm7, far, restarts=3, kernel=kernel, max_iters=20, time_budget=0.0)
        assert (r0.stop_reason, r0.attempts, r0.converged) == ("time-budget", 1, False), kernel
        assert (r0.status, r0.iterations) == ("time-budget", 1), kernel
        big = solve(arm7, far, restarts=3, kernel=kernel, max_iters=20, time_budget=1e9)
        assert (big.stop_reason, big.attempts) == ("restarts-exhausted", 4) and np.array_equal(big.q, r.q), kernel
    # a start that already meets the tolerances is converged, budget or not
    here = arm7.fk(arm7.middle())
    for kernel in ("auto", "off"):
        r = solve(arm7, here, kernel=kernel, time_budget=0.0)
        assert (r.status, r.stop_reason, r.attempts, r.iterations) == ("converged", "converged", 1, 0), kernel


def test_a_least_squares_optimum_above_the_tolerances_does_not_end_the_restarts():
    """A 5-joint arm and a 6-D pose it cannot reach (a reachable one turned by 0.36 rad): each attempt can only end
    at a least-squares optimum (|J^T e| <= tol_grad, status "converged" on a tall task), which may be a local one;
    so the restarts go on to the last and the smallest error among the converged attempts is returned."""
    robot = robots.load("so100")
    rng = np.random.default_rng(3)
    n_conv = 0
    for _ in range(5):
        T = robot.fk(robot.random_q(rng))
        T = pin.SE3(pin.exp3(np.array([0.0, 0.3, 0.2])) @ T.rotation, T.translation)
        r = solve(robot, T, restarts=5)
        assert (r.stop_reason, r.attempts) == ("restarts-exhausted", 6)
        assert r.pos_err > 1e-3
        n_conv += r.converged
    assert n_conv >= 3, n_conv


def test_bad_restarts_and_budget(arm7):
    from teleop.errors import InputError
    T = arm7.fk(arm7.middle())
    with pytest.raises(InputError, match="restarts"):
        solve(arm7, T, restarts=-1)
    with pytest.raises(InputError, match="time_budget"):
        solve(arm7, T, time_budget=-1.0)


def test_teleop_ik_and_bench_ik_take_solves_defaults(capsys):
    import json

    from teleop.cli import build_parser, main
    from teleop.ik.solve import OFFLINE_DAMPING

    a = build_parser().parse_args(["ik", "--target", "0.4 0.1 0.5 1 0 0 0"])
    assert (a.method, a.restarts, a.kernel, a.damping) == ("dls", None, "auto", OFFLINE_DAMPING)
    assert build_parser().parse_args(["bench", "ik"]).restarts is None
    assert main(["ik", "--target", "0.4 0.1 0.5 1 0 0 0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["stop_reason"], out["converged"]) == ("converged", True) and out["attempts"] >= 1


def test_bench_ik_defaults_are_solves_beside_placo_and_trac_ik(ur5):
    from teleop import bench
    from teleop.ik import tracik

    d = bench.bench_ik(ur5, n=3, progress=False)
    assert d["restarts"] == DEFAULT_RESTARTS
    expected = ({"dls", "dls (numpy)"} if K.available() else {"dls (numpy)"}) | {"placo"} | (
        {"trac-ik"} if tracik.available() else set())
    assert set(d["methods"]) == expected
    for name in expected - {"placo", "trac-ik"}:
        stops = d["methods"][name]["stop_reasons"]
        assert sum(stops.values()) == 3 and set(stops) <= set(STOP_REASONS), (name, stops)
