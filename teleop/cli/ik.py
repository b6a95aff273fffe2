"""`teleop ik`: IK offline for one target pose."""

from __future__ import annotations

import numpy as np

from teleop.cli._common import DEFAULT_ROBOT, _emit, _robot_flags, _robot_preset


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


def add_parser(sub) -> None:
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
