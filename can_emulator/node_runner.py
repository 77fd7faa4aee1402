"""Run several emulated nodes (motors, sensors) on one python-can bus, in one thread.

The runner owns the receive loop: it waits on ``bus.recv`` until the earliest node deadline,
hands every frame to every node, and lets each node do what is due. Time comes from
``clock_of(bus)``: virtual time on the project's lockstep bus, wall time anywhere else, so the
same nodes serve a real SocketCAN channel (e.g. ``vcan0``) unchanged.

CLI: ``m03 motors --channel CH --ids 1,2,... [--plant tiny] [--interface can_emulator]``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from typing import Iterable

import can

from .clock import clock_of


class NodeRunner:
    """Drives ``nodes`` (objects with ``attach``, ``handle``, ``poll``, ``next_deadline``) on ``bus``.

    ``max_wait`` bounds one wait so :meth:`stop` is noticed promptly (seconds on the bus clock).
    """

    def __init__(self, bus: can.BusABC, nodes: Iterable, clock=None, max_wait: float = 0.05):
        self.bus = bus
        self.nodes = list(nodes)
        self.clock = clock if clock is not None else clock_of(bus)
        self._bus_time = clock is None and getattr(bus, "clock", None) is not None
        self.max_wait = float(max_wait)
        self.frames_received = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        for node in self.nodes:
            node.attach(bus.send)

    def step(self) -> None:
        """One wait-and-dispatch round."""
        now = self.clock.now()
        earliest = None
        for node in self.nodes:
            due = node.next_deadline()
            if due is None or due <= now:     # due, or not started (no deadline yet): poll
                node.poll(now)
                due = node.next_deadline()
            if due is not None and (earliest is None or due < earliest):
                earliest = due
        timeout = self.max_wait
        if earliest is not None:
            timeout = min(timeout, max(0.0, earliest - self.clock.now()))
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.frames_received += 1
            # on the project's bus a frame's timestamp is its end of frame in bus time: the
            # firmware acts (and times its watchdog) from then, not from when this process got
            # to it (in realtime that can be milliseconds later); elsewhere the time it is handled
            now = msg.timestamp if self._bus_time else self.clock.now()
            for node in self.nodes:
                node.handle(msg, now)

    def run(self, duration: float | None = None) -> None:
        """Serve until :meth:`stop` (or for ``duration`` s of bus-clock time)."""
        end = None if duration is None else self.clock.now() + duration
        while not self._stop.is_set() and (end is None or self.clock.now() < end):
            self.step()

    def start(self) -> "NodeRunner":
        """Serve in a daemon thread; an exception inside is kept in ``error``."""
        def target():
            try:
                self.run()
            except BaseException as exc:          # noqa: BLE001 - kept for the caller to see
                self.error = exc
        self._stop.clear()
        self._thread = threading.Thread(target=target, name="ak-node-runner", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """End the serving thread (it notices within one ``max_wait``). Raises RuntimeError if
        the thread failed (the cause chained) or did not end within ``timeout`` wall seconds
        (a runner still serving must not go unnoticed; ``stop`` may be called again)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError(f"node runner thread did not stop within {timeout} s "
                                   f"(blocked in bus.recv?)")
            self._thread = None
        if self.error is not None:
            raise RuntimeError("node runner failed") from self.error

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def _parse_ids(text: str) -> list[int]:
    try:
        ids = [int(x, 0) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ids must be a comma-separated list of integers, got {text!r}")
    if not ids or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"--ids must list distinct motor IDs, got {text!r}")
    return ids


def build_motor_nodes(ids, plant: str = "tiny", **config):
    """AkNodes for ``ids``, each with its own plant (``tiny`` only: FMU plants are bound by the
    co-simulation master). Returns [(node, plant)]."""
    from .ak_node import AkNode, AkNodeConfig
    from .tiny_plant import TinyPlant
    if plant != "tiny":
        raise ValueError(f"unknown plant {plant!r}; the CLI offers 'tiny'")
    out = []
    for i in ids:
        p = TinyPlant()
        out.append((AkNode(AkNodeConfig(motor_id=i, **config), p), p))
    return out


CABLE_RATIO = 3.0       # M03's knee and ankle pulleys: 3:1 (the paper); motor angle / 3 = joint


def build_sensor_nodes(plants_by_id: dict, sensor_map: str, period: float = 0.002) -> list:
    """Stand-in sensors for a run without the plant FMU: each joint encoder reads its motor's
    tiny plant through the 3:1 cable (``sensor_map`` like ``knee_l=2,ankle_l=3``), and the torso
    IMU reports a still, upright torso (pitch 0, ax 0, az +9.81 m/s^2 specific force)."""
    from .sensor_nodes import ImuNode, JointEncoderNode
    nodes = []
    for item in filter(None, (x.strip() for x in sensor_map.split(","))):
        joint, _, motor = item.partition("=")
        try:
            plant = plants_by_id[int(motor, 0)]
        except (ValueError, KeyError):
            raise ValueError(f"--sensor-map entry {item!r}: motor must be one of the --ids "
                             f"{sorted(plants_by_id)}") from None
        nodes.append(JointEncoderNode(joint, _joint_angle_reader(plant), period=period))
    nodes.append(ImuNode(lambda t: (0.0, 0.0, 0.0, 9.81), period=period))
    return nodes


def _joint_angle_reader(plant):
    """read_angle(t) of a joint encoder behind ``plant``'s motor: the plant is brought to t first
    (its motor node advances it only on frames and its own deadlines, up to 10 ms apart)."""
    def read_angle(t: float) -> float:
        plant.advance_to(t)
        return plant.state()[0] / CABLE_RATIO
    return read_angle


def motors_main(argv: list[str]) -> int:
    """``m03 motors``: serve emulated AK80-9 motors on a bus until Ctrl-C / SIGTERM (or --duration)."""
    ap = argparse.ArgumentParser(prog="m03 motors", description=motors_main.__doc__)
    ap.add_argument("--channel", required=True, help="bus channel, e.g. m03 or vcan0")
    ap.add_argument("--interface", default="can_emulator",
                    help="python-can interface (default can_emulator; socketcan for vcan0)")
    ap.add_argument("--ids", type=_parse_ids, required=True, help="motor IDs, e.g. 1,2,3")
    ap.add_argument("--plant", default="tiny", choices=["tiny"])
    ap.add_argument("--mode", default="mit", choices=["mit", "servo"])
    ap.add_argument("--ranges", default="AK80-9", help="MIT range set (see ak_protocol.MIT_RANGES)")
    ap.add_argument("--reply-length", type=int, default=8, choices=[6, 8])
    ap.add_argument("--reply-state", default="before", choices=["before", "after"])
    ap.add_argument("--latency", type=float, default=0.0, help="processing latency, s")
    ap.add_argument("--watchdog", type=float, default=0.025, help="CAN timeout s; 0 = off")
    ap.add_argument("--zero-pause", type=float, default=1.0)
    ap.add_argument("--temperature-encoding", default="raw", choices=["raw", "offset40"])
    ap.add_argument("--sensors", action="store_true",
                    help="also serve joint encoders (motor angle / 3) and a still torso IMU")
    ap.add_argument("--sensor-map", default="knee_l=2,ankle_l=3,knee_r=5,ankle_r=6",
                    help="which motor each joint encoder follows (default: %(default)s)")
    ap.add_argument("--clock", choices=["realtime", "lockstep"], default=None,
                    help="can_emulator only: the clock a server started by us uses")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many s")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to this CPU")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="run under SCHED_FIFO at this priority (needs root/CAP_SYS_NICE)")
    ap.add_argument("--busy-poll-us", type=int, default=0,
                    help="can_emulator realtime: each recv polls this long before it sleeps "
                         "(no wake-up delay for frames arriving meanwhile; burns CPU)")
    args = ap.parse_args(argv)
    try:
        pairs = build_motor_nodes(
            args.ids, args.plant, mode=args.mode, ranges=args.ranges,
            reply_length=args.reply_length, reply_state=args.reply_state,
            processing_latency=args.latency, watchdog_timeout=args.watchdog or None,
            zero_pause=args.zero_pause, temperature_encoding=args.temperature_encoding)
        sensors = (build_sensor_nodes({n.config.motor_id: p for n, p in pairs}, args.sensor_map)
                   if args.sensors else [])
    except ValueError as exc:
        print(f"m03 motors: {exc}", file=sys.stderr)
        return 2
    placement = {"cpu": args.cpu, "rt_priority": args.rt_priority,
                 "busy_poll_us": args.busy_poll_us or None}
    if args.interface != "can_emulator":
        # (can_emulator's bus applies these itself, after joining)
        if args.busy_poll_us:
            print("m03 motors: --busy-poll-us applies to can_emulator only; ignored",
                  file=sys.stderr)
        if args.cpu is not None:
            os.sched_setaffinity(0, {args.cpu})
        from .bus_protocol import set_realtime_priority
        problem = set_realtime_priority(args.rt_priority)
        if problem:
            print(f"m03 motors: {problem}", file=sys.stderr)
        placement = {}
    try:
        extra = ({"clock": args.clock, "name": "m03-motors", **placement}
                 if args.interface == "can_emulator" else {})
        bus = can.Bus(interface=args.interface, channel=args.channel,
                      **{k: v for k, v in extra.items() if v is not None})
    except Exception as exc:                       # noqa: BLE001 - report any backend's failure
        print(f"m03 motors: cannot open {args.interface} channel {args.channel!r}: {exc}",
              file=sys.stderr)
        return 1
    runner = NodeRunner(bus, [n for n, _ in pairs] + sensors)
    print(f"m03 motors: AK80-9 {args.mode} IDs {args.ids} on {args.interface}:{args.channel}",
          file=sys.stderr)
    previous = _interrupt_on_signals()
    try:
        runner.run(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bus.shutdown()
        stats = {n.config.motor_id: n.stats.as_dict() for n, _ in pairs}
        print(json.dumps({"frames_received": runner.frames_received, "motors": stats}), flush=True)
    return 0


def _interrupt_on_signals() -> dict:
    """Make SIGINT and SIGTERM raise KeyboardInterrupt (the counters are then printed), as the
    bus server stops on both. Explicit handlers, because a process started in the background by
    a non-interactive shell (CI jobs, ``cmd &``) inherits SIGINT *ignored*, and supervisors stop
    services with SIGTERM. Raising (not setting a flag) also ends a lockstep wait that would
    never return. Returns the previous handlers (none outside the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def interrupt(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    return {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
