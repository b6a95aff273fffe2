"""Benchmarks. Each returns a plain, JSON-serialisable dict; a format_* function turns it into a table.

- ``bench_ik``: offline IK, every step method that fits J's shape and placo, on the same seeded poses,
  the same starts and the same tolerances, each result judged with the same measure.
  (``bench_tick`` and ``bench_loop``, the control-loop benchmarks, are to come.)

Progress goes to stderr; stdout is left to the caller (the CLI prints the table or the JSON).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from teleop.errors import InputError
from teleop.ik.methods import METHODS, StepState
from teleop.ik.solve import IKResult, solve
from teleop.ik.tasks import make_task
from teleop.linalg import shape_kind
from teleop.robot import Robot

DEFAULT_ROBOT = Path(__file__).resolve().parent.parent / "configs" / "robots" / "arm7.urdf"
PLACO = "placo"
PLACO_TASKS = ("pose", "position")
PLACO_MAX_ITERS = 100          # as our Newton-type methods
NEAR_RADIUS = 0.5              # rad (or m): the "near" start is the target q plus U(-r, r) per joint, clamped


# ---------------------------------------------------------------------------- machine
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "processor\t: arm")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    """Where a benchmark ran: platform, CPU model (from /proc/cpuinfo), CPU count, Python and libraries."""
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "implementation": sys.implementation.name,
            "versions": {d: _version(d) for d in ("teleop", "numpy", "pin", "placo")}}


# ---------------------------------------------------------------------------- bench_ik
def _task_target(task: str, T):
    """The target of `task` for an end-effector pose T (pin.SE3): the pose, or its position (m)."""
    if task == "position":
        return T.translation.copy()
    if task == "planar":
        return T.translation[:2].copy()
    return T  # pose, planar-pose (the task reads x, y, phi from the SE3)


def _placo_solve(ref, robot: Robot, target, q0, restarts: int, seed: int, tol_pos: float,
                 tol_rot: float) -> IKResult:
    """placo from q0, then from the same seeded random starts as teleop.ik.solve, with its selection:
    the first converged attempt, else the smallest error; iterations of all attempts."""
    rng = np.random.default_rng(seed)
    best, total = None, 0
    for attempt in range(restarts + 1):
        res = ref.solve(target, q0 if attempt == 0 else robot.random_q(rng), tol_pos=tol_pos,
                        tol_rot=tol_rot, max_iters=PLACO_MAX_ITERS)
        total += res.iterations
        res.restarts_used = attempt
        if best is None or res.converged or (not best.converged and res.pos_err + res.rot_err <
                                              best.pos_err + best.rot_err):
            best = res
        if res.converged:
            break
    best.iterations = total
    return best


def _pct(x, p: float) -> float:
    return float(np.percentile(np.asarray(x, float), p)) if len(x) else float("nan")


def bench_ik(robot: Robot | None = None, n: int = 1000, seed: int = 0, methods=None, task: str = "pose",
             restarts: int = 0, start: str = "middle", json: bool = False, tol_pos: float = 1e-6,
             tol_rot: float = 1e-5, progress: bool = True) -> dict:
    """Offline IK on n seeded random reachable poses, for each method and placo.

    Poses: q_i uniform within the limits (``robot.random_q`` with ``default_rng(seed)``), target
    T_world_ee = fk(q_i) (its position, m, for task "position"). Starts: "middle" (``robot.middle()``, a
    cold start) or "near" (q_i plus a seeded U(-0.5, 0.5) rad per joint, clamped: a warm start as in
    teleoperation). Every method gets the same targets, starts, tolerances (tol_pos m, tol_rot rad) and
    restarts (solve's, with seed + i); placo (pose and position tasks only) restarts from the same random
    starts. Time: time.perf_counter around the whole solve (target in, q out), in s.
    `methods`: names from teleop.ik.methods.METHODS and "placo"; default every method that fits J's shape,
    and placo when it supports the task. `json`: also keep the per-pose samples (converged, iterations,
    time) in the result.
    Per method: success rate, iterations (median, p95, over all poses), time (median, p95), errors, status
    counts, and ``median_time_vs_placo`` = its median time / placo's (> 1: slower than placo).
    """
    robot = robot if robot is not None else Robot.from_urdf(DEFAULT_ROBOT, "ee")
    tk = make_task(task)
    shape = (tk.dim, robot.nv)
    if start not in ("middle", "near"):
        raise InputError(f"start must be 'middle' or 'near', got {start!r}")
    if n < 1:
        raise InputError(f"n must be at least 1, got {n}")
    names = list(methods) if methods else ([m for m in METHODS if METHODS[m].accepts(shape)]
                                           + ([PLACO] if task in PLACO_TASKS else []))
    for name in names:
        if name == PLACO:
            if task not in PLACO_TASKS:
                raise InputError(f"placo is compared on the tasks {PLACO_TASKS}, not {task!r}")
        elif name not in METHODS:
            raise InputError(f"unknown IK method {name!r}; methods are: {', '.join(METHODS)}, {PLACO}")
        elif not METHODS[name].accepts(shape):
            raise InputError(f"method {name!r} does not fit a {shape[0]}x{shape[1]} Jacobian")

    rng_pose, rng_start = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    q_true = [robot.random_q(rng_pose) for _ in range(n)]
    targets = [_task_target(task, robot.fk(q)) for q in q_true]
    if start == "middle":
        starts = [robot.middle()] * n
    else:
        starts = [robot.clamp(robot.integrate(q, rng_start.uniform(-NEAR_RADIUS, NEAR_RADIUS, robot.nv)))
                  for q in q_true]

    ref = None
    if PLACO in names:
        from teleop.ik.reference import PlacoReference

        ref = PlacoReference(robot, task=task)

    def run(name: str, i: int) -> IKResult:
        if name == PLACO:
            return _placo_solve(ref, robot, targets[i], starts[i], restarts, seed + i, tol_pos, tol_rot)
        return solve(robot, targets[i], method=name, task=tk, q0=starts[i], restarts=restarts,
                     seed=seed + i, tol_pos=tol_pos, tol_rot=tol_rot, state=StepState())

    rows = {}
    for name in names:
        run(name, 0)  # warm-up (first-call costs), not recorded
        conv, iters, times, pe, re, status = [], [], [], [], [], {}
        every = max(1, n // 10)
        for i in range(n):
            t0 = time.perf_counter()
            res = run(name, i)
            times.append(time.perf_counter() - t0)
            conv.append(bool(res.converged))
            iters.append(int(res.iterations))
            pe.append(float(res.pos_err))
            re.append(float(res.rot_err))
            status[res.status] = status.get(res.status, 0) + 1
            if progress and ((i + 1) % every == 0 or i + 1 == n):
                print(f"bench ik: {name:<10} {i + 1}/{n}", file=sys.stderr, flush=True)
        row = {"success_rate": float(np.mean(conv)), "converged": int(np.sum(conv)),
               "iterations": {"median": _pct(iters, 50), "p95": _pct(iters, 95), "max": int(max(iters))},
               "time_s": {"median": _pct(times, 50), "p95": _pct(times, 95), "mean": float(np.mean(times))},
               "pos_err_m": {"median": _pct(pe, 50), "max": float(max(pe))},
               "rot_err_rad": {"median": _pct(re, 50), "max": float(max(re))},
               "status": status,
               "max_iters": PLACO_MAX_ITERS if name == PLACO else METHODS[name].max_iters}
        if json:
            row["samples"] = {"converged": conv, "iterations": iters, "time_s": times}
        rows[name] = row
    if PLACO in rows:
        t_placo = rows[PLACO]["time_s"]["median"]
        for row in rows.values():
            row["median_time_vs_placo"] = row["time_s"]["median"] / t_placo if t_placo > 0 else None

    return {"benchmark": "ik", "robot": robot.model.name, "urdf": str(robot.urdf_path or ""),
            "ee": robot.ee_frame, "nq": robot.nq, "nv": robot.nv, "task": tk.name,
            "jacobian": {"rows": shape[0], "cols": shape[1], "kind": shape_kind(shape)},
            "n": n, "seed": seed, "start": start, "near_radius": NEAR_RADIUS if start == "near" else None,
            "restarts": restarts, "tol_pos_m": tol_pos, "tol_rot_rad": tol_rot,
            "timer": "time.perf_counter around the whole solve (target in, q out)",
            "machine": machine_info(), "methods": rows}


def format_ik_table(d: dict) -> str:
    """A text table of a bench_ik result: one row per method, times in ms."""
    m, v = d["machine"], d["machine"]["versions"]
    j = d["jacobian"]
    lines = [
        f"IK benchmark: {d['robot']} ({d['ee']}), task {d['task']} (J {j['rows']}x{j['cols']}, {j['kind']}), "
        f"start {d['start']}, n={d['n']}, seed {d['seed']}, restarts {d['restarts']}, "
        f"tol {d['tol_pos_m']:g} m / {d['tol_rot_rad']:g} rad",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}, placo {v['placo']}",
        "",
        f"{'method':<11} {'success':>8} {'iters med':>9} {'p95':>6} {'time med ms':>12} {'p95 ms':>9} "
        f"{'vs placo':>9}  status",
    ]
    for name, r in d["methods"].items():
        ratio = r.get("median_time_vs_placo")
        st = ", ".join(f"{k} {c}" for k, c in sorted(r["status"].items()))
        lines.append(f"{name:<11} {100 * r['success_rate']:>7.1f}% {r['iterations']['median']:>9.0f} "
                     f"{r['iterations']['p95']:>6.0f} {1e3 * r['time_s']['median']:>12.3f} "
                     f"{1e3 * r['time_s']['p95']:>9.3f} {'' if ratio is None else f'{ratio:.2f}x':>9}  {st}")
    if any(r.get("median_time_vs_placo") is not None for r in d["methods"].values()):
        lines.append("vs placo: median solve time / placo's median (> 1: slower than placo)")
    return "\n".join(lines)
