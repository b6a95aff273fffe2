"""The compiled replay chain: every tick of a log in C++ (teleop.ik.kernel's Pipeline), fed from the log as columns.

    prepare = compiled_pipeline(ctl, sim, cfg, log, robot)   # None: teleop.replay runs the Python loop
    rows, produce = prepare(log); produce(0, len(rows))      # the replayed rows (teleop.schema's)

``run_args(pl, log)``: Pipeline.run's arguments for a log, its targets as columns in tick order (straight from
the decoded /teleop/input records while log.inputs is load_log's, else from its Targets: the same arrays).
"""

from __future__ import annotations

import numpy as np

from teleop.errors import TeleopError
from teleop.record.log import input_records, target_mode


def compiled_pipeline(ctl, sim, cfg, log, robot):
    """A function log -> (rows, produce) running the replay's ticks in C++ (teleop.ik.kernel's Pipeline: the
    compiled shaping, the kernel's tick and the simulated arm, operation for operation the Python chain's), or
    None where that chain is not available (the numpy path, a shaping option the compiled shaping lacks, a
    physics arm, or TELEOP_REPLAY_PYTHON=1): the Python loop then replays tick by tick."""
    from teleop.ik import kernel as kernel_mod

    from teleop.control.pipeline import compiled_arm

    if ctl.kernel is None or kernel_mod.replay_python() or not compiled_arm(sim):
        return None  # (an arm without a C++ twin is stepped in Python: the Python loop)
    from teleop.control.shaping_kernel import params_of

    try:
        params_of(cfg.shaping.to_shaping_config())  # raises for an option the compiled shaping lacks
    except TeleopError:
        return None

    def prepare(log, shared: bool = False):
        """(rows, produce): produce(begin, end) fills rows[begin:end], blocks in order (the pipeline's state
        carries over); rows in shared memory when `shared` (for Recorder.write_all's children)."""
        from teleop.control.pipeline import kernel_pipeline
        from teleop.record.recorder import Recorder

        pl, offsets, template, dt = kernel_pipeline(ctl, sim, cfg.shaping.to_shaping_config())
        pl.set_rows(offsets, template, float(log.deadline_s[0]), int(log.stamp_ns[0]))
        n = len(log.tick)
        rows = Recorder.shared_rows(dt, n) if shared else np.empty(n, dt)
        args = run_args(pl, log)

        def produce(begin: int, end: int) -> None:
            pl.run_range(*args, rows, begin, end)

        return rows, produce

    return prepare


def run_args(pl, log) -> list:
    """Pipeline.run's arguments for a log (without the rows): its targets as columns, in tick order (sessions
    registered with pl in order of first appearance, modes as teleop.control.shaping_kernel.MODES), each
    tick's target index (-1: none), the deadlines, deadline indexes, ticks and the inhibit tick (-1: none).
    The columns come straight from the decoded records while log.inputs is load_log's (input_records), else
    from the Targets of log.inputs: the same arrays either way."""
    rec = input_records(log)
    target_ticks, cols = _target_columns(pl, log.inputs) if rec is None else _record_columns(pl, rec)
    index = np.full(len(log.tick), -1, np.int64)
    if len(target_ticks):
        ticks = np.asarray(log.tick, np.int64)
        i = np.minimum(np.searchsorted(target_ticks, ticks), len(target_ticks) - 1)
        hit = target_ticks[i] == ticks
        index[hit] = i[hit]
    return [*cols, index, np.ascontiguousarray(log.deadline_s, float),
            np.ascontiguousarray(log.deadline_index, np.int64), np.ascontiguousarray(log.tick, np.int64),
            -1 if log.inhibit_tick is None else int(log.inhibit_tick)]


def _target_columns(pl, inputs: dict) -> tuple[np.ndarray, list]:
    """(the target ticks, sorted; [recv, seq, session, mode, engaged, p, q]) from {tick: Target}."""
    from teleop.control.shaping_kernel import MODES
    from teleop.schema import SESSION_BYTES

    order = sorted(inputs)
    nt = len(order)
    recv, seq = np.empty(nt), np.empty(nt, np.int64)
    session, mode, engaged = np.empty(nt, np.int32), np.empty(nt, np.uint8), np.empty(nt, np.uint8)
    p, q = np.empty((nt, 3)), np.empty((nt, 4))
    ids: dict = {}
    for j, tick in enumerate(order):
        tg = inputs[tick]
        recv[j], seq[j] = tg.receive_time_s, tg.seq
        sid = ids.get(tg.session)
        if sid is None:
            sid = ids[tg.session] = pl.add_session(tg.session.encode()[:SESSION_BYTES])
        session[j] = sid
        mode[j] = MODES.get(tg.mode, len(MODES))
        engaged[j] = 1 if tg.engaged else 0
        p[j], q[j] = tg.position_m, tg.quat_xyzw
    return np.array(order, np.int64), [recv, seq, session, mode, engaged, p, q]


def _record_columns(pl, rec: np.ndarray) -> tuple[np.ndarray, list]:
    """_target_columns of the Targets teleop.record.log builds from rec, from the records themselves (with numpy)."""
    from teleop.control.shaping_kernel import MODES
    from teleop.schema import SESSION_BYTES

    rec = rec[np.argsort(rec["recv_tick"], kind="stable")]  # tick order
    # sessions: one Python string per distinct recorded value (decoded as the Target's), registered with pl
    # in order of first appearance (two values decoding to the same string are one session, as Targets)
    values, first, inverse = np.unique(rec["session"], return_index=True, return_inverse=True)
    sid = np.empty(len(values), np.int32)
    ids: dict = {}
    for i in np.argsort(first, kind="stable"):
        s = bytes(values[i]).decode("utf-8", "replace")
        if s not in ids:
            ids[s] = pl.add_session(s.encode()[:SESSION_BYTES])
        sid[i] = ids[s]
    mode_code = np.array([MODES.get(target_mode(m), len(MODES)) for m in range(256)], np.uint8)
    cols = [rec["recv_s"].astype(np.float64), rec["seq"].astype(np.int64), sid[inverse], mode_code[rec["mode"]],
            (rec["engaged"] != 0).astype(np.uint8), np.ascontiguousarray(rec["p"], np.float64),
            np.ascontiguousarray(rec["q"], np.float64)]
    return rec["recv_tick"].astype(np.int64), cols
