"""Trajectories and ScriptedSource under a driven (fake) clock: counts and values, never timing."""

import math

import numpy as np
import pytest

from teleop.errors import InputError
from teleop.sources.scripted import ScriptedSource, make_trajectory

C = np.array([0.3, -0.1, 0.5])


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def run(source, clock, duration_s, step_s=0.001):
    """Poll once per step for duration_s (inclusive of both ends); the targets returned."""
    out = []
    for i in range(int(round(duration_s / step_s)) + 1):
        clock.t = i * step_s
        target = source.poll()
        if target is not None:
            out.append(target)
    return out


def test_emits_at_operator_rate_not_loop_rate():
    clock = FakeClock()
    src = ScriptedSource(make_trajectory("hold"), clock=clock)
    targets = run(src, clock, 1.0)
    assert 59 <= len(targets) <= 61
    assert src.counters.emitted == src.counters.returned == len(targets)
    assert src.counters.superseded == 0
    assert [t.seq for t in targets] == list(range(len(targets)))


def test_jitter_bounded_seeded_and_poll_never_early():
    clock = FakeClock()
    src = ScriptedSource(make_trajectory("circle", centre=C), clock=clock, seed=7)
    targets = run(src, clock, 2.0)
    dev = np.array([t.sender_time_s - t.seq / 60.0 for t in targets[1:]])
    assert np.all(np.abs(dev) <= 0.003)
    assert np.abs(dev).max() > 0.001                 # the jitter is really there
    for t in targets:
        assert t.sender_time_s <= t.receive_time_s < t.sender_time_s + 0.001 + 1e-12
    clock2 = FakeClock()
    again = run(ScriptedSource(make_trajectory("circle", centre=C), clock=clock2, seed=7),
                clock2, 2.0)
    assert [(t.seq, t.sender_time_s) for t in again] == [(t.seq, t.sender_time_s) for t in targets]
    for a, b in zip(again, targets):
        np.testing.assert_array_equal(a.position_m, b.position_m)
    clock3 = FakeClock()
    other = run(ScriptedSource(make_trajectory("hold"), clock=clock3, seed=8), clock3, 2.0)
    assert [t.sender_time_s for t in other] != [t.sender_time_s for t in targets]


def test_target_pose_is_trajectory_at_emission_time():
    traj = make_trajectory("figure8", centre=C, amplitude=0.1, period_s=2.0, wobble_rad=0.2)
    clock = FakeClock()
    src = ScriptedSource(traj, clock=clock, session="op", mode="relative", engaged=False)
    targets = run(src, clock, 0.5)
    assert targets
    for t in targets:
        p, q = traj(t.sender_time_s)
        np.testing.assert_array_equal(t.position_m, p)
        np.testing.assert_array_equal(t.quat_xyzw, q)
        assert (t.session, t.mode, t.engaged, t.frame) == ("op", "relative", False, "world")


def test_slow_loop_gets_newest_emission_and_counts_superseded():
    clock = FakeClock()
    src = ScriptedSource(make_trajectory("hold"), jitter_s=0.0, clock=clock)
    targets = run(src, clock, 1.0, step_s=0.05)      # a 20 Hz poller of a 60 Hz operator
    c = src.counters
    assert c.emitted == 61 and c.returned == len(targets) == 21
    assert c.emitted == c.returned + c.superseded
    assert targets[-1].seq == 60 and targets[-1].sender_time_s == 1.0


def test_start_is_first_poll_or_given():
    clock = FakeClock(100.0)
    src = ScriptedSource(make_trajectory("hold"), jitter_s=0.0, clock=clock)
    assert src.poll().seq == 0                       # k = 0 is due at the first poll
    assert src.poll() is None
    clock.t = 100.0 + 1 / 60
    assert src.poll().sender_time_s == pytest.approx(1 / 60, abs=1e-12)
    late = ScriptedSource(make_trajectory("hold"), jitter_s=0.0, clock=clock, start_time_s=200.0)
    assert late.poll() is None and late.counters.emitted == 0


def test_bad_options_rejected():
    with pytest.raises(InputError):
        ScriptedSource(make_trajectory("hold"), jitter_s=0.01)   # >= half a period at 60 Hz
    with pytest.raises(InputError):
        ScriptedSource(make_trajectory("hold"), rate_hz=0)
    with pytest.raises(InputError):
        make_trajectory("spiral")
    with pytest.raises(InputError):
        make_trajectory("circle", radius=-1)
    with pytest.raises(InputError):
        make_trajectory("circle", radius="big")
    with pytest.raises(InputError):
        make_trajectory("circle", speed=3)
    with pytest.raises(InputError):
        make_trajectory("waypoints", points=[(0, 0, 0), (1, 0, 0)])   # no timing
    with pytest.raises(InputError):
        make_trajectory("hold", quat_xyzw=(0, 0, 0, 2))


TS = np.linspace(0.0, 7.3, 157)


def test_circle_radius_period_and_plane():
    traj = make_trajectory("circle", centre=C, radius=0.07, period_s=2.5, plane="yz")
    for t in TS:
        p, q = traj(t)
        assert np.linalg.norm(p - C) == pytest.approx(0.07, abs=1e-12)
        assert p[0] == pytest.approx(C[0], abs=1e-15)              # stays in the y-z plane
        np.testing.assert_allclose(traj(t + 2.5)[0], p, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(q, [0, 0, 0, 1])
    np.testing.assert_allclose(traj(0.0)[0], C + [0, 0.07, 0], atol=1e-15)
    np.testing.assert_allclose(traj(2.5 / 4)[0], C + [0, 0, 0.07], atol=1e-12)


def test_figure8_passes_through_centre():
    traj = make_trajectory("figure-8", centre=C, amplitude=0.1, period_s=3.0)
    for t in (0.0, 1.5, 3.0, 4.5):
        np.testing.assert_allclose(traj(t)[0], C, rtol=0, atol=1e-12)
    ps = np.array([traj(t)[0] for t in np.linspace(0, 3.0, 301)]) - C
    assert ps[:, 0].max() == pytest.approx(0.1) and ps[:, 0].min() == pytest.approx(-0.1)
    assert np.abs(ps[:, 1]).max() == pytest.approx(0.05, rel=1e-3)
    assert np.all(ps[:, 2] == 0.0)


def test_line_endpoints_and_segment():
    traj = make_trajectory("line", centre=C, axis="z", amplitude=0.04, period_s=2.0)
    np.testing.assert_allclose(traj(0.0)[0], C - [0, 0, 0.04], atol=1e-15)
    np.testing.assert_allclose(traj(1.0)[0], C + [0, 0, 0.04], atol=1e-15)
    np.testing.assert_allclose(traj(2.0)[0], C - [0, 0, 0.04], atol=1e-15)
    for t in TS:
        d = traj(t)[0] - C
        assert d[0] == d[1] == 0.0 and abs(d[2]) <= 0.04 + 1e-15
    diag = make_trajectory("line", axis=(1, 1, 0), amplitude=1.0, period_s=2.0)
    np.testing.assert_allclose(diag(1.0)[0], [2**-0.5, 2**-0.5, 0], atol=1e-15)


def test_waypoints_reached_with_speed_and_durations():
    pts = [(0, 0, 0), (0.1, 0, 0), (0.1, 0.2, 0)]
    by_speed = make_trajectory("waypoints", centre=C, points=pts, speed_mps=0.1)
    np.testing.assert_allclose(by_speed.times_s, [0.0, 1.0, 3.0])
    by_dur = make_trajectory("waypoints", centre=C, points=pts, durations_s=[0.5, 0.25])
    for traj, times in ((by_speed, [0.0, 1.0, 3.0]), (by_dur, [0.0, 0.5, 0.75])):
        for t, p in zip(times, pts):
            np.testing.assert_allclose(traj(t)[0], C + p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(traj(times[-1] + 10)[0], C + pts[-1], atol=1e-15)  # holds
        np.testing.assert_allclose(traj(times[1] / 2)[0], C + [0.05, 0, 0], atol=1e-12)
    looped = make_trajectory("waypoints", points=pts, speed_mps=0.1, loop=True)
    total = looped.times_s[-1]
    assert total == pytest.approx(3.0 + math.hypot(0.1, 0.2) / 0.1)
    np.testing.assert_allclose(looped(total + 1.0)[0], looped(1.0)[0], atol=1e-12)


def test_hold_constant_and_wobble_bounded():
    q0 = np.array([0.0, 0.0, math.sin(0.3), math.cos(0.3)])
    hold = make_trajectory("hold", centre=C, quat_xyzw=q0)
    for t in TS:
        p, q = hold(t)
        np.testing.assert_array_equal(p, C)
        np.testing.assert_allclose(q, q0, atol=1e-15)
    wob = make_trajectory("hold", centre=C, wobble_rad=0.2, wobble_period_s=4.0, wobble_axis="x")
    angles = []
    for t in TS:
        p, q = wob(t)
        np.testing.assert_array_equal(p, C)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        angles.append(2 * math.atan2(q[0], q[3]))
        assert q[1] == q[2] == 0.0
    assert max(np.abs(angles)) == pytest.approx(0.2, abs=1e-3)
    np.testing.assert_allclose(wob(1.0)[1], [math.sin(0.1), 0, 0, math.cos(0.1)], atol=1e-12)


def test_trajectories_return_fresh_arrays():
    traj = make_trajectory("hold", centre=C)
    p, q = traj(0.0)
    p[0] = 99.0
    q[0] = 99.0
    assert traj(0.0)[0][0] == C[0] and traj(0.0)[1][0] == 0.0


# ---------------------------------------------------------------- sensor noise, delivery bursts, emissions()
def _poll(src, clock, duration_s, step_s=0.001):
    return run(src, clock, duration_s, step_s)


def _angle(q0, q1) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q0, q1)))))


def test_noise_is_seeded_per_emission_and_the_rest_is_unchanged():
    traj = make_trajectory("circle", centre=C, wobble_rad=0.2)
    c0, c1, c2 = FakeClock(), FakeClock(), FakeClock()
    clean = ScriptedSource(traj, rate_hz=90.0, jitter_s=0.001, clock=c0, seed=4)
    noisy = ScriptedSource(traj, rate_hz=90.0, jitter_s=0.001, clock=c1, seed=4, noise_m=0.002, noise_rad=0.0087)
    a, b = _poll(clean, c0, 20.0), _poll(noisy, c1, 20.0)
    assert [(t.seq, t.sender_time_s, t.receive_time_s) for t in a] == [(t.seq, t.sender_time_s, t.receive_time_s)
                                                                         for t in b]  # same timing
    dp = np.array([y.position_m - x.position_m for x, y in zip(a, b)])
    da = np.array([_angle(x.quat_xyzw, y.quat_xyzw) for x, y in zip(a, b)])
    assert len(dp) > 1700
    assert np.allclose(dp.std(axis=0), 0.002, rtol=0.1) and np.allclose(dp.mean(axis=0), 0.0, atol=2e-4)
    # the angle of a rotation vector with N(0, s^2) per axis has an RMS of sqrt(3) s
    assert math.sqrt(float(np.mean(da ** 2))) == pytest.approx(math.sqrt(3) * 0.0087, rel=0.1)
    assert all(abs(np.linalg.norm(t.quat_xyzw) - 1.0) < 1e-12 for t in b)
    # emission k's noise does not depend on how often the source is polled
    slow = ScriptedSource(traj, rate_hz=90.0, jitter_s=0.001, clock=c2, seed=4, noise_m=0.002, noise_rad=0.0087)
    by_seq = {t.seq: t for t in b}
    picked = _poll(slow, c2, 20.0, step_s=0.025)
    assert slow.counters.superseded > 0
    for t in picked:
        assert np.array_equal(t.position_m, by_seq[t.seq].position_m)
        assert np.array_equal(t.quat_xyzw, by_seq[t.seq].quat_xyzw)


def test_bursts_hold_targets_back_and_deliver_them_together():
    traj = make_trajectory("circle", centre=C)
    clock = FakeClock()
    src = ScriptedSource(traj, rate_hz=30.0, jitter_s=0.003, clock=clock, seed=2, burst_prob=0.05, burst_s=0.08)
    got = _poll(src, clock, 30.0)
    c = src.counters
    assert c.emitted == c.returned + c.superseded + c.lost and c.superseded > 0
    every = [t for _, t in ScriptedSource(traj, rate_hz=30.0, jitter_s=0.003, clock=FakeClock(), seed=2,
                                          burst_prob=0.05, burst_s=0.08).emissions(30.0)]
    late = np.array([t.receive_time_s - t.sender_time_s for t in every])
    assert late.max() == pytest.approx(0.08)  # held back up to burst_s (the burst starter the longest)
    assert 0.02 < np.mean(late > 0) < 0.3  # a burst start (5 %) holds 2-3 targets
    gaps = np.diff([t.receive_time_s for t in got])
    assert gaps.max() > 0.08 and 0.02 < np.median(gaps) < 0.045  # gaps where bursts held the stream
    again_clock = FakeClock()
    again = ScriptedSource(traj, rate_hz=30.0, jitter_s=0.003, clock=again_clock, seed=2, burst_prob=0.05,
                           burst_s=0.08)
    assert [(t.seq, t.receive_time_s) for t in _poll(again, again_clock, 30.0)] == [(t.seq, t.receive_time_s)
                                                                                  for t in got]
    plain_clock, none_clock = FakeClock(), FakeClock()
    plain = _poll(ScriptedSource(traj, rate_hz=30.0, jitter_s=0.003, clock=plain_clock, seed=2), plain_clock, 5.0)
    off = _poll(ScriptedSource(traj, rate_hz=30.0, jitter_s=0.003, clock=none_clock, seed=2, burst_prob=0.0,
                               burst_s=0.08), none_clock, 5.0)
    assert [(t.seq, t.sender_time_s) for t in off] == [(t.seq, t.sender_time_s) for t in plain]


def test_emissions_are_what_poll_hands_out():
    traj = make_trajectory("figure8", centre=C)
    kw = dict(rate_hz=60.0, jitter_s=0.004, seed=7, loss=0.1, noise_m=0.001, noise_rad=0.003, burst_prob=0.05,
              burst_s=0.06)
    clock = FakeClock()
    polled = _poll(ScriptedSource(traj, clock=clock, **kw), clock, 5.0)
    every = list(ScriptedSource(traj, clock=FakeClock(), **kw).emissions(5.0))
    arrivals = [d for d, _ in every]
    assert arrivals == sorted(arrivals) and len(every) == 300  # 5 s at 60 Hz, lost ones included (None)
    lost = [d for d, t in every if t is None]
    assert 0 < len(lost) < 60
    by_seq = {t.seq: (d, t) for d, t in every if t is not None}
    for t in polled:  # each polled target is an emission, polled at the first tick at or after its arrival
        d, e = by_seq[t.seq]
        assert e.sender_time_s == t.sender_time_s and np.array_equal(e.position_m, t.position_m)
        assert np.array_equal(e.quat_xyzw, t.quat_xyzw) and d <= t.receive_time_s < d + 0.001 + 1e-9


@pytest.mark.parametrize("kw", [{"noise_m": -1.0}, {"noise_rad": math.nan}, {"burst_s": -0.1},
                                {"burst_prob": 1.0}, {"burst_prob": -0.1}])
def test_noise_and_burst_parameters_are_checked(kw):
    with pytest.raises(InputError):
        ScriptedSource(make_trajectory("hold"), **kw)
