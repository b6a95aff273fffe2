"""`--sim mujoco` through the commands (issue 19): `teleop run` on the physics arm (teleop.physics.MujocoArm) records a
log that `teleop replay --strict` re-simulates bit for bit, its metadata names the MuJoCo build and the model's hash;
a kinematic log replays on MuJoCo as a what-if; `teleop compare --sim mujoco` runs its lanes through it. The live
run steps MuJoCo in C++ on the native loop thread (teleop/ik/kernel/physics_arm.hpp); its log replays bit for bit
on the compiled chain and on the Python one (TELEOP_REPLAY_PYTHON=1: teleop.physics.MujocoArm in Python)."""

from __future__ import annotations

import json
import subprocess

import pytest

from helpers import TELEOP

pytest.importorskip("mujoco")  # the [physics] extra (make test installs it)


def _run(args, timeout=300, env=None):
    import os

    p = subprocess.run(TELEOP + args, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})})
    assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def physics_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("physics") / "run"
    p = _run(["run", "--sim", "mujoco", "--duration", "1.5", "--json", "--out", str(out), "--set",
              "record.rerun=false", "--set", "loop.realtime=false"])
    return out, json.loads(p.stdout)


def test_a_mujoco_run_replays_bit_identically(physics_log):
    out, s = physics_log
    assert s["loop"] == "native" and s["pipeline"] == "compiled"  # MuJoCo inside the native loop
    assert s["record"]["written"] == s["ticks"] and s["faults"] == 0
    from teleop.record.log import load_log

    log = load_log(out)
    assert log.config.sim.kind == "mujoco"
    assert log.meta["sim"]["kind"] == "mujoco" and len(log.meta["sim"]["model_hash"]) == 64
    import mujoco

    assert log.meta["sim"]["mujoco"] == mujoco.__version__
    for env in ({}, {"TELEOP_REPLAY_PYTHON": "1"}):  # the compiled chain, then the Python one
        p = _run(["replay", str(out), "--strict", "--json"], env=env)
        r = json.loads(p.stdout)
        assert r["bit_identical"] is True and r["warnings"] == [], (env, r["warnings"])
        assert r["speed"]["path"] == ("python" if env else "compiled")


def test_the_arm_moved_under_physics(physics_log):
    out, s = physics_log
    from teleop.record.log import load_log

    log = load_log(out)
    import numpy as np

    assert np.abs(log.q[-1] - log.q[0]).max() > 1e-3  # the servos moved the arm
    assert s["tracking_error_m"]["max"] is not None


def test_a_kinematic_log_replays_on_mujoco_as_a_what_if(tmp_path):
    out = tmp_path / "kin"
    _run(["run", "--duration", "1", "--out", str(out), "--set", "record.rerun=false", "--set", "loop.realtime=false"])
    r = json.loads(_run(["replay", str(out), "--sim", "mujoco", "--json"]).stdout)
    assert r["what_if"] is True and r["config_changes"] == {"sim.kind": ["kinematic", "mujoco"]}
    assert r["bit_identical"] is False  # another arm: other measured q


def test_compare_runs_its_lanes_through_the_physics_arm():
    """The same stream on both arms: through MuJoCo's servos the lanes lag (a larger tracking error than on the
    kinematic arm, which reaches every command)."""
    args = ["compare", "--source", "scripted:figure8", "--duration", "2", "--methods", "dls", "--json"]
    kin = json.loads(_run(args).stdout)
    phys = json.loads(_run(args + ["--sim", "mujoco"]).stdout)
    e_kin = kin["methods"]["dls"]["pos_err_m"]["mean"]
    e_phys = phys["methods"]["dls"]["pos_err_m"]["mean"]
    assert e_phys > 2 * e_kin > 0
    k, p = kin["methods"]["dls"], phys["methods"]["dls"]
    assert k["peak_effort_ratio"] is None and 0 < p["peak_effort_ratio"] <= 1.0 + 1e-9  # within the effort limits
    assert p["lag_ms"] > k["lag_ms"] >= 0  # the servos add lag
