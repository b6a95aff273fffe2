"""The compiled reference shaping (teleop/ik/kernel/shaping.hpp) against teleop.control.shaping.shape, in lockstep.

Tick by tick at 1 kHz, on identical inputs, every Reference field (kind, t, position, quaternion, u, age,
new_target, session, seq, receive time, mode, engaged, frame) and the ignored / accepted counts are compared
bit for bit (same float bits; 0.0 and -0.0 differ; NaN matches NaN). Nothing is compared to a tolerance
when numpy's BLAS computes np.linalg.norm as the kernel does (OpenBLAS's ddot with fused multiply-adds,
which test_blas_norm_convention checks): the shaping's only BLAS call is the norm of B - A, whose last bit
feeds u_max. On a BLAS that sums without FMA the lockstep falls back to a tolerance (NORM_FALLBACK_TOL),
and test_blas_norm_convention bounds the norm itself (<= 1e-15 relative) on every machine. (Measured: with
a plain-sum norm in the kernel every stream here still agreed bit for bit; the norm's last bit reaches the
output only through u_max when the distance limit binds, so the fallback tolerance is a safety margin.)

Streams: 60 Hz with jitter, 30 Hz with losses and bursts (several targets in one tick, targets stamped
exactly at tick times), stale and duplicate seq, invalid targets, quaternion sign flips and non-unit
quaternions, session / mode / engaged / frame changes, pauses longer than max_period_s (extrapolation then
held), a single target held, a constant pose; each with filter "none" and "one-euro" (orders 1, 2, 3, 4, 6,
8; lead 0, 0.5, 1; lead2 0, 0.5, 0.78, 1; beta 0 and > 0). reset() mid-stream, a copied Shaper, a config
changed mid-stream (filter_order: the filter restarts), the validation messages, the helpers the
bit-identity rests on (libm's pow for x ** 2, the BLAS norm, _relative on many pairs), and the scripted
scenarios hand_90hz, phone_30hz, vr_60hz through their own [shaping] configs. Values and counts only,
never timing.
"""

from __future__ import annotations

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest

from teleop.ik import kernel as K

pytestmark = [pytest.mark.skipif(not K.available(), reason=f"the kernel is not built: {K.UNAVAILABLE}"),
              pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")]  # a 1e200 quaternion

from teleop.control.shaping import ShapingConfig, ShapingState, shape  # noqa: E402
from teleop.errors import InputError  # noqa: E402
from teleop.pose import quat_mul  # noqa: E402
from teleop.target import Target  # noqa: E402

DT = 0.001
NORM_FALLBACK_TOL = 1e-12  # only on a BLAS whose ddot does not use FMA (see the module docstring)


def _k():
    from teleop.ik.kernel import _kernel
    return _kernel


def _fma_norm(v) -> float:
    """sqrt(fma(x2, x2, fma(x1, x1, x0 * x0))), each fused step rounded once (exact rationals): OpenBLAS's
    ddot on FMA hardware, and the kernel's norm."""
    v = [float(x) for x in v]
    s = v[0] * v[0]
    for x in v[1:]:
        s = float(Fraction(x) * Fraction(x) + Fraction(s))
    return math.sqrt(s)


def _blas_is_fma() -> bool:
    """Whether numpy's np.linalg.norm of a 3-vector is the FMA-accumulated one here (bit for bit)."""
    rng = np.random.default_rng(7)
    for _ in range(2000):
        v = rng.standard_normal(3) * 10.0 ** rng.uniform(-6, 1)
        if float(np.linalg.norm(v)) != _fma_norm(v):
            return False
    return True


BLAS_FMA = _blas_is_fma()


# ---------------------------------------------------------------- comparison
def _same(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        a, b = float(a), float(b)
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        if BLAS_FMA:
            return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
        return abs(a - b) <= NORM_FALLBACK_TOL * (1.0 + abs(a))
    return a == b


def _same_array(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        return False
    if BLAS_FMA:
        return a.tobytes() == b.tobytes()
    return bool(np.allclose(a, b, rtol=NORM_FALLBACK_TOL, atol=NORM_FALLBACK_TOL))


FIELDS = ("kind", "t_s", "u", "age_s", "new_target", "session", "seq", "receive_time_s", "mode", "engaged",
          "frame")


def assert_same(rp, rk, where=""):
    for f in FIELDS:
        a, b = getattr(rp, f), getattr(rk, f)
        assert _same(a, b), f"{where}: {f} python {a!r} kernel {b!r}"
    for f in ("position_m", "quat_xyzw"):
        a, b = getattr(rp, f), getattr(rk, f)
        assert _same_array(a, b), f"{where}: {f} python {a!r} kernel {b!r}"
    if rk.position_m is not None:
        assert not rk.position_m.flags.writeable and not rk.quat_xyzw.flags.writeable


class Lockstep:
    """Python's shape() and the kernel's Shaper side by side; step() compares every field and the counts."""

    def __init__(self, cfg: ShapingConfig):
        from teleop.control.shaping_kernel import KernelShaper
        self.cfg = cfg
        self.state = ShapingState()
        self.ks = KernelShaper(cfg)
        self.calls = 0
        self.kinds = {}
        self.new = 0

    def step(self, target, t):
        self.state, rp = shape(self.state, target, t, self.cfg)
        rk = self.ks.shape(target, t)
        assert_same(rp, rk, f"call {self.calls} t={t!r}")
        assert self.ks.ignored == self.state.ignored, f"call {self.calls}: ignored"
        assert self.ks.accepted == (0 if self.state.segment is None else self.state.segment.accepted)
        self.calls += 1
        self.kinds[rp.kind] = self.kinds.get(rp.kind, 0) + 1
        self.new += rp.new_target
        return rp

    def reset(self):
        self.state = ShapingState()
        self.ks.reset()

    def run(self, events, n_ticks, t0=0.0):
        """events: {tick index: [target, ...]} (each handed in at that tick, in order, at the same t; none:
        a call without a target)."""
        for i in range(n_ticks):
            t = t0 + i * DT
            tgs = events.get(i)
            if not tgs:
                self.step(None, t)
            else:
                for tg in tgs:
                    self.step(tg, t)
        return self


# ---------------------------------------------------------------- streams
def _quat(rv):
    rv = np.asarray(rv, float)
    a = float(np.linalg.norm(rv))
    if a == 0.0:
        return np.array([0.0, 0.0, 0.0, 1.0])
    s = math.sin(0.5 * a) / a
    return np.array([rv[0] * s, rv[1] * s, rv[2] * s, math.cos(0.5 * a)])


def _pose(t, rng=None, noise_m=0.0, noise_rad=0.0):
    p = np.array([0.4 + 0.1 * math.cos(2 * math.pi * t / 3.0), 0.1 * math.sin(2 * math.pi * t / 3.0),
                  0.5 + 0.03 * math.sin(2 * math.pi * t / 1.7)])
    rv = np.array([0.3 * math.sin(2 * math.pi * t / 2.5), 0.2 * math.cos(2 * math.pi * t / 4.0), 0.8 * t % 6.0])
    if rng is not None:
        p = p + rng.normal(0.0, noise_m, 3)
        rv = rv + rng.normal(0.0, noise_rad, 3)
    return p, _quat(rv)


def _target(seq, recv, p, q, session="s0", mode="absolute", engaged=True, frame="world"):
    return Target(session=session, seq=seq, sender_time_s=recv, receive_time_s=recv, mode=mode, engaged=engaged,
                  position_m=np.asarray(p), quat_xyzw=np.asarray(q), frame=frame)


def _tick_of(recv):
    """The first 1 kHz tick at or after recv (exact tick times stay on their tick)."""
    i = math.ceil(recv / DT - 1e-9)
    while i * DT < recv:
        i += 1
    return i


def _add(events, tg, tick=None):
    events.setdefault(_tick_of(tg.receive_time_s) if tick is None else tick, []).append(tg)


def stream_60hz_jitter(seed=0, seconds=3.0):
    rng = np.random.default_rng(seed)
    ev = {}
    for k in range(int(seconds * 60)):
        recv = 0.01 + k / 60.0 + rng.uniform(-0.003, 0.003)
        p, q = _pose(recv, rng, 0.001, 0.005)
        _add(ev, _target(k, recv, p, q))
    return ev, int(seconds / DT) + 100


def stream_30hz_loss_bursts(seed=1, seconds=3.0):
    """30 Hz, 10 % lost, bursts (several targets delivered in one tick, all stamped at that tick's time),
    and every fifth target stamped exactly at a tick time."""
    rng = np.random.default_rng(seed)
    ev = {}
    k, burst_until, held = 0, -1.0, []
    while k < int(seconds * 30):
        sent = 0.02 + k / 30.0 + rng.uniform(-0.003, 0.003)
        if k % 5 == 0:
            sent = round(sent / DT) * DT  # on a tick
        p, q = _pose(sent, rng, 0.001, 0.005)
        if rng.random() < 0.1:
            k += 1
            continue
        if burst_until < 0 and rng.random() < 0.1:
            burst_until = sent + 0.1
        if burst_until >= 0:
            held.append((k, p, q))
            if sent >= burst_until:
                tick = _tick_of(sent)
                for kk, pp, qq in held:
                    _add(ev, _target(kk, tick * DT, pp, qq), tick)
                held, burst_until = [], -1.0
        else:
            _add(ev, _target(k, sent, p, q))
        k += 1
    return ev, int(seconds / DT) + 300


def stream_stale_invalid(seed=2):
    """Stale and duplicate seq, NaN / inf entries, zero and tiny quaternions, non-finite receive times,
    wrong shapes, non-unit quaternions (normalised) and unit ones to within 1e-12 (passed through)."""
    rng = np.random.default_rng(seed)
    ev = {}
    seq = 0
    for k in range(120):
        recv = 0.005 + k / 40.0 + rng.uniform(-0.002, 0.002)
        p, q = _pose(recv, rng, 0.0005, 0.002)
        kind = k % 12
        if kind == 3:
            q = q * 1.05  # normalised by _unit
        elif kind == 4:
            q = q * (1.0 + 4e-13)  # passed through
        _add(ev, _target(seq, recv, p, q))
        t_next = recv + 0.004
        if kind == 1:
            _add(ev, _target(seq, t_next, p + 0.01, q))  # duplicate seq
        elif kind == 2:
            _add(ev, _target(seq - 3, t_next, p + 0.01, q))  # stale
        elif kind == 5:
            _add(ev, _target(seq + 1, t_next, [math.nan, 0.0, 0.0], q))
        elif kind == 6:
            _add(ev, _target(seq + 1, t_next, p, [0.0, 0.0, 0.0, 0.0]))
        elif kind == 7:
            _add(ev, _target(seq + 1, t_next, p, [0.1, 0.1, 0.1, 0.1]))  # norm 0.2
        elif kind == 8:
            tg = _target(seq + 1, t_next, p, q)
            _add(ev, dataclasses.replace(tg, receive_time_s=math.inf), _tick_of(t_next))
            _add(ev, dataclasses.replace(tg, receive_time_s=math.nan), _tick_of(t_next) + 1)
        elif kind == 9:
            _add(ev, _target(seq + 1, t_next, [0.1, 0.2], q))  # wrong shape
            _add(ev, _target(seq + 1, t_next, p, [0.0, math.inf, 0.0, 1.0]))
        elif kind == 10:
            _add(ev, _target(seq + 1, t_next, p, [1e200, 0.0, 0.0, 1e200]))  # the norm overflows
        seq += 2
    return ev, 3200


def stream_switches(seed=3):
    """Quaternion sign flips, session changes (seq restarting), mode changes absolute <-> relative, engaged
    toggles, frame changes, pauses longer than max_period_s (extrapolation, then held), repeated poses."""
    rng = np.random.default_rng(seed)
    ev = {}
    recv, seq, session, mode, engaged, frame = 0.003, 0, "a", "absolute", True, "world"
    for k in range(160):
        recv += 1.0 / 60.0 + rng.uniform(-0.003, 0.003)
        if k % 37 == 36:
            recv += 0.35  # a pause
        if k % 29 == 28:
            session, seq = ("b" if session == "a" else "a"), 0
        if k % 23 == 22:
            mode = "relative" if mode == "absolute" else "absolute"
        if k % 11 == 10:
            engaged = not engaged
        if k % 41 == 40:
            frame = "table" if frame == "world" else "world"
        p, q = _pose(recv, rng, 0.001, 0.003)
        if k % 7 == 3:
            q = -q
        if 100 <= k < 110:
            p, q = np.array([0.4, 0.0, 0.5]), np.array([0.0, 0.0, 0.0, 1.0])  # constant: still, filter exact
        _add(ev, _target(seq, recv, p, q, session, mode, engaged, frame))
        seq += 1
    return ev, _tick_of(recv) + 600


def stream_single_held():
    p, q = _pose(0.0)
    ev = {}
    _add(ev, _target(5, 0.0125, p, q))
    return ev, 1500


def stream_pause_held(seed=4):
    """A 60 Hz stream that stops: extrapolation for up to max_extrapolation_s, then held for 1 s; then it
    resumes (the pause is not fed into the period estimate)."""
    rng = np.random.default_rng(seed)
    ev = {}
    for k in range(40):
        recv = k / 60.0 + rng.uniform(-0.002, 0.002)
        if k >= 20:
            recv += 1.0
        p, q = _pose(2.0 * recv, rng, 0.0, 0.0)
        _add(ev, _target(k, recv, p, q))
    return ev, 2200


STREAMS = {"60hz_jitter": stream_60hz_jitter, "30hz_loss_bursts": stream_30hz_loss_bursts,
           "stale_invalid": stream_stale_invalid, "switches": stream_switches, "single_held": stream_single_held,
           "pause_held": stream_pause_held}

CONFIGS = {
    "none": ShapingConfig(),
    "euro1": ShapingConfig(filter="one-euro"),
    "euro1_beta0": ShapingConfig(filter="one-euro", beta=0.0, beta_rot=0.0),
    "euro2_lead05": ShapingConfig(filter="one-euro", filter_order=2, filter_lead=0.5, min_cutoff_hz=3.0),
    "euro4_lead1": ShapingConfig(filter="one-euro", filter_order=4, filter_lead=1.0, beta=0.0, beta_rot=0.0,
                                 min_cutoff_hz=2.2, min_cutoff_rot_hz=2.5),
    "euro4_lead1_beta": ShapingConfig(filter="one-euro", filter_order=4, filter_lead=1.0, beta=5.0, beta_rot=1.0),
    "euro6_lead1_lead2": ShapingConfig(filter="one-euro", filter_order=6, filter_lead=1.0, filter_lead2=0.78,
                                       min_cutoff_hz=1.6, min_cutoff_rot_hz=1.6, beta=0.0, beta_rot=0.0),
    "euro2_lead2_1_beta": ShapingConfig(filter="one-euro", filter_order=2, filter_lead=0.5, filter_lead2=1.0),
    "euro3_lead2_only": ShapingConfig(filter="one-euro", filter_order=3, filter_lead2=0.5, beta=3.0),
    "euro1_lead2_ignored": ShapingConfig(filter="one-euro", filter_lead=1.0, filter_lead2=0.7),
    "euro8_lead2": ShapingConfig(filter="one-euro", filter_order=8, filter_lead=1.0, filter_lead2=0.75,
                                 min_cutoff_hz=6.0, min_cutoff_rot_hz=6.0, beta=1.0, beta_rot=0.5),
    "euro2_lead0_tight": ShapingConfig(filter="one-euro", filter_order=2, max_extrapolation_m=0.005,
                                       max_extrapolation_rad=0.01, period_smoothing=0.5, max_period_s=0.05,
                                       min_period_s=0.01, default_period_s=0.02),
}


@pytest.mark.parametrize("stream", sorted(STREAMS))
@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_lockstep(stream, config):
    ev, n = STREAMS[stream]()
    ls = Lockstep(CONFIGS[config]).run(ev, n)
    assert ls.new > 0
    if stream in ("stale_invalid",):
        assert ls.state.ignored >= 60
    if stream == "single_held":
        assert ls.kinds.get("held", 0) == n - _tick_of(0.0125) and ls.kinds["none"] == _tick_of(0.0125)
    if stream in ("pause_held", "switches"):
        assert ls.kinds.get("extrapolated", 0) > 0 and ls.kinds.get("held", 0) > 100


def test_streams_cover_the_cases():
    """The streams reach what they are for (checked once, on the Python side of the lockstep)."""
    ls = Lockstep(CONFIGS["none"]).run(*stream_30hz_loss_bursts())
    ev, _ = stream_30hz_loss_bursts()
    assert max(len(v) for v in ev.values()) >= 3  # bursts: several targets in one tick
    assert sum(1 for i, v in ev.items() for tg in v if tg.receive_time_s == i * DT) > 20  # stamped on a tick
    assert ls.state.ignored == 0
    ls = Lockstep(CONFIGS["none"]).run(*stream_stale_invalid())
    assert ls.state.ignored == 10 * 10  # per round of 12: kinds 1, 2, 5, 6, 7, 10 once, kinds 8 and 9 twice
    ls = Lockstep(CONFIGS["none"]).run(*stream_switches())
    assert set(ls.kinds) == {"none", "interpolated", "extrapolated", "held"}


def test_reset_mid_stream():
    ev, n = stream_60hz_jitter(seed=5)
    for name in ("none", "euro4_lead1_beta"):
        ls = Lockstep(CONFIGS[name])
        for i in range(n):
            if i in (700, 1900):
                ls.reset()  # = a fresh ShapingState() on both sides
            for tg in ev.get(i) or [None]:
                ls.step(tg, i * DT)


def test_copy_is_a_state():
    """A copied Shaper is an independent state: stepping the copy from there equals stepping the original,
    as an old ShapingState can be stepped again."""
    from teleop.control.shaping_kernel import KernelShaper
    cfg = CONFIGS["euro2_lead05"]
    ev, n = stream_60hz_jitter(seed=6, seconds=1.0)
    ks = KernelShaper(cfg)
    state = ShapingState()
    for i in range(500):
        for tg in ev.get(i) or [None]:
            state, _ = shape(state, tg, i * DT, cfg)
            ks.shape(tg, i * DT)
    copy = ks.kernel.copy()
    saved = state
    for i in range(500, n):
        for tg in ev.get(i) or [None]:
            state, rp = shape(state, tg, i * DT, cfg)
            assert_same(rp, ks.shape(tg, i * DT), f"tick {i}")
    ks._s = copy  # the copy picks up at tick 500
    state = saved
    for i in range(500, n):
        for tg in ev.get(i) or [None]:
            state, rp = shape(state, tg, i * DT, cfg)
            assert_same(rp, ks.shape(tg, i * DT), f"copy, tick {i}")


def test_config_changed_mid_stream():
    """Python takes the config at every call: a new filter_order restarts the filter at its input, other
    parameters apply from that call on; set_params does the same in the kernel."""
    from teleop.control.shaping_kernel import params_of
    ev, n = stream_60hz_jitter(seed=8)
    plan = {0: CONFIGS["euro1"], 800: CONFIGS["euro4_lead1_beta"], 1500: CONFIGS["none"],
            2000: CONFIGS["euro2_lead05"], 2300: CONFIGS["euro6_lead1_lead2"], 2500: CONFIGS["euro4_lead1"],
            2700: CONFIGS["euro3_lead2_only"]}
    ls = Lockstep(plan[0])
    for i in range(n):
        if i in plan and i:
            ls.cfg = plan[i]
            ls.ks.kernel.set_params(params_of(plan[i]))
        for tg in ev.get(i) or [None]:
            rp = ls.step(tg, i * DT)
        if i == 800:  # the restarted filter hands out its input: the shaped pose
            from teleop.control.shaping import _pose, _u
            seg = ls.state.segment
            p, _ = _pose(seg, _u(seg, i * DT)[0])
            assert np.array_equal(rp.position_m, p)


def test_same_time_twice_and_before_any_target():
    """Calls at the same t (the filter's dt = 0 hands out its previous output) and calls before any target."""
    cfg = CONFIGS["euro2_lead05"]
    ls = Lockstep(cfg)
    for i in range(5):
        ls.step(None, i * DT)
    p, q = _pose(0.0)
    ls.step(_target(0, 0.004, p, q), 0.005)
    ls.step(None, 0.005)
    p, q = _pose(0.02)
    ls.step(_target(1, 0.02, p, q), 0.02)
    for i in range(20, 60):
        ls.step(None, i * DT)
        ls.step(None, i * DT)
    assert ls.kinds["none"] == 5


def test_non_finite_t():
    ls = Lockstep(ShapingConfig())
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(InputError) as ep:
            shape(ShapingState(), None, bad)
        with pytest.raises(InputError) as ek:
            ls.ks.shape(None, bad)
        assert str(ep.value) == str(ek.value)


# ---------------------------------------------------------------- parameters
BAD = [("max_extrapolation_s", -1.0), ("max_extrapolation_m", math.nan), ("max_extrapolation_rad", math.inf),
       ("min_period_s", 0.0), ("min_period_s", 0.3), ("max_period_s", math.inf), ("default_period_s", 0.5),
       ("default_period_s", 1e-5), ("period_smoothing", 0.0), ("period_smoothing", 1.5),
       ("period_smoothing", math.nan), ("min_cutoff_hz", 0.0), ("min_cutoff_rot_hz", -2.0),
       ("d_cutoff_hz", math.inf), ("filter_order", 0), ("filter_order", 9), ("filter_lead", 1.25),
       ("filter_lead", math.nan), ("filter_lead2", -0.1), ("filter_lead2", math.inf),
       ("filter_lead2", 1.0000001), ("beta", -0.5), ("beta_rot", math.nan), ("max_extrapolation_s", 1e-7),
       ("default_period_s", 123456789.25)]


@pytest.mark.parametrize("name,value", BAD)
def test_params_validation(name, value):
    k = _k()
    try:
        ShapingConfig(**{name: value})
        python = None
    except InputError as exc:
        python = str(exc)
    p = k.ShapingParams()
    setattr(p, name, value)
    if python is None:  # a valid value (e.g. a tiny extrapolation time): the kernel takes it too
        k.Shaper(p)
        return
    with pytest.raises(ValueError) as ek:
        k.Shaper(p)
    assert str(ek.value) == python
    s = k.Shaper(k.ShapingParams())
    with pytest.raises(ValueError):
        s.set_params(p)


def test_params_filter_and_unknown_options():
    from teleop.control.shaping_kernel import FIELDS, params_of
    k = _k()
    p = k.ShapingParams()
    p.filter = 2
    with pytest.raises(ValueError, match="ShapingConfig.filter must be one of none, one-euro, got 2"):
        k.Shaper(p)
    # every ShapingConfig field is known to params_of, and each maps over
    fields = {f.name for f in dataclasses.fields(ShapingConfig)}
    assert fields == set(FIELDS) | {"filter"}, f"ShapingConfig fields the kernel lacks: {fields - set(FIELDS)}"
    cfg = CONFIGS["euro4_lead1_beta"]
    kp = params_of(cfg)
    for name in FIELDS:
        assert getattr(kp, name) == getattr(cfg, name)
    assert kp.filter == 1 and params_of(ShapingConfig()).filter == 0
    # a filter name the kernel does not know is a clear error (a ShapingConfig cannot hold one, so fake it)
    bad = ShapingConfig()
    object.__setattr__(bad, "filter", "kalman")
    with pytest.raises(InputError, match="no filter 'kalman'"):
        params_of(bad)


def test_defaults_match():
    k = _k()
    p, cfg = k.ShapingParams(), ShapingConfig()
    from teleop.control.shaping_kernel import FIELDS
    for name in FIELDS:
        assert getattr(p, name) == getattr(cfg, name), name
    assert p.filter == 0


# ---------------------------------------------------------------- the arithmetic the bit-identity rests on
def test_blas_norm_convention():
    """The kernel's norm is the FMA-accumulated one bit for bit; np.linalg.norm equals it to 1e-15 relative
    everywhere, and bit for bit where numpy's BLAS accumulates with FMA (BLAS_FMA: then the lockstep is
    compared bit for bit)."""
    k = _k()
    rng = np.random.default_rng(11)
    worst, differ = 0.0, 0
    for _ in range(5000):
        for v in (rng.standard_normal(3) * 10.0 ** rng.uniform(-8, 2), rng.standard_normal(4)):
            b = k.shaping_norm3(v.tolist()) if v.size == 3 else k.shaping_norm4(v.tolist())
            assert b == _fma_norm(v)
            a = float(np.linalg.norm(v))
            differ += a != b
            worst = max(worst, abs(a - b) / a)
    assert worst <= 1e-15
    assert (differ == 0) == BLAS_FMA


def test_pow2_is_libm_pow():
    """_relative's x ** 2 is libm's pow (not x * x: they differ in about 1 in 1000 values)."""
    k = _k()
    rng = np.random.default_rng(12)
    xs = rng.standard_normal(20000) * 10.0 ** rng.uniform(-8, 1, 20000)
    assert all(k.shaping_pow2(float(x)) == float(x ** 2) for x in xs)
    assert sum(float(x ** 2) != float(x * x) for x in xs) > 0  # the distinction matters


def test_repr_matches_python():
    k = _k()
    for v in (0.0, -0.0, 1.0, 0.1, 1e-4, 1e-5, 2.5e-300, 1e15, 1e16, 123456789.25, 1 / 3, -7.0, 5e-324,
              1.7976931348623157e308, math.nan, math.inf, -math.inf, 0.011111111111111112):
        assert k.shaping_repr(v) == repr(v)


# ---------------------------------------------------------------- the scripted scenarios
@pytest.mark.parametrize("name", ["hand_90hz", "phone_30hz", "vr_60hz"])
def test_scenario_lockstep(name):
    """A scenario's scripted source (built as Run.build builds it, on a simulated clock t = k dt) through its
    own [shaping] config, 6000 ticks."""
    from teleop.bench.filters import scenario_config
    from teleop.runner import Run
    cfg = scenario_config(name)
    now = [0.0]
    run = Run.build(cfg, clock=lambda: now[0])
    dt = 1.0 / cfg.loop.rate_hz
    ls = Lockstep(cfg.shaping.to_shaping_config())
    assert ls.cfg.filter == "one-euro"
    for i in range(6000):
        now[0] = t = i * dt
        ls.step(run.source.poll(), t)
    assert ls.new > 100 and ls.kinds.get("interpolated", 0) > 3000


def test_relative_bit_for_bit():
    """_relative on many random pairs, bit for bit: the lockstep streams have a few hundred segments, too
    few to meet the 1 in 2000 where x ** 2 (libm pow) and x * x give another angle; this meets some."""
    from teleop.control.shaping import _relative
    k = _k()
    rng = np.random.default_rng(13)
    pow_matters = 0
    for i in range(40000):
        q0 = rng.standard_normal(4)
        q0 /= np.linalg.norm(q0)
        q1 = q0 + rng.standard_normal(4) * 10.0 ** rng.uniform(-6, 0)
        q1 /= np.linalg.norm(q1)
        if i % 3 == 0:
            q1 = -q1
        qp, ap, anp = _relative(q0, q1)
        qk, ak, ank = k.shaping_relative(q0.tolist(), q1.tolist())
        assert np.asarray(qk).tobytes() == qp.tobytes() and np.asarray(ak).tobytes() == ap.tobytes(), i
        assert _same(float(anp), ank), i
        conj = np.array([-q0[0], -q0[1], -q0[2], q0[3]])
        rel = quat_mul(conj, q1)
        pow_matters += (rel[0] ** 2 + rel[1] ** 2 + rel[2] ** 2) != (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2])
    assert pow_matters > 0
