"""`teleop compare` on a short scripted circle (2 s, radius 0.1 m, period 10 s, 60 Hz): pinv and dls beside
placo. Counts and values only, never timing asserts (the tick times are only checked to be there)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from teleop.compare import PLOT_FILES, add_compare_parser, cmd_compare, compare, format_table
from teleop.config import load
from teleop.control.controller import Status
from teleop.errors import InputError, TeleopError

RERUN = shutil.which("rerun", path=str(Path(rr.__file__).parents[4] / "bin")) or shutil.which("rerun")
HAVE_MPL = importlib.util.find_spec("matplotlib") is not None
DURATION_S, RATE_HZ, TF_EVERY = 2.0, 1000.0, 10
NAMES = ["pinv", "dls", "placo"]
NJ = 7  # arm7's joints


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    cfg = load(None, {"source.radius_m": 0.1, "source.period_s": 10.0, "source.rate_hz": 60.0})
    d = compare("scripted:circle", methods="pinv,dls", config=cfg, duration_s=DURATION_S,
                out_plots=out / "plots" if HAVE_MPL else None, rrd_path=out / "compare.rrd", tf_every=TF_EVERY)
    return d, out


def _finite(x) -> bool:
    return x is not None and math.isfinite(x)


def test_every_method_and_placo_with_finite_numbers(result):
    d, _ = result
    assert list(d["methods"]) == NAMES
    assert d["ticks"] == int(DURATION_S * RATE_HZ) and d["source"]["trajectory"] == "circle"
    for name, r in d["methods"].items():
        for key in ("pos_err_m", "rot_err_rad"):
            assert all(_finite(r[key][s]) for s in ("mean", "p99", "max")), (name, key, r[key])
            assert 0 <= r[key]["mean"] <= r[key]["p99"] <= r[key]["max"]
        assert all(_finite(r["joint_dist_to_placo_rad"][s]) for s in ("mean", "max"))
        assert _finite(r["tick_us"]["median"]) and _finite(r["tick_us"]["p99"]) and _finite(r["median_vs_placo"])
        assert r["error_samples"] == d["ticks"] - d["settle_ticks"] == 1000
        assert sum(r["status"].values()) == d["ticks"]
        assert r["clamps"] == {c: r["status"].get(c, 0) for c in ("velocity-clamped", "joint-limit")}
    json.dumps(d, allow_nan=False)  # one strict JSON object


def test_placo_is_the_baseline(result):
    d, _ = result
    p = d["methods"]["placo"]
    assert p["median_vs_placo"] == 1.0
    assert p["joint_dist_to_placo_rad"] == {"mean": 0.0, "max": 0.0}
    assert p["passes"] == 2 and p["identical_passes"]  # placo computes the same trajectory in each pass
    assert set(p["status"]) <= {"ok", "velocity-clamped", "joint-limit"}  # no failed QP
    assert d["placo"]["posture_weight"] == 1e-3 and d["placo"]["regularization"] == pytest.approx(9e-6)


def test_tracking_within_2_mm_and_10_mrad_after_settling(result):
    d, _ = result
    for name in NAMES:
        r = d["methods"][name]
        assert r["pos_err_m"]["max"] <= 2e-3, (name, r["pos_err_m"])
        assert r["rot_err_rad"]["max"] <= 0.01, (name, r["rot_err_rad"])
    for name in ("pinv", "dls"):
        r = d["methods"][name]
        assert r["ref_mismatch_ticks"] == 0  # the Pipeline shaped the very reference placo got
        assert 0 < r["joint_dist_to_placo_rad"]["max"] < 0.5
        assert r["status"].get(Status.HALTED.label, 0) <= 1 and "rejected-input" not in r["status"]


def test_table_names_every_method(result):
    d, _ = result
    text = format_table(d)
    rows = {line.split()[0] for line in text.splitlines() if line.split()}
    assert set(NAMES) <= rows
    assert "1.00x" in next(line for line in text.splitlines() if line.startswith("placo "))


@pytest.mark.skipif(not HAVE_MPL, reason="matplotlib is not installed")
def test_plots_are_png_files(result):
    d, out = result
    assert [Path(p).name for p in d["plots"]] == list(PLOT_FILES)
    for p in d["plots"]:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p


@pytest.mark.skipif(RERUN is None, reason="no rerun CLI")
def test_rrd_verifies_and_holds_both_arms(result):
    d, out = result
    path = out / "compare.rrd"
    assert d["rrd"] == str(path) and d["rrd_method"] == "dls"
    subprocess.run([RERUN, "analytics", "disable"], capture_output=True, timeout=60)
    res = subprocess.run([RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr

    rows: dict[str, int] = {}
    children: dict[str, set] = {}
    static_children = set()
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        cols = {f.name: i for i, f in enumerate(rb.schema)}
        child = next((c for c in cols if c.endswith("Transform3D:child_frame")), None)
        if chunk.is_static:
            if child is not None and chunk.entity_path == "/placo/attach":
                static_children.update(x for v in rb.column(cols[child]).to_pylist() for x in v)
            continue
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        if child is not None:
            children.setdefault(chunk.entity_path, set()).update(
                x for v in rb.column(cols[child]).to_pylist() if v for x in v)
    kept = math.ceil(d["ticks"] / TF_EVERY)
    assert rows["/tf"] == kept * NJ and rows["/placo/tf"] == kept * NJ  # our arm and placo's, same ticks
    assert children["/tf"] == {f"link{i}" for i in range(1, 8)}
    assert children["/placo/tf"] == {f"placo/link{i}" for i in range(1, 8)}
    assert static_children == {"placo/link0"}  # the ghost hangs off our root link
    assert rows["/series/error/placo/position_m"] == d["ticks"] == rows["/series/error/position_m"]


def _cli(*argv: str):
    p = argparse.ArgumentParser(prog="teleop")
    add_compare_parser(p.add_subparsers(dest="cmd", required=True))
    return p.parse_args(["compare", *argv])


def test_cli_json(capsys):
    args = _cli("--source", "scripted:line", "--methods", "dls", "--duration", "0.3", "--settle", "0.1", "--json",
                "--set", "source.period_s=4")
    assert cmd_compare(args) == 0
    d = json.loads(capsys.readouterr().out)
    assert list(d["methods"]) == ["dls", "placo"] and d["ticks"] == 300
    assert d["source"]["trajectory"] == "line" and d["source"]["period_s"] == 4.0


def test_cli_refuses_bad_sources():
    with pytest.raises(InputError, match="exactly one"):
        cmd_compare(_cli("--methods", "dls"))
    with pytest.raises(InputError, match="scripted:NAME"):
        cmd_compare(_cli("--source", "udp://127.0.0.1:5555"))
    with pytest.raises(InputError, match="unknown trajectory"):
        compare("scripted:spiral", duration_s=0.1)
    with pytest.raises(InputError, match="unknown IK method"):
        compare("scripted:circle", methods="newton", duration_s=0.1)
    with pytest.raises(InputError, match="rrd_method"):
        compare("scripted:circle", methods="pinv", duration_s=0.1, rrd_path="x.rrd", rrd_method="dls")


def test_a_missing_log_is_a_clear_error(tmp_path):
    with pytest.raises(TeleopError, match="load_log|no such log"):
        compare(tmp_path / "nothing", methods="dls")


@pytest.mark.skipif(importlib.util.find_spec("teleop.replay") is None, reason="teleop.replay is not there yet")
def test_a_recorded_run_is_compared_on_its_own_targets(tmp_path):
    from teleop.replay import load_log
    from teleop.runner import run

    cfg = load(None, {"source.trajectory": "circle", "run.duration_s": 0.6, "record.rerun": False})
    run(cfg, out_dir=tmp_path / "run", install_signals=False)
    log = load_log(tmp_path / "run")
    d = compare(tmp_path / "run", methods="dls", settle_s=0.3)
    assert d["source"]["kind"] == "log" and d["source"]["config"] == "recorded"
    assert d["ticks"] == log.ticks and d["source"]["targets"] == len(log.inputs)
    assert list(d["methods"]) == ["dls", "placo"]
    for r in d["methods"].values():
        assert _finite(r["pos_err_m"]["max"]) and sum(r["status"].values()) == log.ticks
    assert d["methods"]["dls"]["ref_mismatch_ticks"] == 0


def test_same_stream_for_everyone():
    """Without the posture term placo and dls solve nearly the same problem: the arms nearly coincide."""
    d = compare("scripted:circle", methods="dls", duration_s=1.5, settle_s=0.5,
                overrides=["ik.posture_weight=0", "source.period_s=10"])
    assert d["placo"]["posture_weight"] == 0.0
    assert d["methods"]["dls"]["joint_dist_to_placo_rad"]["max"] < 1e-3
    assert np.isclose(d["methods"]["dls"]["pos_err_m"]["mean"], d["methods"]["placo"]["pos_err_m"]["mean"],
                      rtol=0.05)
