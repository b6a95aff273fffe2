"""``bench_tick``: the controller's per-tick time (q and target in, command out) for every method beside
placo's per-tick QP step, on the same moving target with the same limits, interleaved tick by tick in one run,
with the tracking error beside the time (speed is not bought with accuracy)."""

from __future__ import annotations

import gc
import math
import sys
import time

import numpy as np

from teleop.bench.common import DEFAULT_ROBOT
from teleop.config import load as load_config
from teleop.control.controller import Controller, Status
from teleop.control.shaping import ShapingState, shape as shape_reference
from teleop.errors import InputError
from teleop.ik import kernel as kernel_mod
from teleop.ik.methods import methods_for
from teleop.ik.reference import PLACO
from teleop.pose import pose_errors
from teleop.record.fingerprint import machine_info
from teleop.report import Report, fact, reportclass
from teleop.robot import Robot
from teleop.robots import start_pose
from teleop.runner import controller_params, scripted_trajectory
from teleop.sim import SimulatedArm
from teleop.sources.scripted import ScriptedSource
from teleop.stats import tick_stats

TICK_DT = 0.001                # s: the control period of bench_tick (1 kHz, as `teleop run`)
TICK_WARMUP = 500              # untimed ticks before the timed ones
TICK_RADIUS_M, TICK_PERIOD_S = 0.1, 8.0   # bench_tick's target: a circle from the initial ee pose
TICK_SETTLE_S = 1.0            # tracking errors count from this time on (the arm first reaches the stream)


@reportclass
class TickTarget(Report):
    """bench tick's target stream."""

    trajectory: str = fact("the trajectory (circle)")
    radius_m: float = fact("its radius", "m")
    period_s: float = fact("its period", "s")
    plane: str = fact("its plane (xy)")
    start_position_m: list = fact("the initial end-effector position it starts at", "m")
    source_rate_hz: float = fact("the ScriptedSource's rate", "Hz")
    source_jitter_s: float = fact("its jitter", "s")
    shaping: str = fact("how it is shaped to the tick rate")


@reportclass
class BenchTick(Report):
    """`teleop bench tick --json`: per-tick controller time beside placo's (bench_tick's docstring)."""

    benchmark: str = fact('"tick"')
    robot: str = fact("the robot model's name")
    urdf: str = fact("the URDF's path")
    ee: str = fact("the end-effector frame")
    nq: int = fact("configuration size")
    nv: int = fact("velocity size")
    dt_s: float = fact("the tick", "s")
    ticks: int = fact("timed ticks")
    warmup: int = fact("untimed ticks first")
    seed: int = fact("the source's jitter seed")
    settle_s: float = fact("tracking errors count from this time on", "s")
    interleave: str = fact('"pairs" (each method beside its own placo) or "all" (one pass)')
    target: TickTarget = fact("the target stream")
    controller: str = fact("what our lanes run, in words")
    placo: str = fact("what placo's lane runs, in words")
    timer: str = fact("what is timed, in words")
    machine: dict = fact("the machine (teleop.record.fingerprint.machine_info)")
    methods: dict = fact("{lane: row}: tick_us {median, p99, mean, max} (us), placo_median_us, median_vs_placo, "
                         "tracking errors {max, mean} (m, rad), status counts, path; placo's row pools its passes "
                         "(median_us_per_pass)")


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


def _controller_lane(robot: Robot, refs: list, q0, dt: float, name: str, path: str) -> dict:
    """A controller lane of bench_tick (see _run_lanes): the `teleop run` defaults with ik.method = `name` on
    the code path `path`, its own SimulatedArm from q0."""
    cfg = _tick_config(name, dt, "on" if path == "compiled" else "off")
    ctl = Controller(robot, controller_params(cfg), q_rest=q0)
    label = name if path == "compiled" else f"{name} (numpy)"
    # the kernel takes its references in its own form, as the compiled shaping hands them over: converted
    # here, outside the timed region (the numpy lanes take the Python Reference objects)
    lane_refs = None if ctl.kernel is None else [ctl.kernel.reference(r) for r in refs]
    return {"name": label, "method": name, "path": path, "ctl": ctl, "state": ctl.initial_state(),
            "refs": lane_refs, "alpha": ctl.alpha,
            "status": np.zeros(len(Status), np.int64), "sim": SimulatedArm(robot, q0, dt, cfg.sim.lag_tau_s)}


def _placo_lane(robot: Robot, q0, dt: float, cfg0) -> dict:
    """A placo lane of bench_tick (see _run_lanes): a fresh PlacoReference, its own SimulatedArm from q0."""
    from teleop.ik.reference import PlacoReference

    return {"name": PLACO, "placo": PlacoReference(robot, dt=dt),
            "sim": SimulatedArm(robot, q0, dt, cfg0.sim.lag_tau_s)}


def _tick_passes(robot: Robot, passes: list, refs: list, targets: list, dt: float, warmup: int, settle: int,
                 progress: bool) -> dict:
    """Run bench_tick's passes (each a list of lanes, placo last): a row per controller lane, then placo's row
    pooled over the passes. Errors count from tick `settle` on."""
    total = len(refs)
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
    return rows


def _check_tick_args(ticks: int, warmup: int, dt: float, interleave: str) -> None:
    """InputError for bench_tick's arguments out of range."""
    if ticks < 1:
        raise InputError(f"ticks must be at least 1, got {ticks}")
    if warmup < 0:
        raise InputError(f"warmup must be >= 0 ticks, got {warmup}")
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt must be a positive number of seconds, got {dt!r}")
    if interleave not in ("pairs", "all"):
        raise InputError(f"interleave must be 'pairs' or 'all', got {interleave!r}")


def bench_tick(robot: Robot | None = None, ticks: int = 20000, methods=None, seed: int = 0,
               warmup: int = TICK_WARMUP, dt: float = TICK_DT, settle_s: float = TICK_SETTLE_S,
               interleave: str = "pairs", progress: bool = True, paths=None) -> BenchTick:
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
    robot = robot if robot is not None else Robot.from_urdf(DEFAULT_ROBOT, "ee")
    shape_j = (6, robot.nv)
    _check_tick_args(ticks, warmup, dt, interleave)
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

    if interleave == "pairs":  # one pass per method and path, beside a fresh placo
        passes = [[_controller_lane(robot, refs, q0, dt, name, path), _placo_lane(robot, q0, dt, cfg0)]
                  for name, path in lanes_of]
    else:  # one pass, every lane
        passes = [[_controller_lane(robot, refs, q0, dt, name, path) for name, path in lanes_of]
                  + [_placo_lane(robot, q0, dt, cfg0)]]
    settle = min(total, max(0, int(math.ceil(settle_s / dt - 1e-9))))
    rows = _tick_passes(robot, passes, refs, targets, dt, warmup, settle, progress)

    p0 = T_first.translation
    return BenchTick(
        benchmark="tick", robot=robot.model.name, urdf=str(robot.urdf_path or ""), ee=robot.ee_frame, nq=robot.nq,
        nv=robot.nv, dt_s=dt, ticks=ticks, warmup=warmup, seed=seed, settle_s=settle_s, interleave=interleave,
        target=TickTarget(trajectory="circle", radius_m=TICK_RADIUS_M, period_s=TICK_PERIOD_S, plane="xy",
                          start_position_m=[float(x) for x in p0], source_rate_hz=cfg0.source.rate_hz,
                          source_jitter_s=cfg0.source.jitter_s,
                          shaping="teleop.control.shaping.shape with the config defaults"),
        controller="teleop.control.controller.Controller with the `teleop run` defaults (ik.method varied)",
        placo=f"PlacoReference(robot, dt={dt:g}).step(q, T_ref): one QP, |dq| <= v_max dt, joint limits",
        timer="time.perf_counter_ns around Controller.tick / PlacoReference.step only; "
              "SimulatedArm.step and the error measure outside; lanes interleaved "
              + ("(each method beside its own placo)" if interleave == "pairs" else "(all in one pass)")
              + "; gc disabled",
        machine=machine_info(), methods=rows)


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

