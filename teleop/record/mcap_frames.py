"""The MCAP sink's two frame encoders: the numpy one (encode_numpy, the reference) and the compiled frame
assembler, its per-tick frame as a program for teleop.ik.kernel's FrameEncoder.

    sink._frames = frame_encoder(sink, "auto")     # None: the numpy encoder (encode_numpy)

Each slot of the sink's frame (a Message record per channel, teleop.record.mcap_sink.McapSink._frame_setup) gets
a payload template (its codec's constant bytes) and operations filling it from the row: copies of the row's
fields (adjacent ones merged), stamps, nonzero flags, the session, and for /tf and the continuous joints'
angles values computed in numpy beside the rows. The numpy encoder is the reference: both write the same bytes
(tests/unit/test_mcap_frames.py).
"""

from __future__ import annotations

import numpy as np

from teleop.record import cdr
from teleop.record.mcap_format import MSG_HEADER


def _merge_copies(ops: list[list[int]]) -> list[list[int]]:
    """Adjacent COPY operations (kind 0) whose source and destination both continue: one operation."""
    out: list[list[int]] = []
    for o in ops:
        p = out[-1] if out else None
        if p is not None and o[0] == 0 and p[0] == 0 and p[1] + p[3] == o[1] and p[2] + p[3] == o[2]:
            p[3] += o[3]
        else:
            out.append(list(o))
    return out


def frame_encoder(sink, which: str):
    """The compiled frame assembler (teleop.ik.kernel's FrameEncoder) running the sink's frame as a program:
    per slot a payload template (the codec's constant bytes) and copy operations from the row's fields
    (or, for /tf, from its transforms computed in numpy); None for the numpy encoder ("numpy", or "auto"
    without the kernel or with TELEOP_MCAP_NUMPY=1). Both write the same bytes (tests/unit/test_mcap_frames.py)."""
    K = _compiled_kernel(which)
    if K is None:
        return None
    ops = {name: i for i, name in enumerate(K.FRAME_OPS)}
    rf = sink.dtype.fields
    fe = K.FrameEncoder(sink.dtype.itemsize, rf["stamp_ns"][1], rf["tick"][1], rf["has_target"][1],
                        rf["session"][1], rf["session"][0].itemsize, sink.tf_every)
    whens = {name: i for i, name in enumerate(K.FRAME_WHEN)}  # always / target / tf
    when = {"/target_pose": whens["target"], "/teleop/input": whens["target"], "/tf": whens["tf"]}
    for topic, _, _ in sink._slots:
        c = sink.codecs[topic]
        if isinstance(c, cdr.InputCodec):
            variants = [(c._codec(nb).template.tobytes(), _program(sink, ops, c._codec(nb), topic, nb))
                        for nb in range(c.max_session_bytes + 1)]
        else:
            variants = [(c.template.tobytes(), _program(sink, ops, c, topic))]
        fe.add_slot(when.get(topic, whens["always"]), sink._channel_ids[topic], isinstance(c, cdr.InputCodec), variants)
    return fe


def _compiled_kernel(which: str):
    """The compiled kernel's module when it assembles the frames, None for the numpy encoder."""
    if which not in ("auto", "numpy", "compiled"):
        raise ValueError(f"McapSink: encoder must be 'auto', 'numpy' or 'compiled', not {which!r}")
    if which == "numpy":
        return None
    from teleop.ik import kernel as kernel_mod

    if which == "auto" and kernel_mod.mcap_numpy():
        return None

    if not kernel_mod.available() or not hasattr(kernel_mod._kernel, "FrameEncoder"):
        if which == "compiled":
            raise ValueError("McapSink: encoder='compiled' needs the C++ kernel (teleop.ik.kernel)")
        return None
    return kernel_mod._kernel


def _program(sink, ops: dict[str, int], codec: cdr.Codec, topic: str, nb: int | None = None) -> list[list[int]]:
    """The codec's fields as operations; every field must be accounted for. nb: /teleop/input's session bytes."""
    p = _Program(sink, ops, codec, topic)
    p.stamps()
    if topic == "/teleop/tick":
        p.tick()
    elif topic in ("/joint_states", "/joint_command"):
        p.joints("q" if topic == "/joint_states" else "q_cmd")
    elif topic in ("/ee_pose", "/reference_pose", "/target_pose"):
        pre = {"/ee_pose": "ee", "/reference_pose": "ref", "/target_pose": "target"}[topic]
        p.row(pre + "_p", "p")
        p.row(pre + "_quat", "q")
    elif topic == "/ik/error":
        p.row("err", "linear", 0, 24)
        p.row("err", "angular", 24, 24)
    elif topic == "/tf":
        for i in range(len(sink.links.edges)):
            p.op("side", 56 * i, f"{i}_t", 24)
            p.op("side", 56 * i + 24, f"{i}_q", 32)
    elif topic == "/teleop/input":
        p.input(nb)
    missing = set(codec.dtype.names) - p.done
    if missing:
        raise ValueError(f"McapSink: {topic}: no source for {sorted(missing)}")
    return _merge_copies(p.out)


class _Program:
    """One slot's operations as they are built: `out` (kind, source, destination, bytes), `done` (the codec's
    fields accounted for)."""

    def __init__(self, sink, ops: dict[str, int], codec: cdr.Codec, topic: str):
        self.sink, self.ops, self.codec, self.topic = sink, ops, codec, topic
        self.rf = sink.dtype.fields
        self.names = codec.dtype.names
        self.out: list[list[int]] = []
        self.done: set[str] = set()

    def row(self, field: str, name: str, byte0: int = 0, nbytes: int | None = None) -> None:
        """COPY of the row field's bytes [byte0, byte0 + nbytes) to the codec field `name`."""
        fdt, off = self.codec.dtype.fields[name][:2]
        rdt, roff = self.rf[field][:2]
        nbytes = fdt.itemsize if nbytes is None else nbytes
        if fdt.base != rdt.base or nbytes != fdt.itemsize or byte0 + nbytes > rdt.itemsize:
            raise ValueError(f"McapSink: {self.topic}.{name} ({fdt}) cannot be copied from the row's {field} ({rdt})")
        self.out.append([self.ops["copy"], roff + byte0, off, nbytes])
        self.done.add(name)

    def op(self, kind: str, src: int, name: str, n: int = 0, also: tuple = ()) -> None:
        self.out.append([self.ops[kind], src, self.codec.dtype.fields[name][1], n])
        self.done.update((name,) + also)

    def stamps(self) -> None:
        """Every stamp (a field NAMEsec followed by NAMEnanosec) from the row's stamp_ns."""
        fields = self.codec.dtype.fields
        for name in self.names:
            if name.endswith("sec") and not name.endswith("nanosec"):  # a stamp: sec, nanosec follow
                pre = name[:-3]
                if fields[pre + "nanosec"][1] != fields[name][1] + 4:
                    raise ValueError(f"McapSink: {self.topic}: {pre}nanosec does not follow {name}")
                self.op("stamp", self.rf["stamp_ns"][1], name, also=(pre + "nanosec",))

    def tick(self) -> None:
        """/teleop/tick: the row's fields of the same names (goal_q from goal_quat), has_target as a flag."""
        for name in self.names:
            if name in self.done:
                continue
            if name == "has_target":
                self.op("nonzero", self.rf["has_target"][1], name)
            else:
                self.row({"goal_q": "goal_quat"}.get(name, name), name)

    def joints(self, src: str) -> None:
        """/joint_states (src "q"), /joint_command ("q_cmd", with v_cmd): one position per joint."""
        sink, cont = self.sink, set(int(k) for k in self.sink._pos_cont)
        if "position" in self.names:
            p_off = self.codec.dtype.fields["position"][1]
            for k, iq in enumerate(sink._pos_iq):
                if k in cont:  # the angle, from the extra row (numpy's arctan2 is not libm's)
                    e = 8 * (len(cont) * (src == "q_cmd") + sorted(cont).index(k))
                    self.out.append([self.ops["extra"], e, p_off + 8 * k, 8])
                else:
                    self.out.append([self.ops["copy"], self.rf[src][1] + 8 * int(iq), p_off + 8 * k, 8])
            self.done.add("position")
        if "velocity" in self.names:
            self.row("v_cmd", "velocity")

    def input(self, nb: int | None) -> None:
        """/teleop/input: the session's nb bytes, the input's fields, engaged as a flag."""
        if nb:
            self.op("session", 0, "session", nb)
        for name, field in (("seq", "seq"), ("recv_s", "recv_s"), ("recv_tick", "tick"),
                            ("mode", "target_mode"), ("p", "target_p"), ("q", "target_quat")):
            self.row(field, name)
        self.op("nonzero", self.rf["engaged"][1], "engaged")


def encode_numpy(sink, rows: np.ndarray, base: int = 0) -> tuple[bytes, dict[str, tuple[np.ndarray, np.ndarray]], int]:
    """rows -> (uncompressed chunk records, {topic: (log times, offsets + base)}, message count): the numpy
    encoder, every channel packed for the whole batch (the reference for the compiled one)."""
    n = len(rows)
    stamps = rows["stamp_ns"]
    ticks = rows["tick"]
    C = sink.codecs
    dense = {
        "/teleop/tick": C["/teleop/tick"].pack(rows),
        "/joint_states": C["/joint_states"].pack(stamps, sink._joint_positions(rows["q"])),
        "/joint_command": C["/joint_command"].pack(stamps, sink._joint_positions(rows["q_cmd"]), rows["v_cmd"]),
        "/ee_pose": C["/ee_pose"].pack(stamps, rows["ee_p"], rows["ee_quat"]),
        "/reference_pose": C["/reference_pose"].pack(stamps, rows["ref_p"], rows["ref_quat"]),
        "/ik/error": C["/ik/error"].pack(stamps, rows["err"][:, :3], rows["err"][:, 3:]),
    }
    has_t = rows["has_target"] != 0
    is_tf = (ticks % sink.tf_every) == 0
    sel_t, sel_tf = np.flatnonzero(has_t), np.flatnonzero(is_tf)
    tr = rows[sel_t]
    sparse = {"/target_pose": (sel_t, C["/target_pose"].pack(tr["stamp_ns"], tr["target_p"], tr["target_quat"]), None)}
    ibuf, iwidth = C["/teleop/input"].pack(tr)
    sparse["/teleop/input"] = (sel_t, ibuf, iwidth)
    if len(sel_tf):
        t, qr = sink.links.compute(rows["q"][sel_tf])
        sparse["/tf"] = (sel_tf, C["/tf"].pack(stamps[sel_tf], t, qr), None)
    else:
        sparse["/tf"] = (sel_tf, np.zeros((0, C["/tf"].width), np.uint8), None)

    F = np.empty((n, sink._frame_width), np.uint8)
    F[:] = sink._frame_template
    H = F.view(sink._frame_dtype).reshape(n)
    M = np.empty((n, sink._frame_width), bool)
    M[:] = sink._mask_template
    nslots = len(sink._slots)
    reclen = np.zeros((n, nslots), np.int64)
    log = stamps.astype("<u8")
    for s, (topic, o, w) in enumerate(sink._slots):
        p0 = o + MSG_HEADER
        H[f"{topic}:log"] = log
        H[f"{topic}:pub"] = log
        if topic in dense:
            F[:, p0:p0 + w] = dense[topic]
            H[f"{topic}:seq"] = (sink._seq[topic] + np.arange(n)).astype(np.uint64) & 0xFFFFFFFF
            reclen[:, s] = MSG_HEADER + w
            sink._seq[topic] += n
            continue
        sel, buf, widths = sparse[topic]
        if not len(sel):
            continue
        F[sel, p0:p0 + w] = buf
        seq = (sink._seq[topic] + np.arange(len(sel))).astype(np.uint64) & 0xFFFFFFFF
        sink._seq[topic] += len(sel)
        H[f"{topic}:seq"][sel] = seq
        if widths is None:
            M[sel, o:o + MSG_HEADER + w] = True
            reclen[sel, s] = MSG_HEADER + w
        else:
            H[f"{topic}:len"][sel] = MSG_HEADER - 9 + widths
            M[sel, o:o + MSG_HEADER + w] = np.arange(MSG_HEADER + w)[None, :] < (MSG_HEADER + widths)[:, None]
            reclen[sel, s] = MSG_HEADER + widths
    body = F[M]

    pre, out = sink._once_records(stamps, base)
    flat = reclen.reshape(-1)
    starts = (np.cumsum(flat) - flat).reshape(n, nslots) + (len(pre) + base)
    nmsg = len(out)
    for s, (topic, o, w) in enumerate(sink._slots):
        if topic in dense:
            out[topic] = (log, starts[:, s].astype(np.uint64))
            nmsg += n
        else:
            sel = sparse[topic][0]
            if len(sel):
                out[topic] = (log[sel], starts[sel, s].astype(np.uint64))
                nmsg += len(sel)
    return pre + body.tobytes(), out, nmsg
