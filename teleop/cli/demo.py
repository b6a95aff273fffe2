"""`teleop demo`: the main job, live (a streamer process to a `teleop run`) or --offline."""

from __future__ import annotations

import os
import sys

import numpy as np

from teleop.cli._common import _out_dir, _robot_flags, _robot_preset
from teleop.config import add_sim_flag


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
    sets += [f"sim.kind={args.sim}"] * bool(getattr(args, "sim", None))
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


def add_parser(sub) -> None:
    s = sub.add_parser("demo", help="the main job: a 60 Hz figure-8 streamed over UDP to a live run")
    s.add_argument("--duration", type=float, default=10.0, help="s of streaming")
    add_sim_flag(s)
    s.add_argument("--offline", action="store_true", help="offline IK on the 7-DoF arm (or --robot) instead")
    _robot_flags(s)
    s.add_argument("--n", type=int, default=20, help="--offline: number of poses")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(fn=cmd_demo)
