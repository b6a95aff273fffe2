"""The MCAP sink's compiled frame assembler: its per-tick frame as a program for teleop.ik.kernel's FrameEncoder.

    sink._frames = frame_encoder(sink, "auto")     # None: the numpy encoder (McapSink._encode_numpy)

Each slot of the sink's frame (a Message record per channel, teleop.record.mcap_sink.McapSink._frame_setup) gets
a payload template (its codec's constant bytes) and operations filling it from the row: copies of the row's
fields (adjacent ones merged), stamps, nonzero flags, the session, and for /tf and the continuous joints'
angles values computed in numpy beside the rows. The numpy encoder is the reference: both write the same bytes
(tests/unit/test_mcap_frames.py).
"""

from __future__ import annotations


from teleop.record import cdr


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
    K = kernel_mod._kernel
    ops = {name: i for i, name in enumerate(K.FRAME_OPS)}
    rf = sink.dtype.fields
    fe = K.FrameEncoder(sink.dtype.itemsize, rf["stamp_ns"][1], rf["tick"][1], rf["has_target"][1],
                        rf["session"][1], rf["session"][0].itemsize, sink.tf_every)
    pos_iq, cont = sink._pos_iq, set(int(k) for k in sink._pos_cont)
    m = len(sink.links.edges)

    def program(codec: cdr.Codec, topic: str, nb: int | None = None) -> list[list[int]]:
        """The codec's fields as operations; every field must be accounted for."""
        out: list[list[int]] = []
        done: set[str] = set()

        def row(field: str, name: str, byte0: int = 0, nbytes: int | None = None) -> None:
            """COPY of the row field's bytes [byte0, byte0 + nbytes) to the codec field `name`."""
            fdt, off = codec.dtype.fields[name][:2]
            rdt, roff = rf[field][:2]
            nbytes = fdt.itemsize if nbytes is None else nbytes
            if fdt.base != rdt.base or nbytes != fdt.itemsize or byte0 + nbytes > rdt.itemsize:
                raise ValueError(f"McapSink: {topic}.{name} ({fdt}) cannot be copied from the row's {field} ({rdt})")
            out.append([ops["copy"], roff + byte0, off, nbytes])
            done.add(name)

        def op(kind: str, src: int, name: str, n: int = 0, also: tuple = ()) -> None:
            out.append([ops[kind], src, codec.dtype.fields[name][1], n])
            done.update((name,) + also)

        names = codec.dtype.names
        for name in names:
            if name.endswith("sec") and not name.endswith("nanosec"):  # a stamp: sec, nanosec follow
                pre = name[:-3]
                if codec.dtype.fields[pre + "nanosec"][1] != codec.dtype.fields[name][1] + 4:
                    raise ValueError(f"McapSink: {topic}: {pre}nanosec does not follow {name}")
                op("stamp", rf["stamp_ns"][1], name, also=(pre + "nanosec",))
        if topic == "/teleop/tick":
            for name in names:
                if name in done:
                    continue
                if name == "has_target":
                    op("nonzero", rf["has_target"][1], name)
                else:
                    row({"goal_q": "goal_quat"}.get(name, name), name)
        elif topic in ("/joint_states", "/joint_command"):
            src = "q" if topic == "/joint_states" else "q_cmd"
            if "position" in names:
                p_off = codec.dtype.fields["position"][1]
                for k, iq in enumerate(pos_iq):
                    if k in cont:  # the angle, from the extra row (numpy's arctan2 is not libm's)
                        e = 8 * (len(cont) * (src == "q_cmd") + sorted(cont).index(k))
                        out.append([ops["extra"], e, p_off + 8 * k, 8])
                    else:
                        out.append([ops["copy"], rf[src][1] + 8 * int(iq), p_off + 8 * k, 8])
                done.add("position")
            if "velocity" in names:
                row("v_cmd", "velocity")
        elif topic in ("/ee_pose", "/reference_pose", "/target_pose"):
            pre = {"/ee_pose": "ee", "/reference_pose": "ref", "/target_pose": "target"}[topic]
            row(pre + "_p", "p")
            row(pre + "_quat", "q")
        elif topic == "/ik/error":
            row("err", "linear", 0, 24)
            row("err", "angular", 24, 24)
        elif topic == "/tf":
            for i in range(m):
                op("side", 56 * i, f"{i}_t", 24)
                op("side", 56 * i + 24, f"{i}_q", 32)
        elif topic == "/teleop/input":
            if nb:
                op("session", 0, "session", nb)
            for name, field in (("seq", "seq"), ("recv_s", "recv_s"), ("recv_tick", "tick"),
                                ("mode", "target_mode"), ("p", "target_p"), ("q", "target_quat")):
                row(field, name)
            op("nonzero", rf["engaged"][1], "engaged")
        missing = set(names) - done
        if missing:
            raise ValueError(f"McapSink: {topic}: no source for {sorted(missing)}")
        return _merge_copies(out)

    whens = {name: i for i, name in enumerate(K.FRAME_WHEN)}  # always / target / tf
    when = {"/target_pose": whens["target"], "/teleop/input": whens["target"], "/tf": whens["tf"]}
    for topic, _, _ in sink._slots:
        c = sink.codecs[topic]
        if isinstance(c, cdr.InputCodec):
            variants = [(c._codec(nb).template.tobytes(), program(c._codec(nb), topic, nb))
                        for nb in range(c.max_session_bytes + 1)]
        else:
            variants = [(c.template.tobytes(), program(c, topic))]
        fe.add_slot(when.get(topic, whens["always"]), sink._channel_ids[topic], isinstance(c, cdr.InputCodec), variants)
    return fe
