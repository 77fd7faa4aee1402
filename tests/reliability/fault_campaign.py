"""Reliability figure 2: a fault campaign during a co-simulation, every lost frame accounted for.

One `m03 cosim` run of the `make demo` wiring (lockstep, squat) with a fault schedule
(``--fault``, bus time):

- frame loss: 10 % of the motor commands (IDs 1-6) lost from 0.6 s to 1.1 s;
- corrupted frames: 5 % of all frames hit by a bit error from 1.3 s to 1.8 s (error frames,
  automatic retransmission);
- bus-off: the knee_r node held bus-off from 2.001 s to 2.061 s (longer than the AK80-9's 25 ms
  watchdog, shorter than the controller's missing limit), then restarted; the start falls while
  the command of the 2.0 s control tick to knee_r is on the wire (the controller's ticks lie on
  the 5 ms grid of bus time), so its reply cannot be sent (a counted send error);
- the controller killed (SIGKILL) at 2.5 s.

:func:`account` then checks the run folder three independent ways: the CAN log read by
python-can's ``LogReader`` (every frame on the wire), the bus's statistics (lost, corrupted,
retransmitted, not received while bus-off) and the nodes' own counters (commands received,
replies sent, send errors) — frames on the wire = frames received + frames counted lost, in
total and per motor (the bus counts lost frames per ID). And
:func:`limp` checks, from the signals the FMU got, that every motor went limp (kp = kd = t_ff = 0)
within the watchdog + one master step of the last command it received, after the bus-off and
after the kill.

Usage: python tests/reliability/fault_campaign.py [--out DIR] [--fmu-dir DIR]
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
WIRING = ROOT / "can_emulator" / "wirings" / "m03.toml"
MOTORS = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")   # CAN IDs 1..6
LOSS = (0.6, 1.1, 0.1)
CORRUPT = (1.3, 1.8, 0.05)
BUS_OFF = (2.001, 2.061, "knee_r")
KILL = 2.5
DURATION = 3.0
WATCHDOG = 0.025      # AkNodeConfig.watchdog_timeout (the wiring keeps the default)


def schedule() -> list[str]:
    """The campaign's --fault arguments (inline TOML tables)."""
    return [
        f"{{at = {LOSS[0]}, until = {LOSS[1]}, loss = {LOSS[2]}, ids = [1, 2, 3, 4, 5, 6]}}",
        f"{{at = {CORRUPT[0]}, until = {CORRUPT[1]}, corrupt = {CORRUPT[2]}}}",
        f"{{at = {BUS_OFF[0]}, until = {BUS_OFF[1]}, bus_off = [\"{BUS_OFF[2]}\"]}}",
        f"{{at = {KILL}, kill_controller = \"SIGKILL\"}}",
    ]


def run_campaign(out: Path, fmu: Path) -> int:
    """`m03 cosim` (its command-line entry, in this process) with the schedule; its exit code."""
    from can_emulator.cosim import main
    argv = ["--wiring", str(WIRING), "--fmu", str(fmu), "--duration", str(DURATION),
            "--out", str(out), "--no-progress", "--no-figures"]
    for f in schedule():
        argv += ["--fault", f]
    # (m03 cosim ignores SIGINT/SIGTERM/SIGHUP once its run folder is written: a process that
    # only prints its summary. Called in a test session, the session's handlers are restored,
    # or its later children would inherit the ignored ones)
    ends = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    before = {s: signal.getsignal(s) for s in ends}
    try:
        return main(argv)
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)


def account(run: Path) -> dict:
    """Frames on the wire vs frames received vs frames counted lost (see the module doc)."""
    import can
    run = Path(run)
    stats = json.loads((run / "bus_stats.json").read_text())
    summary = json.loads((run / "summary.json").read_text())
    nodes = summary["participants"]["nodes"]
    on_wire = collections.Counter(m.arbitration_id for m in can.LogReader(str(run / "can.log")))
    members = {m["name"]: m for m in stats["members"]}
    per_id = stats["per_id"]
    per_motor = {}
    for i, name in enumerate(MOTORS, start=1):
        lost = per_id[f"0x{i:03X}"]["lost"]
        per_motor[name] = {"commands_on_wire": on_wire[i], "received": nodes[name]["received"],
                           "lost": lost, "not_received_bus_off": members[name]["rx_bus_off"],
                           "unaccounted": on_wire[i] - nodes[name]["received"] - lost
                           - members[name]["rx_bus_off"],
                           "replies": nodes[name]["replies"],
                           "reply_send_errors": nodes[name]["send_errors"],
                           "watchdog_trips": nodes[name]["watchdog_trips"]}
    cmds = sum(p["commands_on_wire"] for p in per_motor.values())
    received = sum(p["received"] for p in per_motor.values())
    replies = sum(p["replies"] for p in per_motor.values())
    reply_errors = sum(p["reply_send_errors"] for p in per_motor.values())
    return {
        "frames_on_wire": sum(on_wire.values()), "bus_frames": stats["frames"],
        "per_id_counts_agree": all(per_id[f"0x{i:03X}"]["count"] == n for i, n in on_wire.items()),
        "commands_on_wire": cmds, "commands_received": received,
        "lost": stats["lost"], "not_received_bus_off": stats["dropped"].get("rx_bus_off", 0),
        "unaccounted_commands": cmds - received - stats["lost"]
        - stats["dropped"].get("rx_bus_off", 0),
        "corrupted": stats["corrupted"], "retransmissions": stats["retransmissions"],
        "error_frames": stats["error_frames"],
        "replies_sent": replies, "reply_send_errors": reply_errors, "replies_on_wire": on_wire[0],
        "unaccounted_replies": replies - reply_errors - on_wire[0],
        "dropped": stats["dropped"], "per_motor": per_motor,
        "status": summary["status"], "reason": summary["reason"],
        "simulated_time_s": summary["simulated_time_s"],
    }


def limp(run: Path) -> dict:
    """Per motor, each time it should go limp (the bus-off window of knee_r, the kill): the last
    command it received, the first master step at which the FMU had kp = kd = t_ff = 0 for it,
    the delay between them, and whether it stayed limp until the next command it received
    (bus-off) or the end (kill). From the CAN log: a command reaches its node at its end of
    frame unless the node was bus-off when the frame started (start of frame = end of frame -
    the frame's exact length, frame_timing), and the frames not received that way must be the
    bus's count for that node."""
    import can
    import numpy as np
    from can_emulator.cosim import load_signals
    from can_emulator.frame_timing import message_bits
    run = Path(run)
    summary = json.loads((run / "summary.json").read_text())
    stats = json.loads((run / "bus_stats.json").read_text())
    bit_s = 1.0 / stats["bitrate"]
    sig = load_signals(run)
    t = sig["time"]
    cmd_times = collections.defaultdict(list)      # (start of frame, end of frame)
    for m in can.LogReader(str(run / "can.log")):
        if 1 <= m.arbitration_id <= len(MOTORS):
            cmd_times[m.arbitration_id].append(
                (m.timestamp - (message_bits(m) - 3) * bit_s, m.timestamp))   # 3: intermission
    rx_bus_off = {mb["name"]: mb["rx_bus_off"] for mb in stats["members"]}

    def zero(name):
        return (sig[f"{name}.kp"] == 0) & (sig[f"{name}.kd"] == 0) & (sig[f"{name}.tau_ff"] == 0)

    out = {}
    for i, name in enumerate(MOTORS, start=1):
        z = zero(name)
        sof = np.array([a for a, _b in cmd_times[i]])
        eof = np.array([b for _a, b in cmd_times[i]])
        cases = []
        if name == BUS_OFF[2]:
            start, end = BUS_OFF[0], BUS_OFF[1]
            missed = (sof >= start) & (sof < end)
            last = float(eof[sof < start][-1])
            nxt = eof[sof >= end]
            cases.append(("bus_off", last, float(nxt[0]) if nxt.size else float(t[-1]),
                          int(missed.sum()), rx_bus_off[name]))
        # the kill: every command the controller sent before it died is on the wire and
        # reached its node (no fault active then)
        cases.append(("controller_killed", float(eof[-1]), float(t[-1]), None, None))
        res = []
        for kind, last, until, missed, counted in cases:
            after = np.nonzero((t > last) & z)[0]
            first = float(t[after[0]]) if after.size else None
            span = (t >= (first if first is not None else np.inf)) & (t < until)
            c = {"case": kind, "last_command_s": last, "limp_at_fmu_s": first,
                 "delay_s": None if first is None else first - last,
                 "stayed_limp": bool(first is not None and z[span].all()),
                 "limp_until_s": until}
            if missed is not None:
                c["commands_not_received"] = missed
                c["bus_counted_rx_bus_off"] = counted
            res.append(c)
        out[name] = res
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "fault_campaign")
    ap.add_argument("--fmu-dir", type=Path, default=Path(os.environ.get("M03_FMU_DIR",
                                                                         ROOT / "build" / "fmu")))
    args = ap.parse_args(argv)
    fmu = args.fmu_dir / "m03_fmi3.fmu"
    code = run_campaign(args.out.resolve(), fmu)
    a, lp = account(args.out), limp(args.out)
    (args.out / "campaign.json").write_text(json.dumps({"account": a, "limp": lp}, indent=1))
    print(f"fault_campaign: m03 cosim exit {code}: {a['status']} ({a['reason']})")
    print(f"  frames on the wire {a['frames_on_wire']} (bus: {a['bus_frames']}); motor commands "
          f"{a['commands_on_wire']} = received {a['commands_received']} + lost {a['lost']} + "
          f"not received while bus-off {a['not_received_bus_off']} "
          f"(unaccounted {a['unaccounted_commands']})")
    print(f"  replies sent {a['replies_sent']} - send errors {a['reply_send_errors']} = on the "
          f"wire {a['replies_on_wire']} (unaccounted {a['unaccounted_replies']}); corrupted "
          f"{a['corrupted']}, retransmitted {a['retransmissions']}")
    worst = max(c["delay_s"] for cs in lp.values() for c in cs)
    print(f"  limp (kp = kd = t_ff = 0 at the FMU) after the last command received: worst "
          f"{1e3 * worst:.3f} ms (watchdog {1e3 * WATCHDOG:g} ms + one step 1 ms); stayed limp: "
          f"{all(c['stayed_limp'] for cs in lp.values() for c in cs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
