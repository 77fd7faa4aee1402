"""Wirings bound against real FMUs: the shipped ones against the project's FMUs (both FMI
versions), the foreign pythonfmu/pythonfmu3 FMUs (FMI 2.0/3.0) with their own wirings, the FMU
stepped in fmpy through the bound value references and its trajectory converted back to SI
compared with an independent integration of the same pendulum (scipy)."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

from can_emulator import ak_protocol as ak
from can_emulator import sensor_protocol as sp
from can_emulator.wiring import WiringError, affine_vectors, load_wiring, shipped_wiring
from conftest import fmu_dir
from foreign_fmu import build_foreign_fmus

M03_MOTORS = ["hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"]


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    """{"fmi2": wiring path, "fmi3": wiring path} with the FMUs built beside them."""
    return build_foreign_fmus(tmp_path_factory.mktemp("foreign_fmu"))


@pytest.mark.parametrize("version", [2, 3])
def test_m03_wiring_binds_the_m03_fmu(fmu_files, version):
    path = fmu_files[f"m03_fmi{version}"]
    md = read_model_description(str(path))
    by_name = {v.name: v for v in md.modelVariables}
    b = load_wiring(shipped_wiring("m03")).bind(fmu_path=path)
    assert b.fmi_version == f"{version}.0" and b.step == 0.001 and b.bus["clock"] == "lockstep"
    assert [(m.name, m.can_id) for m in b.motors] == list(zip(M03_MOTORS, range(1, 7)))
    for m in b.motors:
        assert m.interface == "setpoint"
        for q, v in {**m.command}.items():
            assert v.name == f"{m.name}.{q}" and v.vr == by_name[v.name].valueReference
            assert by_name[v.name].causality == "input" and (v.gain, v.bias) == (1.0, 0.0)
        for q, v in m.state.items():
            assert v.name == f"{m.name}.{q}" and by_name[v.name].causality == "output"
        # the node's MIT ranges are exactly the FMU's input bounds (the FMU rejects values past them)
        r = m.ranges
        for q, lo, hi in (("p_des", r.p_min, r.p_max), ("v_des", r.v_min, r.v_max),
                          ("kp", r.kp_min, r.kp_max), ("kd", r.kd_min, r.kd_max),
                          ("tau_ff", r.t_min, r.t_max)):
            assert (m.command[q].min, m.command[q].max) == (lo, hi), (m.name, q)
        assert m.node_config().motor_id == m.can_id
    hip = b.motor("hip_l").ranges
    assert (hip.t_min, hip.t_max) == (-83.0, 83.0)
    assert b.motor("knee_l").ranges == ak.MIT_RANGES["AK80-9"]
    assert b.warnings == []
    assert [(e.joint, e.var.name, e.can_id) for e in b.encoders] == [
        (j, f"{j}.q_joint", sp.ENCODER_IDS[j]) for j in ("knee_l", "ankle_l", "knee_r", "ankle_r")]
    assert [v.name for v in b.imu.bindings] == ["imu.pitch", "imu.pitch_rate", "imu.ax", "imu.az"]
    assert b.record == [v.name for v in md.modelVariables               # outputs, mass.total
                        if v.causality in ("output", "calculatedParameter")]
    assert "mass.total" in b.record
    cmd = b.controller_command(interface="can_emulator", channel="c1", duration=5.0, log="ctl.log")
    assert cmd[:3] == [sys.executable, "-m", "m03_ctrl"]
    assert cmd[3:] == ["--interface", "can_emulator", "--channel", "c1", "--config", "m03", "--task",
                       "squat", "--duration", "5.0", "--log", "ctl.log"]


def test_bound_wiring_as_json(fmu_files):
    import json
    b = load_wiring(shipped_wiring("m03")).bind(fmu_path=fmu_files["m03_fmi3"])
    d = json.loads(json.dumps(b.as_dict(), allow_nan=False))
    assert d["fmi_version"] == "3.0" and d["fmu_path"] == str(fmu_files["m03_fmi3"])
    hip = d["motors"][0]
    assert hip["name"] == "hip_l" and hip["node_options"]["ranges"]["t_max"] == 83.0
    assert hip["command"]["tau_ff"]["vr"] == b.motors[0].command["tau_ff"].vr
    assert d["imu"]["pitch"]["name"] == "imu.pitch" and d["encoders"][0]["joint"] == "knee_l"


@pytest.mark.parametrize("version", [2, 3])
def test_joint_bench_wiring_binds(fmu_files, version):
    b = load_wiring(shipped_wiring("joint_bench")).bind(fmu_path=fmu_files[f"joint_bench_fmi{version}"])
    (m,) = b.motors
    assert (m.name, m.can_id, m.interface) == ("knee", 1, "setpoint")
    assert sorted(m.command) == ["enable", "kd", "kp", "p_des", "tau_ff", "v_des"]
    assert [(e.joint, e.var.name) for e in b.encoders] == [("knee_l", "knee.q_joint")]
    assert b.imu is None and b.warnings == []


def test_model_wiring_builds_through_the_m03_cli(fmu_files):
    """[fmu] model = "m03" runs `m03 build-fmu` (a subprocess: up to date here, so it only checks)."""
    w = load_wiring(shipped_wiring("m03"))
    assert w.fmu_path(build_dir=fmu_dir()) == fmu_dir() / "m03_fmi3.fmu"
    assert w.bind(fmu_path=w.fmu_path(build_dir=fmu_dir())).fmi_version == "3.0"


def test_fmi_version_mismatch_against_the_project_fmu(fmu_files, foreign):
    w = load_wiring(foreign["fmi3"])
    with pytest.raises(WiringError, match=r"fmu\.fmi: the wiring asks for FMI 3 but joint_bench_fmi2\.fmu is FMI 2\.0"):
        w.bind(fmu_path=fmu_files["joint_bench_fmi2"])


@pytest.mark.parametrize("version", [2, 3])
def test_an_fmu_without_a_binary_for_this_platform_is_refused_when_bound(fmu_files, tmp_path,
                                                                          version):
    # the project's FMU as another machine's build: a Windows binary instead of this one.
    # fmpy read the model description and failed only when the run instantiated it (a traceback
    # and an "ended early" run folder naming a temporary path)
    import zipfile
    src = fmu_files[f"joint_bench_fmi{version}"]
    here = "linux64" if version == 2 else "x86_64-linux"
    there = "win64" if version == 2 else "x86_64-windows"
    moved = tmp_path / src.name
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(moved, "w") as zout:
        for item in zin.infolist():
            name = item.filename
            if name.startswith(f"binaries/{here}/"):
                name = name.replace(f"binaries/{here}/", f"binaries/{there}/").replace(".so", ".dll")
            zout.writestr(name, zin.read(item.filename))
    w = load_wiring(shipped_wiring("joint_bench"))
    with pytest.raises(WiringError, match=rf"fmu: {src.name} has no binary for this platform "
                                          rf"\(linux64\); it has: win64; its C sources must "
                                          rf"be compiled"):
        w.bind(fmu_path=moved)
    w.bind(fmu_path=src)      # (the FMU as built binds)


def test_m03_wiring_errors_against_the_real_fmu(tmp_path, fmu_files):
    """Edits of the shipped M03 wiring: each gives its one-line error against the real FMU."""
    text = shipped_wiring("m03").read_text()
    fmu = fmu_files["m03_fmi3"]
    cases = [
        (('kd = "knee_l.kd"', 'kd = "knee_l.kdd"'),
         "motor[knee_l].command.kd: unknown FMU variable 'knee_l.kdd'; did you mean 'knee_l.kd'"),
        (('q = "knee_l.q"', 'q = "knee_l.p_des"'), "'knee_l.p_des' has causality 'input'"),
        (('p_des = "hip_r.p_des"', 'p_des = "hip_l.p_des"'),
         "'hip_l.p_des' is already written by motor[hip_l].command.p_des"),
        (('kp = "knee_l.kp"', 'kp = "knee_cable_ratio"'),
         "'knee_cable_ratio' has causality 'parameter' (variability 'fixed')"),
        (('q = "knee_l.q"', 'q = { var = "knee_l.q", unit = "deg" }'),
         "the wiring says 'knee_l.q' is in 'deg' but the FMU declares 'rad'"),
        (('dq = "knee_l.dq"', 'dq = "knee_l.cable.tension_pos"'),
         "cannot convert rad/s to 'knee_l.cable.tension_pos''s unit 'N' (kg*m*s^-2)"),
    ]
    for (old, new), problem in cases:
        assert old in text, old
        p = tmp_path / "m03_edit.toml"
        p.write_text(text.replace(old, new, 1))
        with pytest.raises(WiringError) as e:
            load_wiring(p).bind(fmu_path=fmu)
        assert problem in str(e.value) and "\n" not in str(e.value), (new, str(e.value))
    # the hip motors with plain AK80-9 ranges: legal, but the FMU's +-83 N m is out of reach
    p = tmp_path / "m03_edit.toml"
    p.write_text(text.replace('ranges = { base = "AK80-9", name = "M03-hip", t_min = -83.0, t_max = 83.0 }',
                              'ranges = "AK80-9"'))
    b = load_wiring(p).bind(fmu_path=fmu)
    assert len(b.warnings) == 2 and all("tau_ff range [-18, 18]" in x for x in b.warnings)
    # start values against the FMU's parameters and ranges
    p.write_text(text.replace("[bus]", '[fmu.start]\npayload_mass = { value = 3000, unit = "g" }\n'
                                       'cable_damping = 80.0\n\n[bus]'))
    b = load_wiring(p).bind(fmu_path=fmu)
    md = {v.name: v for v in read_model_description(str(fmu)).modelVariables}
    assert b.start == [(md["payload_mass"].valueReference, "Float64", pytest.approx(3.0)),
                       (md["cable_damping"].valueReference, "Float64", 80.0)]
    p.write_text(text.replace("[bus]", '[fmu.start]\nthigh_length = -1.0\n\n[bus]'))
    with pytest.raises(WiringError, match=r"fmu\.start\.thigh_length: -1\.0 outside 'thigh_length''s range"):
        load_wiring(p).bind(fmu_path=fmu)


# ---------------------------------------------------------------------------------------------
# the foreign FMU
# ---------------------------------------------------------------------------------------------

KT = 0.8   # the foreign FMU's own torque constant parameter (N m per A)


@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_foreign_wiring_binds(foreign, version):
    b = load_wiring(foreign[version]).bind()
    assert b.fmi_version == ("2.0" if version == "fmi2" else "3.0")
    (m,) = b.motors
    assert m.interface == "torque" and m.can_id == 1
    tau, q, dq = m.command["tau"], m.state["q"], m.state["dq"]
    assert (tau.name, q.name, dq.name) == ("drive_current", "shaft_angle_deg", "shaft_speed_rpm")
    # independent numbers: 1/Kt A per N m, 180/pi deg per rad, 60/(2 pi) rpm per rad/s
    assert tau.gain == pytest.approx(1 / KT, rel=1e-15) and tau.bias == 0.0
    assert q.gain == pytest.approx(180 / math.pi, rel=1e-15)
    assert dq.gain == pytest.approx(60 / (2 * math.pi), rel=1e-15)
    assert m.law_substeps == (4 if version == "fmi2" else 2)
    cmd = b.controller_command(channel="c", interface="can_emulator", duration=2, log="l.csv")
    assert cmd[0] == sys.executable and Path(cmd[1]) == foreign[version].parent / "hold_angle.py"
    assert Path(cmd[1]).is_file() and "--tau-ff" in cmd
    if version == "fmi3":
        # its FMU declares deg: the start value given in rad lands as 30 deg
        assert b.start[0][1:] == ("Float64", pytest.approx(30.0, rel=1e-14))
        assert "tau" not in m.state          # the node reports the law's torque
    else:
        assert m.state["tau"].name == "drive_torque"
        assert b.record == ["shaft_angle_deg", "shaft_speed_rpm", "drive_torque", "step_count"]


def test_example_user_wiring_binds_the_foreign_fmu(foreign):
    w = load_wiring(shipped_wiring("example_user_fmu"))
    fmi3 = foreign["fmi3"].with_name("ShaftPendulumFmi3.fmu")
    b = w.bind(fmu_path=fmi3)
    assert b.motors[0].command["tau"].gain == pytest.approx(1 / KT, rel=1e-15)
    assert b.start[1][2] == pytest.approx(math.degrees(0.5), rel=1e-14)
    # the FMI 2 build declares no unit for initial_angle_deg: a start value in rad is refused
    with pytest.raises(WiringError, match="'initial_angle_deg' declares no unit to convert 'rad' to"):
        w.bind(fmu_path=foreign["fmi2"].with_name("ShaftPendulumFmi2.fmu"))


def _slave(b, tmp_path):
    md = read_model_description(str(b.fmu_path))
    v2 = b.fmi_version.startswith("2")
    cls = FMU2Slave if v2 else FMU3Slave
    fmu = cls(guid=md.guid, unzipDirectory=extract(str(b.fmu_path), str(tmp_path / "x")),
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="foreign")
    fmu.instantiate()
    if v2:
        fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    return fmu, v2


def _run(b, tmp_path, tau_si: float, n: int):
    """Step the FMU n master steps with a constant torque written through the binding; return
    (t, q_si, dq_si, tau_reported_si) read back through it."""
    fmu, v2 = _slave(b, tmp_path)
    real_set = fmu.setReal if v2 else fmu.setFloat64
    real_get = fmu.getReal if v2 else fmu.getFloat64
    for vr, t, value in b.start:
        real_set([vr], [value])
    fmu.exitInitializationMode()
    m = b.motors[0]
    cmd_vrs, cmd_gain, cmd_bias = affine_vectors([m.command["tau"]])
    st_vrs, st_gain, st_bias = affine_vectors([m.state["q"], m.state["dq"]])
    torque_vr = {v.name: v.valueReference for v in read_model_description(str(b.fmu_path)).modelVariables}["drive_torque"]
    out, t = [], 0.0
    for k in range(n + 1):
        vals = np.array(real_get(list(st_vrs)))
        q, dq = (vals - st_bias) / st_gain
        out.append((t, q, dq, real_get([torque_vr])[0]))
        if k == n:
            break
        real_set(list(cmd_vrs), list(cmd_gain * tau_si + cmd_bias))
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=b.step)
        t = (k + 1) * b.step
    fmu.terminate()
    fmu.freeInstance()
    return np.array(out)


@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_foreign_fmu_steps_in_fmpy_and_matches_an_independent_integration(foreign, tmp_path, version):
    from scipy.integrate import solve_ivp
    b = load_wiring(foreign[version]).bind()
    tau_cmd = 0.3                                       # N m, written as 0.375 A through the wiring
    tr = _run(b, tmp_path, tau_cmd, 400)
    t, q, dq, tau_fmu = tr.T
    # the FMU's own Kt * i reproduces the torque the wiring meant (1/Kt in the other direction)
    np.testing.assert_allclose(tau_fmu[1:], tau_cmd, rtol=1e-12)
    # start: 30 deg (the FMI 2 wiring gives degrees, the FMI 3 wiring rad converted by the FMU's unit)
    assert q[0] == pytest.approx(math.radians(30.0), rel=1e-12)
    # the same pendulum in SI, integrated independently: J th'' = tau - m g l sin th - b th'
    m_, l_, jr, b_, g = 0.5, 0.3, 0.002, 0.02, 9.81
    J = m_ * l_ ** 2 + jr
    sol = solve_ivp(lambda _t, y: [y[1], (tau_cmd - m_ * g * l_ * math.sin(y[0]) - b_ * y[1]) / J],
                    (0.0, t[-1]), [math.radians(30.0), 0.0], t_eval=t, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(q, sol.y[0], atol=1e-7)
    np.testing.assert_allclose(dq, sol.y[1], atol=1e-6)
    # the two conversions agree with each other: d/dt of the angle (deg -> rad) is the speed (rpm -> rad/s)
    h = b.step
    np.testing.assert_allclose((q[2:] - q[:-2]) / (2 * h), dq[1:-1], atol=2e-3)


def test_foreign_fmus_agree_across_fmi_versions(foreign, tmp_path):
    a = _run(load_wiring(foreign["fmi2"]).bind(), tmp_path / "a", -0.2, 200)
    b = _run(load_wiring(foreign["fmi3"]).bind(), tmp_path / "b", -0.2, 200)
    np.testing.assert_allclose(a[:, 1:3], b[:, 1:3], rtol=0, atol=1e-12)


def test_wiring_cli_check(fmu_files, foreign):
    m03 = [sys.executable, "-m", "m03_plant.cli"]
    r = subprocess.run([*m03, "wiring", "check", str(foreign["fmi2"])], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "command tau     -> drive_current (vr 8, Real, A)  fmu = 1.25 * si + 0" in r.stdout
    r = subprocess.run([*m03, "wiring", "check", "m03", "--fmu", str(fmu_files["m03_fmi2"])],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "motor ankle_r: CAN ID 6, setpoint, ranges AK80-9" in r.stdout
    r = subprocess.run([*m03, "wiring", "check", "example_user_fmu"], capture_output=True, text=True)
    assert r.returncode == 1 and "fmu.path: FMU file not found" in r.stderr
    assert r.stderr.count("\n") == 1


def test_wiring_never_imports_the_plant(fmu_files, foreign):
    """can_emulator knows FMUs only through fmpy: loading, building (a subprocess) and binding
    leave m03_plant unimported."""
    code = (f"import sys; from can_emulator.wiring import load_wiring, shipped_wiring\n"
            f"w = load_wiring(shipped_wiring('m03'))\n"
            f"w.bind(fmu_path=w.fmu_path({str(fmu_dir())!r}))\n"
            f"load_wiring({str(foreign['fmi2'])!r}).bind()\n"
            f"bad = sorted(m for m in sys.modules if m.startswith('m03_plant') or m == 'casadi')\n"
            f"assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
