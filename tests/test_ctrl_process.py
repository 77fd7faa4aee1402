"""``python -m m03_ctrl`` as its own OS process on the project's lockstep bus, against emulated
AK80-9 nodes with tiny plants (and the stand-in joint encoders and IMU) served from this test
process: entering motor mode, the squat tracked within a bound computed from the plant's inertia
and the gains, byte-identical logs of two runs, a silent motor, a stopped node runner, a motor
fault, a motor that never answers, SIGTERM, the hold task, python-can's own virtual bus (wall
clock), and the modules the controller process imports."""
from __future__ import annotations

import csv
import json
import math
import signal
import time
import uuid

import can
import pytest
from ctrl_harness import (At, Silenced, lockstep_bus, m03_sensor_nodes, motor_nodes,
                          run_controller, wait_rows)
from scipy.interpolate import BPoly

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import FirmwareState
from can_emulator.node_runner import NodeRunner
from can_emulator.tiny_plant import TinyPlant
from m03_ctrl.config import load_config
from m03_plant.params import default_path, load_params

CFG = load_config("m03")
RANGES = {m.can_id: m.ranges for m in CFG.motors}
NAMES = [m.name for m in CFG.motors]


def m03_nodes(**config):
    nodes, plants = motor_nodes(range(1, 7), RANGES, **config)
    return nodes, plants


# ---------------------------------------------------------------------------------------------
# the squat, tracked
# ---------------------------------------------------------------------------------------------

def squat_reference_motor():
    """{motor: r(tau)} motor angles of the squat relative to the ready pose, built independently
    of m03_ctrl: the plan's boundary conditions as a scipy Bernstein interpolant (rest at each
    breakpoint), the joint displacement hip +d, knee -2d, ankle +d, and the cable routing from
    the plant's own parameter file (knee: r_k q_knee; ankle: r_a (q_ankle + c q_knee))."""
    P = load_params(default_path("m03"))
    sq = CFG.squat
    t1, t2 = sq.stand, sq.stand + sq.down
    t3, t4 = t2 + sq.hold, t2 + sq.hold + sq.up
    d = BPoly.from_derivatives([t1, t2, t3, t4], [[0, 0, 0], [sq.depth, 0, 0], [sq.depth, 0, 0],
                                                  [0, 0, 0]], extrapolate=False)

    def depth(tau):
        return 0.0 if tau <= t1 or tau >= t4 else float(d(tau))
    rk, ra, c = (P.value(k) for k in ("knee_cable_ratio", "ankle_cable_ratio", "ankle_knee_coupling"))
    gain = {"hip": 1.0, "knee": rk * -2.0, "ankle": ra * (1.0 + c * -2.0)}
    return {m.name: (lambda tau, g=gain[m.kind]: g * depth(tau)) for m in CFG.motors}, gain


def tracking_bound(kind: str, height: float, J: float, b: float) -> float:
    """Largest |q(s) - r(s)| for a tiny plant (inertia J, viscous b) under the MIT law with the
    squat gains, the command held for one period T (+ bus delay), quintic of height ``height``:

    error dynamics  J e'' + (kd + b) e' + kp e = F,  F = J r'' + b r' + kp (r - p_k) + kd (r' - v_k)
    + quantisation of the command (kp dp + kd dv).  Overdamped ((kd+b)^2 >= 4 J kp, asserted), the
    impulse response is non-negative with integral 1/kp, so |e| <= sup|F| / kp. With
    |r - p_k| <= v_max (T + D), |r' - v_k| <= a_max (T + D), D the delay of a command after its
    tick (the tick's frames: 6 commands, 6 replies, 6 sensor frames of at most 135 bits at
    1 Mbit/s), plus the reply's quantum, plus v_max D because a reply is stamped at its end of
    frame but samples the motor when the command arrived ("before", BK)."""
    g = CFG.gains["squat"][kind]
    r = CFG.motor({"hip": "hip_l", "knee": "knee_l", "ankle": "ankle_l"}[kind]).ranges
    assert (g.kd + b) ** 2 >= 4 * J * g.kp, "the bound needs an overdamped loop"
    T = CFG.period
    D = 18 * 135e-6
    v_max = 15 / 8 * height / CFG.squat.down
    a_max = 10 / math.sqrt(3) * height / CFG.squat.down ** 2
    F = (J * a_max + b * v_max + g.kp * v_max * (T + D) + g.kd * a_max * (T + D)
         + g.kp * r.p_quantum + g.kd * r.v_quantum)
    return F / g.kp + 2 * r.p_quantum + v_max * D


def test_squat_on_six_motors_tracks_within_the_computed_bound(tmp_path):
    log, mods = tmp_path / "squat.csv", tmp_path / "modules.json"
    nodes, plants = m03_nodes()
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--task", "squat", "--debug-modules", str(mods)], log,
                             m03_sensor_nodes(plants))
    assert run.code == 0, run.err
    s = run.summary
    assert s["reason"] == "duration reached" and s["periods"] == 1100     # 5.5 s at 5 ms
    assert s["exit_motor_mode_acknowledged"] == NAMES
    assert all(n.state == FirmwareState.REST for n in nodes)               # FD reached them all
    for name, m in s["motors"].items():
        assert m["missed"] == 0 and m["faults"] == 0 and m["clamped"] == 0, (name, m)
        assert m["replies"] >= 1100
    assert s["sensors"]["frames"] > 0 and s["sensors"]["crc_errors"] == 0
    assert s["compute_us"]["n"] == 1100 and s["compute_us"]["p99"] > 0
    assert s["send_errors"] == 0          # start-up's burst waited for room in the tx queue
    assert 0 < s["cpu_us_per_period"] < 1e6 * s["period_s"] * 100      # measured, finite
    # the grid: ticks exactly one period apart in bus time, no lateness in lockstep
    t = run.col("t")
    assert all(abs((b - a) - 0.005) < 1e-9 for a, b in zip(t, t[1:]))
    assert set(run.col("late")) == {0.0}
    ref, gain = squat_reference_motor()
    plant = TinyPlant()
    t_loop = run.col("t_loop")
    worst = {}
    for m in CFG.motors:
        q, age, p_des = run.col(f"{m.name}.q"), run.col(f"{m.name}.age"), run.col(f"{m.name}.p_des")
        ready = p_des[0]
        height = abs(gain[m.kind] * CFG.squat.depth)
        bound = tracking_bound(m.kind, height, plant.inertia, plant.damping)
        err = [abs(qi - (ready + ref[m.name](tl - a))) for qi, tl, a in zip(q, t_loop, age)]
        worst[m.name] = (max(err), bound)
        assert max(err) <= bound, (m.name, max(err), bound)
        # the motion really happened: the motor went the full squat depth and back
        assert min(q) == pytest.approx(ready + min(0, gain[m.kind]) * CFG.squat.depth, abs=0.02)
        assert max(q) == pytest.approx(ready + max(0, gain[m.kind]) * CFG.squat.depth, abs=0.02)
        assert max(abs(x) for x in run.col(f"{m.name}.tau")) < 18.0       # never at the limit
    # the reference the controller logged is the same squat in joint space (hip +d, knee -2d)
    i_low = t_loop.index(min(t_loop, key=lambda x: abs(x - 2.75)))
    assert run.col("hip_l.q_ref")[i_low] - run.col("hip_l.q_ref")[0] == pytest.approx(0.25)
    assert run.col("knee_r.q_ref")[i_low] - run.col("knee_r.q_ref")[0] == pytest.approx(-0.5)
    # the stand-in knee encoder (knee motor / 3) agrees with the motor-side joint estimate
    enc, qm = run.col("enc.knee_l"), run.col("knee_l.q_motor")
    assert max(abs(a - b) for a, b in zip(enc, qm)) < 0.01
    assert set(run.col("imu.az")) == {9.81}
    # the import rule: before the bus opens only the codecs of can_emulator are loaded; python-
    # can itself then loads the emulator's plugin (interface + its wire format + the statistics
    # file writer), never the bus model, its server, the master or the nodes
    m = json.loads(mods.read_text())
    forbidden = ("can_emulator.bus_server", "can_emulator.bus_model", "can_emulator.cosim",
                 "can_emulator.fmu_port", "can_emulator.node_runner", "can_emulator.ak_node",
                 "can_emulator.sensor_nodes", "can_emulator.tiny_plant", "can_emulator.clock",
                 "fmpy", "m03_plant", "casadi")
    for mod in m["at_exit"]:
        assert not mod.startswith(forbidden), mod
    emu_before = {x for x in m["before_bus"] if x.startswith("can_emulator")}
    assert emu_before == {"can_emulator", "can_emulator.compiled", "can_emulator.c_library",
                          "can_emulator.ak_protocol", "can_emulator.sensor_protocol"}
    # (compiled, c_library: the package's import finder and where it finds the codecs' builds)
    emu_after = {x for x in m["at_exit"] if x.startswith("can_emulator")}
    assert emu_after - emu_before == {"can_emulator.interface", "can_emulator.bus_protocol",
                                      "can_emulator.can_frame", "can_emulator.bus_stats"}


def test_two_lockstep_runs_give_byte_identical_logs(tmp_path):
    logs, summaries = [], []
    for i in range(2):
        nodes, plants = m03_nodes()
        with lockstep_bus() as srv:
            run = run_controller(srv, nodes, ["--duration", "1.2"], tmp_path / f"r{i}.csv",
                                 m03_sensor_nodes(plants))
        assert run.code == 0, run.err
        logs.append((tmp_path / f"r{i}.csv").read_bytes())
        s = dict(run.summary)
        for k in ("compute_us", "tick_us", "phase_us", "cpu_us_per_period", "channel"):   # timings, name
            s.pop(k)
        summaries.append(s)
    assert len(logs[0]) > 100_000 and logs[0] == logs[1]
    assert summaries[0] == summaries[1]


# ---------------------------------------------------------------------------------------------
# missing replies, faults, start-up, signals
# ---------------------------------------------------------------------------------------------

def test_a_silent_motor_is_counted_and_the_safe_action_runs(tmp_path):
    log = tmp_path / "silent.csv"
    nodes, plants = m03_nodes()
    t_off = 0.5
    nodes[4] = Silenced(nodes[4], t_off)                       # knee_r stops hearing at 0.5 s
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--duration", "3", "--missing-limit", "10"], log,
                             m03_sensor_nodes(plants))
    assert run.code == 4, run.err
    assert "knee_r (CAN ID 5) silent for 11 periods" in run.err
    s = run.summary
    assert s["reason"] == "knee_r stopped answering"
    # 11 periods to detect it, then still silent through the safe action's 100 periods
    assert s["motors"]["knee_r"]["max_missed_run"] == 11 + round(CFG.safe_time / CFG.period)
    assert all(s["motors"][n]["missed"] == 0 for n in NAMES if n != "knee_r")
    mode = [r["mode"] for r in run.rows]
    first_safe = mode.index("safe")
    t_safe = run.col("t")[first_safe]                          # bus time
    # silent from the first tick after 0.5 s: 11 missed periods later (the reply to the command
    # of the tick before is the last one heard)
    assert t_safe == pytest.approx(t_off + 11 * 0.005, abs=0.0051)
    assert "safe action" in run.rows[first_safe]["event"]
    safe = run.rows[first_safe:]
    assert all(r["mode"] == "safe" for r in safe)
    assert len(safe) == pytest.approx(CFG.safe_time / CFG.period, abs=1)
    for m in CFG.motors:                             # each held where it was, v_des = 0
        assert len({r[f"{m.name}.p_des"] for r in safe}) == 1
    for r in safe:
        for m in CFG.motors:
            assert float(r[f"{m.name}.kp"]) == CFG.safe[m.kind].kp
            assert float(r[f"{m.name}.kd"]) == CFG.safe[m.kind].kd
            assert float(r[f"{m.name}.v_des"]) == 0.0 and float(r[f"{m.name}.t_ff"]) == 0.0
    assert s["exit_motor_mode_acknowledged"] == [n for n in NAMES if n != "knee_r"]
    assert all(n.state == FirmwareState.REST for i, n in enumerate(nodes) if i != 4)


def test_node_runner_stopped_all_motors_missing_clean_exit(tmp_path):
    log = tmp_path / "stopped.csv"
    nodes, plants = m03_nodes()

    def stop_nodes(proc, runner, node_bus):
        wait_rows(log, 60, proc)
        runner.stop()
        node_bus.shutdown()                                    # the controller is alone now
        return True
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--duration", "30"], log, m03_sensor_nodes(plants),
                             during=stop_nodes)
    assert run.code == 4, run.err
    for n in NAMES:
        assert f"{n} (CAN ID" in run.err and run.summary["motors"][n]["max_missed_run"] >= 11
    assert run.summary["exit_motor_mode_acknowledged"] == []
    assert run.rows[-1]["mode"] == "safe"
    assert run.col("t_loop")[-1] < 30


@pytest.mark.parametrize("policy", ["safe", "continue"])
def test_motor_fault_sets_it_limp(tmp_path, policy):
    log = tmp_path / "fault.csv"
    nodes, plants = m03_nodes()
    fault = At(1.2, lambda now: nodes[2].inject_fault(ak.MitError.OVER_CURRENT))   # ankle_l
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--duration", "2.5", "--on-fault", policy], log,
                             m03_sensor_nodes(plants) + [fault])
    assert "fault ankle_l code 2 (OVER_CURRENT): motor set limp" in run.err
    s = run.summary
    assert s["motors"]["ankle_l"]["faults"] == 1 and s["motors"]["ankle_l"]["fault_code"] == 2
    err = run.col("ankle_l.err")
    k = next(i for i, e in enumerate(err) if e == 2)
    after = run.rows[k:]
    for r in after:                                   # limp: all zero from the fault on
        assert [float(r[f"ankle_l.{f}"]) for f in ("kp", "kd", "t_ff")] == [0.0, 0.0, 0.0]
    if policy == "safe":
        assert run.code == 5 and s["reason"] == "fault of ankle_l (code 2)"
        assert all(r["mode"] == "safe" for r in after)
        assert float(after[1]["hip_l.kp"]) == CFG.safe["hip"].kp
        assert float(after[1]["hip_l.v_des"]) == 0.0
    else:
        assert run.code == 0, run.err
        assert all(r["mode"] == "run" for r in after)
        assert float(after[-1]["hip_l.kp"]) == CFG.gains["squat"]["hip"].kp
    assert nodes[2].state == FirmwareState.REST      # FD at the end cleared the fault


def test_a_motor_that_never_answers_is_named_exit_3(tmp_path):
    nodes, _ = motor_nodes(range(1, 6), RANGES)       # no motor 6
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, [], tmp_path / "x.csv")
    assert run.code == 3
    assert "no reply entering motor mode from ankle_r (CAN ID 6) after 10 tries" in run.err
    assert run.summary["periods"] == 0
    assert all(n.state == FirmwareState.REST for n in nodes)   # the others were let go again


def test_sigterm_exits_motor_mode_and_keeps_the_log(tmp_path):
    log = tmp_path / "term.csv"
    nodes, plants = m03_nodes()

    def term(proc, runner, node_bus):
        wait_rows(log, 100, proc)
        proc.send_signal(signal.SIGTERM)
        return False
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--task", "hold"], log, m03_sensor_nodes(plants),
                             during=term)
    assert run.code == 128 + signal.SIGTERM, run.err
    assert run.summary["reason"] == "stopped by SIGTERM"
    assert len(run.rows) >= 100 and run.summary["log_rows"] == len(run.rows)
    assert run.summary["exit_motor_mode_acknowledged"] == NAMES
    assert all(n.state == FirmwareState.REST for n in nodes)
    assert (tmp_path / "term.csv.summary.json").exists()


# ---------------------------------------------------------------------------------------------
# hold, other configs, other buses
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("config,ratio", [("single_motor", 1.0), ("joint_bench", 3.0)])
def test_hold_moves_one_motor_to_the_target_and_holds(tmp_path, config, ratio):
    log = tmp_path / "hold.csv"
    nodes, plants = motor_nodes([1])
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--config", config, "--task", "hold", "--target", "-0.4",
                                          "--move-time", "0.5", "--duration", "1.5"], log)
    assert run.code == 0, run.err
    name = load_config(config).motors[0].name
    p = run.col(f"{name}.p_des")
    assert p[-1] == pytest.approx(ratio * -0.4, abs=1e-12)
    # unloaded tiny plant: at rest the motor sits at p_des within the command's and the reply's
    # quanta (plus the t_ff-free law's zero steady-state error)
    assert run.col(f"{name}.q")[-1] == pytest.approx(ratio * -0.4, abs=3 * ak.MIT_RANGES["AK80-9"].p_quantum)
    assert plants[1].q == pytest.approx(ratio * -0.4, abs=2 * ak.MIT_RANGES["AK80-9"].p_quantum)
    assert run.col(f"{name}.q_ref")[-1] == pytest.approx(-0.4)


def test_receive_own_messages_through_bus_kwargs(tmp_path):
    nodes, plants = m03_nodes()
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--task", "hold", "--duration", "0.25", "--bus-kwargs",
                                          "receive_own_messages=True", "name=ctrl"],
                             tmp_path / "own.csv", m03_sensor_nodes(plants))
    assert run.code == 0, run.err
    s = run.summary
    # every frame we sent came back marked as our own and was not taken for a reply
    assert s["own_frames"] >= 6 * 50 and s["unknown_frames"] == 0
    assert all(m["missed"] == 0 for m in s["motors"].values())


def test_python_can_virtual_bus_on_the_wall_clock(tmp_path, capsys):
    """python-can's own in-process virtual bus (so the controller runs in this process, its
    main() called directly): no bus clock, the wall clock paces the loop, message timestamps
    (epoch) are converted to it. The emulator's plugin is never loaded."""
    import sys

    from m03_ctrl.__main__ import main
    ch = f"v{uuid.uuid4().hex[:8]}"
    nodes, plants = motor_nodes([1], watchdog_timeout=None)
    node_bus = can.Bus(interface="virtual", channel=ch)
    log = tmp_path / "v.csv"
    with NodeRunner(node_bus, nodes):
        code = main(["--interface", "virtual", "--channel", ch, "--config", "single_motor",
                     "--task", "hold", "--target", "0.2", "--move-time", "0.2", "--duration",
                     "0.6", "--missing-limit", "1000", "--log", str(log)])
    node_bus.shutdown()
    out = capsys.readouterr().out
    s = json.loads(out.strip().splitlines()[-1])
    assert code == 0 and s["clock"] == "wall"
    assert s["motors"]["joint"]["replies"] > 50
    assert plants[1].q == pytest.approx(0.2, abs=0.01)
    with open(log, newline="") as f:
        ages = [float(r["joint.age"]) for r in csv.DictReader(f)]
    assert all(0 <= a < 0.5 for a in ages)          # stamps converted to the loop's clock


def test_on_a_foreign_interface_no_emulator_module_but_the_codecs_is_loaded(tmp_path):
    """With python-can's virtual interface nobody answers (exit 3), but the process's modules
    show what the controller itself imports: of can_emulator only the two codecs (and the
    package's import finder with its library helper)."""
    import subprocess
    import sys
    mods = tmp_path / "mods.json"
    res = subprocess.run([sys.executable, "-m", "m03_ctrl", "--interface", "virtual", "--channel",
                          "nobody", "--config", "single_motor", "--debug-modules", str(mods)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 3 and "joint (CAN ID 1)" in res.stderr
    loaded = json.loads(mods.read_text())["at_exit"]
    assert {m for m in loaded if m.startswith("can_emulator")} == {
        "can_emulator", "can_emulator.compiled", "can_emulator.c_library",
        "can_emulator.ak_protocol", "can_emulator.sensor_protocol"}
    assert not [m for m in loaded if m.startswith(("fmpy", "m03_plant", "casadi", "numpy"))]


def test_realtime_emulated_bus_paces_on_its_wall_clock(tmp_path):
    """The project's bus in realtime mode: bus.clock is wall time since the server started; the
    loop keeps its grid (late ticks counted, never drifting) and holds the motor."""
    from can_bus_helpers import bus_server
    log = tmp_path / "rt.csv"
    nodes, plants = motor_nodes([1])
    with bus_server("realtime") as srv:
        run = run_controller(srv, nodes, ["--config", "single_motor", "--task", "hold",
                                          "--target", "0.3", "--move-time", "0.3", "--duration",
                                          "1.0", "--missing-limit", "1000"], log)
    assert run.code == 0, run.err
    s = run.summary
    assert s["clock"] == "bus" and s["motors"]["joint"]["replies"] > 20
    t, late = run.col("t"), run.col("late")
    t0 = t[0]
    assert all(abs((x - t0) / 0.005 - round((x - t0) / 0.005)) < 1e-6 for x in t)   # on the grid
    assert min(late) >= 0.0
    last = round((t[-1] - t0) / 0.005)                  # grid index of the last tick: < 200
    assert 150 <= last <= 199 and len(t) <= 200
    assert plants[1].q == pytest.approx(0.3, abs=0.01)


def test_against_the_m03_motors_process_and_it_stopping(tmp_path):
    """Three processes: the bus server (this test), `m03 motors` (six AK nodes, tiny plants) and
    the controller. The motors process is stopped (SIGTERM) mid-run: the controller counts the
    missing replies, runs the safe action with nobody answering, and exits 4 cleanly."""
    import os
    import subprocess
    import sys

    from can_bus_helpers import bus_server
    from ctrl_harness import ROOT, controller_cmd
    log = tmp_path / "cli.csv"
    with bus_server("lockstep", start_members=2) as srv:
        env = dict(os.environ, M03_CAN_DIR=srv.config.socket_dir)
        motors = subprocess.Popen([sys.executable, "-m", "m03_plant.cli", "motors", "--channel",
                                   srv.config.channel, "--ids", "1,2,3,4,5,6"], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ctrl = subprocess.Popen(controller_cmd(srv.config.channel, "--duration", "20", "--log",
                                               str(log)), env=env, cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            wait_rows(log, 200, ctrl)
            motors.send_signal(signal.SIGTERM)
            m_out, _ = motors.communicate(timeout=60)
            out, err = ctrl.communicate(timeout=120)
        finally:
            for p in (motors, ctrl):
                if p.poll() is None:
                    p.kill()
                    p.communicate()
    assert motors.returncode == 0
    nodes = json.loads(m_out.strip().splitlines()[-1])["motors"]
    assert all(n["commands"] >= 190 for n in nodes.values())     # (the last few may be in flight)
    assert ctrl.returncode == 4, err
    s = json.loads(out.strip().splitlines()[-1])
    assert all(s["motors"][n]["max_missed_run"] > 10 for n in NAMES)
    assert s["periods"] >= 200 and s["exit_motor_mode_acknowledged"] == []
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    first_safe = next(i for i, r in enumerate(rows) if r["mode"] == "safe")
    # before the stop every motor answered every period
    assert all(float(r["hip_l.age"]) <= 0.0051 for r in rows[1:first_safe - 11])


@pytest.mark.parametrize("node_kw,config_line,temp", [
    ({"reply_length": 6}, "", ""),                                       # legacy firmware
    ({"temperature_encoding": "offset40"}, 'temperature_encoding = "offset40"', "25"),
    ({}, "", "25"),
])
def test_reply_variants_end_to_end(tmp_path, node_kw, config_line, temp):
    from m03_ctrl.config import CONFIG_DIR
    cfg = tmp_path / "c.toml"
    cfg.write_text((CONFIG_DIR / "single_motor.toml").read_text().replace(
        "[controller]\n", f"[controller]\n{config_line}\n"))
    nodes, plants = motor_nodes([1], **node_kw)
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--config", str(cfg), "--task", "hold", "--target",
                                          "0.5", "--duration", "1.5"], tmp_path / "v.csv")
    assert run.code == 0, run.err
    assert run.summary["motors"]["joint"]["missed"] == 0
    assert {r["joint.temp"] for r in run.rows} == {temp}
    assert {r["joint.err"] for r in run.rows} == ({""} if temp == "" else {"0"})
    assert run.col("joint.q")[-1] == pytest.approx(0.5, abs=1e-3)


def test_a_killed_controller_leaves_a_complete_log_and_the_watchdogs_make_the_motors_limp(tmp_path):
    """SIGKILL (no handler can run): every row written so far is complete on disk (each handed
    to the log's writer process as it is made), and the motors, no longer commanded, go limp by
    their own CAN watchdog."""
    log = tmp_path / "kill.csv"
    nodes, plants = m03_nodes()

    def kill(proc, runner, node_bus):
        wait_rows(log, 80, proc)
        proc.kill()
        proc.wait()
        t_kill = node_bus.clock.now()
        end = t_kill + 0.1
        while node_bus.clock.now() < end:       # let bus time run on with the nodes alone
            time.sleep(0.01)
        return False
    with lockstep_bus() as srv:
        run = run_controller(srv, nodes, ["--task", "hold"], log, m03_sensor_nodes(plants),
                             during=kill)
    assert run.code == -signal.SIGKILL
    text = log.read_text()
    assert text.endswith("\n")
    with open(log, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 80 and all(None not in r.values() and len(r) == len(rows[0]) for r in rows)
    assert all(n.stats.watchdog_trips >= 1 for n in nodes)
