"""`teleop run`: the live loop. Source -> shaping -> controller -> simulated arm, paced by FixedRateLoop.

The tick does no I/O beyond the source's non-blocking poll and allocates little; statistics go into
preallocated arrays. Ctrl-C and SIGTERM stop the loop cleanly; the summary is returned (and printed by the
CLI), the resolved config and the summary are written to the run folder.
A controller fault (an exception in the IK part of a tick: the controller halts the arm and keeps the
traceback, see teleop.control.controller) is printed to stderr once, at the tick it first appears, and
reported in the summary: ``faults`` (ticks that raised), ``fault`` (the first traceback), ``fault_tick``.
The summary's keys are declared in teleop.run_summary (RunSummary; format_summary is importable from here).
"""

from __future__ import annotations

import json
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
from teleop.run_summary import RunSummary, build_summary, format_summary, record_summary  # noqa: F401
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


def make_arm(robot: Robot, q0, dt: float, sim):
    """The simulated arm of a run (config section [sim]): the kinematic SimulatedArm, or with sim.kind = "mujoco"
    the physics MujocoArm (teleop.physics) built from the same robot, both starting at q0, stepped every dt (s)."""
    if sim.kind == "mujoco":
        from teleop.physics import MujocoArm

        return MujocoArm(robot, q0, dt, substeps=sim.substeps, scene=sim.scene or None, bandwidth_hz=sim.bandwidth_hz,
                         damping_ratio=sim.damping_ratio, gravity_comp=sim.gravity_comp, command="increment")
    return SimulatedArm(robot, q0, dt, sim.lag_tau_s)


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
    sim: object  # SimulatedArm, or teleop.physics.MujocoArm (make_arm)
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
        sim = make_arm(robot, q0, 1.0 / cfg.loop.rate_hz, cfg.sim)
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
            # a physics arm: its MuJoCo build and compiled model, which replay checks ("teleop" metadata "sim")
            "extra": {"sim": {"kind": cfg.sim.kind, "model_hash": getattr(r.sim, "model_hash", None),
                              "mujoco": getattr(r.sim, "mujoco_version", None)}},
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


class Ticker:
    """One run's tick, the loop's callback: poll, one pipeline step, the log row, and what the summary needs
    (tracking errors and receive -> applied delays per tick, status counts, mode events, the first fault).
    The arrays are preallocated for n_max ticks (none on the native loop, which keeps its own in C++ and hands
    them back: _run_native); the tick does no I/O beyond the source's poll."""

    def __init__(self, r: Run, pipe, loop: FixedRateLoop, rec, n_max: int, arrays: bool = True):
        from teleop.record.rows import RowFiller

        self.pipe, self.src, self.loop, self.rec, self.n_max = pipe, r.source, loop, rec, n_max
        self.put = rec.put if rec is not None else None
        self.filler = pipe.rows() if isinstance(pipe, CompiledPipeline) else RowFiller(r.robot.nq, r.robot.nv,
                                                                                       r.cfg.ik.method, 0.0, 0)
        # per deadline: the tracking errors and receive -> applied delays
        self.err_p, self.err_r, self.delays = (np.full(n_max if arrays else 0, np.nan) for _ in range(3))
        self.status_counts = np.zeros(len(Status), np.int64)
        self.events = {"hold": 0, "halt": 0, "resume": 0}
        self.mode, self.n, self.fault_tick = HALT, 0, None

    def __call__(self, k: int, t: float) -> None:
        pipe, put, loop = self.pipe, self.put, self.loop
        target = self.src.poll()
        q = pipe.q
        ref, q_cmd, status = pipe.step(target, t)
        st = pipe.state
        n = self.n
        self.n = n + 1
        if put is not None:
            filler = self.filler
            if n == 0:
                filler.t0_mono, filler.t0_ns = loop.t0_monotonic_s, int(round(loop.t0_wall_s * 1e9))
            put(filler.fill(n, k, t, loop.last_lateness_s, loop.last_compute_s, target, ref, st, q, q_cmd, status))
        self.status_counts[status] += 1
        if st.faults and self.fault_tick is None:  # once: the first fault's traceback, never swallowed
            self.fault_tick = n
            print(f"teleop run: controller fault at tick {n}, the arm is halted:\n{st.fault}", file=sys.stderr,
                  end="" if st.fault.endswith("\n") else "\n", flush=True)
        if put is not None and n % 64 == 0 and not st.inhibit and (self.rec.sink_errors or not self.rec.alive):
            st.inhibit = True  # the log is failing: nothing new is applied, the arm holds (then halts)
            self.events["log_failed_tick"] = n
        if k < self.n_max:
            self.err_p[k] = st.err_pos_m
            self.err_r[k] = st.err_rot_rad
            if ref.new_target:  # receive (kernel stamp) -> the poll of the tick that applies it
                self.delays[k] = getattr(self.src, "last_poll_s", t) - ref.receive_time_s
        if st.mode != self.mode:
            self.events["hold" if st.mode == HOLD else "halt" if st.mode == HALT else "resume"] += 1
            self.mode = st.mode


def run(cfg: Config, out_dir: Path | None = None, on_first_tick=None, built: Run | None = None,
        install_signals: bool = True, live_viewer: bool = False, serve: dict | None = None) -> RunSummary:
    """Run the live loop for cfg.run.duration_s (0: until Ctrl-C / SIGTERM). Returns the summary
    (teleop.run_summary.RunSummary, read like a dict; its to_json() is what summary.json holds).
    With out_dir, every tick is recorded (MCAP, Rerun) by a writer process, off the hot path; live_viewer also
    streams to a native Rerun viewer, serve ({"bind", "grpc_port", "web_port"}) to a served web viewer."""
    os.umask(os.umask(0) | 0o022)  # log files never group/world writable, whatever umask we were given
    r = built or Run.build(cfg)
    duration = cfg.run.duration_s or None
    n_max = int((duration or 3600.0) * cfg.loop.rate_hz) + 2
    # on the kernel, the whole chain (shaping, tick, simulated arm, the log row) is one C++ call a tick; the
    # Python Pipeline otherwise (the same bits either way: tests/equivalence/test_kernel_pipeline.py)
    pipe = make_pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    rec = make_recorder(r, out_dir, live_viewer, serve) if out_dir is not None else None
    loop = FixedRateLoop(cfg.loop.rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                         priority=cfg.loop.priority, cpu=loop_cpu(cfg), on_first_tick=on_first_tick)
    native = native_loop(cfg, pipe, n_max, on_first_tick)  # None: the Python loop (FixedRateLoop, the Ticker)
    ticker = Ticker(r, pipe, loop, rec, n_max, arrays=native is None)
    stats, stopped_by, report = _drive(r, loop, native, ticker, rec, duration, install_signals)
    summary = build_summary(r, stats, ticker, pipe.state, stopped_by=stopped_by,
                            pipeline="compiled" if isinstance(pipe, CompiledPipeline) else "python",
                            loop="native" if native is not None else "python")
    if report is not None:
        record_summary(summary, report, out_dir, ticker.n)
    if out_dir is not None:
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            dump(cfg, out_dir / "config.toml")
            (out_dir / "summary.json").write_text(json.dumps(summary.to_json(), indent=2) + "\n")
        except OSError as exc:
            summary.setdefault("errors", []).append(f"cannot write the run folder {out_dir}: {exc}")
        summary.out = str(out_dir)
    return summary


def _drive(r: Run, loop: FixedRateLoop, native, ticker: Ticker, rec, duration, install_signals: bool):
    """Run the loop (the native loop thread when ``native``, else FixedRateLoop ticking ``ticker``) until its
    duration or a signal (SIGINT, SIGTERM: handled while it runs, when install_signals), with the recorder's
    writer started first; then close the source, stop the recorder and close the zenoh session. Returns (LoopStats, the stopping signal's name or None, Recorder.stop()'s report
    or None)."""
    stop = {"flag": False, "signal": None}

    def handler(signum, frame):
        stop["flag"], stop["signal"] = True, signal.Signals(signum).name

    old = {}
    if install_signals:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, handler)
    report = None
    try:
        if r.cfg.loop.realtime is True:  # required: a refusal is an error now, before the writer process starts
            loop.probe()
        if rec is not None:  # started before the loop thread turns SCHED_FIFO and is pinned (never inherited)
            rec.start()
        if native is not None:
            stats = _run_native(native, r.source, rec, duration, ticker.n_max, stop, ticker)
        else:
            stats = loop.run(ticker, duration_s=duration, max_ticks=ticker.n_max - 1, should_stop=lambda: stop["flag"])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        r.source.close()
        if rec is not None:
            report = rec.stop(timeout=10.0)  # a writer stuck on a full disk is terminated, then killed
        if r.net is not None:  # after the writer: its state publisher goes out through this session
            r.net.close()
    return stats, stop["signal"], report


def native_loop(cfg: Config, pipe, n_max: int, on_first_tick):
    """The native loop thread (teleop.control.native_loop) for the compiled chain, unless TELEOP_LOOP_PYTHON=1 or
    the chain runs in Python (then None: FixedRateLoop ticks the Python way, the reference)."""
    from teleop.ik import kernel as kernel_mod

    if not isinstance(pipe, CompiledPipeline) or kernel_mod.loop_python():
        return None
    from teleop.control.native_loop import NativeLoop

    return NativeLoop(pipe, cfg.loop.rate_hz, spin_margin_s=cfg.loop.spin_margin_s, realtime=cfg.loop.realtime,
                      priority=cfg.loop.priority, cpu=loop_cpu(cfg), n_max=n_max, on_first_tick=on_first_tick)


def _run_native(native, src, rec, duration, n_max: int, stop: dict, ticker: Ticker):
    """The run on the native loop: a Feeder thread hands the source's accepted targets to it, the main thread
    supervises (faults printed once, targets inhibited when the log fails, the stop flag of the signal handlers)
    and, after it ended, the counts and per-tick arrays are brought back to what the Python loop's tick keeps
    (the Ticker's)."""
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
    ticker.n, ticker.fault_tick = res.ticks, res.fault_tick
    ticker.events.update(res.events)
    if res.log_failed_tick is not None:
        ticker.events["log_failed_tick"] = res.log_failed_tick
    ticker.err_p, ticker.err_r, ticker.delays = res.err_p, res.err_r, res.delay
    ticker.status_counts[:] = res.status_counts[:len(ticker.status_counts)]
    if feeder.error is not None:
        print(f"teleop run: the target feeder failed, no targets after it: {feeder.error!r}", file=sys.stderr)
    return stats
