"""The real-time loop thread (loop.realtime = "auto" | true | false): SCHED_FIFO, mlockall, pinning, fallback.

Every call is the real one. Where this process may have SCHED_FIFO and locked memory (root, CAP_SYS_NICE /
CAP_IPC_LOCK, or limits.conf's rtprio / memlock: what CI has), the tests assert that "auto" obtains them;
elsewhere that it reports why not. The refusal is real too: a child process lowers RLIMIT_RTPRIO and
RLIMIT_MEMLOCK to 0 and, as root, drops CAP_SYS_NICE and CAP_IPC_LOCK from its capability bounding set
before it executes `teleop run` (tests never mock those calls). Counts and states only, never timing.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import threading

import pytest

from helpers import TELEOP
from teleop.cli import main
from teleop.config import load
from teleop.control.loop import FixedRateLoop, policy_name
from teleop.errors import InputError

CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23
PRIORITY = 50  # loop.priority's default

# executes sys.argv[1:] (a Python command line) without the privileges of real-time scheduling and memory locking
UNPRIVILEGED = r"""
import ctypes, os, resource, sys
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
if os.geteuid() == 0:  # root's capabilities bypass those limits: none of these two after the exec
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (14, 23):  # CAP_IPC_LOCK, CAP_SYS_NICE
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")
os.execv(sys.executable, [sys.executable, *sys.argv[1:]])
"""


def _status(pid="self") -> dict:
    with open(f"/proc/{pid}/status") as fh:
        return dict(line.rstrip("\n").split(":\t", 1) for line in fh if ":\t" in line)


def _kb(field: str, pid="self") -> int:
    return int(_status(pid)[field].split()[0])


def _capable(cap: int) -> bool:
    return bool(int(_status()["CapEff"], 16) >> cap & 1)


def fifo_granted(priority: int = PRIORITY) -> bool:
    """Whether this process may make a thread SCHED_FIFO at `priority` (CAP_SYS_NICE or RLIMIT_RTPRIO)."""
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    return _capable(CAP_SYS_NICE) or soft == resource.RLIM_INFINITY or soft >= priority


def mlock_granted() -> bool:
    """Whether mlockall(MCL_CURRENT) may lock this process (CAP_IPC_LOCK or RLIMIT_MEMLOCK above its size)."""
    soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    return _capable(CAP_IPC_LOCK) or soft == resource.RLIM_INFINITY or soft >= 2 * 1024 * _kb("VmSize")


def _policy(tid: int) -> str:
    return policy_name(os.sched_getscheduler(tid))


def _threads(pid: int) -> dict[int, tuple[str, set[int]]]:
    """{tid: (policy name, affinity)} of the threads of process pid (those that still exist)."""
    out = {}
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            out[tid] = (_policy(tid), os.sched_getaffinity(tid))
        except ProcessLookupError:  # the thread ended meanwhile
            pass
    return out


def _thread_named(pid: int, name: str) -> int | None:
    """The id of process pid's thread called `name` (/proc/PID/task/TID/comm), or None."""
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as fh:
                if fh.read().strip() == name:
                    return tid
        except OSError:
            pass
    return None


def _children(pid: int) -> list[int]:
    """Every descendant process of pid, from /proc/*/stat."""
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    parent[int(name)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        found += kids
        todo += kids
    return found


def _cmdline(pid: int) -> str:
    with open(f"/proc/{pid}/cmdline", "rb") as fh:
        return fh.read().replace(b"\0", b" ").decode()


def _wait_line(stream, word: str) -> list[str]:
    seen = []
    while True:
        line = stream.readline()
        seen.append(line)
        if word in line or not line:
            break
    assert word in seen[-1], "".join(seen)
    return seen


# ---------------------------------------------------------------------------------------------- in process
def test_auto_obtains_fifo_pinning_and_memory_lock_then_restores(tmp_path):
    """In this process (pytest's main thread): FIFO, pinned to the last CPU and memory locked while it runs, where
    granted; threads and processes started meanwhile are SCHED_OTHER; stop() gives everything back."""
    policy0, param0, affinity0, locked0 = (os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0),
                                           _kb("VmLck"))
    assert locked0 == 0 and _policy(0) == "SCHED_OTHER"
    during, later = {}, {}

    def helper():
        later["thread"] = _policy(0)

    def tick(k, t):
        if k == 0:
            during.update(policy=_policy(0), priority=os.sched_getparam(0).sched_priority,
                          affinity=os.sched_getaffinity(0), locked_kb=_kb("VmLck"))
            th = threading.Thread(target=helper)
            th.start()
            th.join()
            later["process"] = subprocess.run(
                [sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"], capture_output=True,
                text=True, check=True).stdout.strip()

    loop = FixedRateLoop(1000.0, realtime="auto", cpu="auto", priority=PRIORITY)
    stats = loop.run(tick, max_ticks=20)
    fifo, mlock = fifo_granted(), mlock_granted()
    assert stats.executed_ticks == 20
    assert (loop.scheduler == "SCHED_FIFO") == fifo == (during["policy"] == "SCHED_FIFO")
    if fifo:
        assert during["priority"] == PRIORITY and stats.scheduler == "SCHED_FIFO"
    assert loop.affinity == [max(affinity0)] == sorted(during["affinity"]) == stats.affinity
    assert loop.memory_locked is mlock is stats.memory_locked is (during["locked_kb"] > 0)
    if fifo and mlock:
        assert loop.fallback_reason is None and stats.realtime_fallback is None
    else:
        assert ("SCHED_FIFO" in loop.fallback_reason) != fifo and ("mlockall" in loop.fallback_reason) != mlock
    # started by the loop thread while it was SCHED_FIFO: SCHED_OTHER (SCHED_RESET_ON_FORK)
    assert later["thread"] == "SCHED_OTHER" and int(later["process"]) == os.SCHED_OTHER
    # stop() restored the policy, its priority, the affinity and the memory lock
    assert not loop.running and os.sched_getscheduler(0) == policy0 and os.sched_getparam(0) == param0
    assert os.sched_getaffinity(0) == affinity0 and _kb("VmLck") == locked0 == 0


def test_stop_restores_when_the_tick_raises():
    affinity0 = os.sched_getaffinity(0)
    loop = FixedRateLoop(1000.0, realtime="auto", cpu="auto")
    with pytest.raises(ZeroDivisionError):
        loop.run(lambda k, t: 1 / 0)
    assert _policy(0) == "SCHED_OTHER" and os.sched_getaffinity(0) == affinity0 and _kb("VmLck") == 0
    with FixedRateLoop(1000.0, realtime="auto") as again:  # start() / stop() (the RateLimiter style)
        assert (_policy(0) == "SCHED_FIFO") == fifo_granted() == (again.scheduler == "SCHED_FIFO")
    assert _policy(0) == "SCHED_OTHER" and os.sched_getaffinity(0) == affinity0 and _kb("VmLck") == 0


def test_realtime_true_where_granted_runs_fifo():
    if not (fifo_granted() and mlock_granted()):  # this process may not: the refusal is an InputError
        with pytest.raises(InputError, match="realtime = true"):
            FixedRateLoop(1000.0, realtime=True).run(lambda k, t: None, max_ticks=3)
    else:
        loop = FixedRateLoop(1000.0, realtime=True, cpu="auto")
        seen = []
        loop.run(lambda k, t: seen.append(_policy(0)), max_ticks=3)
        assert seen == ["SCHED_FIFO"] * 3 and loop.memory_locked and loop.fallback_reason is None
    assert _policy(0) == "SCHED_OTHER" and _kb("VmLck") == 0


def test_false_is_other_unpinned_unlocked():
    affinity0 = os.sched_getaffinity(0)
    for cpu in ("auto", None):  # "auto" pins only a real-time loop
        during = []
        loop = FixedRateLoop(1000.0, realtime=False, cpu=cpu)
        stats = loop.run(lambda k, t: during.append((_policy(0), os.sched_getaffinity(0), _kb("VmLck"))),
                         max_ticks=3)
        assert during == [("SCHED_OTHER", affinity0, 0)] * 3
        assert (stats.scheduler, stats.affinity, stats.memory_locked, stats.realtime_fallback) == \
            ("SCHED_OTHER", sorted(affinity0), False, None)
        assert loop.spin_s == loop.spin_margin_s
    pinned = FixedRateLoop(1000.0, realtime=False, cpu=min(affinity0))  # an explicit CPU is pinned anyway
    assert pinned.run(lambda k, t: None, max_ticks=2).affinity == [min(affinity0)]
    assert os.sched_getaffinity(0) == affinity0
    cfg = load(None, ["loop.realtime=false", "run.duration_s=0.2", "record.mcap=false", "record.rerun=false"])
    from teleop.runner import format_summary, run

    s = run(cfg, out_dir=None, install_signals=False)
    assert (s["scheduler"], s["affinity"], s["memory_locked"], s["realtime_fallback"]) == \
        ("SCHED_OTHER", sorted(affinity0), False, None)
    assert f"real time: scheduler SCHED_OTHER, affinity {sorted(affinity0)}, memory not locked" in format_summary(s)


def test_fifo_spin_margin_is_bounded_so_the_loop_sleeps():
    """A SCHED_FIFO loop spins at most FIFO_SPIN_FRACTION of a period: with a 10 ms margin at 1 kHz it would
    never sleep (a FIFO thread spinning a whole CPU); bounded, it sleeps before its deadlines."""
    sleeps = []

    def sleep(dt):
        sleeps.append(dt)
        __import__("time").sleep(dt)

    loop = FixedRateLoop(1000.0, spin_margin_s=0.01, realtime="auto", sleep=sleep, manage_gc=False)
    loop.run(lambda k, t: None, max_ticks=50)
    if fifo_granted():
        assert loop.scheduler == "SCHED_FIFO" and loop.spin_s == 0.25 * loop.period
        assert sleeps
    else:
        assert loop.spin_s == 0.01 and not sleeps
    plain = FixedRateLoop(1000.0, spin_margin_s=0.01, realtime=False, sleep=sleep, manage_gc=False)
    sleeps.clear()
    plain.run(lambda k, t: None, max_ticks=20)
    assert plain.spin_s == 0.01 and not sleeps  # SCHED_OTHER: the margin as configured


def test_bench_loop_realtime_flags(capsys):
    assert main(["bench", "loop", "--duration", "0.05", "--rotations", "1", "--realtime", "false", "--cpu", "-1", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["realtime_requested"] is False and d["cpu_requested"] == -1
    assert all(v["scheduler"] == "SCHED_OTHER" and v["memory_locked"] is False and v["realtime_fallback"] is None
               for v in d["variants"].values())
    granted = fifo_granted() and mlock_granted()
    assert main(["bench", "loop", "--duration", "0.05", "--rotations", "1", "--realtime", "--json"]) == (0 if granted else 2)
    out = capsys.readouterr().out
    if granted:
        d = json.loads(out)
        assert d["realtime_requested"] is True and d["cpu_requested"] == "auto"
        assert all(v["scheduler"] == "SCHED_FIFO" and v["memory_locked"] is True and v["realtime_fallback"] is None
                   and v["affinity"] == [max(os.sched_getaffinity(0))] for v in d["variants"].values())
    assert main(["bench", "loop", "--duration", "0.05", "--cpu", "first"]) == 2
    assert _policy(0) == "SCHED_OTHER" and _kb("VmLck") == 0


# ----------------------------------------------------------------------------------------- in processes
def test_demo_loop_thread_is_fifo_writer_sender_and_helpers_are_other(tmp_path):
    """`teleop demo` (the defaults: loop.realtime = "auto") while it runs: its loop thread (the native one,
    "teleop-loop") SCHED_FIFO, pinned to the last CPU, memory locked; every other thread (the main one included), the writer process and the sender process SCHED_OTHER and
    not pinned."""
    allowed = os.sched_getaffinity(0)
    proc = subprocess.Popen(TELEOP + ["demo", "--duration", "4"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _wait_line(proc.stdout, "first tick done")
        main_threads = _threads(proc.pid)
        loop_tid = _thread_named(proc.pid, "teleop-loop")  # the native loop thread (docs/ARCHITECTURE.md)
        locked_kb = _kb("VmLck", proc.pid)
        kids = {pid: (_cmdline(pid), _threads(pid)) for pid in _children(proc.pid)}
    finally:
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    fifo, mlock = fifo_granted(), mlock_granted()
    assert loop_tid is not None and loop_tid != proc.pid  # the loop runs on its own thread, not the main one
    loop_policy, loop_affinity = main_threads.pop(loop_tid)
    if len(allowed) > 1:  # the supervising main thread keeps off the loop's CPU while the loop runs
        assert main_threads[proc.pid][1] == allowed - {max(allowed)}
    assert (loop_policy == "SCHED_FIFO") == fifo and loop_affinity == {max(allowed)}
    assert (locked_kb > 0) == mlock
    assert {p for p, _ in main_threads.values()} <= {"SCHED_OTHER"}  # e.g. OpenBLAS's (none on one CPU)
    writer = [pid for pid, (cmd, _) in kids.items() if "multiprocessing" in cmd and "spawn_main" in cmd]
    sender = [pid for pid, (cmd, _) in kids.items() if " stream " in cmd]
    assert writer and sender, kids
    for pid, (cmd, threads) in kids.items():
        assert {p for p, _ in threads.values()} == {"SCHED_OTHER"}, cmd
    for pid in writer + sender:
        assert all(a == allowed for _, a in kids[pid][1].values()), kids[pid][0]
    assert (f"real time: scheduler {'SCHED_FIFO' if fifo else 'SCHED_OTHER'}, affinity [{max(allowed)}], memory "
            f"{'locked' if mlock else 'not locked'}") in out


def test_run_json_summary_reports_what_was_obtained(tmp_path):
    p = subprocess.run(TELEOP + ["run", "--duration", "0.5", "--json", "--out", str(tmp_path / "run"), "--set",
                                 "record.rerun=false"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    fifo, mlock = fifo_granted(), mlock_granted()
    assert s["scheduler"] == ("SCHED_FIFO" if fifo else "SCHED_OTHER")
    assert s["affinity"] == [max(os.sched_getaffinity(0))] and s["memory_locked"] is mlock
    assert (s["realtime_fallback"] is None) == (fifo and mlock)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["memory_locked"] is mlock


def _unprivileged(tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", UNPRIVILEGED, "-m", "teleop.cli", "run", "--duration", "0.5",
                           "--out", str(tmp_path / "run"), "--set", "record.rerun=false", *args],
                          capture_output=True, text=True, timeout=120)


def test_refused_auto_falls_back_and_says_why(tmp_path):
    p = _unprivileged(tmp_path, "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["scheduler"] == "SCHED_OTHER" and s["memory_locked"] is False
    assert s["affinity"] == [max(os.sched_getaffinity(0))]  # pinning one's own thread needs no privilege
    reason = s["realtime_fallback"]
    assert "SCHED_FIFO at priority 50 refused (Operation not permitted" in reason and "RLIMIT_RTPRIO" in reason
    assert "mlockall refused (Operation not permitted" in reason and "RLIMIT_MEMLOCK" in reason
    text = _unprivileged(tmp_path / "text")
    assert text.returncode == 0, text.stderr
    assert "real time: scheduler SCHED_OTHER" in text.stdout and "memory not locked; not obtained: SCHED_FIFO" \
        in text.stdout
    # MCL_FUTURE only where it can never make an allocation fail (CAP_IPC_LOCK or an unlimited RLIMIT_MEMLOCK)
    probe = "from teleop.control.loop import _lock_future_allowed as f; print(f())"
    without = subprocess.run([sys.executable, "-c", UNPRIVILEGED, "-c", probe], capture_output=True, text=True,
                             timeout=60, check=True)
    with_ = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    unbounded = _capable(CAP_IPC_LOCK) or resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY
    assert without.stdout.strip() == "False" and with_.stdout.strip() == str(unbounded)


def test_refused_true_exits_2_with_a_clear_message(tmp_path):
    p = _unprivileged(tmp_path, "--set", "loop.realtime=true")
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("teleop: error: real-time loop required (realtime = true) but refused: SCHED_FIFO at "
                               "priority 50 refused"), p.stderr
    assert "Traceback" not in p.stderr and "README" in p.stderr
    assert not (tmp_path / "run" / "summary.json").exists() and not (tmp_path / "run" / "run.mcap").exists()
