"""One tick of the whole chain, shared by the live run, the tests and (later) replay:
target -> reference shaping -> Controller.tick -> simulated arm. No clock: t is an argument."""

from __future__ import annotations

import numpy as np

from teleop.control.controller import HALT, Controller
from teleop.control.shaping import DEFAULT_CONFIG, ShapingConfig, ShapingState, shape
from teleop.sim import SimulatedArm


class Pipeline:
    """Holds the explicit states (shaping, controller) and the simulated arm.

    While the controller is halted the shaping restarts from each new target (a fresh ShapingState), so
    that resuming is judged on the target itself and tracking resumes from it, never from a reference
    interpolated toward an old, refused target (which would be a lurch). It restarts too when a relative
    (clutch) target comes from a new session or after a mode change: poses of another device or mode are
    not comparable, so the reference must not slide from the old one to it while the clutch captures it.
    """

    def __init__(self, controller: Controller, arm: SimulatedArm, shaping: ShapingConfig = DEFAULT_CONFIG):
        self.controller, self.arm, self.shaping_config = controller, arm, shaping
        self.shaping = ShapingState()
        self.state = controller.initial_state()
        self.q = arm.q

    def step(self, target, t: float):
        """(reference, q_command, status) of the tick at time t (s); the arm has moved afterwards."""
        if target is not None:
            old = self.shaping.newest
            if self.state.mode == HALT or (target.mode == "relative" and old is not None and
                                           (target.session != old.session or target.mode != old.mode)):
                self.shaping = ShapingState()
        self.shaping, ref = shape(self.shaping, target, t, self.shaping_config)
        self.state, q_cmd, status = self.controller.tick(self.state, self.q, ref, t)
        self.q = self.arm.step(q_cmd)
        return ref, q_cmd, status


def kernel_pipeline(controller: Controller, arm: SimulatedArm, shaping: ShapingConfig = DEFAULT_CONFIG):
    """(a kernel Pipeline for the controller's compiled tick, set up from the Python SimulatedArm `arm` (its
    constants and state: the compiled arm starts where it is) and the shaping config; the row dtype's field
    offsets in ROW_FIELDS order; the row template (schema.empty_row with the method) as bytes; the row dtype).
    set_rows is the caller's. Raises teleop.errors.InputError for a shaping option the compiled shaping lacks."""
    from teleop.control.shaping_kernel import params_of
    from teleop.ik.methods import METHODS
    from teleop.schema import empty_row, row_dtype

    robot, k = controller.robot, controller.kernel._kernel
    pl = k.Pipeline(controller.kernel.k, params_of(shaping))
    if hasattr(arm, "kernel_args"):  # a physics arm (teleop.physics.MujocoArm): MuJoCo stepped from C++
        pl.set_physics(*arm.kernel_args())
    else:
        pl.set_sim(arm.dt, arm.beta, arm._v_max, arm._dv, arm._lower, arm._upper, arm._inv_c, arm._adt,
                   np.ascontiguousarray(arm._lim_lower, float), np.ascontiguousarray(arm._lim_upper, float),
                   [int(i) for i in arm._lim_q], [int(i) for i in arm._lim_v], arm.q, arm._v, arm._q_cmd_prev)
    template = empty_row(robot.nq, robot.nv)
    template["method"] = list(METHODS).index(controller.p.method)
    dt = row_dtype(robot.nq, robot.nv)
    return pl, [dt.fields[f][1] for f in k.ROW_FIELDS], template.tobytes(), dt


class _Applied:
    """What the live loop reads of a compiled tick's reference: new_target and receive_time_s (one object,
    updated every tick)."""

    __slots__ = ("new_target", "receive_time_s")


class CompiledPipeline:
    """Pipeline on the C++ kernel (teleop.ik.kernel's Pipeline): the compiled shaping, the kernel's tick and the
    simulated arm in one call a tick, the same bits as Pipeline with the same controller
    (tests/equivalence/test_kernel_pipeline.py). ``step(target, t) -> (applied, q_command, status)`` where `applied` carries
    only the reference's new_target and receive_time_s (the same object every tick, overwritten); ``state`` is the controller's KernelState (live: its
    inhibit can be set); ``rows(nq, nv, method)`` a RowFiller stand-in writing the log row in C++. The arm object
    handed in gives the initial state and constants; it is not stepped (``q`` is the compiled arm's)."""

    def __init__(self, controller: Controller, arm: SimulatedArm, shaping: ShapingConfig = DEFAULT_CONFIG):
        from teleop.control.controller import KernelState, Status
        from teleop.control.shaping_kernel import MODES

        self.controller, self.arm = controller, arm
        self._pl, offsets, template, _ = kernel_pipeline(controller, arm, shaping)
        self._pl.set_rows(offsets, template, 0.0, 0)
        self.state = KernelState(self._pl.state)
        self._statuses = tuple(Status)
        self._modes = MODES
        self._sessions: dict = {}
        self._tick, self._tick_target = self._pl.tick, self._pl.tick_target
        self._applied = _Applied()

    @property
    def q(self) -> np.ndarray:
        return self._pl.q

    def step(self, target, t: float):
        if target is None:
            q_cmd, code, new, recv = self._tick(t)
        else:
            sid = self._sessions.get(target.session)
            if sid is None:
                from teleop.schema import SESSION_BYTES
                sid = self._sessions[target.session] = self._pl.add_session(target.session.encode()[:SESSION_BYTES])
            q_cmd, code, new, recv = self._tick_target(
                t, float(target.receive_time_s), int(target.seq), sid, self._modes.get(target.mode, len(self._modes)),
                bool(target.engaged), np.ascontiguousarray(target.position_m, float),
                np.ascontiguousarray(target.quat_xyzw, float))
        a = self._applied
        a.new_target, a.receive_time_s = new, recv
        return a, q_cmd, self._statuses[code]

    def rows(self) -> "_CompiledRows":
        return _CompiledRows(self)


class _CompiledRows:
    """RowFiller's interface over the compiled pipeline: fill() writes the last tick's row in C++."""

    def __init__(self, pipe: CompiledPipeline):
        from teleop.schema import empty_row

        self._pl = pipe._pl
        self.row = empty_row(pipe.controller.robot.nq, pipe.controller.robot.nv)
        self._t0 = (0.0, 0)

    t0_mono = property(lambda self: self._t0[0], lambda self, v: self._set_t0(v, self._t0[1]))
    t0_ns = property(lambda self: self._t0[1], lambda self, v: self._set_t0(self._t0[0], v))

    def _set_t0(self, mono: float, ns: int) -> None:
        self._t0 = (float(mono), int(ns))
        self._pl.set_t0(*self._t0)

    def fill(self, tick, deadline_index, deadline_s, lateness_s, compute_s, target, ref, st, q, q_cmd, status):
        self._pl.fill_row(self.row, tick, deadline_index, deadline_s, lateness_s, compute_s)
        return self.row


def compiled_arm(arm) -> bool:
    """Whether the compiled chain has a C++ twin of `arm`: the kinematic SimulatedArm, or a physics arm that says
    so (teleop.physics.MujocoArm.kernel_ready)."""
    return type(arm) is SimulatedArm or bool(getattr(arm, "kernel_ready", lambda: False)())


def make_pipeline(controller: Controller, arm: SimulatedArm, shaping: ShapingConfig = DEFAULT_CONFIG):
    """CompiledPipeline where the controller runs on the kernel, the arm has a C++ twin (compiled_arm: the
    kinematic SimulatedArm, or MuJoCo stepped through its C API) and the compiled shaping has every option set
    (TELEOP_PIPELINE_PYTHON=1: never), else Pipeline. Both give the same bits."""
    from teleop.errors import TeleopError
    from teleop.ik import kernel as kernel_mod

    if controller.kernel is not None and not kernel_mod.pipeline_python() and compiled_arm(arm):
        try:
            return CompiledPipeline(controller, arm, shaping)
        except (TeleopError, AttributeError):
            pass
    return Pipeline(controller, arm, shaping)
