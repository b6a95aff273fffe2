"""The live chain: reference shaping (teleop.control.shaping, with the input filters of teleop.control.filters),
the controller and its safety layer (teleop.control.controller, teleop.control.safety), the chain of both with
the simulated arm (teleop.control.pipeline) and the fixed-rate loop (teleop.control.loop).

The public names (``__all__``) are imported on first use (PEP 562): importing one submodule does not import the
others (the loop alone needs no Pinocchio).
"""

from teleop._exports import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "teleop.control.shaping": ("ShapingConfig", "ShapingState", "Reference", "shape", "slerp"),
    "teleop.control.filters": ("OneEuroParams", "OneEuroState", "one_euro_step", "FILTERS"),
    "teleop.control.controller": ("Controller", "ControllerParams", "ControllerState", "Status", "resolve_task"),
    "teleop.control.pipeline": ("Pipeline", "CompiledPipeline", "make_pipeline"),
    "teleop.control.loop": ("FixedRateLoop", "LoopStats"),
})
