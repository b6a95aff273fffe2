"""The per-tick record: one fixed-size row (a numpy structured dtype) per executed tick.

The tick fills one row of a preallocated ring (teleop.record.recorder); the writer process turns batches
of rows into MCAP and Rerun messages. Everything replay needs is in the row, so nothing else of the run's
live state has to be kept. Units: seconds, metres, radians; poses are world-frame (the URDF root);
quaternions (x, y, z, w).

Fields (nq, nv: the robot's configuration and tangent sizes):
    tick            int64    executed-tick index k_exec (0, 1, 2, ... contiguous)
    deadline_index  int64    the loop's deadline index k (skips missed deadlines)
    deadline_s      float64  the tick's deadline on the loop's monotonic clock
    stamp_ns        int64    the deadline in nanoseconds since the Unix epoch (the loop's anchor)
    lateness_s      float64  wake time - deadline of this tick
    compute_s       float64  compute time of the PREVIOUS tick (this one is not over when its row is put)
    has_target      uint8    1 when a target was received (accepted) at this tick
    session         S64      that target's session id (UTF-8, at most 64 bytes, as the stream allows)
    seq             int64    its sequence number (-1 without a target)
    recv_s          float64  its local receive time (monotonic s; kernel stamp for UDP)
    target_mode     uint8    0 absolute, 1 relative
    engaged         uint8    its deadman / clutch flag
    target_p        (3,) f8  its position, target_quat (4,) f8 its orientation, as received
    ref_kind        uint8    shaping kind: 0 none, 1 interpolated, 2 extrapolated, 3 held
    ref_p, ref_quat          the shaped reference (nan before the first target)
    goal_p, goal_quat        the controller's goal (after the clutch; nan without a goal)
    q               (nq,) f8 measured configuration at the start of the tick (the controller's input)
    q_cmd           (nq,) f8 commanded configuration
    v_cmd           (nv,) f8 commanded joint velocity
    ee_p, ee_quat            end-effector pose at q
    err             (6,) f8  task error e = log6(T_ee^-1 T_goal) (v, w), in the ee frame (pose and weighted-pose
                             tasks, unweighted); the position task: p_goal - p_ee in world axes, then 0, 0, 0;
                             zeros without a goal (EE_FRAME_TASKS)
    err_pos_m, err_rot_rad   |p_goal - p_ee| and angle(R_ee^T R_goal)
    iterations      uint16   IK steps taken this tick
    method          uint8    index into teleop.ik.methods.METHODS (in registry order)
    status          uint8    teleop.control.controller.Status
    ctl_mode        uint8    0 track, 1 hold, 2 halt
"""

from __future__ import annotations

import numpy as np

EE_FRAME_TASKS = ("pose", "weighted-pose")  # tasks whose logged err is in the end-effector frame (others: world)

REF_KINDS = ("none", "interpolated", "extrapolated", "held")
CTL_MODES = ("track", "hold", "halt")
TARGET_MODES = ("absolute", "relative")
SESSION_BYTES = 64  # the stream's limit: session ids are logged whole


def row_dtype(nq: int, nv: int) -> np.dtype:
    """The row layout for a robot with nq configuration and nv tangent entries (aligned, fixed size)."""
    return np.dtype([
        ("tick", "<i8"), ("deadline_index", "<i8"), ("deadline_s", "<f8"), ("stamp_ns", "<i8"),
        ("lateness_s", "<f8"), ("compute_s", "<f8"),
        ("has_target", "u1"), ("target_mode", "u1"), ("engaged", "u1"), ("ref_kind", "u1"),
        ("status", "u1"), ("ctl_mode", "u1"), ("method", "u1"), ("_pad", "u1"), ("iterations", "<u2"),
        ("session", f"S{SESSION_BYTES}"), ("seq", "<i8"), ("recv_s", "<f8"),
        ("target_p", "<f8", (3,)), ("target_quat", "<f8", (4,)),
        ("ref_p", "<f8", (3,)), ("ref_quat", "<f8", (4,)),
        ("goal_p", "<f8", (3,)), ("goal_quat", "<f8", (4,)),
        ("q", "<f8", (nq,)), ("q_cmd", "<f8", (nq,)), ("v_cmd", "<f8", (nv,)),
        ("ee_p", "<f8", (3,)), ("ee_quat", "<f8", (4,)),
        ("err", "<f8", (6,)), ("err_pos_m", "<f8"), ("err_rot_rad", "<f8"),
    ], align=True)


def empty_row(nq: int, nv: int) -> np.ndarray:
    """A 0-d row with NaN floats and -1 seq: the neutral state before a field is written."""
    r = np.zeros((), row_dtype(nq, nv))
    for name in r.dtype.names:
        if r.dtype[name].base.kind == "f":
            r[name] = np.nan
    r["seq"] = -1
    r["err"] = 0.0
    return r
