"""The ROS 2 type description hash (RIHS01, REP 2011) of the message types teleop logs, from their definitions.

    type_hash("sensor_msgs/msg/JointState")   # "RIHS01_<sha256 hex>", as ROS 2 Jazzy computes it

ROS 2 (Iron and later) names each message type's structure by a hash: SHA-256 of a JSON text of its type
description, the field names and types of the type and of every type it refers to; rosbag2 records it per topic
(``type_description_hash`` in metadata.yaml, ``topic_type_hash`` in the MCAP channel's metadata). The JSON is
``{"type_description": T, "referenced_type_descriptions": [R...]}`` (the referenced types sorted by name, each
once), a type ``{"type_name": "pkg/msg/Name", "fields": [{"name": ..., "type": {"type_id": ..., "capacity": ...,
"string_capacity": ..., "nested_type_name": ...}}]}``, written by json.dumps with its default separators; the type
ids are rosidl's type_description_interfaces/FieldType constants (a primitive's id, + 48 for an array, + 96 for a
bounded and + 144 for an unbounded sequence; 1 for a nested type). Comments, constants and default values do not
enter it. The definitions are teleop.record.cdr's (the schemas the MCAP embeds); tests/unit/test_bag_metadata.py
checks the hashes against rosbags' for Jazzy's own definitions and the shipped teleop_msgs.
"""

from __future__ import annotations

import hashlib
import json
import re

from teleop.record.cdr import MSGDEFS

FIELD_TYPE_IDS = {"nested": 1, "int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
                  "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "float128": 12, "char": 13, "bool": 15,
                  "byte": 16, "string": 17}
ARRAY, BOUNDED_SEQUENCE, UNBOUNDED_SEQUENCE = 48, 96, 144
_FIELD = re.compile(r"^\s*([A-Za-z_][\w/]*)(\[(<=)?(\d*)\])?\s+(\w+)\s*(#.*)?$")


def _full(name: str) -> str:
    """'std_msgs/Header' or 'std_msgs/msg/Header' -> 'std_msgs/msg/Header'."""
    pkg, *_, short = name.split("/")
    return f"{pkg}/msg/{short}"


def _fields(full: str) -> list[tuple[str, str, str, int]]:
    """(name, element type, array kind ("", "array", "bounded", "unbounded"), capacity) of each field."""
    pkg, _, short = full.split("/")
    out = []
    for line in MSGDEFS[f"{pkg}/{short}"].splitlines():
        if not line.strip() or line.lstrip().startswith("#") or "=" in line.split("#")[0]:
            continue  # comments; constants do not enter the hash
        m = _FIELD.match(line)
        if m is None:
            raise ValueError(f"{full}: cannot read the field {line!r}")
        typ, arr, bounded, size, name = m.group(1), m.group(2), m.group(3), m.group(4), m.group(5)
        kind = "" if not arr else ("unbounded" if not size else ("bounded" if bounded else "array"))
        out.append((name, typ, kind, int(size or 0)))
    return out


def _description(full: str, seen: dict[str, dict]) -> dict:
    fields = []
    for name, typ, kind, capacity in _fields(full):
        nested = "/" in typ
        tid = FIELD_TYPE_IDS["nested" if nested else typ]
        tid += {"": 0, "array": ARRAY, "bounded": BOUNDED_SEQUENCE, "unbounded": UNBOUNDED_SEQUENCE}[kind]
        sub = _full(typ) if nested else ""
        if nested and sub not in seen:
            seen[sub] = {}  # (recursion guard) filled below
            seen[sub] = _description(sub, seen)
        fields.append({"name": name, "type": {"type_id": tid, "capacity": capacity, "string_capacity": 0,
                                              "nested_type_name": sub}})
    return {"type_name": full, "fields": fields}


def type_hash(name: str) -> str:
    """RIHS01 of a type teleop logs ("pkg/msg/Name" or "pkg/Name"); see the module docstring."""
    full = _full(name)
    seen: dict[str, dict] = {}
    top = _description(full, seen)
    doc = {"type_description": top,
           "referenced_type_descriptions": [d for n, d in sorted(seen.items()) if n != full]}
    return "RIHS01_" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()
