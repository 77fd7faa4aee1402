"""The co-simulation's floor: what one 5 ms control period of ``make demo`` costs at the least.

Lockstep runs the master and the controller one after the other, so a period's wall time is at
least the sum of the parts that no design of the master removes, each measured here in the same
run:

1. the plant: five 1 ms FMU steps with their inputs and outputs, through the master's own
   ``FmuPort`` calls (the plant-only loop of ``bench_cosim.py``);
2. the controller's own work for the period in process (``bench_ctrl.py``'s: parse the six MIT
   replies, the demo's law — ``virtual_leg`` on the squat —, pack the six commands);
3. python-can's own code per received frame: ``BusABC.recv`` over an interface whose
   ``_recv_internal`` hands out a ready, already-filtered ``Message`` (what any python-can
   interface costs at the least), times the frames the controller receives per period (from the
   wiring: one reply per motor and every sensor frame);
4. the two cross-process hand-overs of a lockstep period (master -> controller -> master): a
   blocking ping-pong between two Python processes over a SOCK_SEQPACKET socketpair, the bus's
   transport, both on one CPU as ``make demo`` places them (``m03 cosim --cpu auto``); the same
   where the OS puts them is printed beside it.

The bus model, the AK80-9 and sensor nodes, the socket protocol and the master's glue are not in
the sum: the floor is what is left were they free. It is printed next to the wall time per period
that the 20x and 100x goals allow (250 and 50 us).

Usage: python tests/bench/bench_budget.py [--fmu-dir DIR] [--seconds S]
"""
from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from importlib.metadata import version
from pathlib import Path

import can

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_cosim import _plant_only, demo_wiring  # noqa: E402
from bench_ctrl import bench_controller_period  # noqa: E402
from can_emulator.wiring import load_wiring  # noqa: E402

CONTROL_PERIOD = 0.005      # the demo's (m03_ctrl's default, the paper's 200 Hz)


class _ReadyBus(can.BusABC):
    """A python-can interface at its cheapest: every recv() gets the same ready Message."""

    def __init__(self, msg: can.Message):
        self._msg = msg
        super().__init__(channel="floor")

    def _recv_internal(self, timeout):
        return self._msg, True

    def send(self, msg, timeout=None):
        pass


def pycan_recv_us(n: int = 200_000) -> float:
    """Microseconds of python-can's own ``BusABC.recv`` per frame."""
    bus = _ReadyBus(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
    recv = bus.recv
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            recv(0.01)
        return (time.perf_counter() - t0) / n * 1e6
    finally:
        bus.shutdown()


def round_trip_us(n: int = 20_000, cpu: int | None = None) -> float:
    """Microseconds per blocking ping-pong between two processes (two wake-ups), both on ``cpu``
    when given (the child inherits the affinity set before the fork)."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    affinity = os.sched_getaffinity(0)
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    pid = os.fork()
    if pid == 0:                # the echoing side: what the controller is to the master
        a.close()
        try:
            while True:
                m = b.recv(64)
                if not m:
                    break
                b.send(m)
        finally:
            os._exit(0)
    b.close()
    try:
        msg = bytes(16)
        for _ in range(500):    # both processes running and their pages touched
            a.send(msg)
            a.recv(64)
        t0 = time.perf_counter()
        for _ in range(n):
            a.send(msg)
            a.recv(64)
        return (time.perf_counter() - t0) / n * 1e6
    finally:
        a.close()
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, affinity)


def frames_to_controller(wiring: Path, fmu: Path) -> float:
    """Frames the controller receives per control period: a reply per motor command plus every
    sensor frame (an encoder sends one per sample, the IMU two)."""
    bound = load_wiring(wiring).bind(fmu_path=fmu)
    n = float(len(bound.motors))
    for enc in bound.encoders:
        n += CONTROL_PERIOD / enc.period
    if bound.imu is not None:
        n += 2 * CONTROL_PERIOD / bound.imu.period
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmu-dir", default="build/fmu")
    ap.add_argument("--seconds", type=float, default=2.0)
    a = ap.parse_args(argv)
    fmu = Path(a.fmu_dir) / "m03_fmi3.fmu"
    print("load average", " ".join(open("/proc/loadavg").read().split()[:3]))
    steps = round(CONTROL_PERIOD / load_wiring(demo_wiring()).bind(fmu_path=fmu).step)
    plant = steps / _plant_only(fmu, a.seconds) * 1e6
    ctrl = 1e6 / bench_controller_period(a.seconds, "virtual_leg")
    n_rx = frames_to_controller(demo_wiring(), fmu)
    recv = pycan_recv_us()
    rt = round_trip_us(cpu=min(os.sched_getaffinity(0)))
    rt_free = round_trip_us()
    parts = [(f"plant: {steps} FMU steps with inputs and outputs (FmuPort)", plant),
             ("controller's own work in process (parse 6, virtual_leg law, pack 6)", ctrl),
             (f"python-can {version('python-can')} BusABC.recv, {n_rx:g} frames x {recv:.2f} us",
              n_rx * recv),
             ("two cross-process hand-overs (blocking ping-pong, SOCK_SEQPACKET, one CPU)", rt)]
    floor = sum(us for _name, us in parts)
    print(f"floor of one {CONTROL_PERIOD * 1e3:g} ms control period of the demo "
          "(bus model, nodes, transport and glue at zero cost):")
    for name, us in parts:
        print(f"  {name:<76s} {us:7.1f} us")
    print(f"  {'sum':<76s} {floor:7.1f} us  -> at most {CONTROL_PERIOD * 1e6 / floor:.1f}x "
          "real time")
    print(f"  (the two hand-overs where the OS puts the processes, unpinned: {rt_free:.1f} us)")
    for goal in (20, 100):
        budget = CONTROL_PERIOD * 1e6 / goal
        print(f"goal {goal}x: {budget:.0f} us per period; the floor takes {floor / budget:.0%} "
              f"of it, {budget - floor:+.0f} us left for the bus model, nodes and transport")
    return 0


if __name__ == "__main__":
    sys.exit(main())
