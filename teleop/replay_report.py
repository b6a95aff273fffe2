"""The report of teleop.replay.replay, for people (``format_report``) and as JSON values (``report_json``).

    print(format_report(r))                     # `teleop replay LOG`
    json.dumps(report_json(r, per_tick=True))   # `teleop replay LOG --json --per-tick`
"""

from __future__ import annotations

import json
import math

import numpy as np

from teleop.record.fingerprint import arithmetic_note


def _g(x, scale=1.0, fmt="{:.3g}") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x * scale)


def format_report(r: dict) -> str:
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


def report_json(r: dict, per_tick: bool = False) -> dict:
    """The report as JSON-able values (per_tick arrays as lists only when asked)."""
    out = {k: v for k, v in r.items() if k != "per_tick"}
    if per_tick and "per_tick" in r:
        out["per_tick"] = json.loads(json.dumps(r["per_tick"], default=lambda a: np.asarray(a).tolist()))
    return json.loads(json.dumps(out, default=str))
