"""Helpers for tests that kill the processes they start."""
from __future__ import annotations

import signal
import subprocess
import time

import pytest


def sigkill_when(proc: subprocess.Popen, ready, what: str, tries: int, after: float = 0.0):
    """SIGKILL ``proc`` ``after`` s once ``ready()`` (polled every 0.1 s, ``tries`` times; then
    the test fails saying ``what``); it must die of that signal."""
    try:
        for _ in range(tries):
            if ready():
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        else:
            pytest.fail(what)
        time.sleep(after)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
