"""Benchmarks. Each returns a plain, JSON-serialisable dict; a format_* function turns it into a table.

- ``bench_ik``: offline IK, solve()'s defaults (dls on the kernel and the numpy path, DEFAULT_RESTARTS restarts)
  or every step method that fits J's shape, beside placo and TRAC-IK, on the same seeded poses, the same starts
  and the same tolerances, each result judged with the same measure.
- ``bench_tick``: the controller's per-tick time (q and target in, command out) for every method beside
  placo's per-tick QP step, on the same moving target with the same limits, interleaved tick by tick in
  one run, with the tracking error beside the time (speed is not bought with accuracy).
- ``bench_loop``: the real live loop (``teleop.runner.run``, scripted figure-8) and the loop alone (an
  empty tick), as FixedRateLoop measured them: missed deadlines, wake lateness, compute time; with
  ``record=True`` the live loop records (both sinks, a temporary run folder) and the result adds the
  records written, dropped and lost.
- ``bench_record``: the recording path: ``Recorder.put`` per call (time, net allocation) with the writer
  running both sinks, and the sinks' offline throughput (ticks/s, bytes per tick) on smooth rows.
- ``bench_replay``: `teleop replay` of a recorded run (given, or a live `teleop run` recorded first), each
  replay a fresh process, with and without writing (--out) and beside the numpy MCAP encoder and the
  Python chain, interleaved: reading, replay and process times, x real time against issue 7's 100x, identity.

Progress goes to stderr; stdout is left to the caller (the CLI prints the table or the JSON).
"""

from __future__ import annotations

import gc
import json
import math
import os
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from teleop.config import load as load_config
from teleop.control.controller import Controller, Status
from teleop.control.loop import FixedRateLoop
from teleop.control.shaping import ShapingState, shape as shape_reference
from teleop.errors import InputError, TeleopError
from teleop.ik import kernel as kernel_mod
from teleop.ik.methods import METHODS, methods_for
from teleop.ik.reference import PLACO
from teleop.ik.solve import DEFAULT_RESTARTS, IKResult, run_restarts, solve
from teleop.ik.tasks import make_task
from teleop.linalg import shape_kind
from teleop.pose import pose_errors
from teleop.record.fingerprint import machine_info
from teleop.record.writer import sink_factory
from teleop.robot import Robot
from teleop.robots import resolve as resolve_robot, start_pose
from teleop.runner import Run, controller_params, loop_cpu, make_recorder, run as run_live, scripted_trajectory
from teleop.sim import SimulatedArm
from teleop.sources.scripted import ScriptedSource
from teleop.stats import percentile as _pct, summary, tick_stats

DEFAULT_ROBOT = Path(__file__).resolve().parent.parent / "configs" / "robots" / "arm7.urdf"
PLACO_TASKS = ("pose", "position")
PLACO_MAX_ITERS = 100          # as our Newton-type methods
SOLVE_METHOD = "dls"           # solve()'s default method: bench_ik's row when no methods are named
NEAR_RADIUS = 0.5              # rad (or m): the "near" start is the target q plus U(-r, r) per joint, clamped
TICK_DT = 0.001                # s: the control period of bench_tick (1 kHz, as `teleop run`)
TICK_WARMUP = 500              # untimed ticks before the timed ones
TICK_RADIUS_M, TICK_PERIOD_S = 0.1, 8.0   # bench_tick's target: a circle from the initial ee pose
TICK_SETTLE_S = 1.0            # tracking errors count from this time on (the arm first reaches the stream)
LOOP_GOAL_MISSED = 0           # bench_loop's goal: no missed deadline ...
LOOP_GOAL_P999_US = 100.0      # ... and wake lateness p99.9 <= 100 us (1 kHz, 60 s, idle machine)
LOOP_GOAL_DROPS = 0            # ... and, recording, no dropped (or lost) record
RECORD_PUTS = 100_000          # bench_record: Recorder.put calls timed (and as many again under tracemalloc)
RECORD_PACED_PUTS = 10_000     # bench_record: puts timed at the loop's rate (10 s at 1 kHz)
RECORD_ROWS = 60_000           # bench_record: rows written through the sinks offline (60 s at 1 kHz)
RECORD_BATCHES = ((5, 250), (250, 250), (4096, 4096))  # (rows per write, rows per flush): the live writer
#   at 1 kHz (a pass every 5 ms, a flush every 250 ms); a 250 ms batch flushed at once; bulk 4096-row chunks
ALLOC_WARMUP = 1000               # traced puts before the counted ones (see _bench_put)
RECORD_GOAL_PUT_MEDIAN_US = 2.0    # Recorder.put median <= 2 us ...
RECORD_GOAL_NET_BYTES = 0          # ... and no net allocation over the puts
RECORD_GOAL_TICKS_PER_S = 50_000.0  # offline writer throughput (both sinks, bulk chunks)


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
    return run_restarts(robot, q0, restarts, seed, lambda q: ref.solve(target, q, tol_pos=tol_pos, tol_rot=tol_rot,
                                                                         max_iters=PLACO_MAX_ITERS))


def _bench_config(sets: dict, urdf=None, ee=None):
    """The config of a live-loop benchmark: defaults, `sets`, and the robot when given."""
    if urdf:
        sets["robot.urdf"] = str(urdf)
    if ee:
        sets["robot.ee"] = ee
    return load_config(None, sets)


def _say(prefix: str, progress: bool):
    """A progress printer to stderr (silent when progress is False)."""
    def say(msg: str) -> None:
        if progress:
            print(f"{prefix}: {msg}", file=sys.stderr, flush=True)
    return say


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

    trac = None
    if tracik.METHOD in names:
        trac = tracik.TracIkReference(robot)
    if paths is None:
        paths = ("compiled", "numpy") if kernel_mod.available() else ("numpy",)
    lanes = []
    for name in names:
        if name in (PLACO, tracik.METHOD):
            lanes.append((name, name, None))
        else:
            lanes += [(name if path == "compiled" else f"{name} (numpy)", name, path) for path in paths]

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
               "status": status, "stop_reasons": stops,
               "max_iters": (PLACO_MAX_ITERS if name == PLACO else None if name == tracik.METHOD
                             else METHODS[name].max_iters),
               "method": name, "path": path}
        if json:
            row["samples"] = {"converged": conv, "iterations": iters, "time_s": times}
        rows[label] = row
    for ref_name, key in ((PLACO, "median_time_vs_placo"), (tracik.METHOD, "median_time_vs_tracik")):
        if ref_name in rows:
            t_ref = rows[ref_name]["time_s"]["median"]
            for row in rows.values():
                row[key] = row["time_s"]["median"] / t_ref if t_ref > 0 else None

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


# ---------------------------------------------------------------------------- bench_tick
def _tick_config(method: str, dt: float, kernel: str = "auto"):
    """The `teleop run` configuration (defaults) for bench_tick: rate 1/dt, the method, a circle source."""
    return load_config(None, {"loop.rate_hz": 1.0 / dt, "ik.method": method, "ik.kernel": kernel,
                              "source.kind": "scripted",
                              "source.trajectory": "circle", "source.radius_m": TICK_RADIUS_M,
                              "source.period_s": TICK_PERIOD_S})


def tick_references(robot: Robot, cfg, q0, n: int, dt: float, seed: int = 0) -> list:
    """The shaped reference at each t = k dt (k < n), as runner.run builds it: a ScriptedSource (cfg.source:
    the trajectory placed at fk(q0), its rate and jitter, `seed`) polled through a fake clock reading t, then
    shaping.shape with cfg.shaping. Computed once, so every method is fed the very same references."""
    now = [0.0]
    sc = cfg.source
    src = ScriptedSource(scripted_trajectory(cfg, robot.fk(q0)), rate_hz=sc.rate_hz, jitter_s=sc.jitter_s,
                         clock=lambda: now[0], seed=seed)
    shcfg = cfg.shaping.to_shaping_config()
    sh, refs = ShapingState(), []
    for k in range(n):
        now[0] = t = k * dt
        sh, ref = shape_reference(sh, src.poll(), t, shcfg)
        refs.append(ref)
    return refs


def _max_mean(x) -> dict:
    st = tick_stats(x)
    return {"max": st["max"], "mean": st["mean"]}


def _run_lanes(robot: Robot, lanes: list, refs: list, targets: list, dt: float, warmup: int, say=None):
    """Run the lanes (a controller lane has "ctl", "state", "status", "sim"; a placo lane "placo", "sim")
    interleaved tick by tick over len(refs) ticks, the order rotating every tick. Returns the tick times
    (ns, lanes x timed ticks; the first `warmup` ticks untimed) and the position / rotation errors (m, rad;
    lanes x ticks) of each tick's measured q against that tick's reference. gc is disabled meanwhile."""
    total, n_lanes = len(refs), len(lanes)
    times = np.zeros((n_lanes, total - warmup), np.int64)
    err_p = np.full((n_lanes, total), np.nan)
    err_r = np.full((n_lanes, total), np.nan)
    clock = time.perf_counter_ns
    every = max(1, total // 5)
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for k in range(total):
            t, ref, T = k * dt, refs[k], targets[k]
            j = k - warmup
            for i0 in range(n_lanes):
                i = (i0 + k) % n_lanes  # rotate the order: no lane always runs first
                lane = lanes[i]
                sim = lane["sim"]
                q = sim.q
                err_p[i, k], err_r[i, k] = pose_errors(robot.fk(q), T)  # outside the timed region
                if "placo" in lane:
                    pr = lane["placo"]
                    t0 = clock()
                    q_cmd = pr.step(q, T)
                    t1 = clock()
                else:
                    ctl, st = lane["ctl"], lane["state"]
                    lane_ref = ref if lane.get("refs") is None else lane["refs"][k]
                    t0 = clock()
                    st, q_cmd, status = ctl.tick(st, q, lane_ref, t)
                    t1 = clock()
                    lane["state"] = st
                    lane["status"][status] += 1
                if j >= 0:
                    times[i, j] = t1 - t0
                sim.step(q_cmd)
            if say is not None and ((k + 1) % every == 0 or k + 1 == total):
                say(f"{k + 1}/{total} ticks ({warmup} warm-up)")
    finally:
        if gc_was:
            gc.enable()
    return times, err_p, err_r


def bench_tick(robot: Robot | None = None, ticks: int = 20000, methods=None, seed: int = 0,
               warmup: int = TICK_WARMUP, dt: float = TICK_DT, settle_s: float = TICK_SETTLE_S,
               interleave: str = "pairs", progress: bool = True, paths=None) -> dict:
    """Per-tick controller time, "q and target in -> command out", for every method beside placo's tick.
    `paths`: the IK code paths to time, "compiled" (the C++ kernel, rows named by the method) and "numpy"
    (the reference, rows "METHOD (numpy)"); default both when the kernel is built, else numpy.

    Target: a circle of radius 0.1 m and period 8 s in the xy plane, starting at the initial end-effector
    pose fk(q0) with its orientation (q0: teleop.robots.start_pose, the run's rule), streamed by a 60 Hz ScriptedSource (3 ms jitter, `seed`)
    and shaped to the tick rate exactly as in `teleop run` (``tick_references``). Every lane gets the same
    reference at t = k dt: our Controller (the `teleop run` defaults, ``ik.method`` = the method) through
    ``Controller.tick(state, q, reference, t)``; placo as ``PlacoReference(robot, dt).step(q, T_ref)`` with
    T_ref the same reference pose, its velocity limits |dq| <= v_max dt and joint limits from the same
    robot. Each lane drives its own SimulatedArm from q0; the arm steps outside the timed
    region. Time: time.perf_counter_ns around Controller.tick only, or placo's step only. Lanes run
    interleaved tick by tick (the order rotates every tick), so a change of load on a shared machine hits
    them alike; gc is collected then disabled while running. `warmup` ticks run first, untimed.
    `interleave`: "pairs" (default): one pass per method, beside a fresh placo, and the ratio is to placo's
    median in that pass; "all": one pass with every lane. The distinction matters: placo's C++ step is
    slowed down by the Python lanes run between two of its calls (its caches go cold), so with every lane in
    one pass placo measures about twice its paired time (docs/BENCHMARKS.md).
    Tracking: |p_ref - p_ee| (m) and the rotation angle (rad) at each tick's measured q against that
    tick's reference, from t >= settle_s on (the whole run, warm-up included: it is the same trajectory).
    `methods`: names from METHODS (placo is always run, as the baseline); default every method that fits
    the 6 x nv pose Jacobian.
    Per method: tick time in us (median, p99, mean, max over the timed ticks), ``placo_median_us`` (placo's
    median in the same pass) and ``median_vs_placo`` = its median / that (> 1: slower than placo), tracking
    errors (max, mean), and the controller's status counts (over all ticks, warm-up included). The "placo"
    row pools placo's ticks of every pass (``median_us_per_pass`` lists each pass's median).
    """
    from teleop.ik.reference import PlacoReference

    robot = robot if robot is not None else Robot.from_urdf(DEFAULT_ROBOT, "ee")
    shape_j = (6, robot.nv)
    if ticks < 1:
        raise InputError(f"ticks must be at least 1, got {ticks}")
    if warmup < 0:
        raise InputError(f"warmup must be >= 0 ticks, got {warmup}")
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
    if interleave not in ("pairs", "all"):
        raise InputError(f"interleave must be 'pairs' or 'all', got {interleave!r}")
    names = methods_for(shape_j, methods, skip=(PLACO,))

    q0 = start_pose(robot).q  # the run's start rule (arm7: the middle of the ranges; a UR's middle is singular)
    total = warmup + ticks
    cfg0 = _tick_config(names[0] if names else "dls", dt)
    if progress:
        print(f"bench tick: shaping {total} references", file=sys.stderr, flush=True)
    refs = tick_references(robot, cfg0, q0, total, dt, seed)
    T_first = robot.fk(q0)
    targets, last = [], T_first
    for ref in refs:
        last = ref.T_world_ref if ref.position_m is not None else last
        targets.append(last)

    if paths is None:
        paths = ("compiled", "numpy") if kernel_mod.available() else ("numpy",)
    lanes_of = [(name, path) for name in names for path in paths]

    def controller_lane(name: str, path: str) -> dict:
        cfg = _tick_config(name, dt, "on" if path == "compiled" else "off")
        ctl = Controller(robot, controller_params(cfg), q_rest=q0)
        label = name if path == "compiled" else f"{name} (numpy)"
        # the kernel takes its references in its own form, as the compiled shaping hands them over: converted
        # here, outside the timed region (the numpy lanes take the Python Reference objects)
        lane_refs = None if ctl.kernel is None else [ctl.kernel.reference(r) for r in refs]
        return {"name": label, "method": name, "path": path, "ctl": ctl, "state": ctl.initial_state(),
                "refs": lane_refs,
                "alpha": ctl.alpha,
                "status": np.zeros(len(Status), np.int64), "sim": SimulatedArm(robot, q0, dt, cfg.sim.lag_tau_s)}

    def placo_lane() -> dict:
        return {"name": PLACO, "placo": PlacoReference(robot, dt=dt),
                "sim": SimulatedArm(robot, q0, dt, cfg0.sim.lag_tau_s)}

    if interleave == "pairs":  # one pass per method and path, beside a fresh placo
        passes = [[controller_lane(name, path), placo_lane()] for name, path in lanes_of]
    else:  # one pass, every lane
        passes = [[controller_lane(name, path) for name, path in lanes_of] + [placo_lane()]]
    settle = min(total, max(0, int(math.ceil(settle_s / dt - 1e-9))))
    rows, placo_times, placo_err = {}, [], None
    for n_pass, lanes in enumerate(passes):
        label = ", ".join(lane["name"] for lane in lanes)
        times, err_p, err_r = _run_lanes(robot, lanes, refs, targets, dt, warmup,
                                         (lambda msg, label=label, i=n_pass: print(
                                             f"bench tick: pass {i + 1}/{len(passes)} ({label}): {msg}",
                                             file=sys.stderr, flush=True)) if progress else None)
        t_placo = float(np.median(times[-1])) * 1e-3  # placo is each pass's last lane
        placo_times.append(times[-1])
        for i, lane in enumerate(lanes):
            row = {"tick_us": tick_stats(times[i], 1e-3), "timed_ticks": int(times[i].size),
                   "pos_err_m": _max_mean(err_p[i, settle:]), "rot_err_rad": _max_mean(err_r[i, settle:]),
                   "error_samples": int(total - settle)}
            if lane["name"] == PLACO:
                placo_err = placo_err or (row["pos_err_m"], row["rot_err_rad"])
                continue
            row["alpha"] = lane["alpha"]
            row["method"], row["path"] = lane["method"], lane["path"]
            row["status"] = {st.label: int(lane["status"][st]) for st in Status if lane["status"][st]}
            row["placo_median_us"] = t_placo  # placo's median in the same pass
            row["median_vs_placo"] = row["tick_us"]["median"] / t_placo if t_placo > 0 else None
            rows[lane["name"]] = row
    pooled = np.concatenate(placo_times)
    rows[PLACO] = {"tick_us": tick_stats(pooled, 1e-3), "timed_ticks": int(pooled.size),
                   "pos_err_m": placo_err[0], "rot_err_rad": placo_err[1], "error_samples": int(total - settle),
                   "passes": len(passes), "median_us_per_pass": [float(np.median(x)) * 1e-3 for x in placo_times],
                   "placo_median_us": float(np.median(pooled)) * 1e-3, "median_vs_placo": 1.0}

    p0 = T_first.translation
    return {"benchmark": "tick", "robot": robot.model.name, "urdf": str(robot.urdf_path or ""),
            "ee": robot.ee_frame, "nq": robot.nq, "nv": robot.nv, "dt_s": dt, "ticks": ticks,
            "warmup": warmup, "seed": seed, "settle_s": settle_s, "interleave": interleave,
            "target": {"trajectory": "circle", "radius_m": TICK_RADIUS_M, "period_s": TICK_PERIOD_S,
                       "plane": "xy", "start_position_m": [float(x) for x in p0],
                       "source_rate_hz": cfg0.source.rate_hz, "source_jitter_s": cfg0.source.jitter_s,
                       "shaping": "teleop.control.shaping.shape with the config defaults"},
            "controller": "teleop.control.controller.Controller with the `teleop run` defaults (ik.method varied)",
            "placo": f"PlacoReference(robot, dt={dt:g}).step(q, T_ref): one QP, |dq| <= v_max dt, joint limits",
            "timer": "time.perf_counter_ns around Controller.tick / PlacoReference.step only; "
                     "SimulatedArm.step and the error measure outside; lanes interleaved "
                     + ("(each method beside its own placo)" if interleave == "pairs" else "(all in one pass)")
                     + "; gc disabled",
            "machine": machine_info(), "methods": rows}


def format_tick_table(d: dict) -> str:
    """A text table of a bench_tick result: one row per method (placo last), times in us."""
    m, v = d["machine"], d["machine"]["versions"]
    tg = d["target"]
    pairs = d.get("interleave", "pairs") == "pairs"
    how = "each method beside its own placo" if pairs else "all in one pass"

    def f(x, scale=1.0, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x * scale)

    lines = [
        f"Tick benchmark: {d['robot']} ({d['ee']}), {d['ticks']} timed ticks after {d['warmup']} warm-up at "
        f"{1 / d['dt_s']:g} Hz; target circle r {tg['radius_m']:g} m, period {tg['period_s']:g} s from the "
        f"initial ee pose, {tg['source_rate_hz']:g} Hz targets shaped to the tick; seed {d['seed']}",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}, placo {v['placo']}",
        f"timer: perf_counter_ns around Controller.tick / placo's step only (arm simulated outside), lanes "
        f"interleaved tick by tick ({how}), gc off",
        "",
        f"{'method':<11} {'median us':>10} {'p99 us':>8} {'mean us':>8} {'max us':>8} {'placo med':>10} "
        f"{'vs placo':>9} {'pos err max mm':>15} {'rot err max mrad':>17}  status",
    ]
    for name, r in d["methods"].items():
        t, ratio = r["tick_us"], r.get("median_vs_placo")
        pe, re_ = f(r["pos_err_m"]["max"], 1e3, "{:.3g}"), f(r["rot_err_rad"]["max"], 1e3, "{:.3g}")
        st = ", ".join(f"{k} {c}" for k, c in r.get("status", {}).items())
        if name == PLACO and r.get("passes", 1) > 1:
            st = "pooled over the passes; medians per pass " + " ".join(f"{x:.1f}" for x in r["median_us_per_pass"])
        lines.append(f"{name:<11} {f(t['median']):>10} {f(t['p99']):>8} {f(t['mean']):>8} {f(t['max']):>8} "
                     f"{f(r.get('placo_median_us')):>10} {'' if ratio is None else f'{ratio:.2f}x':>9} {pe:>15} "
                     f"{re_:>17}  {st}")
    lines.append(f"vs placo: median tick time / placo's median (placo med, us) "
                 f"{'in the same pass (each method beside its own placo)' if pairs else 'in the one pass'}"
                 f" (> 1: slower than placo); errors against each tick's reference from t >= {d['settle_s']:g} s")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- bench_loop
def _loop_goal(missed: int, p999_us) -> bool:
    return missed <= LOOP_GOAL_MISSED and p999_us is not None and p999_us <= LOOP_GOAL_P999_US


def _record_goal(rec: dict) -> bool:
    """Every row put was written by every sink: no drop, nothing lost, no sink error."""
    return (rec.get("drops") == LOOP_GOAL_DROPS and not rec.get("lost") and not rec.get("sink_errors")
            and rec.get("written") == rec.get("rows"))


def _nan_none(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def _children_cpu_s() -> float:
    """CPU time (user + system, s) of this process's children that have ended and been waited for."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _file_sizes(folder: Path, names=("run.mcap", "run.rrd")) -> dict:
    return {n: (folder / n).stat().st_size for n in names if (folder / n).is_file()}


def bench_loop(duration_s: float = 60.0, rate_hz: float = 1000.0, method: str = "dls", *, record: bool = False,
               realtime: bool | str = "auto", cpu: int | str | None = "auto", urdf: str | None = None,
               ee: str | None = None,
               progress: bool = True) -> dict:
    """The real live loop, then the loop alone, each for duration_s at rate_hz, as FixedRateLoop measured them.

    1. "controller": ``teleop.runner.run`` with the `teleop run` defaults, a scripted figure-8 source, the
       IK `method`, no run folder: source poll, shaping, Controller.tick and the simulated arm every tick.
       With `record`, "recorded" instead: the same with a run folder in a temporary directory and both sinks
       on (record.mcap, record.rerun; the other record.* defaults), so every tick also fills a row and puts
       it into the Recorder's ring, and the writer process encodes MCAP and Rerun meanwhile.
    2. "empty": ``FixedRateLoop.run`` with a no-op tick and the same loop settings (spin margin, realtime,
       cpu): the loop's own floor (sleep, spin, wake-up on this machine).
    Per variant: executed ticks, deadlines, missed deadlines (executed + missed == deadlines), wake
    lateness p50/p99/p99.9/max (us), compute p50/p99/p99.9/max (us), the scheduler and CPU affinity
    obtained, the 1-minute load average before it ran, and whether the goal (0 missed deadlines and
    lateness p99.9 <= 100 us; recording, also 0 dropped records and every row written by every sink) was
    met. "recorded" adds ``record``: rows put, rows written, drops, lost, sink errors, per sink rows, the
    files' sizes and bytes per tick, and the writer process's CPU time. `realtime` and `cpu` are loop.realtime
    and loop.cpu ("auto": SCHED_FIFO, memory lock and pinning where granted; True: required, InputError when
    refused; False: none; cpu None = -1, no pinning); each variant says what was obtained (scheduler,
    affinity, memory_locked) and why not (realtime_fallback).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    sets = {"source.kind": "scripted", "source.trajectory": "figure8", "run.duration_s": float(duration_s),
            "loop.rate_hz": float(rate_hz), "ik.method": method, "loop.realtime": realtime,
            "loop.cpu": -1 if cpu is None else cpu}
    if record:
        sets |= {"record.mcap": True, "record.rerun": True}
    cfg = _bench_config(sets, urdf, ee)
    say = _say("bench loop", progress)

    variants = {}
    name = "recorded" if record else "controller"
    load1 = os.getloadavg()[0]
    say(f"{name} loop ({method}, scripted figure8{', MCAP + Rerun recording' if record else ''}) at "
        f"{rate_hz:g} Hz for {duration_s:g} s (load {load1:.2f}) ...")
    if record:
        with tempfile.TemporaryDirectory(prefix="teleop-bench-loop-") as tmp:
            out = Path(tmp) / "run"
            cpu0 = _children_cpu_s()
            s = run_live(cfg, out_dir=out)
            writer_cpu_s = _children_cpu_s() - cpu0  # the writer is joined by Recorder.stop()
            sizes = _file_sizes(out)
    else:
        s = run_live(cfg, out_dir=None)
    v = variants[name] = {
        "ticks": s["ticks"], "deadlines": s["deadlines"], "missed_deadlines": s["missed_deadlines"],
        "lateness_us": {k: _nan_none(x) for k, x in s["lateness_us"].items()},
        "compute_us": {k: _nan_none(x) for k, x in s["compute_us"].items()},
        "scheduler": s["scheduler"], "affinity": s["affinity"], "memory_locked": s["memory_locked"],
        "realtime_fallback": s["realtime_fallback"], "stopped_by": s["stopped_by"],
        "load1_before": load1, "tracking_error_m": s["tracking_error_m"], "status_counts": s["status_counts"],
        "source": s["source"]}
    say(f"{name} loop: {s['ticks']} ticks of {s['deadlines']} deadlines, {s['missed_deadlines']} missed, "
        f"lateness p99.9 {s['lateness_us']['p99.9']:.1f} us")
    if record:
        rec = s.get("record") or {}
        rows = int(rec.get("rows") or 0)
        v["record"] = {"rows": rec.get("rows"), "written": rec.get("written"), "drops": rec.get("drops"),
                       "lost": rec.get("lost"), "sink_errors": rec.get("sink_errors"), "sinks": rec.get("sinks"),
                       "bytes": sizes, "bytes_per_tick": {f: b / rows for f, b in sizes.items()} if rows else {},
                       "writer_cpu_s": writer_cpu_s, "errors": s.get("errors", [])}
        say(f"recorded: {rec.get('rows')} rows put, {rec.get('written')} written, {rec.get('drops')} dropped, "
            f"{rec.get('lost')} lost")

    load1 = os.getloadavg()[0]
    say(f"empty loop (no-op tick) at {rate_hz:g} Hz for {duration_s:g} s (load {load1:.2f}) ...")
    loop = FixedRateLoop(rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                         priority=cfg.loop.priority, cpu=loop_cpu(cfg))
    st = loop.run(lambda k, t: None, duration_s=duration_s)
    variants["empty"] = {
        "ticks": st.executed_ticks, "deadlines": st.deadline_index + 1, "missed_deadlines": st.missed_deadlines,
        "lateness_us": {"p50": _nan_none(st.lateness_p50_us), "p99": _nan_none(st.lateness_p99_us),
                        "p99.9": _nan_none(st.lateness_p999_us), "max": _nan_none(st.lateness_max_us)},
        "compute_us": {"p50": _nan_none(st.compute_p50_us), "p99": _nan_none(st.compute_p99_us),
                       "p99.9": _nan_none(st.compute_p999_us), "max": _nan_none(st.compute_max_us)},
        "scheduler": st.scheduler, "affinity": st.affinity, "memory_locked": st.memory_locked,
        "realtime_fallback": st.realtime_fallback,
        "load1_before": load1}
    say(f"empty loop: {st.executed_ticks} ticks of {st.deadline_index + 1} deadlines, {st.missed_deadlines} "
        f"missed, lateness p99.9 {st.lateness_p999_us:.1f} us")
    for v in variants.values():
        v["goal_met"] = _loop_goal(v["missed_deadlines"], v["lateness_us"]["p99.9"])
        if "record" in v:
            v["goal_met"] = v["goal_met"] and _record_goal(v["record"])

    goal = {"missed_deadlines": LOOP_GOAL_MISSED, "lateness_p999_us_max": LOOP_GOAL_P999_US}
    if record:
        goal["dropped_records"] = LOOP_GOAL_DROPS
    return {"benchmark": "loop", "rate_hz": float(rate_hz), "duration_s": float(duration_s), "method": method,
            "robot": str(cfg.robot.urdf), "ee": resolve_robot(cfg.robot.urdf, cfg.robot.ee or None)[1],
            "source": "scripted figure8", "record": bool(record),
            "record_settings": {k: getattr(cfg.record, k) for k in ("mcap", "rerun", "tf_every", "ring_rows",
                                                                    "flush_s")} if record else None,
            "spin_margin_s": cfg.loop.spin_margin_s, "realtime_requested": cfg.loop.realtime,
            "cpu_requested": cfg.loop.cpu, "goal": goal, "machine": machine_info(), "variants": variants}


def _mb(b) -> str:
    return f"{b / 1e6:.1f} MB"


def format_loop_table(d: dict) -> str:
    """A text table of a bench_loop result: one row per variant, times in us (and, recording, the records)."""
    m, v = d["machine"], d["machine"]["versions"]

    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    g = d["goal"]
    rs = d.get("record_settings")
    lines = [
        f"Loop benchmark: {d['rate_hz']:g} Hz for {d['duration_s']:g} s per variant, method {d['method']}, "
        f"source {d['source']}, spin margin {1e6 * d['spin_margin_s']:g} us, loop.realtime "
        f"{str(d['realtime_requested']).lower()}, loop.cpu {d['cpu_requested']}"
        + (f", recording MCAP + Rerun (tf_every {rs['tf_every']}, ring {rs['ring_rows']} rows, flush "
           f"{rs['flush_s']:g} s)" if rs else "")
        + f"; goal: {g['missed_deadlines']} missed deadlines and wake lateness p99.9 <= "
          f"{g['lateness_p999_us_max']:g} us"
        + (f" and {g['dropped_records']} dropped records" if "dropped_records" in g else ""),
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}",
        "",
        f"{'variant':<11} {'ticks':>7} {'deadlines':>9} {'missed':>7} {'late p50':>9} {'p99':>7} {'p99.9':>7} "
        f"{'max':>8} {'compute p50':>12} {'p99':>7} {'load1':>6}  {'goal':<6} scheduler, affinity, memory",
    ]
    for name, r in d["variants"].items():
        la, co = r["lateness_us"], r["compute_us"]
        lines.append(f"{name:<11} {r['ticks']:>7} {r['deadlines']:>9} {r['missed_deadlines']:>7} "
                     f"{f(la['p50']):>9} {f(la['p99']):>7} {f(la['p99.9']):>7} {f(la['max']):>8} "
                     f"{f(co['p50']):>12} {f(co['p99']):>7} {r['load1_before']:>6.2f}  "
                     f"{'met' if r['goal_met'] else 'MISSED':<6} {r['scheduler']}, {r['affinity']}, "
                     f"{'locked' if r.get('memory_locked') else 'not locked'}")
    lines.append("late: wake time - deadline, us; compute: wake to end of tick, us; load1: 1-min load average "
                 "before the variant")
    for name, r in d["variants"].items():
        if r.get("realtime_fallback"):
            lines.append(f"{name}: real time not obtained: {r['realtime_fallback']}")
    for name, r in d["variants"].items():
        rec = r.get("record")
        if rec is None:
            continue
        files = "; ".join(f"{fn} {_mb(b)} ({rec['bytes_per_tick'].get(fn, float('nan')):.0f} B/tick)"
                          for fn, b in rec["bytes"].items())
        sinks = ", ".join(f"{x['sink']} {x['rows']} rows, {x['lost']} lost" + (f", FAILED {x['error']}"
                                                                              if x.get("error") else "")
                          for x in rec.get("sinks") or [])
        cpu = rec.get("writer_cpu_s")
        share = f" ({100 * cpu / d['duration_s']:.0f} % of a core)" if cpu is not None else ""
        lines.append(f"{name}: {rec['rows']} rows put, {rec['written']} written by the writer, {rec['drops']} "
                     f"dropped, {rec['lost']} lost, {rec['sink_errors']} sink errors ({sinks}); {files}; writer "
                     f"process CPU {f(cpu)} s{share}")
        for err in rec.get("errors") or []:
            lines.append(f"{name}: error: {err}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- bench_record
def record_rows(robot: Robot, n: int, rate_hz: float = 1000.0, method: str = "dls", t0_unix_ns: int = 0,
                seed: int = 0, target_hz: float = 60.0) -> np.ndarray:
    """n realistic, smoothly varying record rows (teleop.schema.row_dtype) of a run at rate_hz.

    q(t): each tangent coordinate a sinusoid about robot.middle() (a quarter of the joint's half range,
    0.5 rad for unbounded or multi-coordinate joints; frequencies 0.1 + 0.037 j Hz, seeded phases),
    integrated and clamped into the limits; q_cmd = q of the next tick, v_cmd = dq/dt; ee pose = fk(q);
    the reference and the goal = the ee pose of the next tick; err = (R_ee^T dp, log3(R_ee^T R_ref)) and its
    norms. A target (session "bench", seq counting up, the reference pose) every 1/target_hz s; status
    interpolated, mode track, one IK iteration. Lateness and compute time are what they are in a run, small
    noise (seeded: exponential, 5 us and 200 + 30 us). Stamps: t0_unix_ns + k / rate_hz, deadline_s 100 + k /
    rate_hz. Not random poses: random noise does not compress, a run's signals do.
    """
    import pinocchio as pin

    from teleop.ik.methods import METHODS
    from teleop.schema import empty_row, row_dtype

    if n < 1:
        raise InputError(f"n must be at least 1 row, got {n}")
    rng = np.random.default_rng(seed)
    nq, nv = robot.nq, robot.nv
    dt = 1.0 / rate_hz
    mid = robot.middle()
    if nq == nv:
        half = 0.5 * (robot.upper - robot.lower)
        amp = np.where(robot.bounded & np.isfinite(half), 0.25 * np.where(np.isfinite(half), half, 0.0), 0.5)
    else:
        amp = np.full(nv, 0.5)
    w = 2 * np.pi * (0.1 + 0.037 * np.arange(nv))
    phase = rng.uniform(0, 2 * np.pi, nv)
    t = np.arange(n + 1) * dt
    dq = amp * np.sin(np.outer(t, w) + phase)
    vel = amp * w * np.cos(np.outer(t, w) + phase)
    q = np.empty((n + 1, nq))
    p = np.empty((n + 1, 3))
    quat = np.empty((n + 1, 4))
    R = np.empty((n + 1, 3, 3))
    for k in range(n + 1):
        q[k] = robot.clamp(robot.integrate(mid, dq[k]))
        T = robot.fk(q[k])
        p[k], R[k] = T.translation, T.rotation
        quat[k] = pin.Quaternion(T.rotation).coeffs()
    rot_err = np.array([pin.log3(R[k].T @ R[k + 1]) for k in range(n)]).reshape(n, 3)
    pos_err = np.einsum("nji,nj->ni", R[:n], p[1:] - p[:n])

    rows = np.zeros(n, row_dtype(nq, nv))
    rows[:] = empty_row(nq, nv)
    k = np.arange(n)
    rows["tick"] = k
    rows["deadline_index"] = k
    rows["deadline_s"] = 100.0 + k * dt
    rows["stamp_ns"] = t0_unix_ns + np.round(k * dt * 1e9).astype(np.int64)
    rows["lateness_s"] = rng.exponential(5e-6, n)
    rows["compute_s"] = 200e-6 + rng.exponential(30e-6, n)
    slot = np.floor(k * dt * target_hz + 1e-9).astype(np.int64)
    has = np.ones(n, bool)
    has[1:] = slot[1:] != slot[:-1]
    rows["has_target"] = has
    rows["session"] = np.where(has, b"bench", b"")
    rows["seq"] = np.where(has, np.cumsum(has) - 1, -1)
    rows["recv_s"] = np.where(has, rows["deadline_s"] - 3e-4, np.nan)
    rows["engaged"] = has
    rows["target_p"][has] = p[1:][has]
    rows["target_quat"][has] = quat[1:][has]
    rows["ref_kind"] = 1
    rows["ref_p"], rows["ref_quat"] = p[1:], quat[1:]
    rows["goal_p"], rows["goal_quat"] = p[1:], quat[1:]
    rows["q"], rows["q_cmd"], rows["v_cmd"] = q[:n], q[1:], vel[:n]
    rows["ee_p"], rows["ee_quat"] = p[:n], quat[:n]
    rows["err"][:, :3], rows["err"][:, 3:] = pos_err, rot_err
    rows["err_pos_m"] = np.linalg.norm(pos_err, axis=1)
    rows["err_rot_rad"] = np.linalg.norm(rot_err, axis=1)
    rows["iterations"] = 1
    rows["method"] = list(METHODS).index(method)
    rows["status"] = int(Status.INTERPOLATED)
    rows["ctl_mode"] = 0
    return rows


def _put_stats(ns: np.ndarray) -> dict:
    s = summary(ns, 1e-3, (50, 99, 99.9))  # (ns: never empty, bench_record checks puts >= 1)
    return {"median": s["p50"], "p99": s["p99"], "p99.9": s["p99.9"], "mean": s["mean"], "max": s["max"]}


def _bench_put(dtype, run_dir: Path, sinks, meta: dict, data: np.ndarray, puts: int, paced_puts: int,
               flush_s: float, rate_hz: float, spin_s: float, say) -> dict:
    """Recorder.put timed per call, back to back then paced, then puts under tracemalloc (see bench_record)."""
    import ctypes

    from teleop.record.recorder import Recorder

    cap = max(puts, paced_puts) + ALLOC_WARMUP + 1024
    rec = Recorder(dtype, run_dir, sinks, capacity=cap, flush_s=flush_s, meta=meta)
    row = np.zeros((), dtype)                      # the loop's row: one 0-d array, refilled every tick
    src = np.ascontiguousarray(data)
    f_tick, f_dl, f_dls, f_stamp = (row[k] for k in ("tick", "deadline_index", "deadline_s", "stamp_ns"))
    n_src, period_ns, t0_ns = len(data), int(round(1e9 / rate_hz)), int(data["stamp_ns"][0])
    dst_addr, src_addr, size, memmove = row.ctypes.data, src.ctypes.data, dtype.itemsize, ctypes.memmove

    def fill(i: int) -> None:  # untimed: the next row of the smooth data (a raw copy: no numpy view, so
        memmove(dst_addr, src_addr + (i % n_src) * size, size)  # nothing of the harness's own stays allocated)
        f_tick[...] = f_dl[...] = i
        f_dls[...] = 100.0 + i / rate_hz
        f_stamp[...] = t0_ns + i * period_ns

    def wait_drained(n: int, timeout: float = 600.0) -> None:  # the writer has taken n rows from the ring
        t_end = time.monotonic() + timeout
        while rec.written < n and rec.alive and time.monotonic() < t_end:
            time.sleep(0.005)

    clock = time.perf_counter_ns
    times = np.empty(puts, np.int64)
    paced = np.empty(paced_puts, np.int64)
    noop_ns = np.empty(paced_puts, np.int64)

    def noop(r) -> bool:  # the reference for the paced puts: a Python call that does nothing
        return True

    floor = np.empty(10_000, np.int64)
    say(f"starting the writer (both sinks); {puts} timed puts back to back ...")
    rec.start()
    gc_was = gc.isenabled()
    try:
        gc.collect()
        gc.disable()
        for i in range(len(floor)):
            t0 = clock()
            t1 = clock()
            floor[i] = t1 - t0
        put = rec.put
        w0 = time.perf_counter()
        for i in range(puts):
            fill(i)
            t0 = clock()
            put(row)
            t1 = clock()
            times[i] = t1 - t0
        w1 = time.perf_counter()
        n_put = puts
        wait_drained(n_put)
        if paced_puts:
            say(f"{puts} puts in {w1 - w0:.2f} s; {paced_puts} timed puts at {rate_hz:g} Hz ...")
            now, period = time.perf_counter, 1.0 / rate_hz
            next_t = now()
            for j in range(paced_puts):
                next_t += period  # wait as FixedRateLoop does: sleep to spin_s before the deadline, then spin
                pause = next_t - spin_s - now()
                if pause > 0:
                    time.sleep(pause)
                while now() < next_t:
                    pass
                t0 = clock()
                noop(row)
                t1 = clock()
                noop_ns[j] = t1 - t0
                fill(n_put + j)
                t0 = clock()
                put(row)
                t1 = clock()
                paced[j] = t1 - t0
            n_put += paced_puts
            wait_drained(n_put)
        say(f"{ALLOC_WARMUP} + {puts} puts under tracemalloc ...")
        tracemalloc.start()
        i0 = n_put + ALLOC_WARMUP
        for i in range(n_put, i0):  # traced, not counted: objects that each put replaces (the head counter
            fill(i)                 # int) were allocated untraced before; from here on they are traced
            put(row)
        span, marks = range(i0, i0 + puts), np.zeros(3, np.int64)  # made before the first mark: the
        snap0 = tracemalloc.take_snapshot()                          # harness adds no object of its own
        tracemalloc.reset_peak()
        marks[0] = tracemalloc.get_traced_memory()[0]
        for i in span:
            fill(i)
            put(row)
        marks[1:] = tracemalloc.get_traced_memory()
        snap1 = tracemalloc.take_snapshot()
        tracemalloc.stop()
        rec_file = sys.modules[Recorder.__module__].__file__
        diff = [st for st in snap1.compare_to(snap0, "filename") if st.traceback[0].filename == rec_file]
        wait_drained(i0 + puts)
        drops_before_stop = rec.drops
    finally:
        if gc_was:
            gc.enable()
        s0 = time.perf_counter()
        report = rec.stop()
        stop_s = time.perf_counter() - s0
    net, peak = int(marks[1] - marks[0]), int(marks[2] - marks[0])
    stats = _put_stats(times)
    res = {"puts": puts, "capacity": cap, "row_bytes": dtype.itemsize, "put_us": stats,
           "timer_floor_us": float(np.median(floor)) * 1e-3, "put_loop_s": w1 - w0,
           "paced": {"puts": paced_puts, "rate_hz": float(rate_hz), "spin_s": spin_s,
                     "put_us": _put_stats(paced) if paced_puts else None,
                     "noop_call_us": _put_stats(noop_ns) if paced_puts else None},
           "alloc": {"puts": puts, "warmup": ALLOC_WARMUP, "net_bytes": net, "peak_bytes": peak,
                     "net_bytes_recorder_py": int(sum(st.size_diff for st in diff)),
                     "net_blocks_recorder_py": int(sum(st.count_diff for st in diff))},
           "accepted": report.get("accepted"), "written": report.get("written"), "drops": drops_before_stop,
           "sink_errors": report.get("sink_errors"),
           "sinks": [{"sink": x["sink"].rsplit(":", 1)[-1], "rows": x.get("rows"), "lost": x.get("lost"),
                      "error": x.get("error")} for x in report.get("sinks", [])],
           "stop_s": stop_s, "files": _file_sizes(run_dir)}
    res["goal_met"] = (stats["median"] <= RECORD_GOAL_PUT_MEDIAN_US and net <= RECORD_GOAL_NET_BYTES
                       and res["drops"] == 0)
    return res


def _bench_writers(data: np.ndarray, sinks, meta: dict, batches, tmp: Path, say) -> list:
    """Each sink alone and both, in each (rows per write, rows per flush) pattern: wall and CPU time, sizes."""
    by_class = {spec.rsplit(":", 1)[-1]: (spec, kw) for spec, kw in sinks}
    mcap, rerun = by_class["McapSink"], by_class["RerunSink"]
    n = len(data)
    out = []
    for write_rows, flush_rows in batches:
        for label, chosen in (("mcap", [mcap]), ("rerun", [rerun]), ("both", [mcap, rerun])):
            folder = tmp / f"writer-{label}-{write_rows}-{flush_rows}"
            objs = [sink_factory(spec)(run_dir=folder, meta=meta, **kw) for spec, kw in chosen]
            gc.collect()
            w0, c0 = time.perf_counter(), time.process_time()
            since = 0
            for i in range(0, n, write_rows):
                batch = data[i:i + write_rows]
                for o in objs:
                    o.write(batch)
                since += len(batch)
                if since >= flush_rows:
                    for o in objs:
                        o.flush()
                    since = 0
            for o in objs:  # as the writer finalizes: flush, then close
                o.flush()
                if getattr(o, "accepts_stats", False):
                    o.close({"drops": 0, "accepted": n})
                else:
                    o.close()
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            sizes = {o.path.name: o.path.stat().st_size for o in objs}
            r = {"sinks": label, "write_rows": write_rows, "flush_rows": flush_rows, "rows": n, "wall_s": wall,
                 "cpu_s": cpu, "ticks_per_s": n / wall, "cpu_us_per_tick": 1e6 * cpu / n, "bytes": sizes,
                 "bytes_per_tick": {f: b / n for f, b in sizes.items()},
                 "rows_written": {type(o).__name__: int(o.rows_written) for o in objs}}
            mc = next((o for o in objs if hasattr(o, "messages_written")), None)
            if mc is not None:
                r["mcap_messages"], r["mcap_chunks"] = int(mc.messages_written), int(mc.chunks_written)
            r["goal_met"] = r["ticks_per_s"] >= RECORD_GOAL_TICKS_PER_S
            out.append(r)
            say(f"writer {label:<5} {write_rows}-row writes, flush every {flush_rows}: {r['ticks_per_s']:.0f} "
                f"ticks/s, " + ", ".join(f"{f} {b / n:.0f} B/tick" for f, b in sizes.items()))
    return out


def bench_record(puts: int = RECORD_PUTS, rows: int = RECORD_ROWS, batches=RECORD_BATCHES, *,
                 paced_puts: int = RECORD_PACED_PUTS,
                 rate_hz: float = 1000.0, method: str = "dls", urdf: str | None = None, ee: str | None = None,
                 seed: int = 0, progress: bool = True) -> dict:
    """The recording path, as `teleop run` records (teleop.runner.make_recorder: both sinks, the record.*
    defaults, the run's meta), in a temporary directory.

    1. ``Recorder.put``: a Recorder with both sinks and a ring of max(puts, paced_puts) + 2024 rows (nothing
       can drop), its writer process running; `puts` puts of the loop's one 0-d row (row_dtype for the
       robot), refilled before each put (untimed) from ``record_rows`` with tick index i, back to back
       (faster than 1 kHz: the writer is busy the whole time on the other core); time.perf_counter_ns
       around each put (the timer's own floor, reported, is included); gc disabled. Then `paced_puts` puts
       at rate_hz, one per period after waiting as FixedRateLoop waits (sleep to the spin margin, then spin
       to the deadline), each after a timed no-op Python call (``noop_call_us``, the reference: what any
       call costs right after the wait); reported beside, the goal is judged on the back-to-back puts.
       Then, once the writer has drained the ring, 1000 traced puts (not counted: what a put replaces, e.g.
       the head counter's int, was allocated before tracing began and would show as a constant +32 B per
       such object) and `puts` more, counted: net traced memory after - before (``net_bytes``), the peak
       meanwhile, and the net of what was allocated from recorder.py's lines. Goal: median <= 2 us, net
       0 bytes (and no drop). ``stop_s``: how long Recorder.stop() took (drain, finalize both files, join).
    2. Offline writer throughput: `rows` rows of ``record_rows`` (smooth, as a run's) through McapSink
       alone, RerunSink alone and both (as the writer calls them: one after the other on each batch), for
       each (rows per write, rows per flush) in `batches` (default RECORD_BATCHES: 5-row writes flushed
       every 250 rows, as the live writer's passes at 1 kHz; 250-row writes flushed each, a 250 ms batch;
       and 4096-row bulk chunks, McapSink's chunk_rows), then flush and close. Wall time from the first
       write to the end of close (constructors excluded), ticks/s = rows / that; CPU time of the process
       (Rerun encodes in its own threads: their CPU is included); bytes per tick = file size / rows.
       Goal: >= 50 000 ticks/s (both sinks, bulk chunks: the largest pattern in `batches`).
    """
    if puts < 1:
        raise InputError(f"puts must be at least 1, got {puts}")
    if rows < 1:
        raise InputError(f"rows must be at least 1, got {rows}")
    if paced_puts < 0:
        raise InputError(f"paced_puts must be >= 0, got {paced_puts}")
    batches = [(int(w), int(f)) for w, f in batches]
    if not batches or any(w < 1 or f < 1 for w, f in batches):
        raise InputError(f"batches are (rows per write, rows per flush) pairs of positive ints, got {batches!r}")
    sets = {"loop.rate_hz": float(rate_hz), "ik.method": method, "source.kind": "scripted",
            "record.mcap": True, "record.rerun": True}
    cfg = _bench_config(sets, urdf, ee)
    say = _say("bench record", progress)

    built = Run.build(cfg)
    robot = built.robot
    load1 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="teleop-bench-record-") as tmp:
        tmp = Path(tmp)
        proto = make_recorder(built, tmp / "put")  # not started: its sinks and meta, as `teleop run` has them
        sinks, meta = proto.sinks, proto.meta
        say(f"{max(rows, 1)} smooth rows for {robot.model.name} (load {load1:.2f}) ...")
        data = record_rows(robot, rows, rate_hz, method, int(meta["t0_unix_ns"]), seed)
        put = _bench_put(proto.dtype, tmp / "put", sinks, meta, data, puts, paced_puts, cfg.record.flush_s,
                         rate_hz, cfg.loop.spin_margin_s, say)
        load1_w = os.getloadavg()[0]
        writers = _bench_writers(data, sinks, meta, batches, tmp, say)
    bulk = max(batches)
    goal_row = next((r for r in writers if r["sinks"] == "both" and (r["write_rows"], r["flush_rows"]) == bulk),
                    None)
    return {"benchmark": "record", "robot": robot.model.name, "urdf": str(cfg.robot.urdf), "ee": robot.ee_frame,
            "nq": robot.nq, "nv": robot.nv, "rate_hz": float(rate_hz), "method": method, "seed": seed,
            "row_bytes": proto.dtype.itemsize,
            "sinks": [[spec, kw] for spec, kw in sinks],
            "record_settings": {k: getattr(cfg.record, k) for k in ("tf_every", "ring_rows", "flush_s")},
            "data": "record_rows: sinusoidal q about mid-range within limits, fk ee pose, reference = next "
                    "tick's pose, 60 Hz targets",
            "goal": {"put_median_us_max": RECORD_GOAL_PUT_MEDIAN_US, "put_net_bytes_max": RECORD_GOAL_NET_BYTES,
                     "writer_ticks_per_s_min": RECORD_GOAL_TICKS_PER_S,
                     "writer_goal_on": {"sinks": "both", "write_rows": bulk[0], "flush_rows": bulk[1]}},
            "load1_before": load1, "load1_before_writers": load1_w, "machine": machine_info(), "put": put,
            "writers": writers, "writer_goal_met": None if goal_row is None else goal_row["goal_met"]}


def format_record_table(d: dict) -> str:
    """Text tables of a bench_record result: Recorder.put, then the offline writer throughput."""
    m, v = d["machine"], d["machine"]["versions"]
    g, p, a = d["goal"], d["put"], d["put"]["alloc"]
    gw = g["writer_goal_on"]
    rs = d["record_settings"]
    t = p["put_us"]
    lines = [
        f"Record benchmark: {d['robot']} ({d['ee']}), rows of {d['row_bytes']} B at {d['rate_hz']:g} Hz, method "
        f"{d['method']}; sinks as `teleop run` records (MCAP + Rerun, tf_every {rs['tf_every']}); goals: "
        f"Recorder.put median <= {g['put_median_us_max']:g} us and {g['put_net_bytes_max']} B net allocation; "
        f"offline writer >= {g['writer_ticks_per_s_min']:g} ticks/s ({gw['sinks']} sinks, {gw['write_rows']}-row "
        f"chunks)",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}; load1 {d['load1_before']:.2f} before, {d['load1_before_writers']:.2f} before the "
        f"offline writers",
        "",
        f"Recorder.put: writer process running both sinks, ring {p['capacity']} rows; perf_counter_ns per put "
        f"(timer floor {1e3 * p['timer_floor_us']:.0f} ns included), gc off; net allocation over "
        f"{a['puts']} more puts under tracemalloc (after {a['warmup']} traced, uncounted)",
        f"{'puts':<22} {'median us':>10} {'p99 us':>7} {'p99.9 us':>9} {'max us':>8} {'net alloc B':>12} "
        f"{'recorder.py B':>14} {'peak B':>7} {'dropped':>8} {'written':>8}  goal",
        f"{str(p['puts']) + ' back to back':<22} {t['median']:>10.2f} {t['p99']:>7.2f} {t['p99.9']:>9.2f} "
        f"{t['max']:>8.1f} {a['net_bytes']:>12} {a['net_bytes_recorder_py']:>14} {a['peak_bytes']:>7} "
        f"{p['drops']:>8} {p['written']:>8}  {'met' if p['goal_met'] else 'MISSED'}",
        *([f"{str(pc['puts']) + ' at ' + format(pc['rate_hz'], 'g') + ' Hz':<22} {pt['median']:>10.2f} "
             f"{pt['p99']:>7.2f} {pt['p99.9']:>9.2f} {pt['max']:>8.1f}  (paced as the loop waits; for comparison)",
            f"{'  no-op call, paced':<22} {pn['median']:>10.2f} {pn['p99']:>7.2f} {pn['p99.9']:>9.2f} "
            f"{pn['max']:>8.1f}  (the reference: a Python call that does nothing, just before each paced put)"]
          if (pt := (pc := p["paced"])["put_us"]) and (pn := pc["noop_call_us"]) else []),
        f"{p['accepted']} rows put in all, {p['written']} written; Recorder.stop() (drain, finalize) "
        f"{p['stop_s']:.2f} s; sinks: "
        + ", ".join(f"{x['sink']} {x['rows']} rows, {x['lost']} lost" + (f", FAILED {x['error']}" if x["error"]
                                                                          else "") for x in p["sinks"]),
        "",
        f"Offline writer: {d['writers'][0]['rows'] if d['writers'] else 0} rows of smooth data (sinusoidal q "
        f"within limits, fk ee pose), written as the writer does (each sink in turn per batch), flush + close "
        f"included",
        f"{'sinks':<6} {'write rows':>10} {'flush rows':>10} {'ticks/s':>9} {'cpu us/tick':>12} "
        f"{'mcap B/tick':>12} {'rrd B/tick':>11} {'mcap MB':>8} {'rrd MB':>7}  goal",
    ]
    for r in d["writers"]:
        b, bt = r["bytes"], r["bytes_per_tick"]

        def col(x: dict, name: str, scale: float, fmt: str) -> str:
            return fmt.format(x[name] * scale) if name in x else "-"

        is_goal = (r["sinks"], r["write_rows"], r["flush_rows"]) == (gw["sinks"], gw["write_rows"], gw["flush_rows"])
        verdict = ("met" if r["goal_met"] else "MISSED") if is_goal else ("(>= goal)" if r["goal_met"] else "(< goal)")
        lines.append(f"{r['sinks']:<6} {r['write_rows']:>10} {r['flush_rows']:>10} {r['ticks_per_s']:>9.0f} "
                     f"{r['cpu_us_per_tick']:>12.1f} {col(bt, 'run.mcap', 1, '{:.0f}'):>12} "
                     f"{col(bt, 'run.rrd', 1, '{:.0f}'):>11} {col(b, 'run.mcap', 1e-6, '{:.2f}'):>8} "
                     f"{col(b, 'run.rrd', 1e-6, '{:.2f}'):>7}  {verdict}")
    lines.append("ticks/s: rows / wall time from the first write to the end of close; cpu: the process's CPU "
                 "time (Rerun's own threads included) per tick; goal judged on the "
                 f"{gw['sinks']} / {gw['write_rows']}-row line, the others shown against the same threshold")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- bench_replay
REPLAY_GOAL_X = 100.0          # issue 7: replay of a 60 s, 1 kHz run >= 100x real time, reading and writing included
REPLAY_GOAL_VARIANT = "out"    # ... judged on the replay that writes MCAP + Rerun (--out)
REPLAY_TIMEOUT_S = 600.0       # per `teleop replay` process (and beyond its duration, the `teleop run` one)
TELEOP_CLI = (sys.executable, "-m", "teleop.cli")  # the `teleop` command (pyproject: teleop = "teleop.cli:main")
# bench_replay's variants, in their order: (key, label, with --out, environment added). The first two are
# what users run; the last two are the references, measured in the same run: the numpy MCAP encoder and
# the tick-by-tick Python chain (teleop.replay_compiled.compiled_pipeline and teleop.record.mcap_sink read the switches)
REPLAY_VARIANTS = (
    ("out", "--out (MCAP + Rerun)", True, {}),
    ("no_out", "no --out", False, {}),
    ("out_numpy_mcap", "--out, numpy MCAP encoder", True, {"TELEOP_MCAP_NUMPY": "1"}),
    ("no_out_python", "no --out, Python chain", False, {"TELEOP_REPLAY_PYTHON": "1"}),
)
REPLAY_PYTHON = "no_out_python"
REPLAY_SWITCHES = ("TELEOP_MCAP_NUMPY", "TELEOP_REPLAY_PYTHON")  # never inherited: each variant sets its own
REPLAY_QUANTITIES = ("read_s", "wall_s", "wall_plus_read_s", "x_realtime", "x_realtime_with_reading",
                     "ticks_per_s", "import_s", "process_s", "process_cpu_s")
# (name, numerator, denominator): ratios of wall_s medians measured in the same run (> 1: the numerator is slower)
REPLAY_RATIOS = (
    ("python_vs_compiled_chain", REPLAY_PYTHON, "no_out"),
    ("numpy_vs_compiled_mcap_encoder", "out_numpy_mcap", "out"),
    ("out_vs_no_out", "out", "no_out"),
)


def _sha256(path: Path) -> str | None:
    import hashlib

    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tail(text: str, n: int = 1500) -> str:
    text = (text or "").strip()
    return text if len(text) <= n else "..." + text[-n:]


def _teleop(args: list, env: dict, timeout: float):
    """Run `teleop ARGS` in a fresh process; (CompletedProcess, wall time s, the CPU time s of the process and
    of the children it waited for, e.g. Recorder.write_all's sink writers)."""
    import subprocess

    cmd = [*TELEOP_CLI, *args]
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise TeleopError(f"`teleop {' '.join(args)}` did not end within {timeout:g} s") from None
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise TeleopError(f"`teleop {' '.join(args)}` exited {p.returncode}: {_tail(p.stderr)}")
    return p, wall, _children_cpu_s() - cpu0


def _record_for_replay(out: Path, duration_s: float, env: dict, say, realtime="auto") -> dict:
    """A live `teleop run --duration D --out OUT` with the project's defaults (what issue 7 records by hand; a
    realtime other than "auto" is set as loop.realtime): the summary's counts of what was recorded."""
    say(f"recording a live {duration_s:g} s run (teleop run --duration {duration_s:g}, the defaults) into {out} ...")
    rt = [] if realtime == "auto" else ["--set", f"loop.realtime={str(realtime).lower()}"]
    p, wall, _ = _teleop(["run", *rt, "--duration", repr(float(duration_s)), "--out", str(out), "--json"], env,
                         duration_s + REPLAY_TIMEOUT_S)
    s = json.loads(p.stdout)
    rec = s.get("record") or {}
    say(f"recorded {s.get('ticks')} ticks of {s.get('deadlines')} deadlines ({s.get('missed_deadlines')} missed), "
        f"{rec.get('written')} rows written, {rec.get('drops')} dropped")
    return {"command": f"teleop run --duration {duration_s:g} --out DIR --json", "process_s": wall,
            "ticks": s.get("ticks"), "deadlines": s.get("deadlines"), "missed_deadlines": s.get("missed_deadlines"),
            "method": s.get("method"), "pipeline": s.get("pipeline"),
            "record": {k: rec.get(k) for k in ("rows", "written", "drops", "lost", "sink_errors")}}


def _replay_sample(log: Path, out: Path | None, env: dict) -> dict:
    """One `teleop replay LOG --json [--out OUT]` in a fresh process: its report's speed and identity, and the
    process's own wall and CPU time (start-up, imports, reading, replay, comparison, JSON, exit)."""
    args = ["replay", str(log), "--json"] + ([] if out is None else ["--out", str(out)])
    p, process_s, cpu_s = _teleop(args, env, REPLAY_TIMEOUT_S)
    try:
        r = json.loads(p.stdout)
        sp = r["speed"]
        wall, read = float(sp["wall_s"]), float(sp["read_s"])
    except (ValueError, KeyError, TypeError) as exc:
        raise TeleopError(f"`teleop {' '.join(args)}` printed no report with its speed ({exc!r}): "
                          f"{_tail(p.stdout, 300)}") from None
    s = {"read_s": read, "wall_s": wall, "wall_plus_read_s": wall + read, "x_realtime": sp.get("x_realtime"),
         "x_realtime_with_reading": sp.get("x_realtime_with_reading"), "ticks_per_s": sp.get("ticks_per_s"),
         "import_s": sp.get("import_s"), "process_s": process_s, "process_cpu_s": cpu_s, "path": sp.get("path"),
         "ticks": r.get("ticks"), "bit_identical": bool(r.get("bit_identical")),
         "fingerprint_match": bool((r.get("fingerprint") or {}).get("match")), "warnings": r.get("warnings") or []}
    if out is not None:  # what the replay wrote: complete, and the MCAP's bytes (compared across runs/encoders)
        rec = r.get("record") or {}
        s["record"] = {k: rec.get(k) for k in ("written", "drops", "sink_errors")}
        s["bytes"] = _file_sizes(out)
        s["mcap_sha256"] = _sha256(out / "run.mcap")
    return s


def _spread(x) -> dict:
    """median, min, max of the finite values of x (None values when there are none: JSON has no NaN)."""
    a = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return {"median": None, "min": None, "max": None}
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def bench_replay(log: str | Path | None = None, duration_s: float = 60.0, repeat: int = 5, python_runs: int = 1,
                 warmup: int = 1, progress: bool = True, realtime="auto") -> dict:
    """The replay speed of issue 7 ("replay of a 60 s, 1 kHz run >= 100x real time, reading and writing
    included") as users get it: each replay is `teleop replay LOG --json` in a fresh process (the first
    replay in a process: cold imports and first-use costs), its report's "speed" parsed.

    The log: `log` (a run folder or its run.mcap), else a live `teleop run --duration duration_s` with the
    project's defaults (and loop.realtime = `realtime`), recorded into a temporary folder first (and removed
    at the end). It is read once here (teleop.record.log.load_log) for its ticks and duration, which also puts it in the OS page cache, as
    it is right after a run; `warmup` untimed replays (the "--out" variant) warm the rest (libraries,
    .pyc files) so the first repetition is not an outlier; their identity is checked all the same.
    Variants (REPLAY_VARIANTS), each repetition running them once, interleaved, the order rotating every
    repetition so the machine's drift hits them alike: "out": --out DIR (replay + writing run.mcap and
    run.rrd: the issue's figure); "no_out": the replay alone; references: "out_numpy_mcap": --out with
    TELEOP_MCAP_NUMPY=1 (the numpy MCAP encoder); "no_out_python": no --out with TELEOP_REPLAY_PYTHON=1
    (the tick-by-tick Python chain, ~20x slower: run in only `python_runs` of the repetitions, spread
    over them; 0 skips it). The switches are removed from the inherited environment for the other
    variants. Every --out goes to a fresh folder in a temporary directory, removed after the run.
    Per run: read_s (load_log's time), wall_s (the replay, with --out writing included, as `teleop replay`
    times it), wall_plus_read_s, x_realtime (duration / wall_s), x_realtime_with_reading (duration /
    (wall_s + read_s)), ticks_per_s, import_s (the sinks' modules, outside wall_s), process_s (the whole
    process, timed around it here: start-up included) and process_cpu_s (its CPU time and its children's),
    the chain's path, bit_identical and the fingerprint's match; with --out the rows written, drops, sink
    errors, the files' sizes and run.mcap's sha256. Per variant: median, min, max of each. The goal: the
    "out" variant's x_realtime_with_reading, median and min, against 100x. Ratios of wall_s medians in
    the same run (REPLAY_RATIOS). Identity: every replay (warm-ups included) bit-identical with matching
    fingerprints, every --out run wrote every row with no drop, and the same run.mcap bytes (both encoders).
    """
    from teleop.record.log import load_log

    if repeat < 1:
        raise InputError(f"repeat must be at least 1, got {repeat}")
    if not 0 <= python_runs <= repeat:
        raise InputError(f"python_runs must be 0 .. repeat ({repeat}), got {python_runs}")
    if warmup < 0:
        raise InputError(f"warmup must be >= 0 replays, got {warmup}")
    if log is None and not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    if log is not None and not Path(log).exists():
        raise InputError(f"no such log: {log}")
    say = _say("bench replay", progress)
    env = {k: v for k, v in os.environ.items() if k not in REPLAY_SWITCHES}
    variants = [v for v in REPLAY_VARIANTS if python_runs or v[0] != REPLAY_PYTHON]
    python_reps = {int((k + 0.5) * repeat / python_runs) for k in range(python_runs)}  # spread, e.g. 5, 1: {2}
    samples = {key: [] for key, *_ in variants}
    warm = []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="teleop-bench-replay-") as tmp:
        tmp = Path(tmp)
        recorded = None
        if log is None:
            log = tmp / "run"
            recorded = _record_for_replay(log, duration_s, env, say, realtime)
        log = Path(log)
        lg = load_log(log)
        if lg.ticks == 0:
            raise InputError(f"{log}: the log holds no tick to replay")
        duration = float(lg.deadline_s[-1] - lg.deadline_s[0]) + 1.0 / lg.rate_hz  # as teleop.replay.replay
        info = {"ticks": int(lg.ticks), "duration_s": duration, "rate_hz": float(lg.rate_hz), "method": lg.method,
                "finalized": bool(lg.finalized), "bytes": _file_sizes(log if log.is_dir() else log.parent)}
        del lg
        say(f"{log}: {info['ticks']} ticks, {duration:.2f} s at {info['rate_hz']:g} Hz; {repeat} repetitions of "
            f"{', '.join(k for k, *_ in variants if k != REPLAY_PYTHON)}"
            + (f", the Python chain in {python_runs} of them" if python_runs else "") + f" (load {load_before:.2f})")

        def one(key: str, with_out: bool, extra: dict, tag: str) -> dict:
            out = tmp / f"out-{tag}-{key}" if with_out else None
            s = _replay_sample(log, out, env | extra)
            if out is not None:
                shutil.rmtree(out, ignore_errors=True)  # a 60 s run writes ~50 MB per replay
            return s

        for i in range(warmup):
            key, label, with_out, extra = variants[0]
            warm.append(one(key, with_out, extra, f"warmup{i}") | {"variant": key})
            say(f"warm-up {i + 1}/{warmup} ({label}): {warm[-1]['process_s']:.2f} s, not timed")
        for rep in range(repeat):
            todo = [v for v in variants if v[0] != REPLAY_PYTHON or rep in python_reps]
            shift = rep % len(todo)
            for pos, (key, label, with_out, extra) in enumerate(todo[shift:] + todo[:shift]):
                s = one(key, with_out, extra, str(rep)) | {"repetition": rep, "position": pos}
                samples[key].append(s)
                say(f"repetition {rep + 1}/{repeat}, {label}: wall {s['wall_s']:.3f} s + read {s['read_s']:.3f} s "
                    f"-> {s['x_realtime_with_reading']:.1f}x real time with reading; process {s['process_s']:.2f} s"
                    + ("" if s["bit_identical"] else "; NOT bit-identical"))
    load_after = os.getloadavg()[0]

    rows = {}
    for key, label, with_out, extra in variants:
        xs = samples[key]
        rows[key] = {"label": label, "out": with_out, "env": extra, "runs": len(xs),
                     "paths": sorted({str(s["path"]) for s in xs}),
                     "bit_identical": all(s["bit_identical"] for s in xs),
                     **{q: _spread([s[q] for s in xs]) for q in REPLAY_QUANTITIES}, "samples": xs}
    g = rows[REPLAY_GOAL_VARIANT]["x_realtime_with_reading"]
    goal = {"variant": REPLAY_GOAL_VARIANT, "x_realtime_with_reading_min": REPLAY_GOAL_X,
            "median": g["median"], "min": g["min"],
            "met": {k: g[k] is not None and g[k] >= REPLAY_GOAL_X for k in ("median", "min")}}
    ratios = {}
    for name, num, den in REPLAY_RATIOS:
        if num in rows and den in rows:
            a, b = rows[num]["wall_s"]["median"], rows[den]["wall_s"]["median"]
            ratios[name] = {"numerator": num, "denominator": den, "quantity": "wall_s median",
                            "ratio": a / b if a is not None and b else None,
                            "difference_s": a - b if a is not None and b is not None else None}
    every = warm + [s for xs in samples.values() for s in xs]
    outs = [s for s in every if "record" in s]
    expected = {key: ("python" if key == REPLAY_PYTHON else "compiled") for key in rows}
    identity = {
        "replays": len(every), "all_bit_identical": all(s["bit_identical"] for s in every),
        "fingerprints_match": all(s["fingerprint_match"] for s in every),
        "records_complete": all(s["record"]["written"] == s["ticks"] == info["ticks"] and s["record"]["drops"] == 0
                                and not s["record"]["sink_errors"] for s in outs),
        "mcap_same_bytes": len({s["mcap_sha256"] for s in outs}) == 1 and outs[0]["mcap_sha256"] is not None
                           if outs else None,
        "paths_as_expected": all(r["paths"] == [expected[k]] for k, r in rows.items()),
        "expected_paths": expected}
    return {"benchmark": "replay", "log": str(log), "log_recorded": recorded, **info,
            "repeat": repeat, "python_runs": python_runs, "python_repetitions": sorted(python_reps), "warmup": warmup,
            "command": f"{Path(sys.executable).name} -m teleop.cli replay LOG --json [--out DIR]",
            "timer": "read_s, wall_s, import_s: the replay's own report (teleop.replay.replay, perf_counter); "
                     "process_s: perf_counter around the whole process here; variants interleaved, order rotating",
            "goal": goal, "ratios": ratios, "identity": identity, "variants": rows, "warmup_samples": warm,
            "load1_before": load_before, "load1_after": load_after, "machine": machine_info()}


def format_replay_table(d: dict) -> str:
    """A text table of a bench_replay result: one row per variant (median, min, max per quantity), the goal,
    the ratios between the variants and the identity checks."""
    m, v = d["machine"], d["machine"]["versions"]
    g, idt = d["goal"], d["identity"]

    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    def yes(b):
        return "-" if b is None else "yes" if b else "NO"

    rec = d.get("log_recorded")
    src = ("recorded live for this benchmark (" + rec["command"].split(" --out")[0] + f": {rec['ticks']} ticks of "
           f"{rec['deadlines']} deadlines, {rec['missed_deadlines']} missed, {rec['record']['drops']} rows dropped)"
           if rec else "given")
    py = (f"; the Python chain in repetition{'s' if d['python_runs'] > 1 else ''} "
          + ", ".join(str(r + 1) for r in d["python_repetitions"]) if d["python_runs"] else "; no Python chain")
    verdict = ", ".join(f"{k} {f(g[k], '{:.1f}')}x ({'met' if g['met'][k] else 'not met'})" for k in ("median", "min"))
    lines = [
        f"Replay benchmark: {d['log']} ({src}): {d['ticks']} ticks, {d['duration_s']:.2f} s at {d['rate_hz']:g} Hz, "
        f"method {d['method']}{'' if d['finalized'] else ', NOT finalized'}",
        f"each replay a fresh process ({d['command']}); {d['repeat']} repetitions, variants interleaved in a "
        f"rotating order, after {d['warmup']} untimed warm-up{'s' if d['warmup'] != 1 else ''}{py}",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}; load1 {d['load1_before']:.2f} before, {d['load1_after']:.2f} after",
        f"goal (issue 7): replay with writing MCAP + Rerun (--out), reading the log included, >= "
        f"{g['x_realtime_with_reading_min']:g}x real time: {verdict}"
        + ("" if abs(d["duration_s"] - 60.0) <= 1.0 and d["rate_hz"] == 1000.0 else
           " (the goal is stated for a 60 s, 1 kHz run: a shorter log pays the same fixed costs over fewer ticks)"),
        "",
    ]
    cols = (("read_s", "read s", "{:.3f}", 6), ("wall_s", "wall s", "{:.3f}", 6),
            ("wall_plus_read_s", "wall + read s", "{:.3f}", 6),
            ("x_realtime_with_reading", "x real time with reading", "{:.1f}", 7),
            ("process_s", "process s", "{:.2f}", 6))  # (quantity, header, format, column width)
    head1, head2 = f"{'':<27} {'':>4} {'':<9}", f"{'variant':<27} {'runs':>4} {'path':<9}"
    for _, name, _, w in cols:
        width = 3 * w + 2
        head1 += f"  {name:^{width}}"
        head2 += f"  {'med':>{w}} {'min':>{w}} {'max':>{w}}"
    lines += [head1 + "  bit-identical", head2]
    for key, r in d["variants"].items():
        line = f"{r['label']:<27} {r['runs']:>4} {'/'.join(r['paths']):<9}"
        for q, _, fmt, w in cols:
            st = r[q]
            line += "  " + " ".join(f"{f(st[k], fmt):>{w}}" for k in ("median", "min", "max"))
        lines.append(line + f"  {'yes' if r['bit_identical'] else 'NO'}")
    lines.append("read: load_log in the replay's process; wall: the replay (with --out, writing run.mcap + run.rrd "
                 "included), both as `teleop replay` reports them; x real time with reading = duration / (wall + "
                 "read); process: the whole `teleop replay` process (start-up, imports, comparison, exit)")
    ra = d["ratios"]
    texts = {"python_vs_compiled_chain": "Python chain / compiled chain (no --out)",
             "numpy_vs_compiled_mcap_encoder": "numpy MCAP encoder / compiled one (--out)",
             "out_vs_no_out": "--out / no --out (what writing costs)"}
    if ra:
        lines.append("ratios of wall medians, same run: " + "; ".join(
            f"{texts.get(k, k)} {f(x['ratio'], '{:.2f}')}x ({f(x['difference_s'], '{:+.3f}')} s)"
            for k, x in ra.items()))
    lines.append(f"identity: {idt['replays']} replays (warm-ups included) bit-identical to the recording: "
                 f"{yes(idt['all_bit_identical'])}; fingerprints match: {yes(idt['fingerprints_match'])}; every "
                 f"--out run wrote every row, 0 dropped: {yes(idt['records_complete'])}, the same run.mcap bytes "
                 f"(both encoders): {yes(idt['mcap_same_bytes'])}; chains as expected (compiled; Python for the "
                 f"reference): {yes(idt['paths_as_expected'])}")
    return "\n".join(lines)
