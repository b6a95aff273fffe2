"""The report of teleop.replay.replay: its declared keys (ReplayReport), for people (``format_report``) and
as JSON values (``report_json``).

    print(format_report(r))                     # `teleop replay LOG`
    json.dumps(report_json(r, per_tick=True))   # `teleop replay LOG --json --per-tick`

docs/FORMATS.md's "Replay report" table is generated from these declarations (``python -m teleop.report``).
"""

from __future__ import annotations

import json
import math

import numpy as np

from teleop.record.fingerprint import arithmetic_note
from teleop.report import Report, fact, reportclass


@reportclass
class ReplayMethod(Report):
    """The IK method of the recording and of the replay (they differ in a what-if)."""

    recorded: str = fact("the recorded run's ik.method")
    replayed: str = fact("the replay's ik.method")


@reportclass
class ReplaySide(Report):
    """One side (recorded or replayed) of the comparison."""

    error_pos_m: dict = fact("tracking error over the ticks with a goal, each run against its own goal: "
                             "mean, p50, p99, max, n", "m")
    error_rot_rad: dict = fact("the rotation error, the same statistics", "rad")
    iterations: dict = fact("IK iterations: total, mean, max")
    status_counts: dict = fact("{status label: ticks}")
    ctl_mode_counts: dict = fact("{mode label (track, hold, halt): ticks}")


@reportclass
class ReplayComparison(Report):
    """Recorded vs replayed side by side."""

    recorded: ReplaySide = fact("the recording's statistics")
    replayed: ReplaySide = fact("the replay's statistics")
    joint_distance: dict = fact("|q_replayed - q_recorded| per tick in joint space: max, mean, p99", "rad, m")


@reportclass
class ReplaySpeed(Report):
    """How fast the replay ran."""

    wall_s: float = fact("the replay loop's wall time (with out_dir, writing included)", "s")
    ticks_per_s: float | None = fact("ticks / wall_s", "1/s")
    x_realtime: float | None = fact("the recorded span / wall_s")
    read_s: float = fact("load_log's time", "s")
    import_s: float = fact("importing the sinks' modules, before the timed region", "s")
    path: str = fact('"compiled": every tick in one C++ call (the kernel\'s Pipeline); "python": tick by tick')
    x_realtime_with_reading: float | None = fact("the recorded span / (wall_s + read_s)")


@reportclass
class ReplayRecord(Report):
    """The replay's own recording (with out_dir)."""

    written: int | None = fact("rows written")
    drops: int | None = fact("rows dropped (the ring was full)")
    sink_errors: int | None = fact("sink errors")
    files: list = fact("the log files written (run.mcap, run.rrd)")


@reportclass
class ReplayReport(Report):
    """What `teleop replay` found: `--json` prints it, replay.json (with --out) holds it. replay() sets
    differences and strict_failed last (always there in its result), and per_tick after writing replay.json."""

    log: str = fact("the log's path")
    finalized: bool = fact("the MCAP file was finalized (false: ticks recovered from an unfinished file)")
    ticks: int = fact("ticks replayed")
    first_tick: int = fact("the first recorded tick number")
    last_tick: int = fact("the last recorded tick number")
    contiguous: bool = fact("no tick number is missing between them")
    inputs: int = fact("accepted inputs in the log")
    rate_hz: float = fact("the loop rate", "Hz")
    method: ReplayMethod = fact("the IK method, recorded and replayed")
    bit_identical: bool = fact("q, q_cmd, v_cmd, status, ctl_mode, iterations and error norms all equal bit for bit")
    max_abs_dq_cmd: float = fact("max |q_cmd replayed - recorded| (continuous joints wrapped into (-pi, pi])",
                                 "rad, m")
    max_abs_dq: float = fact("max |q replayed - recorded|", "rad, m")
    max_abs_dv_cmd: float = fact("max |v_cmd replayed - recorded|", "rad/s, m/s")
    first_diff_tick: int | None = fact("the first tick where any compared field differs (None when none does)")
    fields: dict = fact('{field: {"differing_ticks", "first_tick"}} for each compared field')
    fingerprint: dict = fact(
        '{"match", "differs" [field names], "details" {field: {recorded, current}}, "ignored_differences", '
        '"libraries_differ" (the package versions and BLAS among "differs"), "arithmetic_version" {recorded, '
        "current} (1 for a log without it)} (teleop.record.fingerprint: package versions, python, platform and "
        "kernel, machine, IK kernel, CPU model and flags, BLAS/LAPACK and its runtime core, numpy's SIMD and the "
        "controller arithmetic's version; executable, cpu_count and cpu_affinity are ignored)")
    what_if: bool = fact("the config (or q0) differs from the recorded one in a key that changes the replay")
    config_changes: dict = fact("{key: [recorded, replayed]} of every config key that differs")
    comparison: ReplayComparison = fact("recorded vs replayed side by side")
    warnings: list = fact("warnings, as sentences")
    speed: ReplaySpeed = fact("how fast it ran")
    out: str | None = fact("the run folder written (None without --out)")
    record: ReplayRecord = fact("the replay's recording (absent without --out)", optional=True)
    differences: list = fact("what strict mode fails on, as sentences (empty: none); set last, always in "
                              "replay()'s result", optional=True)
    strict_failed: bool = fact("--strict and a difference; set last, always in replay()'s result", optional=True)
    per_tick: dict = fact("numpy arrays: tick, deadline_s, err_pos_m / err_rot_rad / status / ctl_mode / "
                          "iterations {recorded, replayed}, joint_distance, abs_dq_cmd, abs_dq (max over joints), "
                          "q, q_cmd, v_cmd (replayed); `--json --per-tick` as lists", optional=True, json=False)


def _g(x, scale=1.0, fmt="{:.3g}") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x * scale)


def format_report(r) -> str:
    """A human-readable report of replay()."""
    fp = r["fingerprint"]
    m = r["method"]
    lines = [f"replay of {r['log']}: {r['ticks']} ticks ({r['first_tick']}..{r['last_tick']}"
             + ("" if r["contiguous"] else ", with gaps") + f"), {r['inputs']} inputs, "
             + ("finalized" if r["finalized"] else "NOT finalized (recovered ticks)")
             + f"; {r['rate_hz']:g} Hz, method {m['recorded']}"
             + (f" -> {m['replayed']}" if m["replayed"] != m["recorded"] else "")]
    if r["bit_identical"]:
        lines.append(f"bit-identical: yes — max |Δq_cmd| = 0, max |Δq| = 0 over all {r['ticks']} ticks")
    else:
        lines.append(f"bit-identical: NO — max |Δq_cmd| = {r['max_abs_dq_cmd']:.3g}, max |Δq| = "
                     f"{r['max_abs_dq']:.3g}, first differing tick {r['first_diff_tick']}")
        bad = [f"{k} {v['differing_ticks']}" for k, v in r["fields"].items() if v["differing_ticks"]]
        lines.append("  differing ticks per field: " + ", ".join(bad))
    if fp["match"]:
        lines.append("fingerprint: matches the recording (packages, python, kernel, CPU, BLAS, controller "
                     f"arithmetic v{fp['arithmetic_version']['current']})")
    elif not fp["recorded"]:
        lines.append("fingerprint: WARNING: none in the log")
    else:
        det = []
        for k in fp["differs"]:
            d = fp["details"][k]
            a, b = d["recorded"], d["current"]
            det.append(f"{k} ({a} -> {b})" if isinstance(a, (str, int, float, type(None))) and
                       isinstance(b, (str, int, float, type(None))) and len(str(a)) + len(str(b)) < 80 else k)
        lines.append("fingerprint: WARNING: differs from the recording: " + ", ".join(det))
        if arithmetic_note(fp):
            lines.append("fingerprint: " + arithmetic_note(fp))
    if r["config_changes"]:
        lines.append("config: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in r["config_changes"].items())
                     + (" (what-if)" if r["what_if"] else " (no effect on the replay)"))
    if r["what_if"] or not r["bit_identical"]:
        c = r["comparison"]
        rec, rep = c["recorded"], c["replayed"]
        lines.append(f"{'':28s} {'recorded':>22s}   {'replayed':>22s}")

        def row(label, a, b):
            lines.append(f"{label:28s} {a:>22s}   {b:>22s}")

        for key, label, scale in (("error_pos_m", "position error mm", 1e3), ("error_rot_rad", "rotation error mrad", 1e3)):
            for s in ("mean", "p99", "max"):
                row(f"{label} {s}", _g(rec[key][s], scale), _g(rep[key][s], scale))
        row("iterations total / mean", f"{rec['iterations']['total']} / {rec['iterations']['mean']:.3g}",
            f"{rep['iterations']['total']} / {rep['iterations']['mean']:.3g}")
        labels = list(dict.fromkeys([*rec["status_counts"], *rep["status_counts"]]))
        for lb in labels:
            row(f"status {lb}", str(rec["status_counts"].get(lb, 0)), str(rep["status_counts"].get(lb, 0)))
        for lb in dict.fromkeys([*rec["ctl_mode_counts"], *rep["ctl_mode_counts"]]):
            row(f"mode {lb}", str(rec["ctl_mode_counts"].get(lb, 0)), str(rep["ctl_mode_counts"].get(lb, 0)))
        jd = c["joint_distance"]
        lines.append(f"joint-space distance from the recorded run: max {jd['max']:.3g}  mean {jd['mean']:.3g}  "
                     f"p99 {jd['p99']:.3g} (rad/m)")
    sp = r["speed"]
    lines.append(f"speed: {r['ticks']} ticks in {sp['wall_s']:.3g} s ({_g(sp['ticks_per_s'], 1, '{:.0f}')} ticks/s, "
                 f"{_g(sp['x_realtime'], 1, '{:.2f}')}x real time"
                 + (", writing included" if r.get("out") else "") + f", {sp.get('path', 'python')} chain); "
                 f"with reading the log ({_g(sp.get('read_s'), 1, '{:.3g}')} s): "
                 f"{_g(sp.get('x_realtime_with_reading'), 1, '{:.2f}')}x real time")
    if r.get("out"):
        lines.append(f"run folder: {r['out']}")
    for w in r["warnings"]:
        lines.append(f"warning: {w}")
    if r.get("strict_failed"):
        lines.append("strict: FAILED (" + "; ".join(r["differences"]) + ")")
    return "\n".join(lines)


def report_json(r, per_tick: bool = False) -> dict:
    """The report as JSON-able values (per_tick arrays as lists only when asked); r: a ReplayReport or a dict."""
    out = r.to_json() if isinstance(r, Report) else {k: v for k, v in r.items() if k != "per_tick"}
    if per_tick and "per_tick" in r:
        out["per_tick"] = json.loads(json.dumps(r["per_tick"], default=lambda a: np.asarray(a).tolist()))
    return json.loads(json.dumps(out, default=str))
