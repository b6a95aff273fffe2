"""teleop.config: schema, layering (defaults -> file -> overrides), errors naming key and source, round trip."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from teleop import config
from teleop.config import Config, ConfigError, dump, load, schema_table
from teleop.control.shaping import ShapingConfig
from teleop.errors import TeleopError
from teleop.ik.methods import METHODS

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TOML = ROOT / "configs" / "default.toml"


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "x.toml"
    p.write_text(text)
    return p


def test_defaults():
    cfg = load()
    assert cfg == Config()
    assert cfg.loop.rate_hz == 1000.0 and cfg.loop.spin_margin_s == 0.0002 and cfg.loop.realtime == "auto"
    assert cfg.loop.cpu == "auto" and cfg.loop.priority == 50
    assert cfg.robot.urdf == "configs/robots/arm7.urdf" and cfg.robot.ee == "" and cfg.robot.q0 == ()
    assert cfg.ik.method == "dls" and cfg.ik.steps_per_tick == 1 and cfg.ik.damping == 0.003
    assert cfg.safety.hold_after_s == 0.1 and cfg.safety.halt_after_s == 0.5
    assert cfg.safety.cond_slowdown == 30.0 and cfg.safety.cond_halt == 100.0
    assert cfg.shaping.default_period_s == 1.0 / 60.0
    assert cfg.source.kind == "scripted" and cfg.source.trajectory == "figure8" and cfg.source.max_per_poll == 64
    assert cfg.sim.lag_tau_s == 0.0 and cfg.run.duration_s == 10.0 and cfg.run.out == ""


def test_frozen():
    cfg = load()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.loop.rate_hz = 5.0


def test_schema_complete():
    assert set(config.SECTIONS) == {"loop", "robot", "ik", "safety", "shaping", "source", "sim", "run", "record",
                                   "zenoh"}
    for key, f in config.FIELDS.items():
        m = f.metadata
        assert m["doc"], key
        if isinstance(f.default, (int, float)) and not isinstance(f.default, bool):
            assert m["lo"] is not None and m["hi"] is not None, key
    assert config.FIELDS["ik.method"].metadata["choices"] == tuple(METHODS)


def test_default_file_equals_defaults():
    assert load(DEFAULT_TOML) == load()
    text = DEFAULT_TOML.read_text()
    for key in config.FIELDS:  # every key is in the file, with a comment
        name = key.split(".")[1]
        line = next(ln for ln in text.splitlines() if ln.startswith(f"{name} ="))
        assert "#" in line, key


def test_file_layer(tmp_path):
    p = write(tmp_path, '[loop]\nrate_hz = 500\n[ik]\nmethod = "pinv"\n[robot]\nq0 = [0, 0.5, 1]\n')
    cfg = load(p)
    assert cfg.loop.rate_hz == 500.0 and isinstance(cfg.loop.rate_hz, float)  # int accepted for float
    assert cfg.ik.method == "pinv" and cfg.robot.q0 == (0.0, 0.5, 1.0)
    assert cfg.safety == load().safety


@pytest.mark.parametrize("text, words", [
    ("[loop]\nrat_hz = 5\n", ["unknown key 'loop.rat_hz'", "did you mean 'loop.rate_hz'"]),
    ("[lop]\nrate_hz = 5\n", ["unknown section 'lop'", "did you mean 'loop'"]),
    ("extra = 1\n", ["unknown section 'extra'"]),
    ("[loop.x]\na = 1\n", ["unknown key 'loop.x'"]),
    ('[loop]\nrate_hz = "fast"\n', ["loop.rate_hz", "must be a number"]),
    ("[loop]\nrate_hz = true\n", ["loop.rate_hz", "must be a number"]),
    ("[loop]\ncpu = true\n", ["loop.cpu", "must be 'auto' or an integer"]),
    ("[loop]\ncpu = 1.5\n", ["loop.cpu", "must be 'auto' or an integer"]),
    ('[loop]\ncpu = "last"\n', ["loop.cpu", "must be 'auto' or an integer"]),
    ("[loop]\ncpu = -2\n", ["loop.cpu = -2 must be 'auto' or in [-1, 4095]"]),
    ("[loop]\nrealtime = 1\n", ["loop.realtime", "must be 'auto' or true or false"]),
    ('[loop]\nrealtime = "yes"\n', ["loop.realtime", "must be 'auto' or true or false"]),
    ("[loop]\npriority = 100\n", ["loop.priority = 100 must be in [1, 99]"]),
    ("[robot]\nee = 3\n", ["robot.ee", "a string"]),
    ('[robot]\nq0 = [1, "a"]\n', ["robot.q0", "list of finite numbers"]),
    ("[robot]\nq0 = [1, true]\n", ["robot.q0", "list of finite numbers"]),
    ("[robot]\nq0 = [1, nan]\n", ["robot.q0", "list of finite numbers"]),
    ("[loop]\nrate_hz = 0.5\n", ["loop.rate_hz = 0.5 must be in [1, 10000] Hz"]),
    ("[loop]\nrate_hz = nan\n", ["loop.rate_hz"]),
    ("[ik]\nsteps_per_tick = 51\n", ["ik.steps_per_tick", "[1, 50]"]),
    ("[safety]\nvelocity_scale = 0\n", ["safety.velocity_scale", "(0, 1]"]),
    ('[ik]\nmethod = "newton"\n', ["ik.method = 'newton' must be one of pinv, left-pinv"]),
    ('[source]\nkind = "zmq"\n', ["source.kind", "udp, scripted"]),
    ('[source]\ntrajectory = "spiral"\n', ["source.trajectory"]),
    ('[source]\nurl = "tcp://x"\n', ["source.url", "udp://HOST:PORT"]),
    ("[safety]\nhalt_after_s = 0.05\n", ["safety.halt_after_s = 0.05 must be >= safety.hold_after_s (0.1)"]),
    ("[safety]\nhold_after_s = 0.6\n", ["safety.halt_after_s = 0.5 must be >= safety.hold_after_s (0.6)"]),
    ("[safety]\ncond_halt = 30\n", ["safety.cond_halt", "> safety.cond_slowdown"]),
    ("[source]\nrate_hz = 200\n", ["source.jitter_s", "< 0.5 / source.rate_hz"]),
    ("[shaping]\ndefault_period_s = 0.5\n", ["shaping.default_period_s"]),
    ("[shaping]\nmin_period_s = 0.3\n", ["shaping.max_period_s", ">= shaping.min_period_s"]),
    ("[robot]\nq0 = [0, 0]\n[ik]\nq_rest = [0]\n", ["ik.q_rest"]),
    ("[loop\nrate_hz = 5\n", ["TOML syntax error"]),
    ("[loop]\nrate_hz = 5\nrate_hz = 6\n", ["TOML syntax error"]),
])
def test_bad_file(tmp_path, text, words):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: "), msg
    for w in words:
        assert w in msg, msg


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="nope.toml"):
        load(p)


def test_config_error_is_teleop_error():
    assert issubclass(ConfigError, TeleopError) and issubclass(ConfigError, ValueError)


def test_overrides_parse():
    cfg = load(overrides={"loop.rate_hz": "500", "loop.realtime": "true", "robot.q0": "1,2,3",
                          "ik.q_rest": "[1, 2, 3]", "loop.cpu": "2", "ik.method": "pinv", "source.session": "abc"})
    assert cfg.loop.rate_hz == 500.0 and isinstance(cfg.loop.rate_hz, float)
    assert cfg.loop.realtime is True and cfg.loop.cpu == 2
    assert cfg.robot.q0 == (1.0, 2.0, 3.0) == cfg.ik.q_rest
    assert cfg.ik.method == "pinv" and cfg.source.session == "abc"
    assert load(overrides=["robot.q0=[]", "loop.realtime=off"]).robot.q0 == ()
    assert load(overrides=["loop.realtime=off"]).loop.realtime is False
    assert load(overrides=["loop.realtime=auto", "loop.cpu=auto"]).loop == load().loop
    assert load(overrides=["loop.cpu=-1"]).loop.cpu == -1
    assert load(overrides={"loop.rate_hz": 250, "robot.q0": [0, 1]}).robot.q0 == (0.0, 1.0)  # typed values


def test_overrides_layer_over_file(tmp_path):
    p = write(tmp_path, "[loop]\nrate_hz = 500\nspin_margin_s = 0.001\n")
    cfg = load(p, ["loop.rate_hz=250"])
    assert cfg.loop.rate_hz == 250.0 and cfg.loop.spin_margin_s == 0.001


@pytest.mark.parametrize("overrides, words", [
    (["ik.method=newton"], ["--set ik.method=newton: ik.method", "must be one of"]),
    (["loop.rat_hz=500"], ["unknown key 'loop.rat_hz'", "did you mean 'loop.rate_hz'"]),
    (["loop.rate_hz"], ["expected key=value"]),
    (["loop.rate_hz=fast"], ["--set loop.rate_hz=fast: loop.rate_hz", "a number"]),
    (["loop.cpu=1.5"], ["loop.cpu", "'auto' or an integer"]),
    (["loop.cpu=Auto"], ["loop.cpu", "'auto' or an integer"]),
    (["loop.realtime=maybe"], ["loop.realtime", "'auto' or true or false"]),
    (["robot.q0=1,x"], ["robot.q0", "list of numbers"]),
    ({"loop.rate_hz": True}, ["loop.rate_hz", "a number"]),
    (["safety.halt_after_s=0.05"], ["--set safety.halt_after_s=0.05: safety.halt_after_s = 0.05 must be >="]),
])
def test_bad_overrides(overrides, words):
    with pytest.raises(ConfigError) as exc:
        load(overrides=overrides)
    for w in words:
        assert w in str(exc.value), str(exc.value)


def test_round_trip(tmp_path):
    for loop in (["loop.realtime=false", "loop.cpu=3"], ["loop.realtime=auto", "loop.cpu=-1"]):
        c = load(overrides=loop)
        assert load(dump(c, tmp_path / "loop.toml")) == c
    cfg = load(overrides={"robot.q0": "0.1,0.2,0.3", "loop.realtime": "true", "ik.method": "gd-bb",
                          "shaping.default_period_s": str(1 / 30), "run.out": "logs/x", "ik.alpha": "0.3"})
    p = dump(cfg, tmp_path / "sub" / "config.toml")
    assert load(p) == cfg
    assert load(dump(load(), tmp_path / "d.toml")) == load()
    assert cfg.to_dict()["robot"]["q0"] == [0.1, 0.2, 0.3]


def test_shaping_config():
    cfg = load(overrides={"shaping.max_extrapolation_s": "0.08", "shaping.period_smoothing": "0.5"})
    sc = cfg.shaping.to_shaping_config()
    assert isinstance(sc, ShapingConfig)
    assert sc.max_extrapolation_s == 0.08 and sc.period_smoothing == 0.5
    assert load().shaping.to_shaping_config() == ShapingConfig()  # defaults mirror ShapingConfig exactly
    assert {f.name for f in dataclasses.fields(ShapingConfig)} == {f.name for f in dataclasses.fields(cfg.shaping)}


def test_urdf_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # not found from the CWD -> the repo root
    assert load().robot.urdf_path() == ROOT / "configs" / "robots" / "arm7.urdf"
    (tmp_path / "configs" / "robots").mkdir(parents=True)
    (tmp_path / "configs" / "robots" / "arm7.urdf").write_text("<robot/>")
    assert load().robot.urdf_path().resolve() == (tmp_path / "configs" / "robots" / "arm7.urdf").resolve()
    with pytest.raises(ConfigError, match="robot.urdf"):
        load(overrides=["robot.urdf=none.urdf"]).robot.urdf_path()


def test_schema_table():
    table = schema_table()
    lines = table.splitlines()
    assert lines[0] == "| key | type | unit | range | default | doc |"
    assert len(lines) == 2 + len(config.FIELDS)
    assert "| `loop.rate_hz` | float | Hz | [1, 10000] | `1000.0` |" in table
    assert "`ik.method` | string" in table and "gd-bb" in table
    assert '| `loop.realtime` | bool or "auto" | — |  | `"auto"` |' in table
    assert '| `loop.cpu` | int or "auto" | — | [-1, 4095] | `"auto"` |' in table
