"""The compiled reference shaping (teleop/ik/kernel/shaping.hpp) from Python, for the tests.

``params_of(cfg)`` is the kernel's ShapingParams of a ShapingConfig; ``KernelShaper(cfg)`` runs the C++
``Shaper`` on teleop Targets (session, frame and mode strings mapped to integer ids) and hands back
teleop.control.shaping.Reference values (read-only arrays), so they compare field by field with
``shape()``'s. tests/equivalence/test_kernel_shaping.py holds the two together tick by tick.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from teleop.control.shaping import KINDS, Reference, ShapingConfig
from teleop.errors import InputError
from teleop.ik.kernel import _need

# ShapingConfig fields implemented in Python only: each must be at its default, or params_of refuses the config
# (none today). "filter" is handed over as its index in the kernel's SHAPING_FILTERS.
PYTHON_ONLY: tuple = ()
# the ShapingConfig fields the kernel's ShapingParams holds by name: all the others
FIELDS = tuple(f.name for f in dataclasses.fields(ShapingConfig) if f.name not in PYTHON_ONLY + ("filter",))
MODES = {"absolute": 0, "relative": 1}


def params_of(cfg: ShapingConfig):
    """The kernel's ShapingParams of a ShapingConfig.

    Args:
        cfg: the shaping parameters (seconds, metres, radians, Hz: as declared in teleop.params).

    Returns:
        A ``_kernel.ShapingParams`` holding every field of cfg by name (FIELDS), its filter as an index into
        the kernel's SHAPING_FILTERS. An InputError for a filter the kernel lacks or a PYTHON_ONLY option off its
        default; a TypeError for a field the kernel's ShapingParams lacks (to be added in C++ or to PYTHON_ONLY).
    """
    k = _need()
    filters = tuple(k.SHAPING_FILTERS)
    if cfg.filter not in filters:
        raise InputError(f"the compiled shaping has no filter {cfg.filter!r} (it has {', '.join(filters)})")
    for f in dataclasses.fields(ShapingConfig):
        if f.name in PYTHON_ONLY and getattr(cfg, f.name) != f.default:
            raise InputError(f"the compiled shaping does not implement ShapingConfig.{f.name} "
                             f"(set to {getattr(cfg, f.name)!r}; only its default {f.default!r} is supported)")
    p = k.ShapingParams()
    for name in FIELDS:
        if not hasattr(p, name):
            raise TypeError(f"ShapingConfig.{name} has no counterpart in the kernel's ShapingParams "
                            "(teleop/ik/kernel/shaping.hpp): add it there, or to PYTHON_ONLY")
        setattr(p, name, getattr(cfg, name))
    p.filter = filters.index(cfg.filter)
    return p


def _ro(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


class KernelShaper:
    """The C++ Shaper on teleop Targets: ``shape(target | None, t) -> Reference`` like
    teleop.control.shaping.shape (the state kept inside). ``reset()`` = a fresh ShapingState()."""

    def __init__(self, cfg: ShapingConfig = ShapingConfig()):
        self._k = _need()
        self.cfg = cfg
        self._s = self._k.Shaper(params_of(cfg))
        self._ids: dict = {}    # session / frame string -> id (one table: only equality matters)
        self._names: list = []  # id -> string
        self._modes = dict(MODES)
        self._mode_names = {v: k for k, v in MODES.items()}

    def _id(self, name) -> int:
        i = self._ids.get(name)
        if i is None:
            i = self._ids[name] = len(self._names)
            self._names.append(name)
        return i

    def _mode(self, mode) -> int:
        i = self._modes.get(mode)
        if i is None:
            i = self._modes[mode] = len(self._modes)
            self._mode_names[i] = mode
        return i

    def target(self, tg):
        """The kernel's ShapingTarget of a teleop Target. Arrays that are not 3 / 4 numbers become NaN (the
        kernel then ignores and counts the target, as shape()'s _valid does)."""
        try:
            p = np.array(tg.position_m, dtype=float).reshape(3)
            q = np.array(tg.quat_xyzw, dtype=float).reshape(4)
        except (TypeError, ValueError):
            p, q = np.full(3, np.nan), np.full(4, np.nan)
        try:
            recv = float(tg.receive_time_s)
        except (TypeError, ValueError):
            recv = float("nan")
        return self._k.ShapingTarget(recv, int(tg.seq), self._id(tg.session), self._id(tg.frame),
                                     self._mode(tg.mode), bool(tg.engaged), p.tolist(), q.tolist())

    def shape(self, target, t: float) -> Reference:
        try:
            r = self._s.shape(None if target is None else self.target(target), float(t))
        except ValueError as exc:
            raise InputError(str(exc)) from None
        return self.reference(r)

    def reference(self, r) -> Reference:
        if r.kind == 3:
            return Reference("none", r.t, None, None, r.u, r.age_s, False, None, -1, r.recv_s, None, False, "world")
        return Reference(KINDS[r.kind], r.t, _ro(r.p), _ro(r.q), r.u, r.age_s, r.new_target,
                         self._names[r.session], r.seq, r.recv_s, self._mode_names[r.mode], r.engaged,
                         self._names[r.frame])

    def reset(self) -> None:
        self._s.reset()

    @property
    def ignored(self) -> int:
        return self._s.ignored

    @property
    def accepted(self) -> int:
        return self._s.accepted

    @property
    def kernel(self):
        """The kernel's Shaper itself."""
        return self._s
