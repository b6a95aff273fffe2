"""bench_tick, bench_loop and bench_record: structure and counts of the results on tiny runs (never timing)."""

import json

import numpy as np
import pytest

from conftest import NO_RT
from teleop import bench
from teleop.cli import main
from teleop.errors import InputError
from teleop.ik import kernel

NO_RT_FLAG = ("--realtime", "false")  # bench loop's loop.realtime (tests/conftest.py, NO_RT)


def _lanes(methods):
    """bench rows of these methods: the kernel's (named by the method) and the numpy reference's."""
    paths = ("compiled", "numpy") if kernel.available() else ("numpy",)
    return [m if p == "compiled" else f"{m} (numpy)" for m in methods for p in paths]

TICK_KEYS = {"benchmark", "robot", "ee", "nq", "nv", "dt_s", "ticks", "warmup", "seed", "settle_s", "interleave",
             "target", "controller", "placo", "timer", "machine", "methods"}
LOOP_KEYS = {"benchmark", "rate_hz", "duration_s", "rotations", "method", "source", "spin_margin_s", "goal",
             "machine", "variants", "load1_before"}
VARIANT_KEYS = {"ticks", "deadlines", "missed_deadlines", "lateness_us", "compute_us", "scheduler", "affinity",
                "steal_ms", "steal_loop_cpu_ms", "segments"}


def test_bench_tick_structure_and_counts(arm7):
    d = bench.bench_tick(arm7, ticks=300, methods=["dls", "pinv"], warmup=50, settle_s=0.1, progress=False)
    assert TICK_KEYS <= set(d) and d["benchmark"] == "tick" and d["ticks"] == 300 and d["warmup"] == 50
    assert list(d["methods"]) == _lanes(["dls", "pinv"]) + ["placo"]  # placo always, last
    passes = len(d["methods"]) - 1
    assert d["interleave"] == "pairs"
    for name, r in d["methods"].items():
        assert r["error_samples"] == 350 - 100
        t = r["tick_us"]
        assert set(t) == {"median", "p99", "mean", "max"} and all(v > 0 for v in t.values())
        assert r["median_vs_placo"] == pytest.approx(t["median"] / r["placo_median_us"])
        assert np.isfinite(r["pos_err_m"]["max"]) and np.isfinite(r["rot_err_rad"]["max"])
        if name != "placo":
            assert r["timed_ticks"] == 300
            assert sum(r["status"].values()) == 350  # every tick, warm-up included, has one status
    placo = d["methods"]["placo"]
    assert placo["passes"] == passes and placo["timed_ticks"] == 300 * passes
    assert len(placo["median_us_per_pass"]) == passes
    for name in _lanes(["dls", "pinv"]):
        assert d["methods"][name]["path"] == ("numpy" if name.endswith("(numpy)") else "compiled")
    assert placo["median_vs_placo"] == 1.0
    json.dumps(d.to_json(), allow_nan=False)
    table = bench.format_tick_table(d)
    assert all(name in table for name in ("dls", "pinv", "placo"))


def test_bench_tick_all_lanes_in_one_pass(arm7):
    d = bench.bench_tick(arm7, ticks=50, methods=["dls", "gd"], warmup=10, interleave="all", progress=False)
    assert list(d["methods"]) == _lanes(["dls", "gd"]) + ["placo"] and d["interleave"] == "all"
    assert d["methods"]["placo"]["passes"] == 1 and d["methods"]["placo"]["timed_ticks"] == 50
    assert all(r["pos_err_m"]["max"] is None for r in d["methods"].values())  # 60 ticks < settle_s = 1 s
    json.dumps(d.to_json(), allow_nan=False)
    assert "-" in bench.format_tick_table(d)
    with pytest.raises(InputError):
        bench.bench_tick(arm7, ticks=10, interleave="some", progress=False)


def test_tick_references_start_at_the_arm(arm7):
    from teleop.bench.tick import _tick_config

    cfg = _tick_config("dls", bench.TICK_DT)
    q0 = arm7.middle()
    refs = bench.tick_references(arm7, cfg, q0, 100, bench.TICK_DT)
    assert len(refs) == 100 and [r.t_s for r in refs] == [k * bench.TICK_DT for k in range(100)]
    first = next(r for r in refs if r.kind != "none")  # the first target may come up to 3 ms late (jitter)
    assert np.linalg.norm(first.position_m - arm7.fk(q0).translation) < 1e-3  # the circle starts at the arm
    assert 5 <= sum(r.new_target for r in refs) <= 7  # a 60 Hz source over 0.1 s


def test_bench_tick_refuses_methods_that_do_not_fit(arm7):
    with pytest.raises(InputError):
        bench.bench_tick(arm7, ticks=10, methods=["left-pinv"], progress=False)  # 6x7 is wide
    with pytest.raises(InputError):
        bench.bench_tick(arm7, ticks=10, methods=["nope"], progress=False)
    with pytest.raises(InputError):
        bench.bench_tick(arm7, ticks=0, progress=False)


def test_bench_loop_structure_and_counts():
    """Three variants interleaved in rotations (native, python, floor), each over the same total duration: the
    counts add up per variant, the live variants ran on the loop they name, and the goal is judged as documented
    (missed <= floor + 3 sqrt(floor) + 3; compute p50 / p99 at 1 kHz within 10 / 30 us)."""
    d = bench.bench_loop(duration_s=0.3, realtime=False, rotations=3, progress=False)
    assert LOOP_KEYS <= set(d) and d["benchmark"] == "loop" and d["method"] == "dls" and d["rotations"] == 3
    assert list(d["variants"]) == ["native", "python", "floor"]
    for v in d["variants"].values():
        assert VARIANT_KEYS <= set(v) and v["segments"] == 3
        assert v["deadlines"] == 300  # 3 segments of 0.1 s at 1 kHz: deadlines 0 .. 99 each
        assert v["ticks"] + v["missed_deadlines"] == v["deadlines"]
        assert set(v["lateness_us"]) == {"p50", "p99", "p99.9", "max"}
    nat, py = d["variants"]["native"], d["variants"]["python"]
    assert nat["loop"] == "native" and py["loop"] == "python"
    assert sum(nat["status_counts"].values()) == nat["ticks"] and sum(py["status_counts"].values()) == py["ticks"]
    g = d["goal"]
    floor = d["variants"]["floor"]["missed_deadlines"]
    assert g["missed_max"] == floor + 3 * floor ** 0.5 + 3 and g["missed_met"] == (nat["missed_deadlines"] <= g["missed_max"])
    assert g["compute_met"] == (nat["compute_us"]["p50"] <= 10.0 and nat["compute_us"]["p99"] <= 30.0)
    json.dumps(d.to_json(), allow_nan=False)
    table = bench.format_loop_table(d)
    assert all(n in table for n in ("native", "python", "floor", "goal (native)"))
    with pytest.raises(InputError):
        bench.bench_loop(duration_s=0.0, progress=False)
    with pytest.raises(InputError):
        bench.bench_loop(duration_s=1.0, rotations=0, progress=False)


def test_cli_bench_tick_and_loop(capsys):
    assert main(["bench", "tick", "--ticks", "20", "--warmup", "0", "--methods", "dls", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert list(d["methods"]) == _lanes(["dls"]) + ["placo"] and d["ticks"] == 20
    assert main(["bench", "loop", "--duration", "0.05", "--rotations", "1", *NO_RT_FLAG, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert all(v["ticks"] + v["missed_deadlines"] == v["deadlines"] for v in d["variants"].values())
    assert main(["bench", "loop", "--duration", "0.05", "--methods", "dls,pinv"]) == 2
    assert main(["bench", "tick", "--ticks", "5", "--methods", "left-pinv"]) == 2


RECORD_KEYS = {"benchmark", "robot", "ee", "nq", "nv", "rate_hz", "method", "row_bytes", "sinks", "record_settings",
               "goal", "machine", "put", "writers", "writer_goal_met", "load1_before"}
WRITER_KEYS = {"sinks", "write_rows", "flush_rows", "rows", "wall_s", "cpu_s", "ticks_per_s", "cpu_us_per_tick",
               "bytes", "bytes_per_tick", "rows_written", "goal_met"}


def test_record_rows_are_a_smooth_run(arm7):
    rows = bench.record_rows(arm7, 400, rate_hz=1000.0, t0_unix_ns=10**18)
    assert list(rows["tick"]) == list(range(400)) and list(rows["deadline_index"]) == list(range(400))
    assert np.all(np.diff(rows["stamp_ns"]) == 1_000_000) and rows["stamp_ns"][0] == 10**18
    assert all(arm7.within_limits(q) for q in rows["q"])
    np.testing.assert_array_equal(rows["q_cmd"][:-1], rows["q"][1:])   # the command is the next tick's q
    for k in (0, 199, 399):
        np.testing.assert_allclose(rows["ee_p"][k], arm7.fk(rows["q"][k]).translation, atol=1e-12)
    assert np.max(np.abs(np.diff(rows["q"], axis=0))) < 2e-3          # smooth: < 2 mrad per tick
    has = rows["has_target"].astype(bool)
    assert 24 <= int(has.sum()) <= 25 and has[0]  # 60 Hz over 0.4 s
    assert list(rows["seq"][has]) == list(range(int(has.sum()))) and np.all(rows["seq"][~has] == -1)
    np.testing.assert_array_equal(rows["target_p"][has], rows["ref_p"][has])
    assert np.all(np.isfinite(rows["ref_p"])) and np.all(rows["err_pos_m"] < 1e-3)


def test_bench_record_structure_and_counts():
    d = bench.bench_record(puts=300, rows=300, paced_puts=20, batches=((50, 100), (300, 300)), progress=False)
    assert RECORD_KEYS <= set(d) and d["benchmark"] == "record" and d["nq"] == 7
    p = d["put"]
    assert p["puts"] == 300 and p["paced"]["puts"] == 20 and p["alloc"]["puts"] == 300
    total = 300 + 20 + p["alloc"]["warmup"] + 300
    assert p["accepted"] == p["written"] == total and p["drops"] == 0 and p["sink_errors"] == 0
    assert [x["sink"] for x in p["sinks"]] == ["McapSink", "RerunSink"]
    assert all(x["rows"] == total and x["lost"] == 0 for x in p["sinks"])
    assert set(p["put_us"]) == {"median", "p99", "p99.9", "mean", "max"} and set(p["files"]) == {"run.mcap", "run.rrd"}
    assert isinstance(p["alloc"]["net_bytes"], int) and isinstance(p["goal_met"], bool)
    w = d["writers"]
    assert [(r["sinks"], r["write_rows"], r["flush_rows"]) for r in w] == [
        (s, b, f) for b, f in ((50, 100), (300, 300)) for s in ("mcap", "rerun", "both")]
    for r in w:
        assert WRITER_KEYS <= set(r) and r["rows"] == 300
        assert set(r["rows_written"].values()) == {300}
        files = {"mcap": {"run.mcap"}, "rerun": {"run.rrd"}, "both": {"run.mcap", "run.rrd"}}[r["sinks"]]
        assert set(r["bytes"]) == files and all(b > 0 for b in r["bytes"].values())
        if "mcap" in (r["sinks"], "both") and r["sinks"] != "rerun":
            assert r["mcap_messages"] >= 6 * 300  # six per-tick channels at least
    assert d["goal"]["writer_goal_on"] == {"sinks": "both", "write_rows": 300, "flush_rows": 300}
    assert d["writer_goal_met"] == w[-1]["goal_met"]
    json.dumps(d, allow_nan=False)
    table = bench.format_record_table(d)
    assert "back to back" in table and "McapSink" in table and table.count("\nboth ") == 2
    with pytest.raises(InputError):
        bench.bench_record(puts=0, progress=False)
    with pytest.raises(InputError):
        bench.bench_record(puts=10, rows=10, batches=((0, 10),), progress=False)


def test_bench_loop_records_every_tick():
    d = bench.bench_loop(duration_s=0.2, record=True, realtime=False, rotations=1, progress=False)
    assert list(d["variants"]) == ["native", "python", "floor"] and d["record"] is True
    assert d["goal"]["dropped_records"] == 0
    for name in ("native", "python"):
        v = d["variants"][name]
        rec = v["record"]
        assert rec["rows"] == v["ticks"] and rec["written"] == rec["rows"] and rec["drops"] == 0 and rec["lost"] == 0
        assert set(rec["bytes"]) == {"run.mcap", "run.rrd"} and rec["writer_cpu_s"] >= 0
    assert "record" not in d["variants"]["floor"]
    assert d["goal"]["record_met"] is True
    json.dumps(d.to_json(), allow_nan=False)
    assert "native: recorded:" in bench.format_loop_table(d) and "dropped records" in bench.format_loop_table(d)


def test_cli_bench_record_and_loop_record(capsys):
    assert main(["bench", "record", "--puts", "50", "--paced-puts", "5", "--rows", "60", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["put"]["drops"] == 0 and len(d["writers"]) == 3 * len(bench.RECORD_BATCHES)
    assert main(["bench", "loop", "--record", "--duration", "0.05", "--rotations", "1", *NO_RT_FLAG, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["variants"]["native"]["record"]["written"] == d["variants"]["native"]["ticks"]
    assert main(["bench", "record", "--puts", "5", "--methods", "dls,pinv"]) == 2


# ------------------------------------------------------------------------------------------ bench_replay
REPLAY_KEYS = {"benchmark", "log", "log_recorded", "ticks", "duration_s", "rate_hz", "method", "finalized", "repeat",
               "python_runs", "python_repetitions", "warmup", "command", "timer", "goal", "ratios", "identity",
               "variants", "warmup_samples", "load1_before", "load1_after", "machine"}
REPLAY_VARIANTS = ["out", "no_out", "out_numpy_mcap", "no_out_python"]
SAMPLE_TIMES = ("read_s", "wall_s", "wall_plus_read_s", "x_realtime", "x_realtime_with_reading", "ticks_per_s",
                "process_s", "process_cpu_s")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A real 2 s `teleop run` with the defaults (the compiled chain replays it), and its summary."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("bench_replay") / "run"
    p = subprocess.run([sys.executable, "-m", "teleop.cli", "run", *NO_RT, "--duration", "2", "--out", str(out),
                        "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return out, json.loads(p.stdout)


def _check_replay_result(d: dict, repeat: int, python_runs: int, warmup: int) -> None:
    """Counts, structure, identity and the consistency of the numbers of a bench_replay result (never timing)."""
    assert REPLAY_KEYS <= set(d) and d["benchmark"] == "replay" and d["repeat"] == repeat
    names = REPLAY_VARIANTS if python_runs else REPLAY_VARIANTS[:3]
    assert list(d["variants"]) == names
    assert len(d["warmup_samples"]) == warmup
    compiled = kernel.available()
    for key, r in d["variants"].items():
        runs = python_runs if key == "no_out_python" else repeat
        assert r["runs"] == runs == len(r["samples"])
        assert sorted(s["repetition"] for s in r["samples"]) == (
            d["python_repetitions"] if key == "no_out_python" else list(range(repeat)))
        if compiled:
            assert r["paths"] == ["python" if key == "no_out_python" else "compiled"]
        for s in r["samples"]:
            assert s["ticks"] == d["ticks"] and s["bit_identical"] and s["fingerprint_match"]
            assert all(np.isfinite(s[q]) and s[q] > 0 for q in SAMPLE_TIMES), s
            assert s["import_s"] >= 0
            assert s["wall_plus_read_s"] == s["wall_s"] + s["read_s"]
            assert s["x_realtime_with_reading"] == pytest.approx(d["duration_s"] / s["wall_plus_read_s"], rel=1e-9)
            assert s["x_realtime"] == pytest.approx(d["duration_s"] / s["wall_s"], rel=1e-9)
            assert s["process_s"] > s["wall_plus_read_s"] + s["import_s"]  # the process holds them
            if r["out"]:
                assert s["record"] == {"written": d["ticks"], "drops": 0, "sink_errors": 0}
                assert set(s["bytes"]) == {"run.mcap", "run.rrd"} and len(s["mcap_sha256"]) == 64
            else:
                assert "record" not in s
        for q in SAMPLE_TIMES:  # median, min, max of the samples
            xs = [s[q] for s in r["samples"]]
            assert r[q] == {"median": pytest.approx(float(np.median(xs))), "min": min(xs), "max": max(xs)}
    for rep in range(repeat):  # each repetition runs each of its variants once, in a rotating order
        pos = sorted(s["position"] for r in d["variants"].values() for s in r["samples"] if s["repetition"] == rep)
        assert pos == list(range(len(pos))) and len(pos) == 3 + (rep in d["python_repetitions"])
    if repeat > 1:
        first = [next(k for k, r in d["variants"].items() for s in r["samples"]
                      if s["repetition"] == rep and s["position"] == 0) for rep in range(2)]
        assert first[0] != first[1]
    idt = d["identity"]
    assert idt["replays"] == warmup + 3 * repeat + python_runs
    assert idt["all_bit_identical"] and idt["fingerprints_match"] and idt["records_complete"]
    assert idt["mcap_same_bytes"]  # both encoders, every run: the same run.mcap
    assert idt["paths_as_expected"] == compiled
    g = d["goal"]
    x = d["variants"]["out"]["x_realtime_with_reading"]
    assert g["median"] == x["median"] and g["min"] == x["min"] and g["x_realtime_with_reading_min"] == 100.0
    assert g["met"] == {"median": x["median"] >= 100.0, "min": x["min"] >= 100.0}
    for name, (num, den) in {"numpy_vs_compiled_mcap_encoder": ("out_numpy_mcap", "out"),
                             "out_vs_no_out": ("out", "no_out"),
                             "python_vs_compiled_chain": ("no_out_python", "no_out")}.items():
        if num not in d["variants"]:
            assert name not in d["ratios"]
            continue
        a, b = d["variants"][num]["wall_s"]["median"], d["variants"][den]["wall_s"]["median"]
        assert d["ratios"][name]["ratio"] == pytest.approx(a / b)
    json.dumps(d.to_json(), allow_nan=False)
    table = bench.format_replay_table(d)
    assert all(r["label"] in table for r in d["variants"].values())
    goal_line = next(line for line in table.splitlines() if line.startswith("goal"))
    assert goal_line.count("(met)") == sum(g["met"].values())
    assert goal_line.count("(not met)") == 2 - sum(g["met"].values())


def test_bench_replay_of_a_given_log(short_run):
    log, summary = short_run
    d = bench.bench_replay(log, repeat=2, python_runs=1, warmup=1, progress=False)
    _check_replay_result(d, repeat=2, python_runs=1, warmup=1)
    assert d["log"] == str(log) and d["log_recorded"] is None and d["ticks"] == summary["ticks"]
    assert d["python_repetitions"] == [1] and d["finalized"] and d["rate_hz"] == 1000.0
    assert d["duration_s"] == pytest.approx(2.0, abs=0.01)  # the recorded span of deadlines


def test_bench_replay_records_a_live_run_when_no_log_is_given():
    d = bench.bench_replay(None, duration_s=1.0, repeat=1, python_runs=0, warmup=0, progress=False, realtime=False)
    _check_replay_result(d, repeat=1, python_runs=0, warmup=0)
    rec = d["log_recorded"]
    assert rec["ticks"] == d["ticks"] and rec["ticks"] + rec["missed_deadlines"] == rec["deadlines"] == 1000
    assert rec["record"]["written"] == rec["ticks"] and rec["record"]["drops"] == 0
    assert "recorded live" in bench.format_replay_table(d)


def test_bench_replay_refuses_bad_input(tmp_path):
    for kw in ({"repeat": 0}, {"repeat": 2, "python_runs": 3}, {"python_runs": -1}, {"warmup": -1}):
        with pytest.raises(InputError):
            bench.bench_replay(tmp_path, progress=False, **kw)
    with pytest.raises(InputError):
        bench.bench_replay(tmp_path / "nope", progress=False)
    with pytest.raises(InputError):
        bench.bench_replay(None, duration_s=0.0, progress=False)


def test_cli_bench_replay(short_run, capsys):
    log, _ = short_run
    assert main(["bench", "replay", "--log", str(log), "--repeat", "1", "--python-runs", "0"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Replay benchmark:") and "--out (MCAP + Rerun)" in out and "goal (issue 7)" in out
    assert main(["bench", "replay", "--log", str(log), "--repeat", "1", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["benchmark"] == "replay" and list(d["variants"]) == REPLAY_VARIANTS
    assert d["identity"]["all_bit_identical"] and d["warmup"] == 1 and d["python_runs"] == 1
    assert main(["bench", "replay", "--log", str(log / "nope")]) == 2
    assert main(["bench", "replay", "--log", str(log), "--repeat", "1", "--python-runs", "2"]) == 2
