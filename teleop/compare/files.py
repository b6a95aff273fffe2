"""compare's files: every lane's log (write_logs), the PNG plots (write_plots), the Rerun recording with
placo's ghost (write_rrd). See teleop.compare's docstring."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from teleop.compare.lanes import _OurLane, _PlacoLane
from teleop.compare.result import _joint_distance
from teleop.compare.streams import Stream
from teleop.errors import TeleopError
from teleop.ik.reference import PLACO

RRD_BATCH = 1000                  # ticks per send_columns batch of the Rerun recording
GHOST_PREFIX = "placo"           # entity path prefix of placo's arm, and its frame prefix (+ "/")
GHOST_COLOR = (255, 140, 0, 110)  # RGBA: orange, translucent
PLOT_FILES = ("position_error.png", "rotation_error.png", "joint_distance.png", "tick_time.png")


# ---------------------------------------------------------------------------- logs
def write_logs(out_dir, stream: Stream, lanes: list, tf_every: int, d: dict) -> dict:
    """Every lane's ticks as a run folder OUT/NAME (run.mcap through teleop.record.mcap_sink.McapSink, as
    ``teleop run`` writes it, and config.toml); returns {name: folder}. See the module docstring."""
    from teleop.config import dump
    from teleop.record.fingerprint import fingerprint
    from teleop.record.mcap_sink import McapSink

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot, fp, paths = stream.robot, fingerprint(), {}
    for lane in lanes:
        cfg = stream.cfg if lane.name == PLACO else \
            dataclasses.replace(stream.cfg, ik=dataclasses.replace(stream.cfg.ik, method=lane.name))
        folder = out / lane.name
        extra = {"compare_lane": lane.name, "compare_source": stream.source, "compare_settle_ticks":
                 d["settle_ticks"], "compare_settle_s": d["settle_s"]}
        if lane.name == PLACO:
            extra["compare_placo"] = {k: d["placo"][k] for k in ("posture_weight", "posture_mapping",
                                                                "posture_task_weight", "regularization")}
        meta = {"urdf_text": robot.urdf_text, "urdf_path": str(robot.urdf_path or ""),
                "joint_names": robot.joint_names, "nq": robot.nq, "nv": robot.nv, "ee_frame": robot.ee_frame,
                "freeze": list(robot.locked), "rate_hz": cfg.loop.rate_hz, "method": lane.name, "config": cfg.to_dict(),
                "q0": [float(x) for x in stream.q0], "seeds": {"scripted_jitter": int(stream.source.get("seed", 0))},
                "t0_unix_ns": int(stream.t0_unix_ns), "task": d["task"], "orientation_weight": d["orientation_weight"],
                "fingerprint": fp, "extra": extra}
        sink = McapSink(folder, meta, tf_every=tf_every)
        try:
            sink.write(lane.rows)
        finally:
            sink.close()
        dump(cfg, folder / "config.toml")
        paths[lane.name] = str(folder)
    return paths


# ---------------------------------------------------------------------------- plots
def _matplotlib():
    try:
        import matplotlib
    except ImportError:
        raise TeleopError("--plots needs matplotlib (pip install matplotlib)") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def write_plots(series: dict, out_dir, d: dict) -> list[str]:
    """The PNGs (PLOT_FILES) in out_dir; returns their paths."""
    plt = _matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = series["t"]
    names = [k for k in series if k != "t"]
    title = f"{d['compare']}: {d['robot']} at {d['rate_hz']:g} Hz"
    paths = []

    def lines(key: str, scale: float, ylabel: str, fname: str, skip_placo: bool = False) -> None:
        fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
        for name in names:
            if skip_placo and name == PLACO:
                continue
            y = np.asarray(series[name][key], float) * scale
            ax.plot(t, y, lw=1.6 if name == PLACO else 1.0, color="black" if name == PLACO else None,
                    ls="--" if name == PLACO else "-", label=name)
        ax.axvline(d["settle_s"], color="grey", lw=0.8, ls=":", label=f"settle {d['settle_s']:g} s")
        ax.set_yscale("symlog", linthresh=1e-3)  # linear near 0 (exact tracking), logarithmic above
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, ncol=4)
        fig.tight_layout()
        path = out / fname
        fig.savefig(path)
        plt.close(fig)
        paths.append(str(path))

    lines("pos", 1e3, "position error (mm)", PLOT_FILES[0])
    lines("rot", 1e3, "rotation error (mrad)", PLOT_FILES[1])
    lines("dist", 1.0, "|q - q_placo| (rad)", PLOT_FILES[2], skip_placo=True)

    fig, ax = plt.subplots(figsize=(10, 4.5), dpi=110)
    data = [np.asarray(series[n]["us"], float) for n in names]
    ax.boxplot(data, tick_labels=names, whis=(1, 99), showfliers=False)
    ax.set_yscale("log")
    ax.set_ylabel("compute per tick (us): Controller.tick / placo step")
    ax.set_title(f"{title}: tick time (box: quartiles, whiskers p1-p99)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    path = out / PLOT_FILES[3]
    fig.savefig(path)
    plt.close(fig)
    paths.append(str(path))
    return paths


# ---------------------------------------------------------------------------- Rerun
def write_rrd(path, stream: Stream, lane: _OurLane, placo: _PlacoLane, tf_every: int = 10,
              ghost_offset_m=(0.0, 0.0, 0.0)) -> str:
    """Our lane's recording (RerunSink) plus placo's arm as a ghost (see the module docstring)."""
    from teleop.record.rerun_sink import RerunSink

    path = Path(path)
    robot, cfg = stream.robot, stream.cfg
    meta = {"urdf_text": robot.urdf_text, "ee_frame": robot.ee_frame, "nq": robot.nq, "nv": robot.nv,
            "joint_names": robot.joint_names, "urdf_path": str(robot.urdf_path or ""), "freeze": list(robot.locked),
            "run_id": f"compare {lane.name} vs placo ({path.stem})", "method": lane.name,
            "rate_hz": cfg.loop.rate_hz, "q0": [float(x) for x in stream.q0], "config": cfg.to_dict()}
    sink = RerunSink(path.parent, meta, filename=path.name, transform_every=tf_every)
    fp = GHOST_PREFIX + "/"
    try:
        moving, frozen = _log_ghost(sink, robot, meta, fp, ghost_offset_m, lane.name)
        _log_ghost_ticks(sink, stream, lane, placo, tf_every, moving, frozen, fp)
    finally:
        sink.close()
    return str(path)


def _log_ghost(sink, robot, meta: dict, fp: str, ghost_offset_m, lane_name: str) -> tuple[list, list]:
    """placo's arm, static: its model with prefixed frames, attached to our root, a skeleton, and the series'
    styles; returns its (joint, idx_q, nq) moving joints and its frozen ones."""
    import rerun as rr
    from rerun.urdf import UrdfTree

    from teleop.record.rerun_parts import UrdfJoint, entity_name
    from teleop.record.rerun_sink import RerunSink

    rec, root = sink.rec, sink.root_frame
    # ---- the ghost, static: its model with prefixed frames, attached to our root, and a skeleton
    with RerunSink._urdf_file(robot.urdf_text, meta["urdf_path"]) as src:
        tree = UrdfTree.from_file_path(src, entity_path_prefix=GHOST_PREFIX, frame_prefix=fp,
                                       static_transform_entity_path=f"/{GHOST_PREFIX}/tf_static")
        try:
            tree.log_urdf_to_recording(rec)
        except Exception:  # e.g. meshes that cannot be resolved: the skeleton alone shows the ghost
            pass
    ghost_root = fp + tree.root_link().name
    rec.log(f"/{GHOST_PREFIX}/attach", rr.Transform3D(translation=np.asarray(ghost_offset_m, float),
                                                      parent_frame=root, child_frame=ghost_root), static=True)
    joints = [UrdfJoint(j) for j in tree.joints()]
    by_name = {j.name: j for j in joints}
    model = robot.model
    moving = [(by_name[model.names[j]], model.joints[j].idx_q, model.joints[j].nq) for j in range(1, model.njoints)]
    driven = {j.name for j, _, _ in moving}
    frozen = [j for j in joints if j.kind in ("revolute", "continuous", "prismatic") and j.name not in driven]
    children: dict[str, list] = {}
    for j in joints:
        children.setdefault(j.parent, []).append(j.xyz)
    reach = float(sum(np.linalg.norm(x) for xs in children.values() for x in xs)) or 1.0
    radius = max(0.002, 0.012 * reach)
    used = set()
    for link in [tree.root_link().name] + [j.child for j in joints]:
        ent = entity_name(link)
        while ent in used:
            ent += "_"
        used.add(ent)
        p = f"/{GHOST_PREFIX}/skeleton/{ent}"
        rec.log(p, rr.CoordinateFrame(fp + link), static=True)
        rec.log(p, rr.Points3D([[0.0, 0.0, 0.0]], radii=1.6 * radius, colors=[GHOST_COLOR]), static=True)
        strips = [[[0.0, 0.0, 0.0], [float(x) for x in xyz]] for xyz in children.get(link, []) if np.any(xyz)]
        if strips:
            rec.log(p, rr.LineStrips3D(strips, radii=radius, colors=[GHOST_COLOR]), static=True)
    rec.log(f"/series/error/{GHOST_PREFIX}/position_m", rr.SeriesLines(names="placo position error (m)",
                                                                       colors=[GHOST_COLOR[:3]]), static=True)
    rec.log(f"/series/error/{GHOST_PREFIX}/rotation_rad", rr.SeriesLines(names="placo rotation error (rad)",
                                                                         colors=[GHOST_COLOR[:3]]), static=True)
    rec.log("/series/error/joint_distance_to_placo_rad",
            rr.SeriesLines(names=f"|q_{lane_name} - q_placo| (rad)"), static=True)
    rec.log(f"/series/timing/{GHOST_PREFIX}_step_us", rr.SeriesLines(names="placo step, previous tick (µs)",
                                                                    colors=[GHOST_COLOR[:3]]), static=True)
    return moving, frozen


def _log_ghost_ticks(sink, stream: Stream, lane: _OurLane, placo: _PlacoLane, tf_every: int, moving: list,
                     frozen: list, fp: str) -> None:
    """Per batch of RRD_BATCH ticks: our rows through the sink, the ghost's columns beside them."""
    import pyarrow as pa
    import rerun as rr

    from teleop.record.rerun_parts import repeat_utf8

    rec, robot = sink.rec, stream.robot
    parents = tuple(fp + j.parent for j, _, _ in moving)
    childs = tuple(fp + j.child for j, _, _ in moving)
    dist = _joint_distance(robot, lane.q, placo.q)
    prev_us = np.concatenate(([math.nan], placo.times[:-1] * 1e-3))

    # ---- per batch: our rows through the sink, the ghost's columns beside them
    frozen_pending = bool(frozen)
    for a in range(0, stream.n, RRD_BATCH):
        b = min(stream.n, a + RRD_BATCH)
        rows = lane.rows[a:b]
        sink.write(rows)
        tick = np.ascontiguousarray(rows["tick"], np.int64)
        stamp = np.ascontiguousarray(rows["stamp_ns"], np.int64).view("datetime64[ns]")

        def index(at=None, tick=tick, stamp=stamp):
            tt, ss = (tick, stamp) if at is None else (tick[at], stamp[at])
            return [rr.TimeColumn("tick", sequence=tt), rr.TimeColumn("time", timestamp=ss)]

        for ent, values in ((f"/series/error/{GHOST_PREFIX}/position_m", placo.err_p[a:b]),
                            (f"/series/error/{GHOST_PREFIX}/rotation_rad", placo.err_r[a:b]),
                            ("/series/error/joint_distance_to_placo_rad", dist[a:b]),
                            (f"/series/timing/{GHOST_PREFIX}_step_us", prev_us[a:b])):
            rec.send_columns(ent, indexes=index(), columns=rr.Scalars.columns(
                scalars=np.ascontiguousarray(values, np.float64)))
        pos = np.arange(b - a) if tf_every == 1 else np.flatnonzero(tick % tf_every == 0)
        if not len(pos):
            continue
        q = placo.q[a:b][pos]
        m, nj = len(pos), len(moving)
        trans, quat = np.empty((m, nj, 3)), np.empty((m, nj, 4))
        for k, (joint, iq, nqj) in enumerate(moving):
            values = q[:, iq] if nqj == 1 else np.arctan2(q[:, iq + 1], q[:, iq])
            trans[:, k], quat[:, k] = joint.transforms(values)
        quat *= np.where(quat[..., 3:] < 0, -1.0, 1.0)
        rec.send_columns(f"/{GHOST_PREFIX}/tf", indexes=index(np.repeat(pos, nj)), columns=rr.Transform3D.columns(
            translation=np.ascontiguousarray(trans.reshape(-1, 3), np.float32),
            quaternion=np.ascontiguousarray(quat.reshape(-1, 4), np.float32),
            parent_frame=repeat_utf8(parents, m * nj), child_frame=repeat_utf8(childs, m * nj)))
        if frozen_pending:
            tq = [j.transforms([j.locked_value()]) for j in frozen]
            rec.send_columns(f"/{GHOST_PREFIX}/tf", indexes=index(np.repeat(pos[:1], len(frozen))),
                             columns=rr.Transform3D.columns(
                                 translation=np.concatenate([t for t, _ in tq]).astype(np.float32),
                                 quaternion=np.concatenate([r for _, r in tq]).astype(np.float32),
                                 parent_frame=pa.array([fp + j.parent for j in frozen], pa.utf8()),
                                 child_frame=pa.array([fp + j.child for j in frozen], pa.utf8())))
            frozen_pending = False
        sink.flush()
