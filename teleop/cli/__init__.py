"""The `teleop` command line. Every reporting command takes --json and then prints one JSON object.

Exit codes: 0 ok, 1 the job ran but failed (e.g. IK did not converge), 2 bad input or configuration.
"""

from __future__ import annotations

import argparse
import os
import sys

from teleop.cli import bench, demo, ik, info, listings, run, stream, watch
from teleop.errors import TeleopError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    listings.add_parser(sub)
    ik.add_parser(sub)
    bench.add_parser(sub)
    run.add_parser(sub)
    info.add_parser(sub)
    stream.add_parser(sub)
    watch.add_parser(sub)

    from teleop.compare import add_compare_parser
    from teleop.replay import add_replay_parser

    add_replay_parser(sub)
    add_compare_parser(sub)

    demo.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except TeleopError as exc:
        print(f"teleop: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `teleop info LOG | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
