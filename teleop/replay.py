"""`teleop replay LOG`: re-run a recorded run offline, bit for bit, or as a what-if.

    log = load_log("logs/RUN")                      # a run folder or its run.mcap (finalized or not)
    r = replay(log)                                 # the recorded config: r["bit_identical"]
    r = replay(log, ["ik.method=pinv"], out_dir="logs/RUN-pinv")   # a what-if, written as a run folder
    print(format_report(r))

Reading the log (``load_log``, the ``Log``): teleop.record.log (load_log, Log and ReplayError are also
importable from here). The report's text and JSON forms: teleop.replay_report (format_report, report_json).

Replaying (``replay``). Robot, Controller, SimulatedArm and Pipeline are built exactly as
teleop.runner.Run.build does, from the log's URDF text, q0 and config (plus overrides); then for each
recorded executed tick n: t = deadline_s[n], target = the n-th poll of teleop.sources.replay.ReplaySource
(inputs.get(tick[n])), pipe.step(target, t) — no clock, no sleeping. The replayed q (the arm's measured
configuration at the start of the tick), q_cmd and v_cmd are compared with the recorded ones in the
JointState representation (bit for bit), and status, mode, iterations and error norms tick by tick. With
``out_dir`` every replayed tick is recorded like a live run (teleop.runner.make_recorder and RowFiller:
run.mcap and run.rrd with the recorded stamps; lateness and compute NaN), plus config.toml and
replay.json (the report). The report: teleop.replay_report.ReplayReport, read like a dict, every key declared
there with its unit and meaning (docs/FORMATS.md "Replay report" is generated from it); its to_json() leaves out
``per_tick``'s numpy arrays (report_json(r, per_tick=True) has them as lists). In short: bit_identical (q, q_cmd,
v_cmd, status, ctl_mode, iterations and error norms all equal bit for bit), the largest differences and the
first differing tick, per-field counts, the fingerprint's comparison, what_if and config_changes, recorded vs
replayed statistics side by side (comparison), speed, warnings.
``strict=True`` raises ReplayMismatch (carrying the report, after writing out_dir) on any difference:
joints or fields not bit-identical, a fingerprint mismatch, or a changed config.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleop.errors import ReplayError, TeleopError
from teleop.record.fingerprint import arithmetic_note, compare_fingerprints
from teleop.record.log import Log, config_from_dict, flatten_config, joint_layout, joint_positions, load_log
from teleop.replay_compiled import compiled_pipeline
from teleop.replay_report import (ReplayComparison, ReplayMethod, ReplayRecord, ReplayReport, ReplaySide,
                                  ReplaySpeed, format_report, report_json)
from teleop.stats import percentile, summary

__all__ = ["Log", "ReplayError", "ReplayMismatch", "ReplayReport", "format_report", "load_log", "replay", "report_json",
           "resolve_config"]

# config keys that do not change what the controller computes in a replay
INERT_PREFIXES = ("source.", "run.", "record.")
INERT_KEYS = ("loop.spin_margin_s", "loop.realtime", "loop.priority", "loop.cpu")
ROBOT_KEYS = ("robot.urdf", "robot.ee")
# the modules replay runs on (imported by replay before it reads a log)
_CHAIN_MODULES = ("teleop.config", "teleop.control.controller", "teleop.control.pipeline", "teleop.record.rows",
                  "teleop.robot", "teleop.runner", "teleop.sim", "teleop.sources.replay")


class ReplayMismatch(Exception):
    """strict replay found a difference; ``.report`` is the full report."""

    def __init__(self, report: dict):
        self.report = report
        super().__init__("replay differs from the recording: " + ", ".join(_difference_reasons(report)))


# =============================================================================================== set-up
def _current_fingerprint(ik_path: str) -> dict:
    from teleop.record.fingerprint import fingerprint
    return fingerprint(ik_kernel=ik_path)


def resolve_config(log: Log, overrides=None, config_path=None):
    """(Config, {key: [recorded, replayed]}): the recorded config, then the TOML file at config_path (its
    keys only), then overrides (["key=value"] or {key: value})."""
    from teleop.config import FIELDS, read_keys
    from teleop.errors import ConfigError

    extra: dict = {}
    if config_path is not None:
        try:
            extra.update(read_keys(config_path))
        except ConfigError as exc:
            raise ReplayError(str(exc)) from None
    if isinstance(overrides, dict):
        extra.update(overrides)
    elif overrides:
        for item in overrides:
            if "=" not in item:
                raise ReplayError(f"--set {item}: expected key=value")
            k, v = (s.strip() for s in item.split("=", 1))
            if k not in FIELDS:
                from teleop.config import _hint
                raise ReplayError(f"--set {item}: unknown key {k!r}{_hint(k, FIELDS)}")
            extra[k] = v
    cfg, _ = config_from_dict(log.config_dict, extra, where="replay config")
    a, b = flatten_config(log.config.to_dict()), flatten_config(cfg.to_dict())
    changes = {k: [a.get(k), b.get(k)] for k in b if a.get(k) != b.get(k)}
    bad = [k for k in ROBOT_KEYS if k in changes]
    if bad:
        raise ReplayError(f"cannot replay on another robot ({', '.join(bad)} changed): the recorded inputs are "
                          "for the recorded robot")
    return cfg, changes


def _effective(changes: dict) -> dict:
    return {k: v for k, v in changes.items() if not k.startswith(INERT_PREFIXES) and k not in INERT_KEYS}


def _stats(x: np.ndarray) -> dict:
    """mean, p50, p99, max and n of x's finite values (None but n when there is none)."""
    x = np.asarray(x, float)
    s = summary(x[np.isfinite(x)])
    return {k: s[k] for k in ("mean", "p50", "p99", "max", "n")}


def _counts(values: np.ndarray, names: dict) -> dict:
    u, c = np.unique(np.asarray(values, np.int64), return_counts=True)
    return {names.get(int(k), str(int(k))): int(n) for k, n in zip(u, c)}


def _bits_differ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per row: any element differs bit for bit (NaN == NaN when their bits are equal)."""
    a = np.ascontiguousarray(a, np.float64)
    b = np.ascontiguousarray(b, np.float64)
    d = a.view(np.uint64) != b.view(np.uint64)
    return d.reshape(len(d), -1).any(axis=1) if d.ndim > 1 else d


def _first(mask: np.ndarray, ticks: np.ndarray):
    i = np.flatnonzero(mask)
    return None if not len(i) else int(ticks[i[0]])


def _difference_reasons(r: dict) -> list[str]:
    out = []
    if not r.get("bit_identical"):
        out.append(f"not bit-identical (max |dq_cmd| {r.get('max_abs_dq_cmd'):.3g}, first differing tick "
                   f"{r.get('first_diff_tick')})")
    fp = r.get("fingerprint") or {}
    if not fp.get("match"):
        out.append("fingerprint " + ("differs: " + ", ".join(fp.get("differs", [])) if fp.get("recorded")
                                     else "missing from the log"))
    note = arithmetic_note(fp)
    if note:
        out.append(note)
    if r.get("what_if"):
        out.append("config changed: " + ", ".join(r.get("config_changes", {})))
    return out


# =============================================================================================== replay
@dataclass
class _Chain:
    """What replay runs: the robot, the initial q, controller, simulated arm, the compiled chain (None: the Python
    loop, tick by tick), its source (None on the compiled chain), the Run and the Pipeline, as Run.build."""

    robot: object
    q0: np.ndarray
    ctl: object
    sim: object
    compiled: object
    src: object
    run: object
    pipe: object


@dataclass
class _Replayed:
    """Per replayed tick: q (the arm's measured configuration at the start of the tick), q_cmd, v_cmd, the error
    norms, status, controller mode, iterations and whether it had a goal."""

    q: np.ndarray
    q_cmd: np.ndarray
    v_cmd: np.ndarray
    err_pos_m: np.ndarray
    err_rot_rad: np.ndarray
    status: np.ndarray
    ctl_mode: np.ndarray
    iterations: np.ndarray
    has_goal: np.ndarray

    @classmethod
    def empty(cls, n: int, nq: int, nv: int) -> "_Replayed":
        return cls(np.empty((n, nq)), np.empty((n, nq)), np.empty((n, nv)), np.empty(n), np.empty(n),
                   np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, bool))


def _recorded_ik_path(log: Log, cfg, changes: dict):
    """cfg with the recorded IK code path (compiled or numpy), for a bit-identical replay, unless ik.kernel is
    changed."""
    if "ik.kernel" not in changes:
        path = (log.fingerprint or {}).get("ik_kernel")
        if path in ("compiled", "numpy"):
            from teleop.ik import kernel as kernel_mod
            use = "on" if path == "compiled" and kernel_mod.available() else "off"
            cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, kernel=use))
    return cfg


def _build(log: Log, cfg, changes: dict) -> _Chain:
    """Robot, Controller, the simulated arm (runner.make_arm: kinematic or MuJoCo) and Pipeline exactly as
    teleop.runner.Run.build, from the log's URDF text,
    q0 and the config."""
    from teleop.control.controller import Controller
    from teleop.control.pipeline import Pipeline
    from teleop.robot import Robot
    from teleop.runner import Run, controller_params, make_arm
    from teleop.sources.replay import ReplaySource

    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(log.freeze))
    # the initial q: bit for bit the recorded one, unless robot.q0 is changed (then as Run.build does)
    if "robot.q0" in changes:
        from teleop.robots import PRESETS, start_pose

        q0 = start_pose(robot, PRESETS.get(cfg.robot.urdf), cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None).q
    else:
        q0 = log.q0.copy()
    q_rest = cfg.ik.q_rest or q0  # as Run.build
    try:
        ctl = Controller(robot, controller_params(cfg), q_rest=np.asarray(q_rest, float))
        sim = make_arm(robot, q0, 1.0 / cfg.loop.rate_hz, cfg.sim)
    except (TeleopError, ValueError) as exc:
        raise ReplayError(f"cannot build the controller: {exc}") from None
    compiled = compiled_pipeline(ctl, sim, cfg, log, robot)  # None: the Python loop, tick by tick
    src = ReplaySource(log) if compiled is None else None  # (it builds log.inputs; the compiled chain reads
    built = Run(cfg, robot, ctl, sim, src, q0)              # the records when it can: run_args)
    pipe = Pipeline(ctl, sim, cfg.shaping.to_shaping_config())
    return _Chain(robot, q0, ctl, sim, compiled, src, built, pipe)


def _warnings(log: Log, ctl, changes: dict) -> tuple[list, dict]:
    """(the report's warnings so far, the fingerprint comparison with this process's)."""
    warnings = list(log.warnings)
    fpc = compare_fingerprints(log.fingerprint, _current_fingerprint(ctl.path))
    if not fpc["recorded"]:
        warnings.append("the log has no fingerprint: a bit-identical replay cannot be promised")
    elif fpc["differs"]:
        warnings.append("the environment differs from the recording's (" + ", ".join(fpc["differs"])
                        + "): the replay may differ bit for bit")
    if arithmetic_note(fpc):
        warnings.append(arithmetic_note(fpc))
    if not log.contiguous:
        warnings.append("executed ticks are missing from the log (lost rows): the targets of the missing ticks "
                        "are unknown, so the replay diverges from the first gap")
    if "loop.rate_hz" in changes:
        warnings.append("loop.rate_hz changed: the controller's dt changes, the ticks stay at the recorded deadlines")
    if log.inhibit_tick is not None:
        warnings.append(f"the live run's log failed at tick {log.inhibit_tick} (summary.json): targets are "
                        "inhibited after it, as live")
    return warnings, fpc


def _physics_warnings(log: Log, sim, changes: dict) -> list:
    """A physics arm's (teleop.physics.MujocoArm's) bits depend on the MuJoCo build and the compiled model: the log's
    metadata "sim" records both (runner.record_meta); a difference is said (unless a sim.* key was changed)."""
    rec = log.meta.get("sim") or {}
    if not rec.get("model_hash") or any(k.startswith("sim.") for k in changes):
        return []
    out = []
    if rec.get("mujoco") != getattr(sim, "mujoco_version", None):
        out.append(f"mujoco {getattr(sim, 'mujoco_version', None)} here, {rec.get('mujoco')} in the recording: the "
                   "physics arm's steps may differ bit for bit")
    if rec["model_hash"] != getattr(sim, "model_hash", None):
        out.append("the physics model differs from the recorded one (MuJoCo model hash): the replay may differ bit "
                   "for bit")
    return out


def _open_recorder(chain: _Chain, log: Log, cfg, changes: dict, out_dir: Path | None) -> tuple:
    """(recorder, RowFiller, import_s) recording the replay into out_dir like a live run (teleop.runner's
    make_recorder, the recorded stamps); (None, None, 0.0) without out_dir (or a recorder)."""
    from teleop.record.rows import RowFiller
    from teleop.runner import make_recorder

    rec = filler = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        rec = make_recorder(chain.run, out_dir)
        if rec is not None:
            rec.meta["t0_unix_ns"] = int(log.meta.get("t0_unix_ns", int(log.stamp_ns[0])))
            rec.meta["seeds"] = log.meta.get("seeds", rec.meta.get("seeds"))
            rec.meta.setdefault("extra", {})
            rec.meta["extra"] |= {"replay_of": str(log.path), "replay_config_changes": changes,
                                 "replay_recorded_method": log.method}
            filler = RowFiller(chain.robot.nq, chain.robot.nv, cfg.ik.method, float(log.deadline_s[0]),
                               int(log.stamp_ns[0]))
    import_s = 0.0
    if rec is not None:  # the sinks' modules (the Rerun SDK: ~0.5 s) are start-up, not replay: imported before
        from teleop.record.writer import sink_factory  # the timed region, their time reported as import_s

        t_imp = time.perf_counter()
        for spec, _ in rec.sinks:
            sink_factory(spec)
        import_s = time.perf_counter() - t_imp
    return rec, filler, import_s


def _run_compiled(compiled, log: Log, rec, out: _Replayed):
    """Every tick in C++ (in blocks while the sinks write them, with a recorder): the recorder's report or None."""
    rec_report = None
    rows, produce = compiled(log, shared=rec is not None)
    if rec is not None:
        rec_report = rec.write_all(rows, produce=produce)
    else:
        produce(0, len(rows))
    out.q[:] = rows["q"]
    out.q_cmd[:] = rows["q_cmd"]
    out.v_cmd[:] = rows["v_cmd"]
    out.err_pos_m[:] = rows["err_pos_m"]
    out.err_rot_rad[:] = rows["err_rot_rad"]
    out.status[:] = rows["status"]
    out.ctl_mode[:] = rows["ctl_mode"]
    out.iterations[:] = rows["iterations"]
    out.has_goal[:] = ~np.isnan(rows["goal_p"][:, 0])
    return rec_report


def _run_python(chain: _Chain, log: Log, rec, filler, out: _Replayed):
    """Tick by tick: for each recorded executed tick n, target = the n-th poll of the ReplaySource, t =
    deadline_s[n], pipe.step(target, t) (each row recorded, with a recorder): the recorder's report or None."""
    src, pipe = chain.src, chain.pipe
    q_out, qc_out, v_out, ep, er = out.q, out.q_cmd, out.v_cmd, out.err_pos_m, out.err_rot_rad
    status, mode, iters, has_goal = out.status, out.ctl_mode, out.iterations, out.has_goal
    ctl_code = {"track": 0, "hold": 1, "halt": 2}
    n_loop = log.ticks
    ticks = log.tick
    dls = log.deadline_index
    inhibit_after = log.inhibit_tick
    nan = math.nan
    rec_report = None
    deadlines = [float(t) for t in log.deadline_s] if n_loop else []
    try:
        if rec is not None and n_loop:
            rec.start()
            cap = rec.capacity
        for i in range(n_loop):
            target = src.poll()
            q = pipe.q
            t = deadlines[i]
            ref, q_cmd, st_code = pipe.step(target, t)
            st = pipe.state
            q_out[i] = q
            qc_out[i] = q_cmd
            v_out[i] = st.v
            ep[i] = st.err_pos_m
            er[i] = st.err_rot_rad
            status[i] = int(st_code)
            mode[i] = ctl_code[st.mode]
            iters[i] = st.iterations
            has_goal[i] = st.goal is not None
            if rec is not None:
                while rec.accepted - rec.written >= cap:  # back-pressure: never drop a replayed row
                    if not rec.alive:
                        break
                    time.sleep(0.0005)
                rec.put(filler.fill(i, int(dls[i]), t, nan, nan, target, ref, st, q, q_cmd, st_code))
            if inhibit_after is not None and int(ticks[i]) == inhibit_after and not st.inhibit:
                st.inhibit = True
    finally:
        if rec is not None and n_loop:
            rec_report = rec.stop()
    return rec_report


def _differences(log: Log, robot, out: _Replayed) -> tuple:
    """(|dq|, |dq_cmd|, |dv_cmd| per tick and joint, {field: per tick, differs bit for bit}): the replayed q and
    q_cmd against the recorded ones in the JointState representation (continuous joints' differences wrapped
    into (-pi, pi]), status, mode, iterations and error norms tick by tick."""
    qj = joint_positions(robot, out.q)
    qcj = joint_positions(robot, out.q_cmd)
    _, cont = joint_layout(robot)

    def absdiff(a, b):
        d = a - b
        if len(cont):
            d[:, cont] = (d[:, cont] + math.pi) % (2 * math.pi) - math.pi
        return np.abs(d)

    dq = absdiff(qj, log.q_joint)
    dqc = absdiff(qcj, log.q_cmd_joint)
    dv = np.abs(out.v_cmd - log.v_cmd)
    masks = {
        "q": _bits_differ(qj, log.q_joint),
        "q_cmd": _bits_differ(qcj, log.q_cmd_joint),
        "v_cmd": _bits_differ(out.v_cmd, log.v_cmd),
        "status": out.status != log.status,
        "ctl_mode": out.ctl_mode != log.ctl_mode,
        "iterations": out.iterations != log.iterations,
        "err_pos_m": _bits_differ(out.err_pos_m, log.err_pos_m),
        "err_rot_rad": _bits_differ(out.err_rot_rad, log.err_rot_rad),
    }
    return dq, dqc, dv, masks


def _comparison(log: Log, out: _Replayed, dist: np.ndarray) -> ReplayComparison:
    """The report's "comparison": recorded vs replayed side by side, and the joint-space distance."""
    from teleop.control.controller import Status

    status_names = {int(k): v for k, v in (log.meta.get("status_codes") or {}).items()} or \
        {int(s): s.label for s in Status}
    mode_names = dict(enumerate(log.meta.get("ctl_modes") or ("track", "hold", "halt")))
    rec_goal = np.isfinite(log.goal_p[:, 0])

    def side(err_p, err_r, goal, it, stt, md):
        return ReplaySide(error_pos_m=_stats(np.where(goal, err_p, np.nan)),
                          error_rot_rad=_stats(np.where(goal, err_r, np.nan)),
                          iterations={"total": int(it.sum()), "mean": float(it.mean()), "max": int(it.max())},
                          status_counts=_counts(stt, status_names), ctl_mode_counts=_counts(md, mode_names))

    return ReplayComparison(
        recorded=side(log.err_pos_m, log.err_rot_rad, rec_goal, log.iterations, log.status, log.ctl_mode),
        replayed=side(out.err_pos_m, out.err_rot_rad, out.has_goal, out.iterations, out.status, out.ctl_mode),
        joint_distance={"max": float(dist.max()), "mean": float(dist.mean()), "p99": percentile(dist, 99)})


def _report(log: Log, cfg, changes: dict, out: _Replayed, robot, fpc: dict, warnings: list, speed: ReplaySpeed,
            out_dir: Path | None) -> tuple[ReplayReport, dict]:
    """(the report without its record, differences, strict_failed and per_tick entries; the per-tick arrays
    it will hold)."""
    ticks = log.tick
    dq, dqc, dv, masks = _differences(log, robot, out)
    fields = {k: {"differing_ticks": int(m.sum()), "first_tick": _first(m, ticks)} for k, m in masks.items()}
    anyd = np.zeros(log.ticks, bool)
    for m in masks.values():
        anyd |= m
    identical = not anyd.any()
    dist = np.sqrt((dq ** 2).sum(axis=1))
    report = ReplayReport(
        log=str(log.path), finalized=log.finalized, ticks=log.ticks, first_tick=int(ticks[0]),
        last_tick=int(ticks[-1]), contiguous=log.contiguous, inputs=log.input_count, rate_hz=cfg.loop.rate_hz,
        method=ReplayMethod(recorded=log.method, replayed=cfg.ik.method),
        bit_identical=bool(identical),
        max_abs_dq_cmd=float(dqc.max()), max_abs_dq=float(dq.max()), max_abs_dv_cmd=float(dv.max()),
        first_diff_tick=_first(anyd, ticks), fields=fields,
        fingerprint=fpc,
        what_if=bool(_effective(changes)) or "robot.q0" in changes, config_changes=changes,
        comparison=_comparison(log, out, dist),
        warnings=warnings,
        speed=speed,
        out=None if out_dir is None else str(out_dir))
    per_tick = {
        "tick": ticks.copy(), "deadline_s": log.deadline_s.copy(),
        "err_pos_m": {"recorded": log.err_pos_m.copy(), "replayed": out.err_pos_m},
        "err_rot_rad": {"recorded": log.err_rot_rad.copy(), "replayed": out.err_rot_rad},
        "status": {"recorded": log.status.copy(), "replayed": out.status},
        "ctl_mode": {"recorded": log.ctl_mode.copy(), "replayed": out.ctl_mode},
        "iterations": {"recorded": log.iterations.copy(), "replayed": out.iterations},
        "joint_distance": dist, "abs_dq_cmd": dqc.max(axis=1), "abs_dq": dq.max(axis=1),
        "q": out.q, "q_cmd": out.q_cmd, "v_cmd": out.v_cmd,
    }
    return report, per_tick


def _speed(log: Log, wall: float, import_s: float, compiled: bool) -> ReplaySpeed:
    duration = float(log.deadline_s[-1] - log.deadline_s[0]) + 1.0 / log.rate_hz  # the recorded span
    return ReplaySpeed(wall_s=wall, ticks_per_s=log.ticks / wall if wall > 0 else None,
                       x_realtime=duration / wall if wall > 0 else None,
                       read_s=log.read_s, import_s=import_s, path="compiled" if compiled else "python",
                       x_realtime_with_reading=duration / (wall + log.read_s) if wall + log.read_s > 0 else None)


def replay(log, overrides=None, out_dir=None, strict: bool = False, config_path=None) -> ReplayReport:
    """Re-run the log's ticks through shaping, controller and simulated arm in simulated time and compare
    with the recording (see the module docstring for the report). ``log``: a Log or a path."""
    from teleop.config import dump

    for name in _CHAIN_MODULES:  # first, as replay always has: a log given as a path is then read with them
        importlib.import_module(name)  # loaded (load_log's read_s: its reading alone)
    if not isinstance(log, Log):
        log = load_log(log)
    if log.ticks == 0:
        raise ReplayError(f"{log.path}: the log holds no tick to replay")
    cfg, changes = resolve_config(log, overrides, config_path)
    cfg = _recorded_ik_path(log, cfg, changes)
    chain = _build(log, cfg, changes)
    warnings, fpc = _warnings(log, chain.ctl, changes)
    warnings += _physics_warnings(log, chain.sim, changes)
    out = _Replayed.empty(log.ticks, chain.robot.nq, chain.robot.nv)
    out_dir = None if out_dir is None else Path(out_dir)
    rec, filler, import_s = _open_recorder(chain, log, cfg, changes, out_dir)
    t_wall = time.perf_counter()
    if chain.compiled is not None:  # every tick in C++
        rec_report = _run_compiled(chain.compiled, log, rec, out)
    else:
        rec_report = _run_python(chain, log, rec, filler, out)
    wall = time.perf_counter() - t_wall

    speed = _speed(log, wall, import_s, chain.compiled is not None)
    report, per_tick = _report(log, cfg, changes, out, chain.robot, fpc, warnings, speed, out_dir)
    if rec_report is not None:
        report.record = ReplayRecord(written=rec_report.get("written"), drops=rec_report.get("drops"),
                                     sink_errors=rec_report.get("sink_errors"),
                                     files=[str(out_dir / f) for f in ("run.mcap", "run.rrd")
                                            if (out_dir / f).exists()])
        if rec_report.get("drops") or rec_report.get("sink_errors"):
            warnings.append(f"the replay's recording lost rows (drops {rec_report.get('drops')}, sink errors "
                            f"{rec_report.get('sink_errors')})")
    diff = _difference_reasons(report)
    report.differences = diff
    report.strict_failed = bool(strict and diff)
    if out_dir is not None:
        dump(cfg, out_dir / "config.toml")
        (out_dir / "replay.json").write_text(json.dumps(report.to_json(), indent=2, default=str) + "\n")
    report.per_tick = per_tick
    if strict and diff:
        raise ReplayMismatch(report)
    return report


# =============================================================================================== CLI
def add_replay_parser(sub) -> argparse.ArgumentParser:
    """`teleop replay` on an argparse subparsers object (cli.build_parser)."""
    from teleop.config import add_sim_flag

    s = sub.add_parser("replay", help="re-run a recorded log offline (bit-identical check, or a what-if)",
                       description="Re-run a recorded run's shaping, controller and simulated arm in simulated "
                                   "time from its MCAP log and compare with the recording.")
    s.add_argument("log", help="run folder or run.mcap")
    s.add_argument("--method", help="what-if: IK method (ik.method)")
    s.add_argument("--alpha", type=float, help="what-if: partial-step factor (ik.alpha)")
    s.add_argument("--config", help="what-if: TOML whose keys override the recorded config")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="what-if: override a config key (repeatable)")
    add_sim_flag(s)  # what-if: another simulated arm
    s.add_argument("--out", help="write the replay as a run folder (run.mcap, run.rrd, config.toml, replay.json)")
    s.add_argument("--strict", action="store_true", help="exit 1 on any difference (joints, fingerprint, config)")
    s.add_argument("--per-tick", action="store_true", help="--json: include the per-tick arrays")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_replay)
    return s


def cmd_replay(args) -> int:
    """0: replayed (and, with --strict, no difference); 1: --strict and a difference; 2: bad input."""
    sets = list(args.set or []) + [f"sim.kind={args.sim}"] * bool(getattr(args, "sim", None))
    if args.method is not None:
        sets.append(f"ik.method={args.method}")
    if args.alpha is not None:
        sets.append(f"ik.alpha={args.alpha}")
    code = 0
    try:
        log = load_log(args.log)
        try:
            r = replay(log, sets, out_dir=args.out, strict=args.strict, config_path=args.config)
        except ReplayMismatch as exc:
            r, code = exc.report, 1
    except (TeleopError, OSError) as exc:
        print(f"teleop replay: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report_json(r, per_tick=args.per_tick)))
    else:
        print(format_report(r))
    if r["warnings"] and args.json:
        for w in r["warnings"]:
            print(f"teleop replay: warning: {w}", file=sys.stderr)
    return code


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="teleop")
    add_replay_parser(p.add_subparsers(dest="cmd", required=True))
    args = p.parse_args(["replay", *(sys.argv[1:] if argv is None else argv)])
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
