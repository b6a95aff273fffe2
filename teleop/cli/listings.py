"""`teleop robots` and `teleop methods`: the robot presets and the IK methods."""

from __future__ import annotations

from teleop.cli._common import _emit


def cmd_methods(args) -> int:
    from teleop.ik.methods import METHODS

    rows = [{"name": m.name, "shapes": sorted(m.shapes), "alpha": m.alpha, "max_iters": m.max_iters,
             "summary": m.summary} for m in METHODS.values()]
    text = "\n".join(f"{r['name']:<11} J: {'/'.join(r['shapes']):<18} alpha={r['alpha']:<4} {r['summary']}"
                     for r in rows)
    _emit(args, {"methods": rows}, text)
    return 0


def cmd_robots(args) -> int:
    from teleop.config import FIELDS
    from teleop.robots import COND_MARGIN, format_table, table

    slowdown = FIELDS["safety.cond_slowdown"].default
    rows = table(slowdown)
    _emit(args, {"robots": rows, "cond_slowdown": slowdown, "cond_limit": COND_MARGIN * slowdown}, format_table(rows))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("robots", help="list the robot presets: DoF, ee frame, home pose and its conditioning, files")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_robots)

    s = sub.add_parser("methods", help="list the IK methods and the Jacobian shapes they accept")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_methods)
