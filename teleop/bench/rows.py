"""``record_rows``: realistic, smoothly varying record rows of a run, the data bench_record writes (a run's
signals compress as random poses do not)."""

from __future__ import annotations

import numpy as np

from teleop.control.controller import Status
from teleop.errors import InputError
from teleop.robot import Robot


def record_rows(robot: Robot, n: int, rate_hz: float = 1000.0, method: str = "dls", t0_unix_ns: int = 0,
                seed: int = 0, target_hz: float = 60.0) -> np.ndarray:
    """n realistic, smoothly varying record rows (teleop.schema.row_dtype) of a run at rate_hz.

    q(t): each tangent coordinate a sinusoid about robot.middle() (a quarter of the joint's half range,
    0.5 rad for unbounded or multi-coordinate joints; frequencies 0.1 + 0.037 j Hz, seeded phases),
    integrated and clamped into the limits; q_cmd = q of the next tick, v_cmd = dq/dt; ee pose = fk(q);
    the reference and the goal = the ee pose of the next tick; err = (R_ee^T dp, log3(R_ee^T R_ref)) and its
    norms. A target (session "bench", seq counting up, the reference pose) every 1/target_hz s; status
    interpolated, mode track, one IK iteration. Lateness and compute time are what they are in a run, small
    noise (seeded: exponential, 5 us and 200 + 30 us). Stamps: t0_unix_ns + k / rate_hz, deadline_s 100 + k /
    rate_hz. Not random poses: random noise does not compress, a run's signals do.
    """
    import pinocchio as pin

    from teleop.ik.methods import METHODS
    from teleop.schema import empty_row, row_dtype

    if n < 1:
        raise InputError(f"n must be at least 1 row, got {n}")
    rng = np.random.default_rng(seed)
    nq, nv = robot.nq, robot.nv
    dt = 1.0 / rate_hz
    mid = robot.middle()
    if nq == nv:
        half = 0.5 * (robot.upper - robot.lower)
        amp = np.where(robot.bounded & np.isfinite(half), 0.25 * np.where(np.isfinite(half), half, 0.0), 0.5)
    else:
        amp = np.full(nv, 0.5)
    w = 2 * np.pi * (0.1 + 0.037 * np.arange(nv))
    phase = rng.uniform(0, 2 * np.pi, nv)
    t = np.arange(n + 1) * dt
    dq = amp * np.sin(np.outer(t, w) + phase)
    vel = amp * w * np.cos(np.outer(t, w) + phase)
    q = np.empty((n + 1, nq))
    p = np.empty((n + 1, 3))
    quat = np.empty((n + 1, 4))
    R = np.empty((n + 1, 3, 3))
    for k in range(n + 1):
        q[k] = robot.clamp(robot.integrate(mid, dq[k]))
        T = robot.fk(q[k])
        p[k], R[k] = T.translation, T.rotation
        quat[k] = pin.Quaternion(T.rotation).coeffs()
    rot_err = np.array([pin.log3(R[k].T @ R[k + 1]) for k in range(n)]).reshape(n, 3)
    pos_err = np.einsum("nji,nj->ni", R[:n], p[1:] - p[:n])

    rows = np.zeros(n, row_dtype(nq, nv))
    rows[:] = empty_row(nq, nv)
    k = np.arange(n)
    rows["tick"] = k
    rows["deadline_index"] = k
    rows["deadline_s"] = 100.0 + k * dt
    rows["stamp_ns"] = t0_unix_ns + np.round(k * dt * 1e9).astype(np.int64)
    rows["lateness_s"] = rng.exponential(5e-6, n)
    rows["compute_s"] = 200e-6 + rng.exponential(30e-6, n)
    slot = np.floor(k * dt * target_hz + 1e-9).astype(np.int64)
    has = np.ones(n, bool)
    has[1:] = slot[1:] != slot[:-1]
    rows["has_target"] = has
    rows["session"] = np.where(has, b"bench", b"")
    rows["seq"] = np.where(has, np.cumsum(has) - 1, -1)
    rows["recv_s"] = np.where(has, rows["deadline_s"] - 3e-4, np.nan)
    rows["engaged"] = has
    rows["target_p"][has] = p[1:][has]
    rows["target_quat"][has] = quat[1:][has]
    rows["ref_kind"] = 1
    rows["ref_p"], rows["ref_quat"] = p[1:], quat[1:]
    rows["goal_p"], rows["goal_quat"] = p[1:], quat[1:]
    rows["q"], rows["q_cmd"], rows["v_cmd"] = q[:n], q[1:], vel[:n]
    rows["ee_p"], rows["ee_quat"] = p[:n], quat[:n]
    rows["err"][:, :3], rows["err"][:, 3:] = pos_err, rot_err
    rows["err_pos_m"] = np.linalg.norm(pos_err, axis=1)
    rows["err_rot_rad"] = np.linalg.norm(rot_err, axis=1)
    rows["iterations"] = 1
    rows["method"] = list(METHODS).index(method)
    rows["status"] = int(Status.INTERPOLATED)
    rows["ctl_mode"] = 0
    return rows
