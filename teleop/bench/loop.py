"""``bench_loop``: the live loop (``teleop.runner.run``, scripted figure-8) on the native loop thread and on
FixedRateLoop, and the C floor (the native wait with a no-op tick), interleaved in rotations within one run: missed
deadlines, wake lateness, compute time, the host's steal; with ``record=True`` the live loops record (both sinks,
a temporary run folder) and the result adds the records written, dropped and lost."""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from teleop.bench.common import _bench_config, _children_cpu_s, _file_sizes, _nan_none, _say, loop_path
from teleop.errors import InputError
from teleop.record.fingerprint import machine_info
from teleop.report import Report, fact, reportclass
from teleop.robots import resolve as resolve_robot
from teleop.runner import loop_cpu, run as run_live

VARIANTS = ("native", "python", "floor")  # the live loop on the native thread, on FixedRateLoop, the C floor
GOAL_COMPUTE_US = {1000.0: (10.0, 30.0), 4000.0: (None, 50.0)}  # rate -> (p50, p99) bound on the native loop
GOAL_DROPS = 0                 # recording: no dropped (or lost) record
MIN_ROTATIONS = 6


def missed_bound(floor_missed: int) -> float:
    """The native loop's missed-deadline bound: the floor's count (the same wait with a no-op tick, over the same
    rotations) + 3 sqrt(floor) + 3: what the host's steal alone explains, with a Poisson allowance."""
    return floor_missed + 3.0 * math.sqrt(floor_missed) + 3.0


def _steal_ticks() -> dict | None:
    """The machine's steal time so far, USER_HZ ticks (/proc/stat, the 8th value): {"all": the cpu line's, N: cpuN's},
    or None where there is no /proc/stat."""
    try:
        with open("/proc/stat") as fh:
            out = {}
            for line in fh:
                cols = line.split()
                if not cols or not cols[0].startswith("cpu"):
                    break
                out["all" if cols[0] == "cpu" else int(cols[0][3:])] = int(cols[8])
        return out or None
    except (OSError, ValueError, IndexError):
        return None


def _steal_since(s0: dict | None, s1: dict | None, acc: dict | None) -> dict | None:
    """acc + (s1 - s0), key by key (None when a reading is missing)."""
    if s0 is None or s1 is None or acc is None:
        return None
    return {k: acc.get(k, 0) + s1[k] - s0[k] for k in s1 if k in s0}


@reportclass
class BenchLoop(Report):
    """`teleop bench loop --json`: the native loop, FixedRateLoop and the C floor, interleaved (bench_loop)."""

    benchmark: str = fact('"loop"')
    rate_hz: float = fact("the loop rate", "Hz")
    duration_s: float = fact("each variant's duration, in all", "s")
    rotations: int = fact("segments per variant, the order rotated every round")
    method: str = fact("the IK method")
    robot: str = fact("robot.urdf (a preset's name or a path)")
    ee: str = fact("the end-effector frame")
    source: str = fact("the target source (scripted figure8)")
    record: bool = fact("native and python record both sinks (MCAP + Rerun)")
    record_settings: dict | None = fact("record.mcap, rerun, tf_every, ring_rows, flush_s (None without record)")
    sim: str = fact("sim.kind: the arm the live variants drive (kinematic or mujoco)")
    spin_margin_s: float = fact("loop.spin_margin_s", "s")
    realtime_requested: object = fact("loop.realtime as asked (auto, true, false)")
    cpu_requested: object = fact("loop.cpu as asked")
    load1_before: float = fact("the 1-minute load average before")
    goal: dict = fact("compute_p50_us_max, compute_p99_us_max, missed_max, and whether each was met (compute_met, "
                      "missed_met; recording dropped_records, record_met), met (all of them)")
    machine: dict = fact("the machine (teleop.record.fingerprint.machine_info)")
    variants: dict = fact(
        "{native, python, floor: variant}: ticks, deadlines, missed_deadlines, lateness_us and compute_us {p50, "
        "p99, p99.9, max} (us), steal, the scheduling obtained; native and python add status_counts, loop and, "
        "recording, record {rows, written, drops, lost, sink_errors, sinks, bytes, writer_cpu_s, errors}")


def _stats_dict(st) -> dict:
    return {"ticks": st.executed_ticks, "deadlines": st.deadline_index + 1, "missed_deadlines": st.missed_deadlines,
            "lateness_us": {"p50": _nan_none(st.lateness_p50_us), "p99": _nan_none(st.lateness_p99_us),
                            "p99.9": _nan_none(st.lateness_p999_us), "max": _nan_none(st.lateness_max_us)},
            "compute_us": {"p50": _nan_none(st.compute_p50_us), "p99": _nan_none(st.compute_p99_us),
                           "p99.9": _nan_none(st.compute_p999_us), "max": _nan_none(st.compute_max_us)},
            "scheduler": st.scheduler, "affinity": st.affinity, "memory_locked": st.memory_locked,
            "realtime_fallback": st.realtime_fallback}


def _floor(cfg, rate_hz: float, duration_s: float) -> dict:
    """The C floor: the native loop's own wait (clock_nanosleep + spin) with a no-op tick and cfg's loop settings."""
    from teleop.control.native_loop import NativeLoop

    loop = NativeLoop(None, rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                      priority=cfg.loop.priority, cpu=loop_cpu(cfg))
    return _stats_dict(loop.run(duration_s=duration_s))


def _live(cfg, name: str, record: bool) -> dict:
    """`teleop run` (runner.run) for cfg's duration: on the native loop, or on FixedRateLoop (TELEOP_LOOP_PYTHON=1,
    the reference); recording both sinks into a temporary folder when `record`."""
    with loop_path(name):
        if not record:
            return _live_result(run_live(cfg, out_dir=None), None, None)
        with tempfile.TemporaryDirectory(prefix="teleop-bench-loop-") as tmp:
            out = Path(tmp) / "run"
            cpu0 = _children_cpu_s()
            s = run_live(cfg, out_dir=out)
            return _live_result(s, _children_cpu_s() - cpu0, _file_sizes(out))  # the writer: joined by stop()


def _live_result(s: dict, writer_cpu_s, sizes) -> dict:
    v = {k: s[k] for k in ("ticks", "deadlines", "missed_deadlines", "scheduler", "affinity", "memory_locked",
                           "realtime_fallback", "status_counts", "loop")}
    v["lateness_us"] = {k: _nan_none(x) for k, x in s["lateness_us"].items()}
    v["compute_us"] = {k: _nan_none(x) for k, x in s["compute_us"].items()}
    if sizes is not None:
        rec = s.get("record") or {}
        v["record"] = {"rows": rec.get("rows"), "written": rec.get("written"), "drops": rec.get("drops"),
                       "lost": rec.get("lost"), "sink_errors": rec.get("sink_errors"),
                       "sinks": [dict(x) for x in rec.get("sinks") or []],
                       "bytes": sizes, "writer_cpu_s": writer_cpu_s, "errors": s.get("errors", [])}
    return v


def _pool(segments: list[dict], steal: dict | None, hz: float, wall_s: float) -> dict:
    """One variant over its segments: counts summed; p50 the median of the segments' p50, p99 / p99.9 / max the
    worst segment's (conservative: the segments' samples are not pooled); steal over the variant's segments."""
    def pct(key: str) -> dict:
        vals = {q: [x[key][q] for x in segments if x[key][q] is not None] for q in ("p50", "p99", "p99.9", "max")}
        return {q: (None if not v else float(np.median(v)) if q == "p50" else max(v)) for q, v in vals.items()}

    first = segments[0]
    v = {"ticks": sum(x["ticks"] for x in segments), "deadlines": sum(x["deadlines"] for x in segments),
         "missed_deadlines": sum(x["missed_deadlines"] for x in segments), "segments": len(segments),
         "lateness_us": pct("lateness_us"), "compute_us": pct("compute_us"),
         "steal_ms": None if steal is None else 1e3 * steal["all"] / hz,
         "steal_share": None if steal is None or wall_s <= 0 else steal["all"] / hz / wall_s / (os.cpu_count() or 1),
         # the loop's own CPU (pinned: one in its affinity): the steal that can delay its wake-ups
         "steal_loop_cpu_ms": (1e3 * steal.get(segments[0]["affinity"][0], 0) / hz
                               if steal is not None and len(segments[0].get("affinity") or ()) == 1 else None),
         **{k: first[k] for k in ("scheduler", "affinity", "memory_locked", "realtime_fallback")}}
    if "status_counts" in first:
        v["status_counts"] = {}
        for x in segments:
            for k, n in x["status_counts"].items():
                v["status_counts"][k] = v["status_counts"].get(k, 0) + n
        v["loop"] = first["loop"]
    if "record" in first:
        recs = [x["record"] for x in segments]
        v["record"] = {k: sum(int(r.get(k) or 0) for r in recs) for k in ("rows", "written", "drops", "lost",
                                                                           "sink_errors")}
        v["record"]["writer_cpu_s"] = sum(r["writer_cpu_s"] for r in recs)
        v["record"]["bytes"] = {f: sum(r["bytes"].get(f, 0) for r in recs) for f in recs[0]["bytes"]}
        v["record"]["errors"] = [e for r in recs for e in r["errors"]]
    return v


def _goals(variants: dict, rate_hz: float, record: bool) -> dict:
    """Whether the native loop met the issue's goals in this run: compute p50 / p99 at the rate's bounds, missed
    deadlines within missed_bound(floor), and, recording, no record dropped or lost."""
    nat, floor = variants["native"], variants["floor"]
    p50_max, p99_max = GOAL_COMPUTE_US.get(float(rate_hz), (None, None))
    bound = missed_bound(floor["missed_deadlines"])
    g = {"compute_p50_us_max": p50_max, "compute_p99_us_max": p99_max, "missed_max": bound,
         "missed_met": nat["missed_deadlines"] <= bound}
    c = nat["compute_us"]
    g["compute_met"] = ((p50_max is None or (c["p50"] is not None and c["p50"] <= p50_max))
                        and (p99_max is None or (c["p99"] is not None and c["p99"] <= p99_max)))
    if record:
        r = nat["record"]
        g["dropped_records"] = GOAL_DROPS
        g["record_met"] = r["drops"] == GOAL_DROPS and not r["lost"] and not r["sink_errors"] and r["written"] == r["rows"]
    g["met"] = all(v for k, v in g.items() if k.endswith("_met"))
    return g


def bench_loop(duration_s: float = 60.0, rate_hz: float = 1000.0, method: str = "dls", *, record: bool = False,
               realtime: bool | str = "auto", cpu: int | str | None = "auto", urdf: str | None = None,
               ee: str | None = None, rotations: int = MIN_ROTATIONS, sim: str = "kinematic", progress: bool = True) -> BenchLoop:
    """The live loop on the native thread, on FixedRateLoop (the reference) and the C floor, interleaved.

    Variants, each for duration_s in all, run in `rotations` segments of duration_s / rotations, the order
    rotated every round (native, python, floor; python, floor, native; ...) so that the host's load and steal
    fall on all three alike:
    - "native": ``teleop.runner.run`` (scripted figure-8, the IK `method`) on the native loop thread;
    - "python": the same on FixedRateLoop (TELEOP_LOOP_PYTHON=1), the reference;
    - "floor": the native loop's wait (clock_nanosleep to the deadline minus the spin margin, then a spin) with a
      no-op tick: what this machine allows, measured beside the others.
    With `record`, native and python record both sinks (MCAP + Rerun) into a temporary folder.
    Per variant: ticks, deadlines, missed deadlines (summed), wake lateness and compute p50 / p99 / p99.9 / max
    (us; p50 the median of the segments', the others the worst segment's), the host's steal time over its
    segments (/proc/stat), the scheduling obtained; recording, rows written / dropped / lost, the writer's CPU.
    ``goal``: the native loop's compute bounds at this rate (GOAL_COMPUTE_US), missed <= missed_bound(floor) and,
    recording, nothing dropped. `realtime`, `cpu`: loop.realtime and loop.cpu (as `teleop run`'s). `sim`:
    sim.kind of the live variants ("mujoco": the physics arm, stepped in the chain).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    if type(rotations) is not int or rotations < 1:
        raise InputError(f"rotations must be an int >= 1, got {rotations!r}")
    seg = duration_s / rotations
    sets = {"source.kind": "scripted", "source.trajectory": "figure8", "run.duration_s": float(seg),
            "loop.rate_hz": float(rate_hz), "ik.method": method, "loop.realtime": realtime,
            "loop.cpu": -1 if cpu is None else cpu, "sim.kind": sim}
    if record:
        sets |= {"record.mcap": True, "record.rerun": True}
    cfg = _bench_config(sets, urdf, ee)
    say = _say("bench loop", progress)
    segments = {n: [] for n in VARIANTS}
    steal = {n: {} for n in VARIANTS}
    wall = {n: 0.0 for n in VARIANTS}
    load1 = os.getloadavg()[0]
    for i in range(rotations):
        order = VARIANTS[i % 3:] + VARIANTS[:i % 3]
        say(f"rotation {i + 1}/{rotations}: {', '.join(order)}, {seg:g} s each at {rate_hz:g} Hz "
            f"(load {os.getloadavg()[0]:.2f})")
        for name in order:
            s0, t0 = _steal_ticks(), time.monotonic()
            segments[name].append(_floor(cfg, rate_hz, seg) if name == "floor" else _live(cfg, name, record))
            s1 = _steal_ticks()
            wall[name] += time.monotonic() - t0
            steal[name] = _steal_since(s0, s1, steal[name])
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    variants = {n: _pool(segments[n], steal[n], hz, wall[n]) for n in VARIANTS}
    for n, v in variants.items():
        say(f"{n}: {v['ticks']} ticks of {v['deadlines']} deadlines, {v['missed_deadlines']} missed, compute p50 "
            f"{v['compute_us']['p50']} us")
    return BenchLoop(
        benchmark="loop", rate_hz=float(rate_hz), duration_s=float(duration_s), rotations=rotations, method=method,
        robot=str(cfg.robot.urdf), ee=resolve_robot(cfg.robot.urdf, cfg.robot.ee or None)[1],
        source="scripted figure8", record=bool(record), sim=cfg.sim.kind,
        record_settings={k: getattr(cfg.record, k) for k in ("mcap", "rerun", "tf_every", "ring_rows", "flush_s")}
        if record else None,
        spin_margin_s=cfg.loop.spin_margin_s, realtime_requested=cfg.loop.realtime, cpu_requested=cfg.loop.cpu,
        load1_before=load1, goal=_goals(variants, rate_hz, record), machine=machine_info(), variants=variants)


def _mb(b) -> str:
    return f"{b / 1e6:.1f} MB"


def format_loop_table(d: dict) -> str:
    """A text table of a bench_loop result: one row per variant, times in us, steal, and the goals."""
    m, v = d["machine"], d["machine"]["versions"]

    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    g = d["goal"]
    rs = d.get("record_settings")
    lines = [
        f"Loop benchmark: {d['rate_hz']:g} Hz, {d['duration_s']:g} s per variant in {d['rotations']} rotations, "
        f"method {d['method']}, sim {d['sim']}, source {d['source']}, spin margin {1e6 * d['spin_margin_s']:g} us, loop.realtime "
        f"{str(d['realtime_requested']).lower()}, loop.cpu {d['cpu_requested']}"
        + (f", recording MCAP + Rerun (tf_every {rs['tf_every']}, ring {rs['ring_rows']} rows, flush "
           f"{rs['flush_s']:g} s)" if rs else ""),
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}; load1 before {d['load1_before']:.2f}",
        "",
        f"{'variant':<8} {'ticks':>7} {'deadlines':>9} {'missed':>7} {'late p50':>9} {'p99':>7} {'p99.9':>7} "
        f"{'max':>8} {'compute p50':>12} {'p99':>7} {'max':>8} {'steal ms':>9} {'loop cpu':>8}  scheduler, affinity, "
        "memory",
    ]
    for name, r in d["variants"].items():
        la, co = r["lateness_us"], r["compute_us"]
        lines.append(f"{name:<8} {r['ticks']:>7} {r['deadlines']:>9} {r['missed_deadlines']:>7} "
                     f"{f(la['p50']):>9} {f(la['p99']):>7} {f(la['p99.9']):>7} {f(la['max']):>8} "
                     f"{f(co['p50']):>12} {f(co['p99']):>7} {f(co['max']):>8} {f(r['steal_ms'], '{:.0f}'):>9} "
                     f"{f(r.get('steal_loop_cpu_ms'), '{:.0f}'):>8}  "
                     f"{r['scheduler']}, {r['affinity']}, {'locked' if r.get('memory_locked') else 'not locked'}")
    lines.append("late: wake time - deadline; compute: wake to the end of the tick (the row written); us. p50: the "
                 "median of the rotations' segments; p99, p99.9, max: the worst segment's. steal: the host's (loop cpu: on the "
                 "loop thread's CPU), "
                 "/proc/stat, over the variant's segments")
    c50, c99 = g["compute_p50_us_max"], g["compute_p99_us_max"]
    lines.append(f"goal (native): compute p50 <= {f(c50, '{:g}')} us and p99 <= {f(c99, '{:g}')} us: "
                 f"{'met' if g['compute_met'] else 'MISSED'}; missed deadlines <= floor + 3 sqrt(floor) + 3 = "
                 f"{g['missed_max']:.1f}: {'met' if g['missed_met'] else 'MISSED'}"
                 + (f"; {g['dropped_records']} dropped records: {'met' if g['record_met'] else 'MISSED'}"
                    if "record_met" in g else ""))
    for name, r in d["variants"].items():
        if r.get("realtime_fallback"):
            lines.append(f"{name}: real time not obtained: {r['realtime_fallback']}")
    for name, r in d["variants"].items():
        rec = r.get("record")
        if rec is None:
            continue
        files = "; ".join(f"{fn} {_mb(b)}" for fn, b in rec["bytes"].items())
        cpu = rec.get("writer_cpu_s")
        share = f" ({100 * cpu / d['duration_s']:.0f} % of a core)" if cpu is not None else ""
        lines.append(f"{name}: recorded: {rec['rows']} rows put, {rec['written']} written by the writer, "
                     f"{rec['drops']} dropped, {rec['lost']} lost, {rec['sink_errors']} sink errors; {files}; writer "
                     f"process CPU {f(cpu)} s{share}")
        for err in rec.get("errors") or []:
            lines.append(f"{name}: error: {err}")
    return "\n".join(lines)
