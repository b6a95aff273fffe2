"""Target stream v1: encode/decode round trip and every stateless reject reason."""

import json

import numpy as np
import pytest

from teleop.errors import InputError
from teleop.target import Target
from teleop.stream import (MAX_DATAGRAM_BYTES, REJECT_REASONS, SessionGate, StreamReject,
                           decode_datagram, encode_target)

GOOD = {"v": 1, "session": "abc", "seq": 3, "t": 1.25, "mode": "absolute", "engaged": True,
        "p": [0.1, -0.2, 0.3], "q": [0.0, 0.0, 0.0, 1.0]}


def raw(**changes) -> bytes:
    obj = {**GOOD, **changes}
    return json.dumps({k: v for k, v in obj.items() if v is not ...}).encode()


def reason(data: bytes, **kw) -> str:
    with pytest.raises(StreamReject) as exc:
        decode_datagram(data, 0.0, **kw)
    assert exc.value.reason in REJECT_REASONS
    return exc.value.reason


def test_round_trip():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    data = encode_target("s1", 7, 2.5, [0.1, 0.2, 0.3], q, mode="relative", engaged=False,
                         frame="tool")
    t = decode_datagram(data, 9.0)
    assert isinstance(t, Target)
    assert (t.session, t.seq, t.sender_time_s, t.receive_time_s) == ("s1", 7, 2.5, 9.0)
    assert (t.mode, t.engaged, t.frame) == ("relative", False, "tool")
    np.testing.assert_array_equal(t.position_m, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(t.quat_xyzw, q, rtol=0, atol=1e-15)
    assert t.position_m.dtype == np.float64 and not t.position_m.flags.writeable


def test_default_frame_is_world_and_ints_are_numbers():
    t = decode_datagram(raw(p=[0, 1, 2], t=3, q=[0, 0, 0, 1]), 0.0)
    assert t.frame == "world" and t.sender_time_s == 3.0
    np.testing.assert_array_equal(t.position_m, [0.0, 1.0, 2.0])


def test_near_unit_quaternion_is_normalised():
    t = decode_datagram(raw(q=[0.0, 0.0, 0.0, 1.0005]), 0.0)
    np.testing.assert_allclose(np.linalg.norm(t.quat_xyzw), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(t.quat_xyzw, [0, 0, 0, 1], rtol=0, atol=1e-15)


def test_example_datagram_in_docs_decodes():
    data = (b'{"v":1,"session":"3f9c2a71b0de","seq":42,"t":0.7,"mode":"absolute","engaged":true,'
            b'"p":[0.35,0.0,0.4],"q":[0.0,0.0,0.0,1.0],"frame":"tool_base"}')
    assert decode_datagram(data, 0.0).frame == "tool_base"


@pytest.mark.parametrize("data, expected", [
    (b"x" * (MAX_DATAGRAM_BYTES + 1), "oversized"),
    (b"[" * 100000, "oversized"),
    (b"\xff\xfe not utf-8", "malformed"),
    (b"hello", "malformed"),
    (b"", "malformed"),
    (raw()[:-5], "malformed"),                                   # truncated JSON
    (b"[1, 2, 3]", "malformed"),                                 # not an object
    (b'"just a string"', "malformed"),
    (raw(seq=...), "malformed"),                                 # missing field
    (raw(v=...), "malformed"),
    (raw(extra=1), "malformed"),                                 # unknown key
    (raw()[:-1] + b', "seq": 4}', "malformed"),                  # duplicate key
    (raw(seq="3"), "malformed"),
    (raw(seq=1.0), "malformed"),
    (raw(seq=-1), "malformed"),
    (raw(seq=10**30), "malformed"),                              # huge seq
    (raw(seq=True), "malformed"),
    (raw(t=True), "malformed"),                                  # bool where a number is expected
    (raw(p=[0.0, True, 0.0]), "malformed"),
    (raw(p=[0.0, 0.0]), "malformed"),
    (raw(p="0,0,0"), "malformed"),
    (raw(q=[0, 0, 1]), "malformed"),
    (raw(q=[0, 0, 0, [1]]), "malformed"),
    (raw(mode="sideways"), "malformed"),
    (raw(mode=["absolute"]), "malformed"),
    (raw(engaged=1), "malformed"),
    (raw(session=""), "malformed"),
    (raw(session="s" * 65), "malformed"),
    (raw(session=5), "malformed"),
    (raw(frame=None), "malformed"),
    (raw(v=True), "malformed"),
    (raw(v="1"), "malformed"),
    (raw(v=2), "version"),
    (raw(v=0), "version"),
    (raw(t=float("nan")), "non-finite"),                         # json.dumps writes NaN
    (raw().replace(b"1.25", b"Infinity"), "non-finite"),
    (raw().replace(b"0.3]", b"-Infinity]"), "non-finite"),
    (raw().replace(b"1.25", b"1e400"), "non-finite"),
    (raw().replace(b"1.25", b"1" + b"0" * 400), "non-finite"),   # int too big for a float
    (raw(q=[0, 0, 0, 1e400]), "non-finite"),
    (raw(q=[0, 0, 0, 0]), "bad-quaternion"),
    (raw(q=[0, 0, 0, 1.002]), "bad-quaternion"),
    (raw(q=[0.5, 0.5, 0.5, 0.6]), "bad-quaternion"),
    (raw(q=[1e200, 1e200, 0, 0]), "bad-quaternion"),
])
def test_bad_datagrams_rejected_with_their_reason(data, expected):
    assert reason(data) == expected


def test_deep_nesting_within_size_limit_is_malformed_not_a_crash():
    for opener in (b"[", b'{"a":'):
        assert reason(opener * (MAX_DATAGRAM_BYTES // len(opener))) == "malformed"
        assert reason(opener * 100000, max_bytes=10**6) == "malformed"


def test_never_raises_anything_else_on_junk():
    rng = np.random.default_rng(1)
    good = raw()
    for i in range(2000):
        data = bytearray(good)
        for _ in range(1 + i % 4):
            data[rng.integers(len(data))] = rng.integers(256)
        try:
            decode_datagram(bytes(data), 0.0)
        except StreamReject:
            pass
    for junk in (memoryview(good), bytearray(good)):
        assert decode_datagram(junk, 0.0).seq == 3


def test_encode_refuses_what_decode_would_reject():
    ok = dict(session="s", seq=0, sender_time_s=0.0, position_m=[0, 0, 0], quat_xyzw=[0, 0, 0, 1])
    for bad in (dict(position_m=[0, np.nan, 0]), dict(quat_xyzw=[0, 0, 0, 2]), dict(seq=-1),
                dict(session="x" * 65), dict(position_m=[0, 0]), dict(sender_time_s=np.inf)):
        with pytest.raises(InputError):
            encode_target(**{**ok, **bad})
    with pytest.raises(InputError):
        encode_target(**ok, mode="nope")


def _target(session, seq):
    return decode_datagram(raw(session=session, seq=seq), 0.0)


def test_session_gate_rules():
    gate = SessionGate()
    assert gate.admit(_target("a", 5)) is False           # first fixes the session
    for seq, why in ((4, "stale-seq"), (5, "duplicate")):
        with pytest.raises(StreamReject) as exc:
            gate.admit(_target("a", seq))
        assert exc.value.reason == why
    assert gate.admit(_target("a", 9)) is False           # gaps are fine
    assert gate.admit(_target("b", 0)) is True            # restart: new id, seq restarts
    assert gate.session == "b" and gate.newest_seq == 0
    with pytest.raises(StreamReject) as exc:
        gate.admit(_target("a", 100))                     # the replaced session
    assert exc.value.reason == "wrong-session"
    pinned = SessionGate(pinned="p")
    with pytest.raises(StreamReject) as exc:
        pinned.admit(_target("q", 0))
    assert exc.value.reason == "wrong-session"
    assert pinned.admit(_target("p", 0)) is False


def _at(p, session="a", seq=0, mode="absolute", engaged=True):
    return decode_datagram(raw(session=session, seq=seq, p=list(p), mode=mode, engaged=engaged), 0.0)


def _why(gate, target) -> str:
    with pytest.raises(StreamReject) as exc:
        gate.admit(target)
    assert exc.value.reason in REJECT_REASONS
    return exc.value.reason


def test_absurd_positions_are_out_of_range_and_the_bound_is_inclusive():
    gate = SessionGate()
    assert decode_datagram(raw(p=[1e160, 0, 0]), 0.0).position_m[0] == 1e160  # finite: decode lets it through
    for seq, p in enumerate(([1e160, 0, 0], [0, -1e300, 1e300], [10.000000000000002, 0, 0], [6, 6, 6])):
        assert _why(gate, _at(p, seq=seq)) == "out-of-range"
    assert gate.session is None and gate.newest_seq is None  # a rejected datagram does not take the session
    assert gate.admit(_at([10.0, 0, 0], seq=0)) is False      # exactly at the bound
    assert gate.admit(_at([6.0, 0, 8.0], seq=1)) is False     # |p| = 10 exactly
    assert gate.admit(_at([5e-324, 0, 0], seq=2)) is False    # tiny
    narrow = SessionGate(max_position_m=0.5)
    assert _why(narrow, _at([0.4, 0.4, 0], seq=0)) == "out-of-range"
    assert narrow.admit(_at([0.3, 0.4, 0], seq=0)) is False
    for bad in (0, -1.0, float("nan"), float("inf"), True, "10"):
        with pytest.raises(InputError):
            SessionGate(max_position_m=bad)


def test_out_of_range_changes_no_session_state():
    gate = SessionGate()
    gate.admit(_at([0, 0, 0], "a", 5))
    assert _why(gate, _at([20, 0, 0], "a", 6)) == "out-of-range"
    assert gate.newest_seq == 5 and gate.admit(_at([0, 0, 1], "a", 6)) is False  # seq 6 was not used up
    assert _why(gate, _at([0, 0, 11], "b", 0)) == "out-of-range"               # a new id out of range
    assert gate.session == "a"
    assert gate.admit(_at([0, 0, 1], "b", 0)) is True                          # "b" was never replaced
    # the rules before it still come first: a stale or duplicate seq is that, whatever the position
    assert _why(gate, _at([1e160, 0, 0], "b", 0)) == "duplicate"
    assert _why(gate, _at([1e160, 0, 0], "a", 9)) == "wrong-session"


def test_relative_mode_bounds_the_offset_from_the_engage_position():
    gate = SessionGate()
    rel = dict(mode="relative")
    base = np.array([3000.0, -2000.0, 50.0])  # the sender's own frame: far from the origin is fine
    assert gate.admit(_at(base, "r", 0, **rel)) is False                      # engages here
    assert gate.engage_p == tuple(base)
    assert gate.admit(_at(base + [10.0, 0, 0], "r", 1, **rel)) is False         # offset exactly at the bound
    assert _why(gate, _at(base + [0, 10.5, 0], "r", 2, **rel)) == "out-of-range"
    assert gate.admit(_at(base + [0, -6.0, 8.0], "r", 3, **rel)) is False       # offset 10, the engage kept
    assert gate.engage_p == tuple(base)
    far = base + [0, 0, 500.0]
    assert gate.admit(_at(far, "r", 4, engaged=False, **rel)) is False          # released: no offset bound
    assert gate.engage_p is None
    assert gate.admit(_at(far, "r", 5, **rel)) is False                        # re-engages at far
    assert gate.engage_p == tuple(far)
    assert _why(gate, _at(base, "r", 6, **rel)) == "out-of-range"               # 500 m from the new engage
    assert gate.admit(_at([0.1, 0, 0], "r", 7)) is False                        # absolute ends the stretch
    assert gate.admit(_at(base, "r", 8, **rel)) is False                        # so this one engages again
    assert gate.engage_p == tuple(base)
    assert gate.admit(_at([1, 2, 3], "s", 0, **rel)) is True                    # a new session engages afresh
    assert gate.engage_p == (1.0, 2.0, 3.0)
    # the sender's coordinates themselves: at most 1000 x the bound, engaged or not
    for seq, (p, engaged) in enumerate((([1e4 + 1, 0, 0], True), ([0, 0, -2e4], False), ([1e160, 0, 0], True))):
        assert _why(gate, _at(p, "t", seq, engaged=engaged, **rel)) == "out-of-range"
    assert gate.session == "s" and gate.engage_p == (1.0, 2.0, 3.0)             # none of them changed anything
    assert gate.admit(_at([1e4, 0, 0], "t", 0, **rel)) is True


def test_admit_payload_counts_out_of_range_in_the_identities():
    from teleop.stream import StreamCounters, admit_payload

    gate, c, newest = SessionGate(), StreamCounters(), None
    payloads = [raw(seq=0), raw(seq=1, p=[1e160, 0, 0]), raw(seq=1, p=[0, 0, 12]), raw(seq=1),
                raw(seq=2, mode="relative", p=[100.0, 0, 0]), raw(seq=3, mode="relative", p=[111.0, 0, 0]),
                raw(seq=3, mode="relative", p=[109.0, 0, 0])]
    for data in payloads:
        c.read += 1
        newest = admit_payload(data, 0.0, gate, c, newest)
    assert c.rejected == dict.fromkeys(REJECT_REASONS, 0) | {"out-of-range": 3}
    assert c.accepted == 4 and c.read == c.accepted + c.rejected_total
    c.returned += 1
    assert c.consistent() and (newest.seq, newest.position_m[0]) == (3, 109.0)
