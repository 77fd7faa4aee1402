"""The co-simulation master (`m03 cosim`): the M03 FMU behind emulated AK80-9 motors and sensor
nodes, the controller (m03_ctrl) in its own process, lockstep and realtime.

What is checked, each against something the master does not compute itself:
- lockstep determinism: two runs, byte-identical CAN logs and signals;
- the closed loop: the robot stays standing through the controller's squat (base height, pitch,
  contact forces from the FMU), and every CAN frame's timing in the log equals the exact frame
  length of its bytes (can-utils' exact rule in frame_timing) after its predecessor;
- a controller that dies: the run folder keeps everything, summary.json says why, and every
  motor goes limp (zero gains and torque in the FMU's inputs) within the watchdog time of its
  last command (taken from the CAN log);
- bad wiring or a missing FMU: a one-line error, exit 2, no run folder;
- a controller that sleeps on the wall clock in lockstep: stopped time is detected and named.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import numpy as np
import pytest

from can_emulator.cosim import CoSimulation, CosimError, RunOptions, load_signals
from can_emulator.frame_timing import exact_frame_bits
from can_emulator.wiring import load_wiring

WIRINGS = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings"


@pytest.fixture(scope="module")
def m03_fmu(fmu_files):
    return fmu_files["m03_fmi3"]


def _bound(fmu, name="m03.toml"):
    return load_wiring(WIRINGS / name).bind(fmu_path=fmu)


def _ctrl(*args):
    return [sys.executable, "-m", "m03_ctrl", "--interface", "{interface}", "--channel",
            "{channel}", *args]


def _run(fmu, out, duration, controller, wiring="m03.toml", **kw):
    bound = _bound(fmu, wiring)
    values = dict(interface="can_emulator", channel=bound.bus.get("channel") or "m03",
                  duration=f"{duration:g}", log=str(out / "controller.csv"))
    cmd = [c.format(**values) for c in controller] if controller else None
    opts = RunOptions(out=out, duration=duration, controller=cmd, progress=False, **kw)
    return CoSimulation(bound, fmu, opts).run()


def test_lockstep_is_deterministic_with_the_controller_in_its_own_process(m03_fmu, tmp_path):
    ctrl = _ctrl("--config", "m03", "--task", "squat", "--duration", "{duration}",
                 "--log", "{log}")
    runs = []
    for i in range(2):     # (the second with master and controller on one CPU: --cpu)
        s = _run(m03_fmu, tmp_path / f"run{i}", 0.6, ctrl, figures=False,
                 cpu=min(os.sched_getaffinity(0)) if i else None)
        assert s["status"] == "ok", s["reason"]
        assert s["participants"]["controller"]["returncode"] == 0
        runs.append(tmp_path / f"run{i}")
    a, b = runs
    assert (a / "can.log").read_bytes() == (b / "can.log").read_bytes()
    assert np.array_equal(np.load(a / "signals.npy"), np.load(b / "signals.npy"))
    assert (a / "controller.csv").read_bytes() == (b / "controller.csv").read_bytes()
    assert s["frames"] > 2000     # 6 commands + 6 replies per 5 ms period, sensors at 500 Hz


def test_cpu_puts_the_master_and_the_controller_it_starts_on_that_cpu(m03_fmu, tmp_path):
    """RunOptions.cpu / --cpu: the controller inherits the one-CPU affinity, the summary says
    which, the caller's affinity is given back; a CPU this process may not use is a CosimError
    before anything starts."""
    before = os.sched_getaffinity(0)
    cpu = max(before)
    probe = [sys.executable, "-c", "import os, sys; open(sys.argv[1], 'w').write(repr(sorted("
             "os.sched_getaffinity(0))))", str(tmp_path / "affinity.txt")]
    s = _run(m03_fmu, tmp_path / "run", 0.05, probe, figures=False, cpu=cpu)
    assert (tmp_path / "affinity.txt").read_text() == repr([cpu])
    assert s["cpu"] == cpu
    assert os.sched_getaffinity(0) == before
    with pytest.raises(CosimError, match="cpu 4096: one of the CPUs this process may use"):
        _run(m03_fmu, tmp_path / "bad", 0.05, None, cpu=4096)
    assert not (tmp_path / "bad").exists()
    r = subprocess.run([str(Path(sys.executable).parent / "m03"), "cosim", "--wiring",
                        str(WIRINGS / "m03.toml"), "--fmu", str(m03_fmu), "--out",
                        str(tmp_path / "cli"), "--cpu", "first"], capture_output=True, text=True)
    assert r.returncode == 2 and "--cpu 'first': a CPU number or auto" in r.stderr, r.stderr


def test_squat_stands_and_frames_take_their_exact_bit_time(m03_fmu, tmp_path):
    out = tmp_path / "squat"
    ctrl = _ctrl("--config", "m03", "--task", "squat", "--duration", "{duration}",
                 "--log", "{log}")
    s = _run(m03_fmu, out, 5.0, ctrl)
    assert s["status"] == "ok", s["reason"]
    sig = load_signals(out)
    z, pitch = sig["base.z"], sig["base.pitch"]
    assert z.min() > 0.8 * z[0] and abs(pitch).max() < 0.1          # standing, upright
    knee = sig["knee_l.q_joint"]
    assert knee.min() < knee[0] - 0.3                                 # it did squat ...
    assert abs(knee[-1] - knee[0]) < 0.05                             # ... and came back up
    feet = sum(sig[n] for n in sig if n.startswith("foot_") and n.endswith(".fn"))
    assert feet[500:].min() > 0.5 * 15.6 * 9.81                       # both feet carry it
    for name in ("tracking.png", "bus.png", "knee_errors.png", "cable_tensions.png"):
        assert (out / name).stat().st_size > 10_000
    # the CAN log read back by python-can: back-to-back frames are spaced by exactly their
    # frame length (EOF to EOF = this frame's bits incl. 3 bits intermission of the last)
    frames = list(can.LogReader(out / "can.log"))
    assert len(frames) == s["frames"]
    tight = 0
    for prev, msg in zip(frames, frames[1:]):
        bits = exact_frame_bits(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                                msg.dlc, bytes(msg.data))
        gap_ns = round((msg.timestamp - prev.timestamp) * 1e9)
        assert gap_ns >= (bits - 0) * 1000 - 1, (prev, msg)       # never closer than its length
        if gap_ns <= bits * 1000 + 1:
            tight += 1
    assert tight > len(frames) // 3       # command/reply bursts go back to back
    # the bus figure reads the log back the same way: frame starts from the exact bit lengths
    # never overlap the previous frame (its end of frame + 3 bits intermission), and the load
    # of every control period adds up to the bus's own busy time (bus_stats.json)
    from can_emulator.cosim_figures import FIGURE_FRAMES, load_per_window, read_frame_times
    sof, eof, _ids, _keys = read_frame_times(out / "can.log", 1_000_000, {})
    assert len(eof) == s["frames"] < FIGURE_FRAMES
    assert (sof[1:] >= eof[:-1] + 3e-6 - 1e-9).all()
    _starts, load = load_per_window(sof, eof, 1_000_000, 0.005)
    assert ((load >= 0) & (load <= 1 + 1e-9)).all() and load.max() > 0.5
    busy_s = json.loads((out / "bus_stats.json").read_text())["busy_s"]
    assert load.sum() * 0.005 == pytest.approx(busy_s, rel=1e-9, abs=1e-9)
    lat = s["latency_command_to_reply_s"]
    # a reply queued at the command's end of frame goes out 3 bits later: its own 8-byte frame
    assert 1e-4 < lat["p50"] < 1.6e-4
    summary = json.loads((out / "summary.json").read_text())
    for key in ("simulated_time_s", "wall_time_s", "real_time_factor", "frames", "bus_load",
                "latency_command_to_reply_s", "tracking", "participants"):
        assert key in summary
    assert summary["simulated_time_s"] == pytest.approx(5.0)


DIE_AFTER = textwrap.dedent('''
    import os, signal, sys, can
    import can_emulator.ak_protocol as ak
    bus = can.Bus(interface="can_emulator", channel=sys.argv[1])
    clock = bus.clock
    for i in range(1, 7):
        bus.send(can.Message(arbitration_id=i, data=ak.special_frame(ak.Special.ENTER_MOTOR_MODE),
                             is_extended_id=False))
    pos = {}
    k = 0
    while True:
        while (m := bus.recv(0)) is not None:
            if m.arbitration_id == 0 and len(m.data) == 8:
                r = ak.unpack_mit_reply(bytes(m.data))
                pos.setdefault(r.motor_id, r.position)
        if len(pos) == 6:
            for i in range(1, 7):
                bus.send(can.Message(arbitration_id=i, is_extended_id=False,
                                     data=ak.pack_mit_command(pos[i], 0, 40, 1, 0)))
        k += 1
        if clock.now() >= float(sys.argv[2]):
            os.kill(os.getpid(), signal.SIGKILL)      # dies without a word
        clock.sleep(k * 0.005 - clock.now())
''')


def test_dead_controller_ends_the_run_and_the_motors_go_limp(m03_fmu, tmp_path):
    script = tmp_path / "dies.py"
    script.write_text(DIE_AFTER)
    out = tmp_path / "dead"
    s = _run(m03_fmu, out, 2.0, [sys.executable, str(script), "{channel}", "0.3"])
    assert s["ended_early"] and s["status"] == "ended_early"
    assert "controller killed by signal SIGKILL" in s["reason"]
    assert s["participants"]["controller"]["returncode"] == -9
    # everything up to then is in the folder
    sig = load_signals(out)
    assert sig["time"][-1] >= 0.3
    frames = list(can.LogReader(out / "can.log"))
    watchdog = 0.025
    for i, name in enumerate(("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"), 1):
        last_cmd = max(f.timestamp for f in frames if f.arbitration_id == i)
        assert 0.29 < last_cmd < 0.31
        # the FMU's inputs (recorded per master step): gains and torque zero after the watchdog
        t = sig["time"]
        limp = (sig[f"{name}.kp"] == 0) & (sig[f"{name}.kd"] == 0) & (sig[f"{name}.tau_ff"] == 0)
        before = t < last_cmd
        assert not limp[before & (t > 0.1)].any()                 # it was holding
        first_limp = t[(t > last_cmd) & limp][0]
        # the node goes limp at last command + watchdog; the FMU input follows at the next step
        assert last_cmd + watchdog <= first_limp <= last_cmd + watchdog + 0.001 + 1e-9
        assert limp[t >= first_limp].all()
        # no torque, once the last (quantised, ~0.004 N m) feed-forward has decayed through the
        # firmware's t_ff filter: x 0.9^40 per 1 ms step (40 cycles of 25 us)
        after = sig[f"{name}.tau"][t >= first_limp + 0.001]
        assert after[1:6] == pytest.approx(after[:5] * 0.9 ** 40, rel=1e-9, abs=1e-15)
        assert abs(sig[f"{name}.tau"][t >= first_limp + 0.004]).max() < 1e-9


def test_bad_wiring_is_one_line_and_makes_no_run_folder(m03_fmu, tmp_path):
    src = (WIRINGS / "m03.toml").read_text()
    cases = {
        "unknown variable": src.replace('p_des = "knee_l.p_des"', 'p_des = "knee_l.p_dez"'),
        "duplicate CAN ID": src.replace("can_id = 2", "can_id = 1", 1),
        "missing FMU": src.replace('model = "m03"', 'path = "no_such.fmu"'),
    }
    for what, text in cases.items():
        wiring = tmp_path / f"{what.replace(' ', '_')}.toml"
        wiring.write_text(text)
        out = tmp_path / f"out_{what.replace(' ', '_')}"
        args = [sys.executable, "-m", "m03_plant.cli", "cosim", "--wiring", str(wiring),
                "--out", str(out), "--duration", "0.1", "--no-progress"]
        if what != "missing FMU":
            args += ["--fmu", str(m03_fmu)]
        r = subprocess.run(args, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (what, r.stdout, r.stderr)
        lines = [ln for ln in r.stderr.strip().splitlines() if ln]
        assert len(lines) == 1 and lines[0].startswith("m03 cosim:"), (what, r.stderr)
        assert not out.exists(), what


def test_a_shipped_wiring_is_given_by_name_as_to_m03_wiring(fmu_files, tmp_path, capsys):
    # `m03 wiring check joint_bench` took the name, `m03 cosim --wiring joint_bench` said "wiring
    # file not found"; a name that is neither lists the shipped ones
    from can_emulator.cosim import main
    fmu = str(fmu_files["joint_bench_fmi3"])
    assert main(["--wiring", "joint_bench", "--fmu", fmu, "--duration", "0.01", "--out",
                 str(tmp_path / "run"), "--no-progress", "--no-figures"]) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["status"] == "ok"
    capsys.readouterr()
    assert main(["--wiring", "joint_bnch", "--fmu", fmu, "--out", str(tmp_path / "run2")]) == 2
    assert ("m03 cosim: joint_bnch: wiring file not found (shipped wirings, by name: "
            "example_user_fmu, joint_bench, m03)") in capsys.readouterr().err
    assert not (tmp_path / "run2").exists()


def test_a_controller_that_outstays_the_run_is_disconnected(fmu_files, tmp_path):
    # a controller that ignores {duration}: 0.1 s of bus time after the last step its
    # connection is closed (in lockstep it kept the master running and recording, a 0.05 s run
    # until the controller's own 5 s)
    fmu = fmu_files["joint_bench_fmi3"]
    bound = load_wiring(WIRINGS / "joint_bench.toml").bind(fmu_path=fmu)
    out = tmp_path / "run"
    hold = Path(__file__).with_name("foreign_fmu") / "hold_angle.py"
    ctrl = [sys.executable, str(hold), "--channel", bound.bus.get("channel") or "m03",
            "--duration", "5", "--log", str(out / "controller.csv")]
    summary = CoSimulation(bound, fmu, RunOptions(out=out, duration=0.05, controller=ctrl,
                                                  progress=False, figures=False)).run()
    assert summary["status"] == "ok", summary["reason"]
    assert len(summary["disconnected_after_end"]) == 1
    assert summary["participants"]["controller"]["exit"] != "exited with code 0"
    assert list(can.LogReader(out / "can.log"))[-1].timestamp <= 0.15


def test_a_duration_that_is_not_a_whole_number_of_steps_is_refused(m03_fmu, tmp_path):
    """--duration 0.0105 with the wiring's 1 ms step: one line naming it and the nearest whole
    durations, exit 2, no run folder (it was rounded to 10 or 11 steps without a word); float
    noise is not refused (6.0 s, 0.1 + 0.2 s of 1 ms steps)."""
    out = tmp_path / "odd"
    r = subprocess.run([sys.executable, "-m", "m03_plant.cli", "cosim", "--wiring",
                        str(WIRINGS / "m03.toml"), "--fmu", str(m03_fmu), "--out", str(out),
                        "--duration", "0.0105", "--no-progress", "--controller",
                        sys.executable, "-c", "pass"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert lines == ["m03 cosim: duration 0.0105 s: not a whole number of master steps (0.001 s, "
                     "the wiring's [fmu] step): 10.5 steps; give 0.01 s or 0.011 s"], r.stderr
    assert not out.exists()
    bound = _bound(m03_fmu)
    for duration, steps in ((6.0, 6000), (0.1 + 0.2, 300), (0.001, 1)):
        sim = CoSimulation(bound, m03_fmu, RunOptions(out=tmp_path / "x", duration=duration))
        assert sim.n_steps == steps
    for duration in (0.0004, 6.0000001, 2.5e-3 + 1e-4):
        with pytest.raises(CosimError, match=f"duration {duration:g} s: not a whole number"):
            CoSimulation(bound, m03_fmu, RunOptions(out=tmp_path / "x", duration=duration))


def test_a_wall_clock_controller_in_lockstep_is_named(m03_fmu, tmp_path):
    script = tmp_path / "wall.py"
    script.write_text(textwrap.dedent('''
        import sys, time, can
        bus = can.Bus(interface="can_emulator", channel=sys.argv[1], name="wall-clock-driver")
        for _ in range(2000):
            bus.recv(0)            # polls, never waits: lockstep time cannot move
            time.sleep(0.005)
    '''))
    s = _run(m03_fmu, tmp_path / "stall", 1.0, [sys.executable, str(script), "{channel}"],
             stall_timeout=2.0, controller_exit_timeout=1.0, figures=False)
    assert s["ended_early"]
    assert "wall-clock-driver" in s["reason"] and "realtime" in s["reason"]


def test_an_fmu_that_refuses_its_start_values_ends_the_run_with_its_message(m03_fmu, tmp_path):
    src = (WIRINGS / "m03.toml").read_text()
    text = src.replace("[bus]", "[fmu.start]\ntotal_mass = 2.0\n\n[bus]", 1)
    wiring = tmp_path / "bad_start.toml"
    wiring.write_text(text)
    out = tmp_path / "bad_start"
    r = subprocess.run([sys.executable, "-m", "m03_plant.cli", "cosim", "--wiring", str(wiring),
                        "--fmu", str(m03_fmu), "--out", str(out), "--duration", "0.2",
                        "--no-progress", "--controller", sys.executable, "-c", "pass"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, (r.stdout, r.stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ended_early"
    assert "initialisation failed" in summary["reason"] and "m03_fmi3.fmu" in summary["reason"]


def test_bus_faults_are_seeded_counted_and_survived(m03_fmu, tmp_path):
    """2 % frame loss on the wiring's bus (seeded): two runs are byte-identical, every lost frame
    is counted by the bus, the controller counts the replies it missed, and the robot stands."""
    src = (WIRINGS / "m03.toml").read_text()
    text = src.replace("seed = 0", 'seed = 11\nfaults = { loss = 0.02 }', 1)
    assert text != src
    wiring = tmp_path / "lossy.toml"
    wiring.write_text(text)
    bound = load_wiring(wiring).bind(fmu_path=m03_fmu)
    runs = []
    for i in range(2):
        out = tmp_path / f"lossy{i}"
        cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
               bound.bus.get("channel") or "m03", "--config", "m03", "--task", "squat",
               "--duration", "1", "--log", str(out / "controller.csv")]
        s = CoSimulation(bound, m03_fmu, RunOptions(out=out, duration=1.0, controller=cmd,
                                                    progress=False, figures=False)).run()
        assert s["status"] == "ok", s["reason"]
        runs.append((out, s))
    (a, sa), (b, _sb) = runs
    assert (a / "can.log").read_bytes() == (b / "can.log").read_bytes()
    stats = json.loads((a / "bus_stats.json").read_text())
    assert 0.01 < stats["lost"] / stats["frames"] < 0.03
    ctrl = json.loads((a / "controller.csv.summary.json").read_text())
    missed = sum(m["missed"] for m in ctrl["motors"].values())
    assert missed > 0
    sig = load_signals(a)
    assert sig["base.z"].min() > 0.8 * sig["base.z"][0]


def test_the_fmu_is_given_its_inputs_when_a_command_changed_them(m03_fmu, tmp_path,
                                                                 monkeypatch, fmu_input_writes):
    """The command vector goes to the FMU at a step only when a motor's command changed it since
    the last latch (an FMU input holds its value until it is set again): after every step the
    FMU's inputs, read back from it, are the vector the master holds, and with the 200 Hz
    controller most of the 1 ms steps write nothing (every step did: 300 writes in 0.3 s).
    The steps are the stepper's (a subclass sees them, compiled or interpreted)."""
    from can_emulator import cosim
    writes = fmu_input_writes
    mismatches, steps = [], []

    class Checked(cosim.FmuStepper):
        def step(self, t_ns):
            super().step(t_ns)
            idx = [i for i, (_n, _vr, typ) in enumerate(sim.inputs) if typ == "Float64"]
            held = sim.fmu.slave.getFloat64([sim.inputs[i][1] for i in idx])
            want = [float(sim.u_si[i]) for i in idx]
            steps.append(t_ns)
            if held != want:
                mismatches.append((t_ns, held, want))
    monkeypatch.setattr(cosim, "FmuStepper", Checked)
    bound = _bound(m03_fmu)
    out = tmp_path / "latch"
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", "--config", "m03", "--task", "squat",
           "--duration", "0.3", "--log", str(out / "controller.csv")]
    sim = CoSimulation(bound, m03_fmu, RunOptions(out=out, duration=0.3, controller=cmd,
                                                  progress=False, figures=False))
    s = sim.run()
    assert s["status"] == "ok", s["reason"]
    assert len(steps) == 300 and not mismatches, mismatches[:1]
    # the controller's 60 periods change the setpoints (the squat moves p_des): each period's
    # six commands arrive within one or two steps, and nothing else writes the inputs
    assert 60 <= len(writes) <= 2 * 60 + 2, len(writes)


def test_a_motor_port_writes_each_setpoint_field_to_its_own_input_in_any_order():
    """A motor's command inputs are one run of the master's vector, in the wiring's order: each
    setpoint field lands on its own input (nothing else written), and the state reads the
    FMU's outputs in SI (an identity unit as they are, another through its gain and bias)."""
    import types

    from can_emulator.ak_node import PlantInputs
    from can_emulator.cosim import MotorPort
    u = np.full(12, -1.0)
    y = np.zeros(8)
    inputs = PlantInputs(u)
    inputs.changed = False
    port = MotorPort(types.SimpleNamespace(interface="setpoint"), 0)
    order = ["kd", "enable", "p_des", "tau_ff", "v_des", "kp"]
    port.in_idx = {q: 3 + i for i, q in enumerate(order)}
    port.state_idx = {"q": (5, 1.0, 0.0), "dq": (2, 1.0, 0.0), "tau": (7, 1.0, 0.0)}
    port.bind_vectors(inputs, y)
    port.plant.set_command(0.5, -1.5, 30.0, 0.7, 2.25, True)
    want = dict(p_des=0.5, v_des=-1.5, kp=30.0, kd=0.7, tau_ff=2.25, enable=1.0)
    assert [u[port.in_idx[q]] for q in order] == [want[q] for q in order]
    assert (u[:3] == -1.0).all() and (u[9:] == -1.0).all() and inputs.changed
    port.plant.set_command(0.5, -1.5, 30.0, 0.7, 2.25, False)
    assert u[port.in_idx["enable"]] == 0.0
    y[:] = [0.0, 0.0, -2.5, 0.0, 0.0, 1.25, 0.0, 7.0]      # (the FMU writes y in place)
    assert port.plant.state() == (1.25, -2.5, 7.0)
    scaled = MotorPort(types.SimpleNamespace(interface="torque"), 1)
    scaled.state_idx = {"q": (5, 2.0, 1.0), "dq": (2, 1.0, 0.0), "tau": (7, 1.0, 0.0)}
    scaled.bind_vectors(inputs, y)
    assert scaled.plant.state() == ((1.25 - 1.0) / 2.0, -2.5, 7.0)
    inputs.changed = False
    scaled.plant.set_command(0.1, 0.2, 3.0, 0.4, 0.5, True)   # (torque interface: _law's)
    assert scaled.plant.setpoint == [0.1, 0.2, 3.0, 0.4, 0.5, 1.0] and not inputs.changed
    assert (u[:3] == -1.0).all() and (u[9:] == -1.0).all()
    no_tau = MotorPort(types.SimpleNamespace(interface="torque"), 2)
    no_tau.state_idx = {"q": (5, 1.0, 0.0), "dq": (2, 1.0, 0.0)}
    no_tau.bind_vectors(inputs, y)
    no_tau.plant.law_tau = -3.5
    assert no_tau.plant.state() == (1.25, -2.5, -3.5)


def test_controller_gets_batched_sends_through_python_cans_can_config():
    """The master starts its controller with python-can's CAN_CONFIG asking for batch_sends
    (lockstep sends travel with the next wait); a setting the user gave is kept."""
    from can_emulator.cosim import _with_batch_sends
    assert json.loads(_with_batch_sends(None)) == {"batch_sends": True}
    assert json.loads(_with_batch_sends('{"bitrate": 500000}')) == {"bitrate": 500000,
                                                                    "batch_sends": True}
    assert json.loads(_with_batch_sends('{"batch_sends": false}')) == {"batch_sends": False}
    assert _with_batch_sends("not json") == "not json"
    import can.util
    import os
    old = os.environ.get("CAN_CONFIG")
    os.environ["CAN_CONFIG"] = _with_batch_sends(None)
    try:   # what can.Bus(interface=..., channel=...) in the controller is given
        assert can.util.load_config(config={"interface": "can_emulator",
                                            "channel": "m03"})["batch_sends"] is True
    finally:
        if old is None:
            del os.environ["CAN_CONFIG"]
        else:
            os.environ["CAN_CONFIG"] = old


@pytest.mark.parametrize("reaped_first", [False, True])
def test_a_participants_cpu_time_is_counted_even_when_the_loop_reaped_it(reaped_first):
    """The summary's participant CPU: a child that burns ~0.3 s of CPU is counted whether
    _stop_process reaps it or the loop's poll() already did (which once gave 0.00 s)."""
    import time

    from can_emulator.cosim import _children_cpu, _stop_process
    cpu0 = _children_cpu()
    proc = subprocess.Popen([sys.executable, "-c",
                             "import time\nt = time.process_time()\n"
                             "while time.process_time() - t < 0.3: pass"])
    if reaped_first:
        while proc.poll() is None:
            time.sleep(0.01)
    info = _stop_process(proc, 60, cpu0)
    assert info["returncode"] == 0 and info["exit"] == "exited with code 0"
    assert info["cpu_time_s"] >= 0.25, info
