"""Zenoh transport (issue 8): real zenoh sessions over tcp/127.0.0.1 with scouting off, real `teleop run`,
`teleop stream` and `teleop watch` processes, the run's MCAP read back. Assertions are on counts and states,
never on timing; where a poll boundary could fall anywhere the assertion holds for any boundary.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
import warnings

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from test_reliability import check_accounting, check_every_tick, check_modes  # the UDP tests' own rules
from helpers import TELEOP, free_tcp_port, free_udp_port, wait_first_tick
from teleop.errors import InputError, TeleopError
from teleop.schema import empty_row
from teleop.record.zenoh_sink import ZenohStateSink, decode_state
from teleop.record.log import load_log
from teleop.robot import Robot
from teleop.net.sender import UdpSender, ZenohSender
from teleop.sources.udp import UdpSource
from teleop.sources.zenoh import ZenohSource
from teleop.stream import MAX_DATAGRAM_BYTES, REJECT_REASONS
from teleop.net.session import (Endpoints, ZenohNode, check_key, endpoint_is_local, open_session, parse_zenoh_url,
                              split_endpoints, state_prefix)




def payload(session="A", seq=0, **changes) -> bytes:
    obj = {"v": 1, "session": session, "seq": seq, "t": 0.01 * seq, "mode": "absolute",
           "engaged": True, "p": [0.3, 0.0, 0.4 + 0.001 * seq], "q": [0.0, 0.0, 0.0, 1.0]}
    obj.update(changes)
    return json.dumps(obj).encode()


def drain(src, until_read, max_polls=5000):
    """Poll until counters.read reaches until_read (bounded); the accounting identities hold after every poll."""
    targets = []
    for _ in range(max_polls):
        target = src.poll()
        assert src.counters.consistent()
        if target is not None:
            targets.append(target)
        if src.counters.read >= until_read:
            break
        time.sleep(0.001)
    assert src.counters.read == until_read
    return targets


# ============================================================================ pure helpers
def test_keys_urls_endpoints():
    assert parse_zenoh_url("zenoh:teleop/arm1/target") == "teleop/arm1/target"
    for bad in ("udp://x:1", "zenoh://a/b", "teleop/arm"):
        with pytest.raises(InputError):
            parse_zenoh_url(bad)
    assert check_key("teleop/arm1/target") == "teleop/arm1/target"
    for bad in ("", "/a", "a/", "a//b", "a/b#", "a b", "a?b"):
        with pytest.raises(InputError):
            check_key(bad)
    for wild in ("teleop/*/target", "teleop/**", "teleop/arm$*"):
        with pytest.raises(InputError, match="wildcards"):
            check_key(wild)
        assert check_key(wild, wildcards=True) == wild
    with pytest.raises(InputError):
        check_key("teleop/a*", wildcards=True)
    assert state_prefix("teleop/arm1/target") == "teleop/arm1"
    assert state_prefix("arm1/cmd") == "arm1/cmd" and state_prefix("x/target", "robots/left") == "robots/left"
    assert split_endpoints(" tcp/127.0.0.1:7447, tcp/[::1]:7448 ") == ("tcp/127.0.0.1:7447", "tcp/[::1]:7448")
    with pytest.raises(InputError):
        split_endpoints("127.0.0.1:7447")
    local = ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447", "unixsock-stream//tmp/x.sock",
             "udp/127.0.0.2:9")
    far = ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/10.0.0.5:7447", "tcp/robot.lan:7447")
    assert all(endpoint_is_local(e) for e in local) and not any(endpoint_is_local(e) for e in far)
    assert Endpoints.client_side() == Endpoints(connect=("tcp/127.0.0.1:7447",))


def test_listening_beyond_the_host_warns_and_multicast_scouting_is_off_by_default(monkeypatch):
    seen = {}

    def fake_open(cfg):  # nothing is bound: the config is inspected and refused
        seen["cfg"] = json.loads(cfg.get_json("listen/endpoints")), json.loads(cfg.get_json("scouting"))
        raise zenoh.ZError("refused by the test")

    monkeypatch.setattr(zenoh, "open", fake_open)
    with pytest.warns(UserWarning, match="beyond this host on tcp/0.0.0.0:7447"):
        with pytest.raises(TeleopError, match="refused by the test"):
            open_session(Endpoints(listen=("tcp/0.0.0.0:7447",)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # loopback and no scouting: not a word
        with pytest.raises(TeleopError):
            open_session(Endpoints(listen=("tcp/127.0.0.1:7447",)))
    listen, scouting = seen["cfg"]
    assert listen == ["tcp/127.0.0.1:7447"]
    assert scouting["multicast"]["enabled"] is False
    with pytest.warns(UserWarning, match="multicast scouting is on"):
        with pytest.raises(TeleopError):
            open_session(Endpoints(connect=("tcp/127.0.0.1:7447",), scouting=True))


def test_run_config_defaults_listen_on_loopback():
    from teleop.config import load

    cfg = load(None, ["source.kind=zenoh"])
    assert Endpoints.from_config(cfg.zenoh) == Endpoints(listen=("tcp/127.0.0.1:7447",))
    assert cfg.zenoh.multicast_scouting is False and cfg.zenoh.state_rate_hz == 100.0


# ============================================================================ source and sender, in process
@pytest.fixture
def net():
    """(the run-side session listening on a free loopback port, the sender-side Endpoints)."""
    port = free_tcp_port()
    z = open_session(Endpoints(listen=(f"tcp/127.0.0.1:{port}",)))
    yield z, Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    z.close()


@pytest.fixture
def src(net):
    s = ZenohSource("teleop/t/target", net[0])
    yield s
    s.close()


@pytest.fixture
def tx(net, src):
    s = ZenohSender("zenoh:teleop/t/target", session="A", endpoints=net[1])
    assert s.matched
    yield s
    s.close()


BAD = {
    "oversized": [b" " * (MAX_DATAGRAM_BYTES + 1), b"{" * 60000],
    "malformed": [b"not json", payload()[:-3], b"[1,2]", b"\xff\xfe", payload(seq=True), payload(p=[0, 0]),
                  b"[" * 1000, b""],
    "version": [payload(v=2)],
    "non-finite": [payload(t=float("inf")), payload().replace(b"[0.3, ", b"[NaN, "),
                   payload().replace(b'"t": 0.0', b'"t": 1e400')],
    "bad-quaternion": [payload(q=[0, 0, 0, 0]), payload(q=[0, 0, 0, 1.01])],
    # fresh seqs: they pass the session rule and, rejected, use none of them up
    "out-of-range": [payload("A", 10**6, p=[1e160, 0, 0]), payload("A", 10**6 + 1, p=[0, 6.0, 8.5]),
                     payload("A", 10**6 + 2, mode="relative", p=[2e4, 0, 0])],
}


def _mixed_sequence() -> list[bytes]:
    valid = [payload("A", seq) for seq in range(5)]
    junk = [data for kind in BAD.values() for data in kind]
    seq = []
    for i, data in enumerate(junk):  # valid ones spread among the junk
        if i % 3 == 0 and valid:
            seq.append(valid.pop(0))
        seq.append(data)
    return seq + [payload("A", 2), payload("A", 4), payload("B", 0), payload("A", 5), payload("B", 1)]


def send_paced(tx, src, data) -> None:
    """Send one payload at a time, each once the previous has reached the source: ZenohSender drops under
    congestion (a 60 kB payload, fragmented, can fill the real-time queue for the ones right behind it)."""
    for d in data:
        n = src.delivered
        tx.send(d)
        t_end = time.monotonic() + 10
        while src.delivered == n and time.monotonic() < t_end:
            time.sleep(0.0005)


def test_bad_payloads_are_counted_and_dropped_exactly_as_over_udp(src, tx):
    data = _mixed_sequence()
    send_paced(tx, src, data)
    targets = drain(src, len(data))
    with UdpSource() as u, UdpSender(f"udp://127.0.0.1:{u.address[1]}") as utx:  # the same bytes over UDP
        for d in data:
            utx.send(d)
        udp_targets = drain(u, len(data))
        udp = u.counters.as_dict()
    z = src.counters.as_dict()
    want = dict.fromkeys(REJECT_REASONS, 0) | {"oversized": 2, "malformed": 8, "version": 1, "non-finite": 3,
                                               "bad-quaternion": 2, "stale-seq": 1, "duplicate": 1,
                                               "wrong-session": 1, "out-of-range": 3}
    assert z["rejected"] == udp["rejected"] == want
    for k in ("read", "accepted", "session_changes", "kernel_drops"):
        assert z[k] == udp[k], k
    assert z["accepted"] == 7 and z["session_changes"] == 1 and z["kernel_drops"] == 0
    assert (targets[-1].session, targets[-1].seq) == (udp_targets[-1].session, udp_targets[-1].seq) == ("B", 1)
    np.testing.assert_array_equal(targets[-1].position_m, udp_targets[-1].position_m)
    assert all(t.receive_time_s <= src.last_poll_s for t in targets[-1:])


def test_newest_wins_and_a_burst_beyond_the_buffer_is_counted(net):
    pub_session = open_session(net[1])
    with ZenohSource("teleop/t/target", net[0], max_per_poll=8) as s:
        pub = pub_session.declare_publisher("teleop/t/target", congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.005)
        n = 500
        for seq in range(n):  # BLOCK: every payload reaches the subscriber; nobody polls meanwhile
            pub.put(payload("F", seq))
        while s.delivered < n and time.monotonic() < t_end:
            time.sleep(0.005)
        assert s.delivered == n
        newest = s.poll()
        c = s.counters
        assert c.read == 8 and c.flood == 1 and c.kernel_drops == n - 8  # the newest 8 were kept
        assert newest.seq == n - 1 and c.superseded == 7 and c.returned == 1 and c.consistent()
        assert s.poll() is None and c.read == 8
        pub.undeclare()
    assert c.read + c.kernel_drops == n
    pub_session.close()


def test_oversized_is_not_copied_and_close_is_idempotent(src, tx):
    send_paced(tx, src, [b"x" * (MAX_DATAGRAM_BYTES + 1), b"y" * 2_000_000, payload("A", 1)])
    got = drain(src, 3)
    assert src.counters.rejected["oversized"] == 2 and [t.seq for t in got] == [1]
    src.close()
    src.close()
    with pytest.raises(TeleopError):
        src.poll()


def test_pinned_session_and_wildcard_key_refused(net):
    with pytest.raises(InputError, match="wildcards"):
        ZenohSource("teleop/*/target", net[0])
    with ZenohSource("teleop/p/target", net[0], session_id="A") as s, \
            ZenohSender("zenoh:teleop/p/target", session="B", endpoints=net[1]) as b:
        send_paced(b, s, [payload("B", 0), payload("A", 3), payload("B", 4)])
        drain(s, 3)
        assert s.counters.rejected["wrong-session"] == 2 and s.counters.accepted == 1 and s.session == "A"


def test_the_run_config_position_bound_reaches_the_zenoh_source():
    """source.max_position_m, through the run's own source construction (runner.zenoh_source on a real node):
    absolute |p| and the relative offset from the engage position, counted as out-of-range and dropped."""
    from teleop.config import load
    from teleop.runner import open_zenoh_node, zenoh_source

    port = free_tcp_port()
    cfg = load(None, ["source.kind=zenoh", "zenoh.target_key=teleop/b/target", "source.max_position_m=0.5",
                      f"zenoh.listen=tcp/127.0.0.1:{port}"])
    node = open_zenoh_node(cfg)
    try:
        s = zenoh_source(cfg, node, time.monotonic)
        with s, ZenohSender("zenoh:teleop/b/target", session="A",
                            endpoints=Endpoints(connect=(f"tcp/127.0.0.1:{port}",))) as tx:
            assert tx.matched
            rel = dict(mode="relative")
            data = [payload("A", 0, p=[0.3, 0.0, 0.4]),                 # |p| = 0.5: accepted
                    payload("A", 1, p=[0.3, 0.0, 0.41]),                # out-of-range
                    payload("A", 2, p=[-1e300, 0.0, 0.0]),              # out-of-range
                    payload("A", 3, p=[40.0, 0.0, 0.0], **rel),         # engages at 40 m (its own frame)
                    payload("A", 4, p=[40.4, 0.3, 0.0], **rel),         # offset 0.5: accepted
                    payload("A", 5, p=[40.0, 0.0, -0.51], **rel),       # offset 0.51: out-of-range
                    payload("A", 6, p=[1e160, 0.0, 0.0], **rel)]        # out-of-range
            send_paced(tx, s, data)
            got = drain(s, len(data))
            c = s.counters
            assert c.rejected == dict.fromkeys(REJECT_REASONS, 0) | {"out-of-range": 4}
            assert c.accepted == 3 and c.consistent() and c.kernel_drops == 0
            assert (got[-1].seq, list(got[-1].position_m)) == (4, [40.4, 0.3, 0.0])
    finally:
        node.close()


def test_sender_without_a_run_warns_and_does_not_block():
    port = free_tcp_port()  # nobody listens there
    with pytest.warns(UserWarning, match="no subscriber"):
        tx = ZenohSender("zenoh:teleop/none/target", endpoints=Endpoints(connect=(f"tcp/127.0.0.1:{port}",)),
                         wait_s=0.2)
    with tx:
        tx.send_target(0, 0.0, [0.3, 0, 0.5], [0, 0, 0, 1])
        assert not tx.matched


def test_keyboard_mode_streams_over_zenoh(net, src):
    """`teleop stream --keyboard --to zenoh:KEY` in a real pty: keys move the target, quitting releases."""
    from test_keyboard import START_P, STEP_M, WAIT_S, PtyChild, Receiver, _result

    connect = net[1].connect
    code = ("import json, sys\nfrom teleop.net.keyboard import run_keyboard\nfrom teleop.net.session import Endpoints\n"
            f"r = run_keyboard('zenoh:teleop/t/target', endpoints=Endpoints(connect={connect!r}), "
            f"start_position={START_P!r}, step_m={STEP_M!r}, max_duration_s=30.0)\n"
            "sys.stdout.write('RESULT ' + json.dumps(r) + '\\n')\n")
    rx = Receiver(src)
    child = PtyChild(code)
    try:
        assert child.wait_output("space engage"), child.output
        assert rx.wait_for(lambda t: True) is not None, child.output
        child.write("ww ")
        moved = rx.wait_for(lambda t: t.engaged and abs(t.position_m[0] - (START_P[0] + 2 * STEP_M)) < 1e-9)
        assert moved is not None, child.output
        child.write("q")
        assert child.proc.wait(timeout=WAIT_S) == 0, child.output
        assert child.wait_output("RESULT "), child.output
        result = _result(child.output)
        last = rx.wait_for(lambda t: t.seq == result["last_seq"])
    finally:
        child.close()
    assert last is not None and last.engaged is False and last.mode == "relative"
    c = src.counters
    assert c.rejected_total == 0 and c.kernel_drops == 0 and c.read == result["sent"] == result["last_seq"] + 1
    assert {t.session for t in rx.targets} == {result["session"]} and result["send_errors"] == 0


# ============================================================================ the state publisher, in process
def test_state_sink_decimates_carries_the_window_and_ends_with_a_final_state(tmp_path):
    port = free_tcp_port()
    node = ZenohNode(Endpoints(listen=(f"tcp/127.0.0.1:{port}",)))
    watcher = open_session(Endpoints(connect=(f"tcp/127.0.0.1:{port}",)))
    got = []
    sub = watcher.declare_subscriber("teleop/s/state", zenoh.handlers.FifoChannel(1000))
    meta = {"joint_names": [f"j{i}" for i in range(7)], "nq": 7, "nv": 7, "rate_hz": 1000.0}
    try:
        sink = ZenohStateSink(tmp_path, meta, connect=node.writer_endpoint, key="teleop/s/state", every=10,
                              run_id="r1")
        t_end = time.monotonic() + 10
        while not sink._pub.matching_status.matching and time.monotonic() < t_end:  # the subscription has reached it
            time.sleep(0.01)
        rows = np.repeat(empty_row(7, 7)[None], 35)
        rows["tick"] = np.arange(35)
        rows["deadline_index"] = np.arange(35) + 2
        rows["q"] = np.arange(35)[:, None] * 0.01 + np.arange(7)
        rows["lateness_s"] = 1e-5
        rows["lateness_s"][17] = 3e-4
        rows["status"][13] = 9                  # a halt between two published ticks
        rows["has_target"][21], rows["seq"][21], rows["session"][21] = 1, 7, b"op"
        rows["recv_s"][21], rows["deadline_s"] = 0.5, np.arange(35) * 1e-3 + 1.0
        for i in range(0, 35, 7):               # batches that do not line up with the decimation
            sink.write(rows[i:i + 7])
        sink.close()
        t_end = time.monotonic() + 10
        while len(got) < 5 and time.monotonic() < t_end:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)
            else:
                got.append(decode_state(s.payload.to_bytes()))
    finally:
        sub.undeclare()
        watcher.close()
        node.close()
    assert [g["tick"] for g in got] == [0, 10, 20, 30, 34] and [g["final"] for g in got] == [False] * 4 + [True]
    assert [g["seq"] for g in got] == list(range(5)) and all(g["run"] == "r1" for g in got)
    assert got[1]["joints"]["position"] == rows["q"][10].tolist() and got[1]["joints"]["name"][0] == "j0"
    assert got[2]["status"]["worst_code"] == 9 and got[2]["status"]["worst_label"] == "halted"
    assert got[2]["status"]["code"] == 0 and got[3]["status"]["worst_code"] == 0
    assert got[2]["loop"]["lateness_max_s"] == 3e-4 and got[2]["loop"]["window_ticks"] == 10
    assert got[0]["loop"]["missed_deadlines"] == 2 and got[0]["input"] is None
    assert got[3]["input"] == {"session": "op", "seq": 7, "engaged": False,
                               "age_s": pytest.approx(float(rows["deadline_s"][30]) - 0.5, abs=0)}
    assert got[1]["reference"] is None and got[1]["error"]["pos_m"] is None  # NaN is null


# ============================================================================ real processes
def _start_run(port, out, *extra, key="teleop/e2e/target", listen=True):
    at = ["--set", f"zenoh.listen=tcp/127.0.0.1:{port}"] if listen else []
    proc = subprocess.Popen(TELEOP + ["run", "--source", f"zenoh:{key}", *at, "--duration", "0", "--json", "--out",
                                      str(out), "--set", "record.rerun=false", "--set", "loop.realtime=false", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_first_tick(proc)
    return proc


def _stop(proc, timeout=120) -> dict:
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


def _stream(port, key, *args) -> dict:
    out = subprocess.run(TELEOP + ["stream", "--to", f"zenoh:{key}", "--connect", f"tcp/127.0.0.1:{port}", "--json",
                                   *args], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _mcap_by_stamp(path, topic):
    with open(path, "rb") as f:
        return {m.log_time: msg for _, _, m, msg in make_reader(f, decoder_factories=[DecoderFactory()])
                .iter_decoded_messages(topics=[topic])}


def test_stream_watch_and_bad_payloads_end_to_end(tmp_path):
    port = free_tcp_port()
    key = "teleop/e2e/target"
    run = _start_run(port, tmp_path / "run")
    watch = subprocess.Popen(TELEOP + ["watch", "zenoh:teleop/e2e", "--connect", f"tcp/127.0.0.1:{port}", "--raw",
                                       "--until-final", "--duration", "120"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "teleop watch: teleop/e2e/state" in watch.stderr.readline()
        sent = _stream(port, key, "--trajectory", "circle", "--radius", "0.03", "--rate", "60", "--duration", "1.5",
                       "--mode", "relative")
        with ZenohSender(f"zenoh:{key}", session="good", endpoints=Endpoints(connect=(f"tcp/127.0.0.1:{port}",))) as tx:
            assert tx.matched
            bad = {"oversized": b"{" + b" " * 5000 + b"}", "malformed": b"{not json",
                   "version": payload("good", 1, v=2), "non-finite": payload("good", 1).replace(b"[0.3, ", b"[NaN, "),
                   "bad-quaternion": payload("good", 1, q=[0, 0, 0, 0]),
                   "out-of-range": payload("good", 1, mode="relative", p=[1e160, 0.0, 0.0])}
            good = [payload("good", k, mode="relative", p=[0.0, 0.0, 0.0]) for k in (5, 5, 4)]  # ok, duplicate, stale
            for data in [*bad.values(), *good]:
                tx.send(data)
                time.sleep(0.005)  # no burst: the sender drops under congestion
        time.sleep(0.5)
    finally:
        s = _stop(run)
        raw, werr = watch.communicate(timeout=60)
    src = s["source"]
    check_accounting(src, sent["sent"] + len(bad) + 3)  # read + queue drops == sent; both identities
    assert src["kernel_drops"] == 0 and src["accepted"] == sent["sent"] + 1 and src["session_changes"] == 1
    assert s["faults"] == 0
    for reason in list(bad) + ["duplicate", "stale-seq"]:
        assert src["rejected"][reason] == 1, reason
    assert sum(src["rejected"].values()) == len(bad) + 2
    # applied: every returned target is an input of the log, and the arm tracked them
    log = load_log(tmp_path / "run")
    assert len(log.inputs) == src["returned"] and s["events"]["resume"] >= 1
    assert sum(log.ctl_mode == 0) > 0 and np.ptp(log.ee_p, axis=0).max() > 0.01
    check_every_tick(log, Robot.from_urdf_string(log.urdf_text, "ee"))
    # the watcher's states: decimated every 10th tick, and their joint states are the MCAP's at the same ticks
    assert watch.returncode == 0, werr
    states = [decode_state(line.encode()) for line in raw.splitlines() if line.strip()]
    assert len(states) > 20 and states[-1]["final"] and states[-1]["tick"] == s["ticks"] - 1
    mcap = tmp_path / "run" / "run.mcap"
    js, cmd, tick = (_mcap_by_stamp(mcap, t) for t in ("/joint_states", "/joint_command", "/teleop/tick"))
    for st in states:
        assert st["tick"] % 10 == 0 or st["final"]
        m = js[st["stamp_ns"]]
        assert tick[st["stamp_ns"]].tick == st["tick"]
        assert list(m.name) == st["joints"]["name"]
        assert list(m.position) == st["joints"]["position"]  # bit for bit (JSON floats are reprs)
        assert list(cmd[st["stamp_ns"]].position) == st["joints"]["command"]
        assert list(cmd[st["stamp_ns"]].velocity) == st["joints"]["velocity"]
    seqs = [x["seq"] for x in states]  # states are best effort (congestion drops them): in order, none twice
    assert seqs == sorted(set(seqs))


@pytest.mark.parametrize("transport", ["udp", "zenoh"])
def test_sender_restart_hold_halt_resume_as_over_udp(tmp_path, transport):
    """A sender streams, disappears (its process ends), and a new one (a new session id) takes over; a late
    payload of the old session comes after it. The run holds, halts, resumes and halts again by the same
    rules on both transports: every tick's mode re-derived from the log (test_reliability.check_modes)."""
    out = tmp_path / "run"
    if transport == "zenoh":
        port = free_tcp_port()
        key = "teleop/restart/target"
        run = _start_run(port, out, key=key)
        to, extra = f"zenoh:{key}", ["--connect", f"tcp/127.0.0.1:{port}"]
    else:

        port = free_udp_port()
        run = subprocess.Popen(TELEOP + ["run", "--source", f"udp://127.0.0.1:{port}", "--duration", "0", "--json",
                                         "--out", str(out), "--set", "record.rerun=false", "--set",
                                         "loop.realtime=false"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while "first tick" not in (line := run.stderr.readline()) and line:
            pass
        to, extra = f"udp://127.0.0.1:{port}", []

    def stream() -> dict:
        res = subprocess.run(TELEOP + ["stream", "--to", to, *extra, "--json", "--trajectory", "circle", "--radius",
                                       "0.03", "--rate", "100", "--duration", "0.6", "--mode", "relative"],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        return json.loads(res.stdout)

    try:
        first = stream()
        time.sleep(0.8)  # gone: longer than halt_after_s (0.5 s)
        second = stream()  # back, with a new session id
        late = payload(first["session"], 10_000, mode="relative")
        if transport == "zenoh":
            ep = Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
            with ZenohSender(to, session=first["session"], endpoints=ep) as t:
                t.send(late)
        else:
            with UdpSender(to) as t:
                t.send(late)
        time.sleep(0.8)  # gone again: hold, then halt
    finally:
        s = _stop(run)
    assert second["session"] != first["session"]
    src = s["source"]
    check_accounting(src, first["sent"] + second["sent"] + 1)
    assert src["session_changes"] == 1 and src["rejected"]["wrong-session"] == 1
    assert src["accepted"] == first["sent"] + second["sent"]
    log = load_log(out)
    modes = check_modes(log)  # hold / halt / resume by the rules, on every tick
    tr = modes["transitions"]
    assert tr["resume"] >= 2 and tr["hold"] >= 2 and tr["halt"] >= 2, tr
    assert log.ctl_mode[-1] == 2 and s["events"]["halt"] >= 2
    sessions = [log.inputs[k].session for k in sorted(log.inputs)]
    assert sessions[0] == first["session"] and sessions[-1] == second["session"]
    check_every_tick(log, Robot.from_urdf_string(log.urdf_text, "ee"))


def test_two_arms_share_one_router(tmp_path):
    """Several arms on one zenoh network: one key prefix per arm, every run, sender and watcher connected to one
    router (here a zenoh session in router mode in this process); targets reach only their arm, one watcher
    sees both."""
    port = free_tcp_port()
    router = open_session(Endpoints(listen=(f"tcp/127.0.0.1:{port}",)), mode="router")
    at = ["--set", "zenoh.listen=", "--set", f"zenoh.connect=tcp/127.0.0.1:{port}"]
    runs, watch = {}, None
    try:
        for arm in ("left", "right"):
            runs[arm] = _start_run(port, tmp_path / arm, *at, key=f"teleop/{arm}/target", listen=False)
        watch = subprocess.Popen(TELEOP + ["watch", "zenoh:teleop/*", "--connect", f"tcp/127.0.0.1:{port}", "--json",
                                           "--until-final", "--duration", "120"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert "teleop watch: teleop/*/state" in watch.stderr.readline()
        sent = _stream(port, "teleop/right/target", "--duration", "0.5", "--rate", "60")
        time.sleep(0.3)
    finally:
        summaries = {arm: _stop(proc) for arm, proc in runs.items()}
        watched = json.loads(watch.communicate(timeout=60)[0]) if watch is not None else {}
        router.close()
    assert summaries["right"]["source"]["accepted"] == sent["sent"] and summaries["left"]["source"]["read"] == 0
    arms = {a["key"]: a for a in watched["arms"]}
    assert set(arms) == {"teleop/left/state", "teleop/right/state"}
    assert all(a["final"] and a["messages"] > 0 for a in arms.values())
    assert arms["teleop/left/state"]["runs"] == ["left"] and arms["teleop/right/state"]["runs"] == ["right"]


@pytest.mark.parametrize("args,needle", [
    (["--source", "zenoh:teleop/*/target"], "zenoh.target_key"),
    (["--source", "zenoh:teleop/x/target", "--set", "source.allow=127.0.0.1"], "source.allow"),
    (["--source", "zenoh:teleop/x/target", "--set", "zenoh.listen=7447"], "zenoh.listen"),
])
def test_bad_zenoh_run_input_exits_2(tmp_path, args, needle):
    res = subprocess.run(TELEOP + ["run", "--duration", "0.2", "--out", str(tmp_path / "run"), *args],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and needle in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


def test_a_taken_port_exits_2(tmp_path):
    port = free_tcp_port()
    holder = open_session(Endpoints(listen=(f"tcp/127.0.0.1:{port}",)))
    try:
        res = subprocess.run(TELEOP + ["run", "--source", "zenoh:teleop/x/target", "--duration", "0.2", "--set",
                                       f"zenoh.listen=tcp/127.0.0.1:{port}", "--out", str(tmp_path / "run")],
                             capture_output=True, text=True, timeout=60)
    finally:
        holder.close()
    assert res.returncode == 2 and "Address already in use" in res.stderr, res.stderr
    assert "first tick" not in res.stderr


def test_watch_without_a_run_exits_1():
    port = free_tcp_port()
    res = subprocess.run(TELEOP + ["watch", "zenoh:teleop/nobody", "--connect", f"tcp/127.0.0.1:{port}", "--duration",
                                   "0.5", "--json"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and json.loads(res.stdout)["arms"] == []


def test_bench_zenoh_smoke():
    """`teleop bench zenoh`'s code path, briefly: the transport variant and one live variant (no timing asserted)."""
    from teleop.bench.zenoh import bench_zenoh, format_zenoh_table

    d = bench_zenoh(duration_s=1.0, variants=("transport", "zenoh"), progress=False, realtime=False)
    t, z = d["variants"]["transport"], d["variants"]["zenoh"]
    assert t["received"] == t["sent"] == 2000
    src = z["source"]
    assert 0 < src["read"] <= z["targets_sent"] and src["rejected"] == dict.fromkeys(REJECT_REASONS, 0)
    assert z["targets_returned"] == src["returned"] and z["targets_measured"] > 0
    assert z["send_to_applied_us"]["n"] == z["targets_measured"]
    text = format_zenoh_table(d)
    assert "transport" in text and "zenoh " in text and "goal" in text
