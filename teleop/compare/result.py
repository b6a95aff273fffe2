"""The result: per-lane statistics and what compare() returns, CompareResult (see teleop.compare's docstring);
docs/FORMATS.md's "Compare result" table is generated from its declarations (``python -m teleop.report``)."""

from __future__ import annotations

import numpy as np

from teleop.compare.lanes import _Lane, _PlacoLane
from teleop.compare.streams import Stream
from teleop.control.controller import Status
from teleop.ik.methods import methods_for
from teleop.ik.reference import PLACO
from teleop.record.fingerprint import machine_info
from teleop.report import Report, fact, reportclass
from teleop.robot import Robot
from teleop.stats import tick_stats

CLAMPS = ("velocity-clamped", "joint-limit")


# ---------------------------------------------------------------------------- statistics
def _err_stats(x) -> dict:
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    s = tick_stats(a)
    return {"mean": s["mean"], "p99": s["p99"], "max": s["max"]}


def _time_stats(ns) -> dict:
    s = tick_stats(np.asarray(ns, float), 1e-3)
    return {"median": s["median"], "p99": s["p99"], "mean": s["mean"], "max": s["max"]}


def _joint_distance(robot: Robot, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return np.array([float(np.linalg.norm(robot.difference(a, b))) for a, b in zip(qa, qb)])


MAX_LAG_TICKS = 300  # lag_ms: the shifts tried, 0 .. this many ticks


def lag_ticks(p: np.ndarray, p_goal: np.ndarray, settle: int, max_shift: int = MAX_LAG_TICKS) -> int | None:
    """How far the end effector runs behind its goal, in ticks: the shift s (0..max_shift) that minimises the RMS of
    p[k] - p_goal[k - s] over the ticks after `settle` where both are known (the servo's lag and the IK's; the
    kinematic arm: about a tick). None when too few ticks."""
    n = len(p)
    lo = max(settle, max_shift)
    if n - lo < 10:
        return None
    errs = []
    for s in range(max_shift + 1):
        d = p[lo:] - p_goal[lo - s:n - s]
        ok = np.isfinite(d).all(axis=1)
        errs.append(float(np.mean(np.sum(d[ok] ** 2, axis=1))) if ok.sum() >= 10 else np.inf)
    return None if not np.isfinite(min(errs)) else int(np.argmin(errs))


def _row(lane: _Lane, settle: int) -> dict:
    row = {"pos_err_m": _err_stats(lane.err_p[settle:]), "rot_err_rad": _err_stats(lane.err_r[settle:]),
           "error_samples": int(np.isfinite(lane.err_p[settle:]).sum()),
           "tick_us": _time_stats(lane.times), "timed_ticks": int(lane.times.size)}
    lag = lag_ticks(lane.p_ee, lane.p_goal, settle)
    row["lag_ms"] = None if lag is None else lag * lane.dt * 1e3  # the end effector behind the goal
    eff = lane.effort[np.isfinite(lane.effort)]
    row["peak_effort_ratio"] = float(eff.max()) if eff.size else None  # a physics arm's max |effort| / limit
    return row


def _our_status(codes: np.ndarray) -> dict:
    c = np.bincount(codes.astype(np.int64), minlength=len(Status))
    return {st.label: int(c[st]) for st in Status if c[st]}


def _method_names(robot: Robot, methods, task: str = "pose") -> list[str]:
    return methods_for((3 if task == "position" else 6, robot.nv), methods, skip=(PLACO,))


def _method_row(robot: Robot, lane, pl, settle: int) -> tuple[dict, dict]:
    """A method's row, and its series for the plots, beside the placo of its pass."""
    row = _row(lane, settle)
    dist = _joint_distance(robot, lane.q, pl.q)
    row["joint_dist_to_placo_rad"] = {"mean": _err_stats(dist[settle:])["mean"],
                                      "max": _err_stats(dist[settle:])["max"]}
    t_placo = float(np.median(pl.times)) * 1e-3
    row["placo_median_us"] = t_placo
    row["median_vs_placo"] = row["tick_us"]["median"] / t_placo if t_placo > 0 else None
    status = _our_status(lane.status)
    row["clamps"] = {c: status.get(c, 0) for c in CLAMPS}
    row["status"] = status
    row["alpha"] = lane.ctl.alpha
    row["ref_mismatch_ticks"] = lane.ref_mismatch
    return row, {"pos": lane.err_p, "rot": lane.err_r, "dist": dist, "us": lane.times * 1e-3}


def _placo_row(stream: Stream, placos: list, settle: int) -> tuple[dict, dict]:
    """placo's row, its passes pooled, and its series."""
    placo = placos[0]
    pooled = np.concatenate([p.times for p in placos])
    prow = _row(placo, settle)
    prow["tick_us"] = _time_stats(pooled)
    prow["timed_ticks"] = int(pooled.size)
    prow["joint_dist_to_placo_rad"] = {"mean": 0.0, "max": 0.0}
    prow["placo_median_us"] = float(np.median(pooled)) * 1e-3
    prow["median_vs_placo"] = 1.0
    counts = np.bincount(placo.status.astype(np.int64), minlength=4)
    prow["status"] = {_PlacoLane.LABELS[c]: int(counts[c]) for c in range(4) if counts[c]}
    prow["clamps"] = {c: prow["status"].get(c, 0) for c in CLAMPS}
    prow["passes"] = len(placos)
    prow["median_us_per_pass"] = [float(np.median(p.times)) * 1e-3 for p in placos]
    prow["identical_passes"] = all(np.array_equal(p.q, placo.q) for p in placos)
    if placo.errors:
        prow["qp_errors"] = placo.errors
    return prow, {"pos": placo.err_p, "rot": placo.err_r, "dist": np.zeros(stream.n), "us": pooled * 1e-3}


def method_rows(stream: Stream, passes: list, settle: int) -> tuple[dict, dict]:
    """{name: row} (the methods, then placo) and the plots' series ({"t": ..., name: ...})."""
    rows, series = {}, {"t": stream.t - stream.t[0]}
    for lanes in passes:
        if len(lanes) < 2:
            continue
        lane, pl = lanes
        rows[lane.name], series[lane.name] = _method_row(stream.robot, lane, pl, settle)
    rows[PLACO], series[PLACO] = _placo_row(stream, [lanes[-1] for lanes in passes], settle)
    return rows, series


@reportclass
class ComparePlaco(Report):
    """How placo was set up (teleop.ik.reference.PlacoReference)."""

    posture_weight: float = fact("ik.posture_weight")
    regularization: float = fact("ik.damping squared")
    posture_mapping: str = fact("how its joints task maps our posture term (e.g. null-space)")
    posture_task_weight: float = fact("its joints task's weight")
    q_rest: list = fact("the posture it pulls toward (ours)", "rad, m")
    dt_s: float = fact("its step", "s")
    velocity_scale: float = fact("safety.velocity_scale, applied to the URDF's velocity limits")
    how: str = fact("what it runs, in words")


@reportclass
class CompareResult(Report):
    """What `teleop compare` found: `--json` prints it, compare.json (with --out) holds it."""

    compare: str = fact("the stream's label (scripted:NAME or the log's path)")
    source: dict = fact("the stream: its kind, trajectory or log, duration_s, ... (a map)")
    robot: str = fact("the robot model's name")
    task: str = fact("the live task (ik.task resolved)")
    orientation_weight: float = fact("weighted-pose's orientation weight, else 0", "m/rad")
    urdf: str = fact("the URDF's path")
    ee: str = fact("the end-effector frame")
    nq: int = fact("configuration size")
    nv: int = fact("velocity size")
    rate_hz: float = fact("the tick rate", "Hz")
    dt_s: float = fact("the tick", "s")
    ticks: int = fact("ticks in the stream")
    settle_s: float = fact("errors and joint distances count from t >= settle_s", "s")
    settle_ticks: int = fact("the first counted tick")
    q0: list = fact("the start configuration", "rad, m")
    controller: str = fact("what runs for each method, in words")
    placo: ComparePlaco = fact("placo's set-up")
    timer: str = fact("what is timed, in words")
    error: str = fact("the error measure, in words")
    config: dict = fact("the config the stream ran with (Config.to_dict())")
    machine: dict = fact("the machine (teleop.record.fingerprint.machine_info)")
    methods: dict = fact(
        "{method: row}, the methods then placo. A row: pos_err_m / rot_err_rad {mean, p99, max} (m, rad), "
        "error_samples, tick_us {median, p99, mean, max} (us), timed_ticks, joint_dist_to_placo_rad {mean, max}, "
        "placo_median_us (placo's median in the same pass), median_vs_placo (> 1: slower than placo), clamps "
        "{velocity-clamped, joint-limit}, status {label: ticks}, lag_ms (the end effector behind its goal: the "
        "shift minimising their RMS distance, ms), peak_effort_ratio (a physics arm's max |effort| / effort limit, "
        "else None); a method adds alpha and ref_mismatch_ticks; "
        "placo adds passes, median_us_per_pass, identical_passes and qp_errors (when its QP raised)")
    plots: list = fact("the PNG files written (with out_plots)", optional=True)
    logs: dict = fact("{lane: run folder} (with out_dir)", optional=True)
    rrd: str = fact("the Rerun recording written (with rrd_path)", optional=True)
    rrd_method: str = fact("the method it shows beside placo's ghost", optional=True)


def result_dict(label: str, stream: Stream, task, settle: int, settle_s: float, placo: _PlacoLane,
                rows: dict) -> CompareResult:
    """compare()'s result before its outputs (plots, logs, rrd) are added."""
    robot, cfg = stream.robot, stream.cfg
    ik, sf = cfg.ik, cfg.safety
    return CompareResult(
        compare=label, source=stream.source, robot=robot.model.name, task=task[0], orientation_weight=task[1],
        urdf=str(robot.urdf_path or ""), ee=robot.ee_frame, nq=robot.nq, nv=robot.nv,
        rate_hz=cfg.loop.rate_hz, dt_s=stream.dt, ticks=stream.n, settle_s=float(settle_s),
        settle_ticks=settle, q0=[float(x) for x in stream.q0],
        controller="teleop.control.pipeline.Pipeline (shaping -> Controller.tick -> SimulatedArm), "
                   "the config's parameters, ik.method varied",
        placo=ComparePlaco(posture_weight=ik.posture_weight, regularization=ik.damping ** 2,
                           posture_mapping=placo.placo.posture_mapping,
                           posture_task_weight=placo.placo.posture_task_weight,
                           q_rest=[float(x) for x in stream.q_rest], dt_s=stream.dt,
                           velocity_scale=sf.velocity_scale,
                           how="PlacoReference.step(q, T_goal) per tick, |dq| <= v_max dt, joint limits; its q "
                               "through the same SimulatedArm"),
        timer="time.perf_counter_ns around Controller.tick / PlacoReference.step only; each method beside "
              "its own placo, order alternating per tick; gc disabled",
        error="pose_errors(fk(q measured), goal of the tick) from t >= settle_s; goal = the shaped reference "
              "(relative mode: applied to the clutch pose)",
        config=cfg.to_dict(), machine=machine_info(), methods=rows)
