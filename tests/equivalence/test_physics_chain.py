"""The physics arm in the compiled chain (teleop/ik/kernel/physics_arm.hpp: MuJoCo's mj_step through its C API)
against the Python chain with teleop.physics.MujocoArm: the same rows byte for byte, so a run whose chain stepped
MuJoCo in C++ (on the native loop thread) replays bit-identically on the Python chain and the other way round.
Cases: arm7 and the Panda (its frozen fingers), one and four substeps, the table_cube scene, a clutch stream with
sessions, halts and resumes (the dls and pinv methods). Counts and values only, never timing."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import live_rows
from teleop.ik import kernel as K

pytestmark = pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}")
pytest.importorskip("mujoco")


CASES = {
    "arm7-dls": {"ik.method": "dls"},
    "arm7-pinv-substeps": {"ik.method": "pinv", "sim.substeps": 4},
    "panda-scene": {"robot.urdf": "panda", "sim.scene": "table_cube"},
    "arm7-gaps": {"source.loss": 0.3, "source.burst_prob": 0.05, "source.burst_s": 0.6, "source.rate_hz": 30},
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_compiled_physics_chain_logs_the_python_chains_rows(name):
    overrides = {"sim.kind": "mujoco", **CASES[name]}
    a, b = live_rows(False, overrides, 1.5), live_rows(True, overrides, 1.5)
    assert a.tobytes() == b.tobytes(), next(f for f in a.dtype.names if a[f].tobytes() != b[f].tobytes())
    assert np.abs(a["q"][-1] - a["q"][0]).max() > 1e-3  # the arm moved
    from teleop.control.pipeline import CompiledPipeline

    assert isinstance(_compiled(CASES[name]), CompiledPipeline)


def _compiled(overrides):
    from teleop.config import load
    from teleop.control.pipeline import make_pipeline
    from teleop.runner import Run

    cfg = load(None, {"sim.kind": "mujoco", **{k: str(v) for k, v in overrides.items()}})
    r = Run.build(cfg)
    return make_pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())


def test_an_arm_with_continuous_joints_stays_on_the_python_chain():
    """Kinova's continuous joints (MuJoCo's angle is not q): no C++ twin, the Python chain (the same bits as ever)."""
    from teleop.control.pipeline import Pipeline

    pipe = _compiled({"robot.urdf": "kinova"})
    assert type(pipe) is Pipeline and not pipe.arm.kernel_ready()
