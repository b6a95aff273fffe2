"""teleop: real-time teleoperation of a simulated arm with numerical IK on Pinocchio Jacobians.

The public names (``__all__``), imported on first use so that ``import teleop`` (and the CLI's start-up) stays
cheap: the robot model (Robot, load_preset), the offline IK (solve, IKResult), the live chain (ShapingConfig,
Controller, ControllerParams, Status, Pipeline, SimulatedArm, FixedRateLoop, Target, Config, run), the logs
(Recorder, load_log, Log), the reports (Report, the base of the declared reports; RunSummary, ReplayReport,
CompareResult: what run, replay and compare return) and the errors. Each subpackage exports its own:
teleop.ik, teleop.control, teleop.record, teleop.sources, teleop.net.

Replaying and comparing are ``teleop.replay.replay(log)`` and ``teleop.compare.compare(...)``: their modules bear
the functions' names, so the functions are not exported here (an import of the module would rebind the name).
"""

from teleop._exports import lazy_exports
from teleop.errors import ConfigError, InputError, RobotModelError, SingularJacobianError, TeleopError

__version__ = "0.1.0"

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.robot": ("Robot",),
    "teleop.robots": ("load_preset",),
    "teleop.ik.solve": ("solve", "IKResult"),
    "teleop.control.shaping": ("ShapingConfig",),
    "teleop.control.controller": ("Controller", "ControllerParams", "Status"),
    "teleop.control.pipeline": ("Pipeline",),
    "teleop.control.loop": ("FixedRateLoop",),
    "teleop.sim": ("SimulatedArm",),
    "teleop.target": ("Target",),
    "teleop.config": ("Config",),
    "teleop.runner": ("run",),
    "teleop.record.recorder": ("Recorder",),
    "teleop.replay": ("load_log", "Log"),
    "teleop.report": ("Report",),
    "teleop.run_summary": ("RunSummary",),
    "teleop.replay_report": ("ReplayReport",),
    "teleop.compare.result": ("CompareResult",),
}, eager=("TeleopError", "InputError", "ConfigError", "RobotModelError", "SingularJacobianError"))
