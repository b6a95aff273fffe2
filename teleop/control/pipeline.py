"""One tick of the whole chain, shared by the live run, the tests and (later) replay:
target -> reference shaping -> Controller.tick -> simulated arm. No clock: t is an argument."""

from __future__ import annotations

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
