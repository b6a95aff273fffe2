"""Robot presets (teleop.robots) and the start pose rule, with the real URDFs of the example-robot-data wheel.

Every preset loads, has its end-effector frame and DoF, and starts in a pose that passes the rule (within the
limits, conditioning <= COND_MARGIN * safety.cond_slowdown); its scripted figure-8 at its demo amplitude is
reachable from there. The CLI takes a preset name or a path (`--robot`), lists the presets (`teleop robots`), and
says clearly what is wrong with an unknown name or a missing example-robot-data.
"""

from __future__ import annotations

import importlib.metadata
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from conftest import NO_RT, NO_RT_SET, ROBOTS, erd_urdf_path
from helpers import TELEOP
from teleop import robots
from teleop.config import load
from teleop.errors import InputError, RobotModelError
from teleop.robot import Robot

DOF = {"arm7": 7, "planar2": 2, "panda": 7, "ur3": 6, "ur5": 6, "ur10": 6, "kinova": 6, "z1": 6, "so100": 5,
       "so101": 5, "xarm7": 7}
LIMIT = robots.cond_limit(30.0)  # the default safety.cond_slowdown


def _cli(*args, timeout=120):
    return subprocess.run(TELEOP + list(args), capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------- the presets
def test_the_presets_are_the_arms_asked_for():
    assert set(DOF) <= set(robots.PRESETS)


@pytest.mark.parametrize("name", sorted(robots.PRESETS))
def test_preset_loads_moves_and_starts_in_a_sound_pose(name):
    robot, preset = robots.load_preset(name)
    assert preset is robots.PRESETS[name]
    assert robot.model.frames[robot.ee_frame_id].name == preset.ee
    assert robot.nv == DOF[name]
    assert set(preset.freeze) <= set(robot.locked)            # the grippers are frozen
    assert not set(preset.freeze) & set(robot.joint_names)
    home = robots.start_pose(robot, preset)
    assert home.passes and home.conditioning <= LIMIT, home.reason
    assert robot.within_limits(home.q)
    assert home.reason.startswith(f"{name}: ")
    # it moves: the end-effector Jacobian has full rank there, and a joint step moves the frame
    assert np.linalg.matrix_rank(robot.jacobian(home.q), tol=1e-9) == min(6, robot.nv)
    q1 = robot.integrate(home.q, np.full(robot.nv, 0.05))
    assert np.linalg.norm(robot.fk(q1).translation - robot.fk(home.q).translation) > 1e-3
    # deterministic
    again = robots.start_pose(*robots.load_preset(name))
    assert np.array_equal(again.q, home.q) and again.source == home.source


def test_where_each_home_pose_comes_from():
    src = {n: robots.start_pose(*robots.load_preset(n)) for n in robots.PRESETS}
    assert src["panda"].source == "srdf:default"
    assert src["arm7"].source == "middle" and src["planar2"].source == "middle"
    assert src["ur5"].source == "preset" and src["kinova"].source == "preset"
    # named states that fail the rule are rejected, and the reason says why
    assert src["xarm7"].source == "middle" and "SRDF state 'home' has conditioning" in src["xarm7"].reason
    assert src["z1"].source == "middle" and "SRDF state 'home' has conditioning" in src["z1"].reason
    assert "SRDF state 'arm_up' is outside the joint limits" in src["kinova"].reason
    assert src["so101"].source.startswith("sample ")


def test_arm7_and_planar2_keep_their_start():
    for name, path in (("arm7", ROBOTS / "arm7.urdf"), ("planar2", ROBOTS / "planar2.urdf")):
        robot = Robot.from_urdf(path, "ee")
        for preset in (robots.PRESETS[name], None):
            assert np.array_equal(robots.start_pose(robot, preset).q, robot.middle())


def test_the_default_run_starts_where_it_always_did():
    from teleop.runner import Run

    cfg = load(None, [NO_RT_SET])
    built = Run.build(cfg)
    try:
        arm7 = Robot.from_urdf(ROBOTS / "arm7.urdf", "ee")
        assert np.array_equal(built.q0, arm7.middle())
        assert built.start.source == "middle"
        assert built.source.trajectory.amplitude == 0.1     # the 10 cm figure-8, as before
    finally:
        built.source.close()


def test_srdf_states_are_read_on_the_full_model():
    robot, preset = robots.load_preset("panda")
    q = robots.srdf_state(robot, preset.srdf_path(), "default")
    assert np.allclose(q, [0.0, -0.785398, 0.0, -2.35619, 0.0, 1.5707, 0.785398])
    with pytest.raises(RobotModelError, match="no group state 'nope'"):
        robots.srdf_state(robot, preset.srdf_path(), "nope")
    xarm, xp = robots.load_preset("xarm7")
    assert robots.PRESETS["xarm7"].home_state == "home"
    assert xarm.conditioning(robots.srdf_state(xarm, xp.srdf_path(), "home")) > 1e10   # all zeros: singular


def test_robot_q0_overrides_the_rule():
    robot, preset = robots.load_preset("ur5")
    q0 = [0.1, -1.0, 1.2, -1.5, -1.5, 0.2]
    s = robots.start_pose(robot, preset, q0=q0)
    assert s.source == "robot.q0" and np.allclose(s.q, q0)


# ---------------------------------------------------------------------------- a user's own URDF
def test_own_urdf_with_a_singular_middle_gets_the_automatic_choice():
    path = erd_urdf_path("ur_description/urdf/ur5_robot.urdf")
    p, ee, preset = robots.resolve(str(path), "tool0")
    assert (p, ee, preset) == (path, "tool0", None)
    robot = robots.load(str(path), "tool0")
    assert robot.conditioning(robot.middle()) > 1e10         # all zeros: stretched out
    s = robots.start_pose(robot)
    assert s.source.startswith("sample ") and s.passes and s.conditioning <= LIMIT, s.reason
    margin = robots.LIMIT_MARGIN * (robot.upper - robot.lower)
    assert np.all(s.q >= robot.lower + margin) and np.all(s.q <= robot.upper - margin)
    assert "the middle of the joint ranges has conditioning" in s.reason
    assert np.array_equal(robots.start_pose(robots.load(str(path), "tool0")).q, s.q)   # deterministic


def test_a_stricter_slowdown_makes_arm7_leave_its_middle():
    # arm7's middle has conditioning 13.8: it fails a rule of 0.5 x 20 = 10, and the automatic choice moves on
    robot = Robot.from_urdf(ROBOTS / "arm7.urdf", "ee")
    s = robots.start_pose(robot, None, cond_slowdown=20.0)
    assert s.source.startswith("sample ") and s.conditioning <= 10.0, s.reason
    assert not np.array_equal(s.q, robot.middle())


def test_names_and_paths_resolve():
    assert robots.resolve("arm7")[0] == ROBOTS / "arm7.urdf"
    path, ee, preset = robots.resolve("configs/robots/arm7.urdf")
    assert (path.resolve(), ee, preset) == (ROBOTS / "arm7.urdf", "ee", None)
    assert robots.resolve("panda", "panda_link8")[1] == "panda_link8"
    with pytest.raises(InputError, match="presets: arm7, planar2, panda"):
        robots.resolve("pandaa")
    with pytest.raises(RobotModelError, match="no such URDF file"):
        robots.resolve("configs/robots/nope.urdf")


def test_a_missing_package_names_the_extra():
    with pytest.raises(RobotModelError, match=r"teleop's 'robots' extra \(pip install -e '\.\[robots\]'"):
        robots.erd_robots_dir("teleop-test-no-such-distribution", what="robot preset 'ur5'")


def _site_without_erd(tmp_path: Path) -> Path:
    """A site folder with every entry of this environment's site-packages but example-robot-data's metadata:
    to importlib.metadata the wheel is not installed (its data files would still be on disk)."""
    dist = importlib.metadata.distribution(robots.ERD_DIST)
    site_dir = Path(str(dist.locate_file("")))
    mirror = tmp_path / "site"
    mirror.mkdir()
    hidden = 0
    for entry in site_dir.iterdir():
        if entry.name.lower().startswith("example_robot_data-") and entry.name.endswith(".dist-info"):
            hidden += 1
            continue
        (mirror / entry.name).symlink_to(entry)
    assert hidden == 1
    return mirror


def test_without_example_robot_data_a_preset_is_a_clear_error(tmp_path):
    mirror = _site_without_erd(tmp_path)
    boot = (f"import site, sys; site.addsitedir({str(mirror)!r}); from teleop.cli import main; "
            "sys.exit(main(sys.argv[1:]))")

    def cli(*args):
        return subprocess.run([sys.executable, "-S", "-c", boot, *args], capture_output=True, text=True, timeout=120)

    out = cli("ik", "--robot", "ur5", "--target", "0.3 0.1 0.4")
    assert out.returncode == 2, out.stderr
    assert "robot preset 'ur5' needs the example-robot-data package" in out.stderr
    assert "'robots' extra" in out.stderr and "Traceback" not in out.stderr
    out = cli("robots", "--json")                 # still lists them: the repo's arms available, the others not
    assert out.returncode == 0, out.stderr
    rows = {r["name"]: r for r in json.loads(out.stdout)["robots"]}
    assert rows["arm7"]["available"] and not rows["ur5"]["available"]
    assert "'robots' extra" in rows["ur5"]["error"]


# ---------------------------------------------------------------------------- the demo size fits the arm
def _figure8_reachable(name: str, points: int = 48):
    """IK (dls, warm-started along the path, no restarts) at `points` points of the scripted figure-8 at the
    preset's demo amplitude, placed at the home pose as `teleop run` places it: the pose task on a 6- or 7-DoF arm,
    the position task on a 5-DoF one (it cannot hold a fixed orientation while it moves). Returns the points not
    reached and the largest conditioning on the way."""
    from teleop.ik.solve import solve
    from teleop.runner import scripted_trajectory

    robot, preset = robots.load_preset(name)
    home = robots.start_pose(robot, preset)
    cfg = load(None, {"robot.urdf": name, "source.trajectory": "figure8", "source.period_s": 1.0})
    traj = scripted_trajectory(cfg, robot.fk(home.q))
    assert traj.amplitude == preset.demo_amplitude_m
    task = "pose" if robot.nv >= 6 else "position"
    q, missed, worst = home.q, 0, 0.0
    for t in np.linspace(0.0, 1.0, points, endpoint=False):
        pos, quat = traj(t)
        T = pin.XYZQUATToSE3(np.r_[pos, quat])
        res = solve(robot, T if task == "pose" else T.translation, task=task, q0=q)
        missed += not res.converged
        if res.converged:
            q = res.q
            worst = max(worst, robot.conditioning(q))
    return missed, worst


@pytest.mark.parametrize("name", [n for n in robots.PRESETS if n != "planar2"])
def test_the_demo_figure8_is_reachable_from_home(name):
    # planar2 is left out: its home (the middle of its ranges, kept as it always was) is the arm stretched out
    # along x, and the figure-8 moves along x: half of it is out of reach whatever its size.
    missed, worst = _figure8_reachable(name)
    assert missed == 0
    assert worst < 30.0          # never where the controller starts slowing down (safety.cond_slowdown)


def test_the_config_amplitude_overrides_the_preset():
    from teleop.runner import scripted_trajectory

    robot = robots.load("so101")
    cfg = load(None, {"robot.urdf": "so101", "source.amplitude_m": 0.07})
    assert scripted_trajectory(cfg, robot.fk(robot.middle())).amplitude == 0.07
    cfg = load(None, {"robot.urdf": "so101", "source.trajectory": "circle"})
    assert scripted_trajectory(cfg, robot.fk(robot.middle())).radius == robots.PRESETS["so101"].demo_amplitude_m


# ---------------------------------------------------------------------------- the CLI
def test_teleop_robots_lists_the_presets():
    out = _cli("robots", "--json")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)["robots"]
    assert [r["name"] for r in rows] == list(robots.PRESETS)
    for r in rows:
        assert r["available"], r
        assert r["dof"] == DOF[r["name"]]
        assert r["home"]["passes"] and r["home"]["conditioning"] <= LIMIT
        assert r["ee"] == robots.PRESETS[r["name"]].ee and Path(r["path"]).is_file()
    text = _cli("robots")
    assert text.returncode == 0 and all(n in text.stdout for n in robots.PRESETS)


def test_run_with_a_preset_reports_its_start_pose(tmp_path):
    out = _cli("run", "--robot", "ur5", "--duration", "0.3", *NO_RT, "--json", "--out", str(tmp_path / "run"))
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["start_pose"]["source"] == "preset" and s["start_pose"]["passes"]
    assert s["start_pose"]["robot"] == "ur5" and s["start_pose"]["ee"] == "tool0"
    assert "teleop run: start pose: ur5: the preset's home pose" in out.stderr
    assert s["ticks"] > 0 and not s.get("errors")
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["start_pose"]["q"] == s["start_pose"]["q"]


def test_run_with_a_frozen_gripper_replays_bit_identically(tmp_path):
    # z1's end-effector frame is on its gripper joint, frozen by the preset: the log must say so for replay
    out = _cli("run", "--robot", "z1", "--duration", "0.3", *NO_RT, "--json", "--out", str(tmp_path / "run"))
    assert out.returncode == 0, out.stderr
    rep = _cli("replay", str(tmp_path / "run"), "--strict", "--json")
    assert rep.returncode == 0, rep.stdout[-2000:] + rep.stderr


def test_run_with_a_path_works_as_before(tmp_path):
    out = _cli("run", "--robot", "configs/robots/arm7.urdf", "--ee", "ee", "--duration", "0.2", *NO_RT, "--json",
               "--out", str(tmp_path / "run"))
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    arm7 = Robot.from_urdf(ROBOTS / "arm7.urdf", "ee")
    assert s["start_pose"]["source"] == "middle" and s["start_pose"]["q"] == [float(x) for x in arm7.middle()]


@pytest.mark.parametrize("cmd", [["run", "--duration", "0.1", *NO_RT], ["ik", "--target", "0.3 0.1 0.4"],
                                 ["bench", "ik", "--n", "2"], ["compare", "--source", "scripted:hold"],
                                 ["demo", "--offline", "--n", "1"]])
def test_an_unknown_robot_is_exit_2_listing_the_presets(cmd):
    out = _cli(*cmd, "--robot", "pandaa")
    assert out.returncode == 2, out.stderr
    assert "robot 'pandaa': not a preset (did you mean 'panda'?)" in out.stderr
    assert "presets: arm7, planar2, panda, ur3" in out.stderr and "Traceback" not in out.stderr


def test_an_unknown_ee_frame_is_exit_2():
    out = _cli("ik", "--robot", "panda", "--ee", "nope", "--target", "0.3 0.1 0.4")
    assert out.returncode == 2 and "unknown end-effector frame 'nope'" in out.stderr


def test_ik_bench_compare_and_demo_take_a_preset():
    ur5 = robots.load("ur5")
    home = robots.start_pose(ur5, robots.PRESETS["ur5"])
    p = ur5.fk(home.q).translation + [0.02, 0.0, 0.0]
    out = _cli("ik", "--robot", "ur5", "--task", "position", "--target", " ".join(map(str, p)), "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["robot"] == "ur5" and d["ee"] == "tool0" and len(d["joint_names"]) == 6
    out = _cli("bench", "ik", "--robot", "so101", "--n", "3", "--methods", "dls", "--task", "position", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["nv"] == 5
    out = _cli("compare", "--source", "scripted:figure8", "--robot", "panda", "--duration", "0.3", "--methods", "dls",
               *NO_RT, "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["ee"] == "panda_hand_tcp" and d["nv"] == 7
    out = _cli("demo", "--offline", "--robot", "xarm7", "--n", "2")
    assert out.returncode == 0, out.stderr
    assert "link_eef" in out.stdout
