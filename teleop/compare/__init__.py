"""`teleop compare`: the same target stream through every IK method's full chain and through placo.

    d = compare("scripted:circle", methods=["pinv", "dls"], config=cfg, out_plots="plots", rrd_path="c.rrd")
    print(format_table(d))

The stream. ``scripted:NAME``: the configured trajectory NAME (``cfg.source``: radius / amplitude, period,
rate, jitter), centred on the initial end-effector pose as in ``teleop run`` (runner.scripted_trajectory),
polled by a ScriptedSource through a simulated clock at every tick t = n dt for ``duration_s`` (default
``cfg.run.duration_s``): the targets it hands each tick. A LOG (a run folder or its run.mcap, read with
``teleop.record.log.load_log``): the targets the run accepted, at the ticks it accepted them, with the
recorded tick times, q0, config and URDF (a ``config`` given here replaces the recorded one: a what-if).

Each method. Our whole chain, as live (teleop.control.pipeline.Pipeline: shaping -> Controller.tick ->
SimulatedArm) in simulated time, with the config's parameters and ``ik.method`` = the method.

placo. ``PlacoReference(robot, posture_weight=ik.posture_weight, q_rest=<our q_rest>, dt=<our dt>,
regularization=ik.damping**2, posture_mapping="null-space")`` (its joints task weighted so that it pulls
toward q_rest by the same fraction per step in the null space as our posture term, and so barely biases
the tracking: see teleop.ik.reference, "Posture mapping"): one QP per tick, ``step(q, T_goal)`` with the velocity limits
|dq| <= v_max dt (v_max = the URDF's limits times safety.velocity_scale, as our controller's) and the
joint limits; T_goal is the shaped reference of that tick (the shaping run once on the stream, with the
config's shaping parameters); placo's q goes through its own SimulatedArm (same lag, same velocity,
acceleration and position limits) and placo gets the arm's measured q back, as our controller does.
Before the first target placo holds the initial end-effector pose. placo has no status codes; its "status"
counts the ticks where a bound was active in its solution: "velocity-clamped" (some |dq_i| at
v_max_i dt), "joint-limit" (some q_i + dq_i at a joint limit, ranked above), "qp-failed" (placo raised; the
arm is then commanded to stay).

Goals and errors, the same for everyone: the world goal of a tick is the shaped reference in absolute mode,
and in relative (clutch) mode the reference applied to the end-effector pose captured at engage, exactly as
Controller does it (its goal logic, on the lane's own measured pose); until a new goal the last one holds.
Per tick, at the tick's MEASURED q (before its command), ``teleop.pose.pose_errors(fk(q), goal)``: the
position error (m) and the rotation angle (rad). Statistics over the ticks from ``settle_s`` on (default 1 s:
the arm first has to reach the stream). Joint-space distance to placo: |robot.difference(q_method, q_placo)|
(rad, the tangent-space norm) between the measured q of the two arms at the same tick, same window.

Timing: time.perf_counter_ns around Controller.tick only (inside the Pipeline; the shaping and the arm are
outside) and around placo's step only, "q and target in -> command out". Lanes run tick by tick,
interleaved, the order alternating every tick, one pass per method each beside its own placo (as
``teleop bench tick``'s "pairs": placo's C++ step slows down when many Python lanes run between two of its
calls); gc is collected then disabled during a pass. ``median_vs_placo``: the method's median / placo's
median in the same pass (> 1: slower than placo). placo's row pools its passes (every pass computes the
same trajectory: ``placo.identical_passes`` checks it).

Outputs: ``out_dir`` (``--out DIR``, a folder): every lane's ticks as a run folder DIR/NAME (run.mcap
written by teleop.record.mcap_sink.McapSink from teleop.record.rows rows, exactly as ``teleop run`` records,
plus config.toml), for each method and for placo (the first pass's), and DIR/compare.json (the result
dict, with ``logs``: {name: folder}) and DIR/compare.txt (the table); ``teleop info`` and
teleop.record.log.load_log read them. A method's log holds its Pipeline's rows (targets, shaped reference,
goal, measured q, q_cmd, status, iterations; deadline_s = the stream's t, lateness NaN, compute_s = the
previous tick's Controller.tick time); its err_pos_m / err_rot_rad are the Controller's own, the same
formula on the same measured q and goal as compare's measure (bit for bit, absolute mode), and ``teleop
replay`` of it is bit-identical (the lanes are the live chain). placo's log: its measured q, its command
q_cmd (v_cmd = the step / dt), compare's measure as err_pos_m / err_rot_rad, the goal, pin.log6 of the
error as err, iterations 1 (0 when its QP failed), method index PLACO_METHOD_INDEX (255) with "method":
"placo" in the metadata, and its codes as teleop statuses (ok, velocity-clamped, joint-limit; qp-failed ->
halted); its config.toml is the stream's (placo's parameters under "compare_placo" in the metadata). The
table's error statistics over ticks >= ``settle_ticks`` and joint distances recompute from these logs.
``out_plots`` (a folder): PNGs with matplotlib's Agg backend (position error, rotation error and
joint distance to placo over time, one line per method; tick-time distributions as a box plot).
``rrd_path``: a Rerun recording of one method (``rrd_method``, default dls) written by
teleop.record.rerun_sink.RerunSink (the robot, its /tf, frames, series) plus placo's arm as a ghost: the
same URDF under ``/placo`` with the frame prefix ``placo/`` (``/placo/tf``: its joint transforms, in
columns, batch by batch, at the same ticks as /tf), an orange translucent skeleton, attached to our root
link by a static transform (``ghost_offset_m``, default 0: overlaid), and placo's errors beside ours under
/series/error/placo/.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from teleop.compare.command import add_compare_parser, cmd_compare
from teleop.compare.files import (GHOST_COLOR, GHOST_PREFIX, PLOT_FILES, RRD_BATCH, _matplotlib, write_logs,
                                  write_plots, write_rrd)
from teleop.compare.lanes import PLACO_METHOD_INDEX, POSTURE_MAPPING, run_passes
from teleop.compare.result import CLAMPS, CompareResult, _method_names, method_rows, result_dict
from teleop.compare.streams import (SCRIPTED, SETTLE_S, Stream, log_stream, scripted_stream, shaped_references,
                                    source_stream)
from teleop.compare.table import format_table
from teleop.control.controller import Controller, resolve_task
from teleop.errors import InputError
from teleop.ik.reference import PLACO
from teleop.runner import controller_params

__all__ = ["CLAMPS", "CompareResult", "GHOST_COLOR", "GHOST_PREFIX", "PLACO", "PLACO_METHOD_INDEX", "PLOT_FILES",
           "POSTURE_MAPPING", "RRD_BATCH", "SCRIPTED", "SETTLE_S", "Stream", "add_compare_parser", "cmd_compare", "compare",
           "format_table", "log_stream", "method_rows", "result_dict", "run_passes", "scripted_stream",
           "shaped_references", "source_stream", "write_logs", "write_plots", "write_rrd"]


def compare(source, methods=None, config=None, out_plots=None, rrd_path=None, *, duration_s: float | None = None,
            settle_s: float = SETTLE_S, rrd_method: str | None = None, seed: int = 0,
            tf_every: int | None = None, ghost_offset_m=(0.0, 0.0, 0.0), overrides=None,
            out_dir=None, progress: bool = False) -> CompareResult:
    """Run the stream `source` ("scripted:NAME", or a run folder / run.mcap) through every method's chain
    and through placo (see the module docstring); returns a CompareResult (read like a dict, its to_json()
    JSON-able; ``format_table`` prints it).

    methods: names or "a,b" (placo always runs; default every method fitting the 6 x nv pose Jacobian);
    config: None (defaults; for a LOG the recorded config), a Config, a TOML path or a Config.to_dict();
    duration_s: scripted length (default cfg.run.duration_s), for a LOG a cut; settle_s: errors and joint
    distances count from t >= settle_s; out_plots: a folder for the PNGs (needs matplotlib); rrd_path: the
    Rerun recording of ``rrd_method`` (default dls when run, else the first method) with placo's ghost;
    tf_every: transforms every this many ticks in it (default cfg.record.tf_every); seed: scripted jitter;
    overrides: ["key=value", ...] applied on top of the config (as `--set`); out_dir: a folder for the
    per-lane logs (NAME/run.mcap, NAME/config.toml, compare.json; see the module docstring).
    """
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise InputError(f"settle_s must be >= 0 s, got {settle_s!r}")
    stream, label = source_stream(source, config, duration_s, seed, overrides)
    robot, cfg = stream.robot, stream.cfg
    task = resolve_task(robot, cfg.ik.task, cfg.ik.orientation_weight)
    names = _method_names(robot, methods, task[0])
    if rrd_path is not None:
        if rrd_method is None:
            rrd_method = "dls" if "dls" in names or not names else names[0]
        if rrd_method not in names:
            raise InputError(f"rrd_method {rrd_method!r} is not among the methods compared ({', '.join(names)})")
    if out_plots is not None:
        _matplotlib()  # fail before the long part

    def say(msg: str) -> None:
        if progress:
            print(f"compare: {msg}", file=sys.stderr, flush=True)

    refs = shaped_references(stream)
    goal_ctl = Controller(robot, controller_params(cfg), q_rest=stream.q_rest)
    settle = min(stream.n, int(np.searchsorted(stream.t - stream.t[0], settle_s - 1e-9)))

    passes = run_passes(stream, refs, names, goal_ctl, logs=out_dir is not None,
                        rrd_lane=rrd_method if rrd_path is not None else None, say=say, progress=progress)
    placo = passes[0][-1]
    rows, series = method_rows(stream, passes, settle)
    d = result_dict(label, stream, task, settle, settle_s, placo, rows)
    _write_outputs(d, stream, passes, series, out_plots=out_plots, out_dir=out_dir, rrd_path=rrd_path,
                   rrd_method=rrd_method, tf_every=tf_every, ghost_offset_m=ghost_offset_m, say=say)
    return d


def _write_outputs(d: CompareResult, stream: Stream, passes: list, series: dict, *, out_plots, out_dir, rrd_path,
                   rrd_method, tf_every, ghost_offset_m, say) -> None:
    """compare()'s files, each named in d: the plots, the lanes' logs, the Rerun recording, compare.json/.txt."""
    cfg, placo = stream.cfg, passes[0][-1]
    if out_plots is not None:
        d["plots"] = write_plots(series, out_plots, d)
        say(f"plots in {out_plots}")
    if out_dir is not None:
        d["logs"] = write_logs(out_dir, stream, [lanes[0] for lanes in passes if len(lanes) > 1] + [placo],
                               tf_every or cfg.record.tf_every, d)
        say(f"logs in {out_dir}")
    if rrd_path is not None:
        lane = next(lanes[0] for lanes in passes if lanes[0].name == rrd_method)
        pl = next(lanes[1] for lanes in passes if lanes[0].name == rrd_method)
        d["rrd"] = write_rrd(rrd_path, stream, lane, pl, tf_every or cfg.record.tf_every, ghost_offset_m)
        d["rrd_method"] = rrd_method
        say(f"Rerun recording {d['rrd']}")
    if out_dir is not None:
        (Path(out_dir) / "compare.json").write_text(json.dumps(d.to_json(), indent=1) + "\n")
        (Path(out_dir) / "compare.txt").write_text(format_table(d) + "\n")
