"""`teleop bench WHAT`: the benchmarks' command line (the benchmarks are teleop.bench*)."""

from __future__ import annotations

import sys

from teleop.config import add_sim_flag
from teleop.cli._common import _emit, _robot, _robot_flags
from teleop.errors import InputError, TeleopError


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
                               realtime=args.realtime, cpu=args.cpu, urdf=args.robot, ee=args.ee,
                               rotations=args.rotations, sim=args.sim or "kinematic")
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


def add_parser(sub) -> None:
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
    add_sim_flag(s)
    s.add_argument("--rotations", type=int, default=6,
                   help="loop: rounds in which native, python and floor take turns (default 6), --duration split evenly")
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
