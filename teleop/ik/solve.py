"""Offline IK: iterate one method's partial steps to convergence, with seeded random restarts.

Each iteration: e, J at q; stop if converged; dq = method(J, e); the step alpha*dq is scaled down to at
most `max_step` rad (or m) per joint, applied with integrate() and clamped into the joint limits; joints
the step would push through a limit are taken out of J and the step recomputed (an active set). gd-bb
instead takes a projected gradient step: joints held at a limit are taken out of J before its one step
call (so its Barzilai-Borwein memory sees one function), the others are clamped onto a limit they would
cross. If the error E = 1/2|e|^2 grew, the step is halved (up to 20 times) before it is accepted; gd-bb,
non-monotone by design, is only held to E <= max of its last 10 values (Grippo-Lampariello-Lucidi), and
on s^T y <= 0 it tries bb_alpha_max, cut back by this search (the SPG rule). If no halving descends (near
a singularity the Newton direction is dominated by 1/sigma_min), one steepest-descent step (J^T e,
Buss-scaled) is tried; if that fails too the attempt ends "stalled" (a local stationary point). A closed
form that meets a singular Jacobian raises SingularJacobianError inside; that attempt ends "singular".

Converged: position error <= tol_pos and rotation error <= tol_rot; for a tall task (fewer joints than
task rows: F(q) = 0 has no exact solution in general) also the least-squares optimum |J^T e| <= tol_grad.

Defaults (docs/METHODS.md, "The offline solver"): the compiled kernel where it is built (kernel="auto"), dls with
the damping floor OFFLINE_DAMPING, and DEFAULT_RESTARTS seeded random restarts that stop at the first attempt within
the tolerances (a least-squares optimum above them, on a tall task, does not stop them: it may be a local one). An
optional time_budget (s) is checked before each restart and after each iteration (in the kernel too). The result's
stop_reason says why the solve stopped: STOP_REASONS.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from teleop.errors import InputError, SingularJacobianError
from teleop.ik import kernel as kernel_mod
from teleop.linalg import COND_MAX
from teleop.ik.methods import StepState, check_fits, get_method
from teleop.ik.tasks import Task, make_task
from teleop.robot import Robot

MAX_HALVINGS = 20
# Restarts after the first attempt, by default. Measured (docs/BENCHMARKS.md, "Offline IK on every preset"): on
# 6 x 1000 random reachable poses per preset, 20 restarts leave up to 0.4 % of a 6-joint arm's poses and 0.7 % of a
# 5-joint arm's unsolved (the goals: 0.5 % and 1 %), 30 restarts at most 0.2 % and 0.4 %; only the unsolved poses
# pay for the count (a solved pose stops at its first converged attempt: 1.1-2.0 attempts on average, 1 at the median).
DEFAULT_RESTARTS = 30
# dls's damping floor offline (StepState.damping, the controller's default, is 3e-3): near a solution the LM term
# vanishes and the floor alone damps; with 3e-3 a solution where sigma_min ~ 1e-3 (a UR wrist nearly aligned)
# gains only sigma^2 / (sigma^2 + lambda^2) ~ 10 % a step and 100 iterations end near 1e-5 m (max-iters, on 0.4 % of
# the UR poses); with 1e-4 it converges as Gauss-Newton. Offline every step is bounded (max_step, the halving).
OFFLINE_DAMPING = 1e-4
# Why a solve stopped (IKResult.stop_reason): an attempt met the tolerances (the first one is returned); all
# 1 + restarts attempts ran without (the best one is returned); the time budget ran out first.
STOP_REASONS = ("converged", "restarts-exhausted", "time-budget")


@dataclass
class IKResult:
    q: np.ndarray
    converged: bool
    iterations: int          # iterations of all attempts together
    pos_err: float           # m
    rot_err: float           # rad
    grad_norm: float         # |J^T e| at q
    restarts_used: int       # the returned attempt's index (attempts before it)
    status: str              # the returned attempt's: converged | max-iters | singular | stalled | time-budget
    method: str = ""
    task: str = ""
    attempts: int = 1        # attempts run (1 + restarts when none met the tolerances)
    stop_reason: str = ""    # why the solve stopped: converged | restarts-exhausted | time-budget (STOP_REASONS)

    def as_dict(self) -> dict:
        return {"q": self.q.tolist(), "converged": self.converged, "iterations": self.iterations,
                "pos_err_m": self.pos_err, "rot_err_rad": self.rot_err, "grad_norm": self.grad_norm,
                "restarts_used": self.restarts_used, "attempts": self.attempts, "stop_reason": self.stop_reason,
                "status": self.status, "method": self.method, "task": self.task}


def solve(robot: Robot, target, method: str = "dls", task: str | Task = "pose", alpha: float | None = None,
          tol_pos: float = 1e-6, tol_rot: float = 1e-5, tol_grad: float = 1e-9, max_iters: int | None = None,
          restarts: int | None = None, seed: int = 0, q0=None, max_step: float = 0.5, q_rest=None,
          state: StepState | None = None, kernel: str | bool = "auto",
          time_budget: float | None = None) -> IKResult:
    """Solve IK for `target` (pin.SE3 for "pose", a vector for the others) from q0 (default: the middle
    of the joint ranges), then from up to `restarts` (default DEFAULT_RESTARTS) random starts drawn with `seed`.
    Returns the first attempt within the tolerances, else the best one (converged first, then the smallest
    error); `stop_reason` says which (STOP_REASONS).

    kernel: "auto" (default: the compiled kernel, teleop.ik.kernel, when it is built, for the pose and position
    tasks without a posture term: the same iteration in C++, from the same starts; else numpy, said once on
    stderr), "on" (insist) or "off" (this module's numpy iteration, the reference).
    state: the step parameters (default StepState(damping=OFFLINE_DAMPING)).
    time_budget: s, or None (no limit): no restart starts once it is spent, and an attempt stops after the
    iteration that spends it (status "time-budget"), so a solve overruns it by at most one iteration (the first
    attempt always makes one). Never needed for the success rates (docs/METHODS.md)."""
    t_start = time.perf_counter()
    restarts = DEFAULT_RESTARTS if restarts is None else restarts
    if isinstance(restarts, bool) or not isinstance(restarts, (int, np.integer)) or restarts < 0:
        raise InputError(f"restarts must be a whole number >= 0, got {restarts!r}")
    if time_budget is not None and not (isinstance(time_budget, (int, float)) and time_budget >= 0.0
                                        and math.isfinite(time_budget)):
        raise InputError(f"time_budget must be a number of seconds >= 0 (or None), got {time_budget!r}")
    deadline = None if time_budget is None else t_start + float(time_budget)
    state = StepState(damping=OFFLINE_DAMPING) if state is None else state
    tk = make_task(task)
    m = get_method(method)
    tgt = tk.target(target)
    shape = (tk.dim, robot.nv)
    check_fits(m, shape)
    alpha = m.alpha if alpha is None else float(alpha)
    if not (alpha > 0.0 and np.isfinite(alpha)):
        raise InputError(f"alpha must be a positive number, got {alpha}")
    max_iters = m.max_iters if max_iters is None else int(max_iters)
    base_state = state or StepState()
    q_rest = None if q_rest is None else robot.check_q(q_rest)
    start = robot.check_q(robot.middle() if q0 is None else q0)
    tall = tk.dim > robot.nv
    if q_rest is None and tk.name in ("pose", "position") and kernel_mod.resolve(kernel):
        ks = _kernel_solver(robot)
        params = ks.params(m.name, tk.name, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step, state)
        T = kernel_mod.target_matrix(tk.name, tgt)

        timed_kernel = hasattr(params, "budget_s")  # a kernel built before the time budget checks between attempts

        def kernel_attempt(q_init):
            if timed_kernel:
                params.budget_s = math.inf if deadline is None else max(0.0, deadline - time.perf_counter())
            r, q = ks.attempt(params, T, q_init)
            return IKResult(q=q, converged=r.converged, iterations=r.iterations, pos_err=r.pos_err,
                            rot_err=r.rot_err, grad_norm=r.grad_norm, restarts_used=0, status=r.status)

        best = run_restarts(robot, start, int(restarts), seed, kernel_attempt, tol_pos, tol_rot, deadline)
        best.method, best.task = m.name, tk.name
        return best

    def attempt(q_init):
        # gd-bb: on s^T y <= 0 jump to bb_alpha_max and let the line search below cut it back (SPG's rule)
        st = replace(base_state, bb_nonconvex_max=True)
        st.reset()
        return _attempt(robot, tk, tgt, m, st, q_init, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step,
                        q_rest, tall, deadline)

    best = run_restarts(robot, start, int(restarts), seed, attempt, tol_pos, tol_rot, deadline)
    best.method, best.task = m.name, tk.name
    return best


def run_restarts(robot: Robot, q_first, restarts: int, seed: int, attempt, tol_pos: float | None = None,
                 tol_rot: float | None = None, deadline: float | None = None) -> IKResult:
    """attempt(q_start) -> IKResult from q_first, then from up to `restarts` configurations drawn uniformly
    within the limits with default_rng(seed), until an attempt is converged and within (tol_pos, tol_rot) (on a
    tall task a least-squares optimum above them is converged but may be a local one: the restarts go on). Returns
    that attempt, else the best one (converged first, then the smallest pos_err + rot_err), with iterations
    summed over all attempts, `attempts` and `stop_reason` (STOP_REASONS). `deadline` (time.perf_counter): no
    restart starts at or after it. Shared with placo's offline solve (same starts)."""
    rng = None  # made when a restart is needed (it costs more than a converged kernel solve)
    best, total, stop, n = None, 0, "restarts-exhausted", 0
    for i in range(restarts + 1):
        if i >= 1 and deadline is not None and time.perf_counter() >= deadline:
            stop = "time-budget"
            break
        if i == 1:
            rng = np.random.default_rng(seed)
        res = attempt(q_first if i == 0 else robot.random_q(rng))
        n += 1
        total += res.iterations
        res.restarts_used = i
        if best is None or (not res.converged, res.pos_err + res.rot_err) < (not best.converged,
                                                                             best.pos_err + best.rot_err):
            best = res
        if res.converged and (tol_pos is None or res.pos_err <= tol_pos) and (tol_rot is None or
                                                                              res.rot_err <= tol_rot):
            best, stop = res, "converged"
            break
        if res.status == "time-budget":
            stop = "time-budget"
            break
    best.iterations = total
    best.attempts, best.stop_reason = n, stop
    return best


def _kernel_solver(robot: Robot):
    """The robot's kernel Solver, made once and kept on the robot."""
    ks = getattr(robot, "_kernel_solver", None)
    if ks is None:
        ks = robot._kernel_solver = kernel_mod.Solver(robot)
    return ks


def _limited_step(robot, m, st, J, e, q, d_post, alpha, max_step):
    """alpha * step, scaled to |dq|_inf <= max_step, with the joints it would push through a limit
    taken out (their columns of J zeroed, the step recomputed: an active set), while that leaves J's rank
    intact for the closed forms. None when the step is not finite."""
    blocked = None
    Jw = J
    while True:
        dq = _bounded(alpha * m.step(Jw, e, st, d_post), max_step)
        if dq is None:
            return None
        if robot.limit_q_idx.size == 0:
            return dq
        qn = robot.integrate(q, dq)[robot.limit_q_idx]
        hit = ((qn < robot.lower[robot.limit_q_idx]) & (dq[robot.limit_v_idx] < 0)) | \
              ((qn > robot.upper[robot.limit_q_idx]) & (dq[robot.limit_v_idx] > 0))
        new = hit if blocked is None else hit & ~blocked
        if not new.any():
            return dq
        blocked = new if blocked is None else blocked | new
        Jtry = J.copy()
        Jtry[:, robot.limit_v_idx[blocked]] = 0.0
        if m.name in ("left-pinv", "right-pinv") and np.linalg.cond(Jtry) > COND_MAX:
            return dq  # the closed form would be singular without these joints: clamp instead
        Jw = Jtry


def _projected_gradient_step(robot, m, st, J, e, q, alpha, max_step):
    """gd-bb's step with joint limits: a projected gradient. A joint held at a limit (q_i on it, -grad E_i
    pointing out) is taken out of J before the one call of the step, so the gradient the Barzilai-Borwein
    memory sees is the projected gradient, the same function from one iteration to the next (the active
    set of _limited_step calls the step again with a changing set and mixed BB's s/y pairs: its a_k fell
    to bb_alpha_min at a limit). A joint the step would carry past a limit is clamped onto it by the
    caller (the projection), so s, the step really taken, is reported after clamping."""
    Jw = J
    if robot.limit_q_idx.size:
        iq = robot.limit_q_idx
        qa, d = q[iq], (J.T @ e)[robot.limit_v_idx]  # d = -grad E, the direction of the step
        held = ((qa <= robot.lower[iq]) & (d < 0)) | ((qa >= robot.upper[iq]) & (d > 0))
        if held.any():
            Jw = J.copy()
            Jw[:, robot.limit_v_idx[held]] = 0.0
    return _bounded(alpha * m.step(Jw, e, st, None), max_step)


def _bounded(dq: np.ndarray, max_step: float) -> np.ndarray | None:
    """dq scaled down to |dq|_inf <= max_step, or None when it is not finite."""
    big = float(np.max(np.abs(dq))) if dq.size else 0.0
    if not np.isfinite(big):
        return None
    if big > max_step:
        dq *= max_step / big
    return dq


def _descend(robot, measure, q, dq, bound):
    """Halve dq until E at the new (clamped) q is <= bound; returns (q, e, J, E) of the last try."""
    for _ in range(MAX_HALVINGS + 1):
        q_new = robot.clamp(robot.integrate(q, dq))
        e_new, J_new = measure(q_new)
        E_new = 0.5 * float(e_new @ e_new)
        if E_new <= bound:
            break
        dq = 0.5 * dq
    return q_new, e_new, J_new, E_new


def _attempt(robot, tk, tgt, m, st, q, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step, q_rest, tall,
             deadline=None):
    def measure(q):
        T, Jl = robot.fk_jacobian(q)
        e, J = tk.evaluate(T, Jl, tgt)
        return e, J

    e, J = measure(q)
    E = 0.5 * float(e @ e)
    recent = deque([E], maxlen=10)
    status, it = "max-iters", 0
    while True:
        pe, re = tk.errors(e)
        g = J.T @ e
        if (pe <= tol_pos and re <= tol_rot) or (tall and float(np.linalg.norm(g)) <= tol_grad):
            status = "converged"
            break
        if it >= max_iters:
            break
        d_post = None if q_rest is None else robot.difference(q, q_rest)
        try:
            if m.name == "gd-bb":
                dq = _projected_gradient_step(robot, m, st, J, e, q, alpha, max_step)
            else:
                dq = _limited_step(robot, m, st, J, e, q, d_post, alpha, max_step)
        except (SingularJacobianError, np.linalg.LinAlgError):  # a closed form at a singular J: no numpy error out
            status = "singular"
            break
        if dq is None:
            status = "stalled"
            break
        bound = max(recent) if m.name == "gd-bb" else E
        q_new, e_new, J_new, E_new = _descend(robot, measure, q, dq, bound)
        if E_new > bound:
            # No descent along the method's direction (near a singularity the Newton direction is
            # dominated by 1/sigma_min): fall back to the steepest-descent direction J^T e once.
            g = J.T @ e
            JJg = J @ g
            den = float(JJg @ JJg)
            dq = g * (float(e @ JJg) / den if den > 0.0 else 1.0)
            big = float(np.max(np.abs(dq))) if dq.size else 0.0
            if big > max_step:
                dq *= max_step / big
            q_new, e_new, J_new, E_new = _descend(robot, measure, q, dq, bound)
        it += 1
        if E_new > bound:  # no descent even along the gradient: a local stationary point
            status = "stalled"
            break
        st.took_step(robot.difference(q, q_new))
        q, e, J, E = q_new, e_new, J_new, E_new
        recent.append(E)
        if deadline is not None and time.perf_counter() >= deadline:
            pe, re = tk.errors(e)
            g = J.T @ e
            if not ((pe <= tol_pos and re <= tol_rot) or (tall and float(np.linalg.norm(g)) <= tol_grad)):
                status = "time-budget"
                break
    pe, re = tk.errors(e)
    return IKResult(q=q, converged=status == "converged", iterations=it, pos_err=pe, rot_err=re,
                    grad_norm=float(np.linalg.norm(J.T @ e)), restarts_used=0, status=status)
