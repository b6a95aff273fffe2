"""Reading teleop's MCAP logs: records front to back, and each channel's message payloads in bulk.

    rd = FastReader(path).read()          # or Reader(path): the reference reader
    rd.metadata["teleop"], rd.finalized, rd.truncated, rd.chunks, rd.bad_chunks
    ticks = rd.fixed("/teleop/tick", cdr.TickCodec(root))   # a record array, in file order (None: no channel)

``read_records(path, visitor)`` walks a file's records (memory-mapped) up to its footer or to its first
incomplete record (a file whose writer died: ``truncated`` when a partial record follows the last complete
one), handing the visitor each chunk with the Message Index records after it (read_records' hooks, below);
teleop.info's scan uses it too. The readers read every complete chunk up to the end of the file, so an
unfinalized file (possibly cut in the middle of a record) gives every message up to its last complete chunk.
A chunk is read through its Message Index records, or walked record by record when they may be incomplete
(the last chunk of an unfinalized file); a chunk that does not decompress, or whose size or CRC-32 is not
the recorded one, is counted in ``bad_chunks`` and skipped. Reader does this chunk by chunk: its results and
errors are the definition. FastReader decompresses the chunks in two threads into large buffers, locates each
channel's messages in a few numpy operations and gathers them at once; a file it would read otherwise than
Reader (an index pointing outside its chunk, ...) raises NotFast, and its reader (teleop.record.log.load_log)
reads it again with Reader. The errors are teleop.errors.ReplayError.
"""

from __future__ import annotations

import mmap
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard  # the chunks' default compression (lz4: imported when a chunk has it)

from teleop.errors import ReplayError
from teleop.record.mcap_format import (INPUT_TOPIC, LZ4, MAGIC, MSG_HEADER, NONE, OP_CHANNEL, OP_CHUNK, OP_DATA_END,
                                       OP_FOOTER, OP_HEADER, OP_MESSAGE, OP_MESSAGE_INDEX, OP_METADATA, OP_SCHEMA,
                                       PER_TICK_TOPICS, URDF_TOPIC, ZSTD, crc32, parse_channel, parse_chunk,
                                       parse_message_index, parse_metadata, parse_schema)

READ_TOPICS = PER_TICK_TOPICS + (INPUT_TOPIC, URDF_TOPIC)  # the channels the readers read by default
_WINDOW_BYTES = 64 << 20   # the fast reader's buffers of decompressed chunks (a 60 s, 1 kHz log: about one)


class RecordVisitor:
    """What read_records calls (see there); these do nothing."""

    finalized = False
    truncated = False

    def _header(self, body) -> None:
        """The Header record."""

    def _record(self, op: int, body) -> None:
        """A record outside chunks (Schema, Channel, Metadata, Message, ...)."""

    def _start_chunk(self, body):
        """At a Chunk record: what _chunk gets once its message indexes are read (here: the record itself)."""
        return body

    def _chunk(self, chunk, indexes: list | None) -> None:
        """A chunk (what _start_chunk gave) and its message indexes [(channel id, entries)], or None."""

    def _last_chunk(self, chunk, indexes: list) -> None:
        """A chunk the file ends after: its indexes may be cut short (here: walk its records)."""
        self._chunk(chunk, None)

    def _end(self) -> None:
        """After the last record."""

    def _close(self) -> None:
        """Before the file is closed (also after an error)."""


def read_records(path, visitor: RecordVisitor, error: type[Exception] = ReplayError) -> None:
    """Walk the file's records front to back (see the module docstring); ``error``: raised for a file that is not
    an MCAP. The visitor's hooks, in file order: ``_header(body)``; ``_record(op, body)`` for every other record
    outside chunks but the Message Indexes, Data End and Footer; ``_start_chunk(body)`` at a Chunk, and, once
    the record after its indexes shows they are complete, ``_chunk(started, [(channel id, (n, 2) uint64 (log
    time, offset) entries)] or None when it has none)``; ``_last_chunk(started, entries)`` for a chunk the file
    ends after (no record follows its indexes: they may be cut short); ``_end()`` after the last record and
    ``_close()`` before the file is closed (also after an error). It sets the visitor's ``finalized`` (a Footer
    followed by the magic) and ``truncated`` (a partial record at the end)."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise error(f"{path}: not an MCAP file")
        size = f.seek(0, 2)
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        mv = memoryview(mm)
        pos = len(MAGIC)
        pending = None            # (what _start_chunk gave, [(cid, entries)])
        while True:
            if pos + 9 > size:
                visitor.truncated = pos != size
                break
            op, ln = struct.unpack_from("<BQ", mv, pos)
            if pos + 9 + ln > size:
                visitor.truncated = True
                break
            body = mv[pos + 9:pos + 9 + ln]
            pos += 9 + ln
            if op == OP_MESSAGE_INDEX and pending is not None:
                pending[1].append(parse_message_index(body))
                continue
            if pending is not None:   # a record follows the chunk's indexes: they are complete
                visitor._chunk(pending[0], pending[1] or None)
                pending = None
            if op == OP_CHUNK:
                pending = (visitor._start_chunk(body), [])
            elif op == OP_FOOTER:
                visitor.finalized = bytes(mv[pos:pos + len(MAGIC)]) == MAGIC
                break
            elif op == OP_HEADER:
                visitor._header(body)
            elif op == OP_DATA_END:
                pass
            else:
                visitor._record(op, body)
        if pending is not None:  # the last chunk of an unfinalized file
            visitor._last_chunk(pending[0], pending[1])
        pending = body = None
        visitor._end()
        mv = None
    finally:
        visitor._close()
        try:
            mm.close()
        except BufferError:
            pass


def _gather(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """(n, width) uint8: buf[o : o + width] for each offset o; the kernel's memcpy loop when it is built, else
    numpy's fancy indexing (the same bytes)."""
    from teleop.ik import kernel as kernel_mod

    if kernel_mod.available():
        return kernel_mod._kernel.gather(buf, np.ascontiguousarray(offsets, np.int64), width)
    return buf[offsets[:, None] + np.arange(width)]


_tls = threading.local()


def decompress_chunk(compression: str, data: bytes, usize: int) -> bytes:
    """A chunk's records from its compressed bytes (a fresh decompressor each call)."""
    if compression == NONE:
        return data
    if compression == ZSTD:
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    if compression == LZ4:
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _decompress(compression: str, raw, usize: int) -> bytes:
    """decompress_chunk, with one ZstdDecompressor per thread, reused (it resets itself per call)."""
    if compression != ZSTD:
        return decompress_chunk(compression, raw, usize)
    d = getattr(_tls, "zstd", None)
    if d is None:
        d = _tls.zstd = zstandard.ZstdDecompressor()
    return d.decompress(raw, max_output_size=usize)


class Block:
    """Messages of one channel with one payload length: their order keys (file order) and payloads, either
    gathered (``payload``, (n, width) uint8) or where they lie: payload i is buf[starts[i]:starts[i] + width]."""

    __slots__ = ("keys", "width", "payload", "buf", "starts")

    def __init__(self, keys: np.ndarray, width: int, payload=None, buf=None, starts=None):
        self.keys, self.width, self.payload, self.buf, self.starts = keys, width, payload, buf, starts

    def payloads(self) -> np.ndarray:
        return self.payload if self.payload is not None else _gather(self.buf, self.starts, self.width)

    def span(self, offset: int, nbytes: int) -> np.ndarray:
        """(n, nbytes) uint8, C-contiguous, our own: bytes offset .. offset + nbytes of every payload."""
        if self.payload is not None:
            return self.payload if (offset, nbytes) == (0, self.width) else \
                np.ascontiguousarray(self.payload[:, offset:offset + nbytes])
        return _gather(self.buf, self.starts + offset, nbytes)


class Reader(RecordVisitor):
    """Schemas, channels, metadata and per-channel message payloads of an MCAP file (the messages of the
    channels named in ``topics``): the reference reader, chunk by chunk (FastReader reads well-formed files
    faster, with the same results)."""

    def __init__(self, path: Path, topics: tuple[str, ...] = READ_TOPICS):
        self.path = path
        self.topics = topics
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, int]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.blocks: dict[int, list[Block]] = {}
        self.finalized = self.truncated = False
        self.chunks = self.bad_chunks = 0
        self._order = 0

    # ------------------------------------------------------------------ records (read_records' hooks)
    def _record(self, op: int, body) -> None:
        if op == OP_SCHEMA:
            sid, name, enc, data = parse_schema(body)
            self.schemas[sid] = (name, enc, data)
        elif op == OP_CHANNEL:
            cid, sid, topic, _ = parse_channel(body)
            self.channels[cid] = (topic, sid)
        elif op == OP_METADATA:
            name, d = parse_metadata(body)
            self.metadata[name] = d
        elif op == OP_MESSAGE:  # a message outside any chunk (not ours, but legal); a copy of our own (writable)
            (cid,) = struct.unpack_from("<H", body, 0)
            data = np.frombuffer(bytearray(body[MSG_HEADER - 9:]), np.uint8)[None]
            self.blocks.setdefault(cid, []).append(Block(np.array([self._order], np.int64), data.shape[1], data))
            self._order += 1

    def _walk(self, data) -> dict[int, list[int]]:
        """The records of a chunk whose message indexes may be incomplete, one by one: message offsets per
        channel; the other records (schemas, channels, metadata) read as at the top level."""
        offs: dict[int, list[int]] = {}
        pos, size = 0, len(data)
        unpack = struct.unpack_from
        while pos + 9 <= size:
            op, ln = unpack("<BQ", data, pos)
            if pos + 9 + ln > size:
                break
            if op == OP_MESSAGE:
                (cid,) = unpack("<H", data, pos + 9)
                offs.setdefault(cid, []).append(pos)
            else:
                self._record(op, memoryview(data)[pos + 9:pos + 9 + ln])
            pos += 9 + ln
        return offs

    @staticmethod
    def _chunk_header(body) -> tuple[int, int, str, object]:
        """A Chunk record's (uncompressed size, CRC, compression, compressed records: a view of body)."""
        return parse_chunk(body)[2:]

    def _wanted(self) -> set[int]:
        """The channels read (self.topics) among those known so far."""
        topics = self.topics
        return {cid for cid, (topic, _) in self.channels.items() if topic in topics}

    def _chunk(self, body, indexes: list[tuple[int, np.ndarray]] | None) -> None:
        """A chunk and its message indexes [(channel id, (log time, offset) pairs)], or None: walk its records."""
        usize, crc, compression, raw = self._chunk_header(body)
        try:
            data = _decompress(compression, bytes(raw), usize)
        except Exception:
            self.bad_chunks += 1
            return
        if len(data) != usize or (crc and crc32(data) != crc):
            self.bad_chunks += 1
            return
        self.chunks += 1
        arr = np.frombuffer(data, np.uint8)
        if indexes is None:  # walk the records: message offsets per channel
            indexes = [(cid, np.array(o, np.int64)) for cid, o in self._walk(data).items()]
        else:
            indexes = [(cid, e[:, 1].astype(np.int64)) for cid, e in indexes]
        base = self._order
        self._order += len(data) + 1
        wanted = self._wanted()
        for cid, offs in indexes:
            if cid not in wanted or not len(offs):
                continue
            offs = np.sort(offs)
            if offs[-1] + MSG_HEADER > len(arr):
                raise ReplayError(f"{self.path}: a message index points outside its chunk")
            lens = _gather(arr, offs + 1, 8).view("<u8")[:, 0].astype(np.int64) - (MSG_HEADER - 9)
            for L in np.unique(lens):
                sel = offs[lens == L]
                if sel[-1] + MSG_HEADER + L > len(arr):
                    raise ReplayError(f"{self.path}: a message runs past the end of its chunk")
                payload = _gather(arr, sel + MSG_HEADER, int(L))
                self.blocks.setdefault(cid, []).append(Block(base + sel, payload.shape[1], payload))

    def read(self) -> "Reader":
        read_records(self.path, self)
        return self

    # ------------------------------------------------------------------ channels
    def cid(self, topic: str) -> int | None:
        for cid, (t, _) in self.channels.items():
            if t == topic:
                return cid
        return None

    def check_schema(self, topic: str, expected_name: str) -> None:
        from teleop.record import cdr

        cid = self.cid(topic)
        if cid is None:
            return
        name, enc, data = self.schemas.get(self.channels[cid][1], ("", "", b""))
        if name != expected_name or data.decode("utf-8", "replace") != cdr.schema_text(expected_name):
            raise ReplayError(f"{self.path}: channel {topic} has schema {name!r} ({enc}) that is not teleop's "
                              f"{expected_name}: replay reads only logs written by teleop.record.mcap_sink")

    def _blocks(self, topic: str) -> list[Block]:
        cid = self.cid(topic)
        return [] if cid is None else self.blocks.get(cid, [])

    def payloads(self, topic: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(order keys, (n, width) uint8 payloads)] of the topic's messages, a list entry per payload length
        and chunk (the fast reader: per window)."""
        return [(b.keys, b.payloads()) for b in self._blocks(topic)]

    def fixed(self, topic: str, codec, fields: tuple[str, ...] | None = None) -> np.ndarray | None:
        """The topic's messages, decoded with a fixed-layout codec, in file order (None: no channel): a record
        array of our own with the given fields (default: all), gathered as the byte span holding them."""
        blocks = self._blocks(topic)
        if self.cid(topic) is None:
            return None
        if not blocks:
            return np.zeros(0, codec.dtype)
        for b in blocks:
            if b.width != codec.width:
                raise ReplayError(f"{self.path}: {topic} messages of {b.width} bytes, expected {codec.width} "
                                  "(not teleop's layout for this robot)")
        names = fields or codec.dtype.names
        at = {name: codec.dtype.fields[name][:2] for name in names}
        lo = min(off for _, off in at.values())
        hi = max(off + dt.itemsize for dt, off in at.values())
        dtype = np.dtype({"names": list(names), "formats": [dt for dt, _ in at.values()],
                          "offsets": [off - lo for _, off in at.values()], "itemsize": hi - lo})
        if len(blocks) == 1:  # the fast reader's usual case
            keys, data = blocks[0].keys, blocks[0].span(lo, hi - lo)
        else:
            keys = np.concatenate([b.keys for b in blocks])
            data = np.concatenate([b.span(lo, hi - lo) for b in blocks])
        if np.any(keys[1:] < keys[:-1]):  # not in file order yet (a stable sort of ordered keys is a no-op)
            data = data[np.argsort(keys, kind="stable")]
        return data.view(dtype).reshape(len(data))


class NotFast(Exception):
    """The fast reader does not read this file as the reference reader would (load_log then reads it again
    with the reference reader)."""


class _Window:
    """Decompressed chunks side by side in one buffer (the fast reader's)."""

    def __init__(self, size: int):
        self.buf = np.empty(size, np.uint8)
        self.used = 0
        self.chunks: list[_Chunk] = []


@dataclass(eq=False)
class _Chunk:
    window: _Window
    start: int                       # in window.buf
    usize: int
    crc: int
    compression: str
    raw: object                      # the compressed records (a view of the file), until decompressed
    base: int = 0                    # order key of its byte 0 (as the reference reader's)
    channels: list = field(default_factory=list)  # [(channel id, message count)] read, in _lengths' order
    done: object = None              # done.result(): _inflate_lengths'


class _Now:
    """A function's result, computed now (the fast reader's threads = 0)."""

    def __init__(self, fn, *args):
        self._r = fn(*args)

    def result(self):
        return self._r


def _inflate(ch: _Chunk) -> bool:
    """Decompress a chunk into its place in its window and check it as the reference reader does: False for a
    corrupt chunk. zstd, crc32 and numpy's copy release the GIL (the reader's threads run this)."""
    try:
        data = _decompress(ch.compression, ch.raw, ch.usize)
    except Exception:
        return False
    if len(data) != ch.usize or (ch.crc and crc32(data) != ch.crc):
        return False
    ch.window.buf[ch.start:ch.start + ch.usize] = np.frombuffer(data, np.uint8)
    return True


def _lengths(ch: _Chunk, offsets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The record lengths of the (decompressed) chunk's messages at these offsets (index entries of the channels
    read, one channel after the other): (offsets, lengths), int64; NotFast for an offset outside the chunk
    (the lengths are checked by FastReader._flush)."""
    if not offsets:  # no message of a channel read in this chunk
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    offs = (np.concatenate(offsets) if len(offsets) > 1 else offsets[0]).astype(np.int64)
    if offs.min() < 0 or offs.max() > ch.usize - MSG_HEADER:
        raise NotFast("a message index points outside its chunk")
    lens = _gather(ch.window.buf[ch.start:ch.start + ch.usize], offs + 1, 8)
    return offs, lens.view("<u8")[:, 0].astype(np.int64)


def _inflate_lengths(ch: _Chunk, offsets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """_inflate, then _lengths while the chunk is in the cache; None for a corrupt chunk."""
    return _lengths(ch, offsets) if _inflate(ch) else None


class FastReader(Reader):
    """The reference reader's results, read faster. While the records are walked, each chunk is decompressed
    (and checked) in a thread, from the file's own bytes, into a window (a buffer holding consecutive chunks),
    and the lengths of the messages its indexes point at are read there. The messages of a window are then
    checked and ordered per channel in a few numpy operations (not per chunk), and make one block per channel
    and payload length, gathered only when read (fixed: one gather per channel, of the byte span of the
    fields read). Anything the reference reader would treat otherwise than by reading the message (an index or
    a length pointing outside its chunk, ...) raises NotFast (or whatever error): load_log then reads the
    file with Reader, whose results and errors are the definition."""

    THREADS = 2                      # decompressing threads (0: in the reading thread)

    def __init__(self, path: Path, topics: tuple[str, ...] = READ_TOPICS):
        super().__init__(path, topics)
        self._windows: list[_Window] = []
        self._pool = None

    def _run(self, fn, *args):
        if not self.THREADS:
            return _Now(fn, *args)
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor
            self._pool = ThreadPoolExecutor(self.THREADS, thread_name_prefix="teleop-read")
        return self._pool.submit(fn, *args)

    def _start_chunk(self, body) -> _Chunk:
        usize, crc, compression, raw = self._chunk_header(body)
        w = self._windows[-1] if self._windows else None
        if w is None or w.used + usize > len(w.buf):
            if len(self._windows) >= 2:  # two windows at most: the last but one is read while the last fills
                self._flush(self._windows.pop(0))
            w = _Window(max(usize, _WINDOW_BYTES))
            self._windows.append(w)
        ch = _Chunk(w, w.used, usize, crc, compression, raw)
        w.used += usize
        w.chunks.append(ch)
        return ch

    def _chunk(self, ch: _Chunk, indexes: list[tuple[int, np.ndarray]] | None) -> None:
        ch.base = self._order
        self._order += ch.usize + 1  # keys of corrupt chunks are never used: the same order as the reference's
        walk = indexes is None
        if walk:  # walk the records now: they may add channels (and schemas, metadata)
            if not self._run(_inflate, ch).result():
                ch.done = _Now(lambda: None)
                return
            indexes = [(cid, np.array(o, np.uint64)) for cid, o in
                       self._walk(ch.window.buf[ch.start:ch.start + ch.usize]).items()]
        else:
            indexes = [(cid, e[:, 1]) for cid, e in indexes]
        wanted = self._wanted()
        indexes = [(cid, o) for cid, o in indexes if cid in wanted and len(o)]
        ch.channels = [(cid, len(o)) for cid, o in indexes]
        ch.done = _Now(_lengths, ch, [o for _, o in indexes]) if walk else \
            self._run(_inflate_lengths, ch, [o for _, o in indexes])

    def _flush(self, w: _Window) -> None:
        """Count the window's chunks (good or corrupt) and make the blocks of its good ones' messages: per
        channel, the checks and arithmetic of the reference reader's per chunk, in a few numpy operations."""
        per_cid: dict[int, list] = {}
        for ch in w.chunks:
            located = ch.done.result()  # (raises what _inflate_lengths raised)
            ch.raw = ch.done = None
            if located is None:
                self.bad_chunks += 1
                continue
            self.chunks += 1
            at = 0
            for cid, n in ch.channels:
                per_cid.setdefault(cid, []).append((ch, located[0][at:at + n], located[1][at:at + n]))
                at += n
        for cid, located in per_cid.items():
            counts = [len(o) for _, o, _ in located]
            offs = np.concatenate([o for _, o, _ in located])  # in their chunks
            lens = np.concatenate([n for _, _, n in located]) - (MSG_HEADER - 9)
            size = np.repeat(np.array([ch.usize for ch, _, _ in located], np.int64), counts)
            if np.any(lens < 0) or np.any(lens > size - MSG_HEADER - offs):  # (offsets: checked by _lengths)
                raise NotFast("a message runs past the end of its chunk")
            pos = offs + np.repeat(np.array([ch.start for ch, _, _ in located], np.int64), counts)  # in the window
            keys = offs + np.repeat(np.array([ch.base for ch, _, _ in located], np.int64), counts)
            if np.any(pos[1:] < pos[:-1]):  # sorted by offset in each chunk, as the reference reader does
                o = np.argsort(pos, kind="stable")
                pos, keys, lens = pos[o], keys[o], lens[o]
            if lens.min() == lens.max():  # one payload length (the usual case): no selection
                groups = [(int(lens[0]), slice(None))]
            else:
                groups = [(int(L), lens == L) for L in np.unique(lens)]
            for L, sel in groups:  # gathered when read (fixed: only the fields read)
                self.blocks.setdefault(cid, []).append(Block(keys[sel], L, buf=w.buf, starts=pos[sel] + MSG_HEADER))
        w.chunks.clear()
        w.buf = None

    def _end(self) -> None:
        while self._windows:
            self._flush(self._windows.pop(0))
        # /robot_description is read from the first of its blocks: with more than one message, which one that
        # is depends on the reference reader's blocks (one per chunk)
        if sum(len(b.keys) for b in self._blocks(URDF_TOPIC)) > 1:
            raise NotFast("more than one /robot_description message")

    def _close(self) -> None:
        if self._pool is not None:  # after an error too: no thread reads the file any more when it is closed
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        for w in self._windows:
            for ch in w.chunks:
                ch.raw = None
        self._windows.clear()
