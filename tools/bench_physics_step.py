"""Per-step cost of the MuJoCo arm (teleop.physics.MujocoArm.step) beside the kinematic arm and a bare mj_step.

Not a test (no timing asserts anywhere): `python tools/bench_physics_step.py [--steps N]` prints, per arm, the
median and 99th percentile in µs of one step at a 1 kHz loop, the arm following a slow joint-space sine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from teleop.physics import MujocoArm
from teleop.robots import load_preset, start_pose
from teleop.sim import SimulatedArm

DT = 1e-3


def commands(robot, q0, n):
    t = np.arange(n) * DT
    return [robot.clamp(robot.integrate(q0, np.full(robot.nv, 0.2 * np.sin(2 * np.pi * 0.5 * ti)))) for ti in t]


def timed(step, cmds) -> np.ndarray:
    out = np.empty(len(cmds))
    clock = time.perf_counter_ns
    for i, c in enumerate(cmds):
        t0 = clock()
        step(c)
        out[i] = clock() - t0
    return out[len(cmds) // 10:] / 1e3  # µs, the first tenth as warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    import mujoco

    print(f"mujoco {mujoco.__version__}, {args.steps} steps, dt {DT * 1e3:g} ms; µs per step: median / p99")
    for name in ("arm7", "panda"):
        robot, preset = load_preset(name)
        q0 = start_pose(robot, preset).q
        cmds = commands(robot, q0, args.steps)
        rows = [("kinematic SimulatedArm", SimulatedArm(robot, q0, DT).step)]
        for scene in (None, "table_cube"):
            arm = MujocoArm(robot, q0, DT, scene=scene)
            rows.append((f"MujocoArm scene={scene}", arm.step))
        bare = MujocoArm(robot, q0, DT)
        rows.append(("bare mujoco.mj_step", lambda c, m=bare.model, d=bare.data: mujoco.mj_step(m, d)))
        sub = MujocoArm(robot, q0, DT, substeps=4)
        rows.append(("MujocoArm substeps=4", sub.step))
        for label, step in rows:
            us = timed(step, cmds)
            print(f"{name:6s} {label:28s} {np.median(us):7.2f} / {np.percentile(us, 99):7.2f}")


if __name__ == "__main__":
    main()
