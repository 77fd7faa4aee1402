"""m03_ctrl's configuration: the shipped files load, their geometry agrees with the plant's own
parameter file and model (the controller keeps its own copy, it never imports m03_plant: this
test is what keeps the two in step), and every bad file is a one-line error with exit code 2."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path
import sys

import pytest

from can_emulator import ak_protocol as ak
from m03_ctrl.config import ConfigError, load_config
from m03_ctrl.control import JointMap
from m03_plant.params import default_path, load_params

M03 = load_params(default_path("m03"))


def test_shipped_configs_load():
    for name in ("m03", "joint_bench", "single_motor"):
        cfg = load_config(name)
        assert cfg.motors and cfg.period == 0.005


def test_m03_config_matches_the_plant_parameters():
    cfg = load_config("m03")
    assert [m.name for m in cfg.motors] == ["hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"]
    assert [m.can_id for m in cfg.motors] == [1, 2, 3, 4, 5, 6]
    for s in "lr":
        assert cfg.motor(f"knee_{s}").ratio == M03.value("knee_cable_ratio")
        assert cfg.motor(f"ankle_{s}").ratio == M03.value("ankle_cable_ratio")
        assert cfg.motor(f"ankle_{s}").coupling == ((f"knee_{s}", M03.value("ankle_knee_coupling")),)
        hip = cfg.motor(f"hip_{s}")
        assert hip.ratio == 1.0
        r = hip.ranges
        assert (r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max) == tuple(
            M03.value(f"hip_mit_{k}_max") for k in ("p", "v", "kp", "kd", "t"))
        assert cfg.motor(f"knee_{s}").ranges == ak.MIT_RANGES["AK80-9"]


def test_joint_map_reproduces_the_plants_initial_motor_angles():
    """m03.py sets the initial motor angles from the stand pose: knee.motor = r_k knee,
    ankle.motor = r_a ankle + r_a c knee. The controller's map must give the same numbers and
    invert them."""
    cfg = load_config("m03")
    jm = JointMap(cfg.motors)
    hip, knee = M03.value("stand_hip_angle"), M03.value("stand_knee_angle")
    rk, ra, c = (M03.value(k) for k in ("knee_cable_ratio", "ankle_cable_ratio", "ankle_knee_coupling"))
    pose = {}
    for s in "lr":
        pose.update({f"hip_{s}": hip, f"knee_{s}": knee, f"ankle_{s}": -(hip + knee)})
    motor = dict(zip([m.name for m in cfg.motors], jm.to_motor(pose)))
    for s in "lr":
        assert motor[f"knee_{s}"] == pytest.approx(rk * knee)
        assert motor[f"ankle_{s}"] == pytest.approx(ra * (-(hip + knee)) + ra * c * knee)
        assert motor[f"hip_{s}"] == pytest.approx(hip)
    back = jm.to_joint(jm.to_motor(pose))
    assert back == pytest.approx(pose)


def test_joint_stiffness_of_motor_gains():
    """Uncoupled r:1 cable: joint stiffness r^2 kp. Coupled ankle: A^T Kp A, checked by hand."""
    cfg = load_config("m03")
    jm = JointMap(cfg.motors)
    kp = [60, 30, 30, 60, 30, 30]
    K = jm.joint_stiffness(kp)
    assert K[0][0] == 60 and K[0][1] == 0
    # knee_l: 9*30 from its own motor + (3*1)^2*30 from the ankle cable over the knee pulley
    assert K[1][1] == pytest.approx(9 * 30 + 9 * 30)
    assert K[1][2] == K[2][1] == pytest.approx(9 * 30)
    assert K[2][2] == pytest.approx(9 * 30)


BASE = """
[controller]
period = 0.005
[motors.a]
id = 1
kind = "knee"
ratio = 3.0
[gains.hold]
knee = { kp = 30.0, kd = 1.0 }
[gains.safe]
knee = { kd = 1.0 }
"""

BAD = [
    ("[controller]\nperiod = 0.005\n", "[motors] is missing"),
    (BASE.replace("period = 0.005", "period = -1"), "controller.period = -1.0 is outside"),
    (BASE.replace('kind = "knee"', 'kind = "elbow"'), "motors.a.kind 'elbow'"),
    (BASE.replace("ratio = 3.0", "ratio = 3.0\nranges = \"AK99\""), "motors.a.ranges 'AK99' is unknown"),
    (BASE.replace("ratio = 3.0", "ratio = 3.0\ncoupling = { z = 1.0 }"), "names joint 'z', which no motor"),
    (BASE + "[motors.b]\nid = 1\nkind = \"knee\"\n", "motors.b.id 1 is also motor a's"),
    (BASE.replace("kp = 30.0", "kp = 900.0"), "exceed motor a's AK80-9 range"),
    (BASE.replace("ratio = 3.0", "ratio = 3.0\ncolour = 2"), "unknown key(s) colour"),
    (BASE.replace("id = 1", "id = 0"), "outside [1, 2047]"),
    (BASE + "[encoders]\nx = { id = 0x300 }\n", "not a joint encoder frame"),
    (BASE + "[motors.b]\nid = 2\nkind = \"knee\"\nratio = 3.0\ncoupling = { a = -1.0 }\nsign = -1\n"
     "[motors.c]\nid = 3\nkind = \"knee\"\n", None),               # fine: invertible
    (BASE.replace('[motors.a]', '[motors.b]\nid = 2\nkind = "knee"\nratio = 1.0\ncoupling = { a = 1.0 }\n'
                  '[motors.a]').replace("ratio = 3.0", "ratio = 1.0\ncoupling = { b = 1.0 }"),
     "singular"),
    ("[controller\n", "not valid TOML"),
]


@pytest.mark.parametrize("text,message", BAD)
def test_bad_configs_are_named(tmp_path, text, message):
    p = tmp_path / "c.toml"
    p.write_text(text)
    if message is None:
        load_config(str(p))
        return
    with pytest.raises(ConfigError) as ei:
        load_config(str(p))
    assert message in str(ei.value)
    assert str(p) in str(ei.value) and "\n" not in str(ei.value)


def test_cli_bad_config_is_one_line_and_exit_2(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(BASE.replace('kind = "knee"', 'kind = "elbow"'))
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--interface", "virtual",
                          "--channel", "x", "--config", str(p)], capture_output=True, text=True)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "motors.a.kind 'elbow'" in res.stderr
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--config", "no_such_config"],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "no such file (shipped configs: joint_bench, m03, single_motor)" in res.stderr


@pytest.mark.parametrize("args,message", [
    (["--period", "0"], "must be positive"),
    (["--task", "dance"], "invalid choice"),
    (["--target", "abc", "--task", "hold"], "RAD or JOINT=RAD"),
    (["--task", "hold", "--target", "elbow=1"], "--target joint 'elbow' is not in config"),
    (["--target", "0.1"], "--target applies to --task hold only"),
    (["--bus-kwargs", "novalue"], "is not key=value"),
    (["--missing-limit", "0"], "--missing-limit must be at least 1"),
    (["--controller", "no_such_law"], "--controller 'no_such_law': one of pd, paper_pd, virtual_leg"),
    (["--controller", "virtual_leg", "--config", "joint_bench"],
     "needs the config's [cables] and [paper] tables"),
    (["--gain-k", "2"], "--gain-k/--gain-d apply to paper_pd and virtual_leg"),
    (["--controller", "paper_pd", "--gain-d", "nan"], "a finite gain >= 0"),
])
def test_cli_bad_options_exit_2(args, message):
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--interface", "virtual",
                          "--channel", "x", *args], capture_output=True, text=True)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and res.stderr.count("\n") == 1, res.stderr


def test_cli_unopenable_bus_exit_1():
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--interface", "no_such_interface",
                          "--channel", "x"], capture_output=True, text=True)
    assert res.returncode == 1 and "cannot open no_such_interface channel 'x'" in res.stderr


def test_a_shipped_name_is_the_shipped_config_whatever_the_working_directory_holds(tmp_path,
                                                                                  monkeypatch):
    """``--config m03`` is the shipped m03 config even where the working directory has a folder
    or a file named ``m03``; a path (a separator, or a .toml ending) is the file given."""
    from m03_ctrl.config import CONFIG_DIR, resolve_config_path
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m03").mkdir()                       # e.g. a results folder named m03
    (tmp_path / "joint_bench").write_text("not a config")
    assert resolve_config_path("m03") == CONFIG_DIR / "m03.toml"
    assert load_config("m03").path == str(CONFIG_DIR / "m03.toml")
    assert load_config("joint_bench").path == str(CONFIG_DIR / "joint_bench.toml")
    # the command line too (its error after loading the config names the file it loaded)
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--config", "m03", "--interface",
                          "virtual", "--channel", "x", "--task", "hold", "--target", "elbow=1"],
                         capture_output=True, text=True, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert res.returncode == 2, res.stderr
    assert f"is not in config {CONFIG_DIR / 'm03.toml'}" in res.stderr
    # a path is taken as given, never replaced by a shipped config of the same stem
    with pytest.raises(ConfigError) as ei:
        load_config("m03" + os.sep)                 # "m03/" is a path: the folder
    assert "cannot read" in str(ei.value)
    (tmp_path / "m03.toml").write_text(BASE)
    assert load_config("m03.toml").path == "m03.toml"
    with pytest.raises(ConfigError) as ei:
        load_config("./joint_bench")
    assert "joint_bench" in str(ei.value) and "not valid TOML" in str(ei.value)
