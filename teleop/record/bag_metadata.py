"""A run folder as a ROS 2 bag: ``RUN/metadata.yaml`` beside ``RUN/run.mcap``, and the QoS profiles of the channels.

    write_bag_metadata(run_dir, "run.mcap", CHANNELS, counts, start_ns, end_ns)   # McapSink.close does this
    write_from_mcap("logs/RUN/run.mcap")        # from a finalized file's summary (teleop info --repair)
    channel_metadata("/tf_static")              # {"offered_qos_profiles": "<YAML text>"}: a channel's metadata

``metadata.yaml`` is rosbag2's bag metadata (``rosbag2_bagfile_information``) in **version 9**, the version ROS 2
Jazzy's rosbag2 (0.26) writes (rosbag2_storage/yaml.hpp, bag_metadata.hpp), with its fields in its order:
version, storage_identifier (``mcap``), duration {nanoseconds} (last message time - first), starting_time
{nanoseconds_since_epoch} (the first message's log time; INT64_MAX when there is none, as rosbag2), message_count,
topics_with_message_count (every channel, in channel order, with its message count: topic_metadata {name, type,
serialization_format ``cdr``, offered_qos_profiles (a YAML list, version 9's form), type_description_hash (the
type's RIHS01 hash, teleop.record.type_hash; ``""`` for a type teleop does not log)}), compression_format and compression_mode (``""``: the chunks are compressed
inside the MCAP, which rosbag2 calls storage compression, not bag compression), relative_file_paths (the MCAP's
file name), files (one entry: path, starting_time, duration, message_count), custom_data (strings: teleop's
format and the writer) and ros_distro (``""``: no ROS distribution wrote it). The file is written to a temporary
name and renamed, so a reader never sees half of it.

QoS profiles (the offer a ROS 2 publisher would make, as rosbag2 records it; ``ros2 bag play`` republishes with
it): every topic reliable, keep-last with depth 10, volatile; ``/robot_description`` and ``/tf_static`` are
latched: reliable, keep-last with depth 1, transient-local (as robot_state_publisher and tf2's static broadcaster
offer them), so a node that subscribes after they were played still gets them. Deadline, lifespan and liveliness
lease are infinite ({sec: 9223372036, nsec: 854775807}, RMW_DURATION_INFINITE as rmw reports it), liveliness
automatic. Each MCAP channel's metadata carries the same list under ``offered_qos_profiles`` as YAML text, the
string rosbag2's MCAP storage writes (``serialize_rclcpp_qos_vector``: yaml-cpp's block style, no final newline),
and ``topic_type_hash``, the type's RIHS01 hash, as Jazzy's MCAP storage writes beside it.

``write_from_mcap`` takes each topic's QoS and hash from its channel's metadata (rosbags, for one, reads a topic
only when metadata.yaml and the channel agree): a log written before the channels carried any gets ``[]``.

The YAML is written here (a fixed structure: maps, lists, plain or JSON-quoted strings, integers, booleans).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from teleop.record.mcap_format import (FORMAT, MESSAGE_ENCODING, OP_CHANNEL, OP_SCHEMA, OP_STATISTICS, parse_channel,
                                       parse_channel_metadata, parse_schema, parse_statistics)
from teleop.record.mcap_reader import RecordVisitor, read_records
from teleop.record.type_hash import type_hash

FILENAME = "metadata.yaml"
VERSION = 9                # rosbag2's metadata version in ROS 2 Jazzy (rosbag2 0.26)
STORAGE = "mcap"
DEPTH, LATCHED_DEPTH = 10, 1
LATCHED_TOPICS = ("/robot_description", "/tf_static")
INFINITE = {"sec": 9223372036, "nsec": 854775807}   # RMW_DURATION_INFINITE
NO_TIME_NS = 2 ** 63 - 1   # rosbag2's starting_time of a bag without messages


# ------------------------------------------------------------------------------------------- QoS
def qos_profile(topic: str) -> dict:
    """The QoS profile offered on `topic` (version 9's form: policy names as strings)."""
    latched = topic in LATCHED_TOPICS
    return {"history": "keep_last", "depth": LATCHED_DEPTH if latched else DEPTH, "reliability": "reliable",
            "durability": "transient_local" if latched else "volatile", "deadline": dict(INFINITE),
            "lifespan": dict(INFINITE), "liveliness": "automatic", "liveliness_lease_duration": dict(INFINITE),
            "avoid_ros_namespace_conventions": False}


def qos_yaml(topic: str) -> str:
    """The channel metadata value ``offered_qos_profiles``: the list of profiles as YAML text."""
    return to_yaml([qos_profile(topic)]).rstrip("\n")


def type_description_hash(type_name: str) -> str:
    """The type's RIHS01 hash (teleop.record.type_hash) for the types teleop logs, "" for any other."""
    try:
        return type_hash(type_name)
    except (KeyError, ValueError):
        return ""


def channel_metadata(topic: str, type_name: str) -> dict[str, str]:
    """An MCAP channel's metadata, as rosbag2's MCAP storage writes it: the QoS offered, the type's hash."""
    return {"offered_qos_profiles": qos_yaml(topic), "topic_type_hash": type_description_hash(type_name)}


# ------------------------------------------------------------------------------------------- YAML
_PLAIN = re.compile(r"[A-Za-z_/][A-Za-z0-9_/.\-]*")
_RESERVED = {"true", "false", "null", "yes", "no", "on", "off", "y", "n"}


def _scalar(v) -> str:
    if v is None:
        return "~"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    s = str(v)
    return s if _PLAIN.fullmatch(s) and s.lower() not in _RESERVED else json.dumps(s)


def _lines(v, ind: int) -> list[str]:
    sp = " " * ind
    out: list[str] = []
    if isinstance(v, dict):
        for k, x in v.items():
            if isinstance(x, (dict, list)) and x:
                out.append(f"{sp}{_scalar(k)}:")
                out += _lines(x, ind + 2)
            elif isinstance(x, (dict, list)):
                out.append(f"{sp}{_scalar(k)}: {'{}' if isinstance(x, dict) else '[]'}")
            else:
                out.append(f"{sp}{_scalar(k)}: {_scalar(x)}")
        return out
    for x in v:  # a list
        if isinstance(x, (dict, list)) and x:
            sub = _lines(x, ind + 2)
            out.append(f"{sp}- {sub[0][ind + 2:]}")
            out += sub[1:]
        else:
            out.append(f"{sp}- {_scalar(x)}")
    return out


def to_yaml(v) -> str:
    """Block-style YAML of maps, lists and scalars (2-space indents, lists under their key indented)."""
    return "\n".join(_lines(v, 0)) + "\n"


# ------------------------------------------------------------------------------------------- metadata
def _topic_metadata(topic: str, type_name: str, meta: dict[str, str]) -> dict:
    """A topic's topic_metadata, from its channel's metadata (``meta``): rosbags, for one, reads a topic's
    messages only when metadata.yaml offers the QoS and hash its channel does. Our QoS text as the profile list;
    none (a log written before teleop offered any) as []; another text as it is (version 8's form)."""
    text = meta.get("offered_qos_profiles", "")
    qos = [qos_profile(topic)] if text == qos_yaml(topic) else (text or [])
    return {"name": topic, "type": type_name, "serialization_format": MESSAGE_ENCODING, "offered_qos_profiles": qos,
            "type_description_hash": meta.get("topic_type_hash", type_description_hash(type_name))}


def bag_metadata(file_name: str, channels, counts: dict[str, int], start_ns: int | None, end_ns: int | None,
                 custom: dict[str, str] | None = None, channel_meta: dict[str, dict[str, str]] | None = None) -> dict:
    """The ``metadata.yaml`` document: channels [(topic, type name)] in order, counts {topic: messages}, the first
    and last log time (ns since the epoch; None without messages), custom_data {str: str}, the channels' metadata
    {topic: {key: value}} (None: what teleop writes, channel_metadata's)."""
    total = int(sum(counts.get(t, 0) for t, _ in channels))
    start = NO_TIME_NS if not total or start_ns is None else int(start_ns)
    duration = 0 if not total or start_ns is None else int(end_ns) - int(start_ns)
    meta = channel_meta if channel_meta is not None else {t: channel_metadata(t, n) for t, n in channels}
    topics = [{"topic_metadata": _topic_metadata(t, name, meta.get(t, {})), "message_count": int(counts.get(t, 0))}
              for t, name in channels]
    span = {"starting_time": {"nanoseconds_since_epoch": start}, "duration": {"nanoseconds": duration}}
    return {"rosbag2_bagfile_information": {
        "version": VERSION, "storage_identifier": STORAGE, "duration": span["duration"],
        "starting_time": span["starting_time"], "message_count": total, "topics_with_message_count": topics,
        "compression_format": "", "compression_mode": "", "relative_file_paths": [file_name],
        "files": [{"path": file_name, **span, "message_count": total}],
        "custom_data": {"teleop_format": FORMAT, **(custom or {})}, "ros_distro": ""}}


def write_bag_metadata(run_dir, file_name: str, channels, counts: dict[str, int], start_ns: int | None,
                       end_ns: int | None, custom: dict[str, str] | None = None,
                       channel_meta: dict[str, dict[str, str]] | None = None) -> Path:
    """Write RUN/metadata.yaml (bag_metadata's arguments), atomically; returns its path. Raises OSError."""
    path = Path(run_dir) / FILENAME
    tmp = path.with_name(FILENAME + ".tmp")
    doc = bag_metadata(file_name, channels, counts, start_ns, end_ns, custom, channel_meta)
    tmp.write_text(to_yaml(doc), "utf-8")
    os.replace(tmp, path)
    return path


class _Summary(RecordVisitor):
    """The schemas, channels and Statistics of a finalized MCAP (read_records' hooks; the chunks are not read)."""

    def __init__(self):
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, tuple[str, int, dict[str, str]]] = {}
        self.stats: tuple | None = None

    def _start_chunk(self, body):
        return None

    def _last_chunk(self, chunk, indexes) -> None:
        pass

    def _record(self, op: int, body) -> None:
        if op == OP_SCHEMA:
            sid, name, _, _ = parse_schema(body)
            self.schemas[sid] = name
        elif op == OP_CHANNEL:
            cid, sid, topic, _ = parse_channel(body)
            self.channels[cid] = (topic, sid, parse_channel_metadata(body))
        elif op == OP_STATISTICS:
            self.stats = parse_statistics(body)


def read_summary(mcap_path) -> tuple[list[tuple[str, str]], dict[str, int], int | None, int | None, dict]:
    """(channels [(topic, type name)] in channel id order, counts {topic: messages}, first and last log time, the
    channels' metadata {topic: {key: value}}) from a finalized MCAP's summary (its Statistics record); ValueError
    for a file that is not finalized or has no statistics."""
    sm = _Summary()
    read_records(mcap_path, sm, error=ValueError)
    if not sm.finalized or sm.stats is None:
        raise ValueError(f"{mcap_path}: not a finalized MCAP with statistics (teleop info --repair finalizes a cut file)")
    messages, t0, t1, per_cid = sm.stats
    channels = [(sm.channels[c][0], sm.schemas.get(sm.channels[c][1], "")) for c in sorted(sm.channels)]
    counts = {sm.channels[c][0]: n for c, n in per_cid.items() if c in sm.channels}
    meta = {topic: m for topic, _, m in sm.channels.values()}
    return channels, counts, (t0 if messages else None), (t1 if messages else None), meta


def write_from_mcap(mcap_path, custom: dict[str, str] | None = None) -> Path:
    """(Re)write metadata.yaml beside a finalized MCAP from its summary (read_summary); returns its path."""
    mcap_path = Path(mcap_path)
    channels, counts, t0, t1, meta = read_summary(mcap_path)
    return write_bag_metadata(mcap_path.parent, mcap_path.name, channels, counts, t0, t1, custom, meta)
