"""The stream every lane is fed: scripted (a configured trajectory polled in simulated time) or a LOG's
accepted targets; and its shaped references (see teleop.compare's docstring)."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from teleop.config import TRAJECTORY_NAMES, Config, load as load_config
from teleop.control.shaping import ShapingState, shape
from teleop.errors import InputError, TeleopError
from teleop.robot import Robot
from teleop.robots import load_preset, start_pose
from teleop.runner import TRAJ_PARAM, scripted_trajectory
from teleop.sources.scripted import ScriptedSource

SCRIPTED = "scripted:"
SETTLE_S = 1.0


# ---------------------------------------------------------------------------- the stream
@dataclasses.dataclass
class Stream:
    """What every lane is fed: the robot, q0 and q_rest, the config, and per executed tick n its time
    t[n] (s) and the target handed to it (inputs[n], absent: none)."""

    robot: Robot
    cfg: Config
    q0: np.ndarray
    q_rest: np.ndarray
    t: np.ndarray
    inputs: dict
    source: dict            # description, JSON-able
    t0_unix_ns: int

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def dt(self) -> float:
        return 1.0 / self.cfg.loop.rate_hz


def _as_config(config) -> Config:
    if config is None:
        return load_config(None)
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, Path)):
        return load_config(config)
    if isinstance(config, dict):  # a Config.to_dict(), e.g. from a log's metadata
        flat = {f"{s}.{k}": v for s, tbl in config.items() for k, v in tbl.items()}
        return load_config(None, flat)
    raise InputError(f"config must be None, a Config, a TOML path or a Config.to_dict(), got {type(config).__name__}")


def _with_overrides(cfg: Config, overrides) -> Config:
    """cfg with ["key=value", ...] (or {key: value}) applied on top, checked as `--set` is."""
    if not overrides:
        return cfg
    if isinstance(overrides, (list, tuple)):
        if bad := [item for item in overrides if "=" not in item]:
            raise InputError(f"--set {bad[0]}: expected key=value")
        overrides = dict(tuple(x.strip() for x in item.split("=", 1)) for item in overrides)
    flat = {f"{s}.{k}": v for s, tbl in cfg.to_dict().items() for k, v in tbl.items()}
    return load_config(None, {**flat, **overrides})


def _q0_rest(robot: Robot, cfg: Config, q0=None, preset=None) -> tuple[np.ndarray, np.ndarray]:
    """q0 and q_rest as Run.build makes them (q0: given, else the start pose rule of teleop.robots: robot.q0 of the
    config, else the preset's home, else the middle of the ranges, else the best seeded sample)."""
    if q0 is None:
        q0 = start_pose(robot, preset, cfg.safety.cond_slowdown, q0=cfg.robot.q0 or None).q
    else:
        q0 = robot.clamp(robot.check_q(np.asarray(q0, float)))
    q_rest = np.asarray(cfg.ik.q_rest, float) if cfg.ik.q_rest else q0
    return q0, robot.check_q(q_rest)


def scripted_stream(name: str, config=None, duration_s: float | None = None, seed: int = 0,
                    overrides=None) -> Stream:
    """The scripted stream NAME: cfg.source's parameters (rate, jitter, size, period), placed at the initial
    ee pose, polled at t = n / loop.rate_hz for duration_s (default cfg.run.duration_s) simulated seconds."""
    if name not in TRAJECTORY_NAMES:
        raise InputError(f"scripted:{name}: unknown trajectory; known: {', '.join(TRAJECTORY_NAMES)}")
    cfg = _with_overrides(_as_config(config), overrides)
    cfg = dataclasses.replace(cfg, source=dataclasses.replace(cfg.source, kind="scripted", trajectory=name))
    duration = cfg.run.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"compare needs a positive, finite duration in s, got {duration!r} "
                         "(run.duration_s = 0 means 'until Ctrl-C': give --duration)")
    robot, preset = load_preset(cfg.robot.urdf, cfg.robot.ee or None)
    q0, q_rest = _q0_rest(robot, cfg, preset=preset)
    dt = 1.0 / cfg.loop.rate_hz
    n = max(1, int(round(duration / dt)))
    now = [0.0]
    sc = cfg.source
    loss = float(getattr(sc, "loss", 0.0))  # a source.loss key, once the config has one (ScriptedSource's loss)
    traj = scripted_trajectory(cfg, robot.fk(q0))
    src = ScriptedSource(traj, rate_hz=sc.rate_hz, jitter_s=sc.jitter_s, clock=lambda: now[0], seed=seed, loss=loss)
    t = np.arange(n) * dt
    inputs = {}
    for k in range(n):
        now[0] = float(t[k])
        target = src.poll()
        if target is not None:
            inputs[k] = target
    params = {p: getattr(traj, p) for p in TRAJ_PARAM.get(name, ())}  # as used (a size of 0: the robot's)
    desc = {"kind": "scripted", "trajectory": name, **params, "rate_hz": sc.rate_hz, "jitter_s": sc.jitter_s,
            "seed": seed, "duration_s": n * dt, "placed": "centred on the initial ee pose (absolute mode)",
            "targets": len(inputs), **({"loss": loss, "lost": src.counters.lost} if loss else {})}
    return Stream(robot, cfg, q0, q_rest, t, inputs, desc, time.time_ns())


def log_stream(path, config=None, duration_s: float | None = None, overrides=None) -> Stream:
    """The recorded stream of a run (folder or run.mcap), via teleop.record.log.load_log: per recorded executed
    tick n, its time deadline_s[n] and the target accepted at it (inputs[tick[n]]), as replay feeds them;
    the robot (URDF text, frozen joints), q0 and config as recorded (config / overrides: a what-if)."""
    try:
        from teleop.record.log import load_log
    except ImportError as exc:
        raise TeleopError(f"compare LOG needs teleop.record.log.load_log, which is not available ({exc}); "
                          f"use --source scripted:NAME meanwhile") from None
    log = load_log(path)
    cfg = _with_overrides(_as_config(config if config is not None else log.config), overrides)
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame, freeze=tuple(getattr(log, "freeze", ()) or ()))
    q0, q_rest = _q0_rest(robot, cfg, log.q0)
    t = np.asarray(log.deadline_s, float).reshape(-1)
    ticks = np.asarray(getattr(log, "tick", np.arange(t.size)), np.int64).reshape(-1)
    if duration_s is not None and t.size:
        keep = t - t[0] <= float(duration_s) + 1e-12
        t, ticks = t[keep], ticks[keep]
    if t.size == 0:
        raise InputError(f"{path}: the log has no ticks")
    recorded = dict(log.inputs)
    inputs = {n: recorded[int(k)] for n, k in enumerate(ticks) if int(k) in recorded}
    desc = {"kind": "log", "path": str(path), "ticks_recorded": int(np.asarray(log.deadline_s).size),
            "first_tick": int(ticks[0]), "duration_s": float(t[-1] - t[0]) + 1.0 / cfg.loop.rate_hz,
            "targets": len(inputs), "recorded_method": getattr(log, "method", None),
            "config": ("given" if config is not None else "recorded") + (" with --set" if overrides else ""),
            "warnings": list(getattr(log, "warnings", []) or [])}
    stamp = getattr(log, "stamp_ns", None)
    t0 = int(np.asarray(stamp)[0]) if stamp is not None and len(stamp) else time.time_ns()
    return Stream(robot, cfg, q0, q_rest, t, inputs, desc, t0)


def shaped_references(stream: Stream) -> list:
    """The shaped reference of every tick, the shaping run once on the stream (what placo is fed)."""
    shcfg = stream.cfg.shaping.to_shaping_config()
    sh, refs = ShapingState(), []
    for k in range(stream.n):
        sh, ref = shape(sh, stream.inputs.get(k), float(stream.t[k]), shcfg)
        refs.append(ref)
    return refs


def source_stream(source, config=None, duration_s: float | None = None, seed: int = 0,
                  overrides=None) -> tuple[Stream, str]:
    """The Stream of `source` ("scripted:NAME", or a run folder / run.mcap) and its label."""
    if isinstance(source, str) and source.startswith(SCRIPTED):
        return scripted_stream(source[len(SCRIPTED):], config, duration_s, seed, overrides), source
    return log_stream(source, config, duration_s, overrides), str(source)
