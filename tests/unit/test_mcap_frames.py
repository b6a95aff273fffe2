"""The MCAP sink's compiled frame assembler (teleop.ik.kernel FrameEncoder) against its numpy encoder.

The numpy encoder (McapSink._encode_numpy) is the reference, itself checked byte for byte against
mcap-ros2-support in test_mcap_sink.py: the compiled one must write the same bytes, chunk for chunk, file for
file, on every robot layout (a continuous joint, frozen joints), task frame, session length and tf period.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop.ik import kernel as kernel_mod
from teleop.record.mcap_sink import PER_TICK_TOPICS, McapSink
from teleop.robot import Robot
from test_mcap_sink import ARM7, MESSY, make_meta, make_rows, read_all

pytestmark = pytest.mark.skipif(not kernel_mod.available(), reason="the C++ kernel is not built")
FP = {"teleop": "test", "python": "3"}  # a fixed fingerprint: the two files' metadata are then equal


@pytest.fixture(scope="module")
def arm7():
    return Robot.from_urdf(ARM7, "ee")


@pytest.fixture(scope="module")
def messy():
    return Robot.from_urdf(MESSY, "tool")


def _pair(tmp_path, robot, **kw):
    meta = make_meta(robot, fingerprint=FP, **kw.pop("meta", {}))
    a = McapSink(tmp_path / "numpy", meta, encoder="numpy", **kw)
    b = McapSink(tmp_path / "compiled", meta, encoder="compiled", **kw)
    assert (a.encoder, b.encoder) == ("numpy", "compiled")
    return a, b


def _write_both(tmp_path, robot, rows, splits, **kw):
    a, b = _pair(tmp_path, robot, **kw)
    for part in np.array_split(rows, splits):
        for s in (a, b):
            s.write(part)
            s.flush()
    for s in (a, b):
        s.close({"drops": 0})
    return a, b


def _weird_sessions(rows, rng):
    """Sessions of every length 0..64 bytes, multi-byte UTF-8 ones and embedded NULs, on the target rows."""
    idx = np.flatnonzero(rows["has_target"])
    pool = [b"", b"a", "\u00e9".encode(), "\u20ac\u00e9x".encode(), "\U0001f600".encode() * 16, b"a\x00b",
            b"x" * 63, b"y" * 64] + [bytes(rng.integers(97, 123, k).astype(np.uint8)) for k in range(65)]
    rows["session"][idx] = [pool[int(k)] for k in rng.integers(0, len(pool), len(idx))]
    return rows


@pytest.mark.parametrize("tf_every", [1, 3, 10])
def test_files_are_byte_identical_arm7(tmp_path, arm7, tf_every):
    rng = np.random.default_rng(tf_every)
    rows = _weird_sessions(make_rows(arm7, 1500, seed=tf_every, target_every=3), rng)
    a, b = _write_both(tmp_path, arm7, rows, 5, tf_every=tf_every)
    assert a.path.read_bytes() == b.path.read_bytes()
    assert (a.messages_written, a.chunks_written) == (b.messages_written, b.chunks_written) and a.chunks_written == 5


def test_files_are_byte_identical_continuous_joint_and_frozen(tmp_path, messy):
    """nq != nv: JointState's angle is numpy's arctan2 (passed in: libm's atan2 differs in the last bit for
    some angles); frozen joints in /tf_static."""
    assert messy.nq == messy.nv + 1
    rows = make_rows(messy, 700, seed=4)
    rows["q"][:5, :2] = [[1.0, 0.0], [-1.0, 0.0], [-1.0, -0.0], [0.0, -1.0], [np.nan, 1.0]]  # atan2's edge cases
    a, b = _write_both(tmp_path, messy, rows, 3, tf_every=7)
    assert a.path.read_bytes() == b.path.read_bytes()


@pytest.mark.parametrize("task", ["position", "planar"])
def test_files_are_byte_identical_other_tasks(tmp_path, arm7, task):
    rows = make_rows(arm7, 400, seed=5)
    a, b = _write_both(tmp_path, arm7, rows, 2, meta={"task": task})
    assert a.path.read_bytes() == b.path.read_bytes()


def test_chunk_records_and_indexes_equal(arm7, tmp_path):
    """One chunk's records and message index, compiled vs numpy, with gaps in the ticks and NaN payloads."""
    rows = make_rows(arm7, 900, seed=6, target_every=2)
    rows = rows[np.r_[0:300, 305:700, 703:900]]                 # lost rows
    rows["err"][10:20] = np.nan
    rows["stamp_ns"][3:6] = [-1, -999_999_999, -1_000_000_001]  # before the epoch: floor division
    a, b = _pair(tmp_path, arm7, tf_every=4)
    ra, ia, na = a._records(rows)
    rb, ib, nb = b._records(rows)
    assert bytes(ra) == bytes(rb) and na == nb
    assert ia.keys() == ib.keys()
    for t in ia:
        assert np.array_equal(ia[t][0], ib[t][0]) and np.array_equal(ia[t][1], ib[t][1]), t
    assert a._seq == b._seq
    ra, _, _ = a._records(_later(rows))  # a second chunk: no once-only records again
    rb, _, _ = b._records(_later(rows))
    assert bytes(ra) == bytes(rb)
    for s in (a, b):
        s.close()


def _later(rows):
    out = rows.copy()
    out["tick"] += 10_000
    out["stamp_ns"] += 10**10
    return out


def test_invalid_utf8_session_falls_back_to_numpy(tmp_path, arm7):
    """A session cut inside a multi-byte character (the 64-byte limit): the numpy encoder sanitizes it, the
    compiled one declines the chunk, and the file is the same."""
    rows = make_rows(arm7, 300, seed=7)
    i = np.flatnonzero(rows["has_target"])
    rows["session"][i[3]] = "\u20ac".encode()[:2]
    rows["session"][i[4]] = b"\xff\xfe"
    b = McapSink(tmp_path / "probe", make_meta(arm7, fingerprint=FP), encoder="compiled")
    assert b._encode_compiled(rows) is None and b._seq["/teleop/tick"] == 0 and not b._once_done
    b.close()
    a, b = _write_both(tmp_path, arm7, rows, 2)
    assert a.path.read_bytes() == b.path.read_bytes()
    msgs, _, _, _ = read_all(b.path)
    assert len(msgs["/teleop/input"]) == len(i)


def test_live_batches(tmp_path, arm7):
    """Batches of one row and of odd sizes, flushed and not, as the writer process hands them."""
    rows = make_rows(arm7, 500, seed=8, target_every=5)
    a, b = _pair(tmp_path, arm7, chunk_rows=64)
    k = 0
    for size in [1, 1, 2, 7, 63, 64, 65, 1, 100, 196]:
        for s in (a, b):
            s.write(rows[k:k + size])
            if size == 7:
                s.flush()
        k += size
    assert k == len(rows)
    for s in (a, b):
        s.close()
    assert a.path.read_bytes() == b.path.read_bytes()
    msgs, _, _, _ = read_all(b.path)
    assert {t: len(msgs[t]) for t in PER_TICK_TOPICS} == {t: 500 for t in PER_TICK_TOPICS}


def test_default_encoder_and_env(tmp_path, arm7, monkeypatch):
    s = McapSink(tmp_path / "a", make_meta(arm7))
    assert s.encoder == "compiled"
    s.close()
    monkeypatch.setenv("TELEOP_MCAP_NUMPY", "1")
    s = McapSink(tmp_path / "b", make_meta(arm7))
    assert s.encoder == "numpy"
    s.close()
    with pytest.raises(ValueError, match="encoder must be"):
        McapSink(tmp_path / "c", make_meta(arm7), encoder="fast")


def test_encoder_rejects_bad_programs_and_buffers(arm7, tmp_path):
    K = kernel_mod._kernel
    with pytest.raises(ValueError):
        K.FrameEncoder(100, 0, 8, 200, 20, 64, 10)           # a field outside the row
    fe = K.FrameEncoder(128, 0, 8, 16, 32, 64, 10)
    with pytest.raises(ValueError):
        fe.add_slot(0, 1, False, [(b"\0" * 8, [[0, 0, 4, 8]])])  # writes past the 8-byte payload
    with pytest.raises(ValueError):
        fe.add_slot(0, 1, False, [(b"\0" * 8, [[9, 0, 0, 8]])])  # no such operation
    s = McapSink(tmp_path / "a", make_meta(arm7), encoder="compiled")
    rows = make_rows(arm7, 10)
    rb = rows.view(np.uint8).reshape(-1)
    seq = np.zeros(s._frames.nslots, np.uint64)
    starts = np.empty((10, s._frames.nslots), np.int64)
    out = np.empty(10 * s._frames.frame_max - 1, np.uint8)
    side = np.zeros((1, 7 * len(s.links.edges)))
    with pytest.raises(ValueError, match="too small"):
        s._frames.encode(rb, side, np.zeros((0, 0)), seq, out, 0, starts, 0)
    out = np.empty(10 * s._frames.frame_max, np.uint8)
    with pytest.raises(ValueError, match="one row per tf tick"):
        s._frames.encode(rb, np.zeros((2, side.shape[1])), np.zeros((0, 0)), seq, out, 0, starts, 0)
    with pytest.raises(TypeError):
        s._frames.encode(rb, side, np.zeros((0, 0)), seq.astype(np.int64), out, 0, starts, 0)  # no silent conversion copy
    s.close()


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=12) | st.text(max_size=6).map(lambda t: t.encode("utf-8", "surrogatepass")))
def test_valid_utf8_matches_python(b):
    try:
        b.decode("utf-8")
        ok = True
    except UnicodeDecodeError:
        ok = False
    assert kernel_mod._kernel.valid_utf8(b) is ok


def test_crc32_equals_zlib():
    """The kernel's CRC-32 (PCLMULQDQ folding where the CPU has it) against zlib.crc32: every length up to 300,
    the fold boundaries, any alignment, a running value, bytes / memoryview / numpy inputs."""
    import zlib

    from teleop.record.mcap_sink import crc32

    K = kernel_mod._kernel
    rng = np.random.default_rng(3)
    big = rng.integers(0, 256, 1 << 20).astype(np.uint8)
    for n in list(range(300)) + [1023, 1024, 1025, 4096 + 48, 1 << 20 - 16]:
        for off in (0, 1, 8, 15):
            b = big[off:off + n]
            for v in (0, 0xFFFFFFFF, 0x1234567):
                assert K.crc32(b, v) == zlib.crc32(b, v), (n, off, v)
    raw = big.tobytes()
    assert K.crc32(memoryview(raw)[5:]) == zlib.crc32(raw[5:])
    assert crc32(raw) == zlib.crc32(raw)
    with pytest.raises((BufferError, ValueError)):
        K.crc32(big[::2])  # not contiguous
