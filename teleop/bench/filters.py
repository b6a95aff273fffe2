"""`teleop bench filters`: what the input filters buy (joint jerk) and what they cost (lag), per scenario.

Every run is offline and deterministic: Run.build's robot, controller, simulated arm and scripted source on a
simulated clock t = k dt, stepped tick by tick through the real Pipeline (shaping with its filter ->
Controller.tick -> SimulatedArm), exactly as `teleop run` would on an ideal clock. Nothing is timed.

For a scenario (configs/scenarios/NAME.toml) four runs: the noisy stream unfiltered and with the filter, the
noise-free stream (source noise off: the same timing, losses and bursts) unfiltered (THE reference) and with
the filter. Measured over the ticks after ``SETTLE_S`` (the scripted operators start at full speed from rest):
- commanded joint jerk: the third difference of q_cmd over dt³ (rad/s³), RMS over joints and ticks
  (``jerk_rms``); ``jerk_ratio`` = that with the filter / that without it, on the same noisy stream;
- lag: the delay (ms; > 0 behind) maximising the normalised cross-correlation between a reference's positions
  and the noise-free reference's (mean-removed, summed over the axes), searched over whole ticks in
  [-LAG_SEARCH_S, LAG_SEARCH_S] and refined by a parabola through the peak: ``lag_ms`` for the filtered
  reference, ``none.lag_ms`` for the unfiltered noisy one (about 0: noise alone delays nothing),
  ``lag_clean_ms`` for the filter on the noise-free stream; ``rot_lag_ms`` the same on rotation vectors
  about the mean orientation, when the orientation moves;
- ``err_rms_mm``: the RMS distance of the reference from the noise-free one; ``clamped``: the share of ticks
  whose status is velocity-clamped (the acceleration limit's chatter shows there).
``bench_filters`` adds variants (the classic One Euro filter twice, the scenario's cascade without its lead,
and ruckig's jerk-limited trajectory generation when the package is installed) and other seeds.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from teleop.config import load as load_config
from teleop.control.controller import Status
from teleop.control.pipeline import Pipeline
from teleop.runner import Run

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS_DIR = ROOT / "configs" / "scenarios"
NOISY = ("hand_90hz", "phone_30hz", "vr_60hz")  # the noisy-operator scenarios
SETTLE_S = 2.0
LAG_SEARCH_S = 0.3
DURATION_S = 8.0
VELOCITY_CLAMPED = int(Status.VELOCITY_CLAMPED)


def scenario_config(name: str, **overrides):
    """configs/scenarios/NAME.toml with overrides {"shaping.filter": "none", ...}."""
    return load_config(SCENARIOS_DIR / f"{name}.toml", {k: str(v) for k, v in overrides.items()} or None)


class _Staged:
    """A controller whose tick first passes the reference through `stage(ref) -> ref` (a filter outside
    the shaping, e.g. the ruckig variant): the Pipeline is unchanged."""

    def __init__(self, controller, stage):
        self.controller, self.stage, self.last = controller, stage, None

    def initial_state(self):
        return self.controller.initial_state()

    def tick(self, state, q, reference, t):
        self.last = self.stage(reference)
        return self.controller.tick(state, q, self.last, t)


def simulate(cfg, seconds: float, stage=None) -> dict:
    """Run cfg's scripted scenario for `seconds` of simulated time: per tick the reference the controller
    was given, position (n, 3) and quaternion (n, 4) (nan before the first target), q_cmd (n, nq), status
    (n,). `stage`: a callable Reference -> Reference put between the shaping and the controller."""
    now = [0.0]
    r = Run.build(cfg, clock=lambda: now[0])
    ctl = r.controller if stage is None else _Staged(r.controller, stage)
    pipe = Pipeline(ctl, r.sim, cfg.shaping.to_shaping_config())
    dt = 1.0 / cfg.loop.rate_hz
    n = int(round(seconds / dt))
    ref_p = np.full((n, 3), np.nan)
    ref_q = np.full((n, 4), np.nan)
    q_cmd = np.empty((n, r.robot.nq))
    status = np.empty(n, np.int64)
    src = r.source
    for k in range(n):
        now[0] = t = k * dt
        ref, qc, st = pipe.step(src.poll(), t)
        if stage is not None:
            ref = ctl.last
        if ref.position_m is not None:
            ref_p[k], ref_q[k] = ref.position_m, ref.quat_xyzw
        q_cmd[k], status[k] = qc, st
    return {"ref_p": ref_p, "ref_q": ref_q, "q_cmd": q_cmd, "status": status, "dt": dt, "source": src,
            "robot": r.robot}


def jerk_rms(q_cmd: np.ndarray, dt: float, start: int = 0) -> float:
    """RMS over joints and ticks of the commanded joint jerk, the third difference of q_cmd / dt³ (rad/s³)."""
    j = np.diff(q_cmd[start:], n=3, axis=0) / dt ** 3
    return float(np.sqrt(np.mean(j * j)))


def lag_s(x: np.ndarray, ref: np.ndarray, dt: float, start: int = 0, search_s: float = LAG_SEARCH_S) -> float:
    """The delay d (s; > 0: x runs behind ref) maximising the normalised cross-correlation
    sum_t <x(t) - mean, ref(t - d) - mean> / (|x - mean| |ref(. - d) - mean|) over the ticks from `start`,
    searched over whole ticks in [-search_s, search_s] (less on a short run), refined by a parabola through the
    peak and its neighbours. x, ref: (n, m) signals on the same ticks."""
    m = min(int(round(search_s / dt)), (len(x) - start) // 4)  # a short run searches less far
    if m < 2:
        raise ValueError(f"lag_s: {len(x) - start} ticks from start are too few to search for a delay")
    a = np.asarray(x[start + m:len(x) - m], float)
    a = a - a.mean(axis=0)
    b_all = np.asarray(ref, float)
    n = len(a)
    c = np.empty(2 * m + 1)
    for i, d in enumerate(range(-m, m + 1)):
        b = b_all[start + m - d:start + m - d + n]
        b = b - b.mean(axis=0)
        c[i] = float(np.sum(a * b)) / math.sqrt(float(np.sum(b * b)))  # normalised: |a| is the same for all d
    i = int(np.argmax(c))
    frac = 0.0
    if 0 < i < 2 * m:
        y0, y1, y2 = c[i - 1], c[i], c[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            frac = 0.5 * (y0 - y2) / den
    return (i - m + frac) * dt


def rotvec_about_mean(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (rad) of each quaternion relative to their (sign-aligned) mean: a signal in R³ for
    the cross-correlation."""
    q = np.asarray(q, float)
    q = q * np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
    m = q.mean(axis=0)
    m /= np.linalg.norm(m)
    # conj(m) ⊗ q
    mx, my, mz, mw = -m[0], -m[1], -m[2], m[3]
    x, y, z, w = q.T
    rx = mw * x + mx * w + my * z - mz * y
    ry = mw * y - mx * z + my * w + mz * x
    rz = mw * z + mx * y - my * x + mz * w
    rw = mw * w - mx * x - my * y - mz * z
    s = np.sqrt(rx * rx + ry * ry + rz * rz)
    k = np.where(s > 0, 2.0 * np.arctan2(s, rw) / np.where(s > 0, s, 1.0), 2.0)
    return np.stack([rx * k, ry * k, rz * k], axis=1)


def _with(cfg, **sections):
    """cfg with fields of its sections replaced: _with(cfg, shaping={"filter": "none"})."""
    return dataclasses.replace(cfg, **{k: dataclasses.replace(getattr(cfg, k), **v) for k, v in sections.items()})


class RuckigStage:
    """The jerk-limited variant: ruckig's online trajectory generation (time-optimal under velocity,
    acceleration and jerk bounds) chasing the shaped reference, 6 DoF: position (m) and the rotation
    vector (rad) from the first reference orientation. Each tick plans from the stage's own (x, v, a) to
    the reference at rest and takes the first tick of that plan. A benchmark variant only (ruckig is not a
    dependency: docs/BENCHMARKS.md says why); its memory is in the object, not an explicit state."""

    def __init__(self, dt: float, a_mps2: float, j_mps3: float, v_mps: float = 1.0, w_radps: float = 3.0,
                 rot_scale: float = 5.0):
        from ruckig import InputParameter, Ruckig, Synchronization, Trajectory

        self.dt, self.otg, self.traj = dt, Ruckig(6), Trajectory(6)
        self.inp = InputParameter(6)
        self.inp.max_velocity = [v_mps] * 3 + [w_radps] * 3
        self.inp.max_acceleration = [a_mps2] * 3 + [a_mps2 * rot_scale] * 3
        self.inp.max_jerk = [j_mps3] * 3 + [j_mps3 * rot_scale] * 3
        self.inp.synchronization = Synchronization.No
        self.base = self.x = None
        self.v = self.a = [0.0] * 6

    def __call__(self, ref):
        from teleop.control.filters import _log_rel, _rotate_by

        if ref is None or ref.position_m is None:
            return ref
        q = tuple(float(v) for v in ref.quat_xyzw)
        if self.base is None:
            self.base = q
            self.x = [float(v) for v in ref.position_m] + [0.0, 0.0, 0.0]
            return ref
        inp = self.inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = self.x, self.v, self.a
        inp.target_position = [float(v) for v in ref.position_m] + list(_log_rel(self.base, q))
        inp.target_velocity = inp.target_acceleration = [0.0] * 6
        self.otg.calculate(inp, self.traj)
        x, v, a = self.traj.at_time(min(self.dt, self.traj.duration))
        self.x, self.v, self.a = list(x), list(v), list(a)
        return dataclasses.replace(ref, position_m=np.array(x[:3]), quat_xyzw=np.array(_rotate_by(self.base, *x[3:])))


def _variants(cfg) -> dict:
    """name -> (shaping overrides, stage factory or None): the scenario's own filter, the classic One Euro
    twice (Casiez's slow-motion setting; tuned to the same ~20 ms of lag), the scenario's cascade without
    its lead, and ruckig (when installed)."""
    sh = cfg.shaping
    classic = {"filter": "one-euro", "filter_order": 1, "filter_lead": 0.0, "beta_rot": 0.0, "d_cutoff_hz": 1.0}
    out = {
        "scenario": ({}, None),
        "one-euro 1 Hz, beta 20": (classic | {"min_cutoff_hz": 1.0, "min_cutoff_rot_hz": 1.0, "beta": 20.0,
                                              "beta_rot": 2.0}, None),
        "one-euro 8 Hz": (classic | {"min_cutoff_hz": 8.0, "min_cutoff_rot_hz": 8.0, "beta": 0.0}, None),
        f"order {sh.filter_order}, no lead": ({"filter_lead": 0.0, "filter_lead2": 0.0}, None),
    }
    if sh.filter_lead2 > 0.0:  # what the second-order lead term buys: the same cascade without it
        out[f"order {sh.filter_order}, lead 1st only"] = ({"filter_lead2": 0.0}, None)
    try:
        import ruckig  # noqa: F401
    except ImportError:
        return out
    dt = 1.0 / cfg.loop.rate_hz
    for a, j in RUCKIG_LIMITS:
        out[f"ruckig a {a:g}, j {j:g}"] = ({"filter": "none"}, lambda a=a, j=j: RuckigStage(dt, a, j))
    return out


RUCKIG_LIMITS = ((2.0, 50.0), (1.0, 10.0))  # (m/s², m/s³); rotation 5x in rad/s², rad/s³


def _metrics(run: dict, clean_ref: dict, dt: float, k0: int, jerk_none: float) -> dict:
    ref = clean_ref["ref_p"]
    j = jerk_rms(run["q_cmd"], dt, k0)
    out = {"jerk_rms": j, "jerk_ratio": j / jerk_none, "lag_ms": 1e3 * lag_s(run["ref_p"], ref, dt, k0),
           "err_rms_mm": 1e3 * float(np.sqrt(np.mean(np.sum((run["ref_p"][k0:] - ref[k0:]) ** 2, axis=1)))),
           "clamped": float(np.mean(run["status"][k0:] == VELOCITY_CLAMPED))}
    rq = rotvec_about_mean(clean_ref["ref_q"][k0:])
    out["rot_lag_ms"] = (1e3 * lag_s(rotvec_about_mean(run["ref_q"][k0:]), rq, dt)
                         if float(np.ptp(rq, axis=0).max()) > 0.05 else None)  # only when the orientation moves
    return out


def measure(name: str, seconds: float = DURATION_S, overrides: dict | None = None, settle_s: float = SETTLE_S,
            variants: bool = False, say=None) -> dict:
    """Scenario NAME (config overrides {"shaping.min_cutoff_hz": 3, "source.seed": 2, ...}) with its filter,
    against the same noisy stream unfiltered and the noise-free one (see the module docstring); with
    `variants`, the other filters of _variants too. Returns the numbers (JSON-able)."""
    cfg = scenario_config(name, **(overrides or {}))
    none, clean = {"filter": "none"}, {"noise_m": 0.0, "noise_rad": 0.0}
    dt = 1.0 / cfg.loop.rate_hz
    k0 = int(round(settle_s / dt))
    noisy = simulate(_with(cfg, shaping=none), seconds)
    ref = simulate(_with(cfg, shaping=none, source=clean), seconds)
    j_none = jerk_rms(noisy["q_cmd"], dt, k0)
    sh = cfg.shaping
    out = {"scenario": name, "seconds": seconds, "settle_s": settle_s, "ticks": len(ref["ref_p"]) - k0,
           "source": {k: getattr(cfg.source, k) for k in ("trajectory", "rate_hz", "jitter_s", "noise_m",
                                                          "noise_rad", "loss", "burst_prob", "burst_s", "seed")},
           "params": {k: getattr(sh, k) for k in ("filter", "filter_order", "filter_lead", "filter_lead2", "min_cutoff_hz",
                                                  "min_cutoff_rot_hz", "beta", "beta_rot", "d_cutoff_hz")},
           "none": _metrics(noisy, ref, dt, k0, j_none) | {"jerk_rms_clean": jerk_rms(ref["q_cmd"], dt, k0)},
           "variants": {}}
    for vname, (shaping, stage) in (_variants(cfg) if variants else {"scenario": ({}, None)}).items():
        if say:
            say(f"bench filters: {name}, {vname}")
        c = _with(cfg, shaping=shaping)
        f = simulate(c, seconds, stage() if stage else None)
        fc = simulate(_with(c, source=clean), seconds, stage() if stage else None)
        m = _metrics(f, ref, dt, k0, j_none)
        mc = _metrics(fc, ref, dt, k0, j_none)
        m |= {"lag_clean_ms": mc["lag_ms"], "rot_lag_clean_ms": mc["rot_lag_ms"], "jerk_rms_clean": mc["jerk_rms"],
              "params": {k: getattr(c.shaping, k) for k in out["params"]} if stage is None else "ruckig"}
        out["variants"][vname] = m
    s = out["variants"]["scenario"]
    out |= {k: s[k] for k in ("jerk_ratio", "lag_ms", "lag_clean_ms", "rot_lag_ms", "err_rms_mm")}
    return out


def bench_filters(names=NOISY, seconds: float = DURATION_S, seeds=(None,), say=None) -> dict:
    """measure(..., variants=True) for each scenario; with several seeds, the scenario's filter again with
    each (source.seed), to see how much the numbers move with the noise drawn."""
    from teleop.record.fingerprint import machine_info

    res = {"seconds": seconds, "settle_s": SETTLE_S, "lag_search_s": LAG_SEARCH_S, "machine": machine_info(),
           "scenarios": {}}
    for name in names:
        d = measure(name, seconds, variants=True, say=say)
        d["seeds"] = {}
        for seed in seeds:
            if seed is None:
                continue
            if say:
                say(f"bench filters: {name}, seed {seed}")
            m = measure(name, seconds, overrides={"source.seed": seed})
            d["seeds"][str(seed)] = {k: m[k] for k in ("jerk_ratio", "lag_ms", "lag_clean_ms", "err_rms_mm")} | {
                "clamped": m["variants"]["scenario"]["clamped"]}
        res["scenarios"][name] = d
    return res


def format_filters_table(d: dict) -> str:
    """The bench_filters result as text: per scenario, one row per filter."""
    bound = 1e3 * d["lag_search_s"]

    def f(x, fmt="{:.1f}"):
        return "-" if x is None else f">={bound:g}" if abs(x) >= bound - 1e-6 else fmt.format(x)

    m = d["machine"]
    lines = [f"Input filters: {d['seconds']:g} s per run in simulated time, measured after {d['settle_s']:g} s; "
             f"jerk = RMS of the third difference of q_cmd / dt^3 (rad/s^3); lag = delay of the best "
             f"cross-correlation with the noise-free reference (ms, +-{1e3 * d['lag_search_s']:g} searched)",
             f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}", ""]
    for name, s in d["scenarios"].items():
        src, p = s["source"], s["params"]
        lines.append(f"{name}: {src['trajectory']} at {src['rate_hz']:g} Hz, jitter +-{1e3 * src['jitter_s']:g} ms, "
                     f"noise {1e3 * src['noise_m']:g} mm / {math.degrees(src['noise_rad']):.2g} deg, loss "
                     f"{100 * src['loss']:g} %, bursts {100 * src['burst_prob']:g} % x {1e3 * src['burst_s']:g} ms, "
                     f"seed {src['seed']}; its filter: {p['filter']} order {p['filter_order']}, lead "
                     f"{p['filter_lead']:g}{f' + 2nd order {lead2:g}' if (lead2 := p.get('filter_lead2', 0.0)) else ''}, cutoff {p['min_cutoff_hz']:g} / {p['min_cutoff_rot_hz']:g} Hz, beta "
                     f"{p['beta']:g} / {p['beta_rot']:g}")
        lines.append(f"  {'filter':<24} {'jerk':>8} {'ratio':>7} {'lag ms':>7} {'clean':>7} {'rot':>6} "
                     f"{'err mm':>7} {'clamped':>8}")
        n = s["none"]
        lines.append(f"  {'none':<24} {n['jerk_rms']:>8.0f} {1:>7.3f} {f(n['lag_ms']):>7} {'-':>7} "
                     f"{f(n['rot_lag_ms']):>6} {n['err_rms_mm']:>7.2f} {100 * n['clamped']:>7.0f}%")
        for vname, v in s["variants"].items():
            lines.append(f"  {vname:<24} {v['jerk_rms']:>8.0f} {v['jerk_ratio']:>7.3f} {f(v['lag_ms']):>7} "
                         f"{f(v['lag_clean_ms']):>7} {f(v['rot_lag_ms']):>6} {v['err_rms_mm']:>7.2f} "
                         f"{100 * v['clamped']:>7.0f}%")
        if s["seeds"]:
            lines.append("  its filter, other seeds: " + "; ".join(
                f"{k}: ratio {v['jerk_ratio']:.3f}, lag {v['lag_ms']:.1f} ms"
                + (f" (clamped {100 * v['clamped']:.1f} %)" if v.get("clamped") else "") for k, v in s["seeds"].items()))
        lines.append("")
    return "\n".join(lines).rstrip()


if __name__ == "__main__":  # python -m teleop.bench.filters NAME [key=value ...]: one scenario, its filter
    print(measure(sys.argv[1], overrides=dict(a.split("=", 1) for a in sys.argv[2:])))
