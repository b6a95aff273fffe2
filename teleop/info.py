"""`teleop info LOG`: what a run's MCAP log holds, read without trusting that it was finalized.

    d = info("logs/RUN/run.mcap")     # or the run folder
    print(format_info(d))             # or json.dumps(d) for --json
    r = repair("logs/RUN")            # --repair: finalize a cut log, (re)write RUN/metadata.yaml

The file is read front to back (memory-mapped): every record up to the end, or up to the first
incomplete one when the writer died (``finalized`` False, ``truncated`` True when a partial record
follows the last complete one). Message counts come from the Message Index records after each chunk
(the chunk is walked record by record when it has none); /teleop/tick is decoded in bulk with our
fixed layout (teleop.record.cdr.TickCodec) when its schema is ours, else with mcap-ros2-support.

Keys of the dict: path, finalized, truncated, profile, library, start_ns, end_ns, duration_s, messages,
chunks, channels {topic: {schema, messages}}, ticks, first_tick, last_tick, ticks_missing (gaps in the
executed-tick index), deadlines_missed (from deadline_index), lateness_us and compute_us
({mean, p50, p99, p99.9, max}), error_pos_m and error_rot_rad (same, over ticks with a goal),
status_counts and ctl_mode_counts ({name: count}), has_target_ticks, method, rate_hz, drops and
rows_lost (from the "recorder" metadata written at close; None when the file was not finalized),
recorder, teleop (the "teleop" metadata, JSON values decoded), fingerprint, repair (the "repair" metadata
of a file `--repair` finalized, else None).

``repair(path)`` (``teleop info --repair``): a cut log is finalized (teleop.record.mcap_repair: every whole chunk
kept, a summary added, the cut file kept as run.mcap.cut) and RUN/metadata.yaml is (re)written from the
repaired file's summary (teleop.record.bag_metadata), so ROS 2 tools open the folder as a bag; a finalized log
only gets its metadata.yaml (a log recorded before teleop wrote one, say). Returns mcap_repair.repair's report
with ``metadata_yaml`` (its path).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from teleop.record import cdr
from teleop.record.mcap_format import (MSG_HEADER, OP_CHANNEL, OP_MESSAGE, OP_METADATA, OP_SCHEMA, TICK_TOPIC, crc32,
                                       json_values, parse_channel, parse_chunk, parse_header, parse_metadata,
                                       parse_schema, parse_str)
from teleop.record.mcap_reader import RecordVisitor, decompress_chunk, read_records


def _stats(x: np.ndarray, scale: float = 1.0) -> dict | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    p = np.percentile(x, [50, 99, 99.9]) * scale
    return {"mean": float(x.mean() * scale), "p50": float(p[0]), "p99": float(p[1]), "p99.9": float(p[2]),
            "max": float(x.max() * scale)}


class _Scan(RecordVisitor):
    def __init__(self):
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, int, str]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.counts: dict[int, int] = {}
        self.t_start: int | None = None
        self.t_end: int | None = None
        self.tick_payloads: list[np.ndarray] = []   # fixed-width blocks (k, L)
        self.tick_list: list[bytes] = []            # variable payloads (fallback)
        self.chunks = 0
        self.bad_chunks = 0
        self.header = ("", "")
        self.finalized = False
        self.truncated = False

    def tick_cid(self) -> int | None:
        for cid, (topic, _, _) in self.channels.items():
            if topic == TICK_TOPIC:
                return cid
        return None

    def see_time(self, lo: int, hi: int) -> None:
        self.t_start = lo if self.t_start is None else min(self.t_start, lo)
        self.t_end = hi if self.t_end is None else max(self.t_end, hi)

    # read_records' hooks (teleop.record.mcap_reader.RecordVisitor)
    def _header(self, body) -> None:
        self.header = parse_header(body)

    def _last_chunk(self, body, indexes) -> None:
        # its message indexes may be cut short when the file is: walk the chunk instead
        self._chunk(body, [] if self.truncated else indexes)

    # records inside a chunk, or in the data section
    def _record(self, op: int, body: memoryview) -> None:
        if op == OP_SCHEMA:
            sid, name, enc, data = parse_schema(body)
            self.schemas[sid] = (name, enc, data)
        elif op == OP_CHANNEL:
            cid, sid, topic, p = parse_channel(body)
            enc, _ = parse_str(body, p)
            self.channels[cid] = (topic, sid, enc)
        elif op == OP_MESSAGE:
            cid, _seq, log, _pub = struct.unpack_from("<HIQQ", body, 0)
            self.counts[cid] = self.counts.get(cid, 0) + 1
            self.see_time(log, log)
            if cid == self.tick_cid():
                self.tick_list.append(bytes(body[MSG_HEADER - 9:]))
        elif op == OP_METADATA:
            name, d = parse_metadata(body)
            self.metadata[name] = d

    def _chunk(self, body: memoryview, indexes: list[tuple[int, np.ndarray]] | None) -> None:
        _, _, usize, crc, compression, raw = parse_chunk(body)
        data = decompress_chunk(compression, bytes(raw), usize)
        if len(data) != usize or (crc and crc32(data) != crc):
            self.bad_chunks += 1
            return
        self.chunks += 1
        if not indexes:  # walk it
            mv, pos = memoryview(data), 0
            while pos + 9 <= len(mv):
                op, ln = struct.unpack_from("<BQ", mv, pos)
                self._record(op, mv[pos + 9:pos + 9 + ln])
                pos += 9 + ln
            return
        arr = np.frombuffer(data, np.uint8)
        tick_cid = self.tick_cid()
        for cid, entries in indexes:
            if not len(entries):
                continue
            self.counts[cid] = self.counts.get(cid, 0) + len(entries)
            self.see_time(int(entries[:, 0].min()), int(entries[:, 0].max()))
            if cid == tick_cid:
                offs = entries[:, 1].astype(np.int64)
                lens = arr[offs[:, None] + 1 + np.arange(8)].copy().view("<u8")[:, 0].astype(np.int64) - (MSG_HEADER - 9)
                if np.all(lens == lens[0]):
                    self.tick_payloads.append(arr[offs[:, None] + MSG_HEADER + np.arange(lens[0])])
                else:
                    self.tick_list.extend(data[o + MSG_HEADER:o + MSG_HEADER + L] for o, L in zip(offs, lens))


def _scan(path: Path) -> _Scan:
    sc = _Scan()
    read_records(path, sc, error=ValueError)
    return sc


def _decode_ticks(sc: _Scan) -> np.ndarray | None:
    """The /teleop/tick messages as records of TickCodec's dtype (our layout), or None."""
    cid = sc.tick_cid()
    if cid is None:
        return None
    sname, enc, data = sc.schemas.get(sc.channels[cid][1], ("", "", b""))
    blocks = [p.reshape(len(p), -1) for p in sc.tick_payloads]
    blocks += [np.frombuffer(b, np.uint8)[None] for b in sc.tick_list]
    if not blocks:
        return None
    ours = sname == "teleop_msgs/msg/Tick" and data.decode("utf-8", "replace") == cdr.schema_text(sname)
    if ours:
        first = blocks[0][0]
        (flen,) = struct.unpack_from("<I", first.tobytes(), 12)
        frame_id = first[16:16 + flen - 1].tobytes().decode("utf-8", "replace")
        codec = cdr.TickCodec(frame_id)
        if all(b.shape[1] == codec.width for b in blocks):
            return codec.decode(np.ascontiguousarray(np.concatenate(blocks)).tobytes())
    # not our layout: mcap-ros2-support's decoder, one message at a time
    from mcap_ros2._dynamic import generate_dynamic
    dec = generate_dynamic(sname, data.decode())[sname]
    codec = cdr.TickCodec("")
    fields = [n for n in codec.dtype.names if n not in ("sec", "nanosec", "goal_p", "goal_q")]
    out = np.zeros(sum(len(b) for b in blocks), [(n, codec.dtype[n]) for n in fields])
    i = 0
    for b in blocks:
        for row in b:
            m = dec(row.tobytes())
            for n in fields:
                out[n][i] = getattr(m, n, 0)
            i += 1
    return out


def _log_path(path) -> Path:
    path = Path(path)
    return path / "run.mcap" if path.is_dir() else path


def repair(path) -> dict:
    """Finalize a cut log and (re)write its folder's metadata.yaml (see the module doc)."""
    from teleop.record.bag_metadata import write_from_mcap
    from teleop.record.mcap_repair import repair as repair_mcap

    path = _log_path(path)
    report = repair_mcap(path)
    custom = {"writer": "teleop info --repair"}
    if report["repaired"]:
        custom["recovered_from"] = Path(report["cut"]).name
    report["metadata_yaml"] = str(write_from_mcap(path, custom))
    return report


def format_repair(r: dict) -> str:
    """One line of what repair(path) did."""
    if not r["repaired"]:
        return f"{r['path']}: finalized, nothing to repair; wrote {r['metadata_yaml']}"
    return (f"{r['path']}: repaired: {r['chunks']} whole chunks, {r['messages']} messages kept"
            + (f", {r['bad_chunks']} corrupt chunks left out" if r["bad_chunks"] else "")
            + f" ({r['bytes_before']} -> {r['bytes_after']} bytes; the cut file kept as {r['cut']}); "
            f"wrote {r['metadata_yaml']}")


def info(path) -> dict:
    """Summary of a teleop MCAP log (a file, or a run folder holding run.mcap); see the module doc."""
    path = _log_path(path)
    sc = _scan(path)
    teleop = json_values(sc.metadata.get("teleop", {}))
    recorder = json_values(sc.metadata["recorder"]) if "recorder" in sc.metadata else None
    fingerprint = json_values(sc.metadata.get("fingerprint", {}))
    channels = {}
    for cid in sorted(sc.channels):
        topic, sid, _ = sc.channels[cid]
        channels[topic] = {"schema": sc.schemas.get(sid, ("",))[0], "messages": sc.counts.get(cid, 0)}
    d = {
        "path": str(path), "finalized": sc.finalized, "truncated": sc.truncated,
        "profile": sc.header[0], "library": sc.header[1],
        "start_ns": sc.t_start, "end_ns": sc.t_end,
        "duration_s": (sc.t_end - sc.t_start) / 1e9 if sc.t_start is not None else 0.0,
        "messages": int(sum(sc.counts.values())), "chunks": sc.chunks, "bad_chunks": sc.bad_chunks,
        "channels": channels,
        "method": teleop.get("method"), "rate_hz": teleop.get("rate_hz"),
        "drops": recorder.get("drops") if recorder else None,
        "rows_lost": recorder.get("rows_lost") if recorder else None,
        "recorder": recorder, "teleop": teleop, "fingerprint": fingerprint,
        "repair": json_values(sc.metadata["repair"]) if "repair" in sc.metadata else None,
    }
    ticks = _decode_ticks(sc)
    status_names = {int(k): v for k, v in (teleop.get("status_codes") or {}).items()}
    ctl_names = dict(enumerate(teleop.get("ctl_modes") or ()))
    if ticks is None or not len(ticks):
        d.update(ticks=0, first_tick=None, last_tick=None, ticks_missing=0, deadlines_missed=0,
                 lateness_us=None, compute_us=None, error_pos_m=None, error_rot_rad=None,
                 status_counts={}, ctl_mode_counts={}, has_target_ticks=0)
        return d
    tk = ticks["tick"].astype(np.int64)
    di = ticks["deadline_index"].astype(np.int64)
    goal = ticks["err_pos_m"] if "goal_p" not in ticks.dtype.names else \
        np.where(np.isfinite(ticks["goal_p"][:, 0]), ticks["err_pos_m"], np.nan)
    goal_rot = ticks["err_rot_rad"] if "goal_p" not in ticks.dtype.names else \
        np.where(np.isfinite(ticks["goal_p"][:, 0]), ticks["err_rot_rad"], np.nan)

    def counts(values, names):
        u, c = np.unique(values, return_counts=True)
        return {names.get(int(k), str(int(k))): int(n) for k, n in zip(u, c)}

    d.update(
        ticks=int(len(ticks)), first_tick=int(tk.min()), last_tick=int(tk.max()),
        ticks_missing=int(tk.max() - tk.min() + 1 - len(np.unique(tk))),
        deadlines_missed=int((di.max() - di.min() + 1) - (tk.max() - tk.min() + 1)),
        lateness_us=_stats(ticks["lateness_s"], 1e6), compute_us=_stats(ticks["compute_s"], 1e6),
        error_pos_m=_stats(goal), error_rot_rad=_stats(goal_rot),
        status_counts=counts(ticks["status"], status_names),
        ctl_mode_counts=counts(ticks["ctl_mode"], ctl_names),
        has_target_ticks=int(np.count_nonzero(ticks["has_target"])),
    )
    return d


def _fmt_stats(s: dict | None, unit: str, fmt: str = "{:.1f}") -> str:
    if not s:
        return "—"
    return "  ".join(f"{k} {fmt.format(s[k])}" for k in ("mean", "p50", "p99", "p99.9", "max")) + f" {unit}"


def format_info(d: dict) -> str:
    """A human-readable report of info(path)."""
    state = "finalized" if d["finalized"] else ("NOT finalized (truncated)" if d["truncated"] else "NOT finalized")
    if d.get("repair"):
        state += " by teleop info --repair"
    lines = [f"{d['path']}: {state}, {d['chunks']} chunks" + (f", {d['bad_chunks']} corrupt" if d["bad_chunks"] else ""),
             f"duration   {d['duration_s']:.3f} s   ticks {d['ticks']}"
             + (f" ({d['first_tick']}..{d['last_tick']}, {d['ticks_missing']} missing)" if d["ticks"] else "")
             + f"   deadlines missed {d.get('deadlines_missed', 0)}",
             f"method     {d.get('method')}   rate {d.get('rate_hz')} Hz",
             f"drops      {d['drops'] if d['drops'] is not None else 'unknown (no recorder record)'}"
             + (f"   rows lost {d['rows_lost']}" if d.get("rows_lost") else ""),
             f"lateness   {_fmt_stats(d.get('lateness_us'), 'us')}",
             f"compute    {_fmt_stats(d.get('compute_us'), 'us')}",
             f"error pos  {_fmt_stats(d.get('error_pos_m'), 'm', '{:.3g}')}",
             f"error rot  {_fmt_stats(d.get('error_rot_rad'), 'rad', '{:.3g}')}",
             "status     " + (", ".join(f"{k} {v}" for k, v in d.get("status_counts", {}).items()) or "—"),
             "mode       " + (", ".join(f"{k} {v}" for k, v in d.get("ctl_mode_counts", {}).items()) or "—"),
             "", f"{'channel':22s} {'messages':>9s}  schema"]
    for topic, c in d["channels"].items():
        lines.append(f"{topic:22s} {c['messages']:9d}  {c['schema']}")
    fp = d.get("fingerprint") or {}
    if fp:
        pk = fp.get("packages") or {}
        lines += ["", "fingerprint",
                  "  packages " + ", ".join(f"{k} {v}" for k, v in pk.items()),
                  f"  python   {str(fp.get('python', '')).split()[0] if fp.get('python') else '?'}"
                  f"   ik kernel {fp.get('ik_kernel')}   controller arithmetic v{fp.get('arithmetic_version', 1)}",
                  f"  platform {fp.get('platform')}",
                  f"  cpu      {fp.get('cpu_model')} ({fp.get('cpu_count')} cpus)"]
        blas = fp.get("blas") or {}
        if isinstance(blas, dict) and "blas" in blas:
            b = blas["blas"]
            lines.append(f"  blas     {b.get('name')} {b.get('version')}"
                         + (f" ({fp['blas_core']} kernels)" if fp.get("blas_core") else ""))
    return "\n".join(lines)
