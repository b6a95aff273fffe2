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
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from teleop.errors import InputError, SingularJacobianError
from teleop.ik import kernel as kernel_mod
from teleop.linalg import COND_MAX
from teleop.ik.methods import StepState, check_fits, get_method
from teleop.ik.tasks import Task, make_task
from teleop.robot import Robot

MAX_HALVINGS = 20


@dataclass
class IKResult:
    q: np.ndarray
    converged: bool
    iterations: int          # iterations of all attempts together
    pos_err: float           # m
    rot_err: float           # rad
    grad_norm: float         # |J^T e| at q
    restarts_used: int       # attempts after the first
    status: str              # converged | max-iters | singular | stalled
    method: str = ""
    task: str = ""
    attempts: list = field(default_factory=list, repr=False)

    def as_dict(self) -> dict:
        return {"q": self.q.tolist(), "converged": self.converged, "iterations": self.iterations,
                "pos_err_m": self.pos_err, "rot_err_rad": self.rot_err, "grad_norm": self.grad_norm,
                "restarts_used": self.restarts_used, "status": self.status, "method": self.method,
                "task": self.task}


def solve(robot: Robot, target, method: str = "dls", task: str | Task = "pose", alpha: float | None = None,
          tol_pos: float = 1e-6, tol_rot: float = 1e-5, tol_grad: float = 1e-9, max_iters: int | None = None,
          restarts: int = 0, seed: int = 0, q0=None, max_step: float = 0.5, q_rest=None,
          state: StepState | None = None, kernel: str | bool = "off") -> IKResult:
    """Solve IK for `target` (pin.SE3 for "pose", a vector for the others) from q0 (default: the middle
    of the joint ranges), then from up to `restarts` random starts drawn with `seed`. Returns the first
    converged attempt, else the one with the smallest error.

    kernel: "off" (default: this module's numpy iteration, the reference), "on" or "auto" (the compiled
    kernel, teleop.ik.kernel, for the pose and position tasks without a posture term; the same iteration
    in C++, from the same starts)."""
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

        def kernel_attempt(q_init):
            r, q = ks.attempt(params, T, q_init)
            return IKResult(q=q, converged=r.converged, iterations=r.iterations, pos_err=r.pos_err,
                            rot_err=r.rot_err, grad_norm=r.grad_norm, restarts_used=0, status=r.status)

        best = run_restarts(robot, start, restarts, seed, kernel_attempt)
        best.method, best.task = m.name, tk.name
        return best

    def attempt(q_init):
        # gd-bb: on s^T y <= 0 jump to bb_alpha_max and let the line search below cut it back (SPG's rule)
        st = replace(base_state, bb_nonconvex_max=True)
        st.reset()
        return _attempt(robot, tk, tgt, m, st, q_init, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step,
                        q_rest, tall)

    best = run_restarts(robot, start, restarts, seed, attempt)
    best.method, best.task = m.name, tk.name
    return best


def run_restarts(robot: Robot, q_first, restarts: int, seed: int, attempt) -> IKResult:
    """attempt(q_start) -> IKResult from q_first, then from up to `restarts` configurations drawn uniformly
    within the limits with default_rng(seed): the first converged attempt, else the one with the smallest
    error; iterations summed over all attempts. Shared with placo's offline solve (same starts)."""
    rng = None  # made when a restart is needed (it costs more than a converged kernel solve)
    best, total = None, 0
    for i in range(restarts + 1):
        if i == 1:
            rng = np.random.default_rng(seed)
        res = attempt(q_first if i == 0 else robot.random_q(rng))
        total += res.iterations
        res.restarts_used = i
        if best is None or res.converged or (not best.converged and res.pos_err + res.rot_err <
                                              best.pos_err + best.rot_err):
            best = res
        if res.converged:
            break
    best.iterations = total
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


def _attempt(robot, tk, tgt, m, st, q, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step, q_rest, tall):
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
        except SingularJacobianError:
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
    pe, re = tk.errors(e)
    return IKResult(q=q, converged=status == "converged", iterations=it, pos_err=pe, rot_err=re,
                    grad_norm=float(np.linalg.norm(J.T @ e)), restarts_used=0, status=status)
