"""`teleop watch`: monitor remote runs over zenoh."""

from __future__ import annotations

import sys

from teleop.cli._common import _emit, _zenoh_endpoints, _zenoh_flags


def cmd_watch(args) -> int:
    from teleop.net.watch import check_url, format_watch, watch

    res = watch(check_url(args.prefix), _zenoh_endpoints(args), duration_s=args.duration or None,
                raw=sys.stdout if args.raw else None, out=sys.stderr if (args.raw or args.json) else sys.stdout,
                interval_s=args.interval, stale_s=args.stale, until_final=args.until_final)
    if not args.raw:
        _emit(args, res, format_watch(res))
    else:
        print(format_watch(res), file=sys.stderr)
    return 0 if res["arms"] else 1


def add_parser(sub) -> None:
    s = sub.add_parser("watch", help="monitor remote runs over zenoh: status, errors, rates (zenoh:KEY_PREFIX)")
    s.add_argument("prefix", metavar="zenoh:KEY_PREFIX",
                   help="e.g. zenoh:teleop/arm (reads KEY_PREFIX/state); wildcards watch several arms: zenoh:teleop/*")
    s.add_argument("--duration", type=float, default=0.0, help="s; 0 = until Ctrl-C")
    s.add_argument("--until-final", action="store_true", help="exit when every arm seen has ended its run")
    s.add_argument("--interval", type=float, default=0.5, help="display refresh, s")
    s.add_argument("--stale", type=float, default=1.0, help="an arm silent this long is marked STALE, s")
    s.add_argument("--raw", action="store_true", help="print every state payload (one JSON line each) on stdout")
    _zenoh_flags(s)
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_watch)
