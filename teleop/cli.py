"""The `teleop` command line. Every reporting command takes --json and then prints one JSON object.

Exit codes: 0 ok, 1 the job ran but failed (e.g. IK did not converge), 2 bad input or configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from teleop.errors import InputError, TeleopError

ROBOTS_DIR = Path(__file__).resolve().parent.parent / "configs" / "robots"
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


def _emit(args, obj: dict, text: str) -> None:
    print(json.dumps(obj) if args.json else text)


# ------------------------------------------------------------------ teleop methods
def cmd_methods(args) -> int:
    from teleop.ik.methods import METHODS

    rows = [{"name": m.name, "shapes": sorted(m.shapes), "alpha": m.alpha, "max_iters": m.max_iters,
             "summary": m.summary} for m in METHODS.values()]
    text = "\n".join(f"{r['name']:<11} J: {'/'.join(r['shapes']):<18} alpha={r['alpha']:<4} {r['summary']}"
                     for r in rows)
    _emit(args, {"methods": rows}, text)
    return 0


# ------------------------------------------------------------------ teleop robots
def cmd_robots(args) -> int:
    from teleop.config import FIELDS
    from teleop.robots import COND_MARGIN, format_table, table

    slowdown = FIELDS["safety.cond_slowdown"].default
    rows = table(slowdown)
    _emit(args, {"robots": rows, "cond_slowdown": slowdown, "cond_limit": COND_MARGIN * slowdown}, format_table(rows))
    return 0


# ------------------------------------------------------------------ teleop ik
def cmd_ik(args) -> int:
    from teleop.ik.methods import StepState
    from teleop.ik.solve import solve
    from teleop.pose import parse_pose, pq_from_se3

    from teleop.robots import start_pose

    robot, preset = _robot_preset(args.robot, args.ee)
    T = parse_pose(args.target)
    target = T if args.task == "pose" else T.translation
    q0 = (start_pose(robot, preset).q if args.q0 is None
          else np.array([float(x) for x in args.q0.replace(",", " ").split()]))
    res = solve(robot, target, method=args.method, task=args.task, alpha=args.alpha, max_iters=args.max_iters,
                restarts=args.restarts, seed=args.seed, q0=q0, tol_pos=args.tol_pos, tol_rot=args.tol_rot,
                state=StepState(damping=args.damping), kernel=args.kernel)
    p, quat = pq_from_se3(robot.fk(res.q))
    out = res.as_dict() | {"robot": str(args.robot or DEFAULT_ROBOT), "ee": robot.ee_frame,
                           "joint_names": robot.joint_names, "ee_position_m": p.tolist(),
                           "ee_quat_xyzw": quat.tolist()}
    text = (f"{res.status}: method {res.method}, task {res.task}, {res.iterations} iterations, "
            f"{res.restarts_used} restarts\n"
            f"  position error {res.pos_err:.3g} m, rotation error {res.rot_err:.3g} rad\n"
            f"  q = {np.array2string(res.q, precision=5, max_line_width=200)}\n"
            f"  ee = {np.array2string(p, precision=5)}  quat xyzw {np.array2string(quat, precision=5)}")
    _emit(args, out, text)
    return 0 if res.converged else 1


# ------------------------------------------------------------------ teleop bench
def _paths(text):
    if not text:
        return None
    paths = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [p for p in paths if p not in ("compiled", "numpy")]
    if bad or not paths:
        raise InputError(f"--paths takes compiled and/or numpy, got {text!r}")
    if "compiled" in paths:
        from teleop.ik import kernel
        kernel.resolve("on")
    return paths


def cmd_bench(args) -> int:
    from teleop import bench

    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    if args.what == "ik":
        robot = _robot(args.robot, args.ee)
        res = bench.bench_ik(robot, n=1000 if args.n is None else args.n, seed=args.seed, methods=methods,
                             task=args.task, start=args.start, restarts=args.restarts, paths=_paths(args.paths),
                             tracik_timeout=args.tracik_timeout)
        _emit(args, res, bench.format_ik_table(res))
        return 0
    if args.what == "tick":
        robot = _robot(args.robot, args.ee)
        ticks = args.ticks if args.ticks is not None else args.n if args.n is not None else 20000
        res = bench.bench_tick(robot, ticks=ticks, methods=methods, seed=args.seed, warmup=args.warmup,
                               interleave=args.interleave, paths=_paths(args.paths))
        _emit(args, res, bench.format_tick_table(res))
        return 0
    if args.what == "loop":
        if methods and len(methods) != 1:
            raise TeleopError(f"bench loop runs one method, got --methods {args.methods!r}")
        res = bench.bench_loop(duration_s=60.0 if args.duration is None else args.duration, rate_hz=args.rate,
                               method=methods[0] if methods else "dls", record=args.record,
                               realtime=args.realtime, cpu=args.cpu, urdf=args.robot, ee=args.ee)
        _emit(args, res, bench.format_loop_table(res))
        return 0
    if args.what == "record":
        if methods and len(methods) != 1:
            raise TeleopError(f"bench record uses one method, got --methods {args.methods!r}")
        res = bench.bench_record(puts=bench.RECORD_PUTS if args.puts is None else args.puts,
                                 rows=bench.RECORD_ROWS if args.rows is None else args.rows,
                                 paced_puts=bench.RECORD_PACED_PUTS if args.paced_puts is None else args.paced_puts,
                                 rate_hz=args.rate, method=methods[0] if methods else "dls", urdf=args.robot,
                                 ee=args.ee, seed=args.seed)
        _emit(args, res, bench.format_record_table(res))
        return 0
    if args.what == "replay":
        res = bench.bench_replay(log=args.log, duration_s=60.0 if args.duration is None else args.duration,
                                 repeat=args.repeat, python_runs=args.python_runs)
        _emit(args, res, bench.format_replay_table(res))
        return 0
    if args.what == "zenoh":
        from teleop.bench.zenoh import bench_zenoh, format_zenoh_table

        res = bench_zenoh(duration_s=60.0 if args.duration is None else args.duration, rate_hz=args.rate,
                          target_rate_hz=args.target_rate, method=methods[0] if methods else "dls")
        _emit(args, res, format_zenoh_table(res))
        return 0
    if args.what == "filters":
        from teleop.bench import filters as bf

        names = [m.strip() for m in args.scenarios.split(",") if m.strip()] if args.scenarios else bf.NOISY
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()] if args.seeds else []
        res = bf.bench_filters(names, seconds=8.0 if args.duration is None else args.duration, seeds=seeds,
                               say=lambda m: print(m, file=sys.stderr, flush=True))
        _emit(args, res, bf.format_filters_table(res))
        return 0
    if args.what == "serve":
        from teleop.bench.serve import bench_serve, format_serve_table

        res = bench_serve(duration_s=20.0 if args.duration is None else args.duration, rate_hz=args.rate,
                          say=lambda m: print(m, file=sys.stderr, flush=True))
        _emit(args, res, format_serve_table(res))
        return 0
    raise TeleopError(f"unknown benchmark {args.what!r}")


# ------------------------------------------------------------------ teleop run
def _run_config(args):
    from teleop.config import load

    sets = list(args.set or [])
    for flag, key in (("rate", "loop.rate_hz"), ("duration", "run.duration_s"), ("method", "ik.method"),
                      ("alpha", "ik.alpha"), ("robot", "robot.urdf"), ("ee", "robot.ee")):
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


def _out_dir(cfg, out: str | None) -> Path:
    import time as _time

    return Path(out or cfg.run.out or Path("logs") / _time.strftime("%Y%m%d-%H%M%S"))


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
    from teleop.zenoh_net import state_prefix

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


# ------------------------------------------------------------------ teleop info
def cmd_info(args) -> int:
    from teleop.info import format_info, info

    path = Path(args.log)
    if not path.exists():
        raise TeleopError(f"no such log: {path}")
    d = info(path)
    _emit(args, d, format_info(d))
    return 0


# ------------------------------------------------------------------ teleop stream
def _zenoh_endpoints(args):
    """--connect / --listen / --scouting of `stream` and `watch` (zenoh only)."""
    from teleop.zenoh_net import Endpoints

    return Endpoints.client_side(args.connect, args.listen, args.scouting)


def cmd_stream(args) -> int:
    zen = args.to.startswith("zenoh:")
    if not zen and (args.connect or args.listen or args.scouting):
        raise TeleopError("--connect, --listen and --scouting are for --to zenoh:KEY")
    endpoints = _zenoh_endpoints(args) if zen else None
    if args.keyboard:
        from teleop.keyboard import run_keyboard

        res = run_keyboard(args.to, rate_hz=args.rate, mode=args.mode, endpoints=endpoints)
        _emit(args, res, f"\nsent {res['sent']} targets, session {res['session']}")
        return 0
    from teleop.sender import stream_scenario, stream_trajectory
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


# ------------------------------------------------------------------ teleop watch
def cmd_watch(args) -> int:
    from teleop.watch import check_url, format_watch, watch

    res = watch(check_url(args.prefix), _zenoh_endpoints(args), duration_s=args.duration or None,
                raw=sys.stdout if args.raw else None, out=sys.stderr if (args.raw or args.json) else sys.stdout,
                interval_s=args.interval, stale_s=args.stale, until_final=args.until_final)
    if not args.raw:
        _emit(args, res, format_watch(res))
    else:
        print(format_watch(res), file=sys.stderr)
    return 0 if res["arms"] else 1


# ------------------------------------------------------------------ teleop demo
def cmd_demo(args) -> int:
    """The main job: a streamer process sends a 60 Hz figure-8 over UDP to a live `teleop run`."""
    import subprocess

    from teleop.config import load
    from teleop.runner import Run, format_summary, run

    from teleop.robots import demo_amplitude_m

    if args.offline:
        return _offline_demo(args)
    sets = ["source.kind=udp", "source.url=udp://127.0.0.1:0", f"run.duration_s={args.duration + 1}"]
    sets += [f"robot.urdf={args.robot}"] * bool(args.robot) + [f"robot.ee={args.ee}"] * bool(args.ee)
    cfg = load(None, sets)
    built = Run.build(cfg)
    port = built.source.address[1]
    amplitude = demo_amplitude_m(cfg.robot.urdf)
    cmd = [sys.executable, "-m", "teleop.cli", "stream", "--to", f"udp://127.0.0.1:{port}", "--trajectory",
           "figure8", "--rate", "60", "--jitter", "0.003", "--duration", str(args.duration), "--mode", "relative",
           "--amplitude", f"{amplitude!r}", "--period", "5"]
    print(f"teleop demo: live teleop of {built.robot.model.name} at {cfg.loop.rate_hz:g} Hz; a streamer process "
          f"sends a 60 Hz figure-8 of amplitude {amplitude:g} m (relative mode) to udp://127.0.0.1:{port} for "
          f"{args.duration:g} s", flush=True)
    print(f"teleop demo: start pose: {built.start.reason}", flush=True)
    print(f"teleop demo: IK method {cfg.ik.method}, task {built.controller.task_label}, on the "
          f"{built.controller.path} path"
          + ("" if built.controller.path == "compiled" else " (the C++ kernel is not in use)"), flush=True)
    sender = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)

    def first_tick():
        up = _process_age_s()
        print("teleop run: first tick done" + ("" if up is None else f", start-up {up:.2f} s after the process "
                                               "started (imports, robot model, kernel, logs)"), flush=True)

    try:
        summary = run(cfg, out_dir=_out_dir(cfg, None), built=built, on_first_tick=first_tick)
    finally:
        out, _ = sender.communicate(timeout=30)
    print(out.strip())
    print(format_summary(summary))
    return 0


def _process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc; None elsewhere), to 1 / CLK_TCK."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = int(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


def _offline_demo(args) -> int:
    """Offline IK on the 7-DoF arm (or --robot), every method, with a summary."""
    from teleop.ik.methods import METHODS
    from teleop.ik.solve import solve
    from teleop.robots import start_pose

    robot, preset = _robot_preset(args.robot, args.ee)
    start = start_pose(robot, preset)
    rng = np.random.default_rng(args.seed)
    targets = [robot.fk(robot.random_q(rng)) for _ in range(args.n)]
    print(f"teleop demo --offline: IK on {robot.model.name} ({robot.nv} joints, ee frame {robot.ee_frame!r}), "
          f"{args.n} random reachable poses, cold start at the start pose ({start.source}), up to 10 seeded restarts")
    print(f"{'method':<11} {'solved':>7} {'restarts':>9} {'iters med':>10} {'pos err max':>12} {'rot err max':>12}")
    for m in METHODS.values():
        if not m.accepts((6, robot.nv)):
            print(f"{m.name:<11} {'-':>7}  (needs a {' or '.join(sorted(m.shapes))} Jacobian; this task is "
                  f"6x{robot.nv})")
            continue
        res = [solve(robot, T, method=m.name, restarts=10, seed=i, q0=start.q) for i, T in enumerate(targets)]
        ok = [r for r in res if r.converged]
        print(f"{m.name:<11} {len(ok):>3}/{len(res):<3} {sum(r.restarts_used for r in res):>9} "
              f"{np.median([r.iterations for r in res]):>10.0f} {max(r.pos_err for r in res):>12.2e} "
              f"{max(r.rot_err for r in res):>12.2e}")
    return 0


def _zenoh_flags(s) -> None:
    s.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh: connect to this endpoint (repeatable; default tcp/127.0.0.1:7447, the run's default)")
    s.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh: listen on this endpoint (repeatable; default none; beyond the host it warns)")
    s.add_argument("--scouting", action="store_true", help="zenoh: multicast scouting on (discover peers on the LAN)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleop", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("robots", help="list the robot presets: DoF, ee frame, home pose and its conditioning, files")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_robots)

    s = sub.add_parser("methods", help="list the IK methods and the Jacobian shapes they accept")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_methods)

    s = sub.add_parser("ik", help="solve IK offline for one target pose")
    _robot_flags(s)
    s.add_argument("--task", choices=["pose", "position"], default="pose")
    s.add_argument("--target", required=True, help='"x y z qx qy qz qw" (m, quaternion xyzw) or "x y z"')
    s.add_argument("--method", default="dls")
    s.add_argument("--alpha", type=float, help="partial-step factor (default: the method's)")
    s.add_argument("--damping", type=float, default=1e-4,
                   help="dls: the damping floor lambda (default 1e-4, solve()'s OFFLINE_DAMPING; the controller's: "
                        "3e-3)")
    s.add_argument("--max-iters", type=int)
    s.add_argument("--restarts", type=int, help="seeded random restarts, stopping at the first attempt within the "
                                                 "tolerances (default: solve()'s DEFAULT_RESTARTS, 30)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--q0", help="start configuration, nq numbers (default: the robot's start pose, teleop robots)")
    s.add_argument("--tol-pos", type=float, default=1e-6, help="m")
    s.add_argument("--tol-rot", type=float, default=1e-5, help="rad")
    s.add_argument("--kernel", choices=["auto", "on", "off"], default="auto",
                   help="the compiled C++ kernel (on), the numpy reference (off), or the kernel when built (auto)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_ik)

    s = sub.add_parser("bench", help="benchmarks: ik (offline IK), tick (controller tick vs placo's), "
                                     "loop (the live loop's timing), record (Recorder.put, the sinks' throughput), "
                                     "zenoh (sender -> applied latency over zenoh, the loop's lateness beside UDP), "
                                     "filters (input filters: jerk and lag per scenario), serve (the loop's "
                                     "lateness with the web viewer attached), replay (`teleop replay` speed "
                                     "in fresh processes, with and without writing, vs issue 7's 100x)")
    s.add_argument("what", choices=["ik", "tick", "loop", "record", "zenoh", "filters", "serve", "replay"])
    s.add_argument("--scenarios", help="filters: comma-separated scenario names (default: the noisy ones)")
    s.add_argument("--seeds", help="filters: also run each scenario's filter with these source seeds (e.g. 2,3,4)")
    _robot_flags(s, "ik, tick, loop, record: ")
    s.add_argument("--n", type=int, help="ik: number of poses (default 1000); tick: same as --ticks")
    s.add_argument("--ticks", type=int, help="tick: timed ticks per method (default 20000)")
    s.add_argument("--warmup", type=int, default=500, help="tick: untimed ticks before the timed ones")
    s.add_argument("--interleave", choices=["pairs", "all"], default="pairs",
                   help="tick: each method beside its own placo (pairs, default) or every lane in one pass (all)")
    s.add_argument("--duration", type=float, help="loop, zenoh: seconds per variant (default 60); filters: "
                                                    "simulated seconds per run (default 8); serve: seconds per variant "
                                                    "(20); replay: seconds of the live run recorded without --log (60)")
    s.add_argument("--log", help="replay: the run to replay (a run folder or its run.mcap); default: record a live "
                                 "`teleop run` with the defaults for --duration s into a temporary folder")
    s.add_argument("--repeat", type=int, default=5, help="replay: repetitions of each variant (default 5)")
    s.add_argument("--python-runs", type=int, default=1,
                   help="replay: repetitions that also replay on the Python chain, the slow reference (default 1; "
                        "0: none)")
    s.add_argument("--target-rate", type=float, default=97.0,
                   help="zenoh: targets per second (default 97: not a divisor of the loop rate, so every phase occurs)")
    s.add_argument("--rate", type=float, default=1000.0, help="loop: Hz; record: the rows' rate and the paced puts'")
    s.add_argument("--record", action="store_true",
                   help="loop: record the live loop (MCAP + Rerun, a temporary folder); report drops, rows written")
    s.add_argument("--puts", type=int, help="record: Recorder.put calls timed back to back (default 100000)")
    s.add_argument("--paced-puts", type=int, help="record: puts timed at --rate, as the loop waits (default 10000)")
    s.add_argument("--rows", type=int, help="record: rows through the sinks offline (default 60000)")
    s.add_argument("--realtime", nargs="?", const="true", default="auto", choices=["auto", "true", "false"],
                   help="loop: loop.realtime (default auto: SCHED_FIFO, memory lock and pinning where granted; "
                        "--realtime alone = true: required, exit 2 when refused; false: none)")
    s.add_argument("--cpu", default="auto", help="loop: loop.cpu, the loop thread's CPU (default auto: the last one "
                                                 "with real time on; -1: no pinning)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--methods", help="comma-separated; ik: methods, placo and/or trac-ik, or all (default: solve()'s "
                                     "dls, placo, and trac-ik when installed; all: every method that fits too); "
                                     "tick: methods (default: every method that fits), placo "
                                     "always runs beside them; loop, record: one method (default dls)")
    s.add_argument("--task", choices=["pose", "position"], default="pose", help="ik")
    s.add_argument("--start", choices=["middle", "near"], default="middle", help="ik")
    s.add_argument("--restarts", type=int, help="ik: seeded random restarts per pose (default: solve()'s, 30)")
    s.add_argument("--tracik-timeout", type=float, help="ik: TRAC-IK's time limit per solve, s (default 0.005)")
    s.add_argument("--paths", help="ik, tick: IK code paths, comma-separated: compiled (the C++ kernel), numpy "
                                   "(the reference); default both when the kernel is built")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_bench)

    s = sub.add_parser("run", help="the live teleop loop on the simulated arm")
    s.add_argument("--config", help="TOML config (default: built-in defaults, see configs/default.toml)")
    s.add_argument("--robot", metavar="NAME|PATH", help=ROBOT_HELP + " (robot.urdf)")
    s.add_argument("--ee", metavar="FRAME", help=EE_HELP + " (robot.ee)")
    s.add_argument("--source", help="udp://127.0.0.1:PORT, zenoh:KEY (endpoints: [zenoh] / --set zenoh.listen=...) "
                                    "or scripted:NAME (circle, figure8, line, waypoints, hold)")
    s.add_argument("--rate", type=float, help="loop rate, Hz (loop.rate_hz)")
    s.add_argument("--duration", type=float, help="seconds, 0 = until Ctrl-C (run.duration_s)")
    s.add_argument("--method", help="IK method (ik.method)")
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

    s = sub.add_parser("info", help="what a recorded run holds: ticks, channels, drops, statistics, fingerprint")
    s.add_argument("log", help="a run folder or its run.mcap")
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=cmd_info)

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

    from teleop.compare import add_compare_parser
    from teleop.replay import add_replay_parser

    add_replay_parser(sub)
    add_compare_parser(sub)

    s = sub.add_parser("demo", help="the main job: a 60 Hz figure-8 streamed over UDP to a live run")
    s.add_argument("--duration", type=float, default=10.0, help="s of streaming")
    s.add_argument("--offline", action="store_true", help="offline IK on the 7-DoF arm (or --robot) instead")
    _robot_flags(s)
    s.add_argument("--n", type=int, default=20, help="--offline: number of poses")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=cmd_demo)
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


if __name__ == "__main__":
    sys.exit(main())
