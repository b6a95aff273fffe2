"""Input filters of the reference shaping: the One Euro filter on position and on the rotation manifold.

Hand tracking and VR controllers are noisy (millimetres and fractions of a degree, at 30-90 Hz). The
shaping's interpolation turns each noisy sample into a kink of the 1 kHz reference; the controller steps to
the reference in one tick (alpha = 1) and its acceleration limit then bangs from one bound to the other:
joint jerk of ±2 a_max / dt. The filter smooths the shaped 1 kHz reference before the controller sees it.

One Euro filter (Casiez, Roussel, Vogel, CHI 2012): an exponential low-pass whose cutoff rises with the
signal's speed, so that slow motion (where jitter shows) is smoothed hard and fast motion (where lag shows)
lightly. At each call, with dt the time since the previous call (seconds):

    alpha(fc)  = r / (1 + r),  r = 2π fc dt              (the smoothing factor of cutoff fc, Hz)
    v          = v + alpha(d_cutoff_hz) ((x - x_prev) / dt - v)   (speed estimate; x_prev the previous INPUT)
    fc         = min_cutoff_hz + beta |v|
    s_1        = s_1 + alpha(fc) (x - s_1)               (the classic filter: the output is s_1)

Three extensions, all off by default (``filter_order`` = 1, ``filter_lead`` = 0, ``filter_lead2`` = 0 is the
classic filter):
- ``filter_order`` = n: n such stages in cascade, all at the adaptive cutoff (s_k follows s_(k-1)): the
  roll-off steepens from 20 to 20 n dB/decade, which is what removes jerk (the third derivative weighs
  the noise by f³), at n times the delay at rest, n τ (τ = 1 / (2π fc));
- ``filter_lead`` = λ in [0, 1]: the output is s_n + c (s_(n-1) - s_n), c = λ n, a lead (trend) term that
  cancels c τ of that delay (λ = 1: the transfer function at rest is (1 + nτs) / (1 + τs)^n, no delay at
  DC, the remaining delay growing as ω²). The price: the gain rises above 1 at mid frequencies (about
  1 + n(n-1)(ωτ)²/2), so paths are drawn larger (a few per cent) and abrupt changes overshoot (34 % on a
  step with n = 4);
- ``filter_lead2`` = μ in [0, 1]: a second-order lead term on top, the output is
  s_n + c d1 + c2 (d0 - d1), d1 = s_(n-1) - s_n, d0 = s_(n-2) - s_(n-1), c2 = μ n(n-1)/2 (s_0 is the input;
  nothing for n = 1). Each stage gives s_(k-1) - s_k = τ s · s_k exactly in discrete time (τ = (1 - alpha) dt /
  alpha = 1 / (2π fc)), so with λ = 1 the transfer function at rest is (1 + nτs + μ C(n,2) τ²s²) / (1 + τs)^n:
  μ = 1 is 1 + O(s³) (exact on a parabola, but a phase lead: the output runs ahead as ω²); μ = 2(n+1)/(3n)
  cancels the ω² growth of the delay of the first-order lead ((n³ - n) τ³ ω² / 3), leaving an ω⁴ one. The
  roll-off is that of n - 2 stages and the overshoot larger (61 % on a step with n = 6, μ = 0.78).
  docs/BENCHMARKS.md ("Input filters") has what each costs and buys.

Position: x in metres, one cutoff for the three axes from the norm of the velocity (m/s): an isotropic
filter, which bends no path. ``beta`` is Hz per m/s. Orientation (unit quaternions x, y, z, w), on the
rotation manifold: the angular velocity is log(q_prev⁻¹ q) / dt (rad/s), low-passed the same way;
fc_rot = min_cutoff_rot_hz + beta_rot |ω| (``beta_rot``: Hz per rad/s); each stage moves along the geodesic,
s_k ← s_k ⊗ exp(alpha · log(s_k⁻¹ s_(k-1))) (a slerp by alpha), and the lead is
s_n ⊗ exp(c e1 + c2 (e0 - e1)), e1 = log(s_n⁻¹ s_(n-1)), e0 = log(s_(n-1)⁻¹ s_(n-2)) (c2 = 0: s_n ⊗ exp(c e1)).

Properties the tests hold: exact on constant input (x == s_k leaves s_k bit for bit; a zero relative
rotation leaves it bit for bit; the lead term is then exactly zero), the first call returns its input, a
call with dt <= 0 returns the previous output (nothing to integrate over), no clock is read (t is an
argument), the memory is the immutable ``OneEuroState`` (so a replay from the same inputs is bit-identical
and an old state can be stepped again). Per call it builds its new state and the two output arrays and
nothing else: the arithmetic is on Python floats, no numpy temporaries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# declared once in teleop.params: OneEuroParams is made of ShapingConfig's One Euro fields
from teleop.params import FILTERS, OneEuroParams

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, slots=True)
class OneEuroState:
    """The filter's whole memory: time of the previous call, the previous input, the stages' outputs, the
    low-passed speeds, and the output pose as read-only arrays."""

    t_s: float
    p_in: tuple      # previous input position (m)
    q_in: tuple      # previous input quaternion (x, y, z, w)
    p_st: tuple      # each stage's position (m), stage 1 first
    q_st: tuple      # each stage's quaternion
    v_hat: tuple     # low-passed linear velocity (m/s)
    w_hat: tuple     # low-passed angular velocity (rad/s)
    p_out: np.ndarray  # the output position, handed out as is (read-only)
    q_out: np.ndarray  # the output quaternion (read-only)


def _ro(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


def _alpha(cutoff_hz: float, dt: float) -> float:
    r = TWO_PI * cutoff_hz * dt
    return r / (1.0 + r)


def _log_rel(a, b) -> tuple[float, float, float]:
    """The rotation vector (rad) of a⁻¹ ⊗ b, shortest way round (q and -q are one rotation)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    # conj(a) ⊗ b, grouped so that each bracket is exactly 0 when b == a (exact on constant input)
    x = (aw * bx - ax * bw) + (az * by - ay * bz)
    y = (aw * by - ay * bw) + (ax * bz - az * bx)
    z = (aw * bz - az * bw) + (ay * bx - ax * by)
    w = aw * bw + ax * bx + ay * by + az * bz
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s == 0.0:
        return 0.0, 0.0, 0.0
    k = 2.0 * math.atan2(s, w) / s
    return x * k, y * k, z * k


def _rotate_by(q, rx: float, ry: float, rz: float) -> tuple:
    """q ⊗ exp(r), r a rotation vector (rad), renormalised."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle == 0.0:
        return q
    s = math.sin(0.5 * angle) / angle
    bx, by, bz, bw = rx * s, ry * s, rz * s, math.cos(0.5 * angle)
    ax, ay, az, aw = q
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    w = aw * bw - ax * bx - ay * by - az * bz
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def _floats(values) -> list:
    """Python floats of a numpy array (its tolist(), the fast way) or of any sequence of numbers."""
    return values.tolist() if isinstance(values, np.ndarray) and values.dtype == np.float64 else \
        [float(v) for v in values]


def one_euro_start(position_m, quat_xyzw, t_s: float, order: int = 1) -> OneEuroState:
    """The state after a first call at t_s: every stage and the output at the input, the speeds zero."""
    p = tuple(_floats(position_m))
    q = tuple(_floats(quat_xyzw))
    return OneEuroState(t_s, p, q, (p,) * order, (q,) * order, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), _ro(p), _ro(q))


def one_euro_step(state: OneEuroState | None, position_m, quat_xyzw, t_s: float, params) -> OneEuroState:
    """Filter one sample (position m, unit quaternion x, y, z, w) at time t_s (s); returns the new state,
    whose ``p_out`` / ``q_out`` are the filtered pose. ``state`` None: the first call. ``params``: anything
    with OneEuroParams' attributes (a ShapingConfig has them)."""
    n = params.filter_order
    if state is None or len(state.p_st) != n:
        return one_euro_start(position_m, quat_xyzw, t_s, n)
    dt = t_s - state.t_s
    if not dt > 0.0:
        return state
    px, py, pz = _floats(position_m)
    q = tuple(_floats(quat_xyzw))
    a_d = _alpha(params.d_cutoff_hz, dt)
    c = params.filter_lead * n  # the lead term cancels c stage delays (tau each) of the cascade's n
    # the second-order lead term (none for a single stage, whose s_(n-2) does not exist)
    c2 = params.filter_lead2 * (0.5 * n * (n - 1)) if n > 1 else 0.0

    # position: the speed estimate, the adaptive cutoff, the stages, the lead
    ix, iy, iz = state.p_in
    vx, vy, vz = state.v_hat
    vx += a_d * ((px - ix) / dt - vx)
    vy += a_d * ((py - iy) / dt - vy)
    vz += a_d * ((pz - iz) / dt - vz)
    a = _alpha(params.min_cutoff_hz + params.beta * math.sqrt(vx * vx + vy * vy + vz * vz), dt)
    ux, uy, uz = px, py, pz
    stages = []
    prev = prev2 = None
    for hx, hy, hz in state.p_st:
        hx += a * (ux - hx)
        hy += a * (uy - hy)
        hz += a * (uz - hz)
        stages.append((hx, hy, hz))
        prev2, prev = prev, (ux, uy, uz)
        ux, uy, uz = hx, hy, hz
    p_st = tuple(stages)
    if c2 == 0.0:
        p_hat = p_st[-1] if c == 0.0 else (ux + c * (prev[0] - ux), uy + c * (prev[1] - uy), uz + c * (prev[2] - uz))
    else:  # second-order lead: d1 = s_(n-1) - s_n, d2 = (s_(n-2) - s_(n-1)) - d1
        d1x, d1y, d1z = prev[0] - ux, prev[1] - uy, prev[2] - uz
        p_hat = (ux + (c * d1x + c2 * ((prev2[0] - prev[0]) - d1x)),
                 uy + (c * d1y + c2 * ((prev2[1] - prev[1]) - d1y)),
                 uz + (c * d1z + c2 * ((prev2[2] - prev[2]) - d1z)))

    # orientation, on the manifold: the same with slerps along geodesics
    rx, ry, rz = _log_rel(state.q_in, q)
    wx, wy, wz = state.w_hat
    wx += a_d * (rx / dt - wx)
    wy += a_d * (ry / dt - wy)
    wz += a_d * (rz / dt - wz)
    a_r = _alpha(params.min_cutoff_rot_hz + params.beta_rot * math.sqrt(wx * wx + wy * wy + wz * wz), dt)
    u = q
    qs = []
    prev_q = prev2_q = None
    for h in state.q_st:
        ex, ey, ez = _log_rel(h, u)
        prev2_q, prev_q = prev_q, u
        u = _rotate_by(h, a_r * ex, a_r * ey, a_r * ez)
        qs.append(u)
    q_st = tuple(qs)
    if c2 == 0.0:
        if c == 0.0:
            q_hat = u
        else:
            ex, ey, ez = _log_rel(u, prev_q)
            q_hat = _rotate_by(u, c * ex, c * ey, c * ez)
    else:  # the same in the tangent spaces: e1 = log(s_n⁻¹ s_(n-1)), e2 = log(s_(n-1)⁻¹ s_(n-2)) - e1
        ex, ey, ez = _log_rel(u, prev_q)
        fx, fy, fz = _log_rel(prev_q, prev2_q)
        q_hat = _rotate_by(u, c * ex + c2 * (fx - ex), c * ey + c2 * (fy - ey), c * ez + c2 * (fz - ez))

    old_p, old_q = state.p_out, state.q_out  # unchanged outputs are handed out again (a constant input)
    p_out = old_p if list(p_hat) == old_p.tolist() else _ro(p_hat)
    q_out = old_q if list(q_hat) == old_q.tolist() else _ro(q_hat)
    return OneEuroState(t_s, (px, py, pz), q, p_st, q_st, (vx, vy, vz), (wx, wy, wz), p_out, q_out)
