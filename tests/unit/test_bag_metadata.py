"""A run folder as a ROS 2 bag, checked with tools we did not write (issue 20): the QoS profiles rosbags parses,
metadata.yaml as YAML and as rosbags' Reader opens it, the message package's .msg files against the schemas the MCAP
embeds (and against ROS 2's own definitions of the types they use), parsed by Jazzy's rosidl and by rosbags.
The run folders of `teleop run`, replay and a cut file after `teleop info --repair`: tests/e2e/test_ros2_bag.py."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from rosbags.interfaces import QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader as Bag2Reader
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.rosbag2.storage_mcap import McapReader as Bag2McapStorage
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from ruamel.yaml import YAML
from test_mcap_sink import make_rows, write_log

from teleop.info import info
from teleop.record import bag_metadata, cdr
from teleop.record.mcap_format import CHANNELS
from teleop.record.mcap_repair import repair
from teleop.record.type_hash import type_hash
from teleop.robot import Robot

ROOT = Path(__file__).resolve().parents[2]
MSG_DIR = ROOT / "ros" / "teleop_msgs" / "msg"
OUR_TYPES = {"teleop_msgs/msg/Tick": cdr.TICK_MSG, "teleop_msgs/msg/Input": cdr.INPUT_MSG}
RECORDING = ROOT / "tests" / "data" / "slow_circle" / "run.mcap"


def _yaml(text: str):
    return YAML(typ="safe").load(text)


# ------------------------------------------------------------------------------------------- QoS
def test_channel_qos_parses_with_rosbags_as_the_profiles_we_offer():
    for topic, _ in CHANNELS:
        text = bag_metadata.qos_yaml(topic)
        assert not text.endswith("\n")  # as yaml-cpp's Dump
        (q,) = parse_qos(text)
        latched = topic in ("/robot_description", "/tf_static")
        assert q.history == QosHistory.KEEP_LAST and q.depth == (1 if latched else 10)
        assert q.reliability == QosReliability.RELIABLE
        assert q.durability == (QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE)
        assert q.liveliness == QosLiveliness.AUTOMATIC and q.avoid_ros_namespace_conventions is False
        assert q.deadline == q.lifespan == q.liveliness_lease_duration == QosTime(9223372036, 854775807)
        # rosbags' own writer (version 9) dumps the parsed profile to the same structure we wrote
        assert dump_qos_v9([q]) == _yaml(text) == [bag_metadata.qos_profile(topic)]


# ------------------------------------------------------------------------------------------- YAML
@pytest.mark.parametrize("value", ["", "true", "No", "y", "on", "~", "null", "1", "0.5", "a: b", "- x", "#c", "ünï", "x\ny",
                                   'q"uote', "/teleop/tick", "teleop-mcap/1", "run.mcap", " lead"])
def test_yaml_strings_read_back_as_written(value):
    yaml = pytest.importorskip("yaml")  # PyYAML (installed with placo's dependencies): YAML 1.1, as yaml-cpp reads

    d = {"k": value, "l": [value, {"m": value}], "n": 2 ** 63 - 1, "b": False, "none": None, "e": {}, "f": []}
    text = bag_metadata.to_yaml(d)
    assert _yaml(text) == d == yaml.safe_load(text)


def test_metadata_document_reads_back_and_counts_add_up():
    counts = {t: i * 3 for i, (t, _) in enumerate(CHANNELS)}
    d = bag_metadata.bag_metadata("run.mcap", CHANNELS, counts, 1_000, 5_000, {"writer": "test"})
    assert _yaml(bag_metadata.to_yaml(d)) == d
    info = d["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == sum(counts.values()) == info["files"][0]["message_count"]
    assert info["duration"] == {"nanoseconds": 4_000} and info["starting_time"] == {"nanoseconds_since_epoch": 1_000}
    assert [t["topic_metadata"]["name"] for t in info["topics_with_message_count"]] == [t for t, _ in CHANNELS]
    empty = bag_metadata.bag_metadata("run.mcap", CHANNELS, {}, None, None)["rosbag2_bagfile_information"]
    assert empty["message_count"] == 0 and empty["starting_time"]["nanoseconds_since_epoch"] == 2 ** 63 - 1


@pytest.fixture(scope="module")
def arm7_folder(tmp_path_factory):
    robot = Robot.from_urdf(ROOT / "configs" / "robots" / "arm7.urdf", "ee")
    rows = make_rows(robot, 3000)
    folder = tmp_path_factory.mktemp("bag") / "run"
    write_log(folder, robot, rows)
    return folder, rows


def test_sink_folder_opens_with_rosbags_reader(arm7_folder):
    folder, rows = arm7_folder
    with Bag2Reader(folder) as bag:
        by_topic = {c.topic: c for c in bag.connections}
        assert set(by_topic) == {t for t, _ in CHANNELS}
        assert by_topic["/teleop/tick"].msgcount == len(rows)
        assert bag.message_count == sum(c.msgcount for c in bag.connections)
        assert bag.start_time == int(rows["stamp_ns"][0]) and bag.end_time == int(rows["stamp_ns"][-1]) + 1
        assert sum(1 for _ in bag.messages()) == bag.message_count
        for c in bag.connections:
            assert c.ext.offered_qos_profiles == parse_qos(bag_metadata.qos_yaml(c.topic)), c.topic
    # the channels' own metadata, as rosbags' MCAP storage reads it (what `ros2 bag play` uses)
    storage = Bag2McapStorage(folder / "run.mcap")
    storage.open()
    try:
        for c in storage.connections:
            assert c.ext.offered_qos_profiles == parse_qos(bag_metadata.qos_yaml(c.topic)), c.topic
    finally:
        storage.close()


def test_summary_of_the_sink_file_gives_the_metadata_the_sink_wrote(arm7_folder, tmp_path):
    folder, _ = arm7_folder
    written = (folder / "metadata.yaml").read_text()
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    bag_metadata.write_from_mcap(copy / "run.mcap", {"writer": "McapSink"})
    assert (copy / "metadata.yaml").read_text() == written


def test_repair_of_a_cut_sink_file(arm7_folder, tmp_path):
    folder, rows = arm7_folder
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    (copy / "metadata.yaml").unlink()
    mcap = copy / "run.mcap"
    os.truncate(mcap, mcap.stat().st_size * 2 // 3)
    with pytest.raises(ValueError, match="not a finalized MCAP"):
        bag_metadata.write_from_mcap(mcap)
    before = {t: c["messages"] for t, c in info(mcap)["channels"].items() if c["messages"]}
    r = repair(mcap)
    assert r["repaired"] and r["bad_chunks"] == 0 and (copy / "run.mcap.cut").exists()
    assert r["channels"] == before  # every message a reader finds in the cut file, the last whole chunk's too
    assert 0 < r["channels"]["/teleop/tick"] < len(rows)
    bag_metadata.write_from_mcap(mcap)
    with Bag2Reader(copy) as bag:
        ticks = [c for c in bag.connections if c.topic == "/teleop/tick"][0]
        assert ticks.msgcount == r["channels"]["/teleop/tick"]
        assert bag.message_count == r["messages"] == sum(1 for _ in bag.messages())
        assert bag.start_time == int(rows["stamp_ns"][0]) == r["start_ns"]
    assert repair(mcap) == {"path": str(mcap), "repaired": False}


def test_repair_of_a_file_cut_inside_its_summary(arm7_folder, tmp_path):
    folder, _ = arm7_folder
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    mcap = copy / "run.mcap"
    os.truncate(mcap, mcap.stat().st_size - 60)  # the footer and part of the summary offsets gone
    r = repair(mcap)
    assert r["repaired"] and r["skipped_records"] == 0
    bag_metadata.write_from_mcap(mcap, {"writer": "McapSink"})
    assert (copy / "metadata.yaml").read_text() == (folder / "metadata.yaml").read_text()
    whole, cut = info(folder), info(mcap)
    assert cut["channels"] == whole["channels"] and cut["recorder"] == whole["recorder"] and cut["repair"]


def test_a_kept_recording_becomes_a_bag(tmp_path):
    """A log written before metadata.yaml existed (no QoS in its channels): `teleop info --repair` writes one, with
    the QoS its channels offer (none)."""
    from teleop.info import repair as info_repair

    copy = tmp_path / "old"
    shutil.copytree(RECORDING.parent, copy)
    assert not (copy / "metadata.yaml").exists()
    r = info_repair(copy)
    assert not r["repaired"] and r["metadata_yaml"] == str(copy / "metadata.yaml")
    whole = {t: c["messages"] for t, c in info(copy)["channels"].items()}
    with Bag2Reader(copy) as bag:
        assert {c.topic: c.msgcount for c in bag.connections} == whole
        assert sum(1 for _ in bag.messages()) == sum(whole.values())
        for c in bag.connections:  # as its channels: none offered (rosbags reads a topic only when they agree)
            assert c.ext.offered_qos_profiles == [], c.topic


# ------------------------------------------------------------------------------------------- teleop_msgs
def _embedded_schemas(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return {s.name: s.data.decode() for s in make_reader(f).get_summary().schemas.values()}


@pytest.mark.parametrize("name", sorted(OUR_TYPES))
def test_msg_files_are_the_schemas_the_mcap_embeds(name, arm7_folder):
    shipped = (MSG_DIR / f"{name.split('/')[-1]}.msg").read_text()
    assert shipped == OUR_TYPES[name]                          # the code's definition
    head = cdr.schema_text(name).split("\n" + "=" * 80 + "\n")[0] + "\n"
    assert shipped == head
    for path in (arm7_folder[0] / "run.mcap", RECORDING):      # a fresh file and a kept recording
        assert _embedded_schemas(path)[name].startswith(shipped), path


def test_msg_files_parse_with_rosidl_and_rosbags_alike(tmp_path):
    from rosidl_adapter.msg import convert_msg_to_idl
    from rosidl_adapter.parser import parse_message_string

    for name in OUR_TYPES:
        short = name.split("/")[-1]
        text = (MSG_DIR / f"{short}.msg").read_text()
        spec = parse_message_string("teleop_msgs", short, text)
        ours = get_types_from_msg(text, name)[name][1]
        assert [f.name for f in spec.fields] == [n for n, _ in ours]
        assert convert_msg_to_idl(MSG_DIR.parent, "teleop_msgs", Path("msg") / f"{short}.msg", tmp_path).exists()


@pytest.mark.parametrize("store", [Stores.ROS2_JAZZY, Stores.ROS2_HUMBLE])
def test_embedded_standard_schemas_are_ros2s_own(store):
    """Every type the MCAP embeds, parsed from our schema text, hashes as the distribution's own definition."""
    ts = get_typestore(store)
    for _, name in CHANNELS:
        if name in OUR_TYPES:
            continue
        mine = get_typestore(Stores.EMPTY)
        text = cdr.schema_text(name)
        parts = text.split("=" * 80 + "\n")
        types = get_types_from_msg(parts[0], name)
        for dep in parts[1:]:
            head, body = dep.split("\n", 1)
            dep_name = head.removeprefix("MSG: ").replace("/", "/msg/", 1)
            types.update(get_types_from_msg(body, dep_name))
        mine.register(types)
        assert mine.hash_rihs01(name) == ts.hash_rihs01(name), name


@pytest.mark.parametrize("store", [Stores.ROS2_JAZZY, Stores.ROS2_HUMBLE])
def test_type_hashes_are_rosbags_rihs01(store, arm7_folder):
    """Our RIHS01 of every logged type = rosbags' of the distribution's own definition (ours: from the .msg);
    the same hashes in metadata.yaml and in the channels' topic_type_hash."""
    ts = get_typestore(store)
    for name in OUR_TYPES:
        ts.register(get_types_from_msg((MSG_DIR / f"{name.split('/')[-1]}.msg").read_text(), name))
    for _, name in CHANNELS:
        assert type_hash(name) == ts.hash_rihs01(name), name
    listed = _yaml((arm7_folder[0] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    from mcap.reader import make_reader

    with open(arm7_folder[0] / "run.mcap", "rb") as f:
        channels = {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}
    for t in listed["topics_with_message_count"]:
        tm = t["topic_metadata"]
        assert tm["type_description_hash"] == type_hash(tm["type"]) == channels[tm["name"]]["topic_type_hash"]
    assert bag_metadata.type_description_hash("pkg/msg/NotOurs") == ""


def test_teleop_msgs_register_in_the_ros2_typestores():
    for store in (Stores.ROS2_JAZZY, Stores.ROS2_HUMBLE):
        ts = get_typestore(store)
        for name in OUR_TYPES:
            ts.register(get_types_from_msg((MSG_DIR / f"{name.split('/')[-1]}.msg").read_text(), name))
        assert "goal" in ts.types["teleop_msgs/msg/Tick"].__dataclass_fields__
        assert "session" in ts.types["teleop_msgs/msg/Input"].__dataclass_fields__
