"""The realtime set-up options (semantics, not speed — speed is tests/bench/bench_can_bus.py):
CPU keepers (``--keep-awake``), pinning and SCHED_FIFO of the server, of ``m03 motors`` and of a
member, busy-poll windows. Frames and their modelled times are the same with every option."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from can_bus_helpers import bus_server, join, msg, wait_until
from can_emulator import bus_protocol as bp

MIT_ZERO = bytes.fromhex("8000800000000800")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_keep_awake_runs_one_idle_class_spinner_per_cpu_while_the_server_runs():
    cpus = os.sched_getaffinity(0)
    with bus_server(clock="realtime", keep_awake=True) as srv:
        keepers = wait_until(lambda: list(srv._keepers), what="the CPU keepers")
        wait_until(lambda: all(os.sched_getscheduler(p.pid) == os.SCHED_IDLE for p in keepers),
                   what="the keepers under SCHED_IDLE")
        assert sorted(next(iter(os.sched_getaffinity(p.pid))) for p in keepers) == sorted(cpus)
        assert all(len(os.sched_getaffinity(p.pid)) == 1 for p in keepers)
        a, b = join(srv), join(srv)
        a.send(msg(0x12, MIT_ZERO))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x12
        assert b.clock.now() >= got.timestamp   # still released at its end of frame
        a.shutdown()
        b.shutdown()
    assert all(p.poll() is not None for p in keepers)   # stopped with the server


def test_keep_awake_of_a_pinned_server_keeps_its_own_cpu_or_the_cpus_named():
    cpu = max(os.sched_getaffinity(0))
    with bus_server(clock="realtime", keep_awake=True, cpu=cpu) as srv:
        keepers = wait_until(lambda: list(srv._keepers), what="the CPU keeper")
        assert len(keepers) == 1
        wait_until(lambda: os.sched_getaffinity(keepers[0].pid) == {cpu}, what="keeper pinned")
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    with bus_server(clock="realtime", keep_awake=cpus[:1]) as srv:
        keepers = wait_until(lambda: list(srv._keepers), what="the CPU keeper")
        assert len(keepers) == 1
        wait_until(lambda: os.sched_getaffinity(keepers[0].pid) == {cpus[0]}, what="keeper pinned")


def test_keep_awake_refuses_cpus_it_may_not_use():
    from can_emulator.bus_server import BusConfig, main
    with pytest.raises(ValueError, match="keep_awake"):
        BusConfig(channel="x", keep_awake=(max(os.sched_getaffinity(0)) + 1,))
    assert main(["--channel", "x", "--keep-awake", "zero"]) == 2


def test_keepers_die_with_a_killed_server(tmp_path):
    """A server that is killed (no clean-up) leaves no spinning keeper behind."""
    srv = subprocess.Popen([sys.executable, "-m", "can_emulator.bus_server", "--channel", "ka",
                            "--socket-dir", str(tmp_path), "--keep-awake"],
                           stderr=subprocess.DEVNULL)
    try:
        def children():
            try:
                with open(f"/proc/{srv.pid}/task/{srv.pid}/children") as f:
                    return [int(x) for x in f.read().split()]
            except FileNotFoundError:
                return []
        kids = wait_until(lambda: len(children()) == len(os.sched_getaffinity(0)) and children(),
                          what="the keepers of the server process")
    finally:
        srv.kill()
        srv.wait()
    wait_until(lambda: not any(_alive(k) for k in kids), what="the keepers ending")


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root / CAP_SYS_NICE")
def test_m03_motors_takes_the_realtime_placement_options(tmp_path):
    """``m03 motors --cpu --rt-priority --busy-poll-us`` joins pinned, under SCHED_FIFO, and
    answers an MIT command as without them."""
    cpu = max(os.sched_getaffinity(0))
    with bus_server(clock="realtime") as srv:
        ctl = join(srv)
        proc = subprocess.Popen(
            [sys.executable, "-c", "import sys; from can_emulator.node_runner import motors_main;"
             " sys.exit(motors_main(sys.argv[1:]))", "--channel", srv.config.channel,
             "--ids", "1", "--cpu", str(cpu), "--rt-priority", "5", "--busy-poll-us", "300",
             "--duration", "60"],
            env={**os.environ, "M03_CAN_DIR": srv.config.socket_dir}, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE)
        try:
            wait_until(lambda: any(m["name"] == "m03-motors" for m in ctl.members()),
                       what="m03 motors joining")
            wait_until(lambda: os.sched_getscheduler(proc.pid) == os.SCHED_FIFO,
                       what="m03 motors under SCHED_FIFO")   # set once it has joined
            assert os.sched_getparam(proc.pid).sched_priority == 5
            assert os.sched_getaffinity(proc.pid) == {cpu}
            ctl.send(msg(0x001, MIT_ZERO))
            reply = ctl.recv(5.0)
            assert reply is not None and reply.arbitration_id == 0 and reply.data[0] == 1
        finally:
            proc.terminate()
            proc.communicate(timeout=30)
            ctl.shutdown()


def test_busy_poll_member_gets_the_same_frames_at_their_eof():
    with bus_server(clock="realtime", busy_poll_us=300) as srv:
        a, b = join(srv), join(srv, busy_poll_us=500)
        frames = [msg(i, MIT_ZERO) for i in (3, 1, 2)]
        for m in frames:
            a.send(m)
        got = [b.recv(5.0) for _ in frames]
        seen = b.clock.now()
        assert [m.arbitration_id for m in got] == [3, 1, 2]   # queued in one member: FIFO
        assert seen >= got[-1].timestamp
        a.shutdown()
        b.shutdown()
