"""The bus server: one process per channel that members join over a Unix socket.

The medium itself (arbitration, exact frame timing, faults, error states, the lockstep event
queue, statistics) is :class:`can_emulator.bus_model.BusModel`; this module is its socket
transport: the listener, one ``SOCK_SEQPACKET`` connection per member (:mod:`bus_protocol`),
the JOIN/CTRL handshakes, the lockstep lookahead datagrams, and ``m03 can-bus``. A process that
hosts in-process members too (the co-simulation master) runs the same server and adds them with
:meth:`BusModel.add_local_member`; only its socket members cost a process hop per message.

Lockstep batching: a member asleep in ``clock.sleep`` (a wait that no frame ends) cannot look at
its frames before it wakes, so they are held and handed over together with the WAKE, in one
datagram (protocol version 2; a version-1 client gets them one datagram each, as they happen).
The other way (version 3), a member that asked for ``batch_sends`` hands over the frames it sent
while it ran together with its next WAIT (``WAIT_SENDS``): one datagram per control period
instead of one per frame, queued as the separate SENDs would have been (time stood still).

The server never blocks on a member: a member that does not read loses frames (counted per member
as ``rx_overflow``), as a SocketCAN socket with a full receive buffer does.
"""
from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import select
import signal
import socket
import struct
import sys
import time
from collections import deque
from pathlib import Path

import cython

from . import bus_protocol as bp
from . import keep_awake
from .bus_model import (  # noqa: F401  (BusConfig and the constants are re-exported)
    DEFAULT_BITRATE, DEFAULT_TX_QUEUE_LEN, MAX_RESTART_MS, MAX_TX_QUEUE_LEN, RX_BACKLOG_LIMIT,
    BusConfig, BusModel, Member,
)
from .can_frame import CAN_MTU

log = logging.getLogger("can_emulator.bus")

_TIME_AT = struct.Struct("=q").unpack_from   # the header's time_ns field, at offset 8
_HEADER_PACK = bp.HEADER.pack                 # (bound once: a frame handed out packs one of them)
_SPEC_ENTRY_PACK = bp.SPEC_ENTRY.pack
_SPEC_SIZE = bp.SPEC_ENTRY.size              # (compiled, these two are C integers: bus_server.pxd,
_BACKLOG_LIMIT = RX_BACKLOG_LIMIT             # so that a frame handed out does C arithmetic)
SUPPORTED_VERSIONS = (1, 2, 3)   # 2: frames held during a lockstep sleep come with the WAKE;
                                 # 3: a WAIT may carry the frames sent before it (WAIT_SENDS)


class SocketMember(Member):
    """A member joined over the server's socket (a python-can bus object, a node, a tool)."""

    def __init__(self, mid: int, sock: socket.socket):
        super().__init__(mid)
        self.sock = sock
        self.fd = sock.fileno()
        self.version = 1
        self.backlog: deque[bytes] = deque()
        self.backlog_frames = 0
        self.deferred: list[bytes] | None = None  # lockstep: its waking FRAME and what follows
        self.held = bytearray()       # lockstep, asleep: SPEC_ENTRY records for its WAKE
        self.reset_seen = False       # its connection reported ECONNRESET (reading on to EOF)
        self.member_rx_overflow = 0   # drops the member reported (REPORT) so far
        self.send_failed = False      # a send to it failed: the peer is gone; its datagrams
                                      # still unread are read to the end of stream, then removed


class BusServer(BusModel):
    """The bus of one channel with its socket. ``serve_forever()`` runs it; ``stop()`` ends it
    from any thread."""

    def __init__(self, config: BusConfig):
        super().__init__(config)
        self.path = bp.socket_path(config.channel, config.socket_dir)
        self.members: dict[int, SocketMember] = {}   # by fd
        self._running = False
        self._wakeup_r, self._wakeup_w = os.pipe()
        self._last_member_wall = time.monotonic()
        self._poll_until = 0   # realtime: busy-poll until then (ns, see BusConfig.busy_poll_us)
        self._rbuf = bytearray(65536)                     # every datagram is read into this
        self._reads_per_round = 256 if self.lockstep else 1
        self._keepers: list = []   # keep_awake processes
        self.listener = self._listen()

    # -- socket set-up ----------------------------------------------------------------------------
    def _listen(self) -> socket.socket:
        path = str(self.path)
        if self.path.exists():
            if bp.server_listens(path):
                raise RuntimeError(f"a bus server already runs on channel {self.config.channel!r} "
                                   f"({path})")
            self.path.unlink()  # stale socket of a server that is gone
        # Bound and listening under a temporary name first, then published under the real one:
        # a member connecting between bind() and listen() would be refused. link() (not
        # rename) so that a server that raced us to the name is never clobbered.
        tmp = str(self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp"))
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            old_umask = os.umask(0o177)
            try:
                sock.bind(tmp)
            finally:
                os.umask(old_umask)
            os.chmod(tmp, 0o600)
            sock.listen(64)
            sock.setblocking(False)
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise RuntimeError(f"a bus server already runs on channel "
                                   f"{self.config.channel!r} ({path})") from None
        except BaseException:
            sock.close()
            raise
        finally:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        return sock

    # -- main loop ----------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        self.begin()
        try:
            while self._running:
                self.serve_once()
                if self._idle_expired():
                    log.info("bus %s: no members for %.1f s, exiting", self.config.channel,
                             self.config.idle_exit)
                    break
        finally:
            self._close()

    def begin(self) -> None:
        """Process set-up before the first :meth:`serve_once` (pinning, priorities, keep-awake)."""
        if self.config.keep_awake:
            self._keepers = keep_awake.start(self.config.keep_awake_cpus())
        if self.config.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.config.cpu})
            except (OSError, AttributeError) as exc:
                log.warning("cannot pin bus server to CPU %s: %s", self.config.cpu, exc)
        self._running = True
        if not self.lockstep:
            # what exists now (modules, config) is never garbage: keep it out of the cyclic
            # collector's full passes, which otherwise stall the loop for milliseconds
            gc.freeze()
            bp.reduce_timer_slack()
            problem = bp.set_realtime_priority(self.config.rt_priority)
            if problem:
                log.warning("bus %s: %s", self.config.channel, problem)

    def restart_clock(self) -> None:
        """Realtime: bus time 0 is now (a co-simulation whose plant starts when its driver
        joins: called from a join hook, so the WELCOME carries the new epoch). Only on a bus on
        which nothing has happened yet: no event scheduled, no frame sent."""
        if self.lockstep or self.events or self.ending is not None or self.stats.frames or self.busy_until:
            raise RuntimeError("restart_clock: only on a realtime bus on which nothing happened")
        self.epoch_ns = time.monotonic_ns()
        self._poll_until = 0

    def serve_once(self, max_block: float | None = None) -> None:
        """One round: wait for sockets (at most until the next bus event, and at most
        ``max_block`` s), read them, run what is due."""
        timeout = self._timeout(self.config.spin_us * 1000)
        if max_block is not None and (timeout is None or timeout > max_block):
            timeout = max_block
        self._poll_sockets(timeout)
        if timeout == 0.0 and not self.lockstep:
            os.sched_yield()  # busy-polling: let members of equal SCHED_FIFO priority run
        self._run_due()

    def close(self) -> None:
        """Remove every member, the socket and the keep-awake spinners; write --stats-json."""
        self._close()

    def stop(self) -> None:
        self._running = False
        try:
            os.write(self._wakeup_w, b"x")
        except OSError:
            pass

    def _idle_expired(self) -> bool:
        if self.config.idle_exit is None or self.members:
            return False
        return time.monotonic() - self._last_member_wall > self.config.idle_exit

    def _timeout(self, spin_ns: int) -> float | None:
        """Seconds select() may block before the next thing the server must do."""
        if self.lockstep:
            if self._woken_pass or self._due_now() or (self._may_advance()
                                                        and self._next_event() is not None):
                return 0.0
            return self._idle_timeout()
        now = self.now()
        if now < self._poll_until:
            return 0.0  # busy-poll window: a frame sent now is seen without a wake-up delay
        t = self._next_event()
        if t is None:
            return self._idle_timeout()
        left = t - self.decide_ahead_ns - now - spin_ns
        return max(0.0, left * 1e-9)

    def _idle_timeout(self) -> float | None:
        if self.config.idle_exit is None:
            return None
        return max(0.05, min(1.0, self.config.idle_exit / 4))

    def _poll_sockets(self, timeout: float | None) -> None:
        fds = [self.listener.fileno(), self._wakeup_r, *self.members]
        wfds = [fd for fd, m in self.members.items() if m.backlog]
        try:
            readable, writable, _ = select.select(fds, wfds, [], timeout)
        except InterruptedError:
            return
        for fd in writable:
            m = self.members.get(fd)
            if m is not None:
                self._flush_backlog(m)
        for fd in readable:
            if fd == self.listener.fileno():
                self._accept()
            elif fd == self._wakeup_r:
                os.read(self._wakeup_r, 64)
            else:
                m = self.members.get(fd)
                if m is not None:
                    self._read_member(m)
        if readable and self.config.busy_poll_us and not self.lockstep:
            self._poll_until = self.now() + self.config.busy_poll_us * 1000

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            conn.setblocking(False)
            for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
                try:
                    conn.setsockopt(socket.SOL_SOCKET, opt, 4 << 20)
                except OSError:
                    pass
            m = SocketMember(self.next_member_id, conn)
            self.next_member_id += 1
            self.members[m.fd] = m

    def _read_member(self, m: Member) -> None:
        buf = self._rbuf
        view = memoryview(buf)
        recv_into = m.sock.recv_into
        members = self.members
        send_size = bp.HEADER_SIZE + CAN_MTU
        # bounded, so one flooding member cannot starve the loop; in realtime one datagram per
        # round: a frame sent onto an idle bus is decided before the sender's next frames (which
        # queue behind it and cannot compete) are read, not after them
        for _ in range(self._reads_per_round):
            try:
                n = recv_into(buf, len(buf), socket.MSG_TRUNC)   # n: the datagram's real size
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionResetError:
                # Linux says this first when the peer died with data unread, then hands over
                # the datagrams it had sent, then end of stream: keep reading to the end
                if m.reset_seen:
                    n = 0
                else:
                    m.reset_seen = True
                    continue
            except OSError:
                n = 0
            if not n:
                if not self._hung_up(m):
                    self._reject(m, "malformed", "empty datagram (a datagram needs the 16-byte "
                                                 "header)")
                    continue
                self._remove(m, "closed the connection")
                return
            if n > len(buf):
                self._reject(m, "malformed", f"datagram of {n} bytes exceeds the {len(buf)}-byte "
                                             f"limit (not read)")
                continue
            if n == send_size and buf[0] == bp.SEND and m.joined and not m.control_only:
                # the hot path: one frame (same checks as _handle, without its general dispatch)
                if m.spec:
                    m.spec = []
                self._on_send(m, bytes(view[bp.HEADER_SIZE:n]), _TIME_AT(buf, 8)[0])
                if m.fd not in members:  # its rejection could not be delivered: gone
                    return
                continue
            self._handle(m, bytes(view[:n]))
            if m.fd not in members:
                return

    @staticmethod
    def _hung_up(m: SocketMember) -> bool:
        """After a 0-byte read: end of stream (the peer closed) rather than an empty datagram."""
        if m.reset_seen:
            return True
        p = select.poll()
        p.register(m.fd, select.POLLIN | select.POLLHUP | select.POLLRDHUP)
        return any(ev & (select.POLLHUP | select.POLLRDHUP) for _fd, ev in p.poll(0))

    # -- messages from members ----------------------------------------------------------------------
    def _handle(self, m: Member, data: bytes) -> None:
        if len(data) < bp.HEADER_SIZE:
            self._reject(m, "malformed", f"datagram of {len(data)} bytes is shorter than the "
                                         f"{bp.HEADER_SIZE}-byte header")
            return
        kind, flags, _res, aux, t_ns = bp.HEADER.unpack_from(data)
        payload = data[bp.HEADER_SIZE:]
        if not m.joined:
            if kind != bp.HELLO:
                self._reject(m, "malformed", f"message type {kind} before HELLO")
                return
            self._hello(m, payload)
            return
        if kind == bp.COMMIT:
            self._commit(m, aux)
            return
        if m.spec:
            m.spec = []  # it did something else than consume: the speculation is void
        if m.control_only and kind != bp.CTRL:
            self._reject(m, "malformed", f"message type {kind} on a control-only connection")
        elif kind == bp.SEND:
            self._on_send(m, payload, t_ns)
        elif kind == bp.WAIT:
            if flags & bp.WAIT_SENDS:
                if len(payload) % CAN_MTU:
                    self._reject(m, "malformed", f"WAIT with {len(payload)} bytes of frames (a "
                                                 f"multiple of {CAN_MTU} expected)")
                    return
                for i in range(0, len(payload), CAN_MTU):   # as one SEND each, in order
                    self._on_send(m, payload[i:i + CAN_MTU], 0)
                    if m.fd not in self.members:
                        return           # its rejection could not be delivered: gone
            self._on_wait(m, flags, aux, t_ns)
        elif kind == bp.CTRL:
            self._on_ctrl(m, aux, payload)
        elif kind == bp.BYE:
            m.leaving = True
        elif kind == bp.REPORT:
            # the member's own receive-queue drops: counted in the server's statistics too
            if aux > m.member_rx_overflow:
                self.stats.dropped["rx_overflow"] += aux - m.member_rx_overflow
                m.rx_overflow += aux - m.member_rx_overflow
                m.member_rx_overflow = aux
        else:
            self._reject(m, "malformed", f"unknown message type {kind}")

    def _hello(self, m: Member, payload: bytes) -> None:
        try:
            hello = json.loads(payload)
            if not isinstance(hello, dict):
                raise ValueError("HELLO payload is not a JSON object")
            m.name = str(hello.get("name") or m.name)
            m.pid = int(hello.get("pid") or 0)
            m.recv_own = bool(hello.get("receive_own_messages", False))
            m.acceptance.set([tuple(p) for p in hello.get("filters", [[0, 0]])],
                             int(hello.get("err_mask", 0x1FFFFFFF)))
            qlen = hello.get("tx_queue_len")     # absent or null: the server's default
            qlen = self.config.tx_queue_len if qlen is None else int(qlen)
            if not 1 <= qlen <= MAX_TX_QUEUE_LEN:
                raise ValueError(f"tx_queue_len {qlen}: 1..{MAX_TX_QUEUE_LEN}")
            m.tx_queue_len = qlen
            restart_ms = float(hello.get("restart_ms") or 0.0)
            if not 0.0 <= restart_ms <= MAX_RESTART_MS:
                raise ValueError(f"restart_ms {restart_ms!r}: 0 (no automatic restart) .. "
                                 f"{MAX_RESTART_MS} ms")
            m.restart_ms = restart_ms
            if hello.get("version") not in SUPPORTED_VERSIONS:
                raise ValueError(f"protocol version {hello.get('version')!r}, server speaks "
                                 f"{', '.join(map(str, SUPPORTED_VERSIONS))}")
            m.version = int(hello["version"])
        except (ValueError, TypeError) as exc:
            self._reject(m, "malformed", f"bad HELLO: {exc}")
            self._remove(m, "bad HELLO")
            return
        m.joined = True
        if hello.get("control_only"):
            # statistics / faults / shutdown only: not a member of the bus, never waited for
            self._send_ctrl(m, bp.WELCOME, {"member_id": None, "config": self.config.public(),
                                            "epoch_ns": self.epoch_ns, "now_ns": self.now(),
                                            "tx_queue_len": 0, "state": "active"})
            m.control_only = True
            return
        self._join(m)
        self.joined_ever += 1
        forced_off = self._forced_off(m)
        self._send_ctrl(m, bp.WELCOME, {"member_id": m.id, "config": self.config.public(),
                                        "epoch_ns": self.epoch_ns, "now_ns": self.now(),
                                        "tx_queue_len": m.tx_queue_len, "state": m.state})
        if forced_off:
            self._go_bus_off(m)
        log.info("bus %s: %s (pid %s) joined as member %d", self.config.channel, m.name, m.pid, m.id)

    def _on_ctrl(self, m: Member, req_id: int, payload: bytes) -> None:
        try:
            req = json.loads(payload)
            op = req["op"]
            result = self._control(m, op, req)
            answer = {"ok": True, "result": result}
        except Exception as exc:  # a bad request must not take the bus down
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        body = json.dumps(answer, separators=(",", ":")).encode()
        # a reply of any size: in pieces of at most REPLY_CHUNK bytes, all but the last flagged
        # REPLY_MORE (a member reads at most MAX_DATAGRAM per datagram)
        now = self.now()
        for i in range(0, max(len(body), 1), bp.REPLY_CHUNK):
            piece = body[i:i + bp.REPLY_CHUNK]
            more = bp.REPLY_MORE if i + bp.REPLY_CHUNK < len(body) else 0
            self._send(m, bp.pack(bp.REPLY, piece, flags=more, aux=req_id, time_ns=now),
                       control=True)

    # -- the model's transport hooks ------------------------------------------------------------------
    @cython.locals(m=SocketMember)
    def _hand_frame(self, member, packed, t, flags):   # (C types in bus_server.pxd)
        m = cython.cast(SocketMember, member)            # (the model calls it for these only)
        if m.backlog_frames + len(m.held) // _SPEC_SIZE >= _BACKLOG_LIMIT:
            m.rx_overflow += 1
            self.stats.dropped["rx_overflow"] += 1
            return
        m.frames_sent += 1
        m.rx_frames += 1
        self.stats.deliveries += 1
        waiting = m.waiting
        if waiting is not None and self.lockstep:
            if waiting[1]:
                m.waiting = None
                if m.deferred is None:
                    # held until the end of this pass, when its lookahead is known (_maybe_speculate)
                    m.deferred = [_HEADER_PACK(bp.FRAME, flags | bp.FRAME_WOKE, 0,
                                               m.tx_done & 0xFFFFFFFF, t) + packed]
                    self._woken_pass.append(m)
                    return
            elif m.version >= 2 and m.deferred is None:
                # asleep: nothing can look at it before the WAKE, which carries it
                self._hold(m, t, flags, packed)
                return
        self._send(m, _HEADER_PACK(bp.FRAME, flags, 0, m.tx_done & 0xFFFFFFFF, t) + packed)

    def _notify(self, m: Member, obj: dict) -> None:
        if m.local:
            super()._notify(m, obj)
        else:
            self._send(m, bp.pack_json(bp.NOTICE, obj, time_ns=self.now()), control=True)

    @cython.locals(n=cython.Py_ssize_t, size=cython.Py_ssize_t, at=cython.p_char)
    def _hold(self, m: SocketMember, t: int, flags: int, packed: bytes) -> None:
        """A frame for a sleeping member's WAKE: its SPEC_ENTRY record appended to ``held``
        (compiled: written in place, a resize and three copies; a C method)."""
        n, size = len(m.held), _SPEC_SIZE
        if cython.compiled and len(packed) == 16:
            PyByteArray_Resize(m.held, n + size)  # noqa: F821 (bus_server.pxd)
            at = PyByteArray_AS_STRING(m.held) + n  # noqa: F821
            memcpy(at, cython.address(t), 8)  # noqa: F821
            at[8] = flags
            memset(at + 9, 0, 7)  # noqa: F821
            memcpy(at + 16, PyBytes_AS_STRING(packed), 16)  # noqa: F821
        else:
            m.held += _SPEC_ENTRY_PACK(t, flags, packed)

    def _wake(self, m: SocketMember, now: int) -> None:
        held, m.held = m.held, bytearray()
        self._send(m, bp.pack(bp.WAKE, held, aux=m.tx_done, time_ns=now), control=True)

    def _release(self, m: SocketMember, lookahead: bytes) -> None:
        """Send a member its held waking FRAME, with ``lookahead`` entries appended, and what
        was queued behind it."""
        held, m.deferred = m.deferred or [], None
        if not held:
            return
        self._send(m, held[0] + lookahead, control=True)
        for data in held[1:]:
            self._send(m, data, control=data[0] != bp.FRAME)

    def _disconnect(self, m: Member) -> None:
        m.connected = False
        if m.local:
            return
        if self.members.get(m.fd) is m:
            del self.members[m.fd]
            try:
                m.sock.close()
            except OSError:
                pass
            if not self.members:
                self._last_member_wall = time.monotonic()

    def _stats_path(self, path) -> Path:
        """Over the control channel the server writes only into its own socket folder (a member
        must not make it write anywhere it can)."""
        folder = self.path.parent.resolve()
        target = Path(path)
        target = (folder / target).resolve() if not target.is_absolute() else target.resolve()
        if target.parent != folder:
            raise ValueError(f"write_stats: {path} is outside the bus's folder {folder}; use "
                             f"bus_stats() and write the file yourself")
        return target

    def _send_ctrl(self, m: Member, kind: int, obj: dict) -> None:
        self._send(m, bp.pack_json(kind, obj, time_ns=self.now()), control=True)

    def _send(self, m: Member, data: bytes, control: bool = False) -> None:
        if not m.connected or m.send_failed or self.members.get(m.fd) is not m:
            return
        if m.deferred is not None:
            m.deferred.append(data)  # keeps the order behind its held waking FRAME
            return
        if m.backlog:
            m.backlog.append(data)
            if not control:
                m.backlog_frames += 1
            return
        try:
            m.sock.send(data)
        except (BlockingIOError, InterruptedError):
            m.backlog.append(data)
            if not control:
                m.backlog_frames += 1
        except OSError:
            self._send_failed(m)

    def _send_failed(self, m: Member) -> None:
        """The peer is gone (EPIPE/ECONNRESET on a send). Not removed yet: the datagrams it sent
        before it died (frames, a BYE) are still to be read; the read loop reaches its end of
        stream and removes it then, so each of its frames is sent or counted member_gone."""
        m.send_failed = True
        m.backlog.clear()
        m.backlog_frames = 0

    def _flush_backlog(self, m: Member) -> None:
        while m.backlog:
            data = m.backlog[0]
            try:
                m.sock.send(data)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._send_failed(m)
                return
            m.backlog.popleft()
            if data[0] == bp.FRAME:
                m.backlog_frames -= 1

    def _close(self) -> None:
        keep_awake.stop(self._keepers)
        self._keepers = []
        if self.config.stats_json:
            try:
                self.write_stats(self.config.stats_json)
            except OSError as exc:
                log.error("cannot write bus statistics to %s: %s", self.config.stats_json, exc)
        for m in list(self.members.values()):
            self._remove(m, "server stopped")
        try:
            self.listener.close()
        finally:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        for fd in (self._wakeup_r, self._wakeup_w):
            try:
                os.close(fd)
            except OSError:
                pass


# -- command line -----------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="m03 can-bus", description="Run the virtual CAN bus server of "
                                "one channel (members join with can.Bus(interface='can_emulator', "
                                "channel=NAME)).")
    p.add_argument("--channel", required=True, help="channel name (socket <dir>/<channel>.sock)")
    p.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE, help="bit/s (default 1000000)")
    p.add_argument("--clock", choices=bp.CLOCKS, default="realtime")
    p.add_argument("--tx-queue-len", type=int, default=DEFAULT_TX_QUEUE_LEN,
                   help="default transmit queue length per member (frames)")
    p.add_argument("--start-members", type=int, default=0,
                   help="lockstep: hold virtual time at 0 until this many members have joined")
    p.add_argument("--seed", type=int, default=0, help="seed of the fault random generator")
    p.add_argument("--faults", default=None,
                   help="faults as JSON text or @file.json, e.g. '{\"loss\": 0.01}'")
    p.add_argument("--stats-json", default=None, help="write statistics here on exit")
    p.add_argument("--idle-exit", type=float, default=None,
                   help="exit after this many seconds without members (default: run until killed)")
    p.add_argument("--cpu", type=int, default=None, help="pin the server to this CPU")
    p.add_argument("--tx-latency", type=float, default=0.0,
                   help="seconds from send() until a frame competes for the bus (adapter path)")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="realtime: SCHED_FIFO priority of the server (needs root/CAP_SYS_NICE)")
    p.add_argument("--spin-us", type=int, default=200,
                   help="realtime: busy-poll this long before each bus event (µs)")
    p.add_argument("--busy-poll-us", type=int, default=0,
                   help="realtime: after each datagram keep polling this long without sleeping "
                        "(µs; no wake-up delay for frames sent meanwhile; burns a CPU)")
    p.add_argument("--keep-awake", nargs="?", const="server", default=None, metavar="CPUS",
                   help="keep CPUs from halting while the server runs (a SCHED_IDLE spinner "
                        "per CPU: faster wake-ups on a VM; burns idle CPU time): without a "
                        "value the server's --cpu (every CPU if unpinned), 'all', or e.g. 0,1")
    p.add_argument("--socket-dir", default=None, help="directory of the sockets (default: see docs)")
    p.add_argument("--lookahead", type=int, default=2048,
                   help="lockstep: max speculative frames per round trip (0 = off; same results)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _keep_awake_arg(text: str | None):
    if text is None:
        return False
    if text == "server":
        return True
    if text == "all":
        return tuple(sorted(os.sched_getaffinity(0)))
    try:
        return tuple(int(c) for c in text.split(","))
    except ValueError:
        raise ValueError(f"--keep-awake {text!r}: no value, 'all' or CPU numbers like 0,1") from None


def _load_faults(text: str | None) -> dict:
    if not text:
        return {}
    if text.startswith("@"):
        text = Path(text[1:]).read_text()
    obj = json.loads(text)
    if not isinstance(obj, dict):
        raise ValueError("--faults must be a JSON object")
    return obj


def main(argv: list[str] | None = None) -> int:
    """``m03 can-bus``: run one channel's bus server until SIGINT/SIGTERM (or --idle-exit)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(message)s")
    try:
        config = BusConfig(channel=args.channel, bitrate=args.bitrate, clock=args.clock,
                           tx_queue_len=args.tx_queue_len, start_members=args.start_members,
                           seed=args.seed, faults=_load_faults(args.faults),
                           idle_exit=args.idle_exit, stats_json=args.stats_json,
                           spin_us=args.spin_us, cpu=args.cpu, socket_dir=args.socket_dir,
                           lookahead=args.lookahead, rt_priority=args.rt_priority,
                           tx_latency=args.tx_latency, busy_poll_us=args.busy_poll_us,
                           keep_awake=_keep_awake_arg(args.keep_awake))
        server = BusServer(config)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"m03 can-bus: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    print(f"m03 can-bus: channel {config.channel} on {server.path} ({config.clock}, "
          f"{config.bitrate} bit/s)", file=sys.stderr, flush=True)
    server.serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
