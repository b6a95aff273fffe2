"""The MCAP layout teleop writes (teleop.record.mcap_sink) and reads (teleop.record.mcap_reader, teleop.info),
in one place: the magic, the opcodes, the record layouts, the compression names, the chunk checksum, teleop's
channels and the encoding of its metadata values.

A record is an opcode (u8), the body's length (u64: 9 bytes) and the body; strings are a u32 length and UTF-8
bytes, string maps a u32 byte length and (key, value) strings, little-endian throughout (mcap.dev/spec). The
builders below write the records the sink writes; the parsers read the bodies the readers read (a string is
decoded with invalid bytes replaced). A Message record's header (opcode, length, channel u16, sequence u32,
log time u64, publish time u64) is 31 bytes (MSG_HEADER, MESSAGE_HEADER as a numpy dtype); a Chunk's body
starts with its start and end times (u64), its uncompressed size (u64) and CRC-32 (u32, 0: none), then the
compression name (a string: "", "zstd" or "lz4") and the compressed records (u64 length, bytes), which are
followed in the file by the chunk's Message Index records (channel u16, then (log time, offset) u64 pairs).
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

FORMAT = "teleop-mcap/1"   # the "format" entry of the "teleop" metadata
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS, OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
OP_METADATA_INDEX, OP_DATA_END, OP_SUMMARY_OFFSET = 0x0D, 0x0F, 0x0E
OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x09, 0x0A   # (teleop writes none)
MSG_HEADER = 31            # opcode u8, length u64, channel u16, sequence u32, log_time u64, publish_time u64
MESSAGE_HEADER = np.dtype([("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                           ("pub", "<u8")])  # packed: 31 bytes
assert MESSAGE_HEADER.itemsize == MSG_HEADER

# chunk compressions ("": none); the sink writes zstd by default (level 1)
NONE, ZSTD, LZ4 = "", "zstd", "lz4"
PROFILE = "ros2"           # the Header record's profile
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"

# teleop's channels, (topic, schema name): the order here is the channel id order and the order within a tick
PER_TICK = (("/teleop/tick", "teleop_msgs/msg/Tick"),
            ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/joint_command", "sensor_msgs/msg/JointState"),
            ("/ee_pose", "geometry_msgs/msg/PoseStamped"),
            ("/reference_pose", "geometry_msgs/msg/PoseStamped"),
            ("/ik/error", "geometry_msgs/msg/TwistStamped"))
SPARSE = (("/target_pose", "geometry_msgs/msg/PoseStamped"),
          ("/teleop/input", "teleop_msgs/msg/Input"),
          ("/tf", "tf2_msgs/msg/TFMessage"))
ONCE = (("/robot_description", "std_msgs/msg/String"),
        ("/tf_static", "tf2_msgs/msg/TFMessage"))
CHANNELS = PER_TICK + SPARSE + ONCE
SCHEMAS = dict(CHANNELS)   # {topic: schema name}
PER_TICK_TOPICS = tuple(t for t, _ in PER_TICK)
TICK_TOPIC = "/teleop/tick"
INPUT_TOPIC = "/teleop/input"
URDF_TOPIC = "/robot_description"


# ------------------------------------------------------------------------------------- chunk checksum
def _fast_crc32():
    """zlib.crc32, or the kernel's carry-less-multiplication CRC-32 (the same values, ~3x faster than the
    distribution's zlib) where the kernel is built and the CPU has PCLMULQDQ."""
    try:
        from teleop.ik import kernel as kernel_mod
        if kernel_mod.available() and getattr(kernel_mod._kernel, "CRC32_CLMUL", False):
            return kernel_mod._kernel.crc32
    except ImportError:  # pragma: no cover - a broken install: the numpy path
        pass
    return zlib.crc32


crc32 = _fast_crc32()  # chunk checksums, written by the sink and checked by the readers


# ------------------------------------------------------------------------------------- metadata values
def meta_json(v) -> str:
    """Every metadata value is a JSON text (strings quoted), so a reader never has to guess a type."""
    return json.dumps(v, sort_keys=True, default=str)


def json_values(d: dict[str, str]) -> dict:
    """Metadata values are JSON texts (meta_json); a value that is not stays a string."""
    out = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


# ------------------------------------------------------------------------------------- writing records
def record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def encode_str(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def encode_bytes4(b: bytes) -> bytes:
    return struct.pack("<I", len(b)) + b


def encode_map_ss(d: dict[str, str]) -> bytes:
    body = b"".join(encode_str(k) + encode_str(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def header_record(profile: str, library: str) -> bytes:
    return record(OP_HEADER, encode_str(profile) + encode_str(library))


def schema_record(sid: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(OP_SCHEMA, struct.pack("<H", sid) + encode_str(name) + encode_str(encoding) + encode_bytes4(data))


def channel_record(cid: int, sid: int, topic: str, encoding: str, metadata: dict[str, str]) -> bytes:
    return record(OP_CHANNEL, struct.pack("<HH", cid, sid) + encode_str(topic) + encode_str(encoding)
                  + encode_map_ss(metadata))


def metadata_record(name: str, data: dict[str, str]) -> bytes:
    return record(OP_METADATA, encode_str(name) + encode_map_ss(data))


def message_index_record(cid: int, log_times: np.ndarray, offsets: np.ndarray) -> bytes:
    entries = np.empty((len(log_times), 2), "<u8")
    entries[:, 0] = log_times
    entries[:, 1] = offsets
    body = entries.tobytes()
    return record(OP_MESSAGE_INDEX, struct.pack("<HI", cid, len(body)) + body)


def message_record(cid: int, seq: int, log_time: int, data: bytes) -> bytes:
    return record(OP_MESSAGE, struct.pack("<HIQQ", cid, seq, log_time, log_time) + data)


def chunk_head(t_start: int, t_end: int, usize: int, crc: int, compression: str, csize: int) -> bytes:
    """A Chunk record up to its compressed records (csize bytes, which follow it)."""
    comp = encode_str(compression)
    body_len = 8 + 8 + 8 + 4 + len(comp) + 8 + csize
    return struct.pack("<BQQQQI", OP_CHUNK, body_len, t_start, t_end, usize, crc) + comp + struct.pack("<Q", csize)


def data_end_record() -> bytes:
    return record(OP_DATA_END, struct.pack("<I", 0))  # (no data section CRC)


def statistics_record(messages: int, schemas: int, channels: int, metadata: int, chunks: int, t_start: int,
                      t_end: int, counts: dict[int, int]) -> bytes:
    """The Statistics record (no attachments); counts: {channel id: messages}."""
    body = struct.pack("<QHIIIIQQ", messages, schemas, channels, 0, metadata, chunks, t_start, t_end)
    counts_b = b"".join(struct.pack("<HQ", cid, c) for cid, c in sorted(counts.items()))
    return record(OP_STATISTICS, body + struct.pack("<I", len(counts_b)) + counts_b)


def chunk_index_record(t0: int, t1: int, start: int, length: int, index_offsets: dict[int, int], index_len: int,
                       compression: str, csize: int, usize: int) -> bytes:
    """A Chunk Index record: the chunk's times, its position and length in the file, the offsets of its message
    indexes {channel id: offset} and their total length, its compression, compressed and uncompressed sizes."""
    offb = b"".join(struct.pack("<HQ", cid, o) for cid, o in index_offsets.items())
    return record(OP_CHUNK_INDEX, struct.pack("<QQQQ", t0, t1, start, length) + struct.pack("<I", len(offb))
                  + offb + struct.pack("<Q", index_len) + encode_str(compression) + struct.pack("<QQ", csize, usize))


def metadata_index_record(offset: int, length: int, name: str) -> bytes:
    return record(OP_METADATA_INDEX, struct.pack("<QQ", offset, length) + encode_str(name))


def summary_and_footer(groups: list[tuple[int, list[bytes]]], summary_start: int) -> bytes:
    """The summary section (the groups' records, a group per opcode, empty ones left out), its Summary Offset
    records, the Footer (with the CRC-32 of the summary) and the closing magic; summary_start: the file offset
    the summary starts at."""
    summary, offsets = [], []
    pos = summary_start
    for op, recs in groups:
        if not recs:
            continue
        blob = b"".join(recs)
        offsets.append(record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, pos, len(blob))))
        summary.append(blob)
        pos += len(blob)
    summary_offset_start = pos
    summary_data = b"".join(summary + offsets)
    footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)
    crc = zlib.crc32(footer_head, zlib.crc32(summary_data))
    return b"".join([summary_data, footer_head, struct.pack("<I", crc), MAGIC])


# ------------------------------------------------------------------------------------- reading records
def parse_str(mv, pos: int) -> tuple[str, int]:
    """(the string at pos, the position after it)."""
    (n,) = struct.unpack_from("<I", mv, pos)
    return bytes(mv[pos + 4:pos + 4 + n]).decode("utf-8", "replace"), pos + 4 + n


def parse_header(body) -> tuple[str, str]:
    """A Header record's (profile, library)."""
    profile, p = parse_str(body, 0)
    library, _ = parse_str(body, p)
    return profile, library


def parse_schema(body) -> tuple[int, str, str, bytes]:
    """A Schema record's (id, name, encoding, data)."""
    (sid,) = struct.unpack_from("<H", body, 0)
    name, p = parse_str(body, 2)
    enc, p = parse_str(body, p)
    (n,) = struct.unpack_from("<I", body, p)
    return sid, name, enc, bytes(body[p + 4:p + 4 + n])


def parse_channel(body) -> tuple[int, int, str, int]:
    """A Channel record's (id, schema id, topic, the position of its message encoding)."""
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = parse_str(body, 4)
    return cid, sid, topic, p


def parse_map(body, pos: int) -> tuple[dict[str, str], int]:
    """(the string map at pos, the position after it)."""
    (n,) = struct.unpack_from("<I", body, pos)
    end, p, d = pos + 4 + n, pos + 4, {}
    while p < end:
        k, p = parse_str(body, p)
        v, p = parse_str(body, p)
        d[k] = v
    return d, end


def parse_metadata(body) -> tuple[str, dict[str, str]]:
    """A Metadata record's (name, {key: value})."""
    name, p = parse_str(body, 0)
    return name, parse_map(body, p)[0]


def parse_channel_metadata(body) -> dict[str, str]:
    """A Channel record's metadata map."""
    _, _, _, p = parse_channel(body)
    _, p = parse_str(body, p)  # the message encoding
    return parse_map(body, p)[0]


def parse_chunk(body) -> tuple[int, int, int, int, str, object]:
    """A Chunk record's (start time, end time, uncompressed size, CRC, compression, compressed records: a view
    of body)."""
    t0, t1, usize, crc = struct.unpack_from("<QQQI", body, 0)
    compression, p = parse_str(body, 28)
    (n,) = struct.unpack_from("<Q", body, p)
    return t0, t1, usize, crc, compression, body[p + 8:p + 8 + n]


def parse_message_index(body) -> tuple[int, np.ndarray]:
    """A Message Index record's (channel id, (n, 2) uint64 (log time, offset) entries, a copy)."""
    cid, nbytes = struct.unpack_from("<HI", body, 0)
    return cid, np.frombuffer(bytes(body[6:6 + nbytes]), "<u8").reshape(-1, 2)


def parse_statistics(body) -> tuple[int, int, int, dict[int, int]]:
    """A Statistics record's (message count, message start time, message end time, {channel id: messages})."""
    messages, = struct.unpack_from("<Q", body, 0)
    t_start, t_end = struct.unpack_from("<QQ", body, 8 + 2 + 4 * 4)
    (n,) = struct.unpack_from("<I", body, 42)
    counts = {}
    for p in range(46, 46 + n, 10):
        cid, c = struct.unpack_from("<HQ", body, p)
        counts[cid] = c
    return messages, t_start, t_end, counts


def chunk_messages(data) -> tuple[dict[int, np.ndarray], int]:
    """The Message records of a chunk's (decompressed) records, walked one by one: ({channel id: (n, 2) uint64
    (log time, offset) entries, as its Message Index record holds them}, the end of the last whole record)."""
    found: dict[int, list[tuple[int, int]]] = {}
    pos, size = 0, len(data)
    while pos + 9 <= size:
        op, ln = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + ln > size:
            break
        if op == OP_MESSAGE and ln >= MSG_HEADER - 9:
            cid, _seq, log = struct.unpack_from("<HIQ", data, pos + 9)
            found.setdefault(cid, []).append((log, pos))
        pos += 9 + ln
    return {cid: np.array(e, "<u8").reshape(-1, 2) for cid, e in found.items()}, pos
