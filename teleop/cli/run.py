"""`teleop run`: the live teleop loop."""

from __future__ import annotations

import sys

from teleop.cli._common import EE_HELP, ROBOT_HELP, _emit, _out_dir
from teleop.config import add_sim_flag
from teleop.errors import TeleopError


def _run_config(args):
    from teleop.config import load

    sets = list(args.set or [])
    for flag, key in (("rate", "loop.rate_hz"), ("duration", "run.duration_s"), ("method", "ik.method"),
                      ("alpha", "ik.alpha"), ("robot", "robot.urdf"), ("ee", "robot.ee"), ("sim", "sim.kind")):
        v = getattr(args, flag, None)
        if v is not None:
            sets.append(f"{key}={v}")
    src = getattr(args, "source", None)
    if src:
        if src.startswith("udp://"):
            sets += ["source.kind=udp", f"source.url={src}"]
        elif src.startswith("scripted:"):
            sets += ["source.kind=scripted", f"source.trajectory={src.split(':', 1)[1]}"]
        elif src.startswith("zenoh:"):
            sets += ["source.kind=zenoh", f"zenoh.target_key={src.split(':', 1)[1]}"]
        else:
            raise TeleopError(f"--source {src!r}: expected udp://HOST:PORT, zenoh:KEY or scripted:NAME")
    return load(args.config, sets)


def _check_serve_ports(host: str, ports) -> None:
    """TeleopError unless each port is a free TCP port on host (the served viewer would fail silently)."""
    import socket

    if ports[0][1] == ports[1][1]:
        raise TeleopError(f"--serve-port and --serve-grpc-port must differ, both are {ports[0][1]}")
    for flag, port in ports:
        if not 1 <= port <= 65535:
            raise TeleopError(f"{flag} {port}: a TCP port is 1..65535")
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise TeleopError(f"--serve-bind {host!r}: {exc}") from None
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT is no obstacle; a listener is
            try:
                s.bind(infos[0][4])
            except OSError as exc:
                raise TeleopError(f"{flag} {port}: cannot listen on {host}:{port} ({exc.strerror or exc})") from None


def cmd_run(args) -> int:
    from teleop.runner import Run, format_summary, publishes_state, run
    from teleop.net.session import state_prefix

    if args.serve and args.viewer:
        raise TeleopError("--viewer and --serve: choose one (the native viewer or the web viewer)")
    if args.serve:
        _check_serve_ports(args.serve_bind, (("--serve-port", args.serve_port),
                                             ("--serve-grpc-port", args.serve_grpc_port)))
    cfg = _run_config(args)
    built = Run.build(cfg)
    say = sys.stderr if args.json else sys.stdout
    where = (f"udp://{built.source.address[0]}:{built.source.address[1]}" if cfg.source.kind == "udp"
             else f"scripted:{cfg.source.trajectory}")
    if cfg.source.kind == "zenoh":
        where = f"zenoh:{cfg.zenoh.target_key} ({built.net.endpoints.describe()})"
    if built.net is not None and publishes_state(cfg):
        where += f"; state on zenoh:{state_prefix(cfg.zenoh.target_key, cfg.zenoh.state_prefix)}/state"
    serve, live = None, ""
    if args.serve:
        from teleop.record.rerun_sink import serve_url

        serve = {"bind": args.serve_bind, "grpc_port": args.serve_grpc_port, "web_port": args.serve_port}
        live = (f"teleop run: live view at {serve_url(serve)}" + (f" (listening on {args.serve_bind}: open it with "
                f"this machine's address)" if args.serve_bind != "127.0.0.1" else "") + "\n")
    start = (f"teleop run: start pose: {built.start.reason}; q = "   # after the first-tick line, which callers wait for
             f"[{', '.join(f'{x:.4g}' for x in built.start.q)}]")
    first = lambda: print(f"{live}teleop run: first tick done; {cfg.loop.rate_hz:g} Hz, "  # noqa: E731
                          f"method {cfg.ik.method}, task {built.controller.task_label}, source {where}\n{start}",
                          file=say, flush=True)
    summary = run(cfg, out_dir=_out_dir(cfg, args.out), on_first_tick=first, built=built, live_viewer=args.viewer,
                  serve=serve)
    _emit(args, summary, format_summary(summary))
    rec = summary.get("record") or {}
    failed = summary.get("errors") or rec.get("lost") or rec.get("drops") or rec.get("sink_errors")
    if failed:
        print("teleop run: the log is incomplete (see 'record' / 'errors' in the summary)", file=sys.stderr)
    return 1 if failed else 0


def add_parser(sub) -> None:
    s = sub.add_parser("run", help="the live teleop loop on the simulated arm")
    s.add_argument("--config", help="TOML config (default: built-in defaults, see configs/default.toml)")
    s.add_argument("--robot", metavar="NAME|PATH", help=ROBOT_HELP + " (robot.urdf)")
    s.add_argument("--ee", metavar="FRAME", help=EE_HELP + " (robot.ee)")
    s.add_argument("--source", help="udp://127.0.0.1:PORT, zenoh:KEY (endpoints: [zenoh] / --set zenoh.listen=...) "
                                    "or scripted:NAME (circle, figure8, line, waypoints, hold)")
    s.add_argument("--rate", type=float, help="loop rate, Hz (loop.rate_hz)")
    s.add_argument("--duration", type=float, help="seconds, 0 = until Ctrl-C (run.duration_s)")
    s.add_argument("--method", help="IK method (ik.method)")
    add_sim_flag(s)
    s.add_argument("--alpha", type=float, help="partial-step factor (ik.alpha)")
    s.add_argument("--out", help="run folder (default logs/<timestamp>)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override any config key (repeatable)")
    s.add_argument("--viewer", action="store_true", help="also stream the recording to a live Rerun viewer")
    s.add_argument("--serve", action="store_true",
                   help="serve Rerun's web viewer, connected to the live run (open the URL it prints)")
    s.add_argument("--serve-bind", default="127.0.0.1", metavar="HOST",
                   help="--serve: address the web viewer and its gRPC server listen on (default 127.0.0.1; "
                        "0.0.0.0 shows the run to the local network)")
    s.add_argument("--serve-port", type=int, default=9090, metavar="PORT", help="--serve: the web page's port")
    s.add_argument("--serve-grpc-port", type=int, default=9877, metavar="PORT",
                   help="--serve: the port of the gRPC server the page reads the run from")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_run)
