"""Bad input gets a clear error (exception type + message naming the problem) and never a partial
report; the log readers (CSV, non-uniform time, unit conversion, python-can logs via a DBC)."""
from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from ident_cases import make_case
from m03_plant.ident import DataError, MapError, PlantError, run
from m03_plant.ident.data import load_map, read_log
from m03_plant.ident.errors import DataWarning


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A short, valid simple-pendulum log and its map."""
    d = tmp_path_factory.mktemp("case")
    return make_case(d, "simple_pendulum", [("coulomb_friction", "joint1", {"fc": 0.15})], t_end=6.0, dt=0.004)


def _edit_csv(src: Path, dst: Path, fn) -> Path:
    lines = src.read_text().splitlines()
    dst.write_text("\n".join(fn(lines)) + "\n")
    return dst


def _expect(exc, match, tmp_path, *args, **kw):
    out = tmp_path / "out"
    with pytest.raises(exc, match=match):
        run(*args, out=out, figures=False, **kw)
    # no report presented as a result: neither the folder nor a leftover temporary one
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.incomplete")]


def test_missing_column(case, tmp_path):
    log, mp = case
    bad = _edit_csv(log, tmp_path / "log.csv", lambda L: [L[0].replace("joint1.tau_cmd", "torque_x")] + L[1:])
    _expect(DataError, r"column 'joint1.tau_cmd' .*not found", tmp_path, "simple_pendulum", bad, mp)
    # the error lists every column of the file, also those the map does not read
    header = bad.read_text().splitlines()[0].split(",")
    with pytest.raises(DataError) as ei:
        run("simple_pendulum", bad, mp, figures=False)
    assert f"the file's {len(header)} columns: {', '.join(header)}" in str(ei.value)


def test_trailing_unnamed_field_is_read_with_a_warning(case, tmp_path):
    # rows ending in a delimiter (an unnamed last column): read with a warning, the same result
    log, mp = case
    ref = run("simple_pendulum", log, mp, figures=False, max_steps=0)
    for k, fn in enumerate((lambda L: [L[0]] + [x + "," for x in L[1:]],
                            lambda L: [L[0] + ","] + [x + ",0.5" for x in L[1:]])):
        extra = _edit_csv(log, tmp_path / f"extra{k}.csv", fn)
        with pytest.warns(DataWarning, match="unnamed"):
            rep = run("simple_pendulum", extra, mp, figures=False, max_steps=0)
        assert rep["baseline"]["holdout_rms"] == ref["baseline"]["holdout_rms"]
        assert any("unnamed" in n for n in rep["notes"])
    # a row with two fields too many is still refused, naming the row
    bad = _edit_csv(log, tmp_path / "bad.csv", lambda L: L[:5] + [L[5] + ",1,2"] + L[6:])
    _expect(DataError, r"data row 5 has", tmp_path, "simple_pendulum", bad, mp)


def test_utf8_byte_order_mark_is_read_and_other_encodings_named(case, tmp_path):
    # a spreadsheet's "CSV UTF-8" export starts with a byte-order mark: the same log, not a
    # missing first column; a file in another encoding is a DataError naming the line, not a
    # UnicodeDecodeError
    log, mp = case
    cm = load_map(mp)
    model_units = {"joint1.q": "rad", "joint1.dq": "rad/s", "joint1.tau_cmd": "N*m"}
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + log.read_bytes())
    plain, marked = read_log(log, cm, model_units), read_log(bom, cm, model_units)
    assert plain.series.keys() == marked.series.keys()
    for name, (t, v) in plain.series.items():
        assert np.array_equal(t, marked.series[name][0]) and np.array_equal(v, marked.series[name][1])
    latin1 = tmp_path / "latin1.csv"
    lines = log.read_text().splitlines()
    lines[3] = lines[3] + "\xb0"          # a degree sign written by a Latin-1 tool
    latin1.write_bytes("\n".join(lines).encode("latin-1") + b"\n")
    _expect(DataError, r"not UTF-8 text \(byte 0xb0 on line 4\)", tmp_path, "simple_pendulum",
            latin1, mp)


def test_non_monotonic_time(case, tmp_path):
    log, mp = case

    def swap(L):
        L = list(L)
        L[101], L[102] = L[102], L[101]
        return L
    bad = _edit_csv(log, tmp_path / "log.csv", swap)
    _expect(DataError, r"not strictly increasing at data row 102 \(0.404 -> 0.4\)", tmp_path, "simple_pendulum", bad, mp)


def test_nan_in_log(case, tmp_path):
    log, mp = case

    def nan(L):
        L = list(L)
        f = L[50].split(",")
        f[2] = "nan"
        L[50] = ",".join(f)
        return L
    bad = _edit_csv(log, tmp_path / "log.csv", nan)
    _expect(DataError, r"column 'joint1.dq' has NaN/Inf at data row 50", tmp_path, "simple_pendulum", bad, mp)


def test_too_short_log(case, tmp_path):
    log, mp = case
    bad = _edit_csv(log, tmp_path / "log.csv", lambda L: L[:60])
    _expect(DataError, r"log too short: 59 samples", tmp_path, "simple_pendulum", bad, mp)


def test_time_in_ms_declared_as_s_shows_its_sample_interval(case, tmp_path):
    # the time column in ms under a map that says s: a 4 s sample interval, which the error
    # names (it said only "1 residual samples after dropping the filter edges")
    log, mp = case

    def to_ms(L):
        rows = [r.split(",") for r in L[1:]]
        t = L[0].split(",").index("time")
        for r in rows:
            r[t] = repr(float(r[t]) * 1000.0)
        return [L[0]] + [",".join(r) for r in rows]
    bad = _edit_csv(log, tmp_path / "log.csv", to_ms)
    _expect(DataError, r"log too short: .* at dt = 4 s, .*check the map's \[time\] unit",
            tmp_path, "simple_pendulum", bad, mp)


def test_map_names_unknown_signal(case, tmp_path):
    log, mp = case
    bad = tmp_path / "map.toml"
    bad.write_text(mp.read_text().replace('[signals."joint1.q"]', '[signals."joint9.q"]'))
    _expect(MapError, r"unknown signal 'joint9.q'.*the plant's signals are", tmp_path, "simple_pendulum", log, bad)


def _map_with_q_unit(mp, tmp_path, unit: str):
    """The case's map with joint1.q's unit replaced by ``unit``."""
    bad = tmp_path / "map.toml"
    text = mp.read_text()
    i = text.index('[signals."joint1.q"]')
    j = text.index('unit = "rad"', i)
    bad.write_text(text[:j] + f'unit = "{unit}"' + text[j + len('unit = "rad"'):])
    return bad


def test_unknown_unit(case, tmp_path):
    log, mp = case
    bad = _map_with_q_unit(mp, tmp_path, "furlong")
    # the map file and the signal are named, not only the unit
    _expect(MapError, rf"column map {re.escape(str(bad))}: signal 'joint1.q': unknown unit 'furlong'",
            tmp_path, "simple_pendulum", log, bad)


def test_incompatible_unit(case, tmp_path):
    log, mp = case
    bad = _map_with_q_unit(mp, tmp_path, "N*m")
    _expect(MapError, rf"column map {re.escape(str(bad))}: signal 'joint1.q': unit 'N\*m' \(torque\) "
            r"cannot be converted to 'rad' \(angle\)", tmp_path, "simple_pendulum", log, bad)


def test_unknown_plant_and_bad_model_file(case, tmp_path):
    log, mp = case
    _expect(PlantError, r"unknown plant 'pendulum3'", tmp_path, "pendulum3", log, mp)
    f = tmp_path / "mymodel.py"
    f.write_text("x = 1\n")
    _expect(PlantError, r"defines no build\(params=None, effects=\(\)\)", tmp_path, str(f), log, mp)


def test_unmapped_input(case, tmp_path):
    log, mp = case
    bad = tmp_path / "map.toml"
    text = mp.read_text()
    i = text.index('[signals."joint1.tau_cmd"]')
    bad.write_text(text[:i])
    _expect(MapError, r"input 'joint1.tau_cmd' .* neither mapped to a column nor given in \[constants\]",
            tmp_path, "simple_pendulum", log, bad)


def test_failed_run_keeps_previous_report(case, tmp_path):
    """A failing run neither writes a partial report nor destroys the last good one."""
    log, mp = case
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("{\"previous\": true}")
    bad = _edit_csv(log, tmp_path / "log.csv", lambda L: L[:60])
    with pytest.raises(DataError):
        run("simple_pendulum", bad, mp, out=out, figures=False)
    assert (out / "report.json").read_text() == "{\"previous\": true}"


def test_the_mit_gains_units_are_in_the_unit_table():
    # the joint bench's and M03's setpoint inputs kp, kd are in N*m/rad and N*m*s/rad (what
    # `m03 plant info` prints); a map giving a logged gain that unit, or the project DBC's
    # spelling, was refused as "unknown unit 'N*m/rad'"
    from m03_plant.ident import units
    assert units.factor("N*m/rad", "N*m/rad") == 1.0
    assert units.factor("Nm/rad", "N*m/rad") == 1.0 and units.factor("Nm.s/rad", "N*m*s/rad") == 1.0
    assert units.factor("N*m/deg", "N*m/rad") == pytest.approx(180.0 / np.pi)
    with pytest.raises(MapError, match="'N\\*m/rad' \\(rotational_stiffness\\) cannot be converted"):
        units.factor("N*m/rad", "N*m*s/rad", what="knee.kd")


def test_a_logged_tau_ff_through_the_mit_filter_keeps_the_acceleration_residual(tmp_path):
    # the joint bench from its motor's signals alone (a CAN log of the motor: angle, commands):
    # tau_ff reaches the motor's acceleration only through the MIT law's t_ff filter state.
    # Mapped from a log column (as a user logs the commands) instead of given as a constant,
    # B = d(acceleration)/d(tau_ff) was structurally 0 and -pinv(B) mapped every residual to 0:
    # "held-out RMS 0" against the null model's 0, nothing tested, "Unexplained: no"
    log, mp = make_case(tmp_path / "case", "joint_bench", [])
    doc = tomllib.loads(mp.read_text())
    for joint_side in ("knee.q_joint", "knee.tau"):
        doc["signals"].pop(joint_side)
    doc["fit"]["derive"] = ["dq.knee.motor"]
    motor_only = tmp_path / "motor_only.toml"
    motor_only.write_text(tomli_w.dumps(doc))
    ref = run("joint_bench", log, motor_only, figures=False, max_steps=0)
    logged = _edit_csv(log, tmp_path / "logged.csv",
                       lambda L: [L[0] + ",tau_ff_log"] + [x + ",0.0" for x in L[1:]])
    del doc["constants"]["knee.tau_ff"]
    doc["signals"]["knee.tau_ff"] = {"column": "tau_ff_log", "unit": "N*m"}
    mapped = tmp_path / "mapped.toml"
    mapped.write_text(tomli_w.dumps(doc))
    rep = run("joint_bench", logged, mapped, figures=False, max_steps=0)
    # the same residual rows and errors as with tau_ff given as the constant it is
    held, held_ref = rep["baseline"]["holdout_rms"], ref["baseline"]["holdout_rms"]
    assert list(held) == list(held_ref) and "knee.tau_ff" not in held, held
    assert held["der(dq.knee.motor)"] > 0 and rep["null_holdout_rms"]["der(dq.knee.motor)"] > 0
    assert held == pytest.approx(held_ref, rel=1e-6)
    assert any("knee.tau_ff reach the acceleration rows only through the model's states" in n
               for n in rep["notes"]), rep["notes"]


def test_units_and_non_uniform_time(case, tmp_path):
    """Degrees and milliseconds in the log, jittered sampling: read and converted."""
    log, mp = case
    data = np.loadtxt(log, delimiter=",", skiprows=1)
    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(data.shape[0], int(0.8 * data.shape[0]), replace=False))  # drop 20 %
    d = data[keep].copy()
    d[:, 0] *= 1000.0                           # ms
    d[:, 1] = np.degrees(d[:, 1])               # deg
    header = log.read_text().splitlines()[0]
    f = tmp_path / "log.csv"
    np.savetxt(f, d, delimiter=",", header=header, comments="")
    text = mp.read_text().replace('unit = "s"', 'unit = "ms"', 1)
    i = text.index('[signals."joint1.q"]')
    j = text.index('unit = "rad"', i)
    m2 = tmp_path / "map.toml"
    m2.write_text(text[:j] + 'unit = "deg"' + text[j + len('unit = "rad"'):])
    cm = load_map(m2)
    lg = read_log(f, cm, {"joint1.q": "rad", "joint1.dq": "rad/s", "joint1.tau_cmd": "N*m"})
    t, q = lg.series["joint1.q"]
    assert t[-1] == pytest.approx(data[keep][-1, 0])
    assert q == pytest.approx(data[keep][:, 1])
    rep = run("simple_pendulum", f, m2, figures=False)
    assert rep["steps"][0]["effect"] == "coulomb_friction"


DBC = """VERSION ""

NS_ :

BS_:

BU_: MOTOR HOST

BO_ 1 MotorState: 8 MOTOR
 SG_ position : 7|16@0+ (0.001,-30) [-30|35.535] "rad" HOST
 SG_ velocity : 23|16@0+ (0.001,-30) [-30|35.535] "rad/s" HOST
 SG_ torque : 39|16@0+ (0.001,-30) [-30|35.535] "N*m" HOST
"""


def test_python_can_log_decoded_with_dbc(case, tmp_path):
    """A candump/.asc log written by python-can, decoded with a DBC through cantools."""
    import can
    import cantools

    log, mp = case
    data = np.loadtxt(log, delimiter=",", skiprows=1)
    dbc = tmp_path / "rig.dbc"
    dbc.write_text(DBC)
    db = cantools.database.load_file(str(dbc))
    msg = db.get_message_by_name("MotorState")
    for suffix in (".log", ".asc"):
        f = tmp_path / f"rig{suffix}"
        with can.Logger(str(f)) as w:
            for row in data:
                payload = msg.encode({"position": row[1], "velocity": row[2], "torque": row[3]})
                w(can.Message(timestamp=1000.0 + row[0], arbitration_id=1, data=payload,
                              is_extended_id=False))
        cmap = tmp_path / "can.toml"
        cmap.write_text(f"""
[time]
column = "t"
unit = "s"
[signals]
"joint1.q" = {{ column = "MotorState.position", unit = "rad" }}
"joint1.dq" = {{ column = "MotorState.velocity", unit = "rad/s" }}
"joint1.tau_cmd" = {{ column = "MotorState.torque", unit = "N*m" }}
[fit]
free = ["link1_mass", "link1_inertia_com"]
# rates from the positions, as the synthetic cases (the logged velocity carries the AK noise)
derive = ["dq.joint1"]
[can]
dbc = "rig.dbc"
""")
        cm = load_map(cmap)
        lg = read_log(f, cm, {"joint1.q": "rad", "joint1.dq": "rad/s", "joint1.tau_cmd": "N*m"})
        t, q = lg.series["joint1.q"]
        assert t.size == data.shape[0]
        assert np.max(np.abs(q - data[:, 1])) <= 0.0011      # the DBC's 0.001 rad scaling
    # the whole loop on the last one
    rep = run("simple_pendulum", f, cmap, figures=False)
    assert rep["steps"][0]["effect"] == "coulomb_friction"


def test_can_log_without_dbc_is_an_error(case, tmp_path):
    log, mp = case
    f = tmp_path / "x.log"
    f.write_text("(1.0) vcan0 001#0011223344556677\n")
    _expect(MapError, r"a CAN log needs \[can\] dbc", tmp_path, "simple_pendulum", f, mp)


def test_project_dbc_mit_replies_by_motor_id(case, tmp_path):
    """The project's DBC (can_emulator/m03.dbc, read as a data file): MIT replies of two motors on
    the same CAN ID, split by their motor_id signal; values within the protocol's quanta."""
    import can
    import cantools

    from conftest import ROOT

    dbc = ROOT / "can_emulator" / "m03.dbc"
    if not dbc.exists():
        pytest.skip("can_emulator/m03.dbc not in this tree")
    log, mp = case
    data = np.loadtxt(log, delimiter=",", skiprows=1)[:400]
    db = cantools.database.load_file(str(dbc))
    reply = db.get_message_by_name("MIT_REPLY")
    f = tmp_path / "mit.log"
    with can.Logger(str(f)) as w:
        for row in data:
            for mid, sign in ((1, 1.0), (2, -1.0)):
                payload = reply.encode({"motor_id": mid, "position": sign * row[1], "velocity": row[2],
                                        "torque": row[3], "temperature": 30, "error": 0}, strict=False)
                w(can.Message(timestamp=row[0], arbitration_id=reply.frame_id, data=payload,
                              is_extended_id=False))
    cmap = tmp_path / "mit.toml"
    cmap.write_text(f"""
[time]
column = "t"
unit = "s"
[signals]
"joint1.q" = {{ column = "MIT_REPLY[motor_id=2].position", unit = "rad" }}
"joint1.tau_cmd" = {{ column = "MIT_REPLY[motor_id=1].torque", unit = "N*m" }}
[can]
dbc = "{dbc}"
""")
    lg = read_log(f, load_map(cmap), {"joint1.q": "rad", "joint1.tau_cmd": "N*m"})
    t, q = lg.series["joint1.q"]
    assert t.size == data.shape[0]
    assert np.max(np.abs(q + data[:, 1])) <= 3.82e-4          # motor 2's sign, 16-bit quantum
    _, tq = lg.series["joint1.tau_cmd"]
    assert np.max(np.abs(tq - np.clip(data[:, 3], -18, 18))) <= 8.8e-3   # 12-bit torque quantum


def test_user_model_file(case, tmp_path):
    """A user's own model file (build(params=None, effects=()) -> PlantModel), here a pendulum on
    the framework's builder with its own parameter values, and its CANDIDATES restriction."""
    log, mp = case
    f = tmp_path / "my_pendulum.py"
    f.write_text(
        "from m03_plant.models import build as _build\n"
        "CANDIDATES = [('coulomb_friction', 'joint1'), ('viscous_friction', 'joint1')]\n"
        "def build(params=None, effects=()):\n"
        "    return _build('simple_pendulum', params, effects)\n")
    rep = run(str(f), log, mp, figures=False)
    assert {c["effect"] for c in rep["candidates"]} == {"coulomb_friction", "viscous_friction"}
    assert rep["steps"][0]["effect"] == "coulomb_friction"


def test_held_command_timing(tmp_path):
    """A command the rig holds between samples (zero-order hold at the log rate, 200 Hz) lags the
    states by half a sample; the map's hold = "zoh" moves its time stamps to the middle of each
    hold interval. Reference: the truth parameters and the same log's fit without the correction."""
    import tomllib

    import tomli_w

    from ident_cases import SP_SIGNALS
    from m03_plant.ident.data import hold_centres
    from m03_plant.ident.synth import excitation, make_log, write_map

    # the time stamps: each moved by half its own interval, the last by half the median one
    np.testing.assert_allclose(hold_centres(np.array([0.0, 1.0, 3.0, 4.0])), [0.5, 2.0, 3.5, 4.5])
    dt, T = 0.005, 10.0
    fine = np.arange(int(round(T / dt)) * 8 + 1) * dt / 8          # the truth's grid (dt / 8)
    u = excitation("simple_pendulum", np.floor(fine / dt + 1e-9) * dt, 0)   # held over each log interval
    info = make_log("simple_pendulum", [], T, dt, tmp_path / "log.csv", SP_SIGNALS, seed=0, inputs=u)
    free = ["link1_mass", "link1_inertia_com"]
    reps = {}
    for hold in ("sample", "zoh"):
        mp = write_map(tmp_path / f"map_{hold}.toml", info["model"], info["columns"],
                       fit={"free": free, "derive": ["dq.joint1"]})   # rates from positions (noisy dq)
        doc = tomllib.loads(mp.read_text())
        doc["signals"]["joint1.tau_cmd"]["hold"] = hold
        mp.write_text(tomli_w.dumps(doc))
        reps[hold] = run("simple_pendulum", tmp_path / "log.csv", mp, figures=False, max_steps=1)
    raw, held = (reps[h]["baseline"] for h in ("sample", "zoh"))
    assert held["holdout_rms"]["joint1.tau_cmd"] < 0.93 * raw["holdout_rms"]["joint1.tau_cmd"]
    truth = {pp.name: pp.value for pp in info["model"].parameters}
    # the inertia about the axis (what the log's accelerations identify; the COM inertia alone is
    # 1.4 % of it, below what the AK noise lets a 10 s log resolve) and the mass, from the held fit
    fit = {k: v["value"] for k, v in held["parameters"].items()}
    axis = lambda p: p["link1_inertia_com"] + p["link1_mass"] * p["link1_com"] ** 2  # noqa: E731
    assert axis(fit) == pytest.approx(axis(truth), rel=0.005)
    assert fit["link1_mass"] == pytest.approx(truth["link1_mass"], rel=0.01)
    assert any("middle of their hold intervals: joint1.tau_cmd" in n for n in reps["zoh"]["notes"])
    assert any("taken as sampled at its time stamps" in n for n in reps["sample"]["notes"])
    assert reps["zoh"]["steps"] == []


def test_unknown_hold_is_an_error(case, tmp_path):
    log, mp = case
    text = mp.read_text()
    i = text.index('[signals."joint1.tau_cmd"]')
    bad = tmp_path / "map.toml"
    bad.write_text(text[:i] + '[signals."joint1.tau_cmd"]\nhold = "foh"' + text[i + len('[signals."joint1.tau_cmd"]'):])
    _expect(MapError, r"joint1.tau_cmd.*hold = 'foh'.*'sample', 'zoh'", tmp_path, "simple_pendulum", log, bad)


def test_base_parameter_set_is_re_expressed(tmp_path):
    """A published identified set of a double pendulum (DFKI design B.0, model_1.0: I2 = 0.0798
    < m2 r2^2 = 0.1037) is consistent only as base parameters. The loop accepts it as the declared
    model, re-expressed in physical parameters with the same base parameters (I1 + m2 l1^2,
    m1 r1 + m2 l1, I2, m2 r2) and the same dynamics: checked against a second re-expression
    (link 2's mass raised further by hand), which must give the same accelerations."""
    import casadi as ca
    import tomli_w
    import tomllib

    from m03_plant.ident.plants import PlantSource
    from m03_plant.models import build
    from m03_plant.params import ParameterError, default_path

    pub = {"link1_inertia_joint": 0.047501752876886474, "link2_inertia_joint": 0.07977851452810676,
           "link1_length": 0.3, "link2_length": 0.4, "link1_mass": 0.6870144235621288,
           "link2_mass": 0.6018697747980919, "link1_com": 0.3, "link2_com": 0.4150911636151641}
    doc = tomllib.loads(default_path("double_pendulum").read_text())
    for k, v in pub.items():
        doc["parameters"][k]["value"] = v
    f = tmp_path / "published.toml"
    f.write_text(tomli_w.dumps(doc))
    with pytest.raises(ParameterError, match="inertia_com"):
        build("double_pendulum", str(f))
    with pytest.warns(UserWarning, match="base parameters"):
        src = PlantSource("double_pendulum", str(f))
    assert any("re-expressed in equivalent physical parameters" in n for n in src.notes)
    eq = {**pub, **src.equivalent}
    base = lambda p: (p["link1_inertia_joint"] + p["link2_mass"] * p["link1_length"] ** 2,  # noqa: E731
                      p["link1_mass"] * p["link1_com"] + p["link2_mass"] * p["link1_length"],
                      p["link2_inertia_joint"], p["link2_mass"] * p["link2_com"])
    np.testing.assert_allclose(base(eq), base(pub), rtol=1e-12)
    # a second physical set with the same base parameters: link 2 heavier still, link 1 absorbs it
    m2 = 1.3 * eq["link2_mass"]
    d = m2 - pub["link2_mass"]
    alt = {**pub, "link2_mass": m2, "link2_com": pub["link2_mass"] * pub["link2_com"] / m2,
           "link1_inertia_joint": pub["link1_inertia_joint"] - d * 0.09}
    alt["link1_com"] = (pub["link1_mass"] * pub["link1_com"] - d * 0.3) / pub["link1_mass"]
    m1 = 1.5 * (pub["link1_mass"] * alt["link1_com"]) ** 2 / alt["link1_inertia_joint"]
    alt.update(link1_mass=m1, link1_com=pub["link1_mass"] * alt["link1_com"] / m1)
    np.testing.assert_allclose(base(alt), base(pub), rtol=1e-12)
    m_a, m_b = src.build([]), build("double_pendulum", {**{k: v for k, v in alt.items()}})
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=m_a.nx)
        u = rng.normal(size=m_a.nu)
        fa = np.array(ca.DM(m_a.ode(x, u, m_a.parameter_values()))).ravel()
        fb = np.array(ca.DM(m_b.ode(x, u, m_b.parameter_values()))).ravel()
        np.testing.assert_allclose(fa, fb, rtol=1e-9, atol=1e-12)
