"""ZenohStateSink: the run's state on a zenoh key, published from the recorder's writer process.

    ZenohStateSink(run_dir, meta, connect="unixsock-stream/...", key="teleop/arm/state", every=10)

A sink like McapSink (teleop.record.recorder builds it in the writer process and hands it every batch of
rows), so the tick never publishes anything: the row it puts into the shared-memory ring is all it does.
Every row is looked at; the rows whose executed-tick index is a multiple of `every` are published (at
1 kHz and every=10: 100 Hz, tick-aligned: the published ticks are 0, 10, 20, ... of the MCAP). The
statistics between two published rows (worst status, largest lateness and compute time, ticks) are
carried in the next one, so a supervisor misses nothing that the decimation skipped. close() publishes
the last row once more with "final": true (the run has ended).

The writer's zenoh session is a client of the run's own session (teleop.net.session.ZenohNode), over a
private unix socket: the run's session routes the state to everyone connected to it. Publishing never
blocks (congestion control "drop": a slow network loses states, never holds the writer) and never raises
into the recorder: a failed put is counted in `errors`; only a session that cannot be opened fails the
sink (reported by the recorder like any sink failure).

Payload (state v1, UTF-8 JSON, one object per sample, encoding application/json; docs/FORMATS.md):
    {"v": 1, "format": "teleop-state", "run": RUN_ID, "seq": N, "final": false,
     "tick": k_exec, "deadline_index": k, "stamp_ns": ns since the epoch (the tick's deadline),
     "joints": {"name": [...], "position": [...], "command": [...], "velocity": [...]},
     "ee": {"p": [x, y, z], "q": [x, y, z, w]}, "reference": {"p": ..., "q": ...} | null,
     "error": {"pos_m": ..., "rot_rad": ..., "twist": [vx, vy, vz, wx, wy, wz]},
     "status": {"code": c, "label": "...", "worst_code": c, "worst_label": "...", "mode": "track|hold|halt",
                "ref": "none|interpolated|extrapolated|held"},
     "input": {"session": "...", "seq": n, "engaged": true, "age_s": s} | null,
     "loop": {"rate_hz": f, "lateness_s": s, "compute_s": s, "lateness_max_s": s, "compute_max_s": s,
              "window_ticks": n, "missed_deadlines": n}}
Floats are Python reprs (they read back bit for bit); NaN and infinities are null. "joints" are those of
/joint_states and /joint_command in run.mcap: one value per joint (a continuous joint's angle), same order.
"""

from __future__ import annotations

import json
import math

import numpy as np

from teleop.schema import CTL_MODES, REF_KINDS

FORMAT = "teleop-state"
VERSION = 1


def _status_labels() -> list[str]:
    from teleop.control.controller import Status

    return [s.label for s in sorted(Status)]


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _fl(a) -> list:
    return [x if math.isfinite(x) else None for x in np.asarray(a, float).tolist()]


def decode_state(data: bytes) -> dict:
    """A state v1 payload -> dict; ValueError if it is not one."""
    obj = json.loads(bytes(data).decode("utf-8"))
    if not isinstance(obj, dict) or obj.get("format") != FORMAT or obj.get("v") != VERSION:
        raise ValueError("not a teleop-state v1 payload")
    return obj


class ZenohStateSink:
    """Publish decimated rows as state v1 JSON on `key` (see the module docstring)."""

    def __init__(self, run_dir, meta: dict, connect: str, key: str, every: int = 10, run_id: str | None = None):
        import zenoh

        from teleop.net.session import Endpoints, check_key, zenoh_config

        self.key = check_key(key, "state key")
        self.every = max(1, int(every))
        self.run_id = run_id or str(meta.get("run_id") or getattr(run_dir, "name", "") or "")
        self.rate_hz = float(meta.get("rate_hz") or math.nan)
        self.names = list(meta["joint_names"])
        nq, nv = int(meta["nq"]), int(meta["nv"])
        self._pos_iq = self._cont = None
        if nq != nv:  # continuous joints: one angle per joint, as McapSink's /joint_states
            from teleop.robot import Robot

            m = Robot.from_urdf_string(meta["urdf_text"], meta["ee_frame"], freeze=tuple(meta.get("freeze", ()))).model
            self._pos_iq = np.array([m.joints[j].idx_q for j in range(1, m.njoints)], int)
            self._cont = np.array([k for k, j in enumerate(range(1, m.njoints)) if m.joints[j].nq == 2], int)
        self._labels = _status_labels()
        self.rows = self.published = self.errors = 0
        self._seq = 0
        self._last = None  # the last row seen (for the final state)
        self._input = None  # the last accepted target seen: (session, seq, engaged, recv_s)
        self._worst, self._late_max, self._comp_max, self._window = -1, -math.inf, -math.inf, 0
        self._z = zenoh.open(zenoh_config(Endpoints(connect=(connect,)), mode="client"))
        try:
            self._pub = self._z.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                                  congestion_control=zenoh.CongestionControl.DROP, express=True)
        except BaseException:
            self._z.close()
            raise
        self._closed = False

    def _positions(self, q: np.ndarray) -> np.ndarray:
        if self._pos_iq is None:
            return q
        pos = q[self._pos_iq]
        if len(self._cont):
            iq = self._pos_iq[self._cont]
            pos[self._cont] = np.arctan2(q[iq + 1], q[iq])
        return pos

    def write(self, rows: np.ndarray) -> None:
        n = len(rows)
        if n == 0:
            return
        self.rows += n
        ticks = rows["tick"]
        marks = np.flatnonzero(ticks % self.every == 0)
        start = 0
        for i in (*marks.tolist(), None):
            end = n if i is None else i + 1
            if end > start:
                self._absorb(rows[start:end])
                start = end
            if i is not None:
                self._publish(rows[i], final=False)
        self._last = rows[-1].copy()

    def _absorb(self, w: np.ndarray) -> None:
        """Fold rows into the window statistics (and remember the last accepted target)."""
        self._window += len(w)
        self._worst = max(self._worst, int(w["status"].max()))
        late, comp = w["lateness_s"], w["compute_s"]
        if np.isfinite(late).any():
            self._late_max = max(self._late_max, float(np.nanmax(late)))
        if np.isfinite(comp).any():
            self._comp_max = max(self._comp_max, float(np.nanmax(comp)))
        hit = np.flatnonzero(w["has_target"])
        if len(hit):
            r = w[hit[-1]]
            self._input = (bytes(r["session"]).decode("utf-8", "replace"), int(r["seq"]), bool(r["engaged"]),
                           float(r["recv_s"]))

    def state(self, r, final: bool = False) -> dict:
        """The state v1 object of row r with the current window statistics."""
        q = np.asarray(r["q"], float)
        ref_p = np.asarray(r["ref_p"], float)
        status, worst = int(r["status"]), max(self._worst, int(r["status"]))
        inp = None
        if self._input is not None:
            sid, seq, engaged, recv_s = self._input
            inp = {"session": sid, "seq": seq, "engaged": engaged, "age_s": _f(float(r["deadline_s"]) - recv_s)}
        return {
            "v": VERSION, "format": FORMAT, "run": self.run_id, "seq": self._seq, "final": bool(final),
            "tick": int(r["tick"]), "deadline_index": int(r["deadline_index"]), "stamp_ns": int(r["stamp_ns"]),
            "joints": {"name": self.names, "position": _fl(self._positions(q)),
                       "command": _fl(self._positions(np.asarray(r["q_cmd"], float))), "velocity": _fl(r["v_cmd"])},
            "ee": {"p": _fl(r["ee_p"]), "q": _fl(r["ee_quat"])},
            "reference": {"p": _fl(ref_p), "q": _fl(r["ref_quat"])} if np.isfinite(ref_p).all() else None,
            "error": {"pos_m": _f(r["err_pos_m"]), "rot_rad": _f(r["err_rot_rad"]), "twist": _fl(r["err"])},
            "status": {"code": status, "label": self._label(status), "worst_code": worst,
                       "worst_label": self._label(worst), "mode": CTL_MODES[int(r["ctl_mode"])],
                       "ref": REF_KINDS[int(r["ref_kind"])]},
            "input": inp,
            "loop": {"rate_hz": _f(self.rate_hz), "lateness_s": _f(r["lateness_s"]), "compute_s": _f(r["compute_s"]),
                     "lateness_max_s": _f(self._late_max), "compute_max_s": _f(self._comp_max),
                     "window_ticks": self._window, "missed_deadlines": int(r["deadline_index"]) - int(r["tick"])},
        }

    def _label(self, code: int) -> str:
        return self._labels[code] if 0 <= code < len(self._labels) else str(code)

    def _publish(self, r, final: bool) -> None:
        data = json.dumps(self.state(r, final), separators=(",", ":"), allow_nan=False).encode()
        try:
            self._pub.put(data)
        except Exception:  # never into the recorder: a monitor that cannot publish must not fail the log
            self.errors += 1
        else:
            self.published += 1
        self._seq += 1
        self._worst, self._late_max, self._comp_max, self._window = -1, -math.inf, -math.inf, 0

    def flush(self) -> None:
        pass  # nothing is buffered: every put went out in write()

    def close(self) -> None:
        """Publish the final state (the last row seen, "final": true), then close the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._last is not None:
                self._publish(self._last, final=True)
            self._pub.undeclare()
        finally:
            self._z.close()
