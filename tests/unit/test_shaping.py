"""Reference shaping: hold, interpolation, slerp, extrapolation bounds, continuity under jitter, restarts,
robust period estimate, applied reporting, bit-identical replay.

Exactness tests use times 1024 + k/1024 s: differences of such times are exact in float64 (Sterbenz), so
u hits 0 and 1 exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleop.control.shaping import (ShapingConfig, ShapingState, quat_mul, shape, slerp)
from teleop.errors import InputError
from teleop.target import Target

T0 = 1024.0
P64 = 16 / 1024  # a 64 Hz input period, exactly representable
IDENT = np.array([0.0, 0.0, 0.0, 1.0])


def tgt(seq, t_recv, p, q=IDENT, session="s", mode="absolute", engaged=True) -> Target:
    return Target(session, seq, 0.0, t_recv, mode, engaged, np.asarray(p, float), np.asarray(q, float))


def qaxis(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    return np.r_[a * math.sin(angle / 2), math.cos(angle / 2)]


def qangle(q0, q1) -> float:
    """Rotation angle between two unit quaternions (rad, in [0, pi])."""
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))


def same_rotation(q0, q1, tol=1e-12) -> bool:
    """q0 and q1 (either sign) are the same rotation to tol. Not by qangle: acos near 1 turns a last-bit difference
    of the dot product into ~4e-8 rad (the dot's rounding depends on the BLAS kernels the CPU gets: on Haswell
    kernels a tol of 1e-12 on qangle failed, on SkylakeX it passed); |q0 -+ q1| is half the angle, well-conditioned."""
    a, b = np.asarray(q0) / np.linalg.norm(q0), np.asarray(q1) / np.linalg.norm(q1)
    return min(float(np.linalg.norm(a - b)), float(np.linalg.norm(a + b))) < tol


def drive(targets, ticks, config=ShapingConfig()):
    """Feed each tick the newest target received by then (newest wins, as a source's poll())."""
    st, refs, i = ShapingState(), [], 0
    for t in ticks:
        new = None
        while i < len(targets) and targets[i].receive_time_s <= t:
            new, i = targets[i], i + 1
        st, ref = shape(st, new, t, config)
        refs.append(ref)
    return st, refs


def circle_targets(n, period_s=1 / 60, jitter_s=0.0, seed=0, radius=0.1, omega=math.pi, spin=0.8):
    """Targets on a circle (speed radius*omega m/s) while turning about z at `spin` rad/s; receive times
    with uniform jitter (kept increasing)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    recv = 0.01 + k * period_s + (rng.uniform(-jitter_s, jitter_s, n) if jitter_s else 0.0)
    recv = np.maximum.accumulate(recv)
    ts = k * period_s
    return [tgt(int(i), float(recv[i]), [radius * math.cos(omega * ts[i]), radius * math.sin(omega * ts[i]), 0.4],
                qaxis([0, 0, 1], spin * ts[i])) for i in k]


# ---------------------------------------------------------------- basics
def test_none_before_any_target():
    st, ref = shape(ShapingState(), None, 3.0)
    assert ref.kind == "none" and ref.position_m is None and ref.T_world_ref is None
    assert not ref.new_target and math.isnan(ref.age_s) and math.isnan(ref.applied_delay_s)
    assert st.t_last_s == 3.0 and st.newest is None


def test_single_target_holds_and_reports_applied():
    p, q = np.array([0.3, -0.1, 0.5]), qaxis([1, 1, 0], 0.7)
    st, ref = shape(ShapingState(), tgt(0, T0 - 0.5 / 1024, p, q, engaged=False), T0)
    assert ref.kind == "held" and ref.new_target and ref.applied_delay_s == 0.5 / 1024
    assert np.array_equal(ref.position_m, p) and np.array_equal(ref.quat_xyzw, q)
    assert (ref.seq, ref.session, ref.mode, ref.engaged, ref.frame) == (0, "s", "absolute", False, "world")
    for k in range(1, 200):
        st, ref = shape(st, None, T0 + k / 1024)
        assert ref.kind == "held" and not ref.new_target and math.isnan(ref.applied_delay_s)
        assert np.array_equal(ref.position_m, p) and np.array_equal(ref.quat_xyzw, q)
        assert ref.age_s == (k + 0.5) / 1024
    T = ref.T_world_ref
    assert isinstance(T, pin.SE3) and np.allclose(T.translation, p)
    assert np.allclose(T.rotation, pin.Quaternion(q[3], *q[:3]).toRotationMatrix())


def test_interpolation_exact_at_segment_ends_and_linear_between():
    pa, pb = np.array([0.1, 0.2, 0.3]), np.array([0.14, 0.17, 0.31])
    qa, qb = qaxis([0, 1, 0], 0.1), qaxis([0, 1, 0], 0.3)
    st, _ = shape(ShapingState(), tgt(0, T0, pa, qa), T0)
    st, ref = shape(st, tgt(1, T0 + P64, pb, qb), T0 + P64)  # arrives exactly at the tick
    assert ref.kind == "interpolated" and ref.u == 0.0 and ref.new_target
    assert np.array_equal(ref.position_m, pa) and np.array_equal(ref.quat_xyzw, qa)  # no jump
    st, mid = shape(st, None, T0 + 1.5 * P64)
    assert mid.u == 0.5 and np.allclose(mid.position_m, 0.5 * (pa + pb), atol=1e-15)
    assert math.isclose(qangle(qa, mid.quat_xyzw), 0.1, abs_tol=1e-12)  # halfway rotation
    st, end = shape(st, None, T0 + 2 * P64)
    assert end.kind == "interpolated" and end.u == 1.0
    assert np.array_equal(end.position_m, pb) and np.array_equal(end.quat_xyzw, qb)
    for k in range(0, 17):  # linear in time in between
        _, r = shape(st, None, T0 + P64 + k / 1024)
        assert np.allclose(r.position_m, pa + (k / 16) * (pb - pa), atol=1e-15)
        assert math.isclose(qangle(qa, r.quat_xyzw), 0.2 * k / 16, abs_tol=1e-12)
        assert math.isclose(float(np.linalg.norm(r.quat_xyzw)), 1.0, abs_tol=1e-15)


def test_slerp_unit_halfway_shortest_arc_and_matches_pinocchio():
    rng = np.random.default_rng(1)
    for _ in range(200):
        q0, q1 = (x / np.linalg.norm(x) for x in rng.normal(size=(2, 4)))
        total = qangle(q0, q1)
        assert np.array_equal(slerp(q0, q1, 0.0), q0)
        assert same_rotation(slerp(q0, q1, 1.0), q1)
        for u in (0.1, 0.5, 0.9):
            s = slerp(q0, q1, u)
            assert math.isclose(float(np.linalg.norm(s)), 1.0, abs_tol=1e-14)
            assert math.isclose(qangle(q0, s), u * total, abs_tol=1e-9)  # along the shortest arc
            assert math.isclose(qangle(s, q1), (1 - u) * total, abs_tol=1e-9)
            assert np.allclose(slerp(q0, -q1, u), s, atol=1e-14)  # q and -q: the same result
            ref = pin.Quaternion(q0[3], *q0[:3]).slerp(u, pin.Quaternion(q1[3], *q1[:3]))
            assert same_rotation(s, ref.coeffs(), tol=1e-7)
    # extrapolation along the same rotation
    q0, q1 = qaxis([0, 0, 1], 0.2), qaxis([0, 0, 1], 0.5)
    assert same_rotation(slerp(q0, q1, 2.0), qaxis([0, 0, 1], 0.8), tol=1e-12)
    assert np.allclose(quat_mul(qaxis([1, 0, 0], 0.3), qaxis([1, 0, 0], 0.4)), qaxis([1, 0, 0], 0.7))


# ---------------------------------------------------------------- late targets
def _two(pa, pb, qa=IDENT, qb=IDENT, config=ShapingConfig()):
    st, _ = shape(ShapingState(), tgt(0, T0, pa, qa), T0, config)
    st, _ = shape(st, tgt(1, T0 + P64, pb, qb), T0 + P64, config)
    return st


def test_late_target_extrapolates_within_time_bound_then_holds():
    cfg = ShapingConfig(max_extrapolation_s=48 / 1024)
    step = np.array([0.004, 0.0, 0.0])  # 0.256 m/s: 12 mm in 48 ms, under the distance bound
    pa = np.array([0.2, 0.0, 0.5])
    st = _two(pa, pa + step, config=cfg)
    v = step / P64
    kinds = []
    for k in range(1, 200):
        t = T0 + 2 * P64 + k / 1024
        _, r = shape(st, None, t, cfg)
        kinds.append(r.kind)
        late = min(k / 1024, 48 / 1024)
        assert np.allclose(r.position_m, pa + step + v * late, atol=1e-14)
        assert r.kind == ("extrapolated" if k <= 48 else "held")
    assert kinds.count("extrapolated") == 48


def test_late_target_extrapolation_bounded_in_distance_and_angle():
    cfg = ShapingConfig(max_extrapolation_s=1.0, max_extrapolation_m=0.03, max_extrapolation_rad=0.2)
    pa = np.zeros(3)
    st = _two(pa, [0.05, 0.0, 0.0], config=cfg)  # 3.2 m/s: the distance bound acts first
    _, r = shape(st, None, T0 + 10.0, cfg)
    assert r.kind == "held" and np.allclose(r.position_m, [0.08, 0, 0], atol=1e-14)
    st = _two(pa, pa, IDENT, qaxis([0, 1, 0], 0.5), config=cfg)  # rotation only: the angle bound
    _, r = shape(st, None, T0 + 10.0, cfg)
    assert r.kind == "held" and math.isclose(qangle(IDENT, r.quat_xyzw), 0.7, abs_tol=1e-12)
    assert np.array_equal(r.position_m, pa)


def test_late_target_then_new_one_continues_from_the_held_pose():
    st = _two(np.zeros(3), [0.01, 0, 0])
    st, held = shape(st, None, T0 + 1.0)
    assert held.kind == "held"
    st, r = shape(st, tgt(2, T0 + 1.0 + 1 / 1024, [0.5, 0, 0]), T0 + 1.0 + 1 / 1024)
    assert r.new_target and np.array_equal(r.position_m, held.position_m)  # restart from where it was


# ---------------------------------------------------------------- robustness
def test_identical_receive_times_do_not_divide_by_zero():
    cfg = ShapingConfig()
    st = ShapingState()
    for seq in range(4):  # four targets stamped in the same tick
        st, r = shape(st, tgt(seq, T0, [0.1 * seq, 0, 0]), T0, cfg)
        assert np.all(np.isfinite(r.position_m)) and np.all(np.isfinite(r.quat_xyzw))
    assert st.segment.period_estimate_s == cfg.min_period_s
    for k in range(1, 50):
        st, r = shape(st, None, T0 + k / 1024, cfg)
        assert np.all(np.isfinite(r.position_m)) and r.kind in ("interpolated", "extrapolated", "held")


def test_period_estimate_ignores_jitter_and_pauses():
    targets = circle_targets(300, jitter_s=0.003, seed=3)
    st = ShapingState()
    est = []
    for i, g in enumerate(targets):
        st, _ = shape(st, g, g.receive_time_s)
        if i > 30:
            est.append(st.segment.period_estimate_s)
    assert max(abs(e - 1 / 60) for e in est) < 0.0025  # the ±6 ms interval spread, averaged
    before = st.segment.period_estimate_s
    last = targets[-1]
    st, _ = shape(st, tgt(last.seq + 1, last.receive_time_s + 2.0, [0, 0, 0.4]), last.receive_time_s + 2.0)
    assert st.segment.period_estimate_s == before  # a 2 s pause is not a rate


def test_stale_duplicate_and_invalid_targets_are_ignored():
    g = tgt(5, T0, [0.1, 0, 0])
    st, r = shape(ShapingState(), g, T0)
    st, r2 = shape(st, g, T0 + 1 / 1024)  # the same target again
    assert not r2.new_target and st.ignored == 1
    st, r3 = shape(st, tgt(4, T0 + 2 / 1024, [9, 9, 9]), T0 + 2 / 1024)  # older seq
    st, r4 = shape(st, tgt(6, T0 + 3 / 1024, [np.nan, 0, 0]), T0 + 3 / 1024)  # invalid numbers
    st, r5 = shape(st, tgt(7, T0 + 4 / 1024, [0, 0, 0], [0, 0, 0, 0]), T0 + 4 / 1024)  # zero quaternion
    assert st.ignored == 4 and not (r3.new_target or r4.new_target or r5.new_target)
    assert all(np.array_equal(r.position_m, [0.1, 0, 0]) for r in (r2, r3, r4, r5))
    with pytest.raises(InputError):
        shape(st, None, math.nan)
    with pytest.raises(InputError):
        ShapingConfig(min_period_s=0.0)


@pytest.mark.parametrize("change", ["session", "mode"])
def test_session_or_mode_change_restarts_from_current_reference(change):
    targets = circle_targets(30)
    ticks = [k / 1000 for k in range(0, 500)]
    st, refs = drive(targets, ticks)
    prev = refs[-1]
    est = st.segment.period_estimate_s
    t = ticks[-1] + 0.001
    kw = {"session": "other"} if change == "session" else {"mode": "relative", "seq": 99}
    g = tgt(kw.pop("seq", 0), t - 0.0004, [1.0, 1.0, 1.0], qaxis([1, 0, 0], 2.0), **kw)
    st, r = shape(st, g, t)
    assert r.new_target and getattr(r, change) == getattr(g, change)
    assert st.segment.period_estimate_s == est  # the cross-session interval is not a rate
    # no jump: this tick moved only 0.4 ms along the old segment plus 0.6 ms along the new one
    seg = st.segment
    speed_new = np.linalg.norm(seg.p_b - seg.p_a) / seg.period_s
    assert np.linalg.norm(r.position_m - prev.position_m) <= 0.1 * math.pi * 0.0004 * 1.5 + speed_new * 0.0006 + 1e-12
    st, r = shape(st, None, seg.t_start_s + seg.period_s)
    assert r.kind == "interpolated" and np.allclose(r.position_m, [1, 1, 1]) and same_rotation(r.quat_xyzw, g.quat_xyzw, 1e-9)


# ---------------------------------------------------------------- continuity at the loop rate
def _steps(refs):
    p = np.array([r.position_m for r in refs if r.position_m is not None])
    q = np.array([r.quat_xyzw for r in refs if r.quat_xyzw is not None])
    dp = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dr = np.array([qangle(a, b) for a, b in zip(q[:-1], q[1:])])
    return dp, dr


def test_60hz_circle_reference_is_continuous_and_one_period_behind():
    radius, omega, spin, dt = 0.1, math.pi, 0.8, 1e-3
    targets = circle_targets(180, radius=radius, omega=omega, spin=spin)
    st, refs = drive(targets, [k * dt for k in range(3000)])
    dp, dr = _steps(refs)
    assert dp.max() <= radius * omega * dt * (1 + 1e-6)  # a chord is shorter than its arc
    assert dr.max() <= spin * dt * (1 + 1e-6)
    assert all(r.kind == "interpolated" for r in refs[30:])
    # the reference runs one input period behind the operator (here the 0.01 s latency + 1/60 s)
    for r in refs[100:]:
        s = r.t_s - 0.01 - 1 / 60
        want = [radius * math.cos(omega * s), radius * math.sin(omega * s), 0.4]
        assert np.linalg.norm(r.position_m - want) < 1e-4  # the chord's sagitta is 3.4e-5 m


@pytest.mark.parametrize("seed", range(4))
def test_60hz_with_3ms_jitter_has_bounded_step_per_tick(seed):
    radius, omega, spin, dt = 0.1, math.pi, 0.8, 1e-3
    targets = circle_targets(180, jitter_s=0.003, seed=seed, radius=radius, omega=omega, spin=spin)
    st, refs = drive(targets, [k * dt for k in range(3000)])
    dp, dr = _steps(refs)
    # A target 6 ms early cuts its segment at u = 0.64; the next one covers the remaining 0.36 of a chord
    # as well, in one period: up to 1 + 6/16.7 = 1.36 times the operator's speed.
    assert dp.max() <= radius * omega * dt * 1.5
    assert dr.max() <= spin * dt * 1.5
    assert st.segment.accepted == 180 and st.ignored == 0
    applied = [r for r in refs if r.new_target]
    assert [r.seq for r in applied] == list(range(180))  # each target first applied exactly once
    assert all(0 <= r.applied_delay_s < dt for r in applied)


def test_bit_identical_when_run_twice():
    targets = circle_targets(120, jitter_s=0.003, seed=7)
    ticks = [k * 1e-3 for k in range(2100)]
    runs = []
    for _ in range(2):
        _, refs = drive(targets, ticks)
        refs = [r for r in refs if r.kind != "none"]
        runs.append((b"".join(r.position_m.tobytes() + r.quat_xyzw.tobytes() for r in refs),
                     [(r.kind, r.u, r.age_s, r.new_target, r.seq) for r in refs]))
    assert runs[0] == runs[1]
