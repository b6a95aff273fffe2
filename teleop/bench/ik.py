"""``bench_ik``: offline IK, solve()'s defaults (dls on the kernel and the numpy path, DEFAULT_RESTARTS restarts)
or every step method that fits J's shape, beside placo and TRAC-IK, on the same seeded poses, the same starts
and the same tolerances, each result judged with the same measure."""

from __future__ import annotations

import sys
import time

import numpy as np

from teleop.bench.common import DEFAULT_ROBOT
from teleop.errors import InputError
from teleop.ik import kernel as kernel_mod
from teleop.ik.methods import METHODS
from teleop.ik.reference import PLACO
from teleop.ik.solve import DEFAULT_RESTARTS, IKResult, run_restarts, solve
from teleop.ik.tasks import make_task
from teleop.linalg import shape_kind
from teleop.record.fingerprint import machine_info
from teleop.robot import Robot
from teleop.stats import percentile as _pct

PLACO_TASKS = ("pose", "position")
PLACO_MAX_ITERS = 100          # as our Newton-type methods
SOLVE_METHOD = "dls"           # solve()'s default method: bench_ik's row when no methods are named
NEAR_RADIUS = 0.5              # rad (or m): the "near" start is the target q plus U(-r, r) per joint, clamped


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
    return run_restarts(robot, q0, restarts, seed, lambda q: ref.solve(target, q, tol_pos=tol_pos, tol_rot=tol_rot,
                                                                         max_iters=PLACO_MAX_ITERS))


def _ik_methods(methods, task: str, shape: tuple, tracik) -> list:
    """The rows of bench_ik (see there): `methods` as named (checked), or the default set, or "all"."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    everything = bool(methods) and list(methods) == ["all"]
    ours = [m for m in METHODS if METHODS[m].accepts(shape)] if everything else [SOLVE_METHOD]
    names = list(methods) if methods and not everything else (
        ours + ([PLACO] if task in PLACO_TASKS else [])
        + ([tracik.METHOD] if task == "pose" and tracik.available() else []))
    for name in names:
        if name == tracik.METHOD:
            if task != "pose" or not tracik.available():
                raise InputError(f"TRAC-IK is compared on the pose task with pytracik installed "
                                 f"({tracik.INSTALL_HINT})")
        elif name == PLACO:
            if task not in PLACO_TASKS:
                raise InputError(f"placo is compared on the tasks {PLACO_TASKS}, not {task!r}")
        elif name not in METHODS:
            raise InputError(f"unknown IK method {name!r}; methods are: {', '.join(METHODS)}, {PLACO}")
        elif not METHODS[name].accepts(shape):
            raise InputError(f"method {name!r} does not fit a {shape[0]}x{shape[1]} Jacobian")
    return names


def _ik_problems(robot: Robot, task: str, n: int, seed: int, start: str) -> tuple:
    """n seeded random reachable targets and their starts (see bench_ik): (targets, starts)."""
    rng_pose, rng_start = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    q_true = [robot.random_q(rng_pose) for _ in range(n)]
    targets = [_task_target(task, robot.fk(q)) for q in q_true]
    if start == "middle":
        starts = [robot.middle()] * n
    else:
        starts = [robot.clamp(robot.integrate(q, rng_start.uniform(-NEAR_RADIUS, NEAR_RADIUS, robot.nv)))
                  for q in q_true]
    return targets, starts


def _ik_lane(run, label: str, name: str, path, n: int, tol_pos: float, tol_rot: float, max_iters, samples: bool,
             progress: bool) -> dict:
    """One row of bench_ik: `run(name, path, i)` on each pose i, timed, after one untimed warm-up solve."""
    run(name, path, 0)  # warm-up (first-call costs), not recorded
    conv, iters, times, pe, re, status, stops = [], [], [], [], [], {}, {}
    every = max(1, n // 10)
    for i in range(n):
        t0 = time.perf_counter()
        res = run(name, path, i)
        times.append(time.perf_counter() - t0)
        # success: within the tolerances (on a tall task "converged" also covers a least-squares optimum above
        # them, which is no solution of a reachable pose)
        conv.append(bool(res.converged) and res.pos_err <= tol_pos and res.rot_err <= tol_rot)
        iters.append(int(res.iterations))
        pe.append(float(res.pos_err))
        re.append(float(res.rot_err))
        status[res.status] = status.get(res.status, 0) + 1
        stop = getattr(res, "stop_reason", "")
        if stop:
            stops[stop] = stops.get(stop, 0) + 1
        if progress and ((i + 1) % every == 0 or i + 1 == n):
            print(f"bench ik: {label:<16} {i + 1}/{n}", file=sys.stderr, flush=True)
    row = {"success_rate": float(np.mean(conv)), "converged": int(np.sum(conv)),
           "iterations": {"median": _pct(iters, 50), "p95": _pct(iters, 95), "max": int(max(iters))},
           "time_s": {"median": _pct(times, 50), "p95": _pct(times, 95), "mean": float(np.mean(times))},
           "pos_err_m": {"median": _pct(pe, 50), "max": float(max(pe))},
           "rot_err_rad": {"median": _pct(re, 50), "max": float(max(re))},
           "status": status, "stop_reasons": stops, "max_iters": max_iters, "method": name, "path": path}
    if samples:
        row["samples"] = {"converged": conv, "iterations": iters, "time_s": times}
    return row


def _ik_lanes(names, paths, tracik_name: str) -> list:
    """(label, method, path) per lane: placo and TRAC-IK once, our methods once per code path ("compiled": the
    label is the method; "numpy": "METHOD (numpy)"; paths None: both when the kernel is built, else numpy)."""
    if paths is None:
        paths = ("compiled", "numpy") if kernel_mod.available() else ("numpy",)
    lanes = []
    for name in names:
        if name in (PLACO, tracik_name):
            lanes.append((name, name, None))
        else:
            lanes += [(name if path == "compiled" else f"{name} (numpy)", name, path) for path in paths]
    return lanes


def _ratios(rows: dict, tracik_name: str) -> None:
    """Each row's median time over placo's and TRAC-IK's (median_time_vs_placo / _vs_tracik), where they ran."""
    for ref_name, key in ((PLACO, "median_time_vs_placo"), (tracik_name, "median_time_vs_tracik")):
        if ref_name in rows:
            t_ref = rows[ref_name]["time_s"]["median"]
            for row in rows.values():
                row[key] = row["time_s"]["median"] / t_ref if t_ref > 0 else None


def bench_ik(robot: Robot | None = None, n: int = 1000, seed: int = 0, methods=None, task: str = "pose",
             restarts: int | None = None, start: str = "middle", json: bool = False, tol_pos: float = 1e-6,
             tol_rot: float = 1e-5, progress: bool = True, paths=None, tracik_timeout: float | None = None) -> dict:
    """Offline IK on n seeded random reachable poses, for each method, placo and (when pytracik is
    installed: `make bench`) TRAC-IK.
    `paths`: the IK code paths of our methods, "compiled" (the C++ kernel; rows named by the method) and
    "numpy" (the reference; rows "METHOD (numpy)"); default both when the kernel is built, else numpy.
    TRAC-IK (pose task) gets the same targets and starts, its own random restarts within `tracik_timeout`
    s (default TRAC-IK's 5 ms) and the same tolerances, judged by our FK (teleop.ik.tracik).

    Poses: q_i uniform within the limits (``robot.random_q`` with ``default_rng(seed)``), target
    T_world_ee = fk(q_i) (its position, m, for task "position"). Starts: "middle" (``robot.middle()``, a
    cold start) or "near" (q_i plus a seeded U(-0.5, 0.5) rad per joint, clamped: a warm start as in
    teleoperation). Every method gets the same targets, starts, tolerances (tol_pos m, tol_rot rad) and
    restarts (solve's, with seed + i; default solve()'s DEFAULT_RESTARTS, each solve stopping at the first
    attempt within the tolerances) and solve()'s other defaults (its step parameters); placo (pose and position
    tasks only) restarts from the same random starts. Time: time.perf_counter around the whole solve (target
    in, q out), in s.
    `methods`: names from teleop.ik.methods.METHODS, "placo" and "trac-ik", or "all" (every method that fits
    J's shape, placo, TRAC-IK); default solve()'s method (dls) beside placo when it supports the task and
    TRAC-IK when installed (pose task). `json`: also keep the per-pose samples (converged, iterations, time)
    in the result.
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
    from teleop.ik import tracik
    restarts = DEFAULT_RESTARTS if restarts is None else int(restarts)
    if restarts < 0:
        raise InputError(f"restarts must be >= 0, got {restarts}")
    names = _ik_methods(methods, task, shape, tracik)
    targets, starts = _ik_problems(robot, task, n, seed, start)

    ref = None
    if PLACO in names:
        from teleop.ik.reference import PlacoReference

        ref = PlacoReference(robot, task=task)

    trac = None
    if tracik.METHOD in names:
        trac = tracik.TracIkReference(robot)
    lanes = _ik_lanes(names, paths, tracik.METHOD)

    def run(name: str, path, i: int) -> IKResult:
        if name == PLACO:
            return _placo_solve(ref, robot, targets[i], starts[i], restarts, seed + i, tol_pos, tol_rot)
        if name == tracik.METHOD:
            return trac.solve(targets[i], starts[i], tol_pos, tol_rot,
                              timeout=tracik_timeout or tracik.DEFAULT_TIMEOUT)
        return solve(robot, targets[i], method=name, task=tk, q0=starts[i], restarts=restarts,
                     seed=seed + i, tol_pos=tol_pos, tol_rot=tol_rot,
                     kernel="on" if path == "compiled" else "off")

    rows = {}
    for label, name, path in lanes:
        max_iters = PLACO_MAX_ITERS if name == PLACO else None if name == tracik.METHOD else METHODS[name].max_iters
        rows[label] = _ik_lane(run, label, name, path, n, tol_pos, tol_rot, max_iters, json, progress)
    _ratios(rows, tracik.METHOD)

    return {"benchmark": "ik", "robot": robot.model.name, "urdf": str(robot.urdf_path or ""),
            "ee": robot.ee_frame, "nq": robot.nq, "nv": robot.nv, "task": tk.name,
            "jacobian": {"rows": shape[0], "cols": shape[1], "kind": shape_kind(shape)},
            "n": n, "seed": seed, "start": start, "near_radius": NEAR_RADIUS if start == "near" else None,
            "restarts": restarts, "tol_pos_m": tol_pos, "tol_rot_rad": tol_rot,
            "tracik_timeout_s": (tracik_timeout or tracik.DEFAULT_TIMEOUT) if trac is not None else None,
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
        f"{'method':<18} {'success':>8} {'iters med':>9} {'p95':>6} {'time med ms':>12} {'p95 ms':>9} "
        f"{'vs placo':>9} {'vs trac-ik':>10}  status",
    ]

    def x(ratio):
        return "" if ratio is None else f"{ratio:.2f}x"

    for name, r in d["methods"].items():
        st = ", ".join(f"{k} {c}" for k, c in sorted(r["status"].items()))
        if r.get("stop_reasons") and set(r["stop_reasons"]) != {"converged"}:  # why they stopped, unless all solved
            st += "; stopped: " + ", ".join(f"{k} {c}" for k, c in sorted(r["stop_reasons"].items()))
        lines.append(f"{name:<18} {100 * r['success_rate']:>7.1f}% {r['iterations']['median']:>9.0f} "
                     f"{r['iterations']['p95']:>6.0f} {1e3 * r['time_s']['median']:>12.3f} "
                     f"{1e3 * r['time_s']['p95']:>9.3f} {x(r.get('median_time_vs_placo')):>9} "
                     f"{x(r.get('median_time_vs_tracik')):>10}  {st}")
    if any(r.get("median_time_vs_placo") is not None for r in d["methods"].values()):
        lines.append("vs placo / vs trac-ik: median solve time / that solver's median (> 1: slower)")
    if d.get("tracik_timeout_s"):
        lines.append(f"trac-ik: pytracik, its own restarts within {1e3 * d['tracik_timeout_s']:g} ms per solve; "
                     "iterations = calls; a row without '(numpy)' runs on the C++ kernel")
    return "\n".join(lines)

