"""Safety-layer building blocks: pure functions on joint velocities, no robot, no clock.

Units: v in rad/s (or m/s for prismatic joints), a in rad/s^2, dt in s, distances in rad (or m).
"""

from __future__ import annotations

import math

import numpy as np

# The version of the controller's arithmetic: bumped by any change that alters the bits of a tick (the numpy
# controller's or the C++ kernel's, which reports the same number as _kernel.ARITHMETIC_VERSION; a test holds
# the two equal). Written into every log's fingerprint ("arithmetic_version"); replay compares it (a log
# whose fingerprint lacks it was made with version 1).
ARITHMETIC_VERSION = 3

# Where a decision of the tick would otherwise be taken by rounding noise (the numpy and the C++ paths agree to
# ~1e-12, not bit for bit, so a comparison of two nearly equal numbers can go either way on the two paths). The
# kernel exports the same values (_kernel.ERROR_FLOOR, STATUS_TOL, COND_DEADBAND, COND_SINGULAR, SINGULAR_SNAP;
# a test holds them equal).
ERROR_FLOOR = 1e-12   # a task error |e| (m, rad) at or below this is zero: the step from it would be noise
STATUS_TOL = 1e-9     # a limit shows in the status only when it changed the command by more than this (relative)
COND_DEADBAND = 1e-9  # a command leads away from a singularity: the measure one tick ahead lower by this fraction
COND_SINGULAR = 1e12  # the singularity measure above this is rounding noise (singular values to eps sigma_max): inf


def uniform_scale(v: np.ndarray, limit: np.ndarray) -> float:
    """The largest factor k <= 1 with |k v_i| <= limit_i for every i: one factor for all joints, so the
    direction of v is kept (MoveIt Servo's velocity scaling)."""
    a = np.abs(v)
    over = a > limit
    if not over.any():
        return 1.0
    return float(np.min(limit[over] / a[over]))


def stopping_speed(d: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """Largest speed v = n a dt from which a joint can still stop within distance d (>= 0) decelerating
    by a dt per step of dt (the integrator q += v dt): the distance covered, a dt^2 n(n+1)/2, equals d
    for n = sqrt(2 D + 1/4) - 1/2 with D = d / (a dt^2)."""
    adt = a * dt
    return adt * (np.sqrt(2.0 * np.maximum(d, 0.0) / (adt * dt) + 0.25) - 0.5)


SINGULAR_SNAP = 0.02  # a singularity slowdown that has cut the speed to this fraction ends in a halt


def singularity_scale(cond: float, low: float, high: float) -> float:
    """MoveIt Servo's scheme: 1 below `low`, falling linearly toward 0 at `high` (halt above; a non-finite cond
    halts). Applied only to a command that does not lead away from the singularity (the controller's rule). The
    linear fall alone would approach `high` ever more slowly and never halt: once it has cut the speed to
    SINGULAR_SNAP it halts (0), at cond = high - SINGULAR_SNAP (high - low)."""
    if not math.isfinite(cond) or cond >= high:
        return 0.0
    if cond <= low:
        return 1.0
    k = (high - cond) / (high - low)
    return 0.0 if k <= SINGULAR_SNAP else k


def ee_speed_excess(tw: np.ndarray, max_lin: float, max_ang: float) -> float:
    """How far an end-effector twist (v, w) is over the speed limits: max(|v| / max_lin, |w| / max_ang);
    <= 1 within them (NaN for a non-finite twist)."""
    lin, ang = tw[:3], tw[3:]
    return max(math.sqrt(float(lin @ lin)) / max_lin, math.sqrt(float(ang @ ang)) / max_ang)


def segment_fraction(a: np.ndarray, d: np.ndarray, limit: float) -> float:
    """The largest s in [0, 1] with |a + s d| <= limit, for |a| <= limit: the positive root of
    |d|^2 s^2 + 2 (a.d) s + |a|^2 - limit^2 = 0, in the form that does not cancel."""
    dd, ad = float(d @ d), float(a @ d)
    rest = limit * limit - float(a @ a)  # >= 0
    if dd + 2.0 * ad <= rest:  # |a + d| <= limit
        return 1.0
    if rest <= 0.0:
        return 0.0
    return rest / (ad + math.sqrt(ad * ad + dd * rest))
