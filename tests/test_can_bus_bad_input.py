"""Bad input: malformed datagrams, a member that dies mid-send, a flood, out-of-range frames.

The bus and the other members keep working, every drop is counted by reason, and the offender
is told (a NOTICE naming the problem) where it can be.
"""
from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from can_bus_helpers import bus_server, join, msg, run_members, wait_until
from can_emulator import bus_protocol as bp
from can_emulator.bus_server import BusConfig, BusServer

SCRIPTS = str(Path(__file__).with_name("can_bus_scripts.py"))


class RawClient:
    """Speaks the wire protocol by hand, to send what python-can never would."""

    def __init__(self, srv):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.sock.connect(str(srv.path))
        self.sock.settimeout(5)

    def hello(self, **kw):
        h = {"version": bp.PROTOCOL_VERSION, "name": "raw", "pid": 0, **kw}
        self.sock.send(bp.pack_json(bp.HELLO, h))
        return self.expect(bp.WELCOME)

    def expect(self, kind):
        while True:
            data = self.sock.recv(65536)
            assert data, "server closed the connection"
            if data[0] == kind:
                return json.loads(data[bp.HEADER_SIZE:]) if len(data) > bp.HEADER_SIZE else data

    def send_frame(self, can_id: int, length: int, data: bytes = bytes(8)):
        frame = struct.pack("=IBBBB8s", can_id, length, 0, 0, 0, data)
        self.sock.send(bp.pack(bp.SEND, frame))

    def close(self):
        self.sock.close()


def test_malformed_datagrams_are_counted_and_named():
    with bus_server() as srv:
        raw = RawClient(srv)
        raw.sock.send(b"\x01")                                   # shorter than a header
        assert "shorter" in raw.expect(bp.NOTICE)["error"]
        raw.sock.send(bp.pack(bp.SEND, bytes(16)))               # frame before HELLO
        assert "before HELLO" in raw.expect(bp.NOTICE)["error"]
        raw.hello()
        raw.sock.send(bp.pack(99))                               # unknown type
        assert "unknown message type" in raw.expect(bp.NOTICE)["error"]
        raw.sock.send(bp.pack(bp.SEND, bytes(15)))               # truncated can_frame
        assert "16 bytes" in raw.expect(bp.NOTICE)["error"]
        raw.send_frame(0x800, 8)                                 # 12-bit ID without EFF
        assert "out of range" in raw.expect(bp.NOTICE)["error"]
        raw.send_frame(0x123, 9)                                 # DLC 9
        assert "DLC 9" in raw.expect(bp.NOTICE)["error"]
        raw.send_frame(0x20000000 | 0x10, 8)                     # error frame
        assert "error frames" in raw.expect(bp.NOTICE)["error"]
        raw.sock.send(bp.pack(bp.CTRL, b"{not json", aux=7))   # bad control request
        reply = raw.expect(bp.REPLY)
        assert reply["ok"] is False
        raw.sock.send(bp.pack(bp.WAIT, time_ns=bp.NO_DEADLINE))  # a lockstep member must wait

        # a second raw client whose HELLO is garbage is refused and disconnected
        bad = RawClient(srv)
        bad.sock.send(bp.pack(bp.HELLO, b"\xff\xfe"))
        assert "bad HELLO" in bad.expect(bp.NOTICE)["error"]
        assert bad.sock.recv(100) == b""
        bad.close()

        # the bus still works for well-behaved members
        def tx(bus):
            bus.send(msg(0x42, b"ok"))
            bus.clock.sleep(0.001)

        def rx(bus):
            return bus.recv(0.01)

        got, _ = run_members(srv, (rx, {}), (tx, {}))
        raw.close()
        time.sleep(0.05)
        stats = srv.snapshot()
    assert got is not None and bytes(got.data) == b"ok"
    assert stats["dropped"] == {"invalid_frame": 4, "malformed": 4}


def test_hello_with_tx_queue_len_zero_is_refused_not_defaulted():
    # 0 is no queue length a member can have: refused naming it (it once became the default)
    with bus_server() as srv:
        raw = RawClient(srv)
        h = {"version": bp.PROTOCOL_VERSION, "name": "raw", "pid": 0, "tx_queue_len": 0}
        raw.sock.send(bp.pack_json(bp.HELLO, h))
        assert "tx_queue_len 0" in raw.expect(bp.NOTICE)["error"]
        raw.close()
        ok = RawClient(srv)                  # absent: the server's own default
        assert ok.hello() is not None
        ok.close()


def test_flood_from_one_member_is_bounded_and_counted():
    # A raw member ignores its queue bound and floods 1000 frames (lockstep: time stands still
    # while it floods, so exactly tx_queue_len are accepted), then waits forever. Time starts
    # once all three members are in.
    with bus_server(start_members=3) as srv:
        raw = RawClient(srv)
        raw.hello(tx_queue_len=5)
        for i in range(1000):
            raw.send_frame(0x300, 8, bytes([i & 0xFF]) * 8)
        raw.sock.send(bp.pack(bp.WAIT, time_ns=bp.NO_DEADLINE))  # sleep forever

        def victim(bus):
            bus.send(msg(0x100, b"\x01"))     # higher priority than the flood: goes first
            bus.send(msg(0x500, b"\x02"))     # lower priority: after the 5 accepted flood frames
            out = []
            while (m := bus.recv(0.01)) is not None:
                out.append(m)
            return out

        def other(bus):
            return [m.arbitration_id for m in iter(lambda: bus.recv(0.01), None)]

        time.sleep(0.2)  # let the server read the whole flood
        _, ids = run_members(srv, (victim, {}), (other, {}))
        stats = srv.snapshot()
        raw.close()
    assert ids == [0x100] + [0x300] * 5 + [0x500]
    assert stats["dropped"]["queue_full"] == 995


def test_member_that_never_reads_loses_frames_counted_and_nobody_else_does():
    # Realtime: a member that never calls recv() does not read its socket. Once the socket and
    # the server's bounded backlog for it are full, its frames are dropped and counted
    # (rx_overflow), as a full SocketCAN receive queue drops; the sender and the reading member
    # see every frame and the server never blocks on the idle one. (The kernel queue of a
    # member connection holds ~11,000 such datagrams here, the server's backlog 8,192 frames:
    # 24,000 frames, ~1.6 s of bus time, overflow them.)
    n = 24_000
    frames = [msg(0x200 + (i % 16), bytes([i & 0xFF, i >> 8 & 0xFF])) for i in range(n)]
    with bus_server(clock="realtime") as srv:
        idle = join(srv, name="idle")                       # joins, then never reads
        reader = join(srv, name="reader")
        sender = join(srv, name="sender", tx_queue_len=n)
        got = []

        def read():
            while len(got) < n and (m := reader.recv(5.0)) is not None:
                got.append((m.arbitration_id, bytes(m.data)))

        th = threading.Thread(target=read)
        th.start()
        for m in frames:
            sender.send(m)
        th.join(60)
        stats = reader.bus_stats()
        for b in (idle, reader, sender):
            b.shutdown()
    assert got == [(m.arbitration_id, bytes(m.data)) for m in frames]
    idle_stats = next(m for m in stats["members"] if m["name"] == "idle")
    dropped = stats["dropped"].get("rx_overflow", 0)
    assert dropped > 0 and set(stats["dropped"]) == {"rx_overflow"}   # only the idle one's
    assert idle_stats["rx_overflow"] == dropped
    assert idle_stats["rx_frames"] + dropped == n                    # every frame accounted for
    assert stats["frames"] == n


def _spawn_doomed(srv, *extra):
    return subprocess.Popen([sys.executable, SCRIPTS, "die", "--channel", srv.config.channel,
                             "--dir", srv.config.socket_dir, "--frames", "20", *extra])


def _exchange_one_frame_each(srv):
    """Two fresh members send one frame each and receive the other's: the bus goes on."""
    def rx(bus):
        bus.send(msg(0x10, b"\x01"))
        return bus.recv(0.01)

    def tx(bus):
        m = bus.recv(0.01)
        bus.send(msg(0x11, b"\x02"))
        bus.clock.sleep(0.001)
        return m

    return run_members(srv, (rx, {}), (tx, {}))


def test_member_dying_with_frames_queued_lockstep():
    with bus_server() as srv:
        ctl = join(srv, control_only=True)
        p = _spawn_doomed(srv)
        assert p.wait(30) == -9
        # the server sees the dead member's end of stream in its own time (possibly after
        # serving a stats request in the same select round): poll
        stats = wait_until(lambda: (s := ctl.bus_stats())["dropped"] and s,
                           what="the dead member's queue to be counted")

        a, b = _exchange_one_frame_each(srv)
        ctl.shutdown()
    # it was running (time stood still) when it died: all 20 frames were still queued
    assert stats["dropped"] == {"member_gone": 20}
    assert stats["frames"] == 0
    assert b.arbitration_id == 0x10 and a.arbitration_id == 0x11


def test_member_dying_with_batched_frames_lockstep():
    """With batch_sends=True frames sent since the last wait travel with the next wait: a member
    killed before it waits again never had them on the bus (and they are not counted: the server
    never saw them); the bus goes on for the others."""
    with bus_server() as srv:
        ctl = join(srv, control_only=True)
        p = _spawn_doomed(srv, "--batch")
        assert p.wait(30) == -9
        wait_until(lambda: len(ctl.members()) == 0, what="the dead member to be removed")
        stats = ctl.bus_stats()

        a, b = _exchange_one_frame_each(srv)
        after = ctl.bus_stats()
        ctl.shutdown()
    assert stats["frames"] == 0 and not stats["dropped"]
    assert after["frames"] == 2
    assert b.arbitration_id == 0x10 and a.arbitration_id == 0x11


def test_member_dying_mid_send_realtime():
    with bus_server(clock="realtime") as srv:
        ctl = join(srv, control_only=True)
        listener = join(srv)
        p = _spawn_doomed(srv)
        assert p.wait(30) == -9
        received = []
        while (m := listener.recv(0.2)) is not None:
            received.append(m)
        stats = ctl.bus_stats()
        listener.send(msg(0x1, b"alive"))
        after = wait_until(lambda: (n := ctl.bus_stats()["frames"]) > stats["frames"] and n,
                           what="the survivor's frame on the bus")
        assert after == stats["frames"] + 1
        listener.shutdown()
        ctl.shutdown()
    # what went out before it died was delivered; the rest is counted, none silently lost
    assert len(received) == stats["frames"]
    assert stats["frames"] + stats["dropped"].get("member_gone", 0) == 20
    assert [m.arbitration_id for m in received] == [0x400 + i for i in range(len(received))]


def test_member_gone_with_unread_data_loses_no_sent_frame_uncounted(tmp_path):
    """Linux reports ECONNRESET to the server for a dead peer that left data unread (here: its
    WELCOME) before it hands over the datagrams that peer had sent: the server keeps reading to
    the end of the stream, so every frame the member sent is on the bus or counted member_gone
    (it used to take the error for the end and lose them silently)."""
    from can_emulator import bus_protocol as bp
    from can_emulator.bus_server import BusConfig, BusServer
    srv = BusServer(BusConfig(channel="reset", clock="lockstep", socket_dir=str(tmp_path)))
    try:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        sock.connect(str(srv.path))
        sock.send(bp.pack_json(bp.HELLO, {"version": bp.PROTOCOL_VERSION, "name": "doomed",
                                          "tx_queue_len": 100}))
        for _ in range(20):
            srv.serve_once(max_block=0.05)
            if any(m.name == "doomed" for m in srv.by_id.values()):
                break
        # it never reads the WELCOME, sends 50 frames and is gone before the server reads them
        for i in range(50):
            sock.send(bp.pack(bp.SEND, struct.pack("=IB3x8s", 0x400 + i, 1, b"\x55")))
        sock.close()
        for _ in range(20):
            srv.serve_once(max_block=0.05)
        stats = srv.snapshot()
    finally:
        srv.close()
    assert not stats["members"]
    assert stats["frames"] + stats["dropped"].get("member_gone", 0) == 50


def test_empty_datagram_is_malformed_not_a_disconnect(tmp_path):
    from can_emulator import bus_protocol as bp
    from can_emulator.bus_server import BusConfig, BusServer
    srv = BusServer(BusConfig(channel="empty", clock="lockstep", socket_dir=str(tmp_path)))
    try:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        sock.connect(str(srv.path))
        sock.send(bp.pack_json(bp.HELLO, {"version": bp.PROTOCOL_VERSION, "name": "terse"}))
        sock.send(b"")
        sock.send(bp.pack(bp.SEND, struct.pack("=IB3x8s", 0x123, 1, b"\x01")))
        for _ in range(10):
            srv.serve_once(max_block=0.05)
        stats = srv.snapshot()
        notices = []
        sock.setblocking(False)
        while True:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                break
            if data[0] == bp.NOTICE:
                notices.append(json.loads(data[bp.HEADER_SIZE:]))
        sock.close()
    finally:
        srv.close()
    assert [m["name"] for m in stats["members"]] == ["terse"]     # still a member
    assert stats["dropped"] == {"malformed": 1}
    assert stats["members"][0]["queued"] == 1                     # its next frame was taken
    assert any("empty datagram" in n.get("error", "") for n in notices)


def test_receiver_gone_at_delivery_is_removed_and_the_bus_goes_on(tmp_path):
    """A member whose connection is found dead only when a frame is delivered to it (its end
    closed, the server has not read the hang-up yet) gets nothing more and is removed once the
    server has read what it sent before it went (to its end of stream); the frame still reaches
    the others and the server keeps running (it used to die of the member list changing
    mid-loop)."""
    srv = BusServer(BusConfig(channel="gone", clock="realtime", socket_dir=str(tmp_path)))
    try:
        clients = [RawClient(srv) for _ in range(3)]
        for i, c in enumerate(clients):
            c.sock.send(bp.pack_json(bp.HELLO, {"version": bp.PROTOCOL_VERSION, "name": f"m{i}",
                                                "pid": 0}))
        for _ in range(4):
            srv._poll_sockets(0.05)      # accept, then read the HELLOs
        for c in clients:
            c.expect(bp.WELCOME)
        sender, doomed, survivor = clients
        by_name = {m.name: m for m in srv.by_id.values()}
        doomed.close()
        sender.send_frame(0x123, 8)
        srv._read_member(by_name["m0"])  # only the sender's socket: the hang-up stays unread
        srv._run_due()                   # arbitrates and delivers: the doomed member's send fails
        assert by_name["m1"].send_failed
        srv._poll_sockets(0.05)          # reads its end of stream: removed
        assert [m.name for m in srv.by_id.values()] == ["m0", "m2"]
        while (got := survivor.sock.recv(65536))[0] != bp.FRAME:
            pass
        assert struct.unpack_from("=I", got, bp.HEADER_SIZE)[0] == 0x123
    finally:
        srv._close()


def test_out_of_range_from_python_can_gets_clear_error_and_bus_unaffected():
    with bus_server(clock="realtime") as srv:
        a, b = join(srv), join(srv)
        try:
            for bad in (msg(0x800), msg(0x20000000, extended=True),
                        can.Message(arbitration_id=5, is_extended_id=False, data=bytes(9),
                                    check=False)):
                try:
                    a.send(bad)
                except ValueError as exc:
                    assert "range" in str(exc) or "DLC" in str(exc)
                else:
                    raise AssertionError(f"{bad} was accepted")
            a.send(msg(0x7FF, b"\x01"))
            m = b.recv(1.0)
            assert m is not None and m.arbitration_id == 0x7FF
        finally:
            a.shutdown()
            b.shutdown()


def test_statistics_of_many_ids_are_bounded_and_readable(tmp_path, monkeypatch):
    """6,000 distinct extended IDs: the per-ID table stops at MAX_IDS (the rest is "other"),
    and bus_stats() answers however large the reply (in pieces), where it used to fail to parse
    once ~1,500 IDs had been seen."""
    from can_emulator import bus_stats
    with bus_server() as srv:
        def flood(bus):
            for i in range(6000):
                bus.send(can.Message(arbitration_id=0x100000 + i, is_extended_id=True,
                                     data=b"\x01"))
                bus.clock.sleep(0.0002)
        run_members(srv, (flood, {"tx_queue_len": 64}))
        ctl = join(srv, control_only=True)
        stats = ctl.bus_stats()
        ctl.shutdown()
    assert stats["frames"] == 6000
    assert len(stats["per_id"]) == bus_stats.MAX_IDS + 1
    assert stats["per_id"]["other"]["count"] == 6000 - bus_stats.MAX_IDS
    assert sum(v["count"] for v in stats["per_id"].values()) == 6000


def test_oversized_datagram_and_stats_outside_the_folder_are_refused(tmp_path):
    from can_emulator import bus_protocol as bp
    from can_emulator.bus_server import BusConfig, BusServer
    srv = BusServer(BusConfig(channel="big", clock="lockstep", socket_dir=str(tmp_path)))
    try:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        sock.connect(str(srv.path))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        sock.send(bp.pack(bp.HELLO, b" " * 100_000))      # 100 kB, over the 64 kB read buffer
        sock.send(bp.pack_json(bp.HELLO, {"version": bp.PROTOCOL_VERSION, "name": "x"}))
        sock.send(bp.pack_json(bp.CTRL, {"op": "write_stats", "path": "/tmp/elsewhere.json"},
                               aux=7))
        for _ in range(10):
            srv.serve_once(max_block=0.05)
        texts = []
        sock.setblocking(False)
        while True:
            try:
                data = sock.recv(1 << 18)
            except BlockingIOError:
                break
            texts.append(data[bp.HEADER_SIZE:].decode(errors="replace"))
        sock.close()
    finally:
        srv.close()
    assert any("datagram of 100016 bytes exceeds" in t for t in texts), texts
    assert any("outside the bus's folder" in t for t in texts), texts
    assert not Path("/tmp/elsewhere.json").exists()


def test_lockstep_member_that_never_waits_is_told_why_its_queue_is_full():
    """python -m can.player in lockstep failed after 10 frames with a bare ENOBUFS: the refusal
    now says that time cannot move while the member runs and which clock such a program needs."""
    with bus_server() as srv:
        other = join(srv)                         # a second member, waiting, so time could move
        bus = join(srv, name="player-like")
        with pytest.raises(can.CanOperationError) as err:
            for i in range(50):
                bus.send(msg(0x100 + i, b"\x01"))
                time.sleep(0.001)                 # the wall clock, not bus.clock
        bus.shutdown()
        other.shutdown()
    text = str(err.value)
    assert "No buffer space available" in text and err.value.error_code == 105
    assert "lockstep: virtual time stands still" in text and "realtime clock" in text


@pytest.mark.parametrize("first", ["sleep", "recv", "send"])
def test_a_member_whose_server_is_gone_gets_a_can_error_from_every_call(first):
    """The server stopped (or died) under a lockstep member: its next clock.sleep, recv or send
    raises python-can's CanOperationError naming that (a sleep or a recv whose WAIT hit the
    closed socket let a raw BrokenPipeError through, which a controller reports as an internal
    error), the calls after it too, and shutdown is quiet."""
    calls = {"sleep": lambda b: b.clock.sleep(0.01), "recv": lambda b: b.recv(0.01),
             "send": lambda b: b.send(msg(1, b"\x01"))}
    with bus_server() as srv:
        bus = join(srv)
        try:
            srv.stop()
            assert wait_until(lambda: not srv.members, 10), "the server did not close"
            for name in [first, *[n for n in calls if n != first]]:
                with pytest.raises(can.CanOperationError, match="went away|send failed"):
                    calls[name](bus)
        finally:
            bus.shutdown()
