"""`teleop info LOG`: what a recorded run holds."""

from __future__ import annotations

from pathlib import Path

from teleop.cli._common import _emit
from teleop.errors import TeleopError


def cmd_info(args) -> int:
    from teleop.info import format_info, format_repair, info, repair

    path = Path(args.log)
    if not path.exists():
        raise TeleopError(f"no such log: {path}")
    r = None
    if args.repair:
        try:
            r = repair(path)
        except ValueError as exc:
            raise TeleopError(str(exc)) from None
    d = info(path)
    if r is not None:
        d["repaired"] = r
    _emit(args, d, format_info(d) if r is None else format_repair(r) + "\n" + format_info(d))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("info", help="what a recorded run holds: ticks, channels, drops, statistics, fingerprint")
    s.add_argument("log", help="a run folder or its run.mcap")
    s.add_argument("--json", action="store_true")
    s.add_argument("--repair", action="store_true",
                   help="finalize a cut log (every whole chunk kept; the cut file kept as run.mcap.cut) and (re)write "
                        "the folder's metadata.yaml, so ROS 2 tools (ros2 bag, rosbags) open it as a bag")
    s.set_defaults(fn=cmd_info)
