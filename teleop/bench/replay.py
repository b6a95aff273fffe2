"""``bench_replay``: `teleop replay` of a recorded run (given, or a live `teleop run` recorded first), each replay
a fresh process, with and without writing (--out) and beside the numpy MCAP encoder and the Python chain,
interleaved: reading, replay and process times, x real time against issue 7's 100x, identity."""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from teleop.bench.common import _children_cpu_s, _file_sizes, _say
from teleop.errors import InputError, TeleopError
from teleop.record.fingerprint import machine_info
from teleop.report import Report, fact, reportclass

REPLAY_GOAL_X = 100.0          # issue 7: replay of a 60 s, 1 kHz run >= 100x real time, reading and writing included
REPLAY_GOAL_VARIANT = "out"    # ... judged on the replay that writes MCAP + Rerun (--out)
REPLAY_TIMEOUT_S = 600.0       # per `teleop replay` process (and beyond its duration, the `teleop run` one)
TELEOP_CLI = (sys.executable, "-m", "teleop.cli")  # the `teleop` command (pyproject: teleop = "teleop.cli:main")
# bench_replay's variants, in their order: (key, label, with --out, environment added). The first two are
# what users run; the last two are the references, measured in the same run: the numpy MCAP encoder and
# the tick-by-tick Python chain (teleop.replay_compiled.compiled_pipeline and teleop.record.mcap_sink read the switches)
REPLAY_VARIANTS = (
    ("out", "--out (MCAP + Rerun)", True, {}),
    ("no_out", "no --out", False, {}),
    ("out_numpy_mcap", "--out, numpy MCAP encoder", True, {"TELEOP_MCAP_NUMPY": "1"}),
    ("no_out_python", "no --out, Python chain", False, {"TELEOP_REPLAY_PYTHON": "1"}),
)
REPLAY_PYTHON = "no_out_python"
REPLAY_SWITCHES = ("TELEOP_MCAP_NUMPY", "TELEOP_REPLAY_PYTHON")  # never inherited: each variant sets its own
REPLAY_QUANTITIES = ("read_s", "wall_s", "wall_plus_read_s", "x_realtime", "x_realtime_with_reading",
                     "ticks_per_s", "import_s", "process_s", "process_cpu_s")
# (name, numerator, denominator): ratios of wall_s medians measured in the same run (> 1: the numerator is slower)
REPLAY_RATIOS = (
    ("python_vs_compiled_chain", REPLAY_PYTHON, "no_out"),
    ("numpy_vs_compiled_mcap_encoder", "out_numpy_mcap", "out"),
    ("out_vs_no_out", "out", "no_out"),
)


@reportclass
class ReplayGoal(Report):
    """Issue 7's goal: the "out" variant's x_realtime_with_reading against 100x."""

    variant: str = fact("the variant judged")
    x_realtime_with_reading_min: float = fact("the goal")
    median: float | None = fact("its median x_realtime_with_reading")
    min: float | None = fact("its minimum")
    met: dict = fact("{median, min}: each >= the goal")


@reportclass
class BenchReplay(Report):
    """`teleop bench replay --json`: replay speed as users get it (bench_replay's docstring)."""

    benchmark: str = fact('"replay"')
    log: str = fact("the log replayed")
    log_recorded: dict | None = fact("the `teleop run` that recorded it (None for a given log): command, "
                                     "process_s, ...")
    ticks: int = fact("its ticks")
    duration_s: float = fact("its recorded span", "s")
    rate_hz: float = fact("its rate", "Hz")
    method: str = fact("its IK method")
    finalized: bool = fact("its MCAP file was finalized")
    bytes: dict = fact("{file: size} of its run folder", "bytes")
    repeat: int = fact("repetitions of every variant")
    python_runs: int = fact("repetitions that also run the Python chain")
    python_repetitions: list = fact("which ones (0-based)")
    warmup: int = fact("untimed replays first")
    command: str = fact("the command each replay is")
    timer: str = fact("what is timed, in words")
    goal: ReplayGoal = fact("issue 7's goal")
    ratios: dict = fact("{name: {ratio, ...}}: ratios of wall_s medians (REPLAY_RATIOS)")
    identity: dict = fact("every replay bit-identical, every row written, the same run.mcap bytes")
    variants: dict = fact("{variant: {quantity: {median, min, max}, ...}} (REPLAY_VARIANTS, REPLAY_QUANTITIES)")
    warmup_samples: list = fact("the warm-up replays' samples")
    load1_before: float = fact("the 1-minute load average before")
    load1_after: float = fact("... and after")
    machine: dict = fact("the machine (teleop.record.fingerprint.machine_info)")


def _sha256(path: Path) -> str | None:
    import hashlib

    if not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tail(text: str, n: int = 1500) -> str:
    text = (text or "").strip()
    return text if len(text) <= n else "..." + text[-n:]


def _teleop(args: list, env: dict, timeout: float):
    """Run `teleop ARGS` in a fresh process; (CompletedProcess, wall time s, the CPU time s of the process and
    of the children it waited for, e.g. Recorder.write_all's sink writers)."""
    import subprocess

    cmd = [*TELEOP_CLI, *args]
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise TeleopError(f"`teleop {' '.join(args)}` did not end within {timeout:g} s") from None
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise TeleopError(f"`teleop {' '.join(args)}` exited {p.returncode}: {_tail(p.stderr)}")
    return p, wall, _children_cpu_s() - cpu0


def _record_for_replay(out: Path, duration_s: float, env: dict, say, realtime="auto") -> dict:
    """A live `teleop run --duration D --out OUT` with the project's defaults (what issue 7 records by hand; a
    realtime other than "auto" is set as loop.realtime): the summary's counts of what was recorded."""
    say(f"recording a live {duration_s:g} s run (teleop run --duration {duration_s:g}, the defaults) into {out} ...")
    rt = [] if realtime == "auto" else ["--set", f"loop.realtime={str(realtime).lower()}"]
    p, wall, _ = _teleop(["run", *rt, "--duration", repr(float(duration_s)), "--out", str(out), "--json"], env,
                         duration_s + REPLAY_TIMEOUT_S)
    s = json.loads(p.stdout)
    rec = s.get("record") or {}
    say(f"recorded {s.get('ticks')} ticks of {s.get('deadlines')} deadlines ({s.get('missed_deadlines')} missed), "
        f"{rec.get('written')} rows written, {rec.get('drops')} dropped")
    return {"command": f"teleop run --duration {duration_s:g} --out DIR --json", "process_s": wall,
            "ticks": s.get("ticks"), "deadlines": s.get("deadlines"), "missed_deadlines": s.get("missed_deadlines"),
            "method": s.get("method"), "pipeline": s.get("pipeline"),
            "record": {k: rec.get(k) for k in ("rows", "written", "drops", "lost", "sink_errors")}}


def _replay_sample(log: Path, out: Path | None, env: dict) -> dict:
    """One `teleop replay LOG --json [--out OUT]` in a fresh process: its report's speed and identity, and the
    process's own wall and CPU time (start-up, imports, reading, replay, comparison, JSON, exit)."""
    args = ["replay", str(log), "--json"] + ([] if out is None else ["--out", str(out)])
    p, process_s, cpu_s = _teleop(args, env, REPLAY_TIMEOUT_S)
    try:
        r = json.loads(p.stdout)
        sp = r["speed"]
        wall, read = float(sp["wall_s"]), float(sp["read_s"])
    except (ValueError, KeyError, TypeError) as exc:
        raise TeleopError(f"`teleop {' '.join(args)}` printed no report with its speed ({exc!r}): "
                          f"{_tail(p.stdout, 300)}") from None
    s = {"read_s": read, "wall_s": wall, "wall_plus_read_s": wall + read, "x_realtime": sp.get("x_realtime"),
         "x_realtime_with_reading": sp.get("x_realtime_with_reading"), "ticks_per_s": sp.get("ticks_per_s"),
         "import_s": sp.get("import_s"), "process_s": process_s, "process_cpu_s": cpu_s, "path": sp.get("path"),
         "ticks": r.get("ticks"), "bit_identical": bool(r.get("bit_identical")),
         "fingerprint_match": bool((r.get("fingerprint") or {}).get("match")), "warnings": r.get("warnings") or []}
    if out is not None:  # what the replay wrote: complete, and the MCAP's bytes (compared across runs/encoders)
        rec = r.get("record") or {}
        s["record"] = {k: rec.get(k) for k in ("written", "drops", "sink_errors")}
        s["bytes"] = _file_sizes(out)
        s["mcap_sha256"] = _sha256(out / "run.mcap")
    return s


def _spread(x) -> dict:
    """median, min, max of the finite values of x (None values when there are none: JSON has no NaN)."""
    a = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if a.size == 0:
        return {"median": None, "min": None, "max": None}
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def _log_info(log: Path) -> dict:
    """What bench_replay reports of the log (teleop.record.log.load_log): ticks, duration (s), rate, method,
    whether it was finalized, the files' sizes."""
    from teleop.record.log import load_log

    lg = load_log(log)
    if lg.ticks == 0:
        raise InputError(f"{log}: the log holds no tick to replay")
    duration = float(lg.deadline_s[-1] - lg.deadline_s[0]) + 1.0 / lg.rate_hz  # as teleop.replay.replay
    return {"ticks": int(lg.ticks), "duration_s": duration, "rate_hz": float(lg.rate_hz), "method": lg.method,
            "finalized": bool(lg.finalized), "bytes": _file_sizes(log if log.is_dir() else log.parent)}


def _replay_rows(variants, samples: dict) -> dict:
    """bench_replay's row per variant: its runs' paths, identity, and the spread of each quantity."""
    rows = {}
    for key, label, with_out, extra in variants:
        xs = samples[key]
        rows[key] = {"label": label, "out": with_out, "env": extra, "runs": len(xs),
                     "paths": sorted({str(s["path"]) for s in xs}),
                     "bit_identical": all(s["bit_identical"] for s in xs),
                     **{q: _spread([s[q] for s in xs]) for q in REPLAY_QUANTITIES}, "samples": xs}
    return rows


def _replay_ratios(rows: dict) -> dict:
    """REPLAY_RATIOS of the variants' wall_s medians, for the variants that ran."""
    ratios = {}
    for name, num, den in REPLAY_RATIOS:
        if num in rows and den in rows:
            a, b = rows[num]["wall_s"]["median"], rows[den]["wall_s"]["median"]
            ratios[name] = {"numerator": num, "denominator": den, "quantity": "wall_s median",
                            "ratio": a / b if a is not None and b else None,
                            "difference_s": a - b if a is not None and b is not None else None}
    return ratios


def _replay_identity(warm: list, samples: dict, rows: dict, ticks: int) -> dict:
    """bench_replay's identity checks over every replay, the warm-ups included (see there)."""
    every = warm + [s for xs in samples.values() for s in xs]
    outs = [s for s in every if "record" in s]
    expected = {key: ("python" if key == REPLAY_PYTHON else "compiled") for key in rows}
    identity = {
        "replays": len(every), "all_bit_identical": all(s["bit_identical"] for s in every),
        "fingerprints_match": all(s["fingerprint_match"] for s in every),
        "records_complete": all(s["record"]["written"] == s["ticks"] == ticks and s["record"]["drops"] == 0
                                and not s["record"]["sink_errors"] for s in outs),
        "mcap_same_bytes": len({s["mcap_sha256"] for s in outs}) == 1 and outs[0]["mcap_sha256"] is not None
                           if outs else None,
        "paths_as_expected": all(r["paths"] == [expected[k]] for k, r in rows.items()),
        "expected_paths": expected}
    return identity


def _replay_runs(log: Path, tmp: Path, env: dict, variants: list, warmup: int, repeat: int, python_reps: set,
                 say) -> tuple:
    """bench_replay's replays: `warmup` untimed ones, then `repeat` repetitions of the variants in a rotating
    order (the Python chain in the repetitions `python_reps` only): (warm-up samples, {variant: samples})."""
    samples = {key: [] for key, *_ in variants}
    warm = []

    def one(key: str, with_out: bool, extra: dict, tag: str) -> dict:
        out = tmp / f"out-{tag}-{key}" if with_out else None
        s = _replay_sample(log, out, env | extra)
        if out is not None:
            shutil.rmtree(out, ignore_errors=True)  # a 60 s run writes ~50 MB per replay
        return s

    for i in range(warmup):
        key, label, with_out, extra = variants[0]
        warm.append(one(key, with_out, extra, f"warmup{i}") | {"variant": key})
        say(f"warm-up {i + 1}/{warmup} ({label}): {warm[-1]['process_s']:.2f} s, not timed")
    for rep in range(repeat):
        todo = [v for v in variants if v[0] != REPLAY_PYTHON or rep in python_reps]
        shift = rep % len(todo)
        for pos, (key, label, with_out, extra) in enumerate(todo[shift:] + todo[:shift]):
            s = one(key, with_out, extra, str(rep)) | {"repetition": rep, "position": pos}
            samples[key].append(s)
            say(f"repetition {rep + 1}/{repeat}, {label}: wall {s['wall_s']:.3f} s + read {s['read_s']:.3f} s "
                f"-> {s['x_realtime_with_reading']:.1f}x real time with reading; process {s['process_s']:.2f} s"
                + ("" if s["bit_identical"] else "; NOT bit-identical"))
    return warm, samples


def bench_replay(log: str | Path | None = None, duration_s: float = 60.0, repeat: int = 5, python_runs: int = 1,
                 warmup: int = 1, progress: bool = True, realtime="auto") -> BenchReplay:
    """The replay speed of issue 7 ("replay of a 60 s, 1 kHz run >= 100x real time, reading and writing
    included") as users get it: each replay is `teleop replay LOG --json` in a fresh process (the first
    replay in a process: cold imports and first-use costs), its report's "speed" parsed.

    The log: `log` (a run folder or its run.mcap), else a live `teleop run --duration duration_s` with the
    project's defaults (and loop.realtime = `realtime`), recorded into a temporary folder first (and removed
    at the end). It is read once here (teleop.record.log.load_log) for its ticks and duration, which also puts it in the OS page cache, as
    it is right after a run; `warmup` untimed replays (the "--out" variant) warm the rest (libraries,
    .pyc files) so the first repetition is not an outlier; their identity is checked all the same.
    Variants (REPLAY_VARIANTS), each repetition running them once, interleaved, the order rotating every
    repetition so the machine's drift hits them alike: "out": --out DIR (replay + writing run.mcap and
    run.rrd: the issue's figure); "no_out": the replay alone; references: "out_numpy_mcap": --out with
    TELEOP_MCAP_NUMPY=1 (the numpy MCAP encoder); "no_out_python": no --out with TELEOP_REPLAY_PYTHON=1
    (the tick-by-tick Python chain, ~20x slower: run in only `python_runs` of the repetitions, spread
    over them; 0 skips it). The switches are removed from the inherited environment for the other
    variants. Every --out goes to a fresh folder in a temporary directory, removed after the run.
    Per run: read_s (load_log's time), wall_s (the replay, with --out writing included, as `teleop replay`
    times it), wall_plus_read_s, x_realtime (duration / wall_s), x_realtime_with_reading (duration /
    (wall_s + read_s)), ticks_per_s, import_s (the sinks' modules, outside wall_s), process_s (the whole
    process, timed around it here: start-up included) and process_cpu_s (its CPU time and its children's),
    the chain's path, bit_identical and the fingerprint's match; with --out the rows written, drops, sink
    errors, the files' sizes and run.mcap's sha256. Per variant: median, min, max of each. The goal: the
    "out" variant's x_realtime_with_reading, median and min, against 100x. Ratios of wall_s medians in
    the same run (REPLAY_RATIOS). Identity: every replay (warm-ups included) bit-identical with matching
    fingerprints, every --out run wrote every row with no drop, and the same run.mcap bytes (both encoders).
    """
    if repeat < 1:
        raise InputError(f"repeat must be at least 1, got {repeat}")
    if not 0 <= python_runs <= repeat:
        raise InputError(f"python_runs must be 0 .. repeat ({repeat}), got {python_runs}")
    if warmup < 0:
        raise InputError(f"warmup must be >= 0 replays, got {warmup}")
    if log is None and not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    if log is not None and not Path(log).exists():
        raise InputError(f"no such log: {log}")
    say = _say("bench replay", progress)
    env = {k: v for k, v in os.environ.items() if k not in REPLAY_SWITCHES}
    variants = [v for v in REPLAY_VARIANTS if python_runs or v[0] != REPLAY_PYTHON]
    python_reps = {int((k + 0.5) * repeat / python_runs) for k in range(python_runs)}  # spread, e.g. 5, 1: {2}
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="teleop-bench-replay-") as tmp:
        tmp = Path(tmp)
        recorded = None
        if log is None:
            log = tmp / "run"
            recorded = _record_for_replay(log, duration_s, env, say, realtime)
        log = Path(log)
        info = _log_info(log)
        duration = info["duration_s"]
        say(f"{log}: {info['ticks']} ticks, {duration:.2f} s at {info['rate_hz']:g} Hz; {repeat} repetitions of "
            f"{', '.join(k for k, *_ in variants if k != REPLAY_PYTHON)}"
            + (f", the Python chain in {python_runs} of them" if python_runs else "") + f" (load {load_before:.2f})")

        warm, samples = _replay_runs(log, tmp, env, variants, warmup, repeat, python_reps, say)
    load_after = os.getloadavg()[0]

    rows = _replay_rows(variants, samples)
    g = rows[REPLAY_GOAL_VARIANT]["x_realtime_with_reading"]
    goal = ReplayGoal(variant=REPLAY_GOAL_VARIANT, x_realtime_with_reading_min=REPLAY_GOAL_X,
                      median=g["median"], min=g["min"],
                      met={k: g[k] is not None and g[k] >= REPLAY_GOAL_X for k in ("median", "min")})
    ratios = _replay_ratios(rows)
    identity = _replay_identity(warm, samples, rows, info["ticks"])
    return BenchReplay(
        benchmark="replay", log=str(log), log_recorded=recorded, **info, repeat=repeat, python_runs=python_runs,
        python_repetitions=sorted(python_reps), warmup=warmup,
        command=f"{Path(sys.executable).name} -m teleop.cli replay LOG --json [--out DIR]",
        timer="read_s, wall_s, import_s: the replay's own report (teleop.replay.replay, perf_counter); "
              "process_s: perf_counter around the whole process here; variants interleaved, order rotating",
        goal=goal, ratios=ratios, identity=identity, variants=rows, warmup_samples=warm,
        load1_before=load_before, load1_after=load_after, machine=machine_info())


def format_replay_table(d: dict) -> str:
    """A text table of a bench_replay result: one row per variant (median, min, max per quantity), the goal,
    the ratios between the variants and the identity checks."""
    m, v = d["machine"], d["machine"]["versions"]
    g, idt = d["goal"], d["identity"]

    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    def yes(b):
        return "-" if b is None else "yes" if b else "NO"

    rec = d.get("log_recorded")
    src = ("recorded live for this benchmark (" + rec["command"].split(" --out")[0] + f": {rec['ticks']} ticks of "
           f"{rec['deadlines']} deadlines, {rec['missed_deadlines']} missed, {rec['record']['drops']} rows dropped)"
           if rec else "given")
    py = (f"; the Python chain in repetition{'s' if d['python_runs'] > 1 else ''} "
          + ", ".join(str(r + 1) for r in d["python_repetitions"]) if d["python_runs"] else "; no Python chain")
    verdict = ", ".join(f"{k} {f(g[k], '{:.1f}')}x ({'met' if g['met'][k] else 'not met'})" for k in ("median", "min"))
    lines = [
        f"Replay benchmark: {d['log']} ({src}): {d['ticks']} ticks, {d['duration_s']:.2f} s at {d['rate_hz']:g} Hz, "
        f"method {d['method']}{'' if d['finalized'] else ', NOT finalized'}",
        f"each replay a fresh process ({d['command']}); {d['repeat']} repetitions, variants interleaved in a "
        f"rotating order, after {d['warmup']} untimed warm-up{'s' if d['warmup'] != 1 else ''}{py}",
        f"machine: {m['cpu']} x{m['cpu_count']}, {m['platform']}; python {m['python']}, numpy {v['numpy']}, "
        f"pin {v['pin']}; load1 {d['load1_before']:.2f} before, {d['load1_after']:.2f} after",
        f"goal (issue 7): replay with writing MCAP + Rerun (--out), reading the log included, >= "
        f"{g['x_realtime_with_reading_min']:g}x real time: {verdict}"
        + ("" if abs(d["duration_s"] - 60.0) <= 1.0 and d["rate_hz"] == 1000.0 else
           " (the goal is stated for a 60 s, 1 kHz run: a shorter log pays the same fixed costs over fewer ticks)"),
        "",
    ]
    cols = (("read_s", "read s", "{:.3f}", 6), ("wall_s", "wall s", "{:.3f}", 6),
            ("wall_plus_read_s", "wall + read s", "{:.3f}", 6),
            ("x_realtime_with_reading", "x real time with reading", "{:.1f}", 7),
            ("process_s", "process s", "{:.2f}", 6))  # (quantity, header, format, column width)
    head1, head2 = f"{'':<27} {'':>4} {'':<9}", f"{'variant':<27} {'runs':>4} {'path':<9}"
    for _, name, _, w in cols:
        width = 3 * w + 2
        head1 += f"  {name:^{width}}"
        head2 += f"  {'med':>{w}} {'min':>{w}} {'max':>{w}}"
    lines += [head1 + "  bit-identical", head2]
    for key, r in d["variants"].items():
        line = f"{r['label']:<27} {r['runs']:>4} {'/'.join(r['paths']):<9}"
        for q, _, fmt, w in cols:
            st = r[q]
            line += "  " + " ".join(f"{f(st[k], fmt):>{w}}" for k in ("median", "min", "max"))
        lines.append(line + f"  {'yes' if r['bit_identical'] else 'NO'}")
    lines.append("read: load_log in the replay's process; wall: the replay (with --out, writing run.mcap + run.rrd "
                 "included), both as `teleop replay` reports them; x real time with reading = duration / (wall + "
                 "read); process: the whole `teleop replay` process (start-up, imports, comparison, exit)")
    ra = d["ratios"]
    texts = {"python_vs_compiled_chain": "Python chain / compiled chain (no --out)",
             "numpy_vs_compiled_mcap_encoder": "numpy MCAP encoder / compiled one (--out)",
             "out_vs_no_out": "--out / no --out (what writing costs)"}
    if ra:
        lines.append("ratios of wall medians, same run: " + "; ".join(
            f"{texts.get(k, k)} {f(x['ratio'], '{:.2f}')}x ({f(x['difference_s'], '{:+.3f}')} s)"
            for k, x in ra.items()))
    lines.append(f"identity: {idt['replays']} replays (warm-ups included) bit-identical to the recording: "
                 f"{yes(idt['all_bit_identical'])}; fingerprints match: {yes(idt['fingerprints_match'])}; every "
                 f"--out run wrote every row, 0 dropped: {yes(idt['records_complete'])}, the same run.mcap bytes "
                 f"(both encoders): {yes(idt['mcap_same_bytes'])}; chains as expected (compiled; Python for the "
                 f"reference): {yes(idt['paths_as_expected'])}")
    return "\n".join(lines)
