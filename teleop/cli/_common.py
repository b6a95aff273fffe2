"""What the subcommands share: --robot / --ee, --json output, the zenoh flags, the run folder."""

from __future__ import annotations

import json
from pathlib import Path

ROBOTS_DIR = Path(__file__).resolve().parent.parent.parent / "configs" / "robots"
DEFAULT_ROBOT = ROBOTS_DIR / "arm7.urdf"


def _robot(name_or_path: str | None, ee: str | None):
    """The Robot of --robot NAME|PATH (a preset of teleop.robots, or a URDF; default arm7) and --ee FRAME."""
    return _robot_preset(name_or_path, ee)[0]


def _robot_preset(name_or_path: str | None, ee: str | None):
    from teleop.robots import load_preset

    return load_preset(name_or_path or DEFAULT_ROBOT, ee or None)


ROBOT_HELP = "a robot preset (teleop robots: panda, ur5, so101, ...) or a URDF path (default: arm7)"
EE_HELP = "end-effector frame (default: the preset's; 'ee' for a URDF path)"


def _robot_flags(s, what: str = "") -> None:
    s.add_argument("--robot", metavar="NAME|PATH", help=what + ROBOT_HELP)
    s.add_argument("--ee", metavar="FRAME", help=what + EE_HELP)


def _emit(args, obj, text: str) -> None:
    """--json: obj as one JSON object (teleop.report.Reports in it as their to_json()); else text."""
    from teleop.report import to_plain

    print(json.dumps(to_plain(obj)) if args.json else text)


def _zenoh_flags(s) -> None:
    s.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh: connect to this endpoint (repeatable; default tcp/127.0.0.1:7447, the run's default)")
    s.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh: listen on this endpoint (repeatable; default none; beyond the host it warns)")
    s.add_argument("--scouting", action="store_true", help="zenoh: multicast scouting on (discover peers on the LAN)")


def _zenoh_endpoints(args):
    """--connect / --listen / --scouting of `stream` and `watch` (zenoh only)."""
    from teleop.net.session import Endpoints

    return Endpoints.client_side(args.connect, args.listen, args.scouting)


def _out_dir(cfg, out: str | None) -> Path:
    import time as _time

    return Path(out or cfg.run.out or Path("logs") / _time.strftime("%Y%m%d-%H%M%S"))
