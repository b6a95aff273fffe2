"""The compiled hot path: the controller tick, every step method and the offline solve in C++ on Pinocchio.

``teleop.ik.kernel._kernel`` is a nanobind extension built by ``pip install`` (scikit-build-core,
teleop/ik/kernel/CMakeLists.txt; module.cpp, the bind_*.cpp and the algorithm headers they bind). It builds its
own Pinocchio model from the URDF text (pinocchio::urdf::buildModelFromXML) and reduces it with the joints and
reference q that teleop.robot.Robot locked, so no object crosses between the two binding systems and both
models agree by construction.

The numpy code (teleop.ik.methods, teleop.ik.solve, teleop.control.controller) stays the reference: the
kernel mirrors it operation for operation, except where the maths is computed another way on purpose:
- pinv's W+ comes from a one-sided (Hestenes) Jacobi SVD of J, not LAPACK's divide and conquer: it is
  relatively accurate for the small singular values, which the eigenvalues of J J^T are not (cond^2).
- the closed forms solve with an LU factorisation instead of forming the inverse.
tests/equivalence/test_kernel.py checks every method per call on identical inputs, and the tick and the solve end to end.
Beside the IK: the compiled shaping (shaping.hpp, shaping_bind.cpp), the whole replay/live chain (Pipeline,
SimArm, the log row), and for the logs (frames.cpp) the MCAP sink's frame assembler (FrameEncoder) and a
CRC-32 by carry-less multiplication (crc32, CRC32_CLMUL), each held to its Python/zlib reference by tests; and the
native loop thread (NativeLoop, loop.hpp: the live run's cycle without the GIL, teleop.control.native_loop).

Choosing the path: ``resolve("auto" | "on" | "off")``. The environment variable TELEOP_NO_KERNEL=1 hides the
compiled module (the numpy path then runs, as after a failed build). "auto" takes the kernel when it imports and otherwise
says once, on stderr, that the numpy path is used; "on" insists (a clear error when it is missing).

The package's TELEOP_* switches are read here and nowhere else: TELEOP_NO_KERNEL once, at import (NO_KERNEL: it
decides whether the module loads); the four that take the Python or numpy path of a part that the kernel also
runs, when that part is set up (replay_python(), pipeline_python(), loop_python(), mcap_numpy(): a run, or a test, may set them
after this module is imported).
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from teleop.errors import InputError
from teleop.ik.methods import StepState

# TELEOP_NO_KERNEL set (not empty, not "0"): hide the compiled module, as a failed build would
NO_KERNEL = os.environ.get("TELEOP_NO_KERNEL", "") not in ("", "0")


def replay_python() -> bool:
    """TELEOP_REPLAY_PYTHON=1: `teleop replay` runs the tick-by-tick Python loop, not the kernel's Pipeline.run."""
    return os.environ.get("TELEOP_REPLAY_PYTHON") == "1"


def pipeline_python() -> bool:
    """TELEOP_PIPELINE_PYTHON=1: teleop.control.pipeline.make_pipeline never takes the compiled Pipeline."""
    return os.environ.get("TELEOP_PIPELINE_PYTHON") == "1"


def loop_python() -> bool:
    """TELEOP_LOOP_PYTHON=1: `teleop run` ticks in the Python FixedRateLoop (the reference), not the native loop
    thread (teleop.control.native_loop)."""
    return os.environ.get("TELEOP_LOOP_PYTHON") == "1"


def mcap_numpy() -> bool:
    """TELEOP_MCAP_NUMPY=1: the MCAP sink's encoder="auto" takes the numpy encoder, not the compiled one."""
    return os.environ.get("TELEOP_MCAP_NUMPY") == "1"


if NO_KERNEL:
    _kernel = None
    UNAVAILABLE: str | None = "TELEOP_NO_KERNEL is set"
else:
    try:
        from teleop.ik.kernel import _kernel
        UNAVAILABLE = None
    except ImportError as exc:  # not built (TELEOP_KERNEL=OFF, a failed build) or not loadable
        _kernel = None
        UNAVAILABLE = f"{type(exc).__name__}: {exc}"

CHOICES = ("auto", "on", "off")
# the step parameters: StepState's fields but its memory (gd-bb's, kept in the kernel's StepMemory); the kernel's
# StepParams holds each by name (tests/unit/test_params_declared_once.py)
STEP_FIELDS = tuple(f.name for f in dataclasses.fields(StepState) if not f.metadata.get("memory"))
_said = False


def available() -> bool:
    return _kernel is not None


def say_unavailable_once(stream=None) -> None:
    """Print, once per process, that the kernel is missing and the numpy path runs."""
    global _said
    if _said or _kernel is not None:
        return
    _said = True
    print(f"teleop: the compiled IK kernel is not available ({UNAVAILABLE}); running on the numpy path",
          file=stream or sys.stderr, flush=True)


def resolve(choice: str | bool | None) -> bool:
    """True when the kernel is to be used for this choice ("auto", "on", "off"; True/False/None too)."""
    if choice is None or choice is False or choice == "off":
        return False
    if choice is True or choice == "on":
        if _kernel is None:
            raise InputError(f"the compiled IK kernel was asked for (kernel = \"on\") but is not available: "
                             f"{UNAVAILABLE}. Reinstall with `pip install -e .` (a C++17 compiler is needed), or "
                             "use kernel = \"auto\" or \"off\"")
        return True
    if choice == "auto":
        if _kernel is None:
            say_unavailable_once()
        return _kernel is not None
    raise InputError(f"kernel must be one of {', '.join(CHOICES)}, got {choice!r}")


def has_method(name: str) -> bool:
    """Whether the kernel implements this step method (a method registered in Python only does not)."""
    return _kernel is not None and name in _kernel.METHODS


def path_name(use_kernel: bool) -> str:
    """The IK code path as written into a log's fingerprint."""
    return "compiled" if use_kernel else "numpy"


def robot_args(robot) -> tuple:
    """(urdf_xml, locked joint names, full-model reference q, ee frame) for the kernel's constructors."""
    from teleop.robot import strip_urdf
    return (strip_urdf(robot.urdf_text), list(robot.locked), np.ascontiguousarray(robot.q_ref_full, float),
            robot.ee_frame)


def _need():
    if _kernel is None:
        raise InputError(f"the compiled IK kernel is not available: {UNAVAILABLE}")
    return _kernel


def step_params(state) -> "object":
    """The kernel's step parameters of a StepState.

    Args:
        state: a teleop.ik.methods.StepState (its parameters are read; its gd-bb memory is not).

    Returns:
        A ``_kernel.StepParams`` holding every STEP_FIELDS value by name (rcond and the bb_ bounds unit-free,
        damping in the task's units, m and rad).
    """
    k = _need()
    p = k.StepParams()
    for name in STEP_FIELDS:
        setattr(p, name, getattr(state, name))
    return p


def kernel_robot(robot):
    return _need().Robot(*robot_args(robot))


class Solver:
    """The offline solve (teleop.ik.solve.solve) in C++ for the pose and position tasks: same iteration, same
    active set and halving, same restarts (the same random starts, drawn lazily with default_rng(seed))."""

    TASKS = {"pose": 0, "position": 1}

    def __init__(self, robot):
        k = _need()
        self.robot = robot
        xml, lock, q_ref, ee = robot_args(robot)
        self._s = k.Solver(xml, lock, q_ref, ee, np.ascontiguousarray(robot.lower, float),
                           np.ascontiguousarray(robot.upper, float),
                           [int(i) for i in robot.limit_q_idx], [int(i) for i in robot.limit_v_idx])
        self._q = np.empty(robot.nq)
        self._T = np.eye(4)
        self._params = {}

    def params(self, method: str, task: str, alpha: float, tol_pos: float, tol_rot: float, tol_grad: float,
               max_iters: int, max_step: float, state):
        key = (method, task, alpha, tol_pos, tol_rot, tol_grad, max_iters, max_step,
               None if state is None else tuple(getattr(state, n) for n in STEP_FIELDS))
        p = self._params.get(key)
        if p is None:
            k = _kernel
            p = k.SolveParams()
            p.method, p.task = k.method_id(method), self.TASKS[task]
            p.alpha, p.tol_pos, p.tol_rot, p.tol_grad = alpha, tol_pos, tol_rot, tol_grad
            p.max_iters, p.max_step = int(max_iters), float(max_step)
            # as solve(): gd-bb jumps to bb_alpha_max on s^T y <= 0 and the line search cuts it back
            sp = step_params(state or StepState())
            sp.bb_nonconvex_max = True
            p.step = sp
            self._params[key] = p
        return p

    def attempt(self, params, T_target: np.ndarray, q_start: np.ndarray):
        """One attempt from q_start: (kernel SolveResult, q)."""
        r = self._s.solve(params, T_target, q_start.reshape(1, -1), self._q)
        return r, self._q.copy()


def target_matrix(task: str, target) -> np.ndarray:
    """The 4 x 4 homogeneous target of a validated pose (pin.SE3) or position (3-vector) target."""
    if task == "pose":
        return np.ascontiguousarray(target.homogeneous)
    T = np.eye(4)
    T[:3, 3] = target
    return T

