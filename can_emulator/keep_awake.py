"""Keep CPUs from halting while a realtime bus runs (the bus server's ``--keep-awake``).

On a virtual machine an idle vCPU halts, and waking it (a timer, or another CPU's wake-up of a
process there) goes through the hypervisor: measured on the 2-vCPU build VM, a cross-CPU wake-up
of a SCHED_FIFO process took 20-26 µs at the median and 37-126 µs at p99 with the target CPU
idle, 14 µs and 24-36 µs with it kept busy (``can_emulator/BUS.md``). A keeper is one process per
CPU, pinned there, under ``SCHED_IDLE``: it spins in user space, so the CPU never halts, and the
scheduler preempts it at once for any other task (CFS or realtime), so it takes CPU time only
when nothing else wants it. It does burn that time (opt-in), and it ends when its parent does.
The server keeps only its own CPU awake unless told otherwise: with every vCPU kept busy the VM
was preempted by its host more often (more replies missed their period, ``BUS.md``).

    python -m can_emulator.keep_awake CPU PARENT_PID
"""
from __future__ import annotations

import os
import subprocess
import sys

PR_SET_PDEATHSIG = 1


def start(cpus) -> list[subprocess.Popen]:
    """One keeper per CPU in ``cpus``; returns the processes (end them with :func:`stop`)."""
    return [subprocess.Popen([sys.executable, "-m", "can_emulator.keep_awake", str(int(cpu)),
                              str(os.getpid())], stdin=subprocess.DEVNULL, close_fds=True)
            for cpu in sorted(cpus)]


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
    for p in procs:
        p.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cpu, parent = int(argv[0]), int(argv[1])
    try:
        import ctypes
        import signal
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        return 0  # the parent is already gone
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while True:   # user-space spin: preempted at once by anything that wants this CPU
        pass


if __name__ == "__main__":
    raise SystemExit(main())
