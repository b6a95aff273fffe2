"""`teleop compare` on a short scripted circle (2 s, radius 0.1 m, period 10 s, 60 Hz): pinv and dls beside
placo. Counts and values only, never timing asserts (the tick times are only checked to be there)."""

from __future__ import annotations

import argparse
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
DURATION_S, RATE_HZ, TF_EVERY = 2.0, 1000.0, 10
NAMES = ["pinv", "dls", "placo"]
NJ = 7  # arm7's joints


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    cfg = load(None, {"source.radius_m": 0.1, "source.period_s": 10.0, "source.rate_hz": 60.0})
    d = compare("scripted:circle", methods="pinv,dls", config=cfg, duration_s=DURATION_S,
                out_plots=out / "plots", rrd_path=out / "compare.rrd", tf_every=TF_EVERY)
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
    json.dumps(d.to_json(), allow_nan=False)  # one strict JSON object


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


def test_plots_are_png_files(result):
    d, out = result
    assert [Path(p).name for p in d["plots"]] == list(PLOT_FILES)
    for p in d["plots"]:
        data = Path(p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p


def test_rrd_verifies_and_holds_both_arms(result):
    d, out = result
    assert RERUN, "no rerun CLI next to rerun-sdk (a dependency)"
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


def test_a_recorded_run_is_compared_on_its_own_targets(tmp_path):
    from teleop.record.log import load_log
    from teleop.runner import run

    cfg = load(None, {"source.trajectory": "circle", "run.duration_s": 0.6, "record.rerun": False,
                      "loop.realtime": False})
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


# ---------------------------------------------------------------------------- the slow circle, full period
SLOW_CIRCLE = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "slow_circle.toml"
FULL_S, SETTLE_S = 11.0, 1.0  # one 10 s period after 1 s of settling


@pytest.fixture(scope="module")
def slow_circle(tmp_path_factory):
    out = tmp_path_factory.mktemp("slow_circle")
    d = compare("scripted:circle", methods="pinv,dls", config=SLOW_CIRCLE, duration_s=FULL_S, settle_s=SETTLE_S,
                out_dir=out / "logs")
    return d, out / "logs"


def test_slow_circle_is_the_issue_s_stream(slow_circle):
    d, _ = slow_circle
    src = d["source"]
    assert (src["trajectory"], src["radius"], src["period_s"], src["rate_hz"]) == ("circle", 0.1, 10.0, 60.0)
    assert d["ticks"] == 11000 and d["settle_ticks"] == 1000 and d["rate_hz"] == 1000.0
    assert src["targets"] == 660  # 60 Hz for 11 s


def test_slow_circle_every_solver_tracks_within_2_mm_and_10_mrad(slow_circle):
    d, _ = slow_circle
    for name in NAMES:
        r = d["methods"][name]
        assert r["error_samples"] == 10000, name
        assert r["pos_err_m"]["max"] <= 2e-3, (name, r["pos_err_m"])
        assert r["rot_err_rad"]["max"] <= 0.01, (name, r["rot_err_rad"])
    # the fair posture: placo rests where we rest, its arm stays on ours
    for name in ("pinv", "dls"):
        assert d["methods"][name]["joint_dist_to_placo_rad"]["max"] < 1e-3, name


def test_placo_posture_is_the_null_space_mapping(slow_circle):
    d, _ = slow_circle
    p = d["placo"]
    assert p["posture_mapping"] == "null-space"
    r = p["regularization"] + 1e-8  # + placo's internal regularisation
    assert p["posture_task_weight"] == pytest.approx(r * 1e-3 / (1 - 1e-3), rel=1e-12)


def _recomputed(e: np.ndarray) -> dict:
    e = e[np.isfinite(e)]
    return {"mean": float(e.mean()), "p99": float(np.percentile(e, 99)), "max": float(e.max())}


def test_slow_circle_table_equals_its_written_logs(slow_circle):
    """Every number of the error and joint-distance columns, recomputed from the MCAP logs compare wrote
    (one run folder per method and placo), is the table's, bit for bit; so are the status counts."""
    from teleop.record.log import load_log
    from teleop.robot import Robot

    d, out = slow_circle
    assert set(d["logs"]) == set(NAMES)
    assert json.loads((out / "compare.json").read_text())["methods"] == d["methods"]
    logs = {name: load_log(d["logs"][name]) for name in NAMES}
    s = d["settle_ticks"]
    robot = Robot.from_urdf_string(logs["placo"].urdf_text, logs["placo"].ee_frame)
    table = {line.split()[0]: line.split()[1:] for line in format_table(d).splitlines() if line.split()}
    for name, log in logs.items():
        r = d["methods"][name]
        assert log.ticks == d["ticks"] and log.finalized and log.method == name and log.warnings == []
        assert len(log.inputs) == d["source"]["targets"]
        assert np.array_equal(log.deadline_s, np.arange(d["ticks"]) * (1.0 / 1000.0))  # the stream's t
        pos, rot = _recomputed(log.err_pos_m[s:]), _recomputed(log.err_rot_rad[s:])
        assert pos == r["pos_err_m"] and rot == r["rot_err_rad"], name
        # per row, as compare computes it (a norm over axis=1 sums in another order: the last bit differs)
        dist = np.array([float(np.linalg.norm(robot.difference(a, b)))
                         for a, b in zip(log.q[s:], logs["placo"].q[s:])])
        assert {"mean": float(dist.mean()), "max": float(dist.max())} == r["joint_dist_to_placo_rad"], name
        labels = {int(st): st.label for st in Status}
        codes, counts = np.unique(log.status, return_counts=True)
        got = {labels[int(c)]: int(n) for c, n in zip(codes, counts)}
        if name == "placo":  # placo's own codes, written as teleop statuses (qp-failed -> halted)
            got = {{"halted": "qp-failed"}.get(k, k): v for k, v in got.items()}
        assert got == r["status"], name
        # ... and the printed row shows those numbers
        printed = table[name][:8]
        want = [f"{x * 1e3:.3g}" for x in (*pos.values(), *rot.values())] + \
            [f"{r['joint_dist_to_placo_rad'][k]:.3g}" for k in ("mean", "max")]
        assert printed == want, (name, printed, want)


def test_slow_circle_lane_logs_replay_bit_identically(slow_circle):
    """A method's log is its lane's Pipeline, exactly as teleop run records one: replay re-runs it bit for bit."""
    from teleop.replay import replay

    d, _ = slow_circle
    rep = replay(d["logs"]["dls"])
    assert rep["bit_identical"] and rep["max_abs_dq"] == 0.0 and rep["ticks"] == d["ticks"], rep["differences"]
    assert not rep["what_if"] and rep["method"] == {"recorded": "dls", "replayed": "dls"}


def test_compare_cli_writes_logs(tmp_path, capsys):
    from teleop.record.log import load_log

    args = _cli("--source", "scripted:circle", "--methods", "dls", "--duration", "0.3", "--settle", "0.1",
                "--json", "--out", str(tmp_path / "cmp"))
    assert cmd_compare(args) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["logs"] == {"dls": str(tmp_path / "cmp" / "dls"), "placo": str(tmp_path / "cmp" / "placo")}
    for name in ("dls", "placo"):
        assert (tmp_path / "cmp" / name / "config.toml").is_file()
        assert load_log(tmp_path / "cmp" / name).ticks == 300
    assert (tmp_path / "cmp" / "compare.txt").read_text().startswith("Compare: scripted circle")


def test_null_space_posture_mapping_pulls_as_ours(arm7):
    """One placo QP at a reached target (e = 0): in the null space of J it moves exactly the fraction w of
    the way to q_rest, as our pinv / dls posture term (I - J+ J) w (q_rest - q) does."""
    from teleop.ik.reference import PlacoReference, posture_task_weight

    rng = np.random.default_rng(3)
    q_rest = arm7.middle()
    q = q_rest + rng.uniform(-0.3, 0.3, arm7.nq)
    _, J = arm7.fk_jacobian(q)
    N = np.eye(arm7.nv) - np.linalg.pinv(J) @ J
    for w in (1e-3, 0.1, 0.5):
        ref = PlacoReference(arm7, posture_weight=w, q_rest=q_rest, regularization=9e-6, posture_mapping="null-space")
        assert ref.posture_task_weight == posture_task_weight(w, 9e-6 + 1e-8)
        ref.set_q(q)
        ref.set_target(arm7.fk(q))
        ref.solver.solve(True)
        dq = ref.get_q() - q
        ours = w * N @ (q_rest - q)
        assert np.linalg.norm(N @ dq - ours) <= 1e-8 * np.linalg.norm(ours), w
        assert np.linalg.norm(dq - ours) <= 0.01 * np.linalg.norm(ours), w  # the task part: a small effect
    raw = PlacoReference(arm7, posture_weight=1e-3, q_rest=q_rest)
    assert raw.posture_mapping == "weight" and raw.posture_task_weight == 1e-3  # the default, unchanged
    with pytest.raises(InputError, match="posture_mapping"):
        PlacoReference(arm7, posture_weight=1e-3, posture_mapping="soft")


def test_lag_ticks_finds_the_shift_of_a_delayed_trajectory():
    """compare's lag_ms: the shift minimising the RMS of p[k] - p_goal[k - s]: exact on a delayed copy; NaN goals
    (before the first) are left out; too short a run gives None."""
    from teleop.compare.result import lag_ticks

    t = np.arange(3000) * 1e-3
    goal = np.stack([np.sin(2 * np.pi * t / 1.3), np.cos(2 * np.pi * t / 0.7), 0.1 * t], axis=1)
    for shift in (0, 1, 7, 120):
        p = np.roll(goal, shift, axis=0)
        p[:shift] = goal[0]
        g = goal.copy()
        g[:50] = np.nan
        assert lag_ticks(p, g, settle=400) == shift
    assert lag_ticks(goal[:100], goal[:100], settle=0) is None
