"""The pieces of the Rerun sink that are not the sink: URDF joints as transforms (from Rerun's URDF parse), entity
names, cached Arrow name columns, the status labels. teleop.compare's Rerun output (placo's ghost arm) uses them too."""

from __future__ import annotations

import math
import re

import numpy as np
import pyarrow as pa

from teleop.pose import quat_mul


def status_labels() -> dict[int, str]:
    try:
        from teleop.control.controller import Status
        return {int(s): s.label for s in Status}
    except Exception:  # the sink still records when the controller module cannot be imported
        return {}


def entity_name(name: str) -> str:
    """A URDF name as one entity-path part (letters, digits, _ - . kept; anything else -> _)."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name) or "_"


def rpy_quat(rpy) -> np.ndarray:
    """URDF rpy (R = Rz(yaw) Ry(pitch) Rx(roll)) as a quaternion (x, y, z, w)."""
    r, p, y = (0.5 * float(v) for v in rpy)
    qx = np.array([math.sin(r), 0.0, 0.0, math.cos(r)])
    qy = np.array([0.0, math.sin(p), 0.0, math.cos(p)])
    qz = np.array([0.0, 0.0, math.sin(y), math.cos(y)])
    return quat_mul(quat_mul(qz, qy), qx)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q (x, y, z, w)."""
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


_REPEATS: dict[tuple[str, ...], pa.Array] = {}


def repeat_utf8(pattern: tuple[str, ...], n: int) -> pa.Array:
    """utf8 Arrow array of `pattern` repeated to length n (n a multiple of its length): a slice of a
    cached array, so frame names cost nothing per row."""
    arr = _REPEATS.get(pattern)
    if arr is None or len(arr) < n:
        grown = 2 * len(arr) // len(pattern) if arr is not None else 0
        reps = max(-(-n // len(pattern)), 2048 // len(pattern) + 1, grown)
        arr = _REPEATS[pattern] = pa.array(list(pattern) * reps, pa.utf8())
    return arr.slice(0, n)


class UrdfJoint:
    """One URDF joint (from Rerun's parse): origin, axis, and its transform at given joint values."""

    def __init__(self, j):
        self.name, self.kind = j.name, j.joint_type
        self.parent, self.child = j.parent_link, j.child_link
        self.xyz = np.asarray(j.origin_xyz, float)
        self.q_origin = rpy_quat(j.origin_rpy)
        axis = np.asarray(j.axis, float)
        n = np.linalg.norm(axis)
        self.axis = axis / n if n > 0 else np.array([1.0, 0.0, 0.0])
        self.lower, self.upper = float(j.limit_lower), float(j.limit_upper)

    def locked_value(self) -> float:
        """Where teleop.robot.Robot locks a joint it freezes: 0 clipped into the limits (if any)."""
        if self.kind != "continuous" and self.upper > self.lower:
            return min(max(0.0, self.lower), self.upper)
        return 0.0

    def transforms(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(translation (n, 3), quaternion xyzw (n, 4)) of the child link in the parent link."""
        values = np.asarray(values, float)
        n = len(values)
        if self.kind == "prismatic":
            t = self.xyz + np.outer(values, rotate(self.q_origin, self.axis))
            return t, np.broadcast_to(self.q_origin, (n, 4))
        if self.kind not in ("revolute", "continuous"):
            return np.broadcast_to(self.xyz, (n, 3)), np.broadcast_to(self.q_origin, (n, 4))
        half = 0.5 * values
        qa = np.empty((n, 4))
        qa[:, :3] = np.outer(np.sin(half), self.axis)
        qa[:, 3] = np.cos(half)
        return np.broadcast_to(self.xyz, (n, 3)), quat_mul(self.q_origin, qa)
