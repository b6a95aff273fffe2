"""The reference scenarios (configs/scenarios/*.toml) and the recordings kept in tests/data.

- every scenario is a valid config with the parameters its comment promises;
- in simulated time (Run.build's parts driven tick by tick, as replay drives them) each behaves as described:
  no NaN, joint limits kept, joint velocities and accelerations within their limits, plus the scenario's own
  expectation (tracking, velocity clamps, singular slowdown / halt, coming to rest before an unreachable
  target, jumps absorbed);
- each runs as `teleop run --config configs/scenarios/NAME.toml --duration 1.5` (a subprocess, real time;
  lossy_30hz fed over UDP with loss) and `teleop replay --strict` of its log is bit-identical;
- ScriptedSource's loss (the stream-with-loss feature the scripted source lacked);
- every recording in tests/data replays bit for bit on this machine (skipped, with the fields, only when the
  bits differ AND a library differs from the recording's: a package version, the BLAS build or its runtime
  core; any other difference of the bits fails, naming the fingerprint fields that differ, a changed
  controller arithmetic version included).
Counts and states only, never timing.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from teleop.config import load
from teleop.control.controller import Status
from teleop.control.pipeline import Pipeline
from teleop.errors import InputError
from teleop.runner import Run, scripted_trajectory
from teleop.sources.scripted import ScriptedSource, make_trajectory

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS_DIR = ROOT / "configs" / "scenarios"
DATA = Path(__file__).resolve().parents[1] / "data"
SCENARIOS = ("slow_circle", "fast_figure8", "singular_reach", "unreachable", "jumps", "lossy_30hz",
             "hand_90hz", "phone_30hz", "vr_60hz")
NOISY = ("hand_90hz", "phone_30hz", "vr_60hz")  # the noisy operators (tests/unit/test_filters.py measures them)
KEPT = ("slow_circle", "jumps", "lossy_30hz")   # the recordings in tests/data
RUN_S = 1.5


def _make_recordings():
    spec = importlib.util.spec_from_file_location("make_recordings", DATA / "make_recordings.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cfg(name: str, **overrides):
    return load(SCENARIOS_DIR / f"{name}.toml", overrides or None)


# ---------------------------------------------------------------------------- the files
def test_the_scenarios_are_valid_configs_with_their_parameters():
    assert sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")) == sorted(SCENARIOS)
    c = {name: _cfg(name) for name in SCENARIOS}
    s = {name: cfg.source for name, cfg in c.items()}
    assert (s["slow_circle"].trajectory, s["slow_circle"].radius_m, s["slow_circle"].period_s,
            s["slow_circle"].rate_hz) == ("circle", 0.1, 10.0, 60.0)
    assert c["slow_circle"].run.duration_s == 11.0
    assert s["fast_figure8"].trajectory == "figure8" and s["fast_figure8"].period_s < 4.0
    assert s["singular_reach"].trajectory == s["unreachable"].trajectory == "line"
    assert 2 * s["unreachable"].amplitude_m >= 1.0          # far beyond the arm's ~0.14 m
    assert (s["jumps"].trajectory, s["jumps"].rate_hz, s["jumps"].jitter_s) == ("line", 4.0, 0.0)
    assert 1.0 / s["jumps"].rate_hz > c["jumps"].shaping.max_period_s  # each interval is a pause: jumps
    assert c["jumps"].safety.hold_after_s > 1.0 / s["jumps"].rate_hz
    assert s["lossy_30hz"].kind == "udp" and c["lossy_30hz"].shaping.default_period_s == pytest.approx(1 / 30)
    h, ph, vr = s["hand_90hz"], s["phone_30hz"], s["vr_60hz"]
    assert (h.rate_hz, h.noise_m, h.noise_rad) == (90.0, 0.002, 0.0087)  # 2 mm / 0.5 deg
    assert math.isclose(math.degrees(h.noise_rad), 0.5, rel_tol=0.01)
    assert (ph.rate_hz, ph.loss) == (30.0, 0.02) and ph.burst_prob > 0 and ph.burst_s > 0
    assert (vr.rate_hz, vr.jitter_s) == (60.0, 0.005)
    for name in NOISY:
        assert c[name].shaping.filter == "one-euro" and s[name].kind == "scripted"
        assert c[name].shaping.default_period_s == pytest.approx(1.0 / s[name].rate_hz)
    for cfg in c.values():  # the rest is the defaults
        assert cfg.robot == load(None).robot and cfg.ik == load(None).ik and cfg.loop == load(None).loop


# ---------------------------------------------------------------------------- simulated time
def _simulate(cfg, seconds: float, source=None) -> dict:
    """Run.build's controller, arm and (scripted) source on a simulated clock, tick by tick."""
    now = [0.0]
    r = Run.build(cfg, clock=lambda: now[0])
    src = r.source if source is None else source(r, lambda: now[0])
    pipe = Pipeline(r.controller, r.sim, cfg.shaping.to_shaping_config())
    dt = 1.0 / cfg.loop.rate_hz
    n = int(round(seconds / dt))
    q = np.empty((n, r.robot.nq))
    v = np.empty((n, r.robot.nv))
    ee = np.empty((n, 3))
    err = np.empty(n)
    status = np.empty(n, int)
    targets = []
    for k in range(n):
        now[0] = k * dt
        target = src.poll()
        if target is not None:
            targets.append(target)
        q[k] = pipe.q
        ee[k] = r.robot.fk(q[k]).translation
        _, _, status[k] = pipe.step(target, now[0])
        v[k] = pipe.state.v
        err[k] = pipe.state.err_pos_m
    return {"robot": r.robot, "cfg": cfg, "q": q, "v": v, "ee": ee, "err": err, "status": status,
            "targets": targets, "source": src, "dt": dt, "p0": ee[0]}


def _counts(status) -> dict:
    c = np.bincount(status, minlength=len(Status))
    return {s.label: int(c[s]) for s in Status if c[s]}


def _assert_safe(robot, cfg, q, v, where=""):
    """No NaN, joint limits kept, |v| <= v_max and |dv| <= a_max dt between ticks (the controller's limits)."""
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(v)), where
    assert all(robot.within_limits(x, tol=1e-9) for x in q), where
    v_max = robot.velocity_limit * cfg.safety.velocity_scale
    dv_max = robot.acceleration_limit * cfg.safety.acceleration_scale / cfg.loop.rate_hz
    assert np.all(np.abs(v) <= v_max * (1 + 1e-9)), where
    assert np.all(np.abs(np.diff(v, axis=0)) <= dv_max * (1 + 1e-9) + 1e-12), where


def test_slow_circle_is_tracked_closely():
    s = _simulate(_cfg("slow_circle"), 2.0)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    assert np.nanmax(s["err"][1000:]) < 2e-3


def test_fast_figure8_binds_the_velocity_limits():
    s = _simulate(_cfg("fast_figure8"), 2.5)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    c = _counts(s["status"])
    assert c.get("velocity-clamped", 0) > 0.5 * len(s["status"]), c
    assert np.nanmax(s["err"][1000:]) < 0.01  # a few mm behind, not lost
    assert np.ptp(s["ee"][:, 0]) > 0.12 and np.ptp(s["ee"][:, 1]) > 0.06  # it did draw the figure


def test_singular_reach_slows_and_halts_at_the_singularity_and_comes_back():
    s = _simulate(_cfg("singular_reach"), 3.0)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    c = _counts(s["status"])
    assert c.get("singular-slowdown", 0) > 0 and c.get("singular-halt", 0) > 0, c
    reach = s["ee"][:, 0] - s["p0"][0]
    assert 0.1 < reach.max() < 0.2  # up to full extension (~0.14 m with this orientation), not beyond
    assert reach[-1] < 0.5 * reach.max()  # and back with the target


def test_unreachable_target_the_arm_moves_smoothly_out_and_comes_to_rest():
    s = _simulate(_cfg("unreachable"), 2.5)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    x = s["ee"][:, 0] - s["p0"][0]
    assert np.all(np.diff(x) >= -1e-6)  # always toward the target: no lurch back
    assert s["err"][-1] > 1.0  # the target is far out of reach
    assert np.abs(s["v"][-1]).max() < 1e-9  # at rest (the singularity guard stops it at full extension)
    assert Status(s["status"][-1]) == Status.SINGULAR_HALT
    assert 0.1 < x[-1] < 0.2


def test_jumps_are_absorbed_by_the_limits():
    s = _simulate(_cfg("jumps"), 2.0)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    p = np.array([t.position_m for t in s["targets"]])
    assert len(p) == 8  # t = 0, 0.25, ..., 1.75
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 0.05)  # every one a 5 cm jump
    c = _counts(s["status"])
    assert c.get("velocity-clamped", 0) > 0.5 * len(s["status"]), c
    assert "stale-hold" not in c  # it keeps tracking between jumps
    assert c.get("halted", 0) <= 1  # the first tick, before any target


def test_lossy_30hz_with_the_scripted_loss():
    """The lossy scenario's receiver config with the scripted source's loss (20 %) at 30 Hz."""
    cfg = _cfg("lossy_30hz", **{"source.kind": "scripted", "source.trajectory": "circle",
                                "source.radius_m": 0.05, "source.period_s": 4.0, "source.rate_hz": 30.0})

    def lossy(r, clock):
        return ScriptedSource(scripted_trajectory(cfg, r.robot.fk(r.q0)), rate_hz=30.0, jitter_s=0.003,
                              clock=clock, seed=1, loss=0.2)

    s = _simulate(cfg, 3.0, source=lossy)
    _assert_safe(s["robot"], s["cfg"], s["q"], s["v"])
    c = s["source"].counters
    assert 89 <= c.emitted <= 91 and c.lost > 0 and c.emitted == c.returned + c.superseded + c.lost
    seqs = [t.seq for t in s["targets"]]
    assert len(seqs) == c.returned and max(np.diff(seqs)) >= 2  # gaps where targets were lost
    assert np.nanmax(s["err"][1000:]) < 0.01


# ---------------------------------------------------------------------------- ScriptedSource loss
def _poll_all(src, clock, seconds=4.0, dt=0.001):
    out = []
    for k in range(int(seconds / dt)):
        clock[0] = k * dt
        t = src.poll()
        if t is not None:
            out.append(t)
    return out


def _source(loss, seed=5, jitter=0.003):
    clock = [0.0]
    return ScriptedSource(make_trajectory("circle"), rate_hz=60.0, jitter_s=jitter, clock=lambda: clock[0],
                          seed=seed, loss=loss), clock


def test_scripted_loss_drops_a_seeded_fraction_and_leaves_the_rest_unchanged():
    plain, c0 = _source(0.0)
    lossy, c1 = _source(0.25)
    a, b = _poll_all(plain, c0), _poll_all(lossy, c1)
    by_seq = {t.seq: t for t in a}
    assert len(a) == plain.counters.emitted == 240 and plain.counters.lost == 0
    c = lossy.counters
    assert c.emitted == 240 and c.emitted == c.returned + c.superseded + c.lost
    assert 0.15 * 240 < c.lost < 0.35 * 240 and len(b) == c.returned
    for t in b:  # the survivors are the lossless source's targets, bit for bit (same jitter draws)
        u = by_seq[t.seq]
        assert t.sender_time_s == u.sender_time_s and np.array_equal(t.position_m, u.position_m)
    again, c2 = _source(0.25)
    assert [t.seq for t in _poll_all(again, c2)] == [t.seq for t in b]  # seeded
    other, c3 = _source(0.25, seed=6)
    assert [t.seq for t in _poll_all(other, c3)] != [t.seq for t in b]


def test_scripted_loss_zero_is_the_old_source():
    new, c0 = _source(0.0, seed=9)
    clock = [0.0]
    old = ScriptedSource(make_trajectory("circle"), rate_hz=60.0, jitter_s=0.003, clock=lambda: clock[0], seed=9)
    a, b = _poll_all(new, c0), _poll_all(old, clock)
    assert [(t.seq, t.sender_time_s) for t in a] == [(t.seq, t.sender_time_s) for t in b]


@pytest.mark.parametrize("bad", [-0.1, 1.0, math.nan, "0.2"])
def test_scripted_loss_must_be_a_probability(bad):
    with pytest.raises(InputError, match="loss"):
        ScriptedSource(make_trajectory("hold"), loss=bad)


# ---------------------------------------------------------------------------- teleop run -> teleop replay
def _check_log(log, cfg_name: str):
    from teleop.robot import Robot

    assert log.finalized and log.ticks > 0 and log.contiguous
    robot = Robot.from_urdf_string(log.urdf_text, log.ee_frame)
    cfg = log.config
    _assert_safe(robot, cfg, log.q, log.v_cmd, cfg_name)
    assert np.all(np.isfinite(log.q_cmd)) and all(robot.within_limits(x, tol=1e-9) for x in log.q_cmd)


def _replay_cli(path, capsys) -> tuple[int, dict]:
    from teleop.cli import main

    capsys.readouterr()
    code = main(["replay", str(path), "--strict", "--json"])
    return code, json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_runs_records_and_replays_bit_identically(name, tmp_path, capsys):
    from teleop.record.log import load_log

    res = _make_recordings().record(name, tmp_path / name, duration_s=RUN_S)
    assert res.returncode == 0, res.stdout + res.stderr
    assert not (tmp_path / name / "run.rrd").exists()
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    log = load_log(tmp_path / name)
    rec, want = log.config.to_dict(), _cfg(name).to_dict()  # the scenario's config, as recorded
    assert {k: v for k, v in rec.items() if k not in ("run", "record", "source")} == \
        {k: v for k, v in want.items() if k not in ("run", "record", "source")}
    assert {k: v for k, v in rec["source"].items() if k != "url"} == \
        {k: v for k, v in want["source"].items() if k != "url"}
    assert rec["run"]["duration_s"] == RUN_S and rec["record"]["rerun"] is False
    assert summary["ticks"] == log.ticks and summary["record"]["lost"] == 0
    _check_log(log, name)
    if name == "lossy_30hz":
        st = res.stream
        assert st.dropped_by_loss > 0 and 0 < len(log.inputs) <= st.sent
        seqs = sorted(t.seq for t in log.inputs.values())
        assert max(np.diff(seqs)) >= 2  # the lost targets are missing
    else:
        assert len(log.inputs) > 0
    code, rep = _replay_cli(tmp_path / name, capsys)
    assert code == 0 and rep["bit_identical"] and rep["max_abs_dq"] == 0.0, rep["differences"]
    assert rep["ticks"] == log.ticks and rep["fingerprint"]["match"]


# ---------------------------------------------------------------------------- the kept recordings
@pytest.mark.parametrize("name", KEPT)
def test_kept_recording_replays_bit_identically(name):
    from teleop.record.log import load_log
    from teleop.replay import replay

    path = DATA / name
    if not (path / "run.mcap").is_file():
        pytest.fail(f"{path}/run.mcap is missing: is it git-ignored? (.gitignore has *.mcap; the recordings "
                    f"need !tests/data/*/run.mcap). Remake it with tests/data/make_recordings.py")
    assert (path / "run.mcap").stat().st_size <= 320_000
    log = load_log(path)
    assert log.finalized and log.ticks > 400 and len(log.inputs) > 0 and log.warnings == []
    assert log.config.to_dict()["ik"] == _cfg(name).to_dict()["ik"]
    _check_log(log, name)
    rep = replay(log)
    fp = rep["fingerprint"]
    assert "ik_kernel" not in fp["differs"]  # compared on the recorded IK path, which the replay runs on
    arithmetic = fp["arithmetic_version"]
    if not rep["bit_identical"] and fp["libraries_differ"] and arithmetic["recorded"] == arithmetic["current"]:
        # only another library (a package version, the BLAS build or the kernels it picked for this CPU) excuses
        # a difference; the platform, OS, CPU model/flags or numpy's SIMD alone never do
        pytest.skip(f"{name}: recorded with other libraries ({', '.join(fp['libraries_differ'])} differ) and the "
                    f"replay differs from it (max |dq| {rep['max_abs_dq']:.3g}): remake the recording with "
                    "tests/data/make_recordings.py on this environment")
    assert rep["bit_identical"] and rep["max_abs_dq"] == 0.0 and rep["max_abs_dq_cmd"] == 0.0, (
        f"{name}: the replay differs from the recording ({rep['differences']}); fingerprint fields that differ: "
        f"{', '.join(fp['differs']) or 'none'}; if the controller's arithmetic changed on purpose, bump "
        "teleop.control.safety.ARITHMETIC_VERSION and remake the recordings with tests/data/make_recordings.py")
    assert rep["ticks"] == log.ticks and not rep["what_if"]


# ---------------------------------------------------------------------------- teleop stream --scenario
@pytest.mark.parametrize("name", NOISY)
def test_teleop_stream_replays_the_noisy_scenario(name):
    """stream_scenario sends the scripted operator's emissions over UDP: every one that is not lost, in order,
    with its seq, sender time and (noisy) pose bit for bit, each when it would arrive (a fake clock: the sleeps
    it asks for add up to the arrival times); a burst's targets back to back."""
    import socket

    from teleop.runner import scripted_options
    from teleop.net.sender import stream_scenario
    from teleop.stream import decode_datagram

    cfg = _cfg(name)
    now, waits = [0.0], []

    def sleep(dt):
        waits.append(dt)
        now[0] += dt

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        rx.bind(("127.0.0.1", 0))
        st = stream_scenario(f"udp://127.0.0.1:{rx.getsockname()[1]}", cfg, 2.0, clock=lambda: now[0], sleep=sleep)
        rx.settimeout(0.5)
        got = []
        while len(got) < st.sent:
            got.append(decode_datagram(rx.recv(2048), 0.0))
    want = list(ScriptedSource(scripted_trajectory(cfg, None, "relative"), mode="relative", clock=lambda: 0.0,
                               **scripted_options(cfg)).emissions(2.0))
    sent = [t for _, t in want if t is not None]
    assert st.generated == len(want) and st.dropped_by_loss == len(want) - len(sent) and st.sent == len(sent)
    assert [(t.seq, t.sender_time_s) for t in got] == [(t.seq, t.sender_time_s) for t in sent]
    for a, b in zip(got, sent):
        assert np.array_equal(a.position_m, b.position_m) and np.allclose(a.quat_xyzw, b.quat_xyzw, atol=1e-15)
        assert a.mode == "relative" and a.session == st.session
    assert now[0] == pytest.approx(max(d for d, _ in want))  # the last one went out when it arrives
    if cfg.source.burst_prob:
        arrivals = [d for d, t in want if t is not None]
        assert any(a == b for a, b in zip(arrivals, arrivals[1:]))  # back to back: a burst


def test_teleop_stream_scenario_cli(capsys):
    import socket

    from teleop.cli import main

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", 0))
        url = f"udp://127.0.0.1:{rx.getsockname()[1]}"
        assert main(["stream", "--to", url, "--scenario", str(SCENARIOS_DIR / "vr_60hz.toml"), "--duration", "0.2",
                     "--json"]) == 0
        d = json.loads(capsys.readouterr().out)
        assert d["sent"] == d["generated"] - d["dropped_by_loss"] >= 10
        assert main(["stream", "--to", url, "--scenario", str(SCENARIOS_DIR / "lossy_30hz.toml")]) == 2  # udp source
