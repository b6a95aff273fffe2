"""One IK step per method of the lecture, all with the same signature, in a registry by name.

    dq = step(J, e, state, d_posture=None)

J is the task Jacobian (de/dq = -J), e = t - K(q) the task error, `state` a StepState (parameters and
the memory gd-bb needs), `d_posture` an optional tangent vector from q toward a rest configuration. The
caller applies q <- integrate(q, alpha * dq) and then calls ``state.took_step(s)`` with the tangent step
it really took (after clamping), which is what Barzilai-Borwein's s_k = q_k - q_{k-1} must be.

Methods (E(q) = 1/2 |e|^2, grad E = -J^T e):
- pinv        dq = J+ e, J+ by SVD with cutoff rcond (any shape)
- left-pinv   dq = (J^T J)^-1 J^T e (tall or square J)
- right-pinv  dq = J^T (J J^T)^-1 e (wide or square J)
- dls         dq = J^T (J J^T + lambda^2 I)^-1 e (any shape; robust near singularities), with
              lambda^2 = damping^2 + lm_weight * E (Sugihara's Levenberg-Marquardt damping: strong far
              from a solution or at an unreachable target, vanishing near a solution)
- transpose   dq = a_B J^T e with Buss's a_B = <e, J J^T e> / |J J^T e|^2 (or 1 with buss=False)
- gd          dq = -grad E = J^T e; the step size is the caller's constant alpha
- gd-bb       dq = -a_k grad E with a Barzilai-Borwein step size from s = q_k - q_{k-1} (the step really
              taken) and y = grad E_k - grad E_{k-1}. BB's two values are the lecture's a_S = s^T y / y^T y
              and a_L = s^T s / s^T y (a_S <= a_L; a_S / a_L = cos^2(s, y)). Each step takes (ABBmin, with
              the adaptive threshold of Bonettini-Zanella-Zanni's SGP):
                  cos^2(s, y) < tau:  a_k = min(a_S of the last bb_memory steps),  tau <- 0.9 tau
                  otherwise:          a_k = a_L,                                   tau <- 1.1 tau
              from tau = bb_tau0. s^T y <= 0 (no positive curvature along s): a_k = bb_alpha_max when
              bb_nonconvex_max (the offline solver, whose line search cuts it back: SPG's rule), else the
              previous a_k. a_0 = bb_alpha0; a_k is clamped to [bb_alpha_min, bb_alpha_max]; the memory
              (grad E_{k-1}, s, the last a_S values, tau, a_k) is reset on a new target (state.reset()).
Posture (redundant arms): pinv, left-pinv, right-pinv add (I - J+ J) w d_posture, the null-space
projection; dls adds (I - J# J) w d_posture with its damped inverse J# (nearly a projector where
sigma >> lambda). A regulariser form, min |J dq - e|^2 + lambda^2 |dq|^2 + w |dq - d|^2, was tried and
dropped: in the null space it moves w / (lambda^2 + w) of the way per step, so with lambda^2 ~ 1e-5 any
useful w pulls the arm half-way to rest every tick. transpose, gd and gd-bb ignore the posture term.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from teleop import linalg
from teleop.errors import InputError


MEMORY = {"memory": True}  # the metadata of a StepState field that is memory, not a parameter


@dataclass
class StepState:
    """Parameters of the step methods and the memory gd-bb keeps between steps (explicit, copyable)."""

    rcond: float = 1e-6            # pinv: singular values below rcond * w_max are treated as zero
    damping: float = 3e-3          # dls: lambda (task units: m and rad)
    lm_weight: float = 1.0         # dls: lambda^2 = damping^2 + lm_weight * E (Sugihara's LM damping)
    posture_weight: float = 0.0    # w, 0 disables the posture term
    buss: bool = True              # transpose: Buss's optimal step scale
    bb_alpha0: float = 0.5         # gd-bb: first step size
    bb_alpha_min: float = 1e-3
    bb_alpha_max: float = 1e8      # ~1/sigma_min^2 of a Jacobian with cond 1e4 (sigma_max ~ 1)
    bb_memory: int = 3             # gd-bb: a_k = min of the last bb_memory values of s^T y / y^T y ...
    bb_tau0: float = 0.5           # ... while cos^2(s, y) < tau (tau starts at bb_tau0)
    bb_nonconvex_max: bool = False  # s^T y <= 0: bb_alpha_max (needs a line search) instead of the last a_k
    # gd-bb's memory, not parameters (MEMORY: the kernel keeps it in its StepMemory, not its StepParams)
    g_prev: np.ndarray | None = field(default=None, repr=False, metadata=MEMORY)
    s_prev: np.ndarray | None = field(default=None, repr=False, metadata=MEMORY)
    bb_alpha: float | None = field(default=None, metadata=MEMORY)
    bb_short: tuple = field(default=(), metadata=MEMORY)  # the last values of s^T y / y^T y, oldest first
    bb_tau: float | None = field(default=None, metadata=MEMORY)

    def reset(self) -> None:
        """Forget the step history (on a new target)."""
        self.g_prev = self.s_prev = None
        self.bb_alpha = self.bb_tau = None
        self.bb_short = ()

    def took_step(self, s: np.ndarray) -> None:
        """The tangent step actually applied (q_k - q_{k-1}); only gd-bb uses it."""
        if self.g_prev is not None:
            self.s_prev = s


def _null_space_posture(Jp: np.ndarray, J: np.ndarray, state: StepState, d_posture) -> np.ndarray | float:
    if d_posture is None or state.posture_weight <= 0.0:
        return 0.0
    z = state.posture_weight * d_posture
    return z - Jp @ (J @ z)


def step_pinv(J, e, state, d_posture=None):
    Jp = linalg.pinv_svd(J, state.rcond)
    return Jp @ e + _null_space_posture(Jp, J, state, d_posture)


def step_left_pinv(J, e, state, d_posture=None):
    Jp = linalg.left_pinv(J)
    return Jp @ e + _null_space_posture(Jp, J, state, d_posture)


def step_right_pinv(J, e, state, d_posture=None):
    Jp = linalg.right_pinv(J)
    return Jp @ e + _null_space_posture(Jp, J, state, d_posture)


def step_dls(J, e, state, d_posture=None):
    lam2 = state.damping**2 + state.lm_weight * 0.5 * float(e @ e)
    Jd = linalg.damped(J, np.sqrt(lam2))
    return Jd @ e + _null_space_posture(Jd, J, state, d_posture)


def step_transpose(J, e, state, d_posture=None):
    g = J.T @ e
    if not state.buss:
        return g
    JJte = J @ g
    den = float(JJte @ JJte)
    return g * (float(e @ JJte) / den) if den > 0.0 else g


def step_gd(J, e, state, d_posture=None):
    return J.T @ e  # -grad E


def step_gd_bb(J, e, state, d_posture=None):
    g = -(J.T @ e)  # grad E
    a = state.bb_alpha if state.bb_alpha is not None else state.bb_alpha0
    if state.g_prev is not None and state.s_prev is not None:
        s, y = state.s_prev, g - state.g_prev
        sy, ss, yy = float(s @ y), float(s @ s), float(y @ y)
        if sy > 0.0 and yy > 0.0:
            a_short, a_long = sy / yy, ss / sy          # the lecture's formula, and BB's other one
            state.bb_short = (state.bb_short + (a_short,))[-state.bb_memory:]
            tau = state.bb_tau if state.bb_tau is not None else state.bb_tau0
            if a_short / a_long < tau:                  # cos^2(s, y): s far from an eigenvector
                a, state.bb_tau = min(state.bb_short), 0.9 * tau
            else:
                a, state.bb_tau = a_long, 1.1 * tau
        elif state.bb_nonconvex_max:
            a = state.bb_alpha_max
    a = min(max(a, state.bb_alpha_min), state.bb_alpha_max)
    state.bb_alpha = a
    state.g_prev = g
    state.s_prev = None
    return -a * g


@dataclass(frozen=True)
class Method:
    name: str
    step: Callable
    shapes: frozenset
    alpha: float          # the default partial-step factor
    max_iters: int        # the default iteration budget of an offline solve
    summary: str

    def accepts(self, shape: tuple[int, int]) -> bool:
        return linalg.shape_kind(shape) in self.shapes


_ALL = frozenset({"square", "tall", "wide"})
METHODS: dict[str, Method] = {m.name: m for m in (
    Method("pinv", step_pinv, _ALL, 1.0, 100, "Newton step with the SVD pseudo-inverse J+ (cutoff rcond)"),
    Method("left-pinv", step_left_pinv, frozenset({"square", "tall"}), 1.0, 100,
           "Newton step with the left pseudo-inverse (J^T J)^-1 J^T"),
    Method("right-pinv", step_right_pinv, frozenset({"square", "wide"}), 1.0, 100,
           "Newton step with the right pseudo-inverse J^T (J J^T)^-1"),
    Method("dls", step_dls, _ALL, 1.0, 100, "damped least squares J^T (J J^T + lambda^2 I)^-1"),
    Method("transpose", step_transpose, _ALL, 0.7, 5000, "Jacobian transpose J^T e, Buss's optimal step scale"),
    Method("gd", step_gd, _ALL, 1.0, 5000, "gradient descent on 1/2|e|^2 with constant alpha"),
    Method("gd-bb", step_gd_bb, _ALL, 1.0, 500, "gradient descent with Barzilai-Borwein step sizes"),
)}


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise InputError(f"unknown IK method {name!r}; methods are: {', '.join(METHODS)}") from None


def check_fits(method: Method, shape: tuple[int, int]) -> None:
    """InputError when the method cannot invert a Jacobian of this shape."""
    if not method.accepts(shape):
        kind = linalg.shape_kind(shape)
        raise InputError(f"method {method.name!r} does not fit a {shape[0]}x{shape[1]} ({kind}) Jacobian; "
                         f"it needs {' or '.join(sorted(method.shapes))}")


def methods_for(shape: tuple[int, int], names=None, skip=()) -> list[str]:
    """The named methods (a list, or "a,b"; default: every method that fits a J of this shape), checked
    to exist and to fit, each once, in the order given; names in `skip` (e.g. "placo") are left out."""
    if isinstance(names, str):
        names = [m.strip() for m in names.split(",") if m.strip()]
    names = [m for m in (list(names) if names else [m for m in METHODS if METHODS[m].accepts(shape)])
             if m not in skip]
    for name in names:
        check_fits(get_method(name), shape)
    return list(dict.fromkeys(names))
