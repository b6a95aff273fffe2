"""Property-based fuzzing of the datagram parser (hypothesis): arbitrary bytes and mutations of valid
packets are either a valid Target or a StreamReject with a known reason — never another exception."""

import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleop.stream import REJECT_REASONS, StreamReject, decode_datagram, encode_target

VALID = json.loads(encode_target("fuzz", 7, 1.5, [0.3, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]))
SETTINGS = settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check(data: bytes):
    try:
        t = decode_datagram(data, 0.0)
    except StreamReject as rej:
        assert rej.reason in REJECT_REASONS
        return None
    assert np.all(np.isfinite(t.position_m)) and np.all(np.isfinite(t.quat_xyzw))
    assert math.isclose(float(np.linalg.norm(t.quat_xyzw)), 1.0, abs_tol=1e-9)
    assert t.mode in ("absolute", "relative") and isinstance(t.engaged, bool)
    return t


@SETTINGS
@given(st.binary(max_size=2048))
def test_arbitrary_bytes(data):
    _check(data)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20)


@SETTINGS
@given(st.sampled_from(sorted(VALID)), json_values)
def test_one_field_replaced(key, value):
    d = dict(VALID)
    d[key] = value
    _check(json.dumps(d).encode())


@SETTINGS
@given(st.sampled_from(sorted(VALID)))
def test_one_field_missing(key):
    d = dict(VALID)
    del d[key]
    try:
        decode_datagram(json.dumps(d).encode(), 0.0)
        assert False, "a missing field was accepted"
    except StreamReject as rej:
        assert rej.reason == "malformed"


@SETTINGS
@given(st.data())
def test_byte_mutations_of_a_valid_packet(data):
    raw = bytearray(encode_target("fuzz", 7, 1.5, [0.3, 0.0, 0.5], [0.0, 0.0, 0.0, 1.0]))
    for _ in range(data.draw(st.integers(1, 8))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        i = data.draw(st.integers(0, max(len(raw) - 1, 0)))
        if op == "flip" and raw:
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "insert":
            raw.insert(i, data.draw(st.integers(0, 255)))
        elif op == "delete" and raw:
            del raw[i]
        elif op == "truncate":
            del raw[i:]
    _check(bytes(raw))


@SETTINGS
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=4, max_size=4))
def test_quaternion_rule(qv):
    d = dict(VALID, q=qv)
    n = math.sqrt(sum(x * x for x in qv))
    t = _check(json.dumps(d).encode())
    if t is not None:
        assert abs(n - 1.0) <= 1e-3
    elif math.isfinite(n) and abs(n - 1.0) <= 1e-3 * 0.999:
        assert False, f"a near-unit quaternion {qv} was rejected"


_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_coordinate = st.one_of(_finite, st.floats(-12.0, 12.0), st.sampled_from([10.0, -10.0, 1e4, 5e-324, 1e160]))


@SETTINGS
@given(st.lists(st.tuples(st.sampled_from(["absolute", "relative"]), st.booleans(), st.sampled_from(["a", "b"]),
                          st.lists(_coordinate, min_size=3, max_size=3)), min_size=1, max_size=30))
def test_position_bound_on_any_finite_stream(stream):
    """Any finite positions, modes, engage flags and two alternating sessions through the one admission path:
    nothing but StreamReject is raised, the counts add up, and what is accepted is within the bound (absolute:
    |p| <= 10 m; relative: |p| <= 1000 x that, and within 10 m of the stretch's engage position)."""
    from teleop.stream import SessionGate, StreamCounters, admit_payload

    gate, c = SessionGate(), StreamCounters()
    engage = {}  # session -> the engage position of its current engaged relative stretch
    for seq, (mode, engaged, sid, p) in enumerate(stream):
        data = encode_target(sid, seq, 0.0, p, [0.0, 0.0, 0.0, 1.0], mode=mode, engaged=engaged)
        c.read += 1
        before = gate.session
        t = admit_payload(data, 0.0, gate, c, None)
        r = math.hypot(*p)
        if t is None:
            continue
        if sid != before:
            engage.pop(sid, None)
        if mode == "absolute":
            assert r <= 10.0
            engage.pop(sid, None)
        else:
            assert r <= 1e4
            if not engaged:
                engage.pop(sid, None)
            elif sid in engage:
                assert math.hypot(*(np.array(p) - engage[sid])) <= 10.0
            else:
                engage[sid] = np.array(p)
    assert c.read == c.accepted + c.rejected_total and set(c.rejected) == set(REJECT_REASONS)
