"""`teleop watch zenoh:PREFIX`: a terminal monitor of remote runs, from the state they publish on PREFIX/state.

    teleop watch zenoh:teleop/arm                          # one arm (the run's default prefix)
    teleop watch zenoh:teleop/* --connect tcp/10.0.0.5:7447  # every arm under teleop/, through a router

One line per arm (per state key): its run, tick, loop rate (ticks over the deadlines' time) and state rate
(messages per second here), control mode, status (and the worst status of every tick since the previous
line, so a decimated-away halt still shows), tracking error, the loop's largest lateness since the previous
line and its missed deadlines, and the operator input's age. An arm whose state stops coming is marked
STALE after `stale_s`; one whose run ended (its final state) ENDED. On a terminal the lines are redrawn in
place; otherwise they are printed every interval.

`watch()` returns a summary per key (messages, undecodable payloads, state messages lost (gaps in their
seq), ticks, statuses seen, the largest error and lateness, rates): the CLI prints it, or with --json one
JSON object. --raw prints every state payload received, one JSON object per line, on stdout (the display
goes to stderr then). Exit code 1 when no state arrived at all.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field

from teleop.errors import TeleopError
from teleop.record.zenoh_sink import decode_state
from teleop.net.session import STATE_SUFFIX, Endpoints, check_key, open_session, parse_zenoh_url

RATE_WINDOW_S = 2.0  # rates are measured over the states received in this last window


@dataclass
class ArmView:
    """What has been seen of one state key."""

    key: str
    messages: int = 0
    bad: int = 0
    lost: int = 0
    first_tick: int | None = None
    last: dict | None = None
    last_recv_s: float = math.nan
    runs: list = field(default_factory=list)
    status_counts: dict = field(default_factory=dict)
    worst_code: int = -1
    worst_label: str = ""
    err_pos_max_m: float = 0.0
    lateness_max_s: float = 0.0
    recent: deque = field(default_factory=deque)  # (recv_s, tick, stamp_ns)
    shown_worst: tuple = (-1, "")  # the worst status and the largest lateness since the display was drawn
    shown_late_s: float = math.nan

    def add(self, recv_s: float, s: dict) -> None:
        prev = self.last
        if prev is not None and prev.get("run") == s.get("run") and isinstance(s.get("seq"), int):
            self.lost += max(0, s["seq"] - prev.get("seq", s["seq"]) - 1)
        if s.get("run") not in self.runs:
            self.runs.append(s.get("run"))
        self.messages += 1
        self.last, self.last_recv_s = s, recv_s
        if self.first_tick is None:
            self.first_tick = s.get("tick")
        st = s.get("status") or {}
        label = st.get("worst_label") or st.get("label")
        self.status_counts[label] = self.status_counts.get(label, 0) + 1
        if isinstance(st.get("worst_code"), int):
            if st["worst_code"] > self.worst_code:
                self.worst_code, self.worst_label = st["worst_code"], label
            if st["worst_code"] > self.shown_worst[0]:
                self.shown_worst = (st["worst_code"], label)
        err = (s.get("error") or {}).get("pos_m")
        if isinstance(err, (int, float)):
            self.err_pos_max_m = max(self.err_pos_max_m, float(err))
        late = (s.get("loop") or {}).get("lateness_max_s")
        if isinstance(late, (int, float)):
            self.lateness_max_s = max(self.lateness_max_s, float(late))
            if not self.shown_late_s >= late:  # (NaN: nothing since the last draw)
                self.shown_late_s = float(late)
        self.recent.append((recv_s, s.get("tick"), s.get("stamp_ns")))
        while self.recent and self.recent[0][0] < recv_s - RATE_WINDOW_S:
            self.recent.popleft()

    def state_rate_hz(self) -> float:
        r = self.recent
        return (len(r) - 1) / (r[-1][0] - r[0][0]) if len(r) >= 2 and r[-1][0] > r[0][0] else math.nan

    def loop_rate_hz(self) -> float:
        r = self.recent
        if len(r) < 2 or not all(isinstance(x, int) for x in (r[0][1], r[-1][1], r[0][2], r[-1][2])):
            return math.nan
        dt = (r[-1][2] - r[0][2]) * 1e-9
        return (r[-1][1] - r[0][1]) / dt if dt > 0 else math.nan

    def line(self, now: float, stale_s: float) -> str:
        s = self.last or {}
        st, lp, err, inp = s.get("status") or {}, s.get("loop") or {}, s.get("error") or {}, s.get("input")
        age = now - self.last_recv_s
        flag = "ENDED " if s.get("final") else f"STALE {age:.1f} s " if age > stale_s else ""
        worst = self.shown_worst[1]
        status = st.get("label", "?") + (f" (worst {worst})" if worst and worst != st.get("label") else "")
        text = (f"{flag}{self.key}  run {s.get('run', '?')}  tick {s.get('tick', '?')}  "
                f"loop {_g(self.loop_rate_hz())} Hz  state {_g(self.state_rate_hz())} Hz  "
                f"{st.get('mode', '?')}  {status}  err {_g(_scale(err.get('pos_m'), 1e3))} mm "
                f"{_g(_scale(err.get('rot_rad'), 1e3))} mrad  late max {_g(_scale(self.shown_late_s, 1e6))} us"
                f"  missed {lp.get('missed_deadlines', '?')}")
        if inp:
            text += f"  input seq {inp.get('seq')} age {_g(_scale(inp.get('age_s'), 1e3))} ms"
        else:
            text += "  no input yet"
        if self.lost or self.bad:
            text += f"  (states lost {self.lost}, undecodable {self.bad})"
        return text

    def summary(self) -> dict:
        s = self.last or {}
        return {"key": self.key, "messages": self.messages, "undecodable": self.bad, "lost": self.lost,
                "runs": self.runs, "first_tick": self.first_tick, "last_tick": s.get("tick"),
                "final": bool(s.get("final")), "status": (s.get("status") or {}).get("label"),
                "worst_status": self.worst_label or None, "status_counts": self.status_counts,
                "err_pos_max_m": self.err_pos_max_m, "lateness_max_s": self.lateness_max_s,
                "missed_deadlines": (s.get("loop") or {}).get("missed_deadlines"),
                "state_rate_hz": _none(self.state_rate_hz()), "loop_rate_hz": _none(self.loop_rate_hz())}


def _scale(x, k):
    return x * k if isinstance(x, (int, float)) else math.nan


def _g(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def _none(x: float):
    return x if math.isfinite(x) else None


def watch(url: str, endpoints: Endpoints | None = None, duration_s: float | None = None, raw=None, out=None,
          interval_s: float = 0.5, stale_s: float = 1.0, until_final: bool = False) -> dict:
    """Watch zenoh:PREFIX (PREFIX may hold wildcards: one line per matching arm) until duration_s (None: until
    Ctrl-C / SIGTERM) or, with until_final, until every arm seen has ended. raw: a text stream for every
    payload (one JSON line each); out: the display (default stderr with raw, else stdout). Returns the summary."""
    import zenoh

    prefix = check_key(parse_zenoh_url(url), "watch prefix", wildcards=True)
    key = prefix + STATE_SUFFIX
    endpoints = endpoints if endpoints is not None else Endpoints.client_side()
    out = out if out is not None else (sys.stderr if raw is not None else sys.stdout)
    tty = hasattr(out, "isatty") and out.isatty()
    inbox: deque = deque(maxlen=100_000)
    views: dict[str, ArmView] = {}
    stop = {"why": None}

    def on_sample(sample) -> None:  # zenoh's thread: stamp and queue
        inbox.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def on_term(signum, frame):
        stop["why"] = signal.Signals(signum).name

    z = open_session(endpoints, who="teleop watch")
    old = signal.signal(signal.SIGTERM, on_term) if _main_thread() else None
    shown = 0
    t0 = time.monotonic()
    next_draw = t0
    try:
        try:
            sub = z.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=True))
        except zenoh.ZError as exc:
            raise TeleopError(f"teleop watch: cannot subscribe to {key!r}: {exc}") from None
        print(f"teleop watch: {key} ({endpoints.describe()})", file=out, flush=True)
        try:
            while stop["why"] is None:
                now = time.monotonic()
                while inbox:
                    recv_s, k, data = inbox.popleft()
                    v = views.get(k) or views.setdefault(k, ArmView(k))
                    try:
                        s = decode_state(data)
                    except (ValueError, UnicodeDecodeError):
                        v.bad += 1
                        continue
                    v.add(recv_s, s)
                    if raw is not None:
                        raw.write(data.decode("utf-8") + "\n")
                if raw is not None:
                    raw.flush()
                if now >= next_draw:
                    shown = _draw(out, tty, views, now, stale_s, shown, t0)
                    next_draw = now + interval_s
                if duration_s is not None and now - t0 >= duration_s:
                    stop["why"] = "duration"
                elif until_final and views and all((v.last or {}).get("final") for v in views.values()):
                    stop["why"] = "final"
                else:
                    time.sleep(0.02)
        except KeyboardInterrupt:
            stop["why"] = "SIGINT"
        finally:
            sub.undeclare()
    finally:
        z.close()
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    _draw(out, tty, views, time.monotonic(), stale_s, shown, t0)
    return {"key": key, "endpoints": endpoints.describe(), "stopped_by": stop["why"],
            "duration_s": time.monotonic() - t0, "arms": [v.summary() for v in views.values()]}


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _draw(out, tty: bool, views: dict, now: float, stale_s: float, shown: int, t0: float) -> int:
    lines = [v.line(now, stale_s) for v in views.values()] or [f"waiting for state ... {now - t0:.0f} s"]
    for v in views.values():  # "worst" and "late max" cover what arrived between two draws
        if v.messages:
            v.shown_worst, v.shown_late_s = (-1, ""), math.nan
    if tty:
        up = f"\x1b[{shown}A" if shown else ""
        out.write(up + "".join(f"\r\x1b[2K{ln}\n" for ln in lines))
    else:
        out.write("".join(f"{ln}\n" for ln in lines))
    out.flush()
    return len(lines)


def format_watch(d: dict) -> str:
    """The summary as text: one paragraph per arm."""
    if not d["arms"]:
        return f"teleop watch: no state received on {d['key']} in {d['duration_s']:.1f} s"
    lines = [f"teleop watch: {d['key']} for {d['duration_s']:.1f} s (stopped by {d['stopped_by']})"]
    for a in d["arms"]:
        counts = ", ".join(f"{k} {v}" for k, v in a["status_counts"].items())
        lines.append(f"{a['key']}: {a['messages']} states ({a['lost']} lost, {a['undecodable']} undecodable), ticks "
                     f"{a['first_tick']}..{a['last_tick']}, {'ended' if a['final'] else 'running'}; runs "
                     f"{', '.join(map(str, a['runs']))}")
        lines.append(f"  status now {a['status']}, worst {a['worst_status']}; states by worst status: {counts}")
        lines.append(f"  error max {_g(a['err_pos_max_m'] * 1e3)} mm, lateness max {_g(a['lateness_max_s'] * 1e6)} us, "
                     f"missed deadlines {a['missed_deadlines']}; state {_g(a['state_rate_hz'])} Hz, loop "
                     f"{_g(a['loop_rate_hz'])} Hz")
    return "\n".join(lines)


def check_url(url: str) -> str:
    """The CLI's check of a watch target (TeleopError with the expected form)."""
    if not url.startswith("zenoh:"):
        raise TeleopError(f"teleop watch: expected zenoh:KEY_PREFIX, got {url!r}")
    return url
