"""Finalizing a cut MCAP log (``teleop info --repair``): every whole chunk kept, a summary and a footer added.

    report = repair("logs/RUN/run.mcap")   # {"repaired": True, "chunks": ..., "messages": ..., ...}

A log whose writer died (SIGKILL, power loss) or that was cut short (a copy interrupted) is a valid MCAP prefix
(teleop.record.mcap_sink): it has no summary, so readers that need one (rosbags, ``ros2 bag``, indexed readers)
refuse it. ``repair`` reads it front to back (teleop.record.mcap_reader.read_records) and writes, in the same
layout as the sink: the Header, the Schema, Channel and Metadata records, every whole chunk whose records
decompress to their recorded size and CRC (copied byte for byte), each followed by its Message Index records
(those of the file when they are whole, else rebuilt by walking the chunk's records), then a ``repair`` Metadata
record (what was recovered), Data End, the summary (schemas, channels, statistics, chunk indexes, metadata
indexes) and the footer. What is lost is what no reader could use: the partial record at the cut, corrupt chunks
(counted), records outside chunks other than schemas, channels and metadata (counted; teleop writes none), and
what a file cut inside its summary holds of it (rebuilt).

The repaired file replaces ``run.mcap`` (written beside it, then renamed); the cut one is kept as
``run.mcap.cut``. A finalized file is left as it is (``repaired`` False). Errors: ValueError for a file that is
not an MCAP; OSError from the file system.
"""

from __future__ import annotations

import os
from pathlib import Path

from teleop.record.mcap_format import (MAGIC, OP_ATTACHMENT_INDEX, OP_CHANNEL, OP_CHUNK, OP_CHUNK_INDEX, OP_HEADER,
                                       OP_METADATA, OP_METADATA_INDEX, OP_SCHEMA, OP_STATISTICS, OP_SUMMARY_OFFSET,
                                       chunk_index_record, chunk_messages, crc32, data_end_record,
                                       message_index_record, meta_json, metadata_index_record, metadata_record,
                                       parse_channel, parse_chunk, parse_metadata, parse_schema, record,
                                       statistics_record, summary_and_footer)
from teleop.record.mcap_reader import RecordVisitor, decompress_chunk, read_records

CUT_SUFFIX = ".cut"
SUMMARY_OPS = (OP_STATISTICS, OP_CHUNK_INDEX, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_ATTACHMENT_INDEX)


class _Rewrite(RecordVisitor):
    """read_records' hooks writing the repaired file as the records come (see the module docstring)."""

    def __init__(self, out):
        self.out = out
        self.offset = 0
        self.schemas: dict[int, bytes] = {}
        self.channels: dict[int, bytes] = {}
        self.topics: dict[int, str] = {}
        self.metadata_index: list[tuple[int, int, str]] = []
        self.chunk_indexes: list[bytes] = []
        self.counts: dict[int, int] = {}
        self.t_start: int | None = None
        self.t_end = 0
        self.chunks = self.bad_chunks = self.skipped_records = 0

    def _write(self, b: bytes) -> int:
        at = self.offset
        self.out.write(b)
        self.offset += len(b)
        return at

    def _header(self, body) -> None:
        self._write(MAGIC)
        self._write(record(OP_HEADER, bytes(body)))

    def _record(self, op: int, body) -> None:
        """Schemas and channels the first time their id appears (the summary of a file cut inside it repeats
        them), every Metadata record; a cut summary's own records are left out, anything else is counted."""
        rec = record(op, bytes(body))
        if op == OP_SCHEMA:
            sid = parse_schema(body)[0]
            if sid not in self.schemas:
                self.schemas[sid] = rec
                self._write(rec)
        elif op == OP_CHANNEL:
            cid, _, topic, _ = parse_channel(body)
            if cid not in self.channels:
                self.channels[cid], self.topics[cid] = rec, topic
                self._write(rec)
        elif op == OP_METADATA:
            self.metadata_index.append((self._write(rec), len(rec), parse_metadata(body)[0]))
        elif op not in SUMMARY_OPS:
            self.skipped_records += 1

    def _chunk(self, body, indexes) -> None:
        self._keep(body, indexes)

    def _last_chunk(self, body, indexes) -> None:
        self._keep(body, None)  # its indexes may be cut short: rebuilt from its records

    def _keep(self, body, indexes) -> None:
        """A whole chunk: checked, copied, followed by its message indexes; a corrupt one is counted and left out."""
        t0, t1, usize, crc, compression, raw = parse_chunk(body)
        try:
            data = decompress_chunk(compression, bytes(raw), usize)
        except Exception:
            data = None
        if data is None or len(data) != usize or (crc and crc32(data) != crc):
            self.bad_chunks += 1
            return
        entries = chunk_messages(data)[0] if indexes is None else dict(indexes)
        start = self._write(record(OP_CHUNK, bytes(body)))
        length = self.offset - start
        index_offsets = {}
        for cid in sorted(entries):
            e = entries[cid]
            if not len(e):
                continue
            index_offsets[cid] = self._write(message_index_record(cid, e[:, 0], e[:, 1]))
            self.counts[cid] = self.counts.get(cid, 0) + len(e)
        self.chunk_indexes.append(chunk_index_record(t0, t1, start, length, index_offsets,
                                                     self.offset - start - length, compression, len(raw), usize))
        if any(len(e) for e in entries.values()):
            self.t_start = t0 if self.t_start is None else min(self.t_start, t0)
            self.t_end = max(self.t_end, t1)
        self.chunks += 1

    def finish(self, report: dict) -> None:
        """The "repair" metadata, Data End, the summary and the footer."""
        rec = metadata_record("repair", {k: meta_json(v) for k, v in report.items()})
        self.metadata_index.append((self._write(rec), len(rec), "repair"))
        self._write(data_end_record())
        stats = statistics_record(sum(self.counts.values()), len(self.schemas), len(self.channels),
                                  len(self.metadata_index), self.chunks, self.t_start or 0, self.t_end, self.counts)
        groups = [(OP_SCHEMA, list(self.schemas.values())), (OP_CHANNEL, list(self.channels.values())),
                  (OP_STATISTICS, [stats]), (OP_CHUNK_INDEX, self.chunk_indexes),
                  (OP_METADATA_INDEX, [metadata_index_record(o, n, name) for o, n, name in self.metadata_index])]
        self._write(summary_and_footer(groups, self.offset))


def repair(path) -> dict:
    """Finalize a cut MCAP log in place (see the module docstring); returns what was recovered: path, repaired
    (False: it was finalized), cut (where the cut file was kept), bytes_before, bytes_after, chunks, bad_chunks,
    messages, channels {topic: messages}, start_ns, end_ns, skipped_records."""
    path = Path(path)
    probe = RecordVisitor()
    read_records(path, probe, error=ValueError)  # (the chunks are not read)
    if probe.finalized:
        return {"path": str(path), "repaired": False}
    tmp = path.with_name(path.name + ".repair.tmp")
    cut = path.with_name(path.name + CUT_SUFFIX)
    size = path.stat().st_size
    with open(tmp, "wb") as out:
        rw = _Rewrite(out)
        read_records(path, rw, error=ValueError)
        if not rw.offset:
            raise ValueError(f"{path}: cut inside its Header record: nothing to recover")
        channels = {rw.topics.get(cid, str(cid)): n for cid, n in sorted(rw.counts.items())}
        report = {"repaired": True, "bytes_before": size, "chunks": rw.chunks, "bad_chunks": rw.bad_chunks,
                  "messages": sum(rw.counts.values()), "channels": channels, "start_ns": rw.t_start,
                  "end_ns": rw.t_end if rw.t_start is not None else None, "skipped_records": rw.skipped_records}
        rw.finish(report)
        out.flush()
        os.fsync(out.fileno())
    os.replace(path, cut)
    os.replace(tmp, path)
    return {"path": str(path), **report, "cut": str(cut), "bytes_after": rw.offset}
