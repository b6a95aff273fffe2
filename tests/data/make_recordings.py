"""How the recordings in tests/data were made (run from the repo root with the project's venv):

    .venv/bin/python tests/data/make_recordings.py            # all of them, replacing the old ones
    .venv/bin/python tests/data/make_recordings.py jumps      # one

Each is a `teleop run` of a reference scenario (configs/scenarios/NAME.toml) for DURATION_S, MCAP only:
    teleop run --config configs/scenarios/NAME.toml --duration 0.6 --out tests/data/NAME --set record.rerun=false
lossy_30hz listens on UDP (a free port instead of the scenario's, via --set source.url=...) and is fed, from the
first tick on, by teleop.net.sender.stream_trajectory in this process: the scenario's documented stream (a 0.05 m
circle, period 4 s, relative mode, 30 Hz, 20 % loss, +-3 ms jitter, seed 1), as `teleop stream` sends it.
0.6 s at 1 kHz is about 270 KB of MCAP. tests/unit/test_scenarios.py replays every folder here bit for bit.
They run on the compiled kernel (ik.kernel = "auto", the default; the fingerprint says ik_kernel "compiled"): its
tick uses no BLAS, so the replay's bits do not depend on the kernels OpenBLAS picks for the CPU (checked: the same
bits with OPENBLAS_CORETYPE=Haswell, SkylakeX, Sandybridge and Prescott). Re-make them after any change that
bumps teleop.control.safety.ARITHMETIC_VERSION (made last with version 3).
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).resolve().parent
TELEOP = [sys.executable, "-m", "teleop.cli"]
DURATION_S = 0.6
NAMES = ("slow_circle", "jumps", "lossy_30hz")
LOSSY_STREAM = dict(rate_hz=30.0, jitter_s=0.003, loss=0.2, seed=1, mode="relative")  # + circle 0.05 m, 4 s


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def record(name: str, out: Path, duration_s: float = DURATION_S, extra=()) -> subprocess.CompletedProcess:
    """`teleop run` of scenario NAME into out (replaced); lossy_30hz with its stream. Returns the process."""
    if out.exists():
        shutil.rmtree(out)
    cmd = TELEOP + ["run", "--config", str(ROOT / "configs" / "scenarios" / f"{name}.toml"), "--duration",
                    str(duration_s), "--out", str(out), "--set", "record.rerun=false", *extra]
    if name != "lossy_30hz":
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    from teleop.net.sender import stream_trajectory
    from teleop.sources.scripted import make_trajectory

    url = f"udp://127.0.0.1:{_free_port()}"
    proc = subprocess.Popen(cmd + ["--set", f"source.url={url}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT)
    first = proc.stdout.readline()  # "teleop run: first tick done; ..." (the socket is bound before it)
    if "first tick" not in first:
        proc.kill()
        out_, err = proc.communicate()
        return subprocess.CompletedProcess(cmd, proc.returncode, first + out_, err)
    stats = stream_trajectory(url, make_trajectory("circle", radius=0.05, period_s=4.0), duration_s=duration_s + 0.5,
                              **LOSSY_STREAM)
    out_, err = proc.communicate(timeout=120)
    res = subprocess.CompletedProcess(cmd, proc.returncode, first + out_, err)
    res.stream = stats
    return res


def main(argv) -> int:
    for name in argv or NAMES:
        res = record(name, DATA / name)
        print(f"{name}: exit {res.returncode}\n{res.stdout}{res.stderr}", flush=True)
        if res.returncode:
            return 1
        for junk in ("run.rrd",):
            (DATA / name / junk).unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
