"""Run configuration: TOML (stdlib ``tomllib``) checked against a schema, written back with ``tomli_w``.

The schema is the dataclasses below and the sections the code runs on too, declared once in teleop.params
(``ik``, ``safety``: teleop.control.controller.ControllerParams is made of their fields; ``shaping``: it is
teleop.control.shaping.ShapingConfig): every field has a type (that of its default; a tuple default means a
list of floats; a field declared with ``kind`` takes a value of that type or one of its string ``choices``,
e.g. ``loop.cpu``: an integer or "auto"), a unit (in its name, e.g. ``_s``, ``_hz``, ``_m``, ``_rad``), a range,
a default and a doc.
``load(path, overrides)`` layers defaults, then the file, then overrides (``{"loop.rate_hz": "500"}`` or
``["loop.rate_hz=500"]``; strings are parsed to the key's type). Any unknown key or bad value raises
``ConfigError`` naming the dotted key and where it came from (the file, or ``--set key=value``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from teleop.errors import ConfigError, InputError
from teleop.params import IkConfig, SafetyConfig, ShapingConfig
from teleop.params import Section as _Section
from teleop.params import param as _f
from teleop.stream import MAX_POSITION_M, parse_udp_url

TRAJECTORY_NAMES = ("circle", "figure8", "line", "waypoints", "hold")


@dataclass(frozen=True)
class LoopConfig(_Section):
    rate_hz: float = _f(1000.0, "Hz", 1, 10000, "control loop rate")
    spin_margin_s: float = _f(0.0002, "s", 0, 0.01, "busy-wait this long before each deadline instead of sleeping; "
                           "a SCHED_FIFO loop at most a quarter of a period")
    realtime: bool | str = _f("auto", "", doc="real-time loop thread: SCHED_FIFO at loop.priority, mlockall, pinned "
                              "to loop.cpu; auto = each where granted (the summary says what and why not), true = "
                              "required (exit 2 when refused), false = none", choices=("auto",), kind=bool)
    priority: int = _f(50, "", 1, 99, "SCHED_FIFO priority of the loop thread (loop.realtime)")
    cpu: int | str = _f("auto", "", -1, 4095, "pin the loop thread to this CPU; auto = the last allowed CPU when "
                        "loop.realtime is auto or true, none when it is false; -1 = no pinning",
                        choices=("auto",), kind=int)


@dataclass(frozen=True)
class RobotConfig(_Section):
    urdf: str = _f("configs/robots/arm7.urdf", "path", doc="a robot preset's name (teleop robots: panda, ur5, ...) "
                   "or a URDF path; a relative path is tried from the CWD, then the repo root")
    ee: str = _f("", "frame", doc="end-effector frame name; empty = the preset's ('ee' for a URDF path)")
    q0: tuple[float, ...] = _f((), "rad", doc="initial joint positions; empty = the start pose rule (the preset's "
                               "home, else the middle of the ranges, else the best of seeded samples: docs/FORMATS.md)")

    def urdf_path(self) -> Path:
        """The URDF file: a preset's (teleop.robots), else the path as given if absolute or found from the CWD, else
        relative to the repo root."""
        from teleop.errors import TeleopError
        from teleop.robots import resolve

        try:
            return resolve(self.urdf, self.ee or None)[0]
        except TeleopError as exc:
            why = str(exc).removeprefix(f"robot {self.urdf!r}: ")
            raise ConfigError(f"robot.urdf = {self.urdf!r}: {why}") from None


@dataclass(frozen=True)
class SourceConfig(_Section):
    kind: str = _f("scripted", "", doc="target source", choices=("udp", "scripted", "zenoh"))
    url: str = _f("udp://127.0.0.1:5555", "", doc="udp://HOST:PORT the udp source listens on")
    max_per_poll: int = _f(64, "datagrams", 1, 10000, "read at most this many datagrams per poll (zenoh: also its receive buffer)")
    session: str = _f("", "", doc="accept only this session id; empty = accept sender restarts")
    allow: str = _f("", "", doc="udp: comma-separated sender addresses / networks to accept (e.g. '127.0.0.1,10.0.0.0/24'); empty = any")
    max_position_m: float = _f(MAX_POSITION_M, "m", 0, 1000, "udp, zenoh: a target position farther than this from "
                               "the origin (relative mode: from the position at engage) is out-of-range", lo_open=True)
    trajectory: str = _f("figure8", "", doc="scripted trajectory, centred on the initial ee pose", choices=TRAJECTORY_NAMES)
    rate_hz: float = _f(60.0, "Hz", 0, 10000, "scripted target rate", lo_open=True)
    jitter_s: float = _f(0.003, "s", 0, 1, "scripted send-time jitter (uniform, +-); < 0.5 / rate_hz")
    loss: float = _f(0.0, "", 0, 1, "fraction of scripted targets lost (seeded), as on a lossy link", hi_open=True)
    noise_m: float = _f(0.0, "m", 0, 1, "scripted position noise, standard deviation per axis (seeded), as a hand tracker's")
    noise_rad: float = _f(0.0, "rad", 0, 1, "scripted orientation noise, standard deviation per axis of a rotation vector")
    burst_prob: float = _f(0.0, "", 0, 1, "probability that a scripted target starts a delivery burst", hi_open=True)
    burst_s: float = _f(0.0, "s", 0, 10, "a burst holds the targets back this long, then they arrive together")
    seed: int = _f(0, "", 0, 2**32 - 1, "seed of the scripted source's jitter, loss, noise and bursts")
    radius_m: float = _f(0.0, "m", 0, 10, "circle radius; 0 = the robot's demo amplitude (teleop robots; 0.1 m for "
                         "a URDF path)")
    period_s: float = _f(8.0, "s", 0, 3600, "trajectory period", lo_open=True)
    amplitude_m: float = _f(0.0, "m", 0, 10, "figure8 / line amplitude; 0 = the robot's demo amplitude (teleop "
                            "robots; 0.1 m for a URDF path)")
    wobble_rad: float = _f(0.0, "rad", 0, math.pi, "scripted orientation wobble about z: amplitude (0 = fixed orientation)")
    wobble_period_s: float = _f(8.0, "s", 0, 3600, "period of the orientation wobble", lo_open=True)


@dataclass(frozen=True)
class SimConfig(_Section):
    kind: str = _f("kinematic", "", doc="the simulated arm: kinematic (an exact integrator with limits, "
                   "teleop.sim) or mujoco (physics: PD servos, gravity, effort limits; teleop.physics)",
                   choices=("kinematic", "mujoco"))
    lag_tau_s: float = _f(0.0, "s", 0, 1, "first-order lag of the kinematic arm; 0 = none")
    scene: str = _f("", "", doc="mujoco: the scene around the arm, a name of configs/scenes/ (table_cube) or an "
                    "MJCF path; empty = the arm alone")
    bandwidth_hz: float = _f(20.0, "Hz", 0, 1000, "mujoco: the PD servos' bandwidth (Kp = M_ii (2 pi f)^2)",
                             lo_open=True)
    damping_ratio: float = _f(1.0, "", 0, 10, "mujoco: the PD servos' damping ratio (Kd = 2 zeta M_ii 2 pi f)")
    gravity_comp: bool = _f(True, "", doc="mujoco: gravity compensation through the actuators (counted against "
                            "the effort limits)")
    substeps: int = _f(1, "", 1, 100, "mujoco: MuJoCo steps per loop period (timestep = period / substeps)")


@dataclass(frozen=True)
class RunConfig(_Section):
    duration_s: float = _f(10.0, "s", 0, 1e7, "run length; 0 = until Ctrl-C")
    out: str = _f("", "path", doc="output folder; empty = logs/<timestamp>")


@dataclass(frozen=True)
class RecordConfig(_Section):
    mcap: bool = _f(True, "", doc="write every tick to RUN/run.mcap (ROS 2 schemas)")
    rerun: bool = _f(True, "", doc="write RUN/run.rrd (Rerun recording)")
    tf_every: int = _f(10, "ticks", 1, 1000, "/tf (and the Rerun joint transforms) every this many ticks")
    ring_rows: int = _f(16384, "rows", 64, 10_000_000, "shared-memory ring size (16384 = 16 s at 1 kHz)")
    flush_s: float = _f(0.25, "s", 0, 10, "the writer flushes the logs at least this often", lo_open=True)


@dataclass(frozen=True)
class ZenohSection(_Section):
    target_key: str = _f("teleop/arm/target", "key", doc="zenoh source: the key expression targets arrive on (no wildcards)")
    state_prefix: str = _f("", "key", doc="the state goes to STATE_PREFIX/state; empty = target_key without its trailing /target")
    state: str = _f("auto", "", doc="publish the run's state: auto = when the source is zenoh", choices=("auto", "on", "off"))
    state_rate_hz: float = _f(100.0, "Hz", 0, 10000, "state rate (every round(loop.rate_hz / this)-th tick)", lo_open=True)
    listen: str = _f("tcp/127.0.0.1:7447", "", doc="comma-separated zenoh endpoints the run listens on; empty = none")
    connect: str = _f("", "", doc="comma-separated zenoh endpoints the run connects to (a router, the operator's device)")
    multicast_scouting: bool = _f(False, "", doc="zenoh multicast scouting: discover peers on the LAN")


@dataclass(frozen=True)
class Config:
    loop: LoopConfig = field(default_factory=LoopConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    ik: IkConfig = field(default_factory=IkConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)
    source: SourceConfig = field(default_factory=SourceConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    run: RunConfig = field(default_factory=RunConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    zenoh: ZenohSection = field(default_factory=ZenohSection)

    def to_dict(self) -> dict:
        return {s.name: getattr(self, s.name).to_dict() for s in dataclasses.fields(self)}


SECTIONS = {f.name: f.default_factory for f in dataclasses.fields(Config)}
FIELDS = {f"{s}.{f.name}": f for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)}


def add_sim_flag(parser) -> None:
    """A subcommand's --sim KIND: sim.kind's choices and doc, as SimConfig declares them (run, demo, compare,
    replay)."""
    m = FIELDS["sim.kind"].metadata
    parser.add_argument("--sim", choices=m["choices"], help=f"{m['doc']} (sim.kind)")


def _hint(name: str, known) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _range(m) -> str:
    if m["lo"] is None:
        return ", ".join(m["choices"]) if m["choices"] else ""
    g = (lambda x: "π" if x == math.pi else f"{x:g}".replace("e+0", "e"))
    return f"{'(' if m['lo_open'] else '['}{g(m['lo'])}, {g(m['hi'])}{')' if m['hi_open'] else ']'}"


def _check(key: str, value, where: str):
    """The value converted to the key's type (list -> tuple of float), or ConfigError."""
    f = FIELDS[key]
    m, kind = f.metadata, _kind(f)
    bad = f"{where}: {key} = {value!r} must be"
    if m["kind"] is not None:
        if isinstance(value, str) and value in m["choices"]:
            return value
        bad += "".join(f" {c!r} or" for c in m["choices"])
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is float and not number or kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"{bad} {'an integer' if kind is int else 'a number'}")
    if kind in (bool, str) and not isinstance(value, kind):
        raise ConfigError(f"{bad} {'true or false' if kind is bool else 'a string'}")
    if kind is tuple:
        if not isinstance(value, (list, tuple)) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value):
            raise ConfigError(f"{bad} a list of finite numbers")
        return tuple(float(v) for v in value)
    if m["choices"] and m["kind"] is None and value not in m["choices"]:
        raise ConfigError(f"{bad} one of {', '.join(m['choices'])}")
    if m["lo"] is not None:
        lo, hi = m["lo"], m["hi"]
        if not ((lo < value if m["lo_open"] else lo <= value) and (value < hi if m["hi_open"] else value <= hi)):
            raise ConfigError(f"{bad} in {_range(m)}{' ' + m['unit'] if m['unit'] else ''}")
    return float(value) if kind is float else value


def _kind(f) -> type:
    """The type of a field's values: its declared `kind`, else that of its default."""
    return f.metadata["kind"] or type(f.default)


def _parse(key: str, text: str, where: str):
    """An override string parsed to the key's type ("500" -> 500.0, "true" -> True, "1,2" -> [1.0, 2.0]); a
    field with a `kind` keeps its string choices ("auto")."""
    f = FIELDS[key]
    kind = _kind(f)
    if f.metadata["kind"] is not None and text.strip() in f.metadata["choices"]:
        return text.strip()
    try:
        if kind is bool:
            return {"true": True, "1": True, "yes": True, "on": True,
                    "false": False, "0": False, "no": False, "off": False}[text.strip().lower()]
        if kind is tuple:
            inner = text.strip().removeprefix("[").removesuffix("]").strip()
            return [float(v) for v in inner.split(",")] if inner else []
        return kind(text.strip()) if kind in (int, float) else text
    except (KeyError, ValueError):
        what = {bool: "true or false", tuple: "a list of numbers", int: "an integer"}.get(kind, "a number")
        alt = "".join(f"{c!r} or " for c in f.metadata["choices"] or ()) if f.metadata["kind"] else ""
        raise ConfigError(f"{where}: {key} = {text!r} must be {alt}{what}") from None


def _read(path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror or exc}") from None


def _cross(values: dict, origin: dict) -> None:
    """Rules between keys; the error names the key and where it (else the other key) was set."""
    def require(ok: bool, key: str, rule: str, other: str | None = None):
        if not ok:
            where = origin.get(key) or origin.get(other) or "defaults"
            raise ConfigError(f"{where}: {key} = {values[key]!r} must be {rule}")
    v = values
    require(v["safety.halt_after_s"] >= v["safety.hold_after_s"], "safety.halt_after_s",
            f">= safety.hold_after_s ({v['safety.hold_after_s']!r})", "safety.hold_after_s")
    require(v["safety.cond_halt"] > v["safety.cond_slowdown"], "safety.cond_halt",
            f"> safety.cond_slowdown ({v['safety.cond_slowdown']!r})", "safety.cond_slowdown")
    require(v["source.jitter_s"] < 0.5 / v["source.rate_hz"], "source.jitter_s",
            f"< 0.5 / source.rate_hz ({0.5 / v['source.rate_hz']:g})", "source.rate_hz")
    require(v["shaping.max_period_s"] >= v["shaping.min_period_s"], "shaping.max_period_s",
            f">= shaping.min_period_s ({v['shaping.min_period_s']!r})", "shaping.min_period_s")
    require(v["shaping.min_period_s"] <= v["shaping.default_period_s"] <= v["shaping.max_period_s"],
            "shaping.default_period_s", "in [shaping.min_period_s, shaping.max_period_s]", "shaping.max_period_s")
    q0, q_rest = v["robot.q0"], v["ik.q_rest"]
    require(not (q0 and q_rest) or len(q0) == len(q_rest), "ik.q_rest", f"as long as robot.q0 ({len(q0)})",
            "robot.q0")
    try:
        parse_udp_url(v["source.url"])
    except InputError:
        require(False, "source.url", "udp://HOST:PORT")
    _cross_zenoh(v, require)


def _cross_zenoh(v: dict, require) -> None:
    from teleop.net.session import check_key, split_endpoints

    for key, wild in (("zenoh.target_key", False), ("zenoh.state_prefix", False)):
        try:
            if v[key] or key == "zenoh.target_key":
                check_key(v[key], key, wildcards=wild)
        except InputError:
            require(False, key, "a zenoh key expression without wildcards ('/'-separated non-empty chunks; "
                    "no '*', '$', '#', '?' or spaces)")
    for key in ("zenoh.listen", "zenoh.connect"):
        try:
            split_endpoints(v[key], key)
        except InputError:
            require(False, key, "comma-separated zenoh endpoints PROTO/ADDRESS (e.g. tcp/127.0.0.1:7447)")
    if v["source.kind"] == "zenoh":
        require(not v["source.allow"], "source.allow", "empty with the zenoh source (it has no sender address: "
                "restrict zenoh.listen, or use zenoh's access control)", "source.kind")


def read_keys(path) -> dict:
    """{"section.key": value} of a TOML config file, every section and key checked to exist (ConfigError
    naming the file and the key otherwise); the values are not checked here."""
    where = str(path)
    out = {}
    for section, table in _read(path).items():
        if section not in SECTIONS:
            raise ConfigError(f"{where}: unknown section {section!r}{_hint(section, SECTIONS)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: {section!r} must be a table ([{section}])")
        for name, value in table.items():
            key = f"{section}.{name}"
            if key not in FIELDS:
                raise ConfigError(f"{where}: unknown key {key!r}{_hint(key, FIELDS)}")
            out[key] = value
    return out


def load(path=None, overrides: dict | list | tuple | None = None) -> Config:
    """Defaults, then the TOML file at ``path`` (if given), then ``overrides``; ConfigError on any problem."""
    values = {k: f.default for k, f in FIELDS.items()}
    origin: dict[str, str] = {}
    if path is not None:
        where = str(path)
        for key, value in read_keys(path).items():
            values[key], origin[key] = _check(key, value, where), where
    if isinstance(overrides, (list, tuple)):
        if bad := [item for item in overrides if "=" not in item]:
            raise ConfigError(f"--set {bad[0]}: expected key=value")
        overrides = dict(tuple(s.strip() for s in item.split("=", 1)) for item in overrides)
    for key, value in (overrides or {}).items():
        where = f"--set {key}={value}"
        if key not in FIELDS:
            raise ConfigError(f"{where}: unknown key {key!r}{_hint(key, FIELDS)}")
        if isinstance(value, str):
            value = _parse(key, value, where)
        values[key], origin[key] = _check(key, value, where), where
    _cross(values, origin)
    sections = {s: {} for s in SECTIONS}
    for key, value in values.items():
        s, name = key.split(".")
        sections[s][name] = value
    return Config(**{s: cls(**sections[s]) for s, cls in SECTIONS.items()})


def dump(cfg: Config, path) -> Path:
    """Write the resolved config as TOML (``load(dump(cfg, p)) == cfg``); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# teleop resolved config (teleop.config.dump)\n" + tomli_w.dumps(cfg.to_dict()))
    return path


def schema_table() -> str:
    """The schema as a markdown table: key, type, unit, range, default, doc."""
    names = {float: "float", int: "int", bool: "bool", str: "string", tuple: "list of float"}
    rows = ["| key | type | unit | range | default | doc |", "|---|---|---|---|---|---|"]
    for key, f in FIELDS.items():
        m = f.metadata
        default = tomli_w.dumps({"x": list(f.default) if isinstance(f.default, tuple) else f.default})[4:].strip()
        kind = names[_kind(f)] + "".join(f' or "{c}"' for c in m["choices"]) if m["kind"] else names[type(f.default)]
        rng = "" if m["kind"] and m["lo"] is None else _range(m)
        rows.append(f"| `{key}` | {kind} | {m['unit'] or '—'} | {rng} | `{default}` | {m['doc']} |")
    return "\n".join(rows)
