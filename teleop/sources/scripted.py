"""Scripted operator: trajectories (pure functions of time) and ScriptedSource.

A trajectory is called as `traj(t_s) -> (position_m (3,), quat_xyzw (4,))`, t in seconds since the
trajectory started. Positions are offsets from `centre` (metres, in the target frame) plus centre;
the orientation is `quat_xyzw` (fixed) optionally wobbling about `wobble_axis` by
`wobble_rad * sin(2π t / wobble_period_s)` (slowly varying). Build one by name with
`make_trajectory("circle", radius=0.05, period_s=4.0, ...)`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from teleop.errors import InputError
from teleop.pose import quat_mul
from teleop.target import Target

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
_PLANES = {"xy": ("x", "y"), "yz": ("y", "z"), "xz": ("x", "z"), "zx": ("z", "x"),
           "yx": ("y", "x"), "zy": ("z", "y")}


def _vec(name, value, n=3) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be {n} finite numbers, got {value!r}")
    return a


def _axis(name, value) -> np.ndarray:
    a = _vec(name, _AXES[value] if isinstance(value, str) and value in _AXES else value)
    norm = np.linalg.norm(a)
    if norm < 1e-9:
        raise InputError(f"{name} must be 'x', 'y', 'z' or a non-zero vector, got {value!r}")
    return a / norm


def _positive(name, value) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a positive finite number, got {value!r}")
    return v


@dataclass(frozen=True)
class Trajectory:
    """Base: the centre pose and the orientation law. Subclasses define `offset(t) -> (3,)`."""

    centre: tuple = (0.0, 0.0, 0.0)      # metres
    quat_xyzw: tuple = (0.0, 0.0, 0.0, 1.0)
    wobble_rad: float = 0.0              # orientation wobble amplitude, radians
    wobble_period_s: float = 8.0
    wobble_axis: object = "z"            # 'x' | 'y' | 'z' | (3,) vector, in the centre orientation
    _c: np.ndarray = field(init=False, repr=False, compare=False)
    _q: np.ndarray = field(init=False, repr=False, compare=False)
    _w: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        q = _vec("quat_xyzw", self.quat_xyzw, 4)
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise InputError(f"quat_xyzw must be unit norm, got {self.quat_xyzw!r}")
        object.__setattr__(self, "_c", _vec("centre", self.centre))
        object.__setattr__(self, "_q", q / np.linalg.norm(q))
        object.__setattr__(self, "_w", _axis("wobble_axis", self.wobble_axis))
        _positive("wobble_period_s", self.wobble_period_s)
        if not math.isfinite(float(self.wobble_rad)):
            raise InputError(f"wobble_rad must be finite, got {self.wobble_rad!r}")

    def offset(self, t: float) -> np.ndarray:
        return np.zeros(3)

    def orientation(self, t: float) -> np.ndarray:
        if self.wobble_rad == 0.0:
            return self._q.copy()
        half = 0.5 * self.wobble_rad * math.sin(2.0 * math.pi * t / self.wobble_period_s)
        d = np.array([*(math.sin(half) * self._w), math.cos(half)])
        q = quat_mul(self._q, d)
        return q / np.linalg.norm(q)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Pose at time t (seconds): (position_m (3,), quat_xyzw (4,)), fresh arrays."""
        return self._c + self.offset(float(t)), self.orientation(float(t))


@dataclass(frozen=True)
class Hold(Trajectory):
    """The centre pose, constant (apart from an optional wobble)."""


@dataclass(frozen=True)
class Circle(Trajectory):
    """centre + radius·(cos θ·u + sin θ·v), θ = 2π t / period_s + phase_rad; (u, v) from `plane`."""

    radius: float = 0.05       # metres
    period_s: float = 4.0
    plane: str = "xy"
    phase_rad: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if self.plane not in _PLANES:
            raise InputError(f"plane must be one of {sorted(_PLANES)}, got {self.plane!r}")
        _positive("radius", self.radius)
        _positive("period_s", self.period_s)

    def offset(self, t):
        u, v = (np.array(_AXES[a]) for a in _PLANES[self.plane])
        th = 2.0 * math.pi * t / self.period_s + self.phase_rad
        return self.radius * (math.cos(th) * u + math.sin(th) * v)


@dataclass(frozen=True)
class Figure8(Trajectory):
    """centre + amplitude·(sin θ·u + ½ sin 2θ·v), θ = 2π t / period_s: through the centre at
    t = 0 and t = period_s / 2; width 2·amplitude along u, height amplitude along v."""

    amplitude: float = 0.05    # metres
    period_s: float = 6.0
    plane: str = "xy"

    def __post_init__(self):
        super().__post_init__()
        if self.plane not in _PLANES:
            raise InputError(f"plane must be one of {sorted(_PLANES)}, got {self.plane!r}")
        _positive("amplitude", self.amplitude)
        _positive("period_s", self.period_s)

    def offset(self, t):
        u, v = (np.array(_AXES[a]) for a in _PLANES[self.plane])
        th = 2.0 * math.pi * t / self.period_s
        return self.amplitude * (math.sin(th) * u + 0.5 * math.sin(2.0 * th) * v)


@dataclass(frozen=True)
class Line(Trajectory):
    """Back and forth between centre − amplitude·axis (t = 0, period_s, ...) and
    centre + amplitude·axis (t = period_s / 2, ...), with a cosine (smooth) profile."""

    axis: object = "x"
    amplitude: float = 0.05    # metres, half the stroke
    period_s: float = 4.0
    _a: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "_a", _axis("axis", self.axis))
        _positive("amplitude", self.amplitude)
        _positive("period_s", self.period_s)

    def offset(self, t):
        s = -math.cos(2.0 * math.pi * t / self.period_s)
        return self.amplitude * s * self._a


@dataclass(frozen=True)
class Waypoints(Trajectory):
    """Straight segments through `points` (offsets from centre, metres), reaching points[i] at
    times[i]; holds the last point afterwards (or, with loop=True, returns to points[0] and
    repeats). Segment timing: `speed_mps` (constant speed) or `durations_s` (one per segment)."""

    points: tuple = ((0.0, 0.0, 0.0),)
    speed_mps: float | None = None
    durations_s: tuple | None = None
    loop: bool = False
    _p: np.ndarray = field(init=False, repr=False, compare=False)
    _t: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        super().__post_init__()
        pts = [_vec(f"points[{i}]", p) for i, p in enumerate(self.points)]
        if not pts:
            raise InputError("waypoints need at least one point")
        if self.loop and len(pts) > 1:
            pts.append(pts[0])
        pts = np.array(pts)
        n_seg = len(pts) - 1
        if (self.speed_mps is None) == (self.durations_s is None) and n_seg > 0:
            raise InputError("waypoints need exactly one of speed_mps or durations_s")
        if self.speed_mps is not None:
            speed = _positive("speed_mps", self.speed_mps)
            durs = np.linalg.norm(np.diff(pts, axis=0), axis=1) / speed
        else:
            durs = np.asarray(self.durations_s if n_seg else [], dtype=np.float64).reshape(-1)
            if durs.shape != (n_seg,) or not np.all(np.isfinite(durs)) or np.any(durs < 0):
                raise InputError(f"durations_s must be {n_seg} non-negative numbers "
                                 f"(one per segment), got {self.durations_s!r}")
        object.__setattr__(self, "_p", pts)
        object.__setattr__(self, "_t", np.concatenate([[0.0], np.cumsum(durs)]))

    @property
    def times_s(self) -> np.ndarray:
        """When each point (incl. the closing one with loop=True) is reached, seconds."""
        return self._t.copy()

    def offset(self, t):
        times, pts = self._t, self._p
        total = times[-1]
        if t <= 0.0:
            return pts[0].copy()
        if total <= 0.0:
            return pts[-1].copy()
        if self.loop:
            t = math.fmod(t, total)
        elif t >= total:
            return pts[-1].copy()
        i = min(int(np.searchsorted(times, t, side="right")) - 1, len(pts) - 2)
        span = times[i + 1] - times[i]
        a = 1.0 if span <= 0.0 else (t - times[i]) / span
        return pts[i] + a * (pts[i + 1] - pts[i])


TRAJECTORIES = {"hold": Hold, "circle": Circle, "figure8": Figure8, "figure-8": Figure8,
                "line": Line, "waypoints": Waypoints}


def make_trajectory(name: str, **params) -> Trajectory:
    """A trajectory by registry name (hold, circle, figure8 / figure-8, line, waypoints)."""
    cls = TRAJECTORIES.get(name)
    if cls is None:
        raise InputError(f"unknown trajectory {name!r}; known: {sorted(TRAJECTORIES)}")
    try:
        return cls(**params)
    except InputError:
        raise
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad parameters for trajectory {name!r}: {exc}") from None


@dataclass
class ScriptedCounters:
    """emitted == returned + superseded (an emission overtaken before a poll saw it) + lost (dropped by
    the simulated loss, never seen)."""

    emitted: int = 0
    returned: int = 0
    superseded: int = 0
    lost: int = 0


class ScriptedSource:
    """A simulated operator emitting targets at its own rate, read through the injected clock.

    Emission k is due at start + k / rate_hz + u_k, u_k ~ U(−jitter_s, +jitter_s) from a seeded
    generator; `start` is the clock at the first poll (or `start_time_s`). poll() returns the newest
    emission due by clock() (None if none is new); its pose is trajectory(t_k) and its
    sender_time_s is t_k = k / rate_hz + u_k (seconds since start). If several fell due since the
    last poll only the newest is returned (the others count as superseded). Same clock readings and
    seed give the same targets. The clock is never read anywhere else.

    Loss (a lossy link): with ``loss`` > 0 each emission is dropped with that probability (counted in
    ``counters.lost``; its seq k is never handed out), drawn from a second generator seeded with
    (seed, LOSS_STREAM), so the jitter, and with loss = 0 everything, is as without it.

    Sensor noise (a hand tracker, a VR controller): with ``noise_m`` / ``noise_rad`` > 0 each emission's
    pose is perturbed by n_p ~ N(0, noise_m² I₃) (metres, added in the target frame) and a rotation
    exp(n_r), n_r ~ N(0, noise_rad² I₃) (radians, applied on the right: in the pose's own axes). The draws
    come from a generator seeded with (seed, NOISE_STREAM), six numbers for every emission k whether it is
    lost, superseded or returned: emission k's noise depends on (seed, k) only, and with the noise off
    the targets are bit for bit those of the same source without it (same times, same losses).

    Delivery bursts (a phone on Wi-Fi): with ``burst_prob`` > 0 an emission starts a burst with that
    probability (drawn from (seed, BURST_STREAM)): it and every emission made within ``burst_s`` after it
    are held back by the link and all arrive together at its end (their sender times and poses are those
    of when they were made); a poll after that returns the newest, the others are superseded. An
    emission inside a burst does not start another.
    """

    LOSS_STREAM = 1  # the loss generator's seed is (seed, LOSS_STREAM)
    NOISE_STREAM = 2  # the noise generator's: (seed, NOISE_STREAM)
    BURST_STREAM = 3  # the bursts': (seed, BURST_STREAM)

    def __init__(self, trajectory, rate_hz: float = 60.0, jitter_s: float = 0.003,
                 clock=time.monotonic, seed: int = 0, session: str = "scripted",
                 mode: str = "absolute", engaged: bool = True, frame: str = "world",
                 start_time_s: float | None = None, loss: float = 0.0, noise_m: float = 0.0,
                 noise_rad: float = 0.0, burst_prob: float = 0.0, burst_s: float = 0.0):
        rate_hz = _positive("rate_hz", rate_hz)
        if not (math.isfinite(jitter_s) and 0.0 <= jitter_s < 0.5 / rate_hz):
            raise InputError(f"jitter_s must be in [0, {0.5 / rate_hz:.4g}) at {rate_hz} Hz, "
                             f"got {jitter_s!r}")
        if not (isinstance(loss, (int, float)) and math.isfinite(loss) and 0.0 <= loss < 1.0):
            raise InputError(f"loss must be a probability in [0, 1), got {loss!r}")
        for name, v in (("noise_m", noise_m), ("noise_rad", noise_rad), ("burst_s", burst_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise InputError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(burst_prob, (int, float)) and math.isfinite(burst_prob) and 0.0 <= burst_prob < 1.0):
            raise InputError(f"burst_prob must be a probability in [0, 1), got {burst_prob!r}")
        if mode not in ("absolute", "relative"):
            raise InputError(f"mode must be 'absolute' or 'relative', got {mode!r}")
        self.trajectory = trajectory
        self.rate_hz, self.jitter_s = rate_hz, float(jitter_s)
        self.session, self.mode, self.engaged, self.frame = session, mode, bool(engaged), frame
        self.counters = ScriptedCounters()
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self.loss = float(loss)
        self._loss_rng = np.random.default_rng((seed, self.LOSS_STREAM)) if self.loss > 0.0 else None
        self.noise_m, self.noise_rad = float(noise_m), float(noise_rad)
        noisy = self.noise_m > 0.0 or self.noise_rad > 0.0
        self._noise_rng = np.random.default_rng((seed, self.NOISE_STREAM)) if noisy else None
        self.burst_prob, self.burst_s = float(burst_prob), float(burst_s)
        bursty = self.burst_prob > 0.0 and self.burst_s > 0.0
        self._burst_rng = np.random.default_rng((seed, self.BURST_STREAM)) if bursty else None
        self._burst_end = -math.inf        # the current burst's release time since start, seconds
        self._start = start_time_s
        self._k = 0                        # next emission index
        self._next_t = self._draw(0)       # its time since start, seconds
        self._next_d = self._deliver(self._next_t)  # when it arrives (since start): t, or a burst's end

    def _draw(self, k: int) -> float:
        u = self._rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s > 0 else 0.0
        return max(0.0, k / self.rate_hz + u)

    def _deliver(self, t: float) -> float:
        """The arrival time (since start) of an emission made at t: t, or the end of the burst holding it."""
        if self._burst_rng is None:
            return t
        if t < self._burst_end:
            return self._burst_end
        if self._burst_rng.random() < self.burst_prob:
            self._burst_end = t + self.burst_s
            return self._burst_end
        return t

    def _noise(self):
        """Emission k's noise draw (six numbers), or None without noise."""
        return None if self._noise_rng is None else self._noise_rng.standard_normal(6)

    def _pose(self, t_k: float, n) -> tuple[np.ndarray, np.ndarray]:
        position, quat = self.trajectory(t_k)
        position, quat = np.asarray(position), np.asarray(quat)
        if n is None:
            return position, quat
        position = position + self.noise_m * n[:3]
        r = self.noise_rad * n[3:]
        angle = math.sqrt(float(r @ r))
        if angle > 0.0:
            s = math.sin(0.5 * angle) / angle
            quat = quat_mul(quat, (r[0] * s, r[1] * s, r[2] * s, math.cos(0.5 * angle)))
            quat = quat / np.linalg.norm(quat)
        return position, quat

    def emissions(self, until_s: float):
        """Every emission arriving by `until_s` (s since start) not yet handed out, in order, as
        (arrival time since start, Target with receive_time_s = that arrival time, or None if lost).
        Advances the source: poll() and emissions() share one stream of emissions. A sender (teleop stream)
        uses it to send each one at its arrival time; the counters are poll()'s, not touched here."""
        while self._next_d <= until_s:
            k, t_k, d_k, n = self._k, self._next_t, self._next_d, self._noise()
            lost = self._loss_rng is not None and self._loss_rng.random() < self.loss
            self._k += 1
            self._next_t = self._draw(self._k)
            self._next_d = self._deliver(self._next_t)
            if lost:
                yield d_k, None
                continue
            position, quat = self._pose(t_k, n)
            yield d_k, Target(session=self.session, seq=k, sender_time_s=t_k, receive_time_s=d_k,
                              mode=self.mode, engaged=self.engaged, position_m=position, quat_xyzw=quat,
                              frame=self.frame)

    def poll(self) -> Target | None:
        now = self._clock()
        if self._start is None:
            self._start = now
        due, n_due, n_lost = None, 0, 0
        while self._start + self._next_d <= now:  # absolute deadline: no float drift in now - start
            n = self._noise()
            if self._loss_rng is not None and self._loss_rng.random() < self.loss:
                n_lost += 1
            else:
                due = (self._k, self._next_t, n)
                n_due += 1
            self._k += 1
            self._next_t = self._draw(self._k)
            self._next_d = self._deliver(self._next_t)
        if n_lost:
            self.counters.emitted += n_lost
            self.counters.lost += n_lost
        if due is None:
            return None
        self.counters.emitted += n_due
        self.counters.superseded += n_due - 1
        self.counters.returned += 1
        k, t_k, n = due
        position, quat = self._pose(t_k, n)
        return Target(session=self.session, seq=k, sender_time_s=t_k, receive_time_s=now,
                      mode=self.mode, engaged=self.engaged, position_m=position,
                      quat_xyzw=quat, frame=self.frame)

    def close(self) -> None:
        pass
