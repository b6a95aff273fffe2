"""Benchmarks. Each returns a plain, JSON-serialisable dict; a format_* function turns it into a table.

- ``bench_ik``: offline IK, every step method that fits J's shape and placo, on the same seeded poses,
  the same starts and the same tolerances, each result judged with the same measure.
- ``bench_tick``: the controller's per-tick time (q and target in, command out) for every method beside
  placo's per-tick QP step, on the same moving target with the same limits, interleaved tick by tick in
  one run, with the tracking error beside the time (speed is not bought with accuracy).
- ``bench_loop``: the real live loop (``teleop.runner.run``, scripted figure-8) and the loop alone (an
  empty tick), as FixedRateLoop measured them: missed deadlines, wake lateness, compute time.

Progress goes to stderr; stdout is left to the caller (the CLI prints the table or the JSON).
"""

from __future__ import annotations

import gc
import importlib.metadata
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from teleop.config import load as load_config
from teleop.control.controller import Controller, Status
from teleop.control.loop import FixedRateLoop
from teleop.control.shaping import ShapingState, shape as shape_reference
from teleop.errors import InputError
from teleop.ik.methods import METHODS, StepState
from teleop.ik.solve import IKResult, solve
from teleop.ik.tasks import make_task
from teleop.linalg import shape_kind
from teleop.pose import pose_errors
from teleop.robot import Robot
from teleop.runner import controller_params, run as run_live, scripted_trajectory
from teleop.sim import SimulatedArm
from teleop.sources.scripted import ScriptedSource

DEFAULT_ROBOT = Path(__file__).resolve().parent.parent / "configs" / "robots" / "arm7.urdf"
PLACO = "placo"
PLACO_TASKS = ("pose", "position")
PLACO_MAX_ITERS = 100          # as our Newton-type methods
NEAR_RADIUS = 0.5              # rad (or m): the "near" start is the target q plus U(-r, r) per joint, clamped
TICK_DT = 0.001                # s: the control period of bench_tick (1 kHz, as `teleop run`)
TICK_WARMUP = 500              # untimed ticks before the timed ones
TICK_RADIUS_M, TICK_PERIOD_S = 0.1, 8.0   # bench_tick's target: a circle from the initial ee pose
TICK_SETTLE_S = 1.0            # tracking errors count from this time on (the arm first reaches the stream)
LOOP_GOAL_MISSED = 0           # bench_loop's goal: no missed deadline ...
LOOP_GOAL_P999_US = 100.0      # ... and wake lateness p99.9 <= 100 us (1 kHz, 60 s, idle machine)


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


# ---------------------------------------------------------------------------- bench_tick
def _stats_or_none(x, scale: float = 1.0) -> dict:
    """median, p99, mean, max of x (times scale); None values when x is empty (JSON has no NaN)."""
    a = np.asarray(x, float) * scale
    if a.size == 0:
        return {"median": None, "p99": None, "mean": None, "max": None}
    p50, p99 = np.percentile(a, (50, 99))
    return {"median": float(p50), "p99": float(p99), "mean": float(a.mean()), "max": float(a.max())}


def _tick_config(method: str, dt: float):
    """The `teleop run` configuration (defaults) for bench_tick: rate 1/dt, the method, a circle source."""
    return load_config(None, {"loop.rate_hz": 1.0 / dt, "ik.method": method, "source.kind": "scripted",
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
    st = _stats_or_none(x)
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
                    t0 = clock()
                    st, q_cmd, status = ctl.tick(st, q, ref, t)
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
               interleave: str = "pairs", progress: bool = True) -> dict:
    """Per-tick controller time, "q and target in -> command out", for every method beside placo's tick.

    Target: a circle of radius 0.1 m and period 8 s in the xy plane, starting at the initial end-effector
    pose fk(robot.middle()) with its orientation, streamed by a 60 Hz ScriptedSource (3 ms jitter, `seed`)
    and shaped to the tick rate exactly as in `teleop run` (``tick_references``). Every lane gets the same
    reference at t = k dt: our Controller (the `teleop run` defaults, ``ik.method`` = the method) through
    ``Controller.tick(state, q, reference, t)``; placo as ``PlacoReference(robot, dt).step(q, T_ref)`` with
    T_ref the same reference pose, its velocity limits |dq| <= v_max dt and joint limits from the same
    robot. Each lane drives its own SimulatedArm from q0 = robot.middle(); the arm steps outside the timed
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
    names = [m for m in (list(methods) if methods else [m for m in METHODS if METHODS[m].accepts(shape_j)])
             if m != PLACO]
    for name in names:
        if name not in METHODS:
            raise InputError(f"unknown IK method {name!r}; methods are: {', '.join(METHODS)}")
        if not METHODS[name].accepts(shape_j):
            raise InputError(f"method {name!r} does not fit a {shape_j[0]}x{shape_j[1]} Jacobian")
    names = list(dict.fromkeys(names))  # once each, in the order given

    q0 = robot.middle()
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

    def controller_lane(name: str) -> dict:
        cfg = _tick_config(name, dt)
        ctl = Controller(robot, controller_params(cfg), q_rest=q0)
        return {"name": name, "ctl": ctl, "state": ctl.initial_state(), "alpha": ctl.alpha,
                "status": np.zeros(len(Status), np.int64), "sim": SimulatedArm(robot, q0, dt, cfg.sim.lag_tau_s)}

    def placo_lane() -> dict:
        return {"name": PLACO, "placo": PlacoReference(robot, dt=dt),
                "sim": SimulatedArm(robot, q0, dt, cfg0.sim.lag_tau_s)}

    if interleave == "pairs":  # one pass per method, beside a fresh placo
        passes = [[controller_lane(name), placo_lane()] for name in names]
    else:  # one pass, every lane
        passes = [[controller_lane(name) for name in names] + [placo_lane()]]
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
            row = {"tick_us": _stats_or_none(times[i], 1e-3), "timed_ticks": int(times[i].size),
                   "pos_err_m": _max_mean(err_p[i, settle:]), "rot_err_rad": _max_mean(err_r[i, settle:]),
                   "error_samples": int(total - settle)}
            if lane["name"] == PLACO:
                placo_err = placo_err or (row["pos_err_m"], row["rot_err_rad"])
                continue
            row["alpha"] = lane["alpha"]
            row["status"] = {st.label: int(lane["status"][st]) for st in Status if lane["status"][st]}
            row["placo_median_us"] = t_placo  # placo's median in the same pass
            row["median_vs_placo"] = row["tick_us"]["median"] / t_placo if t_placo > 0 else None
            rows[lane["name"]] = row
    pooled = np.concatenate(placo_times)
    rows[PLACO] = {"tick_us": _stats_or_none(pooled, 1e-3), "timed_ticks": int(pooled.size),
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


def _nan_none(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def bench_loop(duration_s: float = 60.0, rate_hz: float = 1000.0, method: str = "dls", *,
               realtime: bool = False, cpu: int | None = None, urdf: str | None = None, ee: str | None = None,
               progress: bool = True) -> dict:
    """The real live loop, then the loop alone, each for duration_s at rate_hz, as FixedRateLoop measured them.

    1. "controller": ``teleop.runner.run`` with the `teleop run` defaults, a scripted figure-8 source, the
       IK `method`, no run folder: source poll, shaping, Controller.tick and the simulated arm every tick.
    2. "empty": ``FixedRateLoop.run`` with a no-op tick and the same loop settings (spin margin, realtime,
       cpu): the loop's own floor (sleep, spin, wake-up on this machine).
    Per variant: executed ticks, deadlines, missed deadlines (executed + missed == deadlines), wake
    lateness p50/p99/p99.9/max (us), compute p50/p99/p99.9/max (us), the scheduler and CPU affinity
    obtained, the 1-minute load average before it ran, and whether the goal (0 missed deadlines and
    lateness p99.9 <= 100 us) was met. `realtime` asks for SCHED_FIFO, `cpu` pins to a CPU (both fall back
    quietly; the result says what was obtained).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    sets = {"source.kind": "scripted", "source.trajectory": "figure8", "run.duration_s": float(duration_s),
            "loop.rate_hz": float(rate_hz), "ik.method": method, "loop.realtime": bool(realtime),
            "loop.cpu": -1 if cpu is None else int(cpu)}
    if urdf:
        sets["robot.urdf"] = str(urdf)
    if ee:
        sets["robot.ee"] = ee
    cfg = load_config(None, sets)

    def say(msg: str) -> None:
        if progress:
            print(f"bench loop: {msg}", file=sys.stderr, flush=True)

    variants = {}
    load1 = os.getloadavg()[0]
    say(f"controller loop ({method}, scripted figure8) at {rate_hz:g} Hz for {duration_s:g} s "
        f"(load {load1:.2f}) ...")
    s = run_live(cfg, out_dir=None)
    variants["controller"] = {
        "ticks": s["ticks"], "deadlines": s["deadlines"], "missed_deadlines": s["missed_deadlines"],
        "lateness_us": {k: _nan_none(x) for k, x in s["lateness_us"].items()},
        "compute_us": {k: _nan_none(x) for k, x in s["compute_us"].items()},
        "scheduler": s["scheduler"], "affinity": s["affinity"], "stopped_by": s["stopped_by"],
        "load1_before": load1, "tracking_error_m": s["tracking_error_m"], "status_counts": s["status_counts"],
        "source": s["source"]}
    say(f"controller loop: {s['ticks']} ticks of {s['deadlines']} deadlines, {s['missed_deadlines']} missed, "
        f"lateness p99.9 {s['lateness_us']['p99.9']:.1f} us")

    load1 = os.getloadavg()[0]
    say(f"empty loop (no-op tick) at {rate_hz:g} Hz for {duration_s:g} s (load {load1:.2f}) ...")
    loop = FixedRateLoop(rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                         cpu=None if cfg.loop.cpu < 0 else cfg.loop.cpu)
    st = loop.run(lambda k, t: None, duration_s=duration_s)
    variants["empty"] = {
        "ticks": st.executed_ticks, "deadlines": st.deadline_index + 1, "missed_deadlines": st.missed_deadlines,
        "lateness_us": {"p50": _nan_none(st.lateness_p50_us), "p99": _nan_none(st.lateness_p99_us),
                        "p99.9": _nan_none(st.lateness_p999_us), "max": _nan_none(st.lateness_max_us)},
        "compute_us": {"p50": _nan_none(st.compute_p50_us), "p99": _nan_none(st.compute_p99_us),
                       "p99.9": _nan_none(st.compute_p999_us), "max": _nan_none(st.compute_max_us)},
        "scheduler": st.scheduler, "affinity": st.affinity, "fallback_reason": loop.fallback_reason,
        "load1_before": load1}
    say(f"empty loop: {st.executed_ticks} ticks of {st.deadline_index + 1} deadlines, {st.missed_deadlines} "
        f"missed, lateness p99.9 {st.lateness_p999_us:.1f} us")
    for v in variants.values():
        v["goal_met"] = _loop_goal(v["missed_deadlines"], v["lateness_us"]["p99.9"])

    return {"benchmark": "loop", "rate_hz": float(rate_hz), "duration_s": float(duration_s), "method": method,
            "robot": str(cfg.robot.urdf), "ee": cfg.robot.ee, "source": "scripted figure8",
            "spin_margin_s": cfg.loop.spin_margin_s, "realtime_requested": bool(realtime),
            "cpu_requested": cpu,
            "goal": {"missed_deadlines": LOOP_GOAL_MISSED, "lateness_p999_us_max": LOOP_GOAL_P999_US},
            "machine": machine_info(), "variants": variants}


def format_loop_table(d: dict) -> str:
    """A text table of a bench_loop result: one row per variant, times in us."""
    m, v = d["machine"], d["machine"]["versions"]

    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    g = d["goal"]
    lines = [
        f"Loop benchmark: {d['rate_hz']:g} Hz for {d['duration_s']:g} s per variant, method {d['method']}, "
        f"source {d['source']}, spin margin {1e6 * d['spin_margin_s']:g} us, realtime "
        f"{'requested' if d['realtime_requested'] else 'not requested'}, cpu "
        f"{'-' if d['cpu_requested'] is None else d['cpu_requested']}; goal: {g['missed_deadlines']} "
        f"missed deadlines and wake lateness p99.9 <= {g['lateness_p999_us_max']:g} us",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}",
        "",
        f"{'variant':<11} {'ticks':>7} {'deadlines':>9} {'missed':>7} {'late p50':>9} {'p99':>7} {'p99.9':>7} "
        f"{'max':>8} {'compute p50':>12} {'p99':>7} {'load1':>6}  {'goal':<6} scheduler, affinity",
    ]
    for name, r in d["variants"].items():
        la, co = r["lateness_us"], r["compute_us"]
        lines.append(f"{name:<11} {r['ticks']:>7} {r['deadlines']:>9} {r['missed_deadlines']:>7} "
                     f"{f(la['p50']):>9} {f(la['p99']):>7} {f(la['p99.9']):>7} {f(la['max']):>8} "
                     f"{f(co['p50']):>12} {f(co['p99']):>7} {r['load1_before']:>6.2f}  "
                     f"{'met' if r['goal_met'] else 'MISSED':<6} {r['scheduler']}, {r['affinity']}")
    lines.append("late: wake time - deadline, us; compute: wake to end of tick, us; load1: 1-min load average "
                 "before the variant")
    return "\n".join(lines)
