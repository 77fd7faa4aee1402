"""Helpers for the bus tests: an in-thread bus server, members run in threads, a reference model.

The reference timing model here is deliberately separate from the server: it only adds up frame
lengths (whose values are checked against can-utils in test_can_bus_timing.py).
"""
from __future__ import annotations

import os
import shutil
import tempfile
import threading
import time
import uuid
from contextlib import contextmanager

import can

from can_emulator.bus_server import BusConfig, BusServer
from can_emulator.frame_timing import frame_bits

IFS_BITS = 3  # intermission after EOF: a timestamp is 3 bit times before the bus is free


@contextmanager
def bus_server(clock: str = "lockstep", **kw):
    """A bus server on a fresh channel and socket directory (removed afterwards), run in a thread."""
    d = tempfile.mkdtemp(prefix="m03can-")
    try:
        channel = "t" + uuid.uuid4().hex[:10]
        kw.setdefault("lookahead", int(os.environ.get("M03_BUS_LOOKAHEAD", "2048")))
        srv = BusServer(BusConfig(channel=channel, clock=clock, socket_dir=d, **kw))
        th = threading.Thread(target=srv.serve_forever, daemon=True)
        th.start()
        try:
            yield srv
        finally:
            srv.stop()
            th.join(30)
            assert not th.is_alive(), "bus server thread did not stop"
    finally:
        shutil.rmtree(d, ignore_errors=True)


def join(srv: BusServer, **kw) -> can.BusABC:
    """A python-can bus object on ``srv``'s channel (through the registered interface)."""
    return can.Bus(interface="can_emulator", channel=srv.config.channel,
                   socket_dir=srv.config.socket_dir, autostart=False, **kw)


def run_members(srv: BusServer, *members, timeout: float = 20.0) -> list:
    """Run ``(function, bus_kwargs)`` pairs, each on its own bus in its own thread.

    All buses are joined before any thread starts (in argument order, which is the join order),
    so in lockstep mode time cannot move before every member runs. Each bus is shut down when
    its function returns. Returns the functions' results; re-raises the first exception.
    """
    buses = [join(srv, **kw) for _fn, kw in members]
    results: list = [None] * len(members)
    errors: list = []

    def runner(i, fn, bus):
        try:
            results[i] = fn(bus)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
        finally:
            bus.shutdown()

    threads = [threading.Thread(target=runner, args=(i, fn, bus), daemon=True)
               for i, ((fn, _kw), bus) in enumerate(zip(members, buses))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout)
    if any(t.is_alive() for t in threads):
        raise AssertionError("a member thread did not finish (lockstep deadlock?)")
    if errors:
        raise errors[0]
    return results


def wait_until(pred, timeout: float = 60.0, what: str = "condition", every: float = 0.01):
    """Poll ``pred()`` (wall clock) until it returns something true, which is returned; a
    generous deadline, then AssertionError naming ``what`` (CI machines can be very slow)."""
    end = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(every)


def msg(can_id: int, data=b"", extended: bool = False, **kw) -> can.Message:
    return can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=extended, **kw)


def bits_of(m: can.Message) -> int:
    return frame_bits(m.arbitration_id, bytes(m.data), is_extended_id=m.is_extended_id,
                      is_remote_frame=m.is_remote_frame, dlc=m.dlc)


def ns(t: float) -> int:
    return round(t * 1e9)


def serial_eof_times_ns(frames: list[can.Message], bitrate: int = 1_000_000,
                        start_ns: int = 0) -> list[int]:
    """End-of-frame times of frames sent back to back from ``start_ns`` (the reference model)."""
    out, t = [], start_ns
    for m in frames:
        b = bits_of(m)
        out.append(t + (b - IFS_BITS) * 1_000_000_000 // bitrate)
        t += b * 1_000_000_000 // bitrate
    return out


def env_with_socket_dir(d: str) -> dict:
    env = dict(os.environ)
    env["M03_CAN_DIR"] = d
    return env
