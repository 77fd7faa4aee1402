"""``fileno()`` of the emulator's python-can bus: python-can's asyncio ``Notifier`` without a
thread on the realtime clock; in lockstep the documented fallback to its reader thread.

Shown with python-can's own classes (``can.Notifier(bus, [listener], loop=loop)``,
``can.AsyncBufferedReader``): the Notifier holds a file descriptor, not a Thread, and receives
every frame another member sent, each no earlier than its end of frame (the bus's timestamp),
in order."""
from __future__ import annotations

import asyncio
import select
import threading

import can
import pytest
from can_bus_helpers import bus_server, join

from can_emulator.interface import EmulatorBus


def _frames(n):
    return [can.Message(arbitration_id=0x10 + i % 6, is_extended_id=False,
                        data=bytes([i & 0xFF] * 8)) for i in range(n)]


def test_realtime_asyncio_notifier_needs_no_thread():
    sent = _frames(40)
    with bus_server(clock="realtime") as srv:
        rx_bus, tx_bus = join(srv, name="asyncio"), join(srv, name="sender")
        try:
            threads_before = set(threading.enumerate())

            async def main():
                loop = asyncio.get_running_loop()
                reader = can.AsyncBufferedReader()
                notifier = can.Notifier(rx_bus, [reader], loop=loop)
                try:
                    # the Notifier watches a descriptor, it started no reader thread
                    assert notifier._readers == [rx_bus.fileno()]
                    assert all(isinstance(r, int) for r in notifier._readers)
                    assert set(threading.enumerate()) == threads_before
                    for i, m in enumerate(sent):   # from this loop, in bursts
                        tx_bus.send(m)
                        if i % 8 == 7:
                            await asyncio.sleep(0.002)
                    got = []
                    for _ in sent:
                        m = await asyncio.wait_for(reader.get_message(), timeout=5.0)
                        got.append((m, rx_bus.clock.now()))
                    return got
                finally:
                    notifier.stop()

            got = asyncio.run(main())
        finally:
            rx_bus.shutdown()
            tx_bus.shutdown()
    assert [bytes(m.data) for m, _ in got] == [bytes(m.data) for m in sent]
    assert [m.arbitration_id for m, _ in got] == [m.arbitration_id for m in sent]
    ts = [m.timestamp for m, _ in got]
    assert ts == sorted(ts)
    for m, seen in got:
        assert seen >= m.timestamp       # never handed out before its end of frame


def test_realtime_fileno_readable_only_when_a_frame_is_due():
    """select() on fileno(): not readable with nothing queued; readable once a frame sent by
    another member has reached its end of frame; recv(0) then returns it, and the descriptor
    is quiet again."""
    with bus_server(clock="realtime") as srv:
        rx_bus, tx_bus = join(srv), join(srv)
        try:
            fd = rx_bus.fileno()
            assert rx_bus.fileno() == fd                     # one descriptor per bus
            assert rx_bus.recv(0) is None
            assert select.select([fd], [], [], 0.05)[0] == []
            tx_bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\1\2"))
            r, _, _ = select.select([fd], [], [], 5.0)
            assert r == [fd]
            m = None
            for _ in range(1000):        # readable: a datagram to read, or a frame due
                m = rx_bus.recv(0)
                if m is not None:
                    break
                assert select.select([fd], [], [], 5.0)[0] == [fd]   # it fires again when due
            assert m is not None and m.arbitration_id == 0x123 and bytes(m.data) == b"\1\2"
            assert rx_bus.clock.now() >= m.timestamp
            assert select.select([fd], [], [], 0.05)[0] == []
        finally:
            rx_bus.shutdown()
            tx_bus.shutdown()


def test_lockstep_fileno_is_refused_and_the_notifier_uses_its_thread():
    """Lockstep: a member waiting in an event loop is not waiting on the bus clock (time would
    stand still), so fileno() raises NotImplementedError naming why; python-can's Notifier then
    runs its reader thread, whose recv(timeout) is a lockstep wait, and frames still arrive."""
    with bus_server(clock="lockstep") as srv:
        rx_bus = join(srv, name="notified")
        tx_bus = join(srv, name="sender")
        try:
            with pytest.raises(NotImplementedError, match="realtime"):
                rx_bus.fileno()
            reader = can.BufferedReader()
            notifier = can.Notifier(rx_bus, [reader], timeout=0.01)
            try:
                assert isinstance(notifier._readers[0], threading.Thread)
                sent = _frames(5)
                for m in sent:
                    tx_bus.send(m)
                tx_bus.clock.sleep(0.01)             # lets bus time run (both members wait)
                got = [reader.get_message(timeout=5.0) for _ in sent]
            finally:
                tx_bus.shutdown()    # (then the reader thread's waits alone move bus time)
                notifier.stop()
        finally:
            rx_bus.shutdown()
            tx_bus.shutdown()
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]


def test_fileno_after_shutdown_is_an_error():
    with bus_server(clock="realtime") as srv:
        bus = join(srv)
        bus.fileno()
        bus.shutdown()
        with pytest.raises(can.CanOperationError, match="shut down"):
            bus.fileno()
    assert isinstance(bus, EmulatorBus)
