"""`teleop bench zenoh`: sender -> applied latency over zenoh on localhost, and the loop's lateness with zenoh on.

Variants, one after the other (each a sender in its own process, as in real use):
- ``transport``: zenoh alone. 2000 target payloads, one every 2 ms, from a sender process to a session in
  this process over tcp/127.0.0.1 (scouting off), received by a blocking FIFO handler: send -> receive. Its
  publisher blocks on congestion instead of dropping (every payload is counted; under load the operator's
  dropping publisher lost up to 5 % here), so its latency is that of delivered-all-the-same transport.
- ``udp``: the live loop (``teleop.runner.run``, the `teleop run` defaults, no run folder) fed over UDP by a
  sender process: the baseline.
- ``zenoh``: the same loop fed over zenoh (ZenohSource) by a sender process (ZenohSender).
- ``zenoh+state``: the same, and the run publishes its state (the recorder's writer process with only the
  state sink: the MCAP and Rerun sinks off, to see zenoh's share alone) to a `teleop watch` process.

The senders send relative-mode targets (a small circle) at `target_rate_hz` (default 97 Hz: not a divisor of
the loop rate, so the arrivals fall at every phase of the tick) with t = time.monotonic() at the send (one
machine, one monotonic clock). For each target a tick returns: send -> receive (the receive stamp: the
kernel's for UDP, the subscriber callback's for zenoh), send -> applied (the poll of the tick that hands it
to the shaping) and receive -> applied; the first 0.5 s after the first tick are left out. The goal (issue
8): send -> applied p99 <= one tick + 200 us; the shaping then adds its stated delay, one input period (the
reference reaches a target one period after it arrived: docs/FORMATS.md), reported beside, not measured.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from teleop.bench.common import loop_path
from teleop.stats import summary

GOAL_EXTRA_US = 200.0     # send -> applied p99 <= 1 tick + this
TRANSPORT_MESSAGES = 2000
TRANSPORT_PERIOD_S = 0.002
WARMUP_S = 0.5
SENDER_LEAD_S = 1.0       # the sender starts this long after it is launched (the loop is up by then)
KEY = "teleop/bench/target"


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(a, scale=1e6) -> dict:
    s = summary(a, scale)
    return {k: s[k] for k in ("n", "p50", "p99", "max", "mean")}


class _Probe:
    """Wraps a source: for each target a poll returns, (poll time, sender time, receive time)."""

    def __init__(self, src):
        self._src = src
        self.samples: list[tuple[float, float, float]] = []

    def poll(self):
        tg = self._src.poll()
        if tg is not None:
            self.samples.append((self._src.last_poll_s, tg.sender_time_s, tg.receive_time_s))
        return tg

    def __getattr__(self, name):
        return getattr(self._src, name)


def _sender_cmd(url: str, rate_hz: float, duration_s: float, connect: str | None = None,
                reliable: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "teleop.bench.zenoh", "send", url, str(rate_hz), str(duration_s),
           "reliable" if reliable else "drop"]
    return cmd + ([connect] if connect else [])


def _send_main(url: str, rate_hz: float, duration_s: float, connect: str | None, reliable: bool = False) -> None:
    """The sender process: after SENDER_LEAD_S, relative targets on a small circle, t = monotonic at the send.
    reliable: zenoh puts block while the link is congested instead of dropping (the transport variant, which
    counts every delivery; the live variants keep the operator's drop)."""
    from teleop.net.sender import make_sender
    from teleop.net.session import Endpoints

    ep = Endpoints.client_side((connect,)) if connect else None
    t_launch = time.monotonic()
    with make_sender(url, endpoints=ep, drop=not reliable) as tx:
        while time.monotonic() < t_launch + SENDER_LEAD_S:
            time.sleep(0.01)
        n = int(duration_s * rate_hz)
        start = time.monotonic()
        for k in range(n):
            due = start + k / rate_hz
            while (rest := due - time.monotonic()) > 0:
                time.sleep(rest)
            a = 2 * math.pi * k / (4.0 * rate_hz)
            tx.send_target(k, time.monotonic(), [0.05 * math.cos(a) - 0.05, 0.05 * math.sin(a), 0.0],
                           [0, 0, 0, 1], mode="relative")


def _transport(say) -> dict:
    """Two zenoh sessions (a sender process, this process) over tcp/127.0.0.1, scouting off."""
    import zenoh

    from teleop.net.session import Endpoints, open_session

    port = _free_tcp_port()
    z = open_session(Endpoints(listen=(f"tcp/127.0.0.1:{port}",)), who="bench zenoh")
    lat: list[float] = []
    try:
        sub = z.declare_subscriber(KEY, zenoh.handlers.FifoChannel(TRANSPORT_MESSAGES + 16))

        def receive() -> None:  # blocking receives (the GIL is released while zenoh waits)
            try:
                for s in sub:
                    lat.append(time.monotonic() - json.loads(s.payload.to_bytes())["t"])
                    if len(lat) >= TRANSPORT_MESSAGES:
                        return
            except Exception:  # the subscriber was undeclared: the channel is closed
                return

        rx = threading.Thread(target=receive, daemon=True)
        rx.start()
        n_s = TRANSPORT_MESSAGES * TRANSPORT_PERIOD_S
        proc = subprocess.Popen(_sender_cmd(f"zenoh:{KEY}", 1.0 / TRANSPORT_PERIOD_S, n_s, f"tcp/127.0.0.1:{port}",
                                            reliable=True))
        proc.wait(timeout=SENDER_LEAD_S + n_s + 60)
        # the samples still queued or in flight: wait while the receiver makes progress (a loaded machine
        # can leave it seconds behind), and undeclare only once it is done or has stalled for 3 s
        seen, stalled = -1, time.monotonic()
        while rx.is_alive() and time.monotonic() - stalled < 3.0:
            rx.join(timeout=0.1)
            if len(lat) != seen:
                seen, stalled = len(lat), time.monotonic()
        sub.undeclare()
        rx.join(timeout=2.0)
    finally:
        z.close()
    lat = list(lat)
    res = {"sent": TRANSPORT_MESSAGES, "received": len(lat), "send_to_receive_us": _pct(lat)}
    say(f"transport: {len(lat)}/{TRANSPORT_MESSAGES} received, p50 {res['send_to_receive_us']['p50']:.0f} us, "
        f"p99 {res['send_to_receive_us']['p99']:.0f} us")
    return res


def _live(variant: str, duration_s: float, rate_hz: float, target_rate_hz: float, method: str, say,
          realtime="auto") -> dict:
    """The live loop fed by a sender process over UDP or zenoh (optionally publishing its state)."""
    from teleop.config import load
    from teleop.runner import Run, run

    sets = {"loop.rate_hz": float(rate_hz), "ik.method": method, "run.duration_s": duration_s + SENDER_LEAD_S + 1.0,
            "loop.realtime": realtime}
    port = _free_tcp_port()
    if variant == "udp":
        sets |= {"source.kind": "udp", "source.url": "udp://127.0.0.1:0"}
    else:
        sets |= {"source.kind": "zenoh", "zenoh.target_key": KEY, "zenoh.listen": f"tcp/127.0.0.1:{port}",
                 "zenoh.state": "on" if variant == "zenoh+state" else "off", "record.mcap": False,
                 "record.rerun": False}
    cfg = load(None, sets)
    built = Run.build(cfg)
    probe = _Probe(built.source)
    built.source = probe
    if variant == "udp":
        url, connect = f"udp://127.0.0.1:{built.source.address[1]}", None
    else:
        url, connect = f"zenoh:{KEY}", f"tcp/127.0.0.1:{port}"
    first = {}
    watcher = None
    load1 = os.getloadavg()[0]
    sender = subprocess.Popen(_sender_cmd(url, target_rate_hz, duration_s, connect))
    tmp = tempfile.TemporaryDirectory(prefix="teleop-bench-zenoh-") if variant == "zenoh+state" else None
    try:
        if tmp is not None:
            watcher = subprocess.Popen([sys.executable, "-m", "teleop.cli", "watch", "zenoh:teleop/bench", "--json",
                                        "--connect", connect, "--duration", str(duration_s + SENDER_LEAD_S + 10),
                                        "--until-final"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        with loop_path("python"):  # the probe's poll is the tick's only on the Python loop (the native loop's
            # feeder polls between ticks; its own receive -> applied is the summary's receive_to_applied_ms)
            summary = run(cfg, out_dir=None if tmp is None else Path(tmp.name) / "run", built=built,
                          on_first_tick=lambda: first.setdefault("t", time.monotonic()), install_signals=False)
    finally:
        sender.wait(timeout=60)
        watched = None
        if watcher is not None:
            out, _ = watcher.communicate(timeout=60)
            try:
                watched = json.loads(out)
            except ValueError:
                watched = None
        if tmp is not None:
            tmp.cleanup()
    t_ok = first.get("t", -math.inf) + WARMUP_S
    s = np.array([x for x in probe.samples if x[1] >= t_ok]).reshape(-1, 3)
    poll, sent, recv = s[:, 0], s[:, 1], s[:, 2]
    period_us = 1e6 / rate_hz
    res = {"variant": variant, "url": url, "targets_sent": int(duration_s * target_rate_hz),
           "targets_returned": int(len(probe.samples)), "targets_measured": int(len(s)),
           "send_to_receive_us": _pct(recv - sent), "send_to_applied_us": _pct(poll - sent),
           "receive_to_applied_us": _pct(poll - recv),
           "loop": {k: summary[k] for k in ("ticks", "deadlines", "missed_deadlines")} | {
               "lateness_us": dict(summary["lateness_us"]), "compute_us": dict(summary["compute_us"])},
           "source": summary["source"], "load1_before": load1,
           "goal_us": period_us + GOAL_EXTRA_US}
    p99 = res["send_to_applied_us"]["p99"]
    res["goal_met"] = p99 is not None and p99 <= res["goal_us"]
    if variant == "zenoh+state":
        rec = summary.get("record") or {}
        arm = (watched or {}).get("arms") or [{}]
        res["state"] = {"rows": rec.get("rows"), "published_every": max(1, round(rate_hz / cfg.zenoh.state_rate_hz)),
                        "watch_received": arm[0].get("messages"), "watch_lost": arm[0].get("lost"),
                        "watch_state_rate_hz": arm[0].get("state_rate_hz")}
    lat = res["loop"]["lateness_us"]
    say(f"{variant}: {len(s)} targets, send->applied p50 {res['send_to_applied_us']['p50']:.0f} us p99 {p99:.0f} us; "
        f"missed {res['loop']['missed_deadlines']}, lateness p99.9 {lat['p99.9']:.0f} us")
    return res


def bench_zenoh(duration_s: float = 60.0, rate_hz: float = 1000.0, target_rate_hz: float = 97.0, method: str = "dls",
                variants=("transport", "udp", "zenoh", "zenoh+state"), progress: bool = True,
                realtime="auto") -> dict:
    """Run the variants (module docstring); a JSON-able dict. realtime: loop.realtime of the live runs.
    The live runs tick on the Python loop (TELEOP_LOOP_PYTHON=1): its source poll is the tick, so the probe's
    poll time is when a target is applied (on the native loop a feeder thread polls between ticks).
    """
    from teleop.record.fingerprint import machine_info
    from teleop.errors import InputError

    if not (duration_s > 0 and rate_hz > 0 and target_rate_hz > 0):
        raise InputError("duration, rate and target rate must be > 0")
    def say(msg: str) -> None:
        if progress:
            print(f"bench zenoh: {msg}", file=sys.stderr, flush=True)

    out = {"benchmark": "zenoh", "rate_hz": float(rate_hz), "target_rate_hz": float(target_rate_hz),
           "duration_s": float(duration_s), "method": method, "warmup_s": WARMUP_S,
           "interpolation_delay_ms": 1e3 / target_rate_hz, "machine": machine_info(), "variants": {}}
    out["machine"]["versions"]["eclipse-zenoh"] = _zenoh_version()
    for v in variants:
        say(f"{v} ...")
        out["variants"][v] = _transport(say) if v == "transport" else _live(v, duration_s, rate_hz, target_rate_hz,
                                                                                method, say, realtime)
    return out


def _zenoh_version() -> str | None:
    try:
        return importlib.metadata.version("eclipse-zenoh")
    except importlib.metadata.PackageNotFoundError:
        return None


def format_zenoh_table(d: dict) -> str:
    m, v = d["machine"], d["machine"]["versions"]

    def f(x, fmt="{:.0f}"):
        return "-" if x is None else fmt.format(x)

    lines = [
        f"Zenoh benchmark: loop {d['rate_hz']:g} Hz, method {d['method']}, targets {d['target_rate_hz']:g} Hz "
        f"(relative circle) from a sender process, {d['duration_s']:g} s per live variant; goal: send -> applied "
        f"p99 <= 1 tick + {GOAL_EXTRA_US:.0f} us, then the shaping's stated delay of one input period "
        f"({d['interpolation_delay_ms']:.1f} ms)",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}, eclipse-zenoh {v.get('eclipse-zenoh')}",
        "",
    ]
    t = d["variants"].get("transport")
    if t:
        x = t["send_to_receive_us"]
        lines.append(f"transport (two zenoh sessions, tcp/127.0.0.1, scouting off, blocking receiver): "
                     f"{t['received']}/{t['sent']} delivered, send -> receive p50 {f(x['p50'])} us, "
                     f"p99 {f(x['p99'])} us, max {f(x['max'])} us")
        lines.append("")
    lines.append(f"{'variant':<12} {'targets':>8} {'send->recv p50':>14} {'p99':>6} {'send->applied p50':>17} "
                 f"{'p99':>6} {'max':>6} {'recv->applied p99':>17}  {'ticks':>6} {'missed':>6} {'late p99':>8} "
                 f"{'p99.9':>6} {'max':>6} {'load1':>5}  goal")
    for name, r in d["variants"].items():
        if name == "transport":
            continue
        a, b, c, lp = r["send_to_receive_us"], r["send_to_applied_us"], r["receive_to_applied_us"], r["loop"]
        late = lp["lateness_us"]
        lines.append(f"{name:<12} {r['targets_measured']:>8} {f(a['p50']):>14} {f(a['p99']):>6} {f(b['p50']):>17} "
                     f"{f(b['p99']):>6} {f(b['max']):>6} {f(c['p99']):>17}  {lp['ticks']:>6} "
                     f"{lp['missed_deadlines']:>6} {f(late['p99']):>8} {f(late['p99.9']):>6} {f(late['max']):>6} "
                     f"{r['load1_before']:>5.2f}  {'met' if r['goal_met'] else 'MISSED'} (<= {r['goal_us']:.0f} us)")
    st = (d["variants"].get("zenoh+state") or {}).get("state")
    if st:
        lines.append(f"zenoh+state: {st['rows']} rows, a state every {st['published_every']} ticks; teleop watch "
                     f"received {st['watch_received']} ({st['watch_lost']} lost), "
                     f"{f(st['watch_state_rate_hz'], '{:.1f}')} Hz")
    lines.append("us; send->recv: sender's monotonic t to the receive stamp (UDP: kernel; zenoh: subscriber callback); "
                 "applied: the poll of the tick that hands the target to the shaping; late: the loop's wake lateness")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) >= 6 and sys.argv[1] == "send" and sys.argv[5] in ("reliable", "drop"):
        _send_main(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]), sys.argv[6] if len(sys.argv) > 6 else None,
                   reliable=sys.argv[5] == "reliable")
    else:
        sys.exit("usage: python -m teleop.bench.zenoh send URL RATE_HZ DURATION_S reliable|drop [CONNECT]")
