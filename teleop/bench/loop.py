"""``bench_loop``: the real live loop (``teleop.runner.run``, scripted figure-8) and the loop alone (an empty
tick), as FixedRateLoop measured them: missed deadlines, wake lateness, compute time; with ``record=True`` the
live loop records (both sinks, a temporary run folder) and the result adds the records written, dropped and
lost."""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

from teleop.bench.common import _bench_config, _children_cpu_s, _file_sizes, _nan_none, _say
from teleop.control.loop import FixedRateLoop
from teleop.errors import InputError
from teleop.record.fingerprint import machine_info
from teleop.report import Report, fact, reportclass
from teleop.robots import resolve as resolve_robot
from teleop.runner import loop_cpu, run as run_live

LOOP_GOAL_MISSED = 0           # bench_loop's goal: no missed deadline ...
LOOP_GOAL_P999_US = 100.0      # ... and wake lateness p99.9 <= 100 us (1 kHz, 60 s, idle machine)
LOOP_GOAL_DROPS = 0            # ... and, recording, no dropped (or lost) record


@reportclass
class LoopGoal(Report):
    """bench loop's goal."""

    missed_deadlines: int = fact("missed deadlines at most")
    lateness_p999_us_max: float = fact("wake lateness p99.9 at most", "us")
    dropped_records: int = fact("dropped records at most (recording only)", optional=True)


@reportclass
class BenchLoop(Report):
    """`teleop bench loop --json`: the live loop, then the loop alone (bench_loop's docstring)."""

    benchmark: str = fact('"loop"')
    rate_hz: float = fact("the loop rate", "Hz")
    duration_s: float = fact("each variant's duration", "s")
    method: str = fact("the IK method")
    robot: str = fact("robot.urdf (a preset's name or a path)")
    ee: str = fact("the end-effector frame")
    source: str = fact("the target source (scripted figure8)")
    record: bool = fact('the "recorded" variant (MCAP + Rerun) instead of "controller"')
    record_settings: dict | None = fact("record.mcap, rerun, tf_every, ring_rows, flush_s (None without record)")
    spin_margin_s: float = fact("loop.spin_margin_s", "s")
    realtime_requested: object = fact("loop.realtime as asked (auto, true, false)")
    cpu_requested: object = fact("loop.cpu as asked")
    goal: LoopGoal = fact("the goal")
    machine: dict = fact("the machine (teleop.record.fingerprint.machine_info)")
    variants: dict = fact(
        "{controller or recorded, empty: variant}: ticks, deadlines, missed_deadlines, lateness_us and compute_us "
        "{p50, p99, p99.9, max} (us), scheduler, affinity, memory_locked, realtime_fallback, load1_before, "
        "goal_met; the live one adds stopped_by, tracking_error_m, status_counts, source (the run summary's), "
        "\"recorded\" adds record {rows, written, drops, lost, sink_errors, sinks, bytes, bytes_per_tick, "
        "writer_cpu_s, errors}")


def _loop_goal(missed: int, p999_us) -> bool:
    return missed <= LOOP_GOAL_MISSED and p999_us is not None and p999_us <= LOOP_GOAL_P999_US


def _record_goal(rec: dict) -> bool:
    """Every row put was written by every sink: no drop, nothing lost, no sink error."""
    return (rec.get("drops") == LOOP_GOAL_DROPS and not rec.get("lost") and not rec.get("sink_errors")
            and rec.get("written") == rec.get("rows"))


def _empty_loop(cfg, rate_hz: float, duration_s: float, say) -> dict:
    """bench_loop's "empty" variant: FixedRateLoop.run with a no-op tick and the loop settings of `cfg`."""
    load1 = os.getloadavg()[0]
    say(f"empty loop (no-op tick) at {rate_hz:g} Hz for {duration_s:g} s (load {load1:.2f}) ...")
    loop = FixedRateLoop(rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                         priority=cfg.loop.priority, cpu=loop_cpu(cfg))
    st = loop.run(lambda k, t: None, duration_s=duration_s)
    v = {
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
    return v


def bench_loop(duration_s: float = 60.0, rate_hz: float = 1000.0, method: str = "dls", *, record: bool = False,
               realtime: bool | str = "auto", cpu: int | str | None = "auto", urdf: str | None = None,
               ee: str | None = None,
               progress: bool = True) -> BenchLoop:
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

    variants["empty"] = _empty_loop(cfg, rate_hz, duration_s, say)
    for v in variants.values():
        v["goal_met"] = _loop_goal(v["missed_deadlines"], v["lateness_us"]["p99.9"])
        if "record" in v:
            v["goal_met"] = v["goal_met"] and _record_goal(v["record"])

    return _loop_result(cfg, rate_hz, duration_s, method, record, variants)


def _loop_result(cfg, rate_hz: float, duration_s: float, method: str, record: bool, variants: dict) -> BenchLoop:
    """bench_loop's result: its settings, the goal and the variants."""
    goal = LoopGoal(missed_deadlines=LOOP_GOAL_MISSED, lateness_p999_us_max=LOOP_GOAL_P999_US)
    if record:
        goal.dropped_records = LOOP_GOAL_DROPS
    return BenchLoop(
        benchmark="loop", rate_hz=float(rate_hz), duration_s=float(duration_s), method=method,
        robot=str(cfg.robot.urdf), ee=resolve_robot(cfg.robot.urdf, cfg.robot.ee or None)[1],
        source="scripted figure8", record=bool(record),
        record_settings={k: getattr(cfg.record, k) for k in ("mcap", "rerun", "tf_every", "ring_rows", "flush_s")}
        if record else None,
        spin_margin_s=cfg.loop.spin_margin_s, realtime_requested=cfg.loop.realtime, cpu_requested=cfg.loop.cpu,
        goal=goal, machine=machine_info(), variants=variants)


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

