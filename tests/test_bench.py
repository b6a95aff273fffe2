"""bench_tick and bench_loop: structure and counts of the results on tiny runs (never timing)."""

import json

import numpy as np
import pytest

from teleop import bench
from teleop.cli import main
from teleop.errors import InputError

TICK_KEYS = {"benchmark", "robot", "ee", "nq", "nv", "dt_s", "ticks", "warmup", "seed", "settle_s", "interleave",
             "target", "controller", "placo", "timer", "machine", "methods"}
LOOP_KEYS = {"benchmark", "rate_hz", "duration_s", "method", "source", "spin_margin_s", "goal", "machine",
             "variants"}
VARIANT_KEYS = {"ticks", "deadlines", "missed_deadlines", "lateness_us", "compute_us", "scheduler", "affinity",
                "load1_before", "goal_met"}


def test_bench_tick_structure_and_counts(arm7):
    d = bench.bench_tick(arm7, ticks=300, methods=["dls", "pinv"], warmup=50, settle_s=0.1, progress=False)
    assert TICK_KEYS <= set(d) and d["benchmark"] == "tick" and d["ticks"] == 300 and d["warmup"] == 50
    assert list(d["methods"]) == ["dls", "pinv", "placo"]  # placo always, last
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
    assert placo["passes"] == 2 and placo["timed_ticks"] == 600 and len(placo["median_us_per_pass"]) == 2
    assert placo["median_vs_placo"] == 1.0
    json.dumps(d, allow_nan=False)
    table = bench.format_tick_table(d)
    assert all(name in table for name in ("dls", "pinv", "placo"))


def test_bench_tick_all_lanes_in_one_pass(arm7):
    d = bench.bench_tick(arm7, ticks=50, methods=["dls", "gd"], warmup=10, interleave="all", progress=False)
    assert list(d["methods"]) == ["dls", "gd", "placo"] and d["interleave"] == "all"
    assert d["methods"]["placo"]["passes"] == 1 and d["methods"]["placo"]["timed_ticks"] == 50
    assert all(r["pos_err_m"]["max"] is None for r in d["methods"].values())  # 60 ticks < settle_s = 1 s
    json.dumps(d, allow_nan=False)
    assert "-" in bench.format_tick_table(d)
    with pytest.raises(InputError):
        bench.bench_tick(arm7, ticks=10, interleave="some", progress=False)


def test_tick_references_start_at_the_arm(arm7):
    cfg = bench._tick_config("dls", bench.TICK_DT)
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
    d = bench.bench_loop(duration_s=0.2, progress=False)
    assert LOOP_KEYS <= set(d) and d["benchmark"] == "loop" and d["method"] == "dls"
    assert list(d["variants"]) == ["controller", "empty"]
    for v in d["variants"].values():
        assert VARIANT_KEYS <= set(v)
        assert v["deadlines"] == 200  # 0.2 s at 1 kHz: deadlines 0 .. 199
        assert v["ticks"] + v["missed_deadlines"] == v["deadlines"]
        assert set(v["lateness_us"]) == {"p50", "p99", "p99.9", "max"}
        assert v["goal_met"] == (v["missed_deadlines"] == 0 and v["lateness_us"]["p99.9"] <= 100.0)
    assert sum(d["variants"]["controller"]["status_counts"].values()) == d["variants"]["controller"]["ticks"]
    json.dumps(d, allow_nan=False)
    assert "controller" in bench.format_loop_table(d) and "empty" in bench.format_loop_table(d)
    with pytest.raises(InputError):
        bench.bench_loop(duration_s=0.0, progress=False)


def test_cli_bench_tick_and_loop(capsys):
    assert main(["bench", "tick", "--ticks", "20", "--warmup", "0", "--methods", "dls", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert list(d["methods"]) == ["dls", "placo"] and d["ticks"] == 20
    assert main(["bench", "loop", "--duration", "0.05", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert all(v["ticks"] + v["missed_deadlines"] == v["deadlines"] for v in d["variants"].values())
    assert main(["bench", "loop", "--duration", "0.05", "--methods", "dls,pinv"]) == 2
    assert main(["bench", "tick", "--ticks", "5", "--methods", "left-pinv"]) == 2
