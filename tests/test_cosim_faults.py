"""Scheduled faults in the co-simulation master (`m03 cosim --fault`, `[[fault]]`,
``RunOptions.faults``), at given bus times.

- The fault campaign (tests/reliability/fault_campaign.py, run through `m03 cosim`'s command
  line): frame loss, corrupted frames, bus-off of a node and the controller killed, in one run.
  Every frame is accounted for three ways — the CAN log read by python-can's LogReader, the
  bus's counters, the nodes' counters — and every motor goes limp (kp = kd = t_ff = 0 in the
  FMU's inputs) no earlier than the AK80-9 watchdog after the last command it received and at
  most one master step later, staying limp.
- A motor fault at a time: the FMU gets the limp setpoints from the next step, the replies on
  the wire carry the error code (decoded from the CAN log) and the controller (its own process)
  reports the fault.
- A schedule that cannot work is refused before anything runs, naming the entry and the problem.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from can_emulator import ak_protocol as ak
from can_emulator.cosim import CoSimulation, CosimError, RunOptions, load_signals, main
from can_emulator.wiring import WiringError, load_wiring

ROOT = Path(__file__).resolve().parents[1]
WIRINGS = ROOT / "can_emulator" / "wirings"
sys.path.insert(0, str(ROOT / "tests" / "reliability"))
import fault_campaign as fc  # noqa: E402

STEP = 0.001


@pytest.fixture(scope="module")
def m03_fmu(fmu_files):
    return fmu_files["m03_fmi3"]


@pytest.fixture(scope="module")
def campaign(m03_fmu, tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign") / "run"
    code = fc.run_campaign(out, m03_fmu)
    return code, out


def test_campaign_faults_happen_at_their_bus_times(campaign):
    code, out = campaign
    s = json.loads((out / "summary.json").read_text())
    assert code == 1 and s["status"] == "ended_early"
    assert "controller killed by signal SIGKILL" in s["reason"]
    applied = s["faults"]["applied"]
    assert [round(e["t"], 9) for e in applied] == [0.6, 1.1, 1.3, 1.8, *fc.BUS_OFF[:2], 2.5]
    assert applied[0]["active"] == {"loss": 0.1, "ids": [1, 2, 3, 4, 5, 6]}
    assert applied[1]["active"] == {} and applied[3]["active"] == {}
    assert applied[4]["active"] == {"bus_off": ["knee_r"]}
    # the kill is seen by the master as the controller leaving the bus, just after 2.5 s
    left = float(s["reason"].split("at t = ")[1].split(" s")[0])
    assert 2.5 <= left < 2.5 + 0.0051
    assert s["simulated_time_s"] == pytest.approx(left + 0.1, abs=STEP + 1e-9)
    # the bus stops with the run: its statistics cover the run's time, not bus time run on
    # after the end
    stats = json.loads((out / "bus_stats.json").read_text())
    assert stats["time_s"] == pytest.approx(s["simulated_time_s"], abs=STEP + 1e-9)


def test_campaign_every_frame_is_counted(campaign):
    _code, out = campaign
    a = fc.account(out)
    # the faults did something
    assert a["lost"] > 20 and a["corrupted"] > 20 and a["not_received_bus_off"] >= 10
    # the CAN log (python-can's reader) is the bus's own count, per ID too
    assert a["frames_on_wire"] == a["bus_frames"] and a["per_id_counts_agree"]
    # commands on the wire = received by their nodes + lost + not received while bus-off
    assert a["unaccounted_commands"] == 0
    # ... per motor too, with the bus's per-ID lost counts (they sum to its total)
    assert all(p["unaccounted"] == 0 for p in a["per_motor"].values()), a["per_motor"]
    assert sum(p["lost"] for p in a["per_motor"].values()) == a["lost"]
    assert sum(p["lost"] > 0 for p in a["per_motor"].values()) >= 4    # 10 % of ~100 each
    # each received command was answered; a reply a bus-off node could not send is counted
    assert a["replies_sent"] == a["commands_received"]
    assert a["unaccounted_replies"] == 0 and a["reply_send_errors"] >= 1
    # a corrupted frame is destroyed, signalled and sent again: none lost that way
    assert a["corrupted"] == a["retransmissions"] == a["error_frames"]
    # the bus-off node's shortfall is exactly the commands that started while it was off
    knee = fc.limp(out)["knee_r"][0]
    assert knee["case"] == "bus_off"
    assert knee["commands_not_received"] == knee["bus_counted_rx_bus_off"] == \
        a["not_received_bus_off"]


def test_campaign_motors_limp_within_the_watchdog_and_one_step(campaign):
    _code, out = campaign
    lp = fc.limp(out)
    cases = [c for cs in lp.values() for c in cs]
    assert len(cases) == 7                       # six motors at the kill, knee_r's bus-off too
    for c in cases:
        assert c["limp_at_fmu_s"] is not None, c
        assert fc.WATCHDOG - 1e-9 <= c["delay_s"] <= fc.WATCHDOG + STEP + 1e-9, c
        assert c["stayed_limp"], c
    # knee_r recovers after its bus-off: commands reach it again and its gains come back
    sig = load_signals(out)
    t = sig["time"]
    back = lp["knee_r"][0]["limp_until_s"]
    assert back < 2.5 and (sig["knee_r.kp"][(t > back + STEP) & (t < 2.5)] > 0).all()


def test_a_motor_fault_at_a_time(m03_fmu, tmp_path):
    out = tmp_path / "motor_fault"
    ctrl = ["{python}", "-m", "m03_ctrl", "--interface", "{interface}", "--channel", "{channel}",
            "--config", "m03", "--task", "hold", "--duration", "{duration}",
            "--on-fault", "continue", "--log", "{log}"]
    code = main(["--wiring", str(WIRINGS / "m03.toml"), "--fmu", str(m03_fmu), "--duration", "1",
                 "--out", str(out), "--no-progress", "--no-figures",
                 "--fault", '{at = 0.6, motor = "knee_l", motor_fault = "over_temperature"}',
                 "--controller", *ctrl])
    s = json.loads((out / "summary.json").read_text())
    assert code == 0, s["reason"]
    assert s["faults"]["applied"] == [{"t": 0.6, "event": "motor knee_l fault over_temperature "
                                                          "(code 1) at 0.6 s"}]
    assert s["participants"]["nodes"]["knee_l"]["faults"] == 1
    sig = load_signals(out)
    t = sig["time"]
    zero = (sig["knee_l.kp"] == 0) & (sig["knee_l.kd"] == 0) & (sig["knee_l.tau_ff"] == 0) & \
        (sig["knee_l.enable"] == 0)
    assert not zero[(t > 0.3) & (t < 0.6)].any()
    assert zero[t >= 0.6 + STEP - 1e-9].all()                 # from the next master step on
    assert (sig["hip_l.kp"][t > 0.7] > 0).all()              # --on-fault continue: others hold
    # the replies of motor 2 on the wire carry the error code from then on
    codes = [(m.timestamp, ak.unpack_mit_reply(bytes(m.data)).error) for m in
             can.LogReader(str(out / "can.log")) if m.arbitration_id == 0 and m.data[0] == 2]
    assert all(e == 0 for ts, e in codes if ts < 0.6)
    after = [e for ts, e in codes if 0.6 < ts < 0.99]     # (until the controller's exit: FD
    assert len(after) > 70                                # clears an injected fault)
    assert all(e == ak.MitError.OVER_TEMPERATURE for e in after)
    # the controller, in its own process, saw it
    assert "fault knee_l code 1 (OVER_TEMPERATURE)" in (out / "controller.out").read_text()


@pytest.mark.parametrize("faults, message", [
    ([{"at": 0.1, "bus_off": ["knee_x"]}], "no bus member 'knee_x'"),
    ([{"at": 0.1, "motor": "elbow", "motor_fault": 1}], "no motor 'elbow'"),
    ([{"at": 5.0, "loss": 0.1}], "not before the end of the run"),
    ([{"at": 0.1, "kill_controller": True}], "needs a controller"),
    ([{"at": 0.1, "until": 0.3, "loss": 0.1}, {"at": 0.2, "loss": 0.2}], "overlap in time"),
    ([{"at": 0.1, "loss": 0.1, "kill_controller": True}], "exactly one of"),
    ([{"at": 0.1, "until": 0.2, "motor": "knee_l", "motor_fault": 1}], "only a bus window"),
    ([{"at": 0.1, "motor": "knee_l", "motor_fault": "melted"}], "motor_fault"),
    ([{"at": -1, "loss": 0.1}], "fault[0].at"),
    ([{"at": 0.1, "loss": 2}], "probability"),
    ([{"at": 0.1, "los": 0.1}], "unknown key(s) ['los']"),
])
def test_a_bad_schedule_is_refused_before_anything_runs(m03_fmu, tmp_path, faults, message):
    bound = load_wiring(WIRINGS / "m03.toml").bind(fmu_path=m03_fmu)
    out = tmp_path / "never"
    with pytest.raises(CosimError, match="fault schedule") as exc:
        CoSimulation(bound, m03_fmu, RunOptions(out=out, duration=1.0, faults=faults))
    assert message in str(exc.value)
    assert not out.exists()


def test_wiring_fault_tables_and_the_command_line(m03_fmu, tmp_path, capsys):
    src = (WIRINGS / "m03.toml").read_text()
    good = tmp_path / "faulty.toml"
    good.write_text(src + '\n[[fault]]\nat = 0.2\nuntil = 0.4\ncorrupt = 0.1\n')
    w = load_wiring(good)
    assert w.faults == [{"at": 0.2, "until": 0.4, "corrupt": 0.1}]
    assert w.bind(fmu_path=m03_fmu).faults == w.faults
    bad = tmp_path / "bad.toml"
    bad.write_text(src + '\n[[fault]]\nat = 0.2\nmotor = "knee_q"\nmotor_fault = 1\n')
    with pytest.raises(WiringError, match=r"fault\[0\]\.motor: no motor 'knee_q'"):
        load_wiring(bad)
    bad.write_text(src + '\n[[fault]]\nat = "soon"\nloss = 0.1\n')
    with pytest.raises(WiringError, match=r"fault\[0\]\.at"):
        load_wiring(bad)
    # --fault: an inline TOML table; anything else is one line on stderr, exit 2, no run folder
    out = tmp_path / "cli"
    assert main(["--wiring", str(good), "--fmu", str(m03_fmu), "--out", str(out),
                 "--duration", "0.5", "--fault", "at = 1"]) == 2
    err = capsys.readouterr().err
    assert "--fault 'at = 1': not an inline TOML table" in err and not out.exists()
    # the command line's entries come after the wiring's (indices count over both)
    assert main(["--wiring", str(good), "--fmu", str(m03_fmu), "--out", str(out),
                 "--duration", "0.5", "--fault", "{at = 0.3, corrupt = 0.5}"]) == 2
    err = capsys.readouterr().err
    assert "fault[0] and fault[1] overlap in time and both set corrupt" in err
    assert not out.exists()


def test_the_wiring_schedule_runs(m03_fmu, tmp_path):
    """[[fault]] in the wiring acts like --fault: a loss window on the replies only."""
    src = (WIRINGS / "m03.toml").read_text()
    wiring = tmp_path / "lossy_window.toml"
    wiring.write_text(src + '\n[[fault]]\nat = 0.3\nuntil = 0.5\nloss = 0.5\nids = [0]\n')
    bound = load_wiring(wiring).bind(fmu_path=m03_fmu)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", "--config", "m03", "--task", "hold",
           "--duration", "0.8", "--log", str(out / "controller.csv")]
    s = CoSimulation(bound, m03_fmu, RunOptions(out=out, duration=0.8, controller=cmd,
                                                progress=False, figures=False)).run()
    assert s["status"] == "ok", s["reason"]
    stats = json.loads((out / "bus_stats.json").read_text())
    ctrl = json.loads((out / "controller.csv.summary.json").read_text())
    replies_in_window = [m for m in can.LogReader(str(out / "can.log"))
                         if m.arbitration_id == 0 and 0.3 <= m.timestamp < 0.5]
    # about half of the ~240 replies of the window lost, all counted by the bus; the controller
    # counts every reply it did not get (its per-motor "missed" periods)
    assert 0.35 < stats["lost"] / len(replies_in_window) < 0.65
    assert sum(m["missed"] for m in ctrl["motors"].values()) == stats["lost"]
    assert np.isfinite(load_signals(out)["base.z"]).all()
