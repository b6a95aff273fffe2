"""The Target every source hands the loop, and the Source protocol (core: the wire codec, the shaping and every
source use it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True, slots=True)
class Target:
    """One validated operator target.

    position_m: (3,) float64, in `frame` (default "world").
    quat_xyzw: (4,) float64, unit norm.
    mode: "absolute" (the pose is the end-effector target) or "relative" (a clutch: the operator's
      motion since engaging is applied to the end-effector pose captured at engage).
    engaged: the deadman / clutch flag; False means the operator let go.
    seq: the sender's sequence number within `session`.
    sender_time_s: the sender's own clock (never used for control, only reported).
    receive_time_s: local monotonic receive time, stamped by the source (the loop's clock).
    """

    session: str
    seq: int
    sender_time_s: float
    receive_time_s: float
    mode: str
    engaged: bool
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    frame: str = "world"


class Source(Protocol):
    def poll(self) -> Target | None: ...

    def close(self) -> None: ...
