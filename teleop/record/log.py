"""A recorded run, read from its MCAP log: ``load_log`` and the ``Log`` it gives.

    log = load_log("logs/RUN")          # a run folder or its run.mcap (finalized or not)
    log.tick, log.q_joint, log.inputs   # per recorded executed tick; {tick: Target}

Reading (``load_log``). The MCAP is read front to back with our own decoders (teleop.record.cdr's fixed
layouts, numpy, no per-message Python) by teleop.record.mcap_reader: every complete chunk up to the end of the
file, so a file whose writer died (not finalized, possibly cut in the middle of a record) gives every tick up
to its last complete chunk. It is read by the fast reader (FastReader); a file that reader would read
otherwise than chunk by chunk (an index pointing outside its chunk, ...) is read again by the reference reader
(Reader), whose results and errors are the definition. The schemas must be ours (teleop.record.cdr.schema_text):
load_log reads logs written by teleop.record.mcap_sink only; its errors are teleop.errors.ReplayError.
What a Log holds: the "teleop" metadata (``meta``), the resolved config (``config_dict`` and ``config``,
a teleop.config.Config), the URDF text (``/robot_description``, checked against ``urdf_sha256``), the
initial q bit for bit (``q0_f64_hex``), the recorded fingerprint, and per recorded executed tick (arrays
of length n, in tick order): tick, deadline_index, deadline_s, stamp_ns, status, ctl_mode, ref_kind,
method, iterations, has_target, err_pos_m, err_rot_rad, goal_p, goal_quat (``/teleop/tick``), q and q_cmd
as JointState positions (``q_joint``, ``q_cmd_joint``: one value per joint, atan2 angles for continuous
joints, bit-exact float64) and as Pinocchio configurations (``q``, ``q_cmd``: the same arrays when every
joint has one coordinate, else (cos, sin) rebuilt from the angle, not bit-exact), v_cmd, ee and reference
poses, the task error (6); and ``inputs``: {tick: Target} rebuilt bit for bit from ``/teleop/input``
(session, seq, mode, engaged, pose; receive_time_s = the recorded recv_s; sender_time_s = recv_s, the
sender's clock is not recorded), built when first read (the compiled replay reads the decoded records:
``input_records``).

Also here: the recorded config as a teleop.config.Config (``config_from_dict``), and the JointState
representation of q (``joint_positions``, ``q_from_joints``), as the MCAP sink writes it.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleop.errors import ConfigError, ReplayError, TeleopError
from teleop.record import cdr
from teleop.record.mcap_format import INPUT_TOPIC, SCHEMAS, URDF_TOPIC, json_values
from teleop.record.mcap_reader import FastReader, Reader
from teleop.schema import EE_FRAME_TASKS, SESSION_BYTES, TARGET_MODES
from teleop.record.urdf_links import urdf_root_link
from teleop.robot import Robot
from teleop.target import Target


@dataclass
class Log:
    """A recorded run, as read by load_log (see the module docstring)."""

    path: Path
    finalized: bool
    truncated: bool
    meta: dict                       # the "teleop" metadata, JSON values decoded
    config_dict: dict                # the recorded resolved config
    config: object                   # teleop.config.Config rebuilt from it
    urdf_text: str
    ee_frame: str
    root_frame: str
    freeze: list
    joint_names: list
    nq: int
    nv: int
    rate_hz: float
    method: str
    q0: np.ndarray                   # (nq,) float64, bit-exact
    fingerprint: dict
    recorder: dict | None            # the "recorder" metadata (None when not finalized)
    # per recorded executed tick
    tick: np.ndarray
    deadline_index: np.ndarray
    deadline_s: np.ndarray
    stamp_ns: np.ndarray
    lateness_s: np.ndarray
    compute_s: np.ndarray
    status: np.ndarray
    ctl_mode: np.ndarray
    ref_kind: np.ndarray
    method_index: np.ndarray
    iterations: np.ndarray
    has_target: np.ndarray
    err_pos_m: np.ndarray
    err_rot_rad: np.ndarray
    goal_p: np.ndarray
    goal_quat: np.ndarray
    q_joint: np.ndarray              # (n, joints) /joint_states positions, bit-exact
    q_cmd_joint: np.ndarray          # (n, joints) /joint_command positions, bit-exact
    v_cmd: np.ndarray                # (n, nv)
    q: np.ndarray                    # (n, nq) Pinocchio q (bit-exact when nq == nv)
    q_cmd: np.ndarray                # (n, nq)
    ee_p: np.ndarray
    ee_quat: np.ndarray
    ref_p: np.ndarray
    ref_quat: np.ndarray
    err: np.ndarray                  # (n, 6)
    inputs: dict                     # {tick: Target} (load_log's: built on first access, see __getattr__)
    input_ticks: np.ndarray          # the ticks of /teleop/input, in order
    q_exact: bool                    # nq == nv: q and q_cmd are the recorded bits
    inhibit_tick: int | None = None  # summary.json: the tick after which the live run inhibited targets
    chunks: int = 0
    bad_chunks: int = 0
    config_dropped: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    read_s: float = math.nan         # the time load_log took (s)

    def __post_init__(self):
        if isinstance(self.inputs, _LazyInputs):  # load_log's: the Targets are built when first read
            self.__dict__["_input_records"] = self.inputs.records
            del self.__dict__["inputs"]

    def __getattr__(self, name: str):
        # called only for an attribute not found: load_log's inputs, not built yet
        d = self.__dict__
        if name == "inputs" and "_input_records" in d:
            inputs = d["inputs"] = _targets(d["_input_records"])
            d["_input_targets"] = list(inputs.values())  # what input_records(log) checks they still are
            return inputs
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def input_count(self) -> int:
        """len(inputs), without building them."""
        d = self.__dict__
        return len(d["inputs"]) if "inputs" in d else len(d["_input_records"])

    @property
    def ticks(self) -> int:
        return int(len(self.tick))

    @property
    def contiguous(self) -> bool:
        t = self.tick
        return bool(len(t) == 0 or (t[0] == 0 and np.all(np.diff(t) == 1)))


# =============================================================================================== config
def flatten_config(cfg: dict) -> dict:
    """{"section.key": value} of a config dict's tables."""
    return {f"{s}.{k}": v for s, table in cfg.items() if isinstance(table, dict) for k, v in table.items()}


def config_from_dict(cfg: dict, extra: dict | None = None, where: str = "the log's config") -> tuple:
    """(Config, dropped keys): the recorded resolved config (+ extra overrides), keys unknown to this
    version of teleop dropped."""
    from teleop.config import FIELDS, load

    flat = flatten_config(cfg)
    dropped = sorted(k for k in flat if k not in FIELDS)
    values = {k: v for k, v in flat.items() if k in FIELDS}
    if "ik" in cfg and "ik.task" not in flat:
        values["ik.task"] = "pose"  # written before ik.task existed: every run then ran the pose task
    values.update(extra or {})
    try:
        return load(None, values), dropped
    except ConfigError as exc:
        raise ReplayError(f"{where}: {exc}") from None


# =============================================================================================== joints
def joint_layout(robot) -> tuple[np.ndarray, np.ndarray]:
    """(q index of each joint's first coordinate, indices of the continuous (cos, sin) joints), as the
    MCAP sink writes JointState positions."""
    m = robot.model
    pos_iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)], int)
    cont = np.array([k for k, j in enumerate(range(1, m.njoints)) if m.joints[j].nq == 2], int)
    return pos_iq, cont


def joint_positions(robot, q: np.ndarray) -> np.ndarray:
    """Pinocchio q (n, nq) -> JointState positions (n, joints), exactly as teleop.record.mcap_sink does."""
    pos_iq, cont = joint_layout(robot)
    q = np.asarray(q, float)
    pos = q[:, pos_iq]
    if len(cont):
        iq = pos_iq[cont]
        pos[:, cont] = np.arctan2(q[:, iq + 1], q[:, iq])
    return pos


def q_from_joints(robot, pos: np.ndarray) -> np.ndarray:
    """JointState positions (n, joints) -> Pinocchio q (n, nq): continuous joints as (cos, sin) of the angle."""
    pos_iq, cont = joint_layout(robot)
    out = np.empty((len(pos), robot.nq))
    out[:, pos_iq] = pos
    if len(cont):
        iq = pos_iq[cont]
        out[:, iq] = np.cos(pos[:, cont])
        out[:, iq + 1] = np.sin(pos[:, cont])
    return out


# =============================================================================================== inputs
def _session_offset(root: str) -> int:
    """Byte offset (payload, header included) of /teleop/input's session length field."""
    lay = cdr.Layout()
    lay.header(root)
    lay.align(4)
    return 4 + lay.pos


def _decode_inputs(rd: Reader, root: str) -> np.ndarray:
    """/teleop/input records (session as bytes of any length up to SESSION_BYTES, 64), in file order."""
    out_dtype = np.dtype([("session", f"S{SESSION_BYTES}"), ("seq", "<i8"), ("recv_s", "<f8"),
                          ("recv_tick", "<i8"), ("mode", "u1"), ("engaged", "u1"), ("p", "<f8", (3,)), ("q", "<f8", (4,)),
                          ("_key", "<i8")])
    blocks = rd.payloads(INPUT_TOPIC)
    if not blocks:
        return np.zeros(0, out_dtype)
    codec = cdr.InputCodec(root)
    soff = _session_offset(root)
    parts = []
    for keys, b in blocks:
        if b.shape[1] < soff + 4:
            raise ReplayError(f"{rd.path}: {INPUT_TOPIC} message too short ({b.shape[1]} bytes)")
        nb = b[:, soff:soff + 4].copy().view("<u4")[:, 0].astype(np.int64) - 1
        for k in np.unique(nb):
            if not 0 <= k <= codec.max_session_bytes:
                raise ReplayError(f"{rd.path}: {INPUT_TOPIC} session of {k} bytes (at most "
                                  f"{codec.max_session_bytes}): not teleop's layout")
            c = codec._codec(int(k))
            sel = nb == k
            if b.shape[1] != c.width:
                raise ReplayError(f"{rd.path}: {INPUT_TOPIC} message of {b.shape[1]} bytes, expected {c.width}")
            rec = c.decode(np.ascontiguousarray(b[sel]).tobytes())
            o = np.zeros(len(rec), out_dtype)
            for name in ("seq", "recv_s", "recv_tick", "mode", "engaged", "p", "q"):
                o[name] = rec[name]
            if k:
                o["session"] = rec["session"]
            o["_key"] = keys[sel]
            parts.append(o)
    allrec = np.concatenate(parts)
    return allrec[np.argsort(allrec["_key"], kind="stable")]


def target_mode(code: int) -> str:
    """A recorded /teleop/input mode code as the Target's mode (an unknown code: absolute)."""
    return TARGET_MODES[code] if code < len(TARGET_MODES) else "absolute"


def _targets(rec: np.ndarray) -> dict:
    """{recv_tick: Target} from decoded /teleop/input records (_decode_inputs), in their order: session
    (UTF-8, invalid bytes replaced), seq, receive_time_s = sender_time_s = recv_s, mode, engaged, and the pose
    as read-only float64 (3,) and (4,) arrays (rows of one array each)."""
    if not len(rec):
        return {}
    p = np.array(rec["p"], np.float64)
    q = np.array(rec["q"], np.float64)
    p.flags.writeable = False
    q.flags.writeable = False
    names, session = np.unique(rec["session"], return_inverse=True)
    names = [bytes(s).decode("utf-8", "replace") for s in names]
    modes = [target_mode(m) for m in range(256)]
    cols = (rec["recv_tick"].tolist(), session.tolist(), rec["seq"].tolist(), rec["recv_s"].tolist(),
            rec["mode"].tolist(), rec["engaged"].tolist())
    return {k: Target(names[s], seq, t, t, modes[m], e != 0, p[i], q[i])
            for i, (k, s, seq, t, m, e) in enumerate(zip(*cols))}


class _LazyInputs:
    """Log(inputs=_LazyInputs(records)): the Log builds its inputs from the records when they are first read."""

    __slots__ = ("records",)

    def __init__(self, records: np.ndarray):
        self.records = records


def input_records(log) -> np.ndarray | None:
    """The decoded /teleop/input records (in file order) that log.inputs is, or will be, built from, while it
    holds exactly the Targets built from them (load_log's Log, its inputs not replaced or changed); else None."""
    d = getattr(log, "__dict__", {})
    rec = d.get("_input_records")
    if rec is None or "inputs" not in d:
        return rec
    inputs, built = d["inputs"], d.get("_input_targets", ())
    if len(inputs) != len(built) or any(inputs.get(k) is not t for k, t in zip(rec["recv_tick"].tolist(), built)):
        return None
    return rec


# =============================================================================================== reading
def _urdf(rd: Reader, meta: dict, path: Path) -> str:
    blocks = rd.payloads(URDF_TOPIC)
    sha = meta.get("urdf_sha256")
    if blocks:
        b = blocks[0][1][0].tobytes()
        (n,) = struct.unpack_from("<I", b, 4)
        text = b[8:8 + n - 1].decode("utf-8")
        if sha and hashlib.sha256(text.encode("utf-8")).hexdigest() != sha:
            raise ReplayError(f"{path}: /robot_description does not match urdf_sha256 in the metadata")
        return text
    # no /robot_description (no chunk was flushed): the config's URDF file, if it is the same text
    try:
        from teleop.config import RobotConfig
        p = RobotConfig(urdf=meta.get("config", {}).get("robot", {}).get("urdf", "")).urdf_path()
        text = p.read_text()
    except (TeleopError, OSError):
        text = None
    if text is not None and sha and hashlib.sha256(text.encode("utf-8")).hexdigest() == sha:
        return text
    raise ReplayError(f"{path}: the log has no /robot_description (no tick was flushed?) and the config's "
                      "URDF file is missing or differs")


def load_log(path) -> Log:
    """Read a teleop run (a run folder holding run.mcap, or the .mcap file itself), finalized or not."""
    t_read = time.perf_counter()
    try:
        log = _load_log(path, FastReader)
    except Exception:
        # not a file the fast reader reads as the reference reader does (or a bad log): read it again with the
        # reference reader, chunk by chunk, whose results and errors are the definition
        log = _load_log(path, Reader)
    log.read_s = time.perf_counter() - t_read
    return log


def _read(path, reader: type[Reader]) -> tuple[Path, Path, Reader]:
    """(the run.mcap, its folder, the reader having read it)."""
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    if path.is_dir():
        path = path / "run.mcap"
    if not path.is_file():
        raise ReplayError(f"{path}: no such log (expected a run folder or a run.mcap)")
    try:
        rd = reader(path).read()
    except (OSError, struct.error, ValueError) as exc:
        if isinstance(exc, TeleopError):
            raise
        raise ReplayError(f"{path}: cannot read the MCAP log: {exc}") from None
    return path, folder, rd


def _metadata(rd: Reader, path: Path) -> tuple[dict, dict, dict | None]:
    """(the "teleop", "fingerprint" and "recorder" metadata, JSON values decoded), the channels' schemas checked."""
    if "teleop" not in rd.metadata:
        raise ReplayError(f"{path}: no \"teleop\" metadata: not a log written by teleop run")
    meta = json_values(rd.metadata["teleop"])
    for key in ("config", "nq", "nv", "joint_names", "ee_frame", "rate_hz"):
        if key not in meta:
            raise ReplayError(f"{path}: the \"teleop\" metadata lacks {key!r}")
    fp = json_values(rd.metadata.get("fingerprint", {}))
    recorder = json_values(rd.metadata["recorder"]) if "recorder" in rd.metadata else None
    for topic in ("/teleop/tick", "/joint_states", "/joint_command", INPUT_TOPIC, "/ee_pose", "/reference_pose",
                  "/ik/error"):
        rd.check_schema(topic, SCHEMAS[topic])
    return meta, fp, recorder


def _per_tick(rd: Reader, path: Path, names: list, root: str, error_frame: str) -> tuple:
    """(/teleop/tick records, its ticks (int64, strictly increasing), and the fields read of /joint_states,
    /joint_command, /ee_pose, /reference_pose, /ik/error: a message each per tick)."""
    ticks = rd.fixed("/teleop/tick", cdr.TickCodec(root))
    if ticks is None:
        raise ReplayError(f"{path}: no /teleop/tick channel")
    n = len(ticks)
    # only the fields read below (without joints, JointState has no position field)
    js = rd.fixed("/joint_states", cdr.JointStateCodec(names), ("position",) if names else None)
    jc = rd.fixed("/joint_command", cdr.JointStateCodec(names, with_velocity=True),
                  ("position", "velocity") if names else None)
    ee = rd.fixed("/ee_pose", cdr.PoseStampedCodec(root), ("p", "q"))
    ref = rd.fixed("/reference_pose", cdr.PoseStampedCodec(root), ("p", "q"))
    er = rd.fixed("/ik/error", cdr.TwistStampedCodec(error_frame), ("linear", "angular"))
    for topic, arr in (("/joint_states", js), ("/joint_command", jc), ("/ee_pose", ee), ("/reference_pose", ref),
                       ("/ik/error", er)):
        if arr is None or len(arr) != n:
            raise ReplayError(f"{path}: {topic} has {0 if arr is None else len(arr)} messages for {n} ticks")
    tk = ticks["tick"].astype(np.int64)
    if n and np.any(np.diff(tk) <= 0):
        raise ReplayError(f"{path}: /teleop/tick is not in strictly increasing tick order")
    return ticks, tk, js, jc, ee, ref, er


def _q0(meta: dict, robot, path: Path) -> np.ndarray:
    """The initial q, bit for bit (q0_f64_hex; else the JSON floats of q0)."""
    if meta.get("q0_f64_hex"):
        q0 = np.frombuffer(bytes.fromhex(meta["q0_f64_hex"]), "<f8").astype(np.float64)
    else:
        q0 = np.asarray(meta.get("q0"), np.float64)
    if q0.shape != (robot.nq,):
        raise ReplayError(f"{path}: q0 has {q0.size} entries, the robot nq={robot.nq}")
    return q0


def _input_ticks(inp: np.ndarray, target_ticks: np.ndarray, path: Path, warnings: list) -> np.ndarray:
    """The ticks of the decoded /teleop/input records (one message a tick at most), checked against the ticks
    with has_target (target_ticks: a warning when they differ)."""
    input_ticks = inp["recv_tick"].astype(np.int64)
    tick_set, first = np.unique(input_ticks, return_index=True)
    if len(tick_set) < len(input_ticks):  # the first message (in file order) at a tick seen before
        again = np.ones(len(input_ticks), bool)
        again[first] = False
        raise ReplayError(f"{path}: two /teleop/input messages for tick {int(input_ticks[np.argmax(again)])}")
    if not np.array_equal(tick_set, target_ticks):  # (both sorted sets: the ticks are strictly increasing)
        warnings.append("the ticks of /teleop/input differ from the ticks with has_target in /teleop/tick")
    return input_ticks


def _inhibit_tick(folder: Path, path: Path) -> int | None:
    """summary.json's log_failed_tick, for a run folder's run.mcap (written by teleop run), or None."""
    inhibit = None
    summ = folder / "summary.json"
    if summ.is_file() and path.name == "run.mcap":  # the run folder's summary, written by teleop run
        try:
            inhibit = json.loads(summ.read_text()).get("events", {}).get("log_failed_tick")
        except (OSError, ValueError, AttributeError):
            inhibit = None
    return None if inhibit is None else int(inhibit)


def _load_log(path, reader: type[Reader]) -> Log:
    path, folder, rd = _read(path, reader)
    meta, fp, recorder = _metadata(rd, path)
    urdf_text = _urdf(rd, meta, path)
    freeze = list(meta.get("freeze") or [])
    robot = Robot.from_urdf_string(urdf_text, meta["ee_frame"], freeze=tuple(freeze))
    names = list(meta["joint_names"])
    if (robot.nq, robot.nv, robot.joint_names) != (int(meta["nq"]), int(meta["nv"]), names):
        raise ReplayError(f"{path}: the URDF's model (nq={robot.nq}, nv={robot.nv}) does not match the metadata "
                          f"(nq={meta['nq']}, nv={meta['nv']})")
    root = meta.get("root_frame") or urdf_root_link(urdf_text)
    error_frame = meta.get("error_frame") or (meta["ee_frame"] if meta.get("task", "pose") in EE_FRAME_TASKS else root)
    ticks, tk, js, jc, ee, ref, er = _per_tick(rd, path, names, root, error_frame)
    n = len(ticks)
    q0 = _q0(meta, robot, path)

    cfg, dropped = config_from_dict(meta["config"], where=f"{path}: recorded config")
    warnings = []
    if dropped:
        warnings.append(f"recorded config keys unknown to this teleop, ignored: {', '.join(dropped)}")
    inp = _decode_inputs(rd, root)  # the Log's inputs: {tick: Target} built from them when first read
    has_t = ticks["has_target"].astype(bool)
    input_ticks = _input_ticks(inp, tk[has_t], path, warnings)

    q_joint = np.ascontiguousarray(js["position"]) if len(names) else np.zeros((n, 0))
    q_cmd_joint = np.ascontiguousarray(jc["position"]) if len(names) else np.zeros((n, 0))
    q_exact = robot.nq == robot.nv
    inhibit = _inhibit_tick(folder, path)
    if not rd.finalized:
        warnings.append(f"the log is not finalized (the run crashed or is still running): {n} ticks recovered"
                        + (", the last record is cut short" if rd.truncated else ""))
    if rd.bad_chunks:
        warnings.append(f"{rd.bad_chunks} corrupt chunks skipped")
    stamp = ticks["sec"].astype(np.int64) * 1_000_000_000 + ticks["nanosec"].astype(np.int64)
    return Log(
        path=path, finalized=rd.finalized, truncated=rd.truncated, meta=meta, config_dict=meta["config"],
        config=cfg, urdf_text=urdf_text, ee_frame=meta["ee_frame"], root_frame=root, freeze=freeze,
        joint_names=names, nq=robot.nq, nv=robot.nv, rate_hz=float(meta["rate_hz"]),
        method=str(meta.get("method", cfg.ik.method)), q0=q0, fingerprint=fp, recorder=recorder,
        tick=tk, deadline_index=ticks["deadline_index"].astype(np.int64), deadline_s=ticks["deadline_s"].copy(),
        stamp_ns=stamp, lateness_s=ticks["lateness_s"].copy(), compute_s=ticks["compute_s"].copy(),
        status=ticks["status"].astype(np.int64), ctl_mode=ticks["ctl_mode"].astype(np.int64),
        ref_kind=ticks["ref_kind"].astype(np.int64), method_index=ticks["method"].astype(np.int64),
        iterations=ticks["iterations"].astype(np.int64), has_target=has_t,
        err_pos_m=ticks["err_pos_m"].copy(), err_rot_rad=ticks["err_rot_rad"].copy(),
        goal_p=np.ascontiguousarray(ticks["goal_p"]), goal_quat=np.ascontiguousarray(ticks["goal_q"]),
        q_joint=q_joint, q_cmd_joint=q_cmd_joint, v_cmd=np.ascontiguousarray(jc["velocity"]) if len(names) else
        np.zeros((n, 0)), q=q_joint.copy() if q_exact else q_from_joints(robot, q_joint),
        q_cmd=q_cmd_joint.copy() if q_exact else q_from_joints(robot, q_cmd_joint),
        ee_p=np.ascontiguousarray(ee["p"]), ee_quat=np.ascontiguousarray(ee["q"]),
        ref_p=np.ascontiguousarray(ref["p"]), ref_quat=np.ascontiguousarray(ref["q"]),
        err=np.concatenate([er["linear"], er["angular"]], axis=1) if n else np.zeros((0, 6)),
        inputs=_LazyInputs(inp), input_ticks=input_ticks, q_exact=q_exact,
        inhibit_tick=inhibit, chunks=rd.chunks, bad_chunks=rd.bad_chunks,
        config_dropped=dropped, warnings=warnings)
