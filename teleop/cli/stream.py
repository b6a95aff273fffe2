"""`teleop stream`: send targets over UDP or zenoh."""

from __future__ import annotations

from teleop.cli._common import _emit, _zenoh_endpoints, _zenoh_flags
from teleop.errors import TeleopError


def cmd_stream(args) -> int:
    zen = args.to.startswith("zenoh:")
    if not zen and (args.connect or args.listen or args.scouting):
        raise TeleopError("--connect, --listen and --scouting are for --to zenoh:KEY")
    endpoints = _zenoh_endpoints(args) if zen else None
    if args.keyboard:
        from teleop.net.keyboard import run_keyboard

        res = run_keyboard(args.to, rate_hz=args.rate, mode=args.mode, endpoints=endpoints)
        _emit(args, res, f"\nsent {res['sent']} targets, session {res['session']}")
        return 0
    from teleop.net.sender import stream_scenario, stream_trajectory
    from teleop.sources.scripted import make_trajectory

    if args.scenario:
        from teleop.config import load

        cfg = load(args.scenario)
        if cfg.source.kind != "scripted":
            raise TeleopError(f"--scenario {args.scenario}: its [source] is {cfg.source.kind!r}, not a scripted "
                              "operator to replay")
        st = stream_scenario(args.to, cfg, args.duration, mode=args.mode)
        sc = cfg.source
        d = {k: getattr(st, k) for k in ("session", "generated", "sent", "dropped_by_loss")}
        d["scenario"] = args.scenario
        _emit(args, d, f"teleop stream: scenario {args.scenario} ({sc.trajectory} at {sc.rate_hz:g} Hz, noise "
                       f"{1e3 * sc.noise_m:g} mm / {sc.noise_rad:g} rad, jitter +-{1e3 * sc.jitter_s:g} ms, loss "
                       f"{100 * sc.loss:g} %, bursts {100 * sc.burst_prob:g} %) to {args.to}: {d['generated']} "
                       f"targets, {d['sent']} sent, {d['dropped_by_loss']} lost, session {d['session']}")
        return 0

    params = {"circle": {"radius": args.radius, "period_s": args.period},
              "figure8": {"amplitude": args.amplitude, "period_s": args.period},
              "line": {"amplitude": args.amplitude, "period_s": args.period}}.get(args.trajectory, {})
    if args.centre:
        params["centre"] = tuple(float(x) for x in args.centre.replace(",", " ").split())
    traj = make_trajectory(args.trajectory, **params)
    st = stream_trajectory(args.to, traj, args.rate, args.duration, jitter_s=args.jitter, loss=args.loss,
                           reorder=args.reorder, duplicate=args.duplicate, seed=args.seed, mode=args.mode,
                           endpoints=endpoints)
    d = {k: getattr(st, k) for k in ("session", "generated", "sent", "dropped_by_loss", "reordered", "duplicated")}
    _emit(args, d, f"teleop stream: {d['generated']} targets to {args.to} at {args.rate:g} Hz "
                   f"({d['sent']} {'samples' if zen else 'datagrams'} sent, {d['dropped_by_loss']} dropped by "
                   f"--loss, {d['reordered']} reordered, {d['duplicated']} duplicated), session {d['session']}")
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("stream", help="send targets over UDP or zenoh: a scripted trajectory or the keyboard")
    s.add_argument("--to", required=True, help="udp://HOST:PORT or zenoh:KEY (e.g. zenoh:teleop/arm/target)")
    s.add_argument("--trajectory", default="figure8", help="circle, figure8, line, waypoints, hold")
    s.add_argument("--rate", type=float, default=60.0, help="Hz")
    s.add_argument("--duration", type=float, default=10.0, help="s")
    s.add_argument("--mode", choices=["relative", "absolute"], default="relative",
                   help="relative (default): the motion is applied to the ee pose captured at engage")
    s.add_argument("--centre", help='"x y z" centre of the trajectory (absolute mode)')
    s.add_argument("--radius", type=float, default=0.1, help="circle radius, m")
    s.add_argument("--amplitude", type=float, default=0.1, help="figure8 / line amplitude, m")
    s.add_argument("--period", type=float, default=8.0, help="trajectory period, s")
    s.add_argument("--jitter", type=float, default=0.0, help="uniform send-time jitter, +- s")
    s.add_argument("--loss", type=float, default=0.0, help="fraction of targets dropped")
    s.add_argument("--reorder", type=float, default=0.0, help="fraction of targets swapped with the next")
    s.add_argument("--duplicate", type=float, default=0.0, help="fraction of targets sent twice")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--keyboard", action="store_true", help="drive the target from the terminal")
    _zenoh_flags(s)
    s.add_argument("--scenario", metavar="TOML", help="replay a scenario's scripted operator (its [source]: "
                   "trajectory, rate, jitter, loss, noise, bursts, seed), e.g. configs/scenarios/hand_90hz.toml")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_stream)
