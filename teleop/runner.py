"""`teleop run`: the live loop. Source -> shaping -> controller -> simulated arm, paced by FixedRateLoop.

The tick does no I/O beyond the source's non-blocking poll and allocates little; statistics go into
preallocated arrays. Ctrl-C and SIGTERM stop the loop cleanly; the summary is returned (and printed by the
CLI), the resolved config and the summary are written to the run folder.
A controller fault (an exception in the IK part of a tick: the controller halts the arm and keeps the
traceback, see teleop.control.controller) is printed to stderr once, at the tick it first appears, and
reported in the summary: ``faults`` (ticks that raised), ``fault`` (the first traceback), ``fault_tick``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleop.config import Config, dump
from teleop.control.controller import HALT, HOLD, Controller, ControllerParams, Status
from teleop.control.loop import FixedRateLoop
from teleop.control.pipeline import CompiledPipeline, make_pipeline
from teleop.params import pick
from teleop.pose import pq_from_se3
from teleop.robot import Robot
from teleop.robots import demo_amplitude_m, load_preset, start_pose
from teleop.sim import SimulatedArm
from teleop.sources.scripted import ScriptedSource, make_trajectory
from teleop.sources.udp import UdpSource

TRAJ_PARAM = {"circle": ("radius", "period_s"), "figure8": ("amplitude", "period_s"),
              "line": ("amplitude", "period_s")}


def controller_params(cfg: Config) -> ControllerParams:
    """The controller's parameters of a run config.

    Args:
        cfg: the run's Config. ControllerParams is made of the [ik] and [safety] sections' fields (teleop.params),
            so each is copied from there by name; ik.q_rest is the Controller's own argument.

    Returns:
        ControllerParams with dt = 1 / loop.rate_hz (s) and every other field as configured (units as declared:
        s, m, rad, m/s, rad/s; the IK step parameters without a unit).
    """
    return ControllerParams(dt=1.0 / cfg.loop.rate_hz, **pick(ControllerParams, cfg.ik, cfg.safety, skip=("dt",)))


def scripted_trajectory(cfg: Config, T_world_ee0, mode: str = "absolute"):
    """The configured trajectory, placed so that it starts at the initial end-effector pose (absolute mode)
    or at the origin with identity orientation (relative mode: only its motion matters). A size of 0
    (source.radius_m, source.amplitude_m) is the robot's demo amplitude (teleop.robots.demo_amplitude_m)."""
    sc = cfg.source
    demo = demo_amplitude_m(cfg.robot.urdf)
    radius, amplitude = sc.radius_m or demo, sc.amplitude_m or demo
    params = {"circle": {"radius": radius, "period_s": sc.period_s},
              "figure8": {"amplitude": amplitude, "period_s": sc.period_s},
              "line": {"amplitude": amplitude, "period_s": sc.period_s}}.get(sc.trajectory, {})
    if sc.wobble_rad:
        params |= {"wobble_rad": sc.wobble_rad, "wobble_period_s": sc.wobble_period_s}
    if mode == "relative":
        return make_trajectory(sc.trajectory, **params)
    p0, quat0 = pq_from_se3(T_world_ee0)
    probe = make_trajectory(sc.trajectory, quat_xyzw=tuple(quat0), **params)
    centre = p0 - (probe(0.0)[0] - np.asarray(probe.centre))
    return make_trajectory(sc.trajectory, centre=tuple(centre), quat_xyzw=tuple(quat0), **params)


def scripted_options(cfg: Config) -> dict:
    """ScriptedSource's keyword arguments from cfg.source: rate, jitter, loss, noise, bursts, seed."""
    sc = cfg.source
    return dict(rate_hz=sc.rate_hz, jitter_s=sc.jitter_s, loss=sc.loss, noise_m=sc.noise_m, noise_rad=sc.noise_rad,
                burst_prob=sc.burst_prob, burst_s=sc.burst_s, seed=sc.seed)


@dataclass
class Run:
    """Everything a run is made of, built from a Config (so tests can drive the parts)."""

    cfg: Config
    robot: Robot
    controller: Controller
    sim: SimulatedArm
    source: object
    q0: np.ndarray
    net: object = None  # the run's zenoh session (teleop.net.session.ZenohNode) when it uses zenoh
    start: object = None   # teleop.robots.StartPose: q0, and how and why it was chosen
    preset: object = None  # the teleop.robots.Preset of robot.urdf, None for a URDF path

    @classmethod
    def build(cls, cfg: Config, clock=time.monotonic) -> "Run":
        robot, preset = load_preset(cfg.robot.urdf, cfg.robot.ee or None)
        start = start_pose(robot, preset, cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None)
        q0 = start.q
        q_rest = cfg.ik.q_rest or q0
        ctl = Controller(robot, controller_params(cfg), q_rest=np.asarray(q_rest, float))
        sim = SimulatedArm(robot, q0, 1.0 / cfg.loop.rate_hz, cfg.sim.lag_tau_s)
        sc = cfg.source
        net = open_zenoh_node(cfg) if sc.kind == "zenoh" else None
        if net is not None:
            src = zenoh_source(cfg, net, clock)
        elif sc.kind == "udp":
            allow = [a.strip() for a in sc.allow.split(",") if a.strip()] or None
            src = UdpSource.from_url(sc.url, max_per_poll=sc.max_per_poll, clock=clock, session=sc.session or None,
                                     allow=allow, max_position_m=sc.max_position_m)
        else:
            src = ScriptedSource(scripted_trajectory(cfg, robot.fk(q0)), clock=clock, **scripted_options(cfg))
        if net is None and publishes_state(cfg):
            net = open_zenoh_node(cfg)
        return cls(cfg, robot, ctl, sim, src, q0, net, start, preset)

    def start_summary(self) -> dict | None:
        """The summary's start_pose: the robot (preset name or URDF path), its ee frame, and StartPose.as_dict()."""
        if self.start is None:
            return None
        name = self.preset.name if self.preset is not None else str(self.robot.urdf_path or "")
        return {"robot": name, "ee": self.robot.ee_frame, **self.start.as_dict()}


def loop_cpu(cfg: Config):
    """FixedRateLoop's cpu of loop.cpu: "auto", a CPU number, or None (-1: no pinning)."""
    return None if cfg.loop.cpu == -1 else cfg.loop.cpu


def publishes_state(cfg: Config) -> bool:
    """zenoh.state: "on", or "auto" with the zenoh source."""
    return cfg.zenoh.state == "on" or (cfg.zenoh.state == "auto" and cfg.source.kind == "zenoh")


def open_zenoh_node(cfg: Config):
    """The run's zenoh session (zenoh.listen / zenoh.connect), the network face of its source and state."""
    from teleop.net.session import Endpoints, ZenohNode

    return ZenohNode(Endpoints.from_config(cfg.zenoh))


def zenoh_source(cfg: Config, net, clock):
    """The ZenohSource on zenoh.target_key in the run's session (which is closed if it cannot subscribe)."""
    from teleop.sources.zenoh import ZenohSource

    try:
        return ZenohSource(cfg.zenoh.target_key, net.session, max_per_poll=cfg.source.max_per_poll, clock=clock,
                           session_id=cfg.source.session or None, max_position_m=cfg.source.max_position_m)
    except BaseException:
        net.close()
        raise


def record_meta(r: "Run") -> dict:
    """What the sinks (and replay) need about the run: JSON-able."""
    from teleop.record.fingerprint import fingerprint

    robot, cfg = r.robot, r.cfg
    return {"urdf_text": robot.urdf_text, "urdf_path": str(robot.urdf_path or ""), "joint_names": robot.joint_names,
            "nq": robot.nq, "nv": robot.nv, "ee_frame": robot.ee_frame, "rate_hz": cfg.loop.rate_hz,
            "method": cfg.ik.method, "config": cfg.to_dict(), "q0": [float(x) for x in r.q0],
            "freeze": list(robot.locked),  # rebuilds the same reduced model (a preset's frozen gripper among them)
            "seeds": {"scripted_jitter": cfg.source.seed}, "t0_unix_ns": time.time_ns(),
            "task": r.controller.task.name, "orientation_weight": getattr(r.controller.task, "weight", 0.0),
            "fingerprint": fingerprint(ik_kernel=r.controller.path)}


def make_recorder(r: "Run", out_dir: Path, live_viewer: bool = False, serve: dict | None = None):
    """The Recorder (shared-memory ring + writer process) with the configured sinks, or None. serve: the
    served web viewer's {"bind", "grpc_port", "web_port"} (teleop.record.rerun_sink.RerunSink)."""
    from teleop.record.recorder import Recorder
    from teleop.schema import row_dtype

    rc = r.cfg.record
    sinks = []
    if rc.mcap:
        sinks.append(("teleop.record.mcap_sink:McapSink", {"tf_every": rc.tf_every}))
    if rc.rerun or live_viewer or serve:
        kw = {"transform_every": rc.tf_every, "live": live_viewer}
        if serve:
            kw["serve"] = dict(serve)
        sinks.append(("teleop.record.rerun_sink:RerunSink", kw))
    if r.net is not None and publishes_state(r.cfg):
        from teleop.net.session import state_prefix

        zc = r.cfg.zenoh
        sinks.append(("teleop.record.zenoh_sink:ZenohStateSink",
                      {"connect": r.net.writer_endpoint, "key": state_prefix(zc.target_key, zc.state_prefix) + "/state",
                       "every": max(1, round(r.cfg.loop.rate_hz / zc.state_rate_hz)), "run_id": Path(out_dir).name}))
    if not sinks:
        return None
    return Recorder(row_dtype(r.robot.nq, r.robot.nv), out_dir, sinks, capacity=rc.ring_rows, flush_s=rc.flush_s,
                    meta=record_meta(r))


def run(cfg: Config, out_dir: Path | None = None, on_first_tick=None, built: Run | None = None,
        install_signals: bool = True, live_viewer: bool = False, serve: dict | None = None) -> dict:
    """Run the live loop for cfg.run.duration_s (0: until Ctrl-C / SIGTERM). Returns the summary.
    With out_dir, every tick is recorded (MCAP, Rerun) by a writer process, off the hot path; live_viewer also
    streams to a native Rerun viewer, serve ({"bind", "grpc_port", "web_port"}) to a served web viewer."""
    from teleop.record.rows import RowFiller

    os.umask(os.umask(0) | 0o022)  # log files never group/world writable, whatever umask we were given
    r = built or Run.build(cfg)
    rate = cfg.loop.rate_hz
    duration = cfg.run.duration_s or None
    n_max = int((duration or 3600.0) * rate) + 2
    status_counts = np.zeros(len(Status), np.int64)
    events = {"hold": 0, "halt": 0, "resume": 0}
    stop = {"flag": False, "signal": None}
    # on the kernel, the whole chain (shaping, tick, simulated arm, the log row) is one C++ call a tick; the
    # Python Pipeline otherwise (the same bits either way: tests/equivalence/test_kernel_pipeline.py)
    pipe = make_pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    src = r.source
    last = {"mode": HALT, "n": 0, "fault_tick": None}
    rec = make_recorder(r, out_dir, live_viewer, serve) if out_dir is not None else None
    filler = pipe.rows() if isinstance(pipe, CompiledPipeline) else RowFiller(r.robot.nq, r.robot.nv,
                                                                              cfg.ik.method, 0.0, 0)
    put = rec.put if rec is not None else None
    loop = FixedRateLoop(rate, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                         priority=cfg.loop.priority, cpu=loop_cpu(cfg), on_first_tick=on_first_tick)
    native = native_loop(cfg, pipe, n_max, on_first_tick)  # None: the Python loop (FixedRateLoop, tick below)
    # per deadline: the tracking errors and receive -> applied delays (the native loop keeps its own, in C++)
    err_p, err_r, delays = (np.full(0 if native is not None else n_max, np.nan) for _ in range(3))

    def tick(k: int, t: float) -> None:
        target = src.poll()
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        st = pipe.state
        n = last["n"]
        last["n"] = n + 1
        if put is not None:
            if n == 0:
                filler.t0_mono, filler.t0_ns = loop.t0_monotonic_s, int(round(loop.t0_wall_s * 1e9))
            put(filler.fill(n, k, t, loop.last_lateness_s, loop.last_compute_s, target, ref, st, q, q_cmd, status))
        status_counts[status] += 1
        if st.faults and last["fault_tick"] is None:  # once: the first fault's traceback, never swallowed
            last["fault_tick"] = n
            print(f"teleop run: controller fault at tick {n}, the arm is halted:\n{st.fault}", file=sys.stderr,
                  end="" if st.fault.endswith("\n") else "\n", flush=True)
        if put is not None and n % 64 == 0 and not st.inhibit and (rec.sink_errors or not rec.alive):
            st.inhibit = True  # the log is failing: nothing new is applied, the arm holds (then halts)
            events["log_failed_tick"] = n
        if k < n_max:
            err_p[k] = st.err_pos_m
            err_r[k] = st.err_rot_rad
            if ref.new_target:  # receive (kernel stamp) -> the poll of the tick that applies it
                delays[k] = getattr(src, "last_poll_s", t) - ref.receive_time_s
        if st.mode != last["mode"]:
            events["hold" if st.mode == HOLD else "halt" if st.mode == HALT else "resume"] += 1
            last["mode"] = st.mode

    def handler(signum, frame):
        stop["flag"], stop["signal"] = True, signal.Signals(signum).name

    old = {}
    if install_signals:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    report = None
    try:
        if cfg.loop.realtime is True:  # required: a refusal is an error now, before the writer process starts
            loop.probe()
        if rec is not None:  # started before the loop thread turns SCHED_FIFO and is pinned (never inherited)
            rec.start()
        if native is not None:
            stats = _run_native(native, src, rec, duration, n_max, stop, last, events)
            err_p, err_r, delays = native.results.err_p, native.results.err_r, native.results.delay
            status_counts[:] = native.results.status_counts[:len(status_counts)]
        else:
            stats = loop.run(tick, duration_s=duration, max_ticks=n_max - 1, should_stop=lambda: stop["flag"])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        src.close()
        if rec is not None:
            report = rec.stop(timeout=10.0)  # a writer stuck on a full disk is terminated, then killed
        if r.net is not None:  # after the writer: its state publisher goes out through this session
            r.net.close()
    summary = _summary(r, stats, err_p, err_r, delays, status_counts, events, stop["signal"], rate)
    if r.start is not None:
        summary["start_pose"] = r.start_summary()
    summary["pipeline"] = "compiled" if isinstance(pipe, CompiledPipeline) else "python"
    summary["loop"] = "native" if native is not None else "python"
    summary["faults"] = int(pipe.state.faults)
    summary["fault"] = pipe.state.fault
    summary["fault_tick"] = last["fault_tick"]
    summary["ee_speed_over"] = int(pipe.state.ee_speed_over)
    if report is not None:
        sinks = report.get("sinks") or _read_json(out_dir / "recorder.json").get("sinks", [])
        lost = sum(int(x.get("lost") or 0) for x in sinks)
        if not sinks:  # the writer process died (e.g. a sink's library aborted): what it never took is lost
            lost = last["n"] - int(report.get("written") or 0)
            summary.setdefault("errors", []).append(
                f"the recorder's writer process died (exit code {report.get('exitcode')}) after "
                f"{report.get('written')} of {last['n']} rows; the logs end there")
        summary["record"] = {"rows": last["n"], "written": report.get("written"), "drops": report.get("drops"),
                             "sink_errors": report.get("sink_errors"), "lost": lost,
                             "sinks": [{"sink": x["sink"].rsplit(":", 1)[-1], "rows": x.get("rows"),
                                        "lost": x.get("lost"), "error": x.get("error")} for x in sinks],
                             "files": [str(out_dir / f) for f in ("run.mcap", "run.rrd") if (out_dir / f).exists()]}
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            dump(cfg, out_dir / "config.toml")
            (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as exc:
            summary.setdefault("errors", []).append(f"cannot write the run folder {out_dir}: {exc}")
        summary["out"] = str(out_dir)
    return summary


def native_loop(cfg: Config, pipe, n_max: int, on_first_tick):
    """The native loop thread (teleop.control.native_loop) for the compiled chain, unless TELEOP_LOOP_PYTHON=1 or
    the chain runs in Python (then None: FixedRateLoop ticks the Python way, the reference)."""
    from teleop.ik import kernel as kernel_mod

    if not isinstance(pipe, CompiledPipeline) or kernel_mod.loop_python():
        return None
    from teleop.control.native_loop import NativeLoop

    return NativeLoop(pipe, cfg.loop.rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                      priority=cfg.loop.priority, cpu=loop_cpu(cfg), n_max=n_max, on_first_tick=on_first_tick)


def _run_native(native, src, rec, duration, n_max: int, stop: dict, last: dict, events: dict):
    """The run on the native loop: a Feeder thread hands the source's accepted targets to it, the main thread
    supervises (faults printed once, targets inhibited when the log fails, the stop flag of the signal handlers)
    and, after it ended, the counts are brought back to what the Python loop's tick keeps (last, events)."""
    from teleop.control.native_loop import Feeder

    if rec is not None:
        native.attach_ring(*rec.ring_arrays(), owner=rec)
    feeder = Feeder(src, native)
    seen = {"fault": False, "checks": 0}

    def supervise():
        if native.faults and not seen["fault"]:
            seen["fault"] = True
            fault = native._pipe.state.fault or ""
            print(f"teleop run: controller fault, the arm is halted:\n{fault}", file=sys.stderr,
                  end="" if fault.endswith("\n") else "\n", flush=True)
        if rec is not None and (rec.sink_errors or not rec.alive):
            native.inhibit()

    feeder.start()
    try:
        stats = native.run(duration_s=duration, max_ticks=n_max - 1, should_stop=lambda: stop["flag"],
                           supervise=supervise)
    finally:
        feeder.stop()
        if rec is not None:
            rec.producer_done()
    res = native.results
    native.adjust_counters(src.counters)
    last["n"], last["fault_tick"] = res.ticks, res.fault_tick
    events.update(res.events)
    if res.log_failed_tick is not None:
        events["log_failed_tick"] = res.log_failed_tick
    if feeder.error is not None:
        print(f"teleop run: the target feeder failed, no targets after it: {feeder.error!r}", file=sys.stderr)
    return stats


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _pct(a: np.ndarray, qs=(50, 99, 100)) -> dict:
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {f"p{q}" if q < 100 else "max": None for q in qs}
    v = np.percentile(a, qs)
    return {("max" if q == 100 else f"p{q}"): float(x) for q, x in zip(qs, v)} | {"mean": float(a.mean())}


def _summary(r: Run, stats, err_p, err_r, delays, status_counts, events, stopped_by, rate) -> dict:
    n = stats.executed_ticks
    skip = int(rate)  # tracking error after the first second (the arm first has to reach the stream)
    src = r.source
    counters = src.counters.as_dict() if hasattr(src.counters, "as_dict") else vars(src.counters)
    return {
        "ticks": n, "deadlines": stats.deadline_index + 1, "missed_deadlines": stats.missed_deadlines,
        "rate_hz": rate, "stopped_by": stopped_by or "duration",
        "lateness_us": {"p50": stats.lateness_p50_us, "p99": stats.lateness_p99_us,
                        "p99.9": stats.lateness_p999_us, "max": stats.lateness_max_us},
        "compute_us": {"p50": stats.compute_p50_us, "p99": stats.compute_p99_us,
                       "p99.9": stats.compute_p999_us, "max": stats.compute_max_us},
        "tracking_error_m": _pct(err_p[skip:n]), "tracking_error_rad": _pct(err_r[skip:n]),
        "receive_to_applied_ms": {k: (None if v is None else v * 1e3) for k, v in _pct(delays[:n]).items()},
        "source": {"kind": r.cfg.source.kind, **{k: v for k, v in counters.items()}},
        "status_counts": {s.label: int(status_counts[s]) for s in Status if status_counts[s]},
        "events": events, "method": r.controller.method.name, "task": r.controller.task.name,
        "orientation_weight": getattr(r.controller.task, "weight", 0.0),
        "scheduler": stats.scheduler, "affinity": stats.affinity, "memory_locked": stats.memory_locked,
        "realtime_fallback": stats.realtime_fallback,
    }


def format_summary(s: dict) -> str:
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
