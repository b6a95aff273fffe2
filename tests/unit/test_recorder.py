"""Recorder: real writer processes, real shared memory, real files. Every check is a count or a state;
waits poll for a state with a generous deadline (they never assert on elapsed time)."""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from teleop.record.raw_sink import read_raw
from teleop.record.recorder import Recorder
from teleop.record.ring import SEGMENT_PREFIX, dtype_from_json, dtype_to_json, take_rows
from teleop.schema import row_dtype

DT = row_dtype(8, 7)  # nq != nv on purpose
RAW = "teleop.record.raw_sink:RawSink"
STALL = "teleop.record.raw_sink:StallingRawSink"
FSIZE = "teleop.record.raw_sink:FsizeLimitedRawSink"
TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parents[1]


def make_rows(n: int, start: int = 0) -> np.ndarray:
    """n distinct rows (every kind of field, NaNs included) so that a swap or a torn copy shows."""
    r = np.zeros(n, DT)
    i = np.arange(start, start + n)
    r["tick"], r["deadline_index"], r["deadline_s"] = i, 2 * i + 1, i * 1e-3
    r["stamp_ns"] = 1_700_000_000_000_000_000 + i * 1_000_000
    r["lateness_s"], r["status"], r["iterations"] = np.sin(i) * 1e-5, i % 7, i % 65536
    r["session"] = np.array([b"session-%d" % (k % 1000) for k in i])
    r["seq"] = np.where(i % 3 == 0, i // 3, -1)
    r["q"] = np.sin(i[:, None] * 1e-3 + np.arange(8))
    r["q_cmd"] = r["q"] + 1e-6
    r["v_cmd"] = np.cos(i[:, None] * 1e-3 + np.arange(7))
    r["ref_p"] = np.where((i % 5 == 0)[:, None], np.nan, i[:, None] * [1.0, 2.0, 3.0])
    r["err"] = i[:, None] * 1e-9 * np.arange(6)
    return r


def segments(pid: int) -> list[str]:
    """Recorder segments created by process pid that still exist."""
    return [n for n in os.listdir("/dev/shm") if n.startswith(f"{SEGMENT_PREFIX}{pid}_")]


def wait_for(pred, what: str, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


def gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def rows_in(path: Path) -> int:
    try:
        return len(read_raw(path)[1])
    except ValueError:  # the header comes with the first batch
        return -1


def put_all(rec: Recorder, rows: np.ndarray) -> list[bool]:
    return [rec.put(rows[i, ...]) for i in range(len(rows))]  # rows[i, ...]: a 0-d row, as the tick has


def check_file(path: Path, expected: np.ndarray) -> None:
    _, rows = read_raw(path)
    assert len(rows) == len(expected)
    assert np.array_equal(rows["tick"], expected["tick"])
    for name in DT.names:  # bit-identical, NaNs included (padding bytes are no value: numpy's own
        assert rows[name].tobytes() == expected[name].tobytes(), name  # copies leave them undefined)


# ------------------------------------------------------------------------------------------ in process

def test_rows_arrive_exactly_in_order_and_bit_identical(tmp_path):
    n = 50_000
    rows = make_rows(n)
    rec = Recorder(DT, tmp_path, [(RAW, {})], capacity=65_536, meta={"run": "a", "q0": [0.5] * 8})
    with rec:
        assert segments(os.getpid()) == [rec.name]
        assert all(put_all(rec, rows))
    rep = rec.report
    assert (rep["exit"], rep["accepted"], rep["written"], rep["drops"], rep["sink_errors"]) == ("stop", n, n, 0, 0)
    assert rep["sinks"] == [{"sink": RAW, "rows": n, "lost": 0, "error": None, "errno": None}]
    assert rec.drops == 0 and rec.written == n
    meta, got = read_raw(tmp_path / "rows.bin")
    assert meta == {"run": "a", "q0": [0.5] * 8}
    assert np.array_equal(got["tick"], np.arange(n))  # tick contiguous
    check_file(tmp_path / "rows.bin", rows)
    assert segments(os.getpid()) == []


def test_rows_reach_the_file_while_running(tmp_path):
    rows = make_rows(300)
    with Recorder(DT, tmp_path, [(RAW, {})], capacity=1024) as rec:
        assert all(put_all(rec, rows))
        wait_for(lambda: rows_in(tmp_path / "rows.bin") == 300, "the rows in the file")
        check_file(tmp_path / "rows.bin", rows)
    assert segments(os.getpid()) == []


def test_full_ring_drops_exactly_and_never_tears(tmp_path):
    cap, n = 1024, 4096
    gate = tmp_path / "gate"
    rows = make_rows(n)
    rec = Recorder(DT, tmp_path, [(STALL, {"gate": str(gate)})], capacity=cap).start()
    try:
        ok = put_all(rec, rows)  # the writer blocks in its first write: at most that batch + cap fit
    finally:
        gate.touch()
    stored = sum(ok)
    assert ok[:cap] == [True] * cap and cap <= stored <= 2 * cap  # the ring, plus the one batch taken
    assert rec.drops == n - stored
    rep = rec.stop()
    assert (rep["accepted"], rep["written"], rep["drops"]) == (stored, stored, n - stored)
    assert rep["sinks"][0]["rows"] == stored
    check_file(tmp_path / "rows.bin", rows[np.array(ok)])  # exactly the accepted rows, in order, whole
    assert segments(os.getpid()) == []


def test_stop_finalizes_is_idempotent_and_leaves_nothing(tmp_path):
    rows = make_rows(1000)
    rec = Recorder(DT, tmp_path, [(RAW, {})], capacity=4096)
    assert rec.put(rows[0, ...]) is False and rec.drops == 1  # not started: dropped and counted
    rec.start()
    assert rec.status == "running" and rec.alive
    assert all(put_all(rec, rows))
    rep = rec.stop()
    assert rec.stop() is rep
    assert rep["exitcode"] == 0 and rec.status == "done" and not rec.alive
    assert (rep["written"], rep["drops"]) == (1000, 1)
    assert rec.put(rows[0, ...]) is False and rec.drops == 2  # after stop: dropped and counted
    check_file(tmp_path / "rows.bin", rows)
    on_disk = json.loads((tmp_path / "recorder.json").read_text())
    assert (on_disk["exit"], on_disk["written"], on_disk["sinks"][0]["rows"]) == ("stop", 1000, 1000)
    assert segments(os.getpid()) == [] and not Path("/dev/shm", rec.name).exists()


def test_empty_run_still_writes_a_readable_file(tmp_path):
    with Recorder(DT, tmp_path, [(RAW, {})], meta={"x": 1}) as rec:
        pass
    assert rec.report["written"] == 0
    meta, rows = read_raw(tmp_path / "rows.bin")
    assert meta == {"x": 1} and len(rows) == 0
    assert segments(os.getpid()) == []


def test_sigterm_to_the_writer_finalizes(tmp_path):
    rows = make_rows(5000)
    rec = Recorder(DT, tmp_path, [(RAW, {})], capacity=8192).start()
    assert all(put_all(rec, rows))
    os.kill(rec.writer_pid, signal.SIGTERM)
    wait_for(lambda: not rec.alive, "the writer to exit")
    assert not Path("/dev/shm", rec.name).exists()  # the writer itself unlinked the segment
    rep = rec.stop()
    assert (rep["exit"], rep["written"], rep["drops"], rep["exitcode"]) == ("SIGTERM", 5000, 0, 0)
    check_file(tmp_path / "rows.bin", rows)
    assert segments(os.getpid()) == []


def test_a_killed_writer_leaves_the_producer_running_and_nothing_behind(tmp_path):
    cap = 256
    rec = Recorder(DT, tmp_path, [(RAW, {})], capacity=cap).start()
    os.kill(rec.writer_pid, signal.SIGKILL)
    wait_for(lambda: not rec.alive, "the writer to die")
    ok = put_all(rec, make_rows(1000))  # the ring fills, then every put is a counted drop
    assert ok == [True] * cap + [False] * (1000 - cap)
    rep = rec.stop()
    assert (rep["exit"], rep["accepted"], rep["written"], rep["drops"]) == ("writer lost", cap, 0, 1000 - cap)
    assert rep["exitcode"] == -signal.SIGKILL
    assert segments(os.getpid()) == []


def test_sink_out_of_space_is_reported_and_the_producer_goes_on(tmp_path, capfd):
    limit = 64 * 1024
    sinks = [(RAW, {"filename": "small.bin", "max_bytes": limit}), (RAW, {"filename": "full.bin"})]
    rows = make_rows(2500)
    rec = Recorder(DT, tmp_path, sinks, capacity=4096).start()
    assert all(put_all(rec, rows[:50]))
    wait_for(lambda: rec.written == 50, "the first 50 rows")  # they fit: 50 * 568 bytes < 64 KiB
    assert all(put_all(rec, rows[50:2000]))
    wait_for(lambda: rec.sink_errors == 1, "the sink error")
    assert all(put_all(rec, rows[2000:]))  # put() keeps working after the sink failed
    rep = rec.stop()
    small, full = rep["sinks"]
    assert small["errno"] == errno.ENOSPC and "write: OSError" in small["error"]
    assert small["rows"] >= 50 and small["rows"] + small["lost"] == 2500
    assert (full["sink"], full["rows"], full["lost"], full["error"]) == (RAW, 2500, 0, None)
    assert (rep["written"], rep["drops"], rep["sink_errors"]) == (2500, 0, 1)
    assert (tmp_path / "small.bin").stat().st_size <= limit
    check_file(tmp_path / "small.bin", rows[:small["rows"]])  # whole rows only, exactly those reported
    check_file(tmp_path / "full.bin", rows)
    assert "teleop recorder: sink teleop.record.raw_sink:RawSink failed" in capfd.readouterr().err
    assert segments(os.getpid()) == []


def test_rlimit_fsize_in_the_writer_gives_efbig(tmp_path):
    limit = 100_000
    parent_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    rows = make_rows(2000)
    rec = Recorder(DT, tmp_path, [(FSIZE, {"fsize_bytes": limit})], capacity=4096).start()
    assert all(put_all(rec, rows[:50]))
    wait_for(lambda: rec.written == 50, "the first 50 rows")
    assert all(put_all(rec, rows[50:]))
    rep = rec.stop()
    (s,) = rep["sinks"]
    assert s["errno"] == errno.EFBIG
    assert s["rows"] >= 50 and s["rows"] + s["lost"] == 2000
    assert (rep["written"], rep["drops"], rep["exitcode"]) == (2000, 0, 0)
    assert (tmp_path / "rows.bin").stat().st_size <= limit
    check_file(tmp_path / "rows.bin", rows[:s["rows"]])
    assert resource.getrlimit(resource.RLIMIT_FSIZE) == parent_limit  # only the writer was limited
    assert segments(os.getpid()) == []


def test_unwritable_run_dir_and_missing_sink_class(tmp_path, capfd):
    (tmp_path / "file").write_text("not a folder")
    run_dir = tmp_path / "file" / "run"  # cannot be created, even by root
    rows = make_rows(500)
    rec = Recorder(DT, run_dir, [(RAW, {}), ("teleop.record.raw_sink:NoSuchSink", {})], capacity=1024).start()
    assert rec.sink_errors == 2
    assert all(put_all(rec, rows))
    rep = rec.stop()
    raw, missing = rep["sinks"]
    assert raw["errno"] == errno.ENOTDIR and raw["error"].startswith("open: NotADirectoryError")
    assert missing["error"].startswith("open: AttributeError")
    assert [(s["rows"], s["lost"]) for s in rep["sinks"]] == [(0, 500), (0, 500)]
    assert (rep["written"], rep["drops"], rep["exitcode"]) == (500, 0, 0)
    assert capfd.readouterr().err.count("teleop recorder: sink") == 2
    assert segments(os.getpid()) == []


def test_put_allocates_nothing(tmp_path):
    gate = tmp_path / "gate"
    rec = Recorder(DT, tmp_path, [(STALL, {"gate": str(gate)})], capacity=50_000).start()
    row = make_rows(1)[0, ...]
    try:
        for _ in range(1000):
            rec.put(row)
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(100_000):  # about half stored, then the ring is full: both paths
            rec.put(row)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
        gate.touch()
    assert grown < 4096
    assert rec.drops > 0
    rep = rec.stop()
    assert rep["accepted"] + rep["drops"] == 101_000 and rep["written"] == rep["accepted"]


# ------------------------------------------------------------------------------- protocol and helpers

def test_take_rows_accepts_only_published_slots():
    cap = 8
    seq = np.zeros(cap, np.int64)
    slots = np.arange(cap * 4, dtype=np.uint8).view(np.dtype((np.void, 4)))
    seq[:5] = [1, 2, 3, 0, 5]  # slot 3 not yet published
    got = take_rows(seq, slots, 0, 5)
    assert len(got) == 3 and got.tobytes() == slots[:3].tobytes()
    seq[3] = 4
    assert len(take_rows(seq, slots, 3, 5)) == 2
    seq[5:] = [6, 7, 8]
    seq[0] = 9  # row 8 in slot 0; slot 1 still holds row 1 (seq 2): a stale lap
    assert len(take_rows(seq, slots, 6, 6 + cap)) == 2  # up to the end of the ring
    assert len(take_rows(seq, slots, 8, 8 + cap)) == 1
    assert len(take_rows(seq, slots, 9, 9 + cap)) == 0
    assert len(take_rows(seq, slots, 5, 5)) == 0  # nothing below the limit


def test_dtype_description_round_trips():
    nested = np.dtype([("a", "<u2"), ("b", [("x", "<f4", (2, 3)), ("y", "S5")]), ("c", ">i8")])
    for dt in (DT, row_dtype(2, 2), nested):
        d = json.loads(json.dumps(dtype_to_json(dt)))
        back = dtype_from_json(d)
        assert back == dt and back.itemsize == dt.itemsize and back.isalignedstruct == dt.isalignedstruct
        assert [back.fields[k][1] for k in back.names] == [dt.fields[k][1] for k in dt.names]
    with pytest.raises(TypeError):
        Recorder(np.float64, "/nonexistent", [])
    with pytest.raises(TypeError):
        dtype_to_json(np.dtype([("o", object)]))


def test_put_checks_the_row_type(tmp_path):
    with Recorder(DT, tmp_path, [], capacity=16) as rec:
        assert rec.put(np.zeros((), row_dtype(8, 7)))  # an equal dtype object is fine
        assert rec.put(np.zeros(2, DT)[0])  # np.void too
        with pytest.raises(TypeError):
            rec.put(np.zeros((), row_dtype(7, 7)))
        with pytest.raises(TypeError):
            rec.put(np.zeros(3, DT))
    assert rec.report["written"] == 2


# ------------------------------------------------------------------------------ producer in a subprocess

PRODUCER = r"""
import json, os, signal, sys, time
sys.path.insert(0, {tests!r})
from test_recorder import DT, RAW, make_rows
from teleop.record.recorder import Recorder

mode, run_dir, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
rows = make_rows(n)
rec = Recorder(DT, run_dir, [(RAW, {{}})], capacity=n + 16)

def produce():
    assert all(rec.put(rows[i, ...]) for i in range(n))
    print(json.dumps({{"writer": rec.writer_pid, "shm": rec.name, "pid": os.getpid()}}), flush=True)

if mode == "sigkill":
    rec.start()
    produce()
    os.kill(os.getpid(), signal.SIGKILL)
elif mode == "sigint-stop":  # the usual program: Ctrl-C ends the with-block, stop() finalizes
    try:
        with rec:
            produce()
            while True:
                time.sleep(1)
    except KeyboardInterrupt:
        print(json.dumps(rec.report), flush=True)
elif mode == "sigint-bare":  # no handler, no stop(): the interpreter dies of the KeyboardInterrupt
    rec.start()
    produce()
    while True:
        time.sleep(1)
"""


def run_producer(mode: str, run_dir: Path, n: int, signal_group: bool = False):
    """Start the producer; once it has put n rows send SIGINT to its process group (when asked); return
    (returncode, first stdout line as JSON, the rest of stdout, stderr) after every process holding its
    pipes (the writer and the resource tracker too) has exited."""
    proc = subprocess.Popen([sys.executable, "-c", PRODUCER.format(tests=str(TESTS)), mode, str(run_dir), str(n)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        info = json.loads(line)
        if signal_group:
            os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    wait_for(lambda: gone(info["writer"]), "the writer to exit")
    return proc.returncode, info, out, err


def check_no_tracker_complaint(err: str) -> None:
    assert "resource_tracker" not in err and "leaked" not in err and "FileNotFoundError" not in err, err


def test_parent_sigkill_writer_drains_and_finalizes(tmp_path):
    n = 20_000
    code, info, _, err = run_producer("sigkill", tmp_path, n)
    assert code == -signal.SIGKILL
    check_file(tmp_path / "rows.bin", make_rows(n))
    rep = json.loads((tmp_path / "recorder.json").read_text())
    assert (rep["exit"], rep["written"], rep["drops"], rep["sink_errors"]) == ("parent died", n, 0, 0)
    assert segments(info["pid"]) == [] and not Path("/dev/shm", info["shm"]).exists()
    check_no_tracker_complaint(err)


@pytest.mark.parametrize("mode", ["sigint-stop", "sigint-bare"])
def test_sigint_to_the_process_group_finalizes(tmp_path, mode):
    n = 5000
    code, info, out, err = run_producer(mode, tmp_path, n, signal_group=True)
    rep = json.loads((tmp_path / "recorder.json").read_text())
    if mode == "sigint-stop":
        assert code == 0
        assert json.loads(out)["exit"] == "stop"
        assert rep["exit"] == "stop"
    else:  # multiprocessing's atexit terminates the daemon writer (SIGTERM), or it sees the parent gone
        assert code != 0 and "KeyboardInterrupt" in err
        assert rep["exit"] in ("SIGTERM", "parent died")
    assert (rep["written"], rep["drops"]) == (n, 0)
    check_file(tmp_path / "rows.bin", make_rows(n))
    assert segments(info["pid"]) == [] and not Path("/dev/shm", info["shm"]).exists()
    check_no_tracker_complaint(err)


# ------------------------------------------------------------------------------- offline: write_all
@pytest.mark.parametrize("parallel", ["thread", "fork", False])
def test_write_all_gives_every_sink_every_row(tmp_path, parallel):
    """A finished batch through three sinks at once (threads, or forked children for all but the last):
    every file bit for bit, the same report as a live recorder's, recorder.json written."""
    n = 20_000
    rows = make_rows(n)
    sinks = [(RAW, {"filename": f"s{j}.bin"}) for j in range(3)]
    rep = Recorder(DT, tmp_path, sinks, meta={"run": "w"}).write_all(rows, chunk_rows=3000, parallel=parallel)
    assert (rep["exit"], rep["accepted"], rep["written"], rep["drops"], rep["sink_errors"]) == ("stop", n, n, 0, 0)
    assert rep["sinks"] == [{"sink": RAW, "rows": n, "lost": 0, "error": None, "errno": None}] * 3
    for j in range(3):
        check_file(tmp_path / f"s{j}.bin", rows)
        assert read_raw(tmp_path / f"s{j}.bin")[0] == {"run": "w"}
    assert json.loads((tmp_path / "recorder.json").read_text())["written"] == n
    assert segments(os.getpid()) == []


@pytest.mark.parametrize("parallel", ["thread", "fork", False])
def test_write_all_reports_a_failing_sink_from_its_child(tmp_path, parallel, capfd):
    """The first sink (a thread, or a child) runs out of space: its error and lost rows come back into the
    report; the other sink is whole."""
    limit = 64 * 1024
    rows = make_rows(2500)
    sinks = [(RAW, {"filename": "small.bin", "max_bytes": limit}), (RAW, {"filename": "full.bin"})]
    rep = Recorder(DT, tmp_path, sinks).write_all(rows, chunk_rows=50, parallel=parallel)
    small, full = rep["sinks"]
    assert small["errno"] == errno.ENOSPC and "write: OSError" in small["error"]
    assert small["rows"] >= 50 and small["rows"] + small["lost"] == 2500
    assert (full["rows"], full["lost"], full["error"]) == (2500, 0, None)
    assert (rep["written"], rep["sink_errors"]) == (2500, 1)
    check_file(tmp_path / "small.bin", rows[:small["rows"]])
    check_file(tmp_path / "full.bin", rows)
    assert "teleop recorder: sink teleop.record.raw_sink:RawSink failed" in capfd.readouterr().err


def test_write_all_refuses_rows_of_another_dtype_and_a_live_recorder(tmp_path):
    rec = Recorder(DT, tmp_path, [(RAW, {})])
    with pytest.raises(TypeError):
        rec.write_all(np.zeros(3, row_dtype(2, 2)))
    with rec:
        with pytest.raises(RuntimeError):
            rec.write_all(make_rows(3))


@pytest.mark.parametrize("parallel", ["thread", "fork", False])
def test_write_all_writes_blocks_as_they_are_produced(tmp_path, parallel):
    """produce(begin, end) fills shared rows block by block in a thread while the sinks (in threads, or one in a
    forked child) write what is done: every file bit for bit, every block produced once, in order."""
    n = 10_000
    src = make_rows(n)
    rows = Recorder.shared_rows(DT, n)
    calls = []

    def produce(begin, end):
        calls.append((begin, end))
        rows[begin:end] = src[begin:end]

    sinks = [(RAW, {"filename": "a.bin"}), (RAW, {"filename": "b.bin"})]
    rep = Recorder(DT, tmp_path, sinks).write_all(rows, chunk_rows=700, parallel=parallel, produce=produce,
                                                  block_rows=1500)
    assert calls == [(b, min(n, b + 1500)) for b in range(0, n, 1500)]
    assert (rep["written"], rep["sink_errors"]) == (n, 0)
    assert [s["rows"] for s in rep["sinks"]] == [n, n]
    check_file(tmp_path / "a.bin", src)
    check_file(tmp_path / "b.bin", src)


def test_write_all_raises_what_produce_raised_after_closing_the_sinks(tmp_path):
    n = 5000
    src = make_rows(n)
    rows = Recorder.shared_rows(DT, n)

    def produce(begin, end):
        if begin >= 2000:
            raise RuntimeError("the replay failed")
        rows[begin:end] = src[begin:end]

    sinks = [(RAW, {"filename": "a.bin"}), (RAW, {"filename": "b.bin"})]
    with pytest.raises(RuntimeError, match="the replay failed"):
        Recorder(DT, tmp_path, sinks).write_all(rows, produce=produce, block_rows=1000)
    check_file(tmp_path / "a.bin", src[:2000])  # what was produced is written and the files are closed
    check_file(tmp_path / "b.bin", src[:2000])
