"""Clocks that bus members read and sleep on.

The contract between the bus and everything that runs on it (motor nodes, sensor nodes, test
drivers): a clock has ``now() -> float`` (seconds) and ``sleep(seconds) -> None``.

- On the project's emulated bus, ``bus.clock`` is the bus's own clock: virtual time in lockstep
  mode (``sleep`` returns when the bus has advanced virtual time that far; time only moves when every
  member waits), wall time in realtime mode.
- On any other python-can bus (a real SocketCAN channel, python-can's ``virtual``), there is no
  ``bus.clock``: use :func:`clock_of`, which falls back to :class:`WallClock`.
Message timestamps on the emulated bus are in the same time base as ``bus.clock.now()``.
"""
from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...
    def sleep(self, seconds: float) -> None: ...


class WallClock:
    """Monotonic wall time (``time.monotonic``) and ``time.sleep``."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


def clock_of(bus) -> Clock:
    """The clock a member of ``bus`` should use: the bus's own if it has one, else wall time."""
    clock = getattr(bus, "clock", None)
    return clock if clock is not None else WallClock()
