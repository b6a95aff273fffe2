"""``bench_record``: the recording path: ``Recorder.put`` per call (time, net allocation) with the writer running
both sinks, and the sinks' offline throughput (ticks/s, bytes per tick) on smooth rows."""

from __future__ import annotations

import gc
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from teleop.bench.common import _bench_config, _file_sizes, _say
from teleop.bench.rows import record_rows
from teleop.errors import InputError
from teleop.record.fingerprint import machine_info
from teleop.record.writer import sink_factory
from teleop.runner import Run, make_recorder
from teleop.stats import summary

RECORD_PUTS = 100_000          # bench_record: Recorder.put calls timed (and as many again under tracemalloc)
RECORD_PACED_PUTS = 10_000     # bench_record: puts timed at the loop's rate (10 s at 1 kHz)
RECORD_ROWS = 60_000           # bench_record: rows written through the sinks offline (60 s at 1 kHz)
RECORD_BATCHES = ((5, 250), (250, 250), (4096, 4096))  # (rows per write, rows per flush): the live writer
#   at 1 kHz (a pass every 5 ms, a flush every 250 ms); a 250 ms batch flushed at once; bulk 4096-row chunks
ALLOC_WARMUP = 1000               # traced puts before the counted ones (see _bench_put)
RECORD_GOAL_PUT_MEDIAN_US = 2.0    # Recorder.put median <= 2 us ...
RECORD_GOAL_NET_BYTES = 0          # ... and no net allocation over the puts
RECORD_GOAL_TICKS_PER_S = 50_000.0  # offline writer throughput (both sinks, bulk chunks)


def _put_stats(ns: np.ndarray) -> dict:
    s = summary(ns, 1e-3, (50, 99, 99.9))  # (ns: never empty, bench_record checks puts >= 1)
    return {"median": s["p50"], "p99": s["p99"], "p99.9": s["p99.9"], "mean": s["mean"], "max": s["max"]}


def _timed_puts(put, fill, row, floor: np.ndarray, times: np.ndarray) -> tuple:
    """The timer's floor (into `floor`, ns), then len(times) puts of rows 0, 1, ... back to back, each timed (into
    `times`, ns): the wall times (perf_counter, s) around the puts."""
    clock = time.perf_counter_ns
    for i in range(len(floor)):
        t0 = clock()
        t1 = clock()
        floor[i] = t1 - t0
    w0 = time.perf_counter()
    for i in range(len(times)):
        fill(i)
        t0 = clock()
        put(row)
        t1 = clock()
        times[i] = t1 - t0
    w1 = time.perf_counter()
    return w0, w1


def _paced_puts(put, fill, row, start: int, paced: np.ndarray, noop_ns: np.ndarray, rate_hz: float,
                spin_s: float) -> None:
    """len(paced) puts of rows start, start + 1, ... at rate_hz, each waited for as FixedRateLoop waits and timed
    into `paced` (ns), each after a timed no-op call (into `noop_ns`, ns): see bench_record."""
    clock = time.perf_counter_ns

    def noop(r) -> bool:  # the reference for the paced puts: a Python call that does nothing
        return True

    now, period = time.perf_counter, 1.0 / rate_hz
    next_t = now()
    for j in range(len(paced)):
        next_t += period  # wait as FixedRateLoop does: sleep to spin_s before the deadline, then spin
        pause = next_t - spin_s - now()
        if pause > 0:
            time.sleep(pause)
        while now() < next_t:
            pass
        t0 = clock()
        noop(row)
        t1 = clock()
        noop_ns[j] = t1 - t0
        fill(start + j)
        t0 = clock()
        put(row)
        t1 = clock()
        paced[j] = t1 - t0


def _traced_puts(put, fill, row, start: int, puts: int, rec_file: str):
    """ALLOC_WARMUP traced puts, then `puts` counted ones, under tracemalloc: (marks: traced memory before, after
    and the peak, bytes; the snapshots' differences by file that come from `rec_file`)."""
    tracemalloc.start()
    i0 = start + ALLOC_WARMUP
    for i in range(start, i0):  # traced, not counted: objects that each put replaces (the head counter
        fill(i)                 # int) were allocated untraced before; from here on they are traced
        put(row)
    span, marks = range(i0, i0 + puts), np.zeros(3, np.int64)  # made before the first mark: the
    snap0 = tracemalloc.take_snapshot()                          # harness adds no object of its own
    tracemalloc.reset_peak()
    marks[0] = tracemalloc.get_traced_memory()[0]
    for i in span:
        fill(i)
        put(row)
    marks[1:] = tracemalloc.get_traced_memory()
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    diff = [st for st in snap1.compare_to(snap0, "filename") if st.traceback[0].filename == rec_file]
    return marks, diff


def _bench_put(dtype, run_dir: Path, sinks, meta: dict, data: np.ndarray, puts: int, paced_puts: int,
               flush_s: float, rate_hz: float, spin_s: float, say) -> dict:
    """Recorder.put timed per call, back to back then paced, then puts under tracemalloc (see bench_record)."""
    import ctypes

    from teleop.record.recorder import Recorder

    cap = max(puts, paced_puts) + ALLOC_WARMUP + 1024
    rec = Recorder(dtype, run_dir, sinks, capacity=cap, flush_s=flush_s, meta=meta)
    row = np.zeros((), dtype)                      # the loop's row: one 0-d array, refilled every tick
    src = np.ascontiguousarray(data)
    f_tick, f_dl, f_dls, f_stamp = (row[k] for k in ("tick", "deadline_index", "deadline_s", "stamp_ns"))
    n_src, period_ns, t0_ns = len(data), int(round(1e9 / rate_hz)), int(data["stamp_ns"][0])
    dst_addr, src_addr, size, memmove = row.ctypes.data, src.ctypes.data, dtype.itemsize, ctypes.memmove

    def fill(i: int) -> None:  # untimed: the next row of the smooth data (a raw copy: no numpy view, so
        memmove(dst_addr, src_addr + (i % n_src) * size, size)  # nothing of the harness's own stays allocated)
        f_tick[...] = f_dl[...] = i
        f_dls[...] = 100.0 + i / rate_hz
        f_stamp[...] = t0_ns + i * period_ns

    def wait_drained(n: int, timeout: float = 600.0) -> None:  # the writer has taken n rows from the ring
        t_end = time.monotonic() + timeout
        while rec.written < n and rec.alive and time.monotonic() < t_end:
            time.sleep(0.005)

    times = np.empty(puts, np.int64)
    paced = np.empty(paced_puts, np.int64)
    noop_ns = np.empty(paced_puts, np.int64)

    floor = np.empty(10_000, np.int64)
    say(f"starting the writer (both sinks); {puts} timed puts back to back ...")
    rec.start()
    gc_was = gc.isenabled()
    try:
        gc.collect()
        gc.disable()
        put = rec.put
        w0, w1 = _timed_puts(put, fill, row, floor, times)
        n_put = puts
        wait_drained(n_put)
        if paced_puts:
            say(f"{puts} puts in {w1 - w0:.2f} s; {paced_puts} timed puts at {rate_hz:g} Hz ...")
            _paced_puts(put, fill, row, n_put, paced, noop_ns, rate_hz, spin_s)
            n_put += paced_puts
            wait_drained(n_put)
        say(f"{ALLOC_WARMUP} + {puts} puts under tracemalloc ...")
        marks, diff = _traced_puts(put, fill, row, n_put, puts, sys.modules[Recorder.__module__].__file__)
        wait_drained(n_put + ALLOC_WARMUP + puts)
        drops_before_stop = rec.drops
    finally:
        if gc_was:
            gc.enable()
        s0 = time.perf_counter()
        report = rec.stop()
        stop_s = time.perf_counter() - s0
    net, peak = int(marks[1] - marks[0]), int(marks[2] - marks[0])
    stats = _put_stats(times)
    res = {"puts": puts, "capacity": cap, "row_bytes": dtype.itemsize, "put_us": stats,
           "timer_floor_us": float(np.median(floor)) * 1e-3, "put_loop_s": w1 - w0,
           "paced": {"puts": paced_puts, "rate_hz": float(rate_hz), "spin_s": spin_s,
                     "put_us": _put_stats(paced) if paced_puts else None,
                     "noop_call_us": _put_stats(noop_ns) if paced_puts else None},
           "alloc": {"puts": puts, "warmup": ALLOC_WARMUP, "net_bytes": net, "peak_bytes": peak,
                     "net_bytes_recorder_py": int(sum(st.size_diff for st in diff)),
                     "net_blocks_recorder_py": int(sum(st.count_diff for st in diff))},
           "accepted": report.get("accepted"), "written": report.get("written"), "drops": drops_before_stop,
           "sink_errors": report.get("sink_errors"),
           "sinks": [{"sink": x["sink"].rsplit(":", 1)[-1], "rows": x.get("rows"), "lost": x.get("lost"),
                      "error": x.get("error")} for x in report.get("sinks", [])],
           "stop_s": stop_s, "files": _file_sizes(run_dir)}
    res["goal_met"] = (stats["median"] <= RECORD_GOAL_PUT_MEDIAN_US and net <= RECORD_GOAL_NET_BYTES
                       and res["drops"] == 0)
    return res


def _bench_writers(data: np.ndarray, sinks, meta: dict, batches, tmp: Path, say) -> list:
    """Each sink alone and both, in each (rows per write, rows per flush) pattern: wall and CPU time, sizes."""
    by_class = {spec.rsplit(":", 1)[-1]: (spec, kw) for spec, kw in sinks}
    mcap, rerun = by_class["McapSink"], by_class["RerunSink"]
    n = len(data)
    out = []
    for write_rows, flush_rows in batches:
        for label, chosen in (("mcap", [mcap]), ("rerun", [rerun]), ("both", [mcap, rerun])):
            folder = tmp / f"writer-{label}-{write_rows}-{flush_rows}"
            objs = [sink_factory(spec)(run_dir=folder, meta=meta, **kw) for spec, kw in chosen]
            gc.collect()
            w0, c0 = time.perf_counter(), time.process_time()
            since = 0
            for i in range(0, n, write_rows):
                batch = data[i:i + write_rows]
                for o in objs:
                    o.write(batch)
                since += len(batch)
                if since >= flush_rows:
                    for o in objs:
                        o.flush()
                    since = 0
            for o in objs:  # as the writer finalizes: flush, then close
                o.flush()
                if getattr(o, "accepts_stats", False):
                    o.close({"drops": 0, "accepted": n})
                else:
                    o.close()
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            sizes = {o.path.name: o.path.stat().st_size for o in objs}
            r = {"sinks": label, "write_rows": write_rows, "flush_rows": flush_rows, "rows": n, "wall_s": wall,
                 "cpu_s": cpu, "ticks_per_s": n / wall, "cpu_us_per_tick": 1e6 * cpu / n, "bytes": sizes,
                 "bytes_per_tick": {f: b / n for f, b in sizes.items()},
                 "rows_written": {type(o).__name__: int(o.rows_written) for o in objs}}
            mc = next((o for o in objs if hasattr(o, "messages_written")), None)
            if mc is not None:
                r["mcap_messages"], r["mcap_chunks"] = int(mc.messages_written), int(mc.chunks_written)
            r["goal_met"] = r["ticks_per_s"] >= RECORD_GOAL_TICKS_PER_S
            out.append(r)
            say(f"writer {label:<5} {write_rows}-row writes, flush every {flush_rows}: {r['ticks_per_s']:.0f} "
                f"ticks/s, " + ", ".join(f"{f} {b / n:.0f} B/tick" for f, b in sizes.items()))
    return out


def bench_record(puts: int = RECORD_PUTS, rows: int = RECORD_ROWS, batches=RECORD_BATCHES, *,
                 paced_puts: int = RECORD_PACED_PUTS,
                 rate_hz: float = 1000.0, method: str = "dls", urdf: str | None = None, ee: str | None = None,
                 seed: int = 0, progress: bool = True) -> dict:
    """The recording path, as `teleop run` records (teleop.runner.make_recorder: both sinks, the record.*
    defaults, the run's meta), in a temporary directory.

    1. ``Recorder.put``: a Recorder with both sinks and a ring of max(puts, paced_puts) + 2024 rows (nothing
       can drop), its writer process running; `puts` puts of the loop's one 0-d row (row_dtype for the
       robot), refilled before each put (untimed) from ``record_rows`` with tick index i, back to back
       (faster than 1 kHz: the writer is busy the whole time on the other core); time.perf_counter_ns
       around each put (the timer's own floor, reported, is included); gc disabled. Then `paced_puts` puts
       at rate_hz, one per period after waiting as FixedRateLoop waits (sleep to the spin margin, then spin
       to the deadline), each after a timed no-op Python call (``noop_call_us``, the reference: what any
       call costs right after the wait); reported beside, the goal is judged on the back-to-back puts.
       Then, once the writer has drained the ring, 1000 traced puts (not counted: what a put replaces, e.g.
       the head counter's int, was allocated before tracing began and would show as a constant +32 B per
       such object) and `puts` more, counted: net traced memory after - before (``net_bytes``), the peak
       meanwhile, and the net of what was allocated from recorder.py's lines. Goal: median <= 2 us, net
       0 bytes (and no drop). ``stop_s``: how long Recorder.stop() took (drain, finalize both files, join).
    2. Offline writer throughput: `rows` rows of ``record_rows`` (smooth, as a run's) through McapSink
       alone, RerunSink alone and both (as the writer calls them: one after the other on each batch), for
       each (rows per write, rows per flush) in `batches` (default RECORD_BATCHES: 5-row writes flushed
       every 250 rows, as the live writer's passes at 1 kHz; 250-row writes flushed each, a 250 ms batch;
       and 4096-row bulk chunks, McapSink's chunk_rows), then flush and close. Wall time from the first
       write to the end of close (constructors excluded), ticks/s = rows / that; CPU time of the process
       (Rerun encodes in its own threads: their CPU is included); bytes per tick = file size / rows.
       Goal: >= 50 000 ticks/s (both sinks, bulk chunks: the largest pattern in `batches`).
    """
    if puts < 1:
        raise InputError(f"puts must be at least 1, got {puts}")
    if rows < 1:
        raise InputError(f"rows must be at least 1, got {rows}")
    if paced_puts < 0:
        raise InputError(f"paced_puts must be >= 0, got {paced_puts}")
    batches = [(int(w), int(f)) for w, f in batches]
    if not batches or any(w < 1 or f < 1 for w, f in batches):
        raise InputError(f"batches are (rows per write, rows per flush) pairs of positive ints, got {batches!r}")
    sets = {"loop.rate_hz": float(rate_hz), "ik.method": method, "source.kind": "scripted",
            "record.mcap": True, "record.rerun": True}
    cfg = _bench_config(sets, urdf, ee)
    say = _say("bench record", progress)

    built = Run.build(cfg)
    robot = built.robot
    load1 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="teleop-bench-record-") as tmp:
        tmp = Path(tmp)
        proto = make_recorder(built, tmp / "put")  # not started: its sinks and meta, as `teleop run` has them
        sinks, meta = proto.sinks, proto.meta
        say(f"{max(rows, 1)} smooth rows for {robot.model.name} (load {load1:.2f}) ...")
        data = record_rows(robot, rows, rate_hz, method, int(meta["t0_unix_ns"]), seed)
        put = _bench_put(proto.dtype, tmp / "put", sinks, meta, data, puts, paced_puts, cfg.record.flush_s,
                         rate_hz, cfg.loop.spin_margin_s, say)
        load1_w = os.getloadavg()[0]
        writers = _bench_writers(data, sinks, meta, batches, tmp, say)
    bulk = max(batches)
    goal_row = next((r for r in writers if r["sinks"] == "both" and (r["write_rows"], r["flush_rows"]) == bulk),
                    None)
    return {"benchmark": "record", "robot": robot.model.name, "urdf": str(cfg.robot.urdf), "ee": robot.ee_frame,
            "nq": robot.nq, "nv": robot.nv, "rate_hz": float(rate_hz), "method": method, "seed": seed,
            "row_bytes": proto.dtype.itemsize,
            "sinks": [[spec, kw] for spec, kw in sinks],
            "record_settings": {k: getattr(cfg.record, k) for k in ("tf_every", "ring_rows", "flush_s")},
            "data": "record_rows: sinusoidal q about mid-range within limits, fk ee pose, reference = next "
                    "tick's pose, 60 Hz targets",
            "goal": {"put_median_us_max": RECORD_GOAL_PUT_MEDIAN_US, "put_net_bytes_max": RECORD_GOAL_NET_BYTES,
                     "writer_ticks_per_s_min": RECORD_GOAL_TICKS_PER_S,
                     "writer_goal_on": {"sinks": "both", "write_rows": bulk[0], "flush_rows": bulk[1]}},
            "load1_before": load1, "load1_before_writers": load1_w, "machine": machine_info(), "put": put,
            "writers": writers, "writer_goal_met": None if goal_row is None else goal_row["goal_met"]}


def format_record_table(d: dict) -> str:
    """Text tables of a bench_record result: Recorder.put, then the offline writer throughput."""
    m, v = d["machine"], d["machine"]["versions"]
    g, p, a = d["goal"], d["put"], d["put"]["alloc"]
    gw = g["writer_goal_on"]
    rs = d["record_settings"]
    t = p["put_us"]
    lines = [
        f"Record benchmark: {d['robot']} ({d['ee']}), rows of {d['row_bytes']} B at {d['rate_hz']:g} Hz, method "
        f"{d['method']}; sinks as `teleop run` records (MCAP + Rerun, tf_every {rs['tf_every']}); goals: "
        f"Recorder.put median <= {g['put_median_us_max']:g} us and {g['put_net_bytes_max']} B net allocation; "
        f"offline writer >= {g['writer_ticks_per_s_min']:g} ticks/s ({gw['sinks']} sinks, {gw['write_rows']}-row "
        f"chunks)",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}; load1 {d['load1_before']:.2f} before, {d['load1_before_writers']:.2f} before the "
        f"offline writers",
        "",
        f"Recorder.put: writer process running both sinks, ring {p['capacity']} rows; perf_counter_ns per put "
        f"(timer floor {1e3 * p['timer_floor_us']:.0f} ns included), gc off; net allocation over "
        f"{a['puts']} more puts under tracemalloc (after {a['warmup']} traced, uncounted)",
        f"{'puts':<22} {'median us':>10} {'p99 us':>7} {'p99.9 us':>9} {'max us':>8} {'net alloc B':>12} "
        f"{'recorder.py B':>14} {'peak B':>7} {'dropped':>8} {'written':>8}  goal",
        f"{str(p['puts']) + ' back to back':<22} {t['median']:>10.2f} {t['p99']:>7.2f} {t['p99.9']:>9.2f} "
        f"{t['max']:>8.1f} {a['net_bytes']:>12} {a['net_bytes_recorder_py']:>14} {a['peak_bytes']:>7} "
        f"{p['drops']:>8} {p['written']:>8}  {'met' if p['goal_met'] else 'MISSED'}",
        *([f"{str(pc['puts']) + ' at ' + format(pc['rate_hz'], 'g') + ' Hz':<22} {pt['median']:>10.2f} "
             f"{pt['p99']:>7.2f} {pt['p99.9']:>9.2f} {pt['max']:>8.1f}  (paced as the loop waits; for comparison)",
            f"{'  no-op call, paced':<22} {pn['median']:>10.2f} {pn['p99']:>7.2f} {pn['p99.9']:>9.2f} "
            f"{pn['max']:>8.1f}  (the reference: a Python call that does nothing, just before each paced put)"]
          if (pt := (pc := p["paced"])["put_us"]) and (pn := pc["noop_call_us"]) else []),
        f"{p['accepted']} rows put in all, {p['written']} written; Recorder.stop() (drain, finalize) "
        f"{p['stop_s']:.2f} s; sinks: "
        + ", ".join(f"{x['sink']} {x['rows']} rows, {x['lost']} lost" + (f", FAILED {x['error']}" if x["error"]
                                                                          else "") for x in p["sinks"]),
        "",
        f"Offline writer: {d['writers'][0]['rows'] if d['writers'] else 0} rows of smooth data (sinusoidal q "
        f"within limits, fk ee pose), written as the writer does (each sink in turn per batch), flush + close "
        f"included",
        f"{'sinks':<6} {'write rows':>10} {'flush rows':>10} {'ticks/s':>9} {'cpu us/tick':>12} "
        f"{'mcap B/tick':>12} {'rrd B/tick':>11} {'mcap MB':>8} {'rrd MB':>7}  goal",
    ]
    for r in d["writers"]:
        b, bt = r["bytes"], r["bytes_per_tick"]

        def col(x: dict, name: str, scale: float, fmt: str) -> str:
            return fmt.format(x[name] * scale) if name in x else "-"

        is_goal = (r["sinks"], r["write_rows"], r["flush_rows"]) == (gw["sinks"], gw["write_rows"], gw["flush_rows"])
        verdict = ("met" if r["goal_met"] else "MISSED") if is_goal else ("(>= goal)" if r["goal_met"] else "(< goal)")
        lines.append(f"{r['sinks']:<6} {r['write_rows']:>10} {r['flush_rows']:>10} {r['ticks_per_s']:>9.0f} "
                     f"{r['cpu_us_per_tick']:>12.1f} {col(bt, 'run.mcap', 1, '{:.0f}'):>12} "
                     f"{col(bt, 'run.rrd', 1, '{:.0f}'):>11} {col(b, 'run.mcap', 1e-6, '{:.2f}'):>8} "
                     f"{col(b, 'run.rrd', 1e-6, '{:.2f}'):>7}  {verdict}")
    lines.append("ticks/s: rows / wall time from the first write to the end of close; cpu: the process's CPU "
                 "time (Rerun's own threads included) per tick; goal judged on the "
                 f"{gw['sinks']} / {gw['write_rows']}-row line, the others shown against the same threshold")
    return "\n".join(lines)

