"""A headless Chromium driven over the DevTools protocol (CDP): the live-view test and `teleop bench serve`.

No browser driver and no browser download: Debian's `chromium` (installed by .ci/run when missing), started
with --remote-debugging-port=0; the port it picked is read from DevToolsActivePort in its profile folder; the
`websockets` package (a dev dependency, imported only here) carries the CDP messages. Only what those two need:
navigate, evaluate JavaScript, take a screenshot, and read Rerun's viewer state (``viewer_summary``).
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _group_alive(pgid: int) -> bool:
    """Whether a process of the group still runs (zombies, which write nothing, do not count; Linux /proc)."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _end_group(pgid: int, timeout_s: float = 10.0) -> None:
    """SIGKILL whatever is left of the process group, then wait until none of it runs."""
    import signal

    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        return  # nothing left
    deadline = time.monotonic() + timeout_s
    while _group_alive(pgid) and time.monotonic() < deadline:
        time.sleep(0.02)


class Browser:
    """One headless Chromium with one page (`nice` > 0: started with that niceness). Use as a context manager;
    the process is ended on exit."""

    def __init__(self, profile: Path, width: int = 1400, height: int = 900, timeout_s: float = 60.0,
                 nice: int = 0):
        from websockets.sync.client import connect

        exe = find_chromium()
        if exe is None:
            raise FileNotFoundError("no chromium on PATH")
        profile.mkdir(parents=True, exist_ok=True)
        self.log = open(profile / "chromium.log", "w")
        cmd = [exe, "--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
               "--disable-extensions", "--enable-unsafe-swiftshader", "--remote-debugging-address=127.0.0.1",
               "--remote-debugging-port=0", f"--user-data-dir={profile}", f"--window-size={width},{height}",
               "about:blank"]
        # its own process group: close() ends Chromium's helper processes too (renderer, GPU, crash handler),
        # which otherwise outlive the browser for a moment and keep writing into the profile folder
        self.proc = subprocess.Popen((["nice", "-n", str(nice)] if nice else []) + cmd, stdin=subprocess.DEVNULL,
                                     stdout=self.log, stderr=self.log, start_new_session=True)
        try:
            port = self._port(profile / "DevToolsActivePort", timeout_s)
            page = self._page(port, timeout_s)
            self._conn = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout_s)
            self.ws = self._conn.__enter__()
        except BaseException:
            self.close()
            raise
        self._ids = itertools.count(1)
        self.events: list[dict] = []

    def _port(self, path: Path, timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chromium exited with {self.proc.returncode} (see {self.log.name})")
            try:
                return int(path.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                time.sleep(0.05)
        raise TimeoutError(f"chromium wrote no {path.name} within {timeout_s} s")

    def _page(self, port: int, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    return pages[0]
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("chromium offers no page to attach to")
            time.sleep(0.05)

    def call(self, method: str, **params) -> dict:
        """One CDP command; its result (events that arrive meanwhile are kept in self.events, at most 1000)."""
        i = next(self._ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=120))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if len(self.events) < 1000:
                self.events.append(msg)

    def navigate(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        """The value of a JavaScript expression (JSON-able), or raises with the page's exception text."""
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page exception: {r['exceptionDetails'].get('text')} "
                               f"{r['exceptionDetails'].get('exception', {}).get('description', '')}")
        return r["result"].get("value")

    def screenshot(self, scale: float = 1.0) -> bytes:
        """The page as PNG bytes, scaled by `scale` (< 1: a smaller file)."""
        metrics = self.call("Page.getLayoutMetrics")["cssLayoutViewport"]
        clip = {"x": 0, "y": 0, "width": metrics["clientWidth"], "height": metrics["clientHeight"], "scale": scale}
        return base64.b64decode(self.call("Page.captureScreenshot", format="png", clip=clip)["data"])

    def close(self) -> None:
        conn = getattr(self, "_conn", None)
        if conn is not None:
            try:
                conn.__exit__(None, None, None)
            except Exception:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        _end_group(self.proc.pid)
        self.log.close()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- protobuf, just enough to read viewer_state()
def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return value, i


def pb_fields(b: bytes) -> list[tuple[int, object]]:
    """The (field number, value) pairs of one protobuf message: varints as int, length-delimited as bytes."""
    i, out = 0, []
    while i < len(b):
        key, i = _varint(b, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(b, i)
        elif wire == 1:
            value, i = b[i:i + 8], i + 8
        elif wire == 5:
            value, i = b[i:i + 4], i + 4
        elif wire == 2:
            n, i = _varint(b, i)
            value, i = b[i:i + n], i + n
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {i}")
        out.append((number, value))
    return out


def viewer_summary(state: bytes) -> dict:
    """What Rerun's WebHandle.viewer_state() (the Viewer Control API's GetStateResponse, protobuf) says:
    recordings (store ids, "Recording:<app>:<id>"), the `tick` timeline's (min, max) per recording, and the
    views as (class, name, origin entity). Read by field number, without the schema (rerun-sdk 0.41)."""
    out: dict = {"recordings": [], "ticks": {}, "views": []}
    for number, value in pb_fields(state):
        if number == 3:  # a recording: store id, timelines
            fields = pb_fields(value)
            store = next(v.decode() for n, v in fields if n == 1)
            out["recordings"].append(store)
            for n, v in fields:
                if n != 2:
                    continue
                tl = dict(pb_fields(v))
                name = dict(pb_fields(tl.get(1, b""))).get(1, b"").decode()
                rng = dict(pb_fields(tl.get(3, b"")))
                if name == "tick":
                    out["ticks"][store] = (rng.get(1, 0), rng.get(2, 0))
        elif number == 5:  # a view: id, class, name, origin
            view = dict(pb_fields(value))
            out["views"].append((view.get(2, b"").decode(), view.get(3, b"").decode(), view.get(4, b"").decode()))
    return out


def rerun_state(browser: Browser) -> dict | None:
    """viewer_summary of the Rerun web viewer open in `browser`, or None before the viewer has started."""
    raw = browser.evaluate("window._handle ? Array.from(window._handle.viewer_state()) : null")
    return None if raw is None else viewer_summary(bytes(raw))
