"""`teleop compare LOG | --source scripted:NAME [...]`: its argparse parser and command."""

from __future__ import annotations

import argparse
import json

from teleop.compare.streams import SCRIPTED, SETTLE_S
from teleop.compare.table import format_table
from teleop.config import add_sim_flag, load as load_config
from teleop.errors import InputError


def add_compare_parser(sub) -> argparse.ArgumentParser:
    """`teleop compare LOG | --source scripted:NAME [...]` on an argparse subparsers object."""
    s = sub.add_parser("compare", help="every IK method's chain and placo on the same target stream: errors, "
                                       "joint distance to placo, tick time, clamps")
    s.add_argument("log", nargs="?", help="a run folder or its run.mcap (the recorded targets)")
    s.add_argument("--source", help="scripted:NAME (circle, figure8, line, waypoints, hold) instead of a LOG")
    s.add_argument("--methods", help="comma-separated (default: every method that fits); placo always runs")
    s.add_argument("--robot", help="scripted: a robot preset (teleop robots) or a URDF path (robot.urdf); a LOG "
                                   "keeps its recorded robot")
    s.add_argument("--ee", help="scripted: end-effector frame (robot.ee; default: the preset's, 'ee' for a path)")
    s.add_argument("--config", help="TOML config (default: built-in defaults; for a LOG the recorded one)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any config key (repeatable)")
    add_sim_flag(s)
    s.add_argument("--duration", type=float, help="scripted: simulated seconds (default run.duration_s); "
                                                  "LOG: compare only this much")
    s.add_argument("--settle", type=float, default=SETTLE_S, help="errors count from this time on, s (default 1)")
    s.add_argument("--seed", type=int, default=0, help="scripted: the jitter's seed")
    s.add_argument("--plots", metavar="DIR", help="write PNG plots (matplotlib) into DIR")
    s.add_argument("--rrd", metavar="PATH", help="write a Rerun recording: one method's arm, placo's as a ghost")
    s.add_argument("--rrd-method", help="the method in --rrd (default dls)")
    s.add_argument("--out", metavar="DIR", help="write every lane's ticks as DIR/NAME/run.mcap (+ config.toml; "
                                                "placo too) and DIR/compare.json, DIR/compare.txt")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(fn=cmd_compare)
    return s


def cmd_compare(args) -> int:
    if bool(args.log) == bool(args.source):
        raise InputError("compare needs exactly one of LOG or --source scripted:NAME")
    if args.source and not args.source.startswith(SCRIPTED):
        raise InputError(f"--source {args.source!r}: expected scripted:NAME (a recorded run goes as LOG)")
    sets = list(args.set or []) + [f"sim.kind={args.sim}"] * bool(args.sim)
    if args.robot or args.ee:
        if args.log:
            raise InputError("compare LOG keeps the robot it was recorded with: --robot / --ee are for --source")
        sets += [f"robot.urdf={args.robot}"] * bool(args.robot) + [f"robot.ee={args.ee}"] * bool(args.ee)
    from teleop.compare import compare

    cfg = load_config(args.config) if args.config else None
    d = compare(args.source or args.log, methods=args.methods, config=cfg, out_plots=args.plots,
                rrd_path=args.rrd, duration_s=args.duration, settle_s=args.settle, rrd_method=args.rrd_method,
                seed=args.seed, overrides=sets or None, out_dir=args.out, progress=True)
    print(json.dumps(d.to_json()) if args.json else format_table(d))
    return 0
