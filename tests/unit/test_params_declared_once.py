"""Every parameter is declared once (teleop.params), and the C++ kernel's parameter structs mirror those declarations.

- The [shaping] config section IS teleop.control.shaping.ShapingConfig; teleop.control.controller.ControllerParams
  is made of the [ik] and [safety] sections' fields (the same metadata, the same defaults but one); the One
  Euro filter's OneEuroParams of ShapingConfig's. teleop.config imports no teleop.control.
- The code that hands parameters on (teleop.runner.controller_params, the kernel tick's ControllerParams,
  shaping_kernel.params_of, kernel.step_params) copies every declared field.
- The kernel's bound structs (teleop.ik.kernel._kernel: ControllerParams, StepParams, ShapingParams; their
  attributes from dir() minus the dunder names) hold the same names as the Python dataclasses they mirror, but
  for the exceptions listed (and explained) below: a field added on one side only fails here.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest

from teleop import config, params
from teleop.control import controller as ctl_mod
from teleop.control import filters, shaping
from teleop.ik import kernel as K
from teleop.ik.methods import METHODS, StepState

needs_kernel = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")

# ---------------------------------------------------------------- the intended exceptions, and why
# ControllerParams fields the kernel's ControllerParams does not hold: each reaches the kernel another way.
CONTROLLER_PYTHON_ONLY = {
    "damping",              # a step parameter: in the kernel's ControllerParams.step (a StepParams)
    "rcond",                # likewise
    "posture_weight",       # likewise
    "position_margin_rad",  # an argument of the kernel Controller's constructor
    "velocity_scale",       # applied in Controller.v_max, which the kernel's constructor takes
    "acceleration_scale",   # applied in Controller.a_max, likewise
    "kernel",               # the choice of the compiled path itself
}
# The kernel's ControllerParams fields without a ControllerParams field of that name.
CONTROLLER_KERNEL_ONLY = {
    "length_scale",  # Robot.length_scale (m): the robot's, not a parameter
    "step",          # the StepParams (checked against StepState below)
}
# StepState fields that are gd-bb's memory, not parameters: the kernel keeps them in its StepMemory.
STEP_MEMORY = {"g_prev", "s_prev", "bb_alpha", "bb_short", "bb_tau"}
# ShapingConfig <-> ShapingParams: no exception ("filter" is a name there as here, its value the index of the
# filter in SHAPING_FILTERS).
SHAPING_PYTHON_ONLY: set = set()
SHAPING_KERNEL_ONLY: set = set()


def _names(cls) -> set:
    return {f.name for f in dataclasses.fields(cls)}


def _bound(cls) -> set:
    """The attributes of a nanobind class: dir() minus the dunder names."""
    return {n for n in dir(cls) if not (n.startswith("__") and n.endswith("__"))}


def _mirror(python: set, kernel: set, python_only: set, kernel_only: set, what: str) -> None:
    assert python_only <= python, f"{what}: stale exceptions (no such Python field): {python_only - python}"
    assert kernel_only <= kernel, f"{what}: stale exceptions (no such kernel field): {kernel_only - kernel}"
    missing, extra = (python - python_only) - kernel, (kernel - kernel_only) - python
    assert not missing, f"{what}: Python fields the kernel lacks: {sorted(missing)}"
    assert not extra, f"{what}: kernel fields without a Python field: {sorted(extra)}"


# ---------------------------------------------------------------- one declaration
def test_the_shaping_section_is_the_shaping_config():
    assert shaping.ShapingConfig is params.ShapingConfig is config.ShapingConfig
    sections = {f.name: f.default_factory for f in dataclasses.fields(config.Config)}
    assert sections["shaping"] is shaping.ShapingConfig
    assert type(config.load().shaping) is shaping.ShapingConfig
    assert config.load(overrides={"shaping.beta": "3"}).shaping == shaping.ShapingConfig(beta=3.0)


def test_controller_params_are_the_ik_and_safety_sections():
    assert ctl_mod.ControllerParams is params.ControllerParams
    assert config.IkConfig is params.IkConfig and config.SafetyConfig is params.SafetyConfig
    cp = {f.name: f for f in dataclasses.fields(ctl_mod.ControllerParams)}
    declared = {f.name: f for s in (params.IkConfig, params.SafetyConfig) for f in dataclasses.fields(s)}
    # dt (1 / loop.rate_hz in a run) is the controller's own; q_rest is a Controller argument
    assert set(cp) == set(declared) - {"q_rest"} | {"dt"}
    for name, f in declared.items():
        if name == "q_rest":
            continue
        assert cp[name].metadata == f.metadata, name  # the same unit, range and doc: one declaration
        # the one intended difference: a bare ControllerParams() runs the numpy reference, a run config "auto"
        assert cp[name].default == ("off" if name == "kernel" else f.default), name
    assert declared["kernel"].default == "auto"
    assert cp["dt"].metadata["unit"] == "s" and cp["dt"].default == 0.001


def test_one_euro_params_are_shaping_config_fields():
    oe = {f.name: f for f in dataclasses.fields(filters.OneEuroParams)}
    sc = {f.name: f for f in dataclasses.fields(shaping.ShapingConfig)}
    assert set(oe) == set(params.ONE_EURO_FIELDS) and set(oe) <= set(sc)
    for name, f in oe.items():
        assert f.metadata == sc[name].metadata and f.default == sc[name].default, name
    assert filters.FILTERS is params.FILTERS == sc["filter"].metadata["choices"]


def test_config_imports_no_control_module():
    """teleop.config is a core module: it (and teleop.params, which it imports) imports no teleop.control."""
    code = ("import sys, teleop.config, teleop.params; "
            "print(sorted(m for m in sys.modules if m.startswith('teleop.control')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------- the hand-overs copy every field
def _other(f):
    """A valid value of config field f other than its default."""
    m, d = f.metadata, f.default
    if m["choices"] and isinstance(d, str):
        return next(c for c in m["choices"] if c != d)
    if isinstance(d, bool):
        return not d
    lo, hi = m["lo"], m["hi"]
    v = (d + hi) / 2 if d < hi else (lo + d) / 2
    return int(v) if isinstance(d, int) else v


def test_controller_params_copies_every_field():
    from teleop.runner import controller_params

    overrides = {f"{s}.{f.name}": _other(f) for s in ("ik", "safety")
                 for f in dataclasses.fields(config.SECTIONS[s]) if f.name != "q_rest"}
    overrides["loop.rate_hz"] = 500.0
    cfg = config.load(overrides=overrides)
    p = controller_params(cfg)
    assert p.dt == 1.0 / 500.0
    for f in dataclasses.fields(p):
        if f.name != "dt":
            section = "ik" if f.name in _names(config.IkConfig) else "safety"
            assert getattr(p, f.name) == overrides[f"{section}.{f.name}"] != f.default, f.name


def test_step_fields_are_the_step_parameters():
    memory = {f.name for f in dataclasses.fields(StepState) if f.metadata.get("memory")}
    assert memory == STEP_MEMORY
    assert set(K.STEP_FIELDS) == _names(StepState) - STEP_MEMORY


def test_the_controller_hands_its_step_parameters_on(arm7):
    p = ctl_mod.ControllerParams(damping=0.01, rcond=1e-4, posture_weight=0.05)
    st = ctl_mod.Controller(arm7, p).initial_state().step
    assert (st.damping, st.rcond, st.posture_weight) == (0.01, 1e-4, 0.05)
    assert set(ctl_mod._STEP_PARAMS) == {"damping", "rcond", "posture_weight"}


# ---------------------------------------------------------------- the kernel's structs mirror the dataclasses
@needs_kernel
def test_kernel_controller_params_mirror_controller_params():
    k = K._need()
    _mirror(_names(ctl_mod.ControllerParams), _bound(k.ControllerParams), CONTROLLER_PYTHON_ONLY,
            CONTROLLER_KERNEL_ONLY, "ControllerParams")
    # the kernel tick skips exactly these, and copies every other field
    assert set(ctl_mod.KERNEL_PARAMS_ELSEWHERE) == CONTROLLER_PYTHON_ONLY


@needs_kernel
def test_kernel_step_params_mirror_step_state():
    k = K._need()
    _mirror(_names(StepState) - STEP_MEMORY, _bound(k.StepParams), set(), set(), "StepParams")
    kp, st = k.StepParams(), StepState()
    for name in K.STEP_FIELDS:
        assert getattr(kp, name) == getattr(st, name), name  # the same defaults
    st = StepState(rcond=1e-3, damping=0.1, lm_weight=0.5, posture_weight=0.2, buss=False, bb_alpha0=0.25,
                   bb_alpha_min=1e-4, bb_alpha_max=1e6, bb_memory=5, bb_tau0=0.7, bb_nonconvex_max=True)
    kp = K.step_params(st)
    for name in K.STEP_FIELDS:
        assert getattr(kp, name) == getattr(st, name) != getattr(StepState(), name), name


@needs_kernel
def test_kernel_shaping_params_mirror_shaping_config():
    from teleop.control.shaping_kernel import FIELDS, PYTHON_ONLY, params_of

    k = K._need()
    _mirror(_names(shaping.ShapingConfig), _bound(k.ShapingParams), SHAPING_PYTHON_ONLY, SHAPING_KERNEL_ONLY,
            "ShapingParams")
    assert set(PYTHON_ONLY) == SHAPING_PYTHON_ONLY
    assert set(FIELDS) == _names(shaping.ShapingConfig) - SHAPING_PYTHON_ONLY - {"filter"}
    sc = config.FIELDS
    cfg = shaping.ShapingConfig(**{f.name: _other(sc[f"shaping.{f.name}"]) for f in dataclasses.fields(
        shaping.ShapingConfig) if f.name not in ("min_period_s", "max_period_s", "default_period_s")})
    kp = params_of(cfg)
    for name in FIELDS:
        assert getattr(kp, name) == getattr(cfg, name), name
    assert kp.filter == tuple(k.SHAPING_FILTERS).index(cfg.filter) == 1


@needs_kernel
def test_the_kernel_tick_gets_every_controller_parameter(arm7, monkeypatch):
    """_KernelTick fills the kernel's ControllerParams from every ControllerParams field: caught on its way in."""
    k = K._need()
    seen = {}

    class Caught(Exception):
        pass

    def controller(*args):
        seen["kp"] = args[4]
        raise Caught

    values = {f.name: _other(config.FIELDS[f"{s}.{f.name}"]) for s in ("ik", "safety")
              for f in dataclasses.fields(config.SECTIONS[s]) if f.name not in ("q_rest", "kernel", "task")}
    values["method"] = "pinv"  # not the default, and it takes any shape of Jacobian
    assert "pinv" in k.METHODS and "pinv" in METHODS
    p = ctl_mod.ControllerParams(dt=0.004, kernel="on", task="weighted-pose", **values)
    monkeypatch.setattr(k, "Controller", controller)
    with pytest.raises(Caught):
        ctl_mod.Controller(arm7, p)
    kp = seen["kp"]
    resolved = {"method": k.method_id(p.method), "task": 2, "orientation_weight": p.orientation_weight}
    for f in dataclasses.fields(p):
        if f.name in CONTROLLER_PYTHON_ONLY:
            continue
        want = resolved.get(f.name, getattr(p, f.name))
        assert getattr(kp, f.name) == want, f.name
    assert kp.alpha == p.alpha and math.isclose(kp.length_scale, arm7.length_scale)
    assert (kp.step.damping, kp.step.rcond, kp.step.posture_weight) == (p.damping, p.rcond, p.posture_weight)
