"""Parameters declared once: the config sections the code itself runs on.

Every parameter is declared here a single time, with its default, unit, range and doc (``param``); the config
schema (teleop.config: FIELDS, load, dump, schema_table) and the code read the same declaration:

- ``ShapingConfig`` is the ``[shaping]`` section of a run config and the parameter set of
  teleop.control.shaping (which re-exports it); it checks its values on construction (InputError).
- ``IkConfig`` and ``SafetyConfig`` are the ``[ik]`` and ``[safety]`` sections; ``ControllerParams`` (re-exported
  by teleop.control.controller) is made of their fields (all but ``ik.q_rest``, a Controller argument) plus
  ``dt``, so a parameter added to either section is a controller parameter at once.
- ``derive`` makes such a class from the fields of others (their metadata kept); ``pick`` fills one from
  objects holding its fields by name (teleop.runner.controller_params).

A core module: it imports no teleop.control (teleop.config imports it; teleop.control imports both).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from teleop.errors import InputError
from teleop.ik.methods import METHODS

FILTERS = ("none", "one-euro")  # the input filters of the reference shaping (teleop.control.filters)


def param(default, unit="", lo=None, hi=None, doc="", *, lo_open=False, hi_open=False, choices=None, kind=None):
    """A declared parameter: a dataclass field carrying its schema in ``metadata``.

    Args:
        default: the default value; its type is the parameter's (a tuple: a list of floats), unless `kind`.
        unit: the unit ("s", "m", "rad", "Hz", "m/s", ...; "" for a pure number, "path", "frame", ...).
        lo, hi: the range [lo, hi] of a number (None: no range).
        doc: one line for the schema table (docs/FORMATS.md) and ``teleop config``.
        lo_open, hi_open: the range excludes lo (hi).
        choices: the allowed strings (of a str parameter, or the strings besides a `kind` value).
        kind: bool or int: the value is of that type (in [lo, hi]) or one of the strings in `choices`.

    Returns:
        A ``dataclasses.field`` with metadata keys unit, lo, hi, lo_open, hi_open, choices, doc, kind.
    """
    meta = dict(unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices, doc=doc, kind=kind)
    return field(default=default, metadata=meta)


class Section:
    """Base of the config sections: ``to_dict()``."""

    __slots__ = ()

    def to_dict(self) -> dict:
        """The section as a plain dict (tuples as lists: TOML and JSON)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def derive(name: str, doc: str, *sources, extra: tuple = (), drop: tuple = (), keep: tuple | None = None,
           defaults: dict | None = None, frozen: bool = True, slots: bool = False) -> type:
    """A frozen dataclass made of other dataclasses' fields (each field's metadata, so its unit and doc, kept).

    Args:
        name: the class name; the class is meant to be bound to that name in this module (pickle finds it).
        doc: its docstring.
        sources: the dataclasses whose fields it takes, in their order.
        extra: (name, type, dataclasses.Field) of its own, placed first.
        drop: names of source fields left out.
        keep: when given, only these source fields (in the sources' order).
        defaults: {field name: default} where this class's default differs from the source's.
        frozen, slots: as for ``dataclasses.dataclass``.

    Returns:
        The new class.
    """
    defaults = defaults or {}
    specs = list(extra)
    for source in sources:
        for f in dataclasses.fields(source):
            if f.name in drop or (keep is not None and f.name not in keep):
                continue
            default = defaults.get(f.name, f.default)
            specs.append((f.name, f.type, field(default=default, metadata=f.metadata)))
    cls = dataclasses.make_dataclass(name, specs, frozen=frozen, slots=slots)
    cls.__module__, cls.__doc__ = __name__, doc
    return cls


def pick(cls, *sources, skip: tuple = ()) -> dict:
    """The keyword arguments of dataclass `cls` read by name from `sources` (the first that has each field).

    Args:
        cls: a dataclass.
        sources: objects holding its fields as attributes (e.g. config sections).
        skip: field names not to read (given by the caller some other way).

    Returns:
        {field name: value} for every field of cls but `skip`; a TypeError names a field no source holds.
    """
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        for source in sources:
            if hasattr(source, f.name):
                out[f.name] = getattr(source, f.name)
                break
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: none of {[type(s).__name__ for s in sources]} holds it")
    return out


@dataclass(frozen=True)
class IkConfig(Section):
    """The ``[ik]`` config section: the IK step of the live controller (its fields but q_rest are ControllerParams')."""

    method: str = param("dls", "", doc="IK step method", choices=tuple(METHODS))
    alpha: float = param(0.0, "", 0, 10, "step fraction; 0 = the method's default")
    steps_per_tick: int = param(1, "", 1, 50, "IK steps per control tick")
    damping: float = param(0.003, "", 0, 1, "dls damping lambda")
    rcond: float = param(1e-6, "", 0, 1, "relative singular-value cutoff of the SVD pseudo-inverse")
    posture_weight: float = param(1e-3, "", 0, 1, "fraction of the way to q_rest taken per IK step, in the null "
                                  "space")
    q_rest: tuple[float, ...] = param((), "rad", doc="rest posture; empty = robot.q0")
    task: str = param("auto", "", doc="the live task: pose (6-D), position (3-D, orientation free), weighted-pose "
                      "(the rotation rows weighted by orientation_weight: position first); auto = pose on arms with "
                      "6 or more joints, weighted-pose on fewer", choices=("auto", "pose", "position", "weighted-pose"))
    orientation_weight: float = param(0.0, "m/rad", 0, 100, "weighted-pose: the weight of the rotation error; 0 = "
                                      "0.05 x the arm's length scale")
    kernel: str = param("auto", "", doc="IK code path: the compiled C++ kernel (on), this package's numpy code "
                        "(off), or the kernel when it is built (auto)", choices=("auto", "on", "off"))


@dataclass(frozen=True)
class SafetyConfig(Section):
    """The ``[safety]`` config section: the controller's safety layer (its fields are ControllerParams')."""

    hold_after_s: float = param(0.1, "s", 0, 10, "no fresh target for this long -> hold")
    halt_after_s: float = param(0.5, "s", 0, 60, "no fresh target for this long -> halt (decelerate to rest); "
                                ">= hold_after_s")
    resume_distance_m: float = param(0.02, "m", 0, 1, "resume only when the target is this close to the ee")
    resume_angle_rad: float = param(0.2, "rad", 0, math.pi, "... and this close in orientation")
    position_margin_rad: float = param(0.01, "rad", 0, 0.5, "keep this far inside the joint limits")
    velocity_scale: float = param(1.0, "", 0, 1, "fraction of the URDF joint velocity limits", lo_open=True)
    acceleration_scale: float = param(1.0, "", 0, 1, "fraction of the joint acceleration limits", lo_open=True)
    max_ee_speed_mps: float = param(1.0, "m/s", 0, 10, "end-effector linear speed limit", lo_open=True)
    max_ee_angular_speed_radps: float = param(3.0, "rad/s", 0, 50, "end-effector angular speed limit",
                                              lo_open=True)
    cond_slowdown: float = param(30.0, "", 1, 1e6, "Jacobian condition number where slowing down starts")
    cond_halt: float = param(100.0, "", 1, 1e6, "Jacobian condition number where motion halts; > cond_slowdown")
    max_error_m: float = param(0.5, "m", 0, 10, "bound on the reference's distance from the ee (limits lurches)",
                               lo_open=True)


# The controller's parameters: dt, then the [ik] section's fields but q_rest (the Controller's q_rest argument:
# its empty default means the middle of the ranges there, robot.q0 in a run), then the [safety] section's. One
# default differs on purpose: a bare ControllerParams() runs the numpy reference (kernel "off"); a run config
# says "auto".
ControllerParams = derive(
    "ControllerParams", "Controller and safety parameters (teleop.control.controller). Seconds, metres, radians; "
    "each field's unit, range and doc are in its metadata (the [ik] and [safety] config sections').",
    IkConfig, SafetyConfig,
    extra=(("dt", "float", param(0.001, "s", 0, 1, "control period: 1 / loop.rate_hz in a run", lo_open=True)),),
    drop=("q_rest",), defaults={"kernel": "off"})


@dataclass(frozen=True, slots=True)
class ShapingConfig(Section):
    """The reference shaping's parameters (teleop.control.shaping) and the ``[shaping]`` config section.
    Seconds, metres, radians, Hz; checked on construction (InputError)."""

    max_extrapolation_s: float = param(0.05, "s", 0, 1, "how long past the newest target a late motion is continued")
    max_extrapolation_m: float = param(0.03, "m", 0, 1, "how far past it (position)")
    max_extrapolation_rad: float = param(0.2, "rad", 0, math.pi, "how far past it (rotation angle)")
    # (a floor: two targets in one tick divide by nothing)
    min_period_s: float = param(0.002, "s", 0, 10, "receive intervals are clamped to at least this", lo_open=True)
    max_period_s: float = param(0.2, "s", 0, 10, "longer intervals are pauses, ignored; >= min_period_s",
                                lo_open=True)
    default_period_s: float = param(1.0 / 60.0, "s", 0, 10, "input period before one is measured; in [min, "
                                    "max]_period_s", lo_open=True)
    period_smoothing: float = param(0.1, "", 0, 1, "weight of each new interval in the period's running average",
                                    lo_open=True)
    filter: str = param("none", "", doc="input filter on the shaped reference (docs/FORMATS.md, Input filter)",
                        choices=FILTERS)
    min_cutoff_hz: float = param(4.0, "Hz", 0, 1000, "one-euro: position cutoff at rest", lo_open=True)
    min_cutoff_rot_hz: float = param(4.0, "Hz", 0, 1000, "one-euro: orientation cutoff at rest", lo_open=True)
    beta: float = param(20.0, "Hz/(m/s)", 0, 1e4, "one-euro: cutoff increase per m/s of reference speed")
    beta_rot: float = param(2.0, "Hz/(rad/s)", 0, 1e4, "one-euro: cutoff increase per rad/s of angular speed")
    d_cutoff_hz: float = param(1.0, "Hz", 0, 1000, "one-euro: cutoff of the speed estimate", lo_open=True)
    filter_order: int = param(1, "", 1, 8, "one-euro: smoothing stages in cascade at the adaptive cutoff; 1 = the "
                              "classic filter")
    filter_lead: float = param(0.0, "", 0, 1, "one-euro: fraction of the cascade's delay at rest cancelled by its "
                               "lead term")
    # (1: the transfer function at rest is 1 + O(s³); teleop.control.filters)
    filter_lead2: float = param(0.0, "", 0, 1, "one-euro: weight of the second-order lead term (docs/FORMATS.md, "
                                "Input filter)")

    def __post_init__(self):
        for name in ("max_extrapolation_s", "max_extrapolation_m", "max_extrapolation_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"ShapingConfig.{name} must be a finite number >= 0, got {v!r}")
        lo, hi, d = self.min_period_s, self.max_period_s, self.default_period_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise InputError(f"ShapingConfig needs 0 < min_period_s <= max_period_s, got {lo!r}, {hi!r}")
        if not (lo <= d <= hi):
            raise InputError(f"ShapingConfig.default_period_s must be in [{lo}, {hi}] s, got {d!r}")
        if not (0 < self.period_smoothing <= 1):
            raise InputError(f"ShapingConfig.period_smoothing must be in (0, 1], got {self.period_smoothing!r}")
        if self.filter not in FILTERS:
            raise InputError(f"ShapingConfig.filter must be one of {', '.join(FILTERS)}, got {self.filter!r}")
        for name in ("min_cutoff_hz", "min_cutoff_rot_hz", "d_cutoff_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"ShapingConfig.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.filter_order, int) and 1 <= self.filter_order <= 8):
            raise InputError(f"ShapingConfig.filter_order must be an integer in [1, 8], got {self.filter_order!r}")
        if not (math.isfinite(self.filter_lead) and 0 <= self.filter_lead <= 1):
            raise InputError(f"ShapingConfig.filter_lead must be in [0, 1], got {self.filter_lead!r}")
        if not (math.isfinite(self.filter_lead2) and 0 <= self.filter_lead2 <= 1):
            raise InputError(f"ShapingConfig.filter_lead2 must be in [0, 1], got {self.filter_lead2!r}")
        for name in ("beta", "beta_rot"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"ShapingConfig.{name} must be a finite number >= 0, got {v!r}")

    def to_shaping_config(self) -> "ShapingConfig":
        """The section itself: the ``[shaping]`` section is the ShapingConfig the code runs on (kept for the
        callers written when they were two classes).

        Returns:
            self.
        """
        return self


# The One Euro filter's parameters alone (teleop.control.filters): these fields of ShapingConfig, which can be
# passed instead.
ONE_EURO_FIELDS = ("min_cutoff_hz", "min_cutoff_rot_hz", "beta", "beta_rot", "d_cutoff_hz", "filter_order",
                   "filter_lead", "filter_lead2")
OneEuroParams = derive(
    "OneEuroParams", "The One Euro filter's parameters: cutoffs in Hz; beta in Hz per m/s (position), beta_rot in "
    "Hz per rad/s (orientation); filter_order >= 1 stages; filter_lead, filter_lead2 in [0, 1] "
    "(teleop.control.filters). Order 1, lead 0: the classic One Euro filter. Declared by ShapingConfig, which "
    "can be passed instead.", ShapingConfig, keep=ONE_EURO_FIELDS, slots=True)
