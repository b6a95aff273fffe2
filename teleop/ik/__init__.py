"""Inverse kinematics: the step methods (teleop.ik.methods), the tasks (teleop.ik.tasks), the offline solve
(teleop.ik.solve: ``solve``, also ``teleop.solve``; not exported here, its module bears its name), the compiled
kernel (teleop.ik.kernel) and the reference solvers (placo: teleop.ik.reference; TRAC-IK: teleop.ik.tracik).

The public names (``__all__``) are imported on first use (PEP 562): importing a submodule stays cheap, and the
kernel and solve modules, which import this package, do not meet a cycle.
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.ik.methods": ("StepState", "Method", "METHODS", "get_method", "methods_for", "check_fits"),
    "teleop.ik.tasks": ("Task", "PoseTask", "PositionTask", "WeightedPoseTask", "make_task", "LIVE_TASKS"),
    "teleop.ik.solve": ("IKResult", "run_restarts"),
    "teleop.ik.reference": ("PlacoReference",),
})
