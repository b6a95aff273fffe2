"""The input filters (teleop.control.filters, shaping.filter = "one-euro") and what they do on the noisy scenarios.

Unit: exact on constant input (the filter alone and through the shaping), the first call returns its input,
dt <= 0 changes nothing, an old state can be stepped again with the same result (replay), orientation stays
on the manifold (unit, sign-blind, along the geodesic), unit gain at rest, the cascade's delay n·tau and the
lead cancelling it, the second-order lead on a parabola, continuity across target loss and session changes, restart on a fresh state.

Scenarios (teleop.bench.filters.measure: the real Pipeline, Controller and SimulatedArm in simulated time,
8 s, measured after 2 s): on each noisy scenario the commanded joint jerk with its filter is <= 0.1 x without
and the filter's lag (delay of the best cross-correlation with the noise-free reference) <= 20 ms; on the
noise-free reference scenario (slow_circle) each of those filters adds <= 5 ms. Where a bound is not met the
test is an xfail(strict) naming the measured number (docs/BENCHMARKS.md, "Input filters", says why).
Counts and simulated time only: nothing here is timed.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest

from teleop.control.filters import OneEuroParams, one_euro_step
from teleop.control.shaping import ShapingConfig, ShapingState, shape
from teleop.errors import InputError
from teleop.target import Target

DT = 0.001
VARIANTS = [OneEuroParams(), OneEuroParams(filter_order=4, filter_lead=1.0, min_cutoff_hz=2.0, min_cutoff_rot_hz=2.0,
                                           beta=0.0, beta_rot=0.0),
            OneEuroParams(filter_order=3, filter_lead=0.5, min_cutoff_hz=6.0, min_cutoff_rot_hz=3.0),
            OneEuroParams(filter_order=6, filter_lead=1.0, filter_lead2=0.78, min_cutoff_hz=1.6, min_cutoff_rot_hz=1.6,
                          beta=0.0, beta_rot=0.0),
            OneEuroParams(filter_order=2, filter_lead=0.7, filter_lead2=0.5, min_cutoff_hz=5.0, min_cutoff_rot_hz=3.0)]


def unit(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.linalg.norm(q)


def qaxis(axis, angle) -> np.ndarray:
    a = unit(axis)
    return np.r_[a * math.sin(angle / 2), math.cos(angle / 2)]


def angle_between(q0, q1) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(unit(q0), unit(q1))))))


def run_filter(params, ps, qs, t0=0.0):
    st, out_p, out_q = None, [], []
    for k, (p, q) in enumerate(zip(ps, qs)):
        st = one_euro_step(st, p, q, t0 + k * DT, params)
        out_p.append(st.p_out)
        out_q.append(st.q_out)
    return st, np.array(out_p), np.array(out_q)


# ---------------------------------------------------------------- the filter alone
@pytest.mark.parametrize("params", VARIANTS)
def test_exact_on_constant_input(params):
    rng = np.random.default_rng(3)
    for _ in range(10):
        p, q = rng.normal(size=3), unit(rng.normal(size=4))
        _, ps, qs = run_filter(params, [p] * 500, [q] * 500)
        assert (ps == p).all() and (qs == q).all()
        _, _, qs = run_filter(params, [p] * 200, [-q if k % 2 else q for k in range(200)])  # q and -q: one rotation
        assert (qs == q).all()


def test_first_call_returns_the_input_and_dt_zero_changes_nothing():
    p, q = np.array([0.1, 0.2, 0.3]), qaxis([1, 2, 3], 0.4)
    st = one_euro_step(None, p, q, 5.0, VARIANTS[1])
    assert np.array_equal(st.p_out, p) and np.array_equal(st.q_out, q) and st.t_s == 5.0
    assert not st.p_out.flags.writeable and not st.q_out.flags.writeable
    assert one_euro_step(st, p + 1.0, qaxis([0, 0, 1], 1.0), 5.0, VARIANTS[1]) is st      # dt = 0
    assert one_euro_step(st, p + 1.0, qaxis([0, 0, 1], 1.0), 4.999, VARIANTS[1]) is st    # dt < 0


@pytest.mark.parametrize("params", VARIANTS)
def test_an_old_state_steps_again_to_the_same_result(params):
    rng = np.random.default_rng(5)
    ps = np.cumsum(rng.normal(scale=1e-3, size=(300, 3)), axis=0)
    qs = [qaxis([0, 0, 1], 0.002 * k) for k in range(300)]
    st, a_p, a_q = run_filter(params, ps, qs)
    _, b_p, b_q = run_filter(params, ps, qs)
    assert np.array_equal(a_p, b_p) and np.array_equal(a_q, b_q)  # bit-identical replay
    mid = None
    for k in range(150):
        mid = one_euro_step(mid, ps[k], qs[k], k * DT, params)
    x = one_euro_step(mid, ps[150], qs[150], 150 * DT, params)
    y = one_euro_step(mid, ps[150], qs[150], 150 * DT, params)  # the old state again
    assert np.array_equal(x.p_out, y.p_out) and np.array_equal(x.q_out, a_q[150])
    assert (x.p_st, x.q_st, x.v_hat, x.w_hat) == (y.p_st, y.q_st, y.v_hat, y.w_hat)


@pytest.mark.parametrize("params", VARIANTS)
def test_unit_gain_at_rest_and_orientation_on_the_manifold(params):
    p0, p1 = np.zeros(3), np.array([0.05, -0.02, 0.01])
    q0, q1 = qaxis([0, 0, 1], 0.1), qaxis([0, 0, 1], 0.9)
    ps = [p0] * 50 + [p1] * 6000  # 6 s: 6 stages at 1.6 Hz take over 3 s to settle to 1e-8
    qs = [q0] * 50 + [q1] * 6000
    _, out_p, out_q = run_filter(params, ps, qs)
    assert np.allclose(out_p[-1], p1, atol=1e-9) and angle_between(out_q[-1], q1) < 1e-8
    assert np.allclose(np.linalg.norm(out_q, axis=1), 1.0, atol=1e-12)
    # a rotation about z stays a rotation about z: the filter moves along the geodesic
    assert np.abs(out_q[:, :2]).max() < 1e-12
    if params.filter_lead * params.filter_order <= 1.0:  # no lead beyond one stage: monotone, no overshoot
        s = out_p[:, 0] / p1[0]
        assert np.all(np.diff(s) >= -1e-12) and s.max() <= 1.0 + 1e-12


@pytest.mark.parametrize("order", [1, 2, 4])
def test_the_cascade_delay_and_its_lead(order):
    """On a ramp x = v t the output runs n tau behind (tau = 1 / (2 pi fc)); lead 1 cancels it."""
    v, fc = 0.1, 5.0
    ts = np.arange(4000) * DT
    ps = [np.array([v * t, 0.0, 0.0]) for t in ts]
    qs = [np.array([0.0, 0.0, 0.0, 1.0])] * len(ts)
    tau = 1.0 / (2 * math.pi * fc)
    for lead, delay in ((0.0, order * tau), (1.0, 0.0)):
        params = OneEuroParams(min_cutoff_hz=fc, beta=0.0, filter_order=order, filter_lead=lead)
        _, out, _ = run_filter(params, ps, qs)
        lag_s = (ps[-1][0] - out[-1][0]) / v
        assert lag_s == pytest.approx(delay, abs=0.06 * tau + DT), (lead, lag_s)  # discrete time: within a tick


@pytest.mark.parametrize("order", [2, 4, 6])
def test_the_second_order_lead_on_a_parabola(order):
    """On x = a t² / 2 the cascade with the first-order lead runs C(n, 2) tau² a behind (its transfer function is
    1 - C(n, 2) (tau s)² + ...); filter_lead2 = l2 removes the fraction l2 of that (l2 = 1: nothing left). The
    same on the rotation manifold, about a fixed axis: the output stays on that axis."""
    acc, fc = 0.2, 5.0
    ts = np.arange(4000) * DT
    ps = [np.array([0.5 * acc * t * t, 0.0, 0.0]) for t in ts]
    qs = [qaxis([0, 0, 1], 0.5 * acc * t * t) for t in ts]
    tau = 1.0 / (2 * math.pi * fc)
    behind = 0.5 * order * (order - 1) * tau * tau * acc
    for l2 in (0.0, 0.5, 1.0):
        params = OneEuroParams(min_cutoff_hz=fc, min_cutoff_rot_hz=fc, beta=0.0, beta_rot=0.0, filter_order=order,
                               filter_lead=1.0, filter_lead2=l2)
        _, out, out_q = run_filter(params, ps, qs)
        assert ps[-1][0] - out[-1][0] == pytest.approx((1.0 - l2) * behind, abs=1e-9), l2
        angle = 2.0 * math.atan2(out_q[-1][2], out_q[-1][3])
        assert 0.5 * acc * ts[-1] ** 2 - angle == pytest.approx((1.0 - l2) * behind, abs=1e-6), l2
        assert np.abs(out_q[:, :2]).max() < 1e-12


def test_the_speed_raises_the_cutoff():
    """One Euro's point: with beta > 0 a fast ramp is followed with less delay than with beta = 0."""
    ts = np.arange(3000) * DT
    ps = [np.array([0.5 * t, 0.0, 0.0]) for t in ts]
    qs = [np.array([0.0, 0.0, 0.0, 1.0])] * len(ts)
    lags = [0.5 * ts[-1] - run_filter(OneEuroParams(min_cutoff_hz=1.0, beta=b), ps, qs)[1][-1][0] for b in (0, 20)]
    assert lags[1] < 0.2 * lags[0]


# ---------------------------------------------------------------- through the shaping
def tgt(seq, t, p, q=(0, 0, 0, 1), session="s", mode="absolute") -> Target:
    return Target(session, seq, 0.0, t, mode, True, np.asarray(p, float), np.asarray(q, float))


ONE_EURO = ShapingConfig(filter="one-euro", filter_order=4, filter_lead=1.0, min_cutoff_hz=2.0, min_cutoff_rot_hz=2.0,
                         beta=0.0, beta_rot=0.0)


def drive(targets, n, config):
    """Ticks k = 0..n-1 at t = k ms; targets: {tick: Target}."""
    st, refs = ShapingState(), []
    for k in range(n):
        st, ref = shape(st, targets.get(k), k * DT, config)
        refs.append(ref)
    return st, refs


@pytest.mark.parametrize("config", [ShapingConfig(), ShapingConfig(filter="one-euro"), ONE_EURO])
def test_shaping_is_exact_on_a_constant_stream(config):
    rng = np.random.default_rng(11)
    for _ in range(5):
        p, q = rng.normal(size=3), unit(rng.normal(size=4))
        _, refs = drive({k: tgt(k // 16, k * DT, p, q) for k in range(0, 1500, 16)}, 1500, config)
        assert all(np.array_equal(r.position_m, p) and np.array_equal(r.quat_xyzw, q) for r in refs)


def test_filter_none_keeps_no_state():
    st, refs = drive({k: tgt(k // 16, k * DT, [0.001 * k, 0, 0]) for k in range(0, 400, 16)}, 400, ShapingConfig())
    assert st.filter is None
    st2, refs2 = drive({k: tgt(k // 16, k * DT, [0.001 * k, 0, 0]) for k in range(0, 400, 16)}, 400, ONE_EURO)
    assert st2.filter is not None and refs2[-1].kind == refs[-1].kind and refs2[-1].u == refs[-1].u


def _steps(refs) -> np.ndarray:
    p = np.array([r.position_m for r in refs if r.position_m is not None])
    return np.linalg.norm(np.diff(p, axis=0), axis=1)


def test_continuous_across_target_loss_and_a_session_change():
    """A 60 Hz line, 250 ms of loss (the shaping extrapolates, then holds), then a new sender session (absolute
    mode) whose first target is 3 cm away: the unfiltered reference ramps there in one period, the filtered one
    moves no more per tick than the unfiltered one ever does (it smooths, it never jumps), and it arrives."""
    targets, k, seq = {}, 0, 0
    while k < 1000:
        targets[k] = tgt(seq, k * DT, [0.1 * k * DT, 0.0, 0.0])
        k, seq = k + 16, seq + 1
    k += 250  # loss
    for j in range(150):
        targets[k + 16 * j] = tgt(j, (k + 16 * j) * DT, [0.1 * k * DT + 0.03, 0.01, 0.0], session="other")
    n = k + 16 * 150
    _, raw = drive(targets, n, ShapingConfig())
    _, filt = drive(targets, n, ONE_EURO)
    assert {r.kind for r in raw} >= {"interpolated", "extrapolated", "held"}
    raw_steps, filt_steps = _steps(raw), _steps(filt)
    assert filt_steps.max() <= raw_steps.max()
    assert filt_steps.max() < 0.3 * raw_steps.max()  # the session change's ramp, smoothed
    assert np.allclose(filt[-1].position_m, raw[-1].position_m, atol=1e-5)  # and it arrives


def test_a_fresh_state_restarts_the_filter_at_its_input():
    """The Pipeline restarts the shaping (a fresh ShapingState) while halted and for a new relative session:
    the filter then starts at the new target exactly, with nothing of the old one."""
    st, _ = drive({k: tgt(k // 16, k * DT, [0.1 * k * DT, 0, 0]) for k in range(0, 500, 16)}, 500, ONE_EURO)
    p, q = np.array([0.5, 0.5, 0.5]), qaxis([1, 0, 0], 0.3)
    _, ref = shape(ShapingState(), tgt(0, 0.5, p, q, session="new", mode="relative"), 0.5, ONE_EURO)
    assert np.array_equal(ref.position_m, p) and np.array_equal(ref.quat_xyzw, q)
    _, ref_old = shape(st, tgt(999, 0.5, p, q), 0.5, ONE_EURO)
    assert not np.array_equal(ref_old.position_m, p)  # without the restart it would slide from the old pose


@pytest.mark.parametrize("kw", [{"filter": "kalman"}, {"min_cutoff_hz": 0.0}, {"min_cutoff_rot_hz": -1.0},
                                {"d_cutoff_hz": math.nan}, {"beta": -1.0}, {"beta_rot": math.inf},
                                {"filter_order": 0}, {"filter_order": 9}, {"filter_order": 2.0},
                                {"filter_lead": 1.5}, {"filter_lead2": -0.1}, {"filter_lead2": 1.5}])
def test_bad_filter_parameters_are_refused(kw):
    with pytest.raises(InputError):
        ShapingConfig(**kw)


# ---------------------------------------------------------------- the noisy scenarios
NOISY = ("hand_90hz", "phone_30hz", "vr_60hz")
JERK_RATIO_MAX, LAG_MS_MAX, CLEAN_LAG_MS_MAX = 0.1, 20.0, 5.0
LAG_NOT_MET: dict[str, str] = {}  # name -> the measured miss (an xfail, strict), see docs/BENCHMARKS.md "Input filters"


@lru_cache(maxsize=None)
def measured(name: str) -> dict:
    from teleop.bench.filters import measure

    return measure(name)


@pytest.mark.parametrize("name", NOISY)
def test_the_filter_cuts_the_commanded_jerk_tenfold(name):
    m = measured(name)
    assert m["jerk_ratio"] <= JERK_RATIO_MAX, m
    assert m["variants"]["scenario"]["clamped"] == 0.0 and m["none"]["clamped"] > 0.9  # out of the limit's chatter


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=LAG_NOT_MET[n]))
                                  if n in LAG_NOT_MET else n for n in NOISY])
def test_at_a_lag_of_at_most_20_ms(name):
    m = measured(name)
    assert abs(m["none"]["lag_ms"]) < 2.0  # noise alone delays nothing: the measure is sound
    assert 0.0 < m["lag_ms"] <= LAG_MS_MAX, m


@pytest.mark.parametrize("name", NOISY)
def test_on_the_noise_free_scenario_the_filter_adds_at_most_5_ms(name):
    """slow_circle (the noise-free reference scenario) with each noisy scenario's filter."""
    from teleop.bench.filters import measure, scenario_config

    sh = scenario_config(name).shaping
    keys = ("filter", "filter_order", "filter_lead", "filter_lead2", "min_cutoff_hz", "min_cutoff_rot_hz", "beta", "beta_rot",
            "d_cutoff_hz")
    m = measure("slow_circle", overrides={f"shaping.{k}": getattr(sh, k) for k in keys})
    assert m["params"]["filter"] == "one-euro" and m["none"]["jerk_rms"] == m["none"]["jerk_rms_clean"]
    assert 0.0 <= m["lag_ms"] <= CLEAN_LAG_MS_MAX, m


def test_bench_filters_cli(capsys):
    """`teleop bench filters` (short runs): every variant measured, the table prints."""
    import json

    from teleop.cli import main

    assert main(["bench", "filters", "--scenarios", "vr_60hz", "--duration", "3", "--seeds", "4", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    s = d["scenarios"]["vr_60hz"]
    assert {"scenario", "one-euro 1 Hz, beta 20", "one-euro 8 Hz", "order 4, no lead"} <= set(s["variants"])
    assert s["ticks"] == 1000 and set(s["seeds"]) == {"4"} and s["none"]["jerk_ratio"] == 1.0
    assert all(math.isfinite(v["lag_ms"]) and v["jerk_ratio"] > 0 for v in s["variants"].values())
    assert main(["bench", "filters", "--scenarios", "vr_60hz", "--duration", "3"]) == 0
    text = capsys.readouterr().out
    assert "vr_60hz: circle at 60 Hz" in text and "one-euro 8 Hz" in text
