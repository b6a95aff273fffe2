"""Run folders that ROS 2 tools open as bags (issue 20), read with rosbags (a reader we did not write): a fresh
`teleop run --out` folder, the same cut mid-way and repaired by `teleop info --repair`, and the folders `replay
--out` and `compare --out` write. Every message of every topic is deserialized with the ROS 2 Jazzy and Humble
typestores, teleop_msgs registered from the shipped ros/teleop_msgs/msg/*.msg; counts and the time range are
checked against summary.json, metadata.yaml and the MCAP's own summary."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import NO_RT
from helpers import TELEOP
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML

ROOT = Path(__file__).resolve().parents[2]
MSG_DIR = ROOT / "ros" / "teleop_msgs" / "msg"
PER_TICK = ("/teleop/tick", "/joint_states", "/joint_command", "/ee_pose", "/reference_pose", "/ik/error")
LATCHED = ("/robot_description", "/tf_static")


def _typestore(store):
    ts = get_typestore(store)
    for name in ("Tick", "Input"):
        ts.register(get_types_from_msg((MSG_DIR / f"{name}.msg").read_text(), f"teleop_msgs/msg/{name}"))
    return ts


STORES = {s: _typestore(s) for s in (Stores.ROS2_JAZZY, Stores.ROS2_HUMBLE)}


def _teleop(*args, timeout=180):
    r = subprocess.run(TELEOP + list(args), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    return r.stdout


def _bag_yaml(folder: Path) -> dict:
    return YAML(typ="safe").load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


def _mcap_stats(folder: Path):
    with open(folder / "run.mcap", "rb") as f:
        s = make_reader(f).get_summary()
    return {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}, s.statistics


def read_bag(folder: Path) -> dict:
    """Open the folder with AnyReader, deserialize every message with each ROS 2 typestore (and the bag's own
    schemas); re-serialized, each gives back its bytes; check it all against metadata.yaml and the MCAP summary; return counts, times, ticks and the QoS."""
    meta = _bag_yaml(folder)
    counts, times, ticks = {}, [], []
    with AnyReader([folder]) as rd:
        qos = {c.topic: c.ext.offered_qos_profiles for c in rd.connections}
        for c in rd.connections:  # metadata.yaml's type_description_hash: ROS 2 Jazzy's RIHS01 of the type
            assert c.digest == STORES[Stores.ROS2_JAZZY].hash_rihs01(c.msgtype), c.topic
        for c, t, raw in rd.messages():
            counts[c.topic] = counts.get(c.topic, 0) + 1
            times.append(t)
            for ts in STORES.values():  # and back to the same bytes: rosbags reads every field where we put it
                msg = ts.deserialize_cdr(raw, c.msgtype)
                assert bytes(ts.serialize_cdr(msg, c.msgtype)) == bytes(raw), c.topic
            rd.deserialize(raw, c.msgtype)  # with the schemas the bag embeds
            if c.topic == "/teleop/tick":
                ticks.append(msg.tick)
            assert msg.__msgtype__ == c.msgtype
        assert rd.message_count == len(times) == meta["message_count"] == meta["files"][0]["message_count"]
        assert rd.start_time == min(times) == meta["starting_time"]["nanoseconds_since_epoch"]
        assert rd.end_time == max(times) + 1 == rd.start_time + meta["duration"]["nanoseconds"] + 1
    listed = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    stats, st = _mcap_stats(folder)
    assert {k: v for k, v in listed.items() if v} == counts == stats
    assert (st.message_start_time, st.message_end_time) == (min(times), max(times))
    assert meta["relative_file_paths"] == ["run.mcap"] and meta["storage_identifier"] == "mcap"
    return {"counts": counts, "listed": listed, "ticks": ticks, "qos": qos, "start": min(times), "end": max(times)}


def _check_qos(qos: dict) -> None:
    for topic, profiles in qos.items():
        (q,) = profiles
        assert q.reliability.name == "RELIABLE" and q.history.name == "KEEP_LAST", topic
        assert q.durability.name == ("TRANSIENT_LOCAL" if topic in LATCHED else "VOLATILE"), topic


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("bag") / "run"
    s = json.loads(_teleop("run", *NO_RT, "--duration", "1.5", "--json", "--out", str(out)))
    return out, s


def test_fresh_run_folder_opens_as_a_bag(run_folder):
    folder, s = run_folder
    got = read_bag(folder)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["ticks"] == s["ticks"]
    for topic in PER_TICK:
        assert got["counts"][topic] == s["ticks"], topic
    assert got["counts"]["/teleop/input"] == got["counts"]["/target_pose"] == s["source"]["returned"]
    assert got["counts"]["/robot_description"] == got["counts"]["/tf_static"] == 1
    assert got["ticks"] == list(range(s["ticks"]))
    _check_qos(got["qos"])
    # the channels' own metadata (what `ros2 bag play` republishes with) parses to the same profiles
    with open(folder / "run.mcap", "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    for ch in channels:
        assert parse_qos(ch.metadata["offered_qos_profiles"]) == got["qos"][ch.topic], ch.topic


def test_cut_file_opens_as_a_bag_after_repair(run_folder, tmp_path):
    folder, s = run_folder
    cut = tmp_path / "cut"
    shutil.copytree(folder, cut)
    (cut / "metadata.yaml").unlink()
    mcap = cut / "run.mcap"
    os.truncate(mcap, mcap.stat().st_size // 2)
    with pytest.raises(FileNotFoundError):
        AnyReader([cut]).open()
    before = json.loads(_teleop("info", str(cut), "--json"))
    assert not before["finalized"]
    d = json.loads(_teleop("info", str(cut), "--repair", "--json"))
    r = d["repaired"]
    assert r["repaired"] and d["finalized"] and d["repair"]["messages"] == r["messages"]
    assert r["channels"] == {t: c["messages"] for t, c in before["channels"].items() if c["messages"]}
    got = read_bag(cut)
    assert got["counts"] == {k: v for k, v in r["channels"].items() if v}
    n = r["channels"]["/teleop/tick"]
    assert 0 < n < s["ticks"] and got["ticks"] == list(range(n))  # a prefix, contiguous, nothing garbled
    for topic in PER_TICK:
        assert got["counts"][topic] == n, topic
    assert got["start"] == r["start_ns"] and got["end"] == r["end_ns"]
    assert _bag_yaml(cut)["custom_data"]["recovered_from"] == "run.mcap.cut"
    _check_qos(got["qos"])


def test_replay_out_folder_opens_as_a_bag(run_folder, tmp_path):
    folder, s = run_folder
    out = tmp_path / "replay"
    _teleop("replay", str(folder), "--out", str(out), "--json")
    got = read_bag(out)
    assert got["counts"]["/teleop/tick"] == s["ticks"] and got["ticks"] == list(range(s["ticks"]))


def test_compare_out_folders_open_as_bags(tmp_path):
    out = tmp_path / "cmp"
    d = json.loads(_teleop("compare", "--source", "scripted:circle", "--methods", "dls", "--duration", "0.3",
                           "--settle", "0.1", "--json", "--out", str(out)))
    for name, folder in d["logs"].items():
        got = read_bag(Path(folder))
        assert got["counts"]["/teleop/tick"] == 300, name
