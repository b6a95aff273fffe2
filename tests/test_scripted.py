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
