"""A file descriptor that is readable exactly when a realtime member has something for ``recv``.

python-can's ``Notifier`` with an asyncio loop watches ``bus.fileno()`` with
``loop.add_reader`` and calls ``bus.recv(0)`` each time it is readable. A realtime member of the
emulated bus receives its frames from the server ahead of their end of frame and releases each
at its end-of-frame time, so the socket alone is the wrong signal (readable too early, then
silent when the frame falls due). :class:`ReadyFd` is an epoll set holding the member's socket
and a ``timerfd`` (Linux ``timerfd_create``, through ctypes: Python 3.11 has no binding) armed at
the due time of the first queued frame; the epoll descriptor is readable when either is, i.e.
when there is a datagram to read or a queued frame is due.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import select
import time

CLOCK_MONOTONIC = 1
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = os.O_CLOEXEC
TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_libc = None


def _lib():
    global _libc
    if _libc is None:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int,
                                         ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
        _libc = libc
    return _libc


class ReadyFd:
    """epoll(socket, timerfd). ``arm(due_ns)`` sets the timer to the monotonic time ``due_ns``
    (a time already past fires at once; None disarms); ``fileno()`` is the epoll descriptor."""

    def __init__(self, sock_fd: int):
        lib = _lib()
        fd = lib.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            e = ctypes.get_errno()
            raise OSError(e, f"timerfd_create: {os.strerror(e)}")
        self.timer_fd = fd
        self._ep = select.epoll()
        self._ep.register(sock_fd, select.EPOLLIN)
        self._ep.register(fd, select.EPOLLIN)
        self.armed_ns: int | None = None
        self._spec = _Itimerspec()

    def fileno(self) -> int:
        return self._ep.fileno()

    def arm(self, due_ns: int | None) -> None:
        """Readable from monotonic time ``due_ns`` on (None: only when the socket is)."""
        if self.timer_fd < 0:
            return                  # closed (the bus was shut down)
        try:                        # consume an expiry already signalled
            os.read(self.timer_fd, 8)
        except BlockingIOError:
            pass
        if due_ns == self.armed_ns and due_ns is not None and due_ns > time.monotonic_ns():
            return                  # already set for that time
        spec = self._spec
        spec.it_interval.tv_sec = spec.it_interval.tv_nsec = 0
        if due_ns is None:
            spec.it_value.tv_sec = spec.it_value.tv_nsec = 0      # disarm
        else:
            due_ns = max(1, due_ns)                              # 0 would disarm
            spec.it_value.tv_sec, spec.it_value.tv_nsec = divmod(due_ns, 1_000_000_000)
        if _lib().timerfd_settime(self.timer_fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None):
            e = ctypes.get_errno()
            raise OSError(e, f"timerfd_settime: {os.strerror(e)}")
        self.armed_ns = due_ns

    def close(self) -> None:
        if self.timer_fd >= 0:
            self._ep.close()
            os.close(self.timer_fd)
            self.timer_fd = -1
