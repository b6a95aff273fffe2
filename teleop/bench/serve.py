"""`teleop bench serve`: the live loop's lateness with the served web viewer attached, and without it.

Three variants of the real live loop (teleop.runner.run, the `teleop run` defaults: scripted figure-8, dls,
recording MCAP + Rerun into a temporary folder), alternated A B C A B C so that a change in the machine's load
hits all alike:
- "record": as `teleop run`;
- "serve": as `teleop run --serve` (the web viewer and its gRPC server on free ports of 127.0.0.1), no page
  open: the robot computer's share when the people watching use their own devices;
- "serve + page": the same with a headless chromium (teleop.bench.browser, niceness 19) opening the page from the
  first tick on, on this machine, so the viewer really pulls the run while the loop is measured. The
  browser's view is reported too: whether it connected, how many ticks it had received by the end (the served
  viewer gets every 10th tick). Skipped without chromium.
Lateness is FixedRateLoop's (wake - deadline, µs); the recording's drops and losses are reported with it.
"""

from __future__ import annotations

import os
import socket
import tempfile
import threading
from pathlib import Path

from teleop.config import load as load_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Viewer(threading.Thread):
    """Opens the served page in a headless chromium and keeps reading the viewer's state until stopped."""

    def __init__(self, url: str, profile: Path):
        super().__init__(daemon=True)
        self.url, self.profile = url, profile
        self.stop_flag = threading.Event()
        self.connected, self.ticks, self.error = False, 0, None
        self.cpus = os.sched_getaffinity(0)  # built before the loop: the CPUs before its thread is pinned

    def run(self) -> None:
        from teleop.bench.browser import Browser, rerun_state

        # started by the loop thread (on_first_tick): SCHED_OTHER (SCHED_RESET_ON_FORK), but pinned to the loop's
        # CPU as it is; chromium, started from here, gets the machine's CPUs back
        os.sched_setaffinity(0, self.cpus)
        try:
            with Browser(self.profile, nice=19) as b:
                b.navigate(self.url)
                while not self.stop_flag.wait(1.0):
                    st = rerun_state(b)
                    if st:
                        teleop = [r for r in st["recordings"] if r.startswith("Recording:teleop:")]
                        if teleop and st["ticks"].get(teleop[0]):
                            self.connected = True
                            self.ticks = max(self.ticks, st["ticks"][teleop[0]][1])
        except Exception as exc:  # reported, never raised: the loop's numbers are the benchmark
            self.error = f"{type(exc).__name__}: {exc}"


def _one(serve: bool, duration_s: float, rate_hz: float, browser: bool, realtime="auto") -> dict:
    from teleop.runner import Run, run

    cfg = load_config(None, {"loop.rate_hz": float(rate_hz), "run.duration_s": float(duration_s),
                             "source.kind": "scripted", "source.trajectory": "figure8", "loop.realtime": realtime})
    with tempfile.TemporaryDirectory(prefix="teleop-bench-serve-") as tmp:
        spec = {"bind": "127.0.0.1", "grpc_port": _free_port(), "web_port": _free_port()} if serve else None
        viewer = None
        if serve and browser:
            from teleop.record.rerun_sink import serve_url

            viewer = _Viewer(serve_url(spec), Path(tmp) / "chromium")
        s = run(cfg, out_dir=Path(tmp) / "run", built=Run.build(cfg), install_signals=False, serve=spec,
                on_first_tick=viewer.start if viewer else None)
        if viewer is not None:
            viewer.stop_flag.set()
            viewer.join(timeout=30)
    rec = s.get("record") or {}
    out = {"ticks": s["ticks"], "deadlines": s["deadlines"], "missed_deadlines": s["missed_deadlines"],
           "lateness_us": dict(s["lateness_us"]), "compute_us": dict(s["compute_us"]), "record_drops": rec.get("drops"),
           "record_lost": rec.get("lost"), "load1_before": None}
    if viewer is not None:
        out["viewer"] = {"connected": viewer.connected, "ticks_received": viewer.ticks, "error": viewer.error}
    return out


def bench_serve(duration_s: float = 20.0, rate_hz: float = 1000.0, rounds: int = 2, say=None,
                realtime="auto") -> dict:
    """The variants (module docstring), `rounds` times alternated; realtime: loop.realtime of every run."""
    from teleop.record.fingerprint import machine_info
    from teleop.bench.browser import find_chromium

    browser = find_chromium() is not None
    variants = {"record": (False, False), "serve": (True, False)} | ({"serve + page": (True, True)} if browser else {})
    runs = {name: [] for name in variants}
    for k in range(rounds):
        for name, (serve, page) in variants.items():
            if say:
                say(f"bench serve: {name}, round {k + 1} of {rounds}, {duration_s:g} s")
            load1 = _load1()
            r = _one(serve, duration_s, rate_hz, page, realtime)
            r["load1_before"] = load1
            runs[name].append(r)
    return {"duration_s": duration_s, "rate_hz": rate_hz, "rounds": rounds, "browser": browser,
            "machine": machine_info(), "runs": runs}


def _load1() -> float | None:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def format_serve_table(d: dict) -> str:
    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    m = d["machine"]
    lines = [f"Served viewer: the live loop at {d['rate_hz']:g} Hz for {d['duration_s']:g} s per run, recording "
             f"MCAP + Rerun, {d['rounds']} rounds alternated; "
             + ("'serve + page': a headless chromium (nice 19) on this machine has the page open" if d["browser"]
                else "no chromium: no run with the page open"),
             f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}", "",
             f"{'variant':<13} {'ticks':>7} {'missed':>7} {'late p50':>9} {'p99':>7} {'p99.9':>8} {'max':>8} "
             f"{'compute p50':>12} {'drops':>6} {'lost':>5} {'load1':>6}  viewer"]
    for name, runs in d["runs"].items():
        for r in runs:
            la = r["lateness_us"]
            v = r.get("viewer")
            vt = "-" if v is None else (f"connected, {v['ticks_received']} ticks received" if v["connected"]
                                        else f"NOT connected{': ' + v['error'] if v['error'] else ''}")
            lines.append(f"{name:<13} {r['ticks']:>7} {r['missed_deadlines']:>7} {f(la['p50']):>9} {f(la['p99']):>7} "
                         f"{f(la['p99.9']):>8} {f(la['max']):>8} {f(r['compute_us']['p50']):>12} "
                         f"{f(r['record_drops'], '{}'):>6} {f(r['record_lost'], '{}'):>5} "
                         f"{f(r['load1_before'], '{:.2f}'):>6}  {vt}")
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    res = bench_serve(duration_s=float(sys.argv[1]) if len(sys.argv) > 1 else 20.0,
                      say=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(format_serve_table(res))
