"""format_table: the comparison as a text table."""

from __future__ import annotations

from teleop.compare.files import GHOST_PREFIX
from teleop.ik.reference import PLACO


def format_table(d: dict) -> str:
    """The comparison as a text table: one row per method, placo last; mm, mrad, rad, us."""
    def f(x, scale=1.0, fmt="{:.3g}"):
        return "-" if x is None else fmt.format(x * scale)

    src, m, v = d["source"], d["machine"], d["machine"]["versions"]
    if src["kind"] == "scripted":
        size = ", ".join(f"{k} {src[k]:g}" for k in ("radius", "amplitude", "period_s") if k in src)
        what = (f"scripted {src['trajectory']} ({size}) at {src['rate_hz']:g} Hz +-{1e3 * src['jitter_s']:g} ms, "
                f"centred on the initial ee pose, seed {src['seed']}")
    else:
        what = f"log {src['path']} ({src['targets']} targets, {src['config']} config)"
    p = d["placo"]
    lines = [
        f"Compare: {what}; {d['ticks']} ticks at {d['rate_hz']:g} Hz over {src['duration_s']:.4g} s; "
        f"{d['robot']} ({d['ee']}); errors and joint distances from t >= {d['settle_s']:g} s",
        f"placo: one QP per tick, posture weight {p['posture_weight']:g} toward q_rest"
        + (f" (as a null-space pull: joints task weight {p['posture_task_weight']:.3g})"
           if p.get("posture_mapping") == "null-space" and p['posture_weight'] > 0 else "") + ", regularization "
        f"{p['regularization']:.3g}, |dq| <= v_max dt (x{p['velocity_scale']:g}), joint limits, its q through the "
        f"same simulated arm",
        f"timer: perf_counter_ns around Controller.tick / placo's step only, each method beside its own placo, "
        f"gc off; machine: {m['cpu']} x{m['cpu_count']}, python {m['python']}, pin {v['pin']}, placo {v['placo']}",
        "",
        f"{'':<11} {'position error mm':^26} {'rotation error mrad':^26} {'|q - q_placo| rad':^17} "
        f"{'tick us':^14} {'vs':>6} {'clamps':^11}",
        f"{'method':<11} {'mean':>8} {'p99':>8} {'max':>8} {'mean':>8} {'p99':>8} {'max':>8} {'mean':>8} {'max':>8} "
        f"{'median':>7} {'p99':>6} {'placo':>6} {'vel':>5} {'lim':>5}  status",
    ]
    for name, r in d["methods"].items():
        pe, re_, jd, t = r["pos_err_m"], r["rot_err_rad"], r["joint_dist_to_placo_rad"], r["tick_us"]
        ratio = r.get("median_vs_placo")
        st = ", ".join(f"{k} {c}" for k, c in r["status"].items())
        lines.append(
            f"{name:<11} {f(pe['mean'], 1e3):>8} {f(pe['p99'], 1e3):>8} {f(pe['max'], 1e3):>8} "
            f"{f(re_['mean'], 1e3):>8} {f(re_['p99'], 1e3):>8} {f(re_['max'], 1e3):>8} "
            f"{f(jd['mean']):>8} {f(jd['max']):>8} {f(t['median'], fmt='{:.1f}'):>7} {f(t['p99'], fmt='{:.1f}'):>6} "
            f"{'-' if ratio is None else f'{ratio:.2f}x':>6} {r['clamps']['velocity-clamped']:>5} "
            f"{r['clamps']['joint-limit']:>5}  {st}")
    pl = d["methods"].get(PLACO, {})
    notes = [f"vs placo: median tick time / placo's median in the same pass (> 1: slower); placo's row pools "
             f"{pl.get('passes', 1)} passes (medians " + " ".join(f"{x:.1f}" for x in pl.get("median_us_per_pass", []))
             + f" us{'' if pl.get('identical_passes', True) else '; the passes DIFFER'})",
             "clamps: ticks with status velocity-clamped / joint-limit (placo: ticks where its velocity / joint-limit "
             "bound was active)"]
    phys = {n: r for n, r in d["methods"].items() if r.get("peak_effort_ratio") is not None}
    if phys:
        notes.append("physics arm (sim.kind mujoco): lag (the end effector behind its goal: the servos' and the IK's) / "
                     "peak |effort| as a share of the effort limit: " + ", ".join(
                         f"{n} {f(r.get('lag_ms'), fmt='{:.0f}')} ms / {f(r['peak_effort_ratio'], 100, '{:.0f}')} %"
                         for n, r in phys.items()))
    mismatch = {n: r["ref_mismatch_ticks"] for n, r in d["methods"].items() if r.get("ref_mismatch_ticks")}
    if mismatch:
        notes.append("shaping restarted while halted (reference differs from placo's) at ticks: "
                     + ", ".join(f"{n} {c}" for n, c in mismatch.items()))
    if d.get("plots"):
        notes.append("plots: " + " ".join(d["plots"]))
    if d.get("rrd"):
        notes.append(f"Rerun: {d['rrd']} ({d['rrd_method']}; placo's arm as the ghost under /{GHOST_PREFIX})")
    return "\n".join(lines + notes)
