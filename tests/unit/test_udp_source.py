"""UdpSource and the sender end to end over real UDP sockets on 127.0.0.1.

Assertions are on counts and states only. Where a poll boundary could fall anywhere (the kernel
decides what is queued when), the assertion is phrased so that it holds for any boundary.
"""

import json
import sys
import time

import numpy as np
import pytest

from teleop.errors import InputError, TeleopError
from teleop.net.sender import StreamStats, UdpSender, stream_trajectory
from teleop.sources.scripted import make_trajectory
from teleop.sources.udp import UdpSource
from teleop.stream import MAX_DATAGRAM_BYTES, REJECT_REASONS

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux drop counters")


def datagram(session="A", seq=0, **changes) -> bytes:
    obj = {"v": 1, "session": session, "seq": seq, "t": 0.01 * seq, "mode": "absolute",
           "engaged": True, "p": [0.3, 0.0, 0.4 + 0.001 * seq], "q": [0.0, 0.0, 0.0, 1.0]}
    obj.update(changes)
    return json.dumps(obj).encode()


def drain(src, until_read, max_polls=5000):
    """Poll until counters.read reaches until_read (bounded); returns (targets, reads per poll)."""
    targets, per_poll = [], []
    for _ in range(max_polls):
        before = src.counters.read
        target = src.poll()
        per_poll.append(src.counters.read - before)
        assert src.counters.consistent()
        if target is not None:
            targets.append(target)
        if src.counters.read >= until_read:
            break
        if per_poll[-1] == 0:
            time.sleep(0.001)
    assert src.counters.read == until_read
    return targets, per_poll


def only(counters, **expected):
    """Every reject reason is 0 except the given ones."""
    want = dict.fromkeys(REJECT_REASONS, 0)
    want.update({k.replace("_", "-"): v for k, v in expected.items()})
    assert counters.rejected == want


@pytest.fixture
def src():
    s = UdpSource()
    yield s
    s.close()


@pytest.fixture
def tx(src):
    host, port = src.address
    s = UdpSender(f"udp://{host}:{port}", session="A")
    yield s
    s.close()


def test_binds_loopback_port_and_polls_empty_without_blocking(src):
    host, port = src.address
    assert host == "127.0.0.1" and port > 0
    assert src.poll() is None and src.poll() is None
    assert src.counters.read == 0 and src.counters.flood == 0 and src.counters.consistent()


def test_from_url_and_bad_urls():
    with UdpSource() as probe:
        port = probe.address[1]
    with UdpSource.from_url(f"udp://127.0.0.1:{port}", max_per_poll=8) as s:
        assert s.address == ("127.0.0.1", port) and s.max_per_poll == 8
    for bad in ("tcp://127.0.0.1:9", "udp://127.0.0.1", "127.0.0.1:9", "udp://:9",
                "udp://127.0.0.1:99999"):
        with pytest.raises(InputError):
            UdpSource.from_url(bad)
    with pytest.raises(InputError):
        UdpSource(max_per_poll=0)


def test_non_loopback_bind_warns():
    with pytest.warns(UserWarning, match="non-loopback"):
        s = UdpSource(host="0.0.0.0")
    s.close()


def test_close_is_idempotent_and_poll_after_close_raises():
    s = UdpSource()
    s.close()
    s.close()
    with pytest.raises(TeleopError):
        s.poll()


def test_mix_of_valid_and_every_bad_kind(src, tx):
    bad = {
        "oversized": [b" " * (MAX_DATAGRAM_BYTES + 1), b"{" * 60000],
        "malformed": [b"not json", datagram()[:-3], b"[1,2]", b"\xff\xfe",
                      datagram(seq=True), datagram(p=[0, 0]), b"[" * 1000, b""],
        "version": [datagram(v=2)],
        "non-finite": [datagram(t=float("inf")), datagram().replace(b"[0.3, ", b"[NaN, "),
                       datagram().replace(b'"t": 0.0', b'"t": 1e400')],
        "bad-quaternion": [datagram(q=[0, 0, 0, 0]), datagram(q=[0, 0, 0, 1.01])],
        # fresh seqs: they pass the session rule and, rejected, use none of them up (the valid ones still count)
        "out-of-range": [datagram("A", 10**6, p=[1e160, 0, 0]), datagram("A", 10**6 + 1, p=[0, 6.0, 8.5]),
                         datagram("A", 10**6 + 2, mode="relative", p=[2e4, 0, 0])],
    }
    valid = [datagram("A", seq) for seq in range(5)]
    junk = [data for kind in bad.values() for data in kind]
    for i, data in enumerate(junk):             # valid ones spread among the junk
        if i % 3 == 0 and valid:
            tx.send(valid.pop(0))
        tx.send(data)
    assert not valid
    sent = 5 + len(junk)
    for data in (datagram("A", 2), datagram("A", 4), datagram("B", 0), datagram("A", 5),
                 datagram("B", 1)):
        tx.send(data)
        sent += 1
    targets, _ = drain(src, sent)
    c = src.counters
    only(c, oversized=2, malformed=8, version=1, non_finite=3, bad_quaternion=2, out_of_range=3,
         stale_seq=1, duplicate=1, wrong_session=1)
    assert c.read == sent == c.accepted + c.rejected_total
    assert c.accepted == 7 and c.session_changes == 1
    assert c.accepted == c.returned + c.superseded
    assert (targets[-1].session, targets[-1].seq) == ("B", 1)
    assert src.session == "B"


def test_newest_wins_within_a_poll(src, tx):
    for seq in range(10):
        tx.send(datagram("A", seq))
    first = None
    for _ in range(1000):
        first = src.poll()
        if first is not None:
            break
        time.sleep(0.001)
    n = src.counters.read                       # whatever was queued: a prefix 0..n-1
    assert first.seq == n - 1
    assert src.counters.superseded == n - 1 and src.counters.returned == 1
    rest, _ = drain(src, 10)
    assert [first, *rest][-1].seq == 9
    assert src.counters.accepted == 10 and src.counters.consistent()
    np.testing.assert_allclose(rest[-1].position_m if rest else first.position_m,
                               [0.3, 0.0, 0.409])


def test_stale_and_duplicate_seqs_rejected(src, tx):
    for seq in (3, 3, 1, 4, 2, 4, 7):
        tx.send(datagram("A", seq))
    targets, _ = drain(src, 7)
    only(src.counters, stale_seq=2, duplicate=2)
    assert src.counters.accepted == 3 and targets[-1].seq == 7


def test_flood_stays_within_the_per_poll_bound():
    with UdpSource(max_per_poll=64, rcvbuf_bytes=4 << 20) as s:
        host, port = s.address
        with UdpSender(f"udp://{host}:{port}", session="F") as f:
            for seq in range(1000):
                f.send(datagram("F", seq))
        drops = s.read_kernel_drops() or 0      # what did not fit the receive buffer
        targets, per_poll = drain(s, 1000 - drops)
        assert max(per_poll) <= 64
        assert s.counters.flood == per_poll.count(64) >= 1
        assert s.counters.accepted == 1000 - drops and s.counters.consistent()
        assert targets[-1].seq == 999 - drops   # what was queued is a prefix
        assert [t.seq for t in targets] == sorted(t.seq for t in targets)


@linux_only
def test_kernel_drops_are_counted():
    with UdpSource(rcvbuf_bytes=4096) as s:     # the kernel raises this to its minimum
        host, port = s.address
        with UdpSender(f"udp://{host}:{port}", session="D") as f:
            for seq in range(2000):
                f.send(datagram("D", seq))
            drops = s.read_kernel_drops()
            assert drops is not None and drops > 0
            queued = 2000 - drops
            drain(s, queued)
            f.send(datagram("D", 5000))         # carries the drop count (SO_RXQ_OVFL)
            drain(s, queued + 1)
        assert s.counters.kernel_drops == drops == s.read_kernel_drops()
        assert s.counters.accepted == queued + 1


def test_sender_restart_is_accepted_and_resets_seq(src, tx):
    for seq in range(5):
        tx.send_target(seq, 0.01 * seq, [0.3, 0, 0.4], [0, 0, 0, 1])
    drain(src, 5)
    host, port = src.address
    with UdpSender(f"udp://{host}:{port}") as restarted:  # new random session id
        assert restarted.session != "A" and len(restarted.session) == 12
        for seq in range(3):
            restarted.send_target(seq, 0.01 * seq, [0.3, 0, 0.5], [0, 0, 0, 1])
        targets, _ = drain(src, 8)
        assert src.session == restarted.session
        assert (targets[-1].session, targets[-1].seq) == (restarted.session, 2)
    tx.send_target(5, 0.05, [0.3, 0, 0.4], [0, 0, 0, 1])  # the old sender, still going
    drain(src, 9)
    only(src.counters, wrong_session=1)
    assert src.counters.session_changes == 1 and src.counters.accepted == 8


def test_out_of_range_positions_are_counted_and_dropped():
    """The position bound over a real socket: absolute |p| and, in relative mode, the offset from the
    session's engage position; the rejected ones change nothing, the accepted ones arrive bit for bit."""
    with UdpSource(max_position_m=0.5) as s:
        host, port = s.address
        with UdpSender(f"udp://{host}:{port}", session="A") as tx, UdpSender(f"udp://{host}:{port}", session="R") as r:
            sent = [(tx, datagram("A", 0, p=[0.3, 0.0, 0.4])),                       # |p| = 0.5: accepted
                    (tx, datagram("A", 1, p=[0.3, 0.0, 0.41])),                      # out-of-range
                    (tx, datagram("A", 2, p=[1e160, 1e160, 0.0])),                   # out-of-range
                    (tx, datagram("A", 1, p=[0.0, 0.1, 0.2])),                       # seq 1 still free
                    (r, datagram("R", 0, mode="relative", p=[100.0, 40.0, -3.0])),   # a new session engages
                    (r, datagram("R", 1, mode="relative", p=[100.3, 40.0, -2.6])),   # offset 0.5
                    (r, datagram("R", 2, mode="relative", p=[100.0, 40.6, -3.0])),   # offset 0.6: out-of-range
                    (r, datagram("R", 3, mode="relative", engaged=False, p=[200.0, 0.0, 0.0])),  # released
                    (r, datagram("R", 4, mode="relative", p=[200.0, 0.0, 0.0])),     # engages again, there
                    (r, datagram("R", 5, mode="relative", p=[100.0, 40.0, -3.0])),   # far from it: out-of-range
                    (r, datagram("R", 6, mode="relative", p=[600.0, 0.0, 0.0])),     # |p| > 1000 x 0.5
                    (tx, datagram("A", 9, p=[0.0, 0.0, 0.0]))]                       # the old session: wrong
            targets = []
            for k, (who, data) in enumerate(sent):  # one at a time: every datagram's fate is seen
                who.send(data)
                got, _ = drain(s, k + 1)
                targets += got
    only(s.counters, out_of_range=5, wrong_session=1)
    c = s.counters
    assert c.read == 12 == c.accepted + c.rejected_total and c.accepted == 6 == c.returned and c.consistent()
    assert [(t.session, t.seq) for t in targets] == [("A", 0), ("A", 1), ("R", 0), ("R", 1), ("R", 3), ("R", 4)]
    np.testing.assert_array_equal(targets[3].position_m, [100.3, 40.0, -2.6])
    assert c.session_changes == 1 and s.session == "R"


def test_pinned_session_rejects_others():
    with UdpSource(session="A") as s:
        host, port = s.address
        with UdpSender(f"udp://{host}:{port}", session="A") as a, \
                UdpSender(f"udp://{host}:{port}", session="B") as b:
            b.send(datagram("B", 0))
            a.send(datagram("A", 3))
            b.send(datagram("B", 9))
            a.send(datagram("A", 4))
        targets, _ = drain(s, 4)
        only(s.counters, wrong_session=2)
        assert s.counters.session_changes == 0 and targets[-1].seq == 4


def fake_time(src):
    """A clock that only sleep() advances; each sleep also polls the source (like a loop)."""
    now = [0.0]

    def sleep(dt):
        now[0] += dt
        src.poll()

    return (lambda: now[0]), sleep


def stream(src, **kw) -> StreamStats:
    host, port = src.address
    clock, sleep = fake_time(src)
    traj = make_trajectory("circle", centre=(0.3, 0.0, 0.4), radius=0.05, period_s=1.0)
    return stream_trajectory(f"udp://{host}:{port}", traj, rate_hz=500.0, duration_s=0.4,
                             clock=clock, sleep=sleep, **kw)


def test_sender_loss_and_duplicate_counts(src):
    st = stream(src, loss=0.1, duplicate=0.1, seed=3)
    assert st.generated == 200 and st.dropped_by_loss > 0 and st.duplicated > 0
    assert st.reordered == 0
    assert st.sent == st.generated - st.dropped_by_loss + st.duplicated
    drain(src, st.sent)
    c = src.counters
    only(c, duplicate=st.duplicated)
    assert c.accepted == st.generated - st.dropped_by_loss
    assert c.kernel_drops == 0 and c.consistent()


def test_sender_reorder_counts_as_stale(src):
    st = stream(src, loss=0.05, reorder=0.1, seed=4)
    assert st.reordered > 0 and st.duplicated == 0
    drain(src, st.sent)
    only(src.counters, stale_seq=st.reordered)
    assert src.counters.accepted == st.generated - st.dropped_by_loss - st.reordered


def test_sender_all_impairments_add_up_and_are_seeded(src):
    st = stream(src, jitter_s=0.0005, loss=0.1, reorder=0.1, duplicate=0.1, seed=5)
    assert min(st.dropped_by_loss, st.reordered, st.duplicated) > 0
    assert st.sent == st.generated - st.dropped_by_loss + st.duplicated
    targets, _ = drain(src, st.sent)
    c = src.counters
    assert c.read == st.sent and c.consistent()
    assert c.rejected["duplicate"] + c.rejected["stale-seq"] == st.duplicated + st.reordered
    assert c.rejected_total == st.duplicated + st.reordered
    assert c.accepted == st.generated - st.dropped_by_loss - st.reordered
    last = targets[-1]
    pos, _ = make_trajectory("circle", centre=(0.3, 0.0, 0.4), radius=0.05,
                             period_s=1.0)(last.sender_time_s)
    np.testing.assert_array_equal(last.position_m, pos)
    with UdpSource() as other:
        again = stream(other, jitter_s=0.0005, loss=0.1, reorder=0.1, duplicate=0.1, seed=5)
    assert (again.dropped_by_loss, again.reordered, again.duplicated, again.sent) == \
        (st.dropped_by_loss, st.reordered, st.duplicated, st.sent)
    assert again.session != st.session and len(st.session) == 12


def test_sender_validates_options(src):
    for bad in (dict(loss=1.5), dict(jitter_s=0.01), dict(duplicate=-0.1)):
        with pytest.raises(InputError):
            stream(src, **bad)
