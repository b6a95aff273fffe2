"""`teleop info LOG`: what a recorded run holds."""

from __future__ import annotations

from pathlib import Path

from teleop.cli._common import _emit
from teleop.errors import TeleopError


def cmd_info(args) -> int:
    from teleop.info import format_info, info

    path = Path(args.log)
    if not path.exists():
        raise TeleopError(f"no such log: {path}")
    d = info(path)
    _emit(args, d, format_info(d))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("info", help="what a recorded run holds: ticks, channels, drops, statistics, fingerprint")
    s.add_argument("log", help="a run folder or its run.mcap")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_info)
