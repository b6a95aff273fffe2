"""SimulatedArm: a kinematic arm that follows joint commands within its limits.

Each ``step(q_command)`` advances dt seconds. Per joint, in tangent space (nv entries; a continuous joint
has nq = 2 coordinates and nv = 1, so every update goes through ``robot.difference`` / ``robot.integrate``):

1. The command is clamped into the position limits; e = difference(q, q_command) (rad or m).
2. Desired velocity v_des = beta * e / dt with beta = 1 - exp(-dt / lag_tau_s): the exact discrete
   first-order lag (position reaches 63.2 % of a step after lag_tau_s). lag_tau_s = 0 gives beta = 1: a
   feasible command is reached exactly in one step.
3. Braking toward the command: the velocity relative to the command's own velocity (estimated from the
   last two commands) is capped so the arm can stop on it at the acceleration limit, so a far step
   command is approached without overshoot and a moving command is still followed exactly.
4. Saturation: |v| <= velocity_limit (rad/s or m/s), |v - v_prev| <= acceleration_limit * dt, and v
   capped so that every bounded joint can stop before its position limit (always feasible: that cap
   falls by at most a*dt per step). Then q <- integrate(q, v * dt), clamped into the limits.

Braking uses the exact discrete stopping distance: at step dt and deceleration a, the shortest way to
stop from speed v = (n + f) a dt (n whole, 0 <= f < 1) covers a dt^2 (n (n+1)/2 + (n+1) f), this step
included; the cap at distance d inverts that, so a braking arm lands on its goal without overshoot
(at d < a dt^2 the cap is d / dt: one step onto it).

State: the measured q (nq) and v (nv, the velocity used over the last step). No clock; deterministic.
"""

from __future__ import annotations

import math

import numpy as np

from teleop.errors import InputError
from teleop.robot import Robot


class SimulatedArm:
    """The simulated robot. robot: a teleop Robot; q0: initial configuration (nq); dt: step, s;
    lag_tau_s: first-order lag time constant, s (0 = none)."""

    def __init__(self, robot: Robot, q0, dt: float, lag_tau_s: float = 0.0):
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"SimulatedArm: dt must be a finite number of seconds > 0, got {dt!r}")
        if not (math.isfinite(lag_tau_s) and lag_tau_s >= 0):
            raise InputError(f"SimulatedArm: lag_tau_s must be >= 0 s, got {lag_tau_s!r}")
        v_max = np.asarray(robot.velocity_limit, float)
        a_max = np.asarray(robot.acceleration_limit, float)
        if not (np.all(np.isfinite(v_max) & (v_max > 0)) and np.all(np.isfinite(a_max) & (a_max > 0))):
            raise InputError("SimulatedArm: velocity and acceleration limits must be finite and > 0, got "
                             f"{v_max} and {a_max}")
        self.robot = robot
        self.dt = float(dt)
        self.lag_tau_s = float(lag_tau_s)
        self.beta = 1.0 if lag_tau_s == 0 else -math.expm1(-self.dt / self.lag_tau_s)
        self._v_max, self._neg_v_max = v_max, -v_max
        self._dv = a_max * self.dt  # largest velocity change per step
        self._lower, self._upper = robot.lower.copy(), robot.upper.copy()
        self._lim_q, self._lim_v = robot.limit_q_idx, robot.limit_v_idx
        nv, m = robot.nv, robot.limit_v_idx.size
        # braking distances, one buffer: [|e| (nv), room to upper (m), room to lower (m)]
        a_all = np.concatenate([a_max, a_max[self._lim_v], a_max[self._lim_v]])
        self._inv_c = 1.0 / (a_all * self.dt * self.dt)
        self._adt = a_all * self.dt
        self._d = np.empty(nv + 2 * m)
        self._lim_lower, self._lim_upper = self._lower[self._lim_q], self._upper[self._lim_q]
        self._v = np.zeros(nv)
        self._lo, self._hi = np.empty(nv), np.empty(nv)
        self.reset(q0)

    @property
    def q(self) -> np.ndarray:
        """Measured configuration (nq), read-only."""
        return self._q

    @property
    def v(self) -> np.ndarray:
        """Measured velocity (nv, rad/s or m/s): the one applied over the last step (a copy)."""
        return self._v.copy()

    def reset(self, q, v=None) -> None:
        """Put the arm at q (clamped into the limits), at rest unless v (nv) is given."""
        q = self.robot.clamp(self.robot.check_q(q))
        q.flags.writeable = False
        self._q = self._q_cmd_prev = q
        if v is None:
            self._v[:] = 0.0
        else:
            v = np.asarray(v, float)
            if v.shape != (self.robot.nv,) or not np.all(np.isfinite(v)):
                raise InputError(f"SimulatedArm.reset: v must be {self.robot.nv} finite numbers, got {v!r}")
            np.minimum(np.maximum(v, self._neg_v_max), self._v_max, out=self._v)

    def _brake(self, d: np.ndarray) -> np.ndarray:
        """Largest speeds from which the distances d (the `_d` layout) can still be stopped in, exactly,
        at the acceleration limit with steps of dt (see the module docstring)."""
        D = np.maximum(d, 0.0)
        D *= self._inv_c
        n = np.sqrt(8.0 * D + 1.0)
        n -= 1.0
        n *= 0.5
        np.floor(n, out=n)
        f = n * (n + 1.0)
        f *= -0.5
        f += D
        f /= n + 1.0
        np.minimum(np.maximum(f, 0.0, out=f), 1.0, out=f)
        n += f
        n *= self._adt
        return n

    def step(self, q_command) -> np.ndarray:
        """Advance one dt toward q_command (nq); returns the measured q (read-only, new each step)."""
        robot, dt, v, lo, hi, d = self.robot, self.dt, self._v, self._lo, self._hi, self._d
        q_cmd = np.asarray(q_command, dtype=float)
        if q_cmd.shape != (robot.nq,) or not np.isfinite(q_cmd).all():
            robot.check_q(q_cmd)  # raises InputError naming the problem
        q_cmd = np.minimum(np.maximum(q_cmd, self._lower), self._upper)
        q, nv = self._q, robot.nv
        e = robot.difference(q, q_cmd)
        v_cmd = robot.difference(self._q_cmd_prev, q_cmd)
        v_cmd *= 1.0 / dt
        np.minimum(np.maximum(v_cmd, self._neg_v_max, out=v_cmd), self._v_max, out=v_cmd)
        self._q_cmd_prev = q_cmd
        np.abs(e, out=d[:nv])
        if self._lim_v.size:
            qi = q[self._lim_q]
            m = self._lim_v.size
            np.subtract(self._lim_upper, qi, out=d[nv:nv + m])
            np.subtract(qi, self._lim_lower, out=d[nv + m:])
        room = self._brake(d)
        # toward the command, the speed relative to the command's own must allow stopping on it
        v_des = e * (self.beta / dt)
        v_des = np.where(e > 0, np.minimum(v_des, v_cmd + room[:nv]),
                         np.where(e < 0, np.maximum(v_des, v_cmd - room[:nv]), v_des))
        np.subtract(v, self._dv, out=lo)
        np.add(v, self._dv, out=hi)
        np.maximum(lo, self._neg_v_max, out=lo)
        np.minimum(hi, self._v_max, out=hi)
        if self._lim_v.size:  # stop before the position limits
            iv = self._lim_v
            hi[iv] = np.minimum(hi[iv], room[nv:nv + m])
            lo[iv] = np.maximum(lo[iv], -room[nv + m:])
        np.maximum(lo, np.minimum(v_des, hi, out=v), out=v)  # lo wins if rounding crossed them
        q = robot.integrate(q, v * dt)
        np.minimum(np.maximum(q, self._lower, out=q), self._upper, out=q)
        q.flags.writeable = False
        self._q = q
        return q
