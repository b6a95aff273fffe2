"""ReplaySource: the targets of a recorded run, handed out tick by tick.

    log = teleop.record.log.load_log("logs/RUN")    # or a run.mcap
    src = ReplaySource(log)
    for n in range(len(log.tick)):
        target = src.poll()                           # exactly the Target accepted at executed tick n

The n-th poll() returns the target the live source handed the loop at the n-th recorded executed tick
(log.tick[n]; the same objects as ``log.inputs``, rebuilt bit for bit from ``/teleop/input``), or None
when that tick accepted none. After the last recorded tick poll() returns None (``done`` is True).
The source never reads a clock: ``t`` / ``last_poll_s`` are the recorded deadline of the tick being
polled, so a loop driven from it runs in simulated time, as fast as it is called.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from teleop.target import Target


@dataclass
class ReplayCounters:
    """polls = returned + empty + exhausted."""

    polls: int = 0
    returned: int = 0     # polls that handed out a target
    empty: int = 0        # polls of a recorded tick without a target
    exhausted: int = 0    # polls after the last recorded tick

    def as_dict(self) -> dict:
        return asdict(self)


class ReplaySource:
    """Source interface (``poll() -> Target | None``, ``close()``) over a loaded log (teleop.record.log.Log,
    or anything with its tick, deadline_s and inputs), or a path to one (a run folder or a run.mcap, read by
    teleop.record.log.load_log)."""

    def __init__(self, log):
        if not hasattr(log, "inputs"):
            from teleop.record.log import load_log
            log = load_log(log)
        self.log = log
        self._ticks = [int(k) for k in log.tick]
        self._deadlines = [float(t) for t in log.deadline_s]
        self._inputs: dict[int, Target] = log.inputs
        self._n = 0
        self.counters = ReplayCounters()
        self.last_poll_s = math.nan

    def __len__(self) -> int:
        return len(self._ticks)

    @property
    def index(self) -> int:
        """How many recorded ticks were polled so far (the position of the next poll)."""
        return self._n

    @property
    def done(self) -> bool:
        return self._n >= len(self._ticks)

    @property
    def tick(self) -> int | None:
        """The recorded executed-tick index the next poll() is for (None when done)."""
        return None if self.done else self._ticks[self._n]

    @property
    def t(self) -> float:
        """The recorded deadline (s, the live loop's monotonic clock) of the next poll, nan when done."""
        return math.nan if self.done else self._deadlines[self._n]

    def poll(self) -> Target | None:
        c = self.counters
        c.polls += 1
        n = self._n
        if n >= len(self._ticks):
            c.exhausted += 1
            return None
        self._n = n + 1
        self.last_poll_s = self._deadlines[n]
        target = self._inputs.get(self._ticks[n])
        if target is None:
            c.empty += 1
        else:
            c.returned += 1
        return target

    def reset(self) -> None:
        """Back to the first recorded tick."""
        self._n = 0
        self.counters = ReplayCounters()
        self.last_poll_s = math.nan

    def close(self) -> None:
        pass
