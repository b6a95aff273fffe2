"""The run summary (`teleop run --json`, summary.json): its declared keys (RunSummary), its assembly from a
finished loop (``build_summary``, ``record_summary``) and its text form (``format_summary``).

docs/FORMATS.md's "Summary" table is generated from these declarations (``python -m teleop.report``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from teleop.control.controller import Status
from teleop.report import OMIT, Report, fact, reportclass


@reportclass
class LoopPercentiles(Report):
    """FixedRateLoop's percentiles of one per-tick time (NaN with no tick)."""

    p50: float = fact("median")
    p99: float = fact("99th percentile")
    p99_9: float = fact("99.9th percentile", key="p99.9")
    max: float = fact("maximum")


@reportclass
class Spread(Report):
    """Percentiles of a per-tick value over the finite samples (all None, and no mean, without one)."""

    p50: float | None = fact("median")
    p99: float | None = fact("99th percentile")
    max: float | None = fact("maximum")
    mean: float = fact("mean (absent without a sample)", optional=True)

    @classmethod
    def of(cls, a: np.ndarray, scale: float = 1.0) -> "Spread":
        a = a[np.isfinite(a)]
        if a.size == 0:
            return cls(p50=None, p99=None, max=None)
        p50, p99, mx = np.percentile(a, (50, 99, 100))
        return cls(p50=float(p50) * scale, p99=float(p99) * scale, max=float(mx) * scale,
                   mean=float(a.mean()) * scale)


@reportclass
class RunEvents(Report):
    """Mode transitions over the run."""

    hold: int = fact("transitions into hold (stale or released input: converging to the last goal)")
    halt: int = fact("transitions into halt (decelerated to rest)")
    resume: int = fact("transitions back to tracking")
    log_failed_tick: int = fact("the tick at which the recording was found failing (nothing new is applied "
                                "from then on: the arm holds, then halts); absent when it did not fail", optional=True)


@reportclass
class StartPoseSummary(Report):
    """The start configuration and why it was chosen (teleop.robots.StartPose; Config, "Start pose")."""

    robot: str = fact("the preset's name, or the URDF path")
    ee: str = fact("the end-effector frame")
    q: list = fact("Pinocchio's q, nq entries", "rad, m")
    source: str = fact("where it came from: `robot.q0`, `srdf:NAME`, `preset`, `middle`, `sample I/N`")
    conditioning: float | None = fact("the length-scaled Jacobian's condition number there (None: not finite)")
    limit: float = fact("the rule's bound on the conditioning")
    passes: bool = fact("whether it is within the bound")
    reason: str = fact("why this pose, in words")


@reportclass
class SinkSummary(Report):
    """One sink's account of the recording."""

    sink: str = fact("the sink's class name (McapSink, RerunSink, ZenohStateSink)")
    rows: int | None = fact("rows it wrote")
    lost: int | None = fact("rows it lost")
    error: str | None = fact("its error, None when it had none")


@reportclass
class RecordSummary(Report):
    """The recorder's account (with a run folder)."""

    rows: int = fact("rows put into the ring (one per executed tick)")
    written: int | None = fact("rows the writer process took from the ring")
    drops: int | None = fact("rows dropped because the ring was full (the goal is 0)")
    sink_errors: int | None = fact("sink errors")
    lost: int = fact("rows some sink did not write (all that the writer never took when it died)")
    sinks: list[SinkSummary] = fact("one entry per sink")
    files: list = fact("the log files written (run.mcap, run.rrd)")


@reportclass
class RunSummary(Report):
    """What a run did: `teleop run --json` prints it, summary.json holds it."""

    ticks: int = fact("executed ticks")
    deadlines: int = fact("deadlines passed; always ticks + missed_deadlines = deadlines")
    missed_deadlines: int = fact("deadlines skipped because a tick ran late")
    rate_hz: float = fact("the loop rate", "Hz")
    stopped_by: str = fact("`duration`, `SIGINT` or `SIGTERM`")
    lateness_us: LoopPercentiles = fact("wake time - deadline", "us")
    compute_us: LoopPercentiles = fact("time spent in the tick", "us")
    tracking_error_m: Spread = fact("the end-effector's distance to the goal, after the first second", "m")
    tracking_error_rad: Spread = fact("the end-effector's rotation angle to the goal, after the first second",
                                      "rad")
    receive_to_applied_ms: Spread = fact(
        "kernel receive timestamp of a target -> the poll of the tick at which it first shapes the reference "
        "(the reference then runs one input period behind on purpose)", "ms")
    source: dict = fact(
        "`kind` and the source's counters (a map): for UDP `read`, `accepted`, `rejected` {reason: count}, "
        "`returned`, `superseded`, `flood`, `session_changes`, `kernel_drops`; for zenoh the same, "
        "`kernel_drops` being the receive deque's drops; `rejected` has every reason as a key, zeros included "
        "(Checks and reject reasons; a summary written before `out-of-range` existed lacks that key); "
        "scripted: `emitted`, `returned`")
    status_counts: dict = fact("{status label: ticks} of the statuses that occurred (Status codes below)")
    events: RunEvents = fact("mode transitions")
    method: str = fact("the IK method (ik.method)")
    task: str = fact("the live task the controller ran (ik.task resolved)")
    orientation_weight: float = fact("weighted-pose's orientation weight, else 0", "m/rad")
    scheduler: str = fact("the loop thread's policy during the run: `SCHED_FIFO` or `SCHED_OTHER`")
    affinity: list = fact("the CPUs it could run on (one when pinned)")
    memory_locked: bool = fact("the process's memory was locked (mlockall) for the run")
    realtime_fallback: str | None = fact(
        "null, or what of loop.realtime was not obtained and why (README, Real-time scheduling; a summary "
        "written before scheduler/memory_locked existed lacks them)")
    start_pose: StartPoseSummary = fact("the start configuration and why (absent for a Run built without one)",
                                        optional=True)
    pipeline: str = fact("`compiled`: the chain stepped in C++ (CompiledPipeline); `python`: the Python "
                         "Pipeline; the same bits either way")
    loop: str = fact("`native`: the native loop thread (teleop.control.native_loop); `python`: FixedRateLoop, with "
                     "`TELEOP_LOOP_PYTHON=1` or a Python pipeline; the same rows either way")
    faults: int = fact("ticks halted by an exception in the IK (teleop.control.controller)")
    fault: str | None = fact("the first fault's traceback")
    fault_tick: int | None = fact("the tick of the first fault")
    ee_speed_over: int = fact("ticks whose command stayed over the end-effector speed limit (the previous "
                              "command was over it at the new pose by more than one tick of braking at the "
                              "full acceleration limit removes; docs/METHODS.md)")
    record: RecordSummary = fact("the recorder's account (absent without a run folder)", optional=True)
    errors: list = fact("what went wrong around the run (the writer process died, the run folder could not be "
                        "written); absent when nothing went wrong", optional=True)
    out: str = fact("the run folder (absent without one; summary.json, written into it, lacks it)",
                    optional=True)


def build_summary(r, stats, ticks, state, *, stopped_by, pipeline: str, loop: str) -> RunSummary:
    """The summary of a finished loop.

    Args:
        r: the teleop.runner.Run. stats: FixedRateLoop.run's LoopStats. ticks: the run's teleop.runner.Ticker
            (the per-tick arrays err_p, err_r, delays; status_counts; events {hold, halt, resume[,
            log_failed_tick]}; fault_tick). state: the pipeline's ControllerState at the end. stopped_by: the
            signal's name or None. pipeline: "compiled" or "python". loop: "native" or "python".
    """
    n = stats.executed_ticks
    rate = r.cfg.loop.rate_hz
    skip = int(rate)  # tracking error after the first second (the arm first has to reach the stream)
    src, st = r.source, state
    counters = src.counters.as_dict() if hasattr(src.counters, "as_dict") else vars(src.counters)
    sc = ticks.status_counts
    return RunSummary(
        ticks=n, deadlines=stats.deadline_index + 1, missed_deadlines=stats.missed_deadlines, rate_hz=rate,
        stopped_by=stopped_by or "duration",
        lateness_us=LoopPercentiles(p50=stats.lateness_p50_us, p99=stats.lateness_p99_us,
                                    p99_9=stats.lateness_p999_us, max=stats.lateness_max_us),
        compute_us=LoopPercentiles(p50=stats.compute_p50_us, p99=stats.compute_p99_us,
                                   p99_9=stats.compute_p999_us, max=stats.compute_max_us),
        tracking_error_m=Spread.of(ticks.err_p[skip:n]), tracking_error_rad=Spread.of(ticks.err_r[skip:n]),
        receive_to_applied_ms=Spread.of(ticks.delays[:n], 1e3),
        source={"kind": r.cfg.source.kind, **counters},
        status_counts={s.label: int(sc[s]) for s in Status if sc[s]},
        events=RunEvents(**ticks.events), method=r.controller.method.name, task=r.controller.task.name,
        orientation_weight=getattr(r.controller.task, "weight", 0.0),
        scheduler=stats.scheduler, affinity=stats.affinity, memory_locked=stats.memory_locked,
        realtime_fallback=stats.realtime_fallback,
        start_pose=StartPoseSummary(**r.start_summary()) if r.start is not None else OMIT,
        pipeline=pipeline, loop=loop, faults=int(st.faults), fault=st.fault, fault_tick=ticks.fault_tick,
        ee_speed_over=int(st.ee_speed_over))


def record_summary(summary: RunSummary, report: dict, out_dir: Path, rows: int) -> None:
    """summary.record from the Recorder's stop() report (and recorder.json when the report lacks the sinks);
    a writer process that died is an error (what it never took is lost)."""
    sinks = report.get("sinks") or _read_json(out_dir / "recorder.json").get("sinks", [])
    lost = sum(int(x.get("lost") or 0) for x in sinks)
    if not sinks:  # the writer process died (e.g. a sink's library aborted): what it never took is lost
        lost = rows - int(report.get("written") or 0)
        summary.setdefault("errors", []).append(
            f"the recorder's writer process died (exit code {report.get('exitcode')}) after "
            f"{report.get('written')} of {rows} rows; the logs end there")
    summary.record = RecordSummary(
        rows=rows, written=report.get("written"), drops=report.get("drops"), sink_errors=report.get("sink_errors"),
        lost=lost, sinks=[SinkSummary(sink=x["sink"].rsplit(":", 1)[-1], rows=x.get("rows"), lost=x.get("lost"),
                                      error=x.get("error")) for x in sinks],
        files=[str(out_dir / f) for f in ("run.mcap", "run.rrd") if (out_dir / f).exists()])


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def format_summary(s) -> str:
    """The summary for people (`teleop run` without --json)."""
    def f(x, scale=1.0, fmt="{:.3g}"):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x * scale)

    lat, te, tr, d = s["lateness_us"], s["tracking_error_m"], s["tracking_error_rad"], s["receive_to_applied_ms"]
    src = s["source"]
    lines = [
        f"ticks {s['ticks']} of {s['deadlines']} deadlines at {s['rate_hz']:g} Hz, missed {s['missed_deadlines']}"
        f" (stopped by {s['stopped_by']}); method {s['method']}, task {s.get('task', 'pose')}",
        f"wake lateness us: p50 {f(lat['p50'])}  p99 {f(lat['p99'])}  p99.9 {f(lat['p99.9'])}  max {f(lat['max'])};"
        f" tick compute us: p50 {f(s['compute_us']['p50'])}  p99 {f(s['compute_us']['p99'])}",
        f"tracking error (after 1 s): mean {f(te.get('mean'), 1e3)} mm  p99 {f(te['p99'], 1e3)} mm  "
        f"max {f(te['max'], 1e3)} mm;  rotation max {f(tr['max'])} rad",
        f"receive -> applied: p50 {f(d['p50'])} ms  max {f(d['max'])} ms (plus one input period of interpolation)",
    ]
    if src["kind"] in ("udp", "zenoh"):
        rej = {k: v for k, v in src.get("rejected", {}).items() if v}
        zen = src["kind"] == "zenoh"
        lines.append(f"{'zenoh payloads' if zen else 'datagrams'}: read {src.get('read')}  accepted "
                     f"{src.get('accepted')}  returned {src.get('returned')}  superseded {src.get('superseded')}  "
                     f"rejected {rej or 0}  flood {src.get('flood')}  {'queue' if zen else 'kernel'} drops "
                     f"{src.get('kernel_drops')}")
    else:
        lines.append(f"scripted targets: emitted {src.get('emitted')}  returned {src.get('returned')}")
    if s.get("start_pose"):
        lines.append(f"start pose: {s['start_pose']['reason']}")
    lines.append("status: " + ", ".join(f"{k} {v}" for k, v in s["status_counts"].items()))
    ev = s["events"]
    lines.append(f"events: hold {ev['hold']}  halt {ev['halt']}  resume {ev['resume']}")
    lines.append(f"real time: scheduler {s['scheduler']}, affinity {s['affinity']}, memory "
                 f"{'locked' if s.get('memory_locked') else 'not locked'}"
                 + (f"; not obtained: {s['realtime_fallback']}" if s.get("realtime_fallback") else ""))
    if s.get("ee_speed_over"):
        lines.append(f"end-effector speed: {s['ee_speed_over']} ticks over the limit (the previous command was over it "
                     "at the new pose; braked at the full acceleration limit)")
    if s.get("faults"):
        first = (s.get("fault") or "").strip().splitlines()
        lines.append(f"controller faults: {s['faults']} ticks halted by an exception in the IK, first at tick "
                     f"{s.get('fault_tick')}: {first[-1] if first else '?'}")
    rec = s.get("record")
    if rec:
        lines.append(f"record: {rec['rows']} rows, {rec['written']} written, {rec['drops']} dropped, {rec['lost']} lost"
                     + "".join(f"; {x['sink']} FAILED: {x['error']}" for x in rec["sinks"] if x.get("error")))
    for err in s.get("errors", []):
        lines.append(f"error: {err}")
    if "out" in s:
        lines.append(f"run folder: {s['out']}" + "".join(f"\n  {f}" for f in (rec or {}).get("files", [])))
    return "\n".join(lines)
