"""Poses: parsing and validation of user input, and conversion to pin.SE3.

Quaternions are (x, y, z, w), as in ROS and in the stream format. A quaternion whose norm is within
QUAT_NORM_TOL of 1 is normalised; zero, non-finite or further from unit norm is an InputError.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from teleop.errors import InputError

QUAT_NORM_TOL = 1e-3


def check_quat(quat_xyzw) -> np.ndarray:
    """A unit quaternion (x, y, z, w) from `quat_xyzw`, or an InputError naming the problem."""
    q = np.asarray(quat_xyzw, dtype=float)
    if q.shape != (4,):
        raise InputError(f"quaternion needs 4 entries (x y z w), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InputError(f"quaternion has non-finite entries: {q}")
    n = float(np.linalg.norm(q))
    if n == 0.0:
        raise InputError("quaternion is zero")
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise InputError(f"quaternion is not unit: norm {n:.6g} (tolerance {QUAT_NORM_TOL})")
    return q / n


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (x, y, z, w): two 4-sequences, or numpy arrays (..., 4) broadcast
    over their leading axes (the same arithmetic, element for element)."""
    if getattr(a, "ndim", 1) > 1 or getattr(b, "ndim", 1) > 1:  # batches (the logs' transforms)
        ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
        bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
        return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw,
                         aw * bw - ax * bx - ay * by - az * bz], axis=-1)
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def check_position(p) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.shape != (3,):
        raise InputError(f"position needs 3 entries (x y z), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"position has non-finite entries: {p}")
    return p


def se3_from_pq(position, quat_xyzw) -> pin.SE3:
    """T from a position (m) and a quaternion (x, y, z, w), both validated."""
    p = check_position(position)
    x, y, z, w = check_quat(quat_xyzw)
    return pin.SE3(pin.Quaternion(w, x, y, z).toRotationMatrix(), p)


def pq_from_se3(T: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """(position, quat_xyzw) of T, with w >= 0."""
    c = pin.Quaternion(T.rotation).coeffs()  # Eigen order: x, y, z, w
    c = np.array(c, dtype=float)
    if c[3] < 0:
        c = -c
    return np.array(T.translation, dtype=float), c


def parse_pose(text: str) -> pin.SE3:
    """Parse "x y z qx qy qz qw" (7 numbers) or "x y z" (identity orientation) into an SE3."""
    parts = text.replace(",", " ").split()
    try:
        vals = [float(s) for s in parts]
    except ValueError:
        raise InputError(f"target {text!r}: expected numbers 'x y z [qx qy qz qw]'") from None
    if len(vals) == 3:
        vals += [0.0, 0.0, 0.0, 1.0]
    if len(vals) != 7:
        raise InputError(f"target {text!r}: expected 3 or 7 numbers, got {len(vals)}")
    return se3_from_pq(vals[:3], vals[3:])


def pose_errors(T_world_ee: pin.SE3, T_world_target: pin.SE3) -> tuple[float, float]:
    """(position error in m, rotation error in rad) between two poses; the same measure for every solver:
    |p_target - p_ee| and the angle of R_ee^T R_target."""
    dp = float(np.linalg.norm(T_world_target.translation - T_world_ee.translation))
    dr = float(np.linalg.norm(pin.log3(T_world_ee.rotation.T @ T_world_target.rotation)))
    return dp, dr
