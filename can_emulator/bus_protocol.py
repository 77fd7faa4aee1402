"""Wire protocol between the bus server and its members, and where the server's socket lives.

Transport: one ``AF_UNIX`` / ``SOCK_SEQPACKET`` connection per member (message boundaries kept,
a dead member is seen as end-of-stream). Every datagram starts with a 16-byte header::

    u8  type     one of the constants below
    u8  flags
    u16 reserved
    u32 aux      meaning depends on type (counts, sequence numbers)
    i64 time_ns  bus time in integer nanoseconds (NO_DEADLINE = none)

followed by the payload: a 16-byte Linux ``struct can_frame`` for SEND / FRAME, UTF-8 JSON for
HELLO / WELCOME / CTRL / REPLY / NOTICE, nothing for BYE / COMMIT; WAKE carries
the frames delivered to a sleeping lockstep member (SPEC_ENTRY records, version 2). A WAIT carries
nothing, or with WAIT_SENDS (version 3, lockstep) the ``struct can_frame`` records the member sent
since its last wait, queued in order before the wait begins: virtual time cannot move while a
member runs, so this is what one SEND per frame would have done, in one datagram per period.
Host byte order, as SocketCAN.

Lockstep lookahead (FRAME_WOKE / COMMIT): when a frame wakes exactly one member and nobody else can
act before some later instant, the server appends to that FRAME the frames the member will receive
next if it only keeps calling ``recv`` (no send, no sleep), computed without changing anything. The member
hands them out locally while its ``recv`` deadlines allow, and before its next message to the
server says how many it used (COMMIT); the server then replays exactly that much of the bus and
continues. Logs are identical with and without it (tested); it only saves round trips.

Socket path: ``<dir>/<channel>.sock`` where ``<dir>`` is ``$M03_CAN_DIR`` if set, else
``$XDG_RUNTIME_DIR/m03-can``, else ``/tmp/m03-can-<uid>``; the directory is created mode 0700, so
only the owning user can join, and one that exists but belongs to another user or is writable by
others is refused (PermissionError naming it). There is never a network port.
"""
from __future__ import annotations

import json
import os
import re
import socket
import struct
from pathlib import Path

HEADER = struct.Struct("=BBHIq")
HEADER_SIZE = HEADER.size  # 16
NO_DEADLINE = (1 << 63) - 1
MAX_TX_QUEUE_LEN = 1 << 16   # frames: the largest transmit queue a member may ask for
PROTOCOL_VERSION = 3   # 2: WAKE carries the frames held while the member slept (lockstep)
                       # 3: WAIT may carry the frames sent since the last wait (WAIT_SENDS)

# member -> server
HELLO = 1      # JSON: name, pid, recv_own, filters, err_mask, tx_queue_len, requested config
SEND = 2       # can_frame; time_ns = sender's bus time (realtime) ; aux = sender's tx sequence
WAIT = 3       # lockstep: flags WAIT_ON_FRAME, WAIT_SENDS; time_ns = deadline; aux = frames
               # received so far; payload: with WAIT_SENDS, can_frames to queue first
CTRL = 4       # JSON request {"op": ..., ...}; aux = request id
BYE = 5        # graceful leave: frames already queued still go out (as from a closed SocketCAN
               # socket); a connection that ends without BYE is a member that died: queue dropped
COMMIT = 6     # lockstep: aux = how many lookahead frames the member consumed
REPORT = 7     # aux = frames the member has dropped so far because its own receive queue was
               # full (rx_overflow), so the server's statistics count them too
# server -> member
WELCOME = 16   # JSON: member id, server config, epoch
FRAME = 17     # can_frame; time_ns = timestamp; flags FRAME_OWN; aux = member's tx frames done
WAKE = 18      # lockstep: the wait's deadline was reached; time_ns = now; aux = member's tx frames
               # done; payload (version 2): SPEC_ENTRY records of the frames delivered meanwhile
REPLY = 19     # JSON answer to CTRL; aux = request id
NOTICE = 20    # JSON: asynchronous news for this member (state change, rejected datagram)
SPEC_ENTRY = struct.Struct("=qB7x16s")   # lookahead frame: timestamp ns, FRAME flags, can_frame
RX_BACKLOG_LIMIT = 8192   # frames the server holds for a member that does not read, before drops
# bytes; members read into a buffer this big, the server never sends more: the WAKE of a member
# that slept while RX_BACKLOG_LIMIT frames were delivered to it the largest (262,160 bytes)
MAX_DATAGRAM = HEADER_SIZE + RX_BACKLOG_LIMIT * SPEC_ENTRY.size
MAX_LOOKAHEAD = (MAX_DATAGRAM - HEADER_SIZE - 16) // SPEC_ENTRY.size   # 8191 frames

REPLY_MORE = 0x01      # REPLY: more pieces of this answer follow (concatenate the payloads)
REPLY_CHUNK = 60000    # bytes of JSON per REPLY datagram
WAIT_ON_FRAME = 0x01   # a frame delivered to the member ends the wait (recv); else only the deadline
WAIT_SENDS = 0x02      # (version 3) the payload holds can_frames sent before this wait, in order
FRAME_OWN = 0x01       # this is the member's own frame echoed back (receive_own_messages)
FRAME_WOKE = 0x02      # lockstep: this frame ended the member's recv wait; SPEC_ENTRY records
                       # (its lookahead, possibly none) follow the can_frame in the datagram

CLOCKS = ("lockstep", "realtime")
_CHANNEL_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def pack(kind: int, payload: bytes = b"", *, flags: int = 0, aux: int = 0, time_ns: int = 0) -> bytes:
    return HEADER.pack(kind, flags, 0, aux & 0xFFFFFFFF, time_ns) + payload


def pack_json(kind: int, obj, *, aux: int = 0, time_ns: int = 0) -> bytes:
    return pack(kind, json.dumps(obj, separators=(",", ":")).encode(), aux=aux, time_ns=time_ns)


def check_channel(channel) -> str:
    """The channel name, validated: it becomes a file name."""
    if not isinstance(channel, str) or not _CHANNEL_RE.match(channel):
        raise ValueError(f"bad channel name {channel!r}: use 1-64 characters of A-Z a-z 0-9 _ . -")
    return channel


def socket_dir(explicit: str | os.PathLike | None = None) -> Path:
    """Directory holding the bus sockets (see module docstring), created mode 0700."""
    if explicit is not None:
        d = Path(explicit)
    elif os.environ.get("M03_CAN_DIR"):
        d = Path(os.environ["M03_CAN_DIR"])
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "m03-can"
    else:
        d = Path(f"/tmp/m03-can-{os.getuid()}")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    # a directory someone else owns or may write to could hold a planted socket (in /tmp anyone
    # can create /tmp/m03-can-<uid> first): refuse it rather than join or serve through it
    st = d.stat()
    if st.st_uid != os.getuid():
        raise PermissionError(f"bus socket directory {d} belongs to uid {st.st_uid}, not to this "
                              f"user ({os.getuid()}): remove it or set M03_CAN_DIR")
    if st.st_mode & 0o022:
        raise PermissionError(f"bus socket directory {d} is writable by other users (mode "
                              f"{st.st_mode & 0o777:o}): chmod 700 it or set M03_CAN_DIR")
    return d


def socket_path(channel: str, directory: str | os.PathLike | None = None) -> Path:
    """Path of the Unix socket of ``channel``'s bus server."""
    return socket_dir(directory) / f"{check_channel(channel)}.sock"


def server_listens(path: str | os.PathLike) -> bool:
    """Whether a bus server listens on the socket ``path`` (a connection is accepted); a
    socket file nobody listens on is a stale one of a server that is gone."""
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        probe.connect(str(path))
    except OSError:
        return False
    finally:
        probe.close()
    return True


def reduce_timer_slack() -> None:
    """Ask Linux to wake this process within 1 µs of its timeouts (default slack: 50 µs), for
    realtime delivery. Harmless where unsupported."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, ns
    except (OSError, AttributeError):
        pass


def set_realtime_priority(priority: int | None) -> str | None:
    """Run this process under SCHED_FIFO at ``priority`` (1..99; needs CAP_SYS_NICE/root).
    Returns None on success, else the reason it was not possible (the caller warns)."""
    if not priority:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as exc:
        return f"cannot set SCHED_FIFO priority {priority}: {exc}"
    return None


def whole_number(name: str, value, lo: int, hi: int, what: str) -> int | None:
    """A whole-number option (an int or its decimal string, as config files and environment
    variables give it) checked where it is given, so that the error names it; None stays None
    (the default applies)."""
    if value is None:
        return None
    try:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ValueError
        number = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} {value!r}: a whole number {lo} .. {hi} ({what})") from None
    if not lo <= number <= hi:
        raise ValueError(f"{name} {value!r}: {lo} .. {hi} ({what})")
    return number
