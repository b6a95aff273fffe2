"""`teleop run --serve`: Rerun's web viewer, served by the run, opened in a real headless browser.

A `teleop run --serve` subprocess (the noisy hand-tracking scenario, until SIGINT) serves the web viewer and
its gRPC server on free ports of 127.0.0.1; Debian's chromium (headless, software WebGL) loads the page and is
driven over the DevTools protocol (teleop/bench/browser.py). The test checks that
- both servers listen on 127.0.0.1 only (/proc/net/tcp);
- the page loads and the viewer connects to the live run: its state (WebHandle.viewer_state(), the Viewer
  Control API's GetStateResponse) holds a recording of application "teleop" whose id is the one in the run's
  run.rrd, with a `tick` timeline that grows while we watch (live), and the run's blueprint: the 3-D view
  "robot" and the plots with their entities (/series/error, /series/timing, /series/status, /series/joints/q,
  /series/joints/q_cmd, /events);
- it renders: the 3-D view's part of a screenshot has the robot's pixels (not the background), and they move;
- the served stream carries every 10th tick, the run.rrd every tick;
- SIGINT ends the run cleanly (exit 0, log complete) and the served viewer with it (the ports are closed).
Also: `teleop bench serve` in short, and the flags `--serve` refuses before starting anything (exit 2).
The entity tree the viewer shows is drawn on its canvas (egui), not in the DOM, and the web viewer exposes no
accessibility tree: what is read is the viewer's own state and the pixels. The screenshot is kept in the test's
tmp folder; TELEOP_UPDATE_SCREENSHOT=1 also writes docs/live_view.png. Skipped only when no chromium is found
(.ci/run installs it). Nothing here asserts timing: the waits are deadlines for things to happen at all.
"""

from __future__ import annotations

import io
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import NO_RT
from helpers import free_tcp_port
from teleop.bench.browser import Browser, find_chromium, rerun_state

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "configs" / "scenarios" / "hand_90hz.toml"
DOCS_SHOT = ROOT / "docs" / "live_view.png"
WINDOW = (1400, 900)
VIEWS = {"/series/error", "/series/timing", "/series/status", "/series/joints/q", "/series/joints/q_cmd", "/events"}
DEADLINE_S = 180.0  # for the page to load and connect on a loaded 2-core machine with software rendering

needs_chromium = pytest.mark.skipif(find_chromium() is None,
                                    reason="no chromium on PATH (.ci/run installs it: apt-get install -y chromium)")



def _listeners(port: int) -> set[str]:
    """The local addresses listening on TCP `port` (IPv4 and IPv6), from /proc/net/tcp{,6}."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:  # 0A = LISTEN
                if len(addr) == 8:
                    out.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    raw = b"".join(bytes.fromhex(addr[i:i + 8])[::-1] for i in range(0, 32, 8))
                    out.add(socket.inet_ntop(socket.AF_INET6, raw))
    return out


def _state(browser: Browser) -> dict | None:
    return rerun_state(browser)


def _wait(what: str, fn, deadline: float, browser: Browser | None = None):
    while True:
        value = fn()
        if value:
            return value
        if time.monotonic() > deadline:
            text = ""
            if browser is not None:
                text = browser.evaluate("document.body ? document.body.innerText.slice(0, 500) : ''")
            pytest.fail(f"{what}: not within {DEADLINE_S:g} s (page text: {text!r})")
        time.sleep(0.5)


def _image(png: bytes) -> np.ndarray:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")
    return (img[..., :3] * 255).round().astype(np.int16)


def _view3d(img: np.ndarray) -> np.ndarray:
    """The 3-D view's area of a full-window screenshot: the blueprint puts it left of the plots (3:2), between
    the left panel and the selection panel, under the top bar and above the time panel."""
    h, w = img.shape[:2]
    return img[int(0.12 * h):int(0.62 * h), int(0.17 * w):int(0.50 * w)]


def _robot_pixels(view: np.ndarray) -> np.ndarray:
    """Mask of the pixels that are not background: far from the view's most common colour."""
    flat = view.reshape(-1, 3)
    colors, counts = np.unique(flat // 8, axis=0, return_counts=True)
    background = colors[np.argmax(counts)] * 8 + 4
    return np.abs(view - background).sum(axis=-1) > 60


@needs_chromium
def test_served_web_viewer_shows_the_live_run(tmp_path):
    web, grpc = free_tcp_port(), free_tcp_port()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "teleop.cli", "run", "--config", str(SCENARIO), "--duration", "0", "--out", str(out),
           "--serve", "--serve-port", str(web), "--serve-grpc-port", str(grpc), "--set", "record.mcap=false", *NO_RT]
    run = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in run.stdout], daemon=True).start()
    deadline = time.monotonic() + DEADLINE_S
    try:
        url = None
        while True:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                line = ""
            if "live view at " in line:
                url = line.split("live view at ", 1)[1].split()[0]
            if "first tick done" in line:
                break
            if run.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"teleop run --serve did not start: exit {run.poll()}\n{run.stderr.read()}")
        assert url == f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
        _wait("the served viewer's ports", lambda: _listeners(web) and _listeners(grpc), deadline)
        assert _listeners(web) == {"127.0.0.1"} and _listeners(grpc) == {"127.0.0.1"}

        with Browser(tmp_path / "chromium", *WINDOW) as browser:
            browser.navigate(url)
            st = _wait("the viewer connected to the run (a 'teleop' recording with ticks)", lambda: (
                s := _state(browser)) and any(r.startswith("Recording:teleop:") and s["ticks"].get(r, (0, 0))[1] > 0
                                               for r in s["recordings"]) and s, deadline, browser)
            store = next(r for r in st["recordings"] if r.startswith("Recording:teleop:"))
            first = st["ticks"][store][1]
            st = _wait("the viewer's tick timeline growing (live)", lambda: (s := _state(browser)) and
                       s["ticks"].get(store, (0, 0))[1] > first and s, deadline, browser)
            assert st["ticks"][store][1] % 10 == 0  # the served stream carries every 10th tick
            classes = {c for c, _, _ in st["views"]}
            origins = {o for _, _, o in st["views"]}
            assert "3D" in classes and "TimeSeries" in classes and "TextLog" in classes, st["views"]
            assert ("3D", "robot", "/") in st["views"] and VIEWS <= origins, st["views"]

            def rendered():
                shot = browser.screenshot()
                view = _view3d(_image(shot))
                mask = _robot_pixels(view)
                return (shot, view, mask) if mask.mean() > 0.02 else None

            shot, view, mask = _wait("the 3-D view rendering the robot", rendered, deadline, browser)
            (tmp_path / "live_view_full.png").write_bytes(shot)
            time.sleep(2.0)
            later = _view3d(_image(browser.screenshot()))
            moved = np.abs(later - view).sum(axis=-1) > 60
            assert moved.mean() > 0.0005, "the 3-D view did not change while the run went on"
            small = browser.screenshot(scale=0.6)
        (tmp_path / "live_view.png").write_bytes(small)
        if os.environ.get("TELEOP_UPDATE_SCREENSHOT") == "1":
            DOCS_SHOT.write_bytes(small)
        print(f"live view: {100 * mask.mean():.1f} % of the 3-D view is not background; screenshot "
              f"{tmp_path / 'live_view.png'} ({len(small)} bytes)")
    finally:
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
        try:
            code = run.wait(timeout=60)
        except subprocess.TimeoutExpired:
            run.kill()
            code = run.wait()
    err = run.stderr.read()
    assert code == 0, err
    from rerun.chunk import RrdReader

    reader = RrdReader(out / "run.rrd")
    assert [f"Recording:{r.application_id}:{r.recording_id}" for r in reader.recordings()] == [store]
    ticks = json.loads((out / "summary.json").read_text())["ticks"]
    rows = sum(c.num_rows for c in reader.stream() if c.entity_path == "/series/error/position_m" and not c.is_static)
    assert rows == ticks  # the file has every tick; the served stream every 10th (seen above)
    assert not _listeners(web) and not _listeners(grpc), "the served viewer outlived the run"


def test_bench_serve_smoke():
    """`teleop bench serve`, very short: each variant runs the live loop, records, and reports."""
    from teleop.bench.serve import bench_serve, format_serve_table

    d = bench_serve(duration_s=1.0, rounds=1, realtime=False)
    assert set(d["runs"]) == {"record", "serve"} | ({"serve + page"} if d["browser"] else set())
    for runs in d["runs"].values():
        (r,) = runs
        assert r["ticks"] > 0 and r["record_drops"] == 0 and r["record_lost"] == 0
    assert "viewer" not in d["runs"]["serve"][0]
    if d["browser"]:
        assert "viewer" in d["runs"]["serve + page"][0] and "serve + page" in format_serve_table(d)


def test_serve_refuses_bad_flags_before_starting_anything(capsys):
    from teleop.cli import main

    assert main(["run", "--serve", "--viewer", "--duration", "0.1"]) == 2
    assert "choose one" in capsys.readouterr().err
    assert main(["run", "--serve", "--serve-port", "70000", "--duration", "0.1"]) == 2
    port = free_tcp_port()
    assert main(["run", "--serve", "--serve-port", str(port), "--serve-grpc-port", str(port)]) == 2
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main(["run", "--serve", "--serve-port", str(busy.getsockname()[1]), "--duration", "0.1"]) == 2
        assert "cannot listen" in capsys.readouterr().err
