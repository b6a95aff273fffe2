"""Reference shaping: low-rate operator targets (~60 Hz) -> a smooth reference at the loop rate (1 kHz).

Pure logic with explicit state: ``shape(state, target, t_s) -> (state, Reference)`` reads no clock and does
no I/O, so the same inputs give a bit-identical reference (replay). Times are seconds on the loop's
monotonic clock; only ``Target.receive_time_s`` (local) is used, never the sender's clock. Poses are
T_world_ref in the target's frame: position in metres, quaternion (x, y, z, w).

Scheme (one input period of delay, on purpose):
- Keep a segment from A to B, B being the newest target and A the reference pose at the moment B arrived
  (not the previous target: so a new target never makes the reference jump). The segment starts at
  t_start = B's receive time (clamped into the last tick interval [t_prev_call, t]) and lasts one
  estimated input period T. At time t, u = (t - t_start) / T; position = (1-u) A + u B (linear),
  orientation = slerp(A, B, u) along the shortest arc. The reference reaches B one period after B
  arrived, i.e. about when the next target is due: it runs one input period behind the operator.
- 1 < u (the next target is late): extrapolate along the same line and the same relative rotation, for at
  most ``max_extrapolation_s`` beyond B and at most ``max_extrapolation_m`` / ``max_extrapolation_rad``
  past B; then hold there (kind "held").
- A single target (nothing to interpolate from yet): hold it. Before any target: kind "none".
- T is an exponential average of receive intervals, each clamped to >= ``min_period_s`` (two targets in the
  same tick divide by nothing), and intervals above ``max_period_s`` (a pause, not a rate) are ignored;
  ±3 ms of receive jitter at 60 Hz moves T by a fraction of a millisecond, so the reference does not jerk.
- A new session or a mode change restarts the segment from the current reference (no jump) without
  feeding the cross-session interval into T. Relative (clutch) poses are passed through as poses: the
  controller interprets them.
- Targets older than or equal to the newest (same session, seq not larger) or with invalid numbers are
  ignored and counted (``state.ignored``).

``Reference.new_target`` is True at the call at which a target first shapes the reference (it is applied
in the same call it is handed in); ``applied_delay_s`` = t - receive time then.

Input filter (``filter``, see teleop.control.filters): "none" (the default) hands the shaped pose out as is;
"one-euro" passes it, at every call, through the One Euro filter (``min_cutoff_hz``, ``min_cutoff_rot_hz``,
``beta``, ``beta_rot``, ``d_cutoff_hz``; ``filter_order`` stages, ``filter_lead``) whose memory is
``ShapingState.filter``. The filter runs on the shaped 1 kHz reference, not on the targets, so it smooths the
kinks the interpolation puts at each noisy sample, and it is continuous through everything the shaping does:
extrapolation, holds after a loss, a segment restarted by a new session or mode (the reference it is fed has
no jump, so neither has its output). A fresh ``ShapingState()`` (the Pipeline's restart while halted or for a
new relative session) restarts it at its input. Reference.u, kind and age_s are the shaping's; position_m /
quat_xyzw are the filtered pose (read-only arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from teleop.control.filters import OneEuroState, one_euro_step
from teleop.errors import InputError
from teleop.params import ShapingConfig  # declared once there: it is also the [shaping] config section
from teleop.pose import quat_mul
from teleop.target import Target

KINDS = ("interpolated", "extrapolated", "held", "none")


DEFAULT_CONFIG = ShapingConfig()
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


@dataclass(frozen=True, slots=True, eq=False)
class Segment:
    """What the newest target set up: the reference goes from (p_a, q_a) at t_start_s to (p_b, q_b) at
    t_start_s + period_s (u = 0 -> 1), and may continue to u_max. q_b is sign-aligned with q_a (shortest
    arc); the rotation from A to B is angle_rad about axis (in A's frame). moving is False while a single
    target is held (pose A)."""

    newest: Target
    moving: bool
    t_start_s: float
    period_s: float  # segment duration: the estimate of T when the segment began
    period_estimate_s: float  # exponential average of receive intervals (nan: none measured yet)
    p_a: np.ndarray
    q_a: np.ndarray
    p_b: np.ndarray
    q_b: np.ndarray
    axis: np.ndarray
    angle_rad: float
    u_max: float
    accepted: int  # targets that shaped the reference so far
    still: bool = False  # p_a == p_b exactly: the position is p_a for every u (no rounding of the lerp)


@dataclass(frozen=True, slots=True, eq=False)
class ShapingState:
    """The shaper's whole memory, an immutable value; start from ``ShapingState()``."""

    segment: Segment | None = None  # None before the first target
    t_last_s: float = -math.inf  # t of the previous shape() call
    ignored: int = 0  # stale, duplicate or invalid targets
    filter: OneEuroState | None = None  # the input filter's memory (None: not started, or filter "none")

    @property
    def newest(self) -> Target | None:
        return None if self.segment is None else self.segment.newest


@dataclass(frozen=True, slots=True, eq=False)
class Reference:
    """The shaped reference at time t_s. kind is one of KINDS; with kind "none" the pose is None.

    age_s: t_s - receive time of the newest target (slightly negative if the source stamped it after the
    tick's nominal time). u: segment parameter (0 = A, 1 = B, > 1 extrapolated). new_target: the newest
    target was handed in at this call (first applied now).
    """

    kind: str
    t_s: float
    position_m: np.ndarray | None
    quat_xyzw: np.ndarray | None
    u: float
    age_s: float
    new_target: bool
    session: str | None
    seq: int
    receive_time_s: float
    mode: str | None
    engaged: bool
    frame: str

    @property
    def T_world_ref(self) -> pin.SE3 | None:
        if self.position_m is None:
            return None
        x, y, z, w = self.quat_xyzw
        return pin.SE3(pin.Quaternion(w, x, y, z).normalized().toRotationMatrix(), self.position_m)

    @property
    def applied_delay_s(self) -> float:
        """Receive -> applied delay of the newest target (s) when it was applied at this call, else nan."""
        return self.t_s - self.receive_time_s if self.new_target else math.nan


# ---------------------------------------------------------------- quaternions (x, y, z, w)
def _unit(q: np.ndarray) -> np.ndarray:
    """q normalised; returned as is when already unit to rounding (so targets pass through bit for bit)."""
    n = math.sqrt(float(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]))
    return q if abs(n - 1.0) <= 1e-12 else q / n


def _relative(q0: np.ndarray, q1: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(q1 sign-aligned with q0, unit axis, angle in [0, pi]) of the rotation q0^-1 q1, in q0's frame."""
    conj = np.array([-q0[0], -q0[1], -q0[2], q0[3]])
    rel = quat_mul(conj, q1)
    if rel[3] < 0:  # q and -q are the same rotation: take the short way round
        rel, q1 = -rel, -q1
    s = math.sqrt(rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2)
    if s == 0.0:
        return q1, _ZERO3, 0.0
    return q1, rel[:3] / s, 2.0 * math.atan2(s, rel[3])


def _rot_step(base: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """base ⊗ (rotation of `angle` about `axis`)."""
    h = 0.5 * angle
    s = math.sin(h)
    return quat_mul(base, (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(h)))


def slerp(q0_xyzw, q1_xyzw, u: float) -> np.ndarray:
    """Spherical interpolation along the shortest arc (q1 and -q1 give the same result); u may lie outside
    [0, 1] (extrapolation along the same rotation). Exact at u = 0 (q0) and u = 1 (q1, sign-aligned)."""
    q0 = _unit(np.asarray(q0_xyzw, float))
    q1, axis, angle = _relative(q0, _unit(np.asarray(q1_xyzw, float)))
    return _orientation(q0, q1, axis, angle, u)


def _orientation(q_a, q_b, axis, angle, u) -> np.ndarray:
    if u == 0.0:
        return q_a.copy()
    if u == 1.0:
        return q_b.copy()
    if u <= 0.5:
        return _rot_step(q_a, axis, u * angle)
    return _rot_step(q_b, axis, (u - 1.0) * angle)  # from the nearer end: exact at u = 1, less rounding


# ---------------------------------------------------------------- shaping
def _pose(seg: Segment, u: float) -> tuple[np.ndarray, np.ndarray]:
    if not seg.moving or u == 0.0:
        return seg.p_a.copy(), seg.q_a.copy()
    p = seg.p_a.copy() if seg.still else (1.0 - u) * seg.p_a + u * seg.p_b  # exact at both ends, and when still
    return p, _orientation(seg.q_a, seg.q_b, seg.axis, seg.angle_rad, u)


def _u(seg: Segment, t: float) -> tuple[float, str]:
    if not seg.moving:
        return 0.0, "held"
    u = (t - seg.t_start_s) / seg.period_s
    if u <= 1.0:
        return max(u, 0.0), "interpolated"
    if u <= seg.u_max:
        return u, "extrapolated"
    return seg.u_max, "held"


def _valid(target: Target) -> tuple[np.ndarray, np.ndarray] | None:
    try:
        p = np.array(target.position_m, dtype=float).reshape(3)
        q = np.array(target.quat_xyzw, dtype=float).reshape(4)
    except (TypeError, ValueError):
        return None
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(p)) and math.isfinite(n) and n > 0.5 and math.isfinite(target.receive_time_s)):
        return None
    return p, _unit(q)


def _accept(state: ShapingState, target: Target, p_b, q_b, t: float, cfg: ShapingConfig) -> Segment:
    seg = state.segment
    if seg is None:  # the first target: nothing to interpolate from, hold it
        return Segment(target, False, math.nan, math.nan, math.nan, p_b, q_b, p_b, q_b, _ZERO3, 0.0, 1.0, 1)
    old = seg.newest
    # A = the current reference where the new segment starts: no jump
    t_start = min(max(target.receive_time_s, state.t_last_s), t)
    p_a, q_a = _pose(seg, _u(seg, t_start)[0])
    q_a = _unit(q_a)  # keep rounding from accumulating across segments
    est = seg.period_estimate_s
    restart = target.session != old.session or target.mode != old.mode
    interval = target.receive_time_s - old.receive_time_s
    if not restart and interval <= cfg.max_period_s:
        interval = max(interval, cfg.min_period_s)
        est = interval if math.isnan(est) else est + cfg.period_smoothing * (interval - est)
    period = cfg.default_period_s if math.isnan(est) else est
    q_b, axis, angle = _relative(q_a, q_b)
    dist = float(np.linalg.norm(p_b - p_a))
    du = cfg.max_extrapolation_s / period
    if dist > 0:
        du = min(du, cfg.max_extrapolation_m / dist)
    if angle > 0:
        du = min(du, cfg.max_extrapolation_rad / angle)
    return Segment(target, True, t_start, period, est, p_a, q_a, p_b, q_b, axis, angle, 1.0 + du,
                   seg.accepted + 1, bool(np.array_equal(p_a, p_b)))


def shape(state: ShapingState, target: Target | None, t: float,
          config: ShapingConfig = DEFAULT_CONFIG) -> tuple[ShapingState, Reference]:
    """One tick: hand in the newest polled target (or None) and the tick time t (s, the loop's clock);
    returns the next state and the reference at t. Call with non-decreasing t."""
    if not math.isfinite(t):
        raise InputError(f"shape(): t must be a finite time in seconds, got {t!r}")
    seg, ignored, new = state.segment, state.ignored, False
    if target is not None:
        pq = _valid(target)
        if pq is None or (seg is not None and target.session == seg.newest.session
                          and target.seq <= seg.newest.seq):
            ignored += 1
        else:
            seg, new = _accept(state, target, pq[0], pq[1], t, config), True
    if seg is None:
        return ShapingState(seg, t, ignored), Reference("none", t, None, None, math.nan, math.nan, False, None,
                                                        -1, math.nan, None, False, "world")
    u, kind = _u(seg, t)
    p, q = _pose(seg, u)
    fs = state.filter
    if config.filter == "one-euro":
        fs = one_euro_step(fs, p, q, t, config)
        p, q = fs.p_out, fs.q_out
    state = ShapingState(seg, t, ignored, fs)
    b = seg.newest
    return state, Reference(kind, t, p, q, u, t - b.receive_time_s, new, b.session, b.seq,
                            b.receive_time_s, b.mode, b.engaged, b.frame)
