"""Fill one preallocated record row per tick (teleop.schema) from what the tick produced.

The row and per-field views are made once; fill() only stores into them (no new arrays for the row).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from teleop.control.controller import HALT, HOLD
from teleop.ik.methods import METHODS
from teleop.schema import REF_KINDS, SESSION_BYTES, empty_row

_REF = {k: i for i, k in enumerate(REF_KINDS)}
_METHOD = {m: i for i, m in enumerate(METHODS)}


class RowFiller:
    """Owns the row; `fill(...)` writes this tick into it and returns it (a 0-d structured array)."""

    def __init__(self, nq: int, nv: int, method: str, t0_monotonic_s: float, t0_unix_ns: int):
        self.row = empty_row(nq, nv)
        self.f = {name: self.row[name] for name in self.row.dtype.names}  # 0-d / n-d views
        self.f["method"][...] = _METHOD[method]
        self.t0_mono, self.t0_ns = t0_monotonic_s, t0_unix_ns
        self._quat = np.empty(4)
        self._poses = np.empty(14)

    def fill(self, tick: int, deadline_index: int, deadline_s: float, lateness_s: float, compute_s: float,
             target, ref, st, q, q_cmd, status) -> np.ndarray:
        f = self.f
        f["tick"][...] = tick
        f["deadline_index"][...] = deadline_index
        f["deadline_s"][...] = deadline_s
        f["stamp_ns"][...] = self.t0_ns + int(round((deadline_s - self.t0_mono) * 1e9))
        f["lateness_s"][...] = lateness_s
        f["compute_s"][...] = compute_s
        if target is not None:
            f["has_target"][...] = 1
            f["session"][...] = target.session.encode()[:SESSION_BYTES]
            f["seq"][...] = target.seq
            f["recv_s"][...] = target.receive_time_s
            f["target_mode"][...] = 1 if target.mode == "relative" else 0
            f["engaged"][...] = target.engaged
            f["target_p"][...] = target.position_m
            f["target_quat"][...] = target.quat_xyzw
        else:
            f["has_target"][...] = 0
        f["ref_kind"][...] = _REF[ref.kind]
        if ref.position_m is not None:
            f["ref_p"][...] = ref.position_m
            f["ref_quat"][...] = ref.quat_xyzw
        poses = getattr(st, "write_poses", None)
        if poses is not None:  # the kernel's state (teleop.control.controller.KernelState): one call
            if poses(self._poses):
                f["goal_p"][...] = self._poses[0:3]
                f["goal_quat"][...] = self._poses[3:7]
            f["ee_p"][...] = self._poses[7:10]
            f["ee_quat"][...] = self._poses[10:14]
        else:
            goal, T_ee = st.goal, st.T_ee
            if goal is not None:
                f["goal_p"][...] = goal.translation
                f["goal_quat"][...] = pin.Quaternion(goal.rotation).coeffs()
            f["ee_p"][...] = T_ee.translation
            f["ee_quat"][...] = pin.Quaternion(T_ee.rotation).coeffs()
        f["q"][...] = q
        f["q_cmd"][...] = q_cmd
        f["v_cmd"][...] = st.v
        f["err"][...] = st.err
        f["err_pos_m"][...] = st.err_pos_m
        f["err_rot_rad"][...] = st.err_rot_rad
        f["iterations"][...] = st.iterations
        f["status"][...] = int(status)
        f["ctl_mode"][...] = 2 if st.mode == HALT else 1 if st.mode == HOLD else 0
        return self.row
