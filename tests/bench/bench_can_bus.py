"""Benchmark of the emulated CAN bus (run by `make bench`; `--fmu-dir` is accepted and ignored).

1. Lockstep throughput: frames/s from one sender process through the bus server to one receiver
   process (every frame is a virtual-time event the receiver waits for). Peer, same run:
   python-can's own ``virtual`` interface (in-process queues, no timing model at all).
2. Realtime delivery jitter: 6 motors polled at 500 Hz (controller process; one responder
   process answering IDs 1..6 on ID 0). For every frame a member receives, delivered - modelled
   = (bus clock when ``recv`` returned it) - (its modelled end-of-frame timestamp). p50/p99 for
   several CPU placements, the last one the recommended realtime set-up of can_emulator/BUS.md
   (server pinned to CPU 0, members to CPU 1, all SCHED_FIFO 10, busy-poll windows of 300 µs,
   ``--keep-awake``: CPU 0 kept from halting), and that set-up once more with real AK80-9 nodes (``m03 motors``' node
   runner, tiny plants) answering instead of the echoing stand-in. Peer, same run: python-can ``virtual`` receive latency of the same
   traffic pattern between two threads (its timestamps are the send time).

    python tests/bench/bench_can_bus.py [--frames 20000] [--seconds 4] [--json out.json]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import shutil
import tempfile
import threading
import time
import uuid

import can

HERE = os.path.abspath(__file__)


RT_PRIORITY = None   # set by --rt for the member roles
STOP = 0x7FF         # ends the motors role


BUSY_POLL_US = 0     # set by --busy-poll-us for the member roles


def _bus(channel, sockdir, **kw):
    return can.Bus(interface="can_emulator", channel=channel, socket_dir=sockdir, autostart=False,
                   rt_priority=RT_PRIORITY, busy_poll_us=BUSY_POLL_US, **kw)


def _pin(cpu):
    if cpu is not None and cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    gc.freeze()  # as a realtime program would: start-up objects out of the collector's passes


# -- roles run in their own processes ---------------------------------------------------------------
def role_sender(a):
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="sender", tx_queue_len=a.frames)
    data = bytes(range(8))
    t0 = time.monotonic()
    for i in range(a.frames):
        bus.send(can.Message(arbitration_id=0x100 + (i & 0xFF), data=data, is_extended_id=False))
    print(json.dumps({"t_first_send": t0}), flush=True)
    bus.clock.sleep(a.frames * 130e-6)      # longer than the frames take on the bus
    bus.shutdown()


def role_receiver(a):
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="receiver")
    got = 0
    while got < a.frames:
        if bus.recv(1.0) is not None:
            got += 1
    print(json.dumps({"frames": got, "t_last_recv": time.monotonic(), "bus_s": bus.clock.now()}),
          flush=True)
    bus.shutdown()


def role_poller(a):
    """Closed loop: 6 commands, wait for the 6 replies, repeat (each frame wakes someone else)."""
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="controller",
               can_filters=[{"can_id": 0, "can_mask": 0x7FF, "extended": False}])
    cycles = int(a.seconds * a.rate)
    t0 = time.monotonic()
    for k in range(cycles):
        for j in range(1, 7):
            p = (32768 + k + j) & 0xFFFF
            bus.send(can.Message(arbitration_id=j, is_extended_id=False,
                                 data=bytes([p >> 8, p & 0xFF, 0x80, 0, 0, 0, 8, 0])))
        for _ in range(6):
            assert bus.recv(0.01) is not None
    dt = time.monotonic() - t0
    bus.send(can.Message(arbitration_id=STOP, is_extended_id=False))
    print(json.dumps({"frames": 12 * cycles, "wall_s": dt, "bus_s": bus.clock.now()}), flush=True)
    bus.shutdown()


def role_motors(a):
    """Answers IDs 1..6 on ID 0 until the controller's STOP frame; always reports."""
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="motors", tx_queue_len=64, can_filters=[
        {"can_id": j, "can_mask": 0x7FF, "extended": False} for j in (1, 2, 3, 4, 5, 6, STOP)])
    late, refused, error = [], 0, None
    wall_end = time.monotonic() + 120          # guard: never outlive the benchmark
    try:
        while time.monotonic() < wall_end:
            m = bus.recv(0.1)
            if m is None:
                continue
            if m.arbitration_id == STOP:
                break
            late.append(bus.clock.now() - m.timestamp)
            d = bytes(m.data)
            try:
                bus.send(can.Message(arbitration_id=0, is_extended_id=False,
                                     data=bytes([m.arbitration_id]) + d[:2] + b"\x80\x08\x00\x19\x00"))
            except can.CanOperationError:
                refused += 1
    except Exception as exc:  # noqa: BLE001 - reported to the orchestrator
        error = repr(exc)
    print(json.dumps({"late": late, "refused": refused, "error": error}), flush=True)
    bus.shutdown()


def _reply_cycle(m) -> int:
    """Cycle number (mod 2**16) of a motors-role reply: it echoes the command's position bytes,
    p = 32768 + cycle + motor."""
    d = m.data
    return (((d[1] << 8) | d[2]) - 32768 - d[0]) & 0xFFFF


def _send_stop(bus):
    """The STOP frame, however full the transmit queue still is (it drains on the bus)."""
    end = time.monotonic() + 10
    while True:
        try:
            bus.send(can.Message(arbitration_id=STOP, is_extended_id=False))
            return
        except can.CanOperationError:
            if time.monotonic() > end:
                raise
            bus.clock.sleep(0.001)


def _poll_motors(bus, a, command, stale_reply) -> None:
    """The realtime controller loop of both controller roles: every period, the six commands
    ``command(k, j)`` (j = 1..6), then the six replies until just before the next period; a reply
    for which ``stale_reply(m, k, t_cycle)`` holds belongs to an earlier cycle, already counted
    missing there: how long it then waited for this loop to read it says nothing about the bus,
    so it is skipped (without this, one missed reply put every later reading a cycle behind).
    Prints the JSON result the orchestrator reads."""
    clock = bus.clock
    period = 1.0 / a.rate
    late, missing, refused, stale = [], 0, 0, 0
    t_next = clock.now() + 0.2
    cycles = int(a.seconds * a.rate)
    for k in range(cycles):
        clock.sleep(t_next - clock.now())
        t_cycle = clock.now()
        for j in range(1, 7):
            try:
                bus.send(can.Message(arbitration_id=j, is_extended_id=False, data=command(k, j)))
            except can.CanOperationError:
                refused += 1
        t_next += period
        got = 0
        while got < 6:
            m = bus.recv(max(0.0, t_next - clock.now() - 50e-6))
            if m is None:
                missing += 6 - got
                break
            if stale_reply(m, k, t_cycle):
                stale += 1
                continue
            late.append(clock.now() - m.timestamp)
            got += 1
    _send_stop(bus)
    print(json.dumps({"late": late, "missing": missing, "refused": refused, "cycles": cycles,
                      "stale": stale}), flush=True)
    bus.shutdown()


def role_controller(a):
    """The controller for the echoing stand-in: its replies echo the command's position bytes,
    which carry the cycle number."""
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="controller",
               can_filters=[{"can_id": 0, "can_mask": 0x7FF, "extended": False}])

    def command(k, j):
        p = (32768 + k + j) & 0xFFFF
        return bytes([p >> 8, p & 0xFF, 0x80, 0, 0, 0, 8, 0])

    _poll_motors(bus, a, command, lambda m, k, _t: _reply_cycle(m) != k & 0xFFFF)


def role_akmotors(a):
    """Six emulated AK80-9 nodes (tiny plants) as ``m03 motors`` runs them (its NodeRunner), until
    the controller's STOP frame; records delivered - modelled of every frame they receive."""
    from can_emulator.node_runner import NodeRunner, build_motor_nodes
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="m03-motors", tx_queue_len=64, can_filters=[
        {"can_id": j, "can_mask": 0x7FF, "extended": False} for j in (1, 2, 3, 4, 5, 6, STOP)])
    late, stop = [], []
    receive = bus.recv

    def recv(timeout=None):
        m = receive(timeout)
        if m is not None:
            late.append(bus.clock.now() - m.timestamp)
            if m.arbitration_id == STOP:
                stop.append(m)
                return None
        return m

    bus.recv = recv
    runner = NodeRunner(bus, [n for n, _p in build_motor_nodes(range(1, 7))])
    wall_end = time.monotonic() + 120          # guard: never outlive the benchmark
    error = None
    try:
        while not stop and time.monotonic() < wall_end:
            runner.step()
    except Exception as exc:  # noqa: BLE001 - reported to the orchestrator
        error = repr(exc)
    print(json.dumps({"late": late, "refused": 0, "error": error}), flush=True)
    bus.shutdown()


def role_akcontroller(a):
    """The controller role for real AK80-9 nodes: enter motor mode, then 6 MIT commands per
    period; a reply is of this cycle if its end of frame is after this cycle's first send
    (AK replies carry state, not the command), else it is skipped as stale."""
    from can_emulator import ak_protocol as ak
    _pin(a.cpu)
    bus = _bus(a.channel, a.dir, name="controller",
               can_filters=[{"can_id": 0, "can_mask": 0x7FF, "extended": False}])
    for j in range(1, 7):
        bus.send(can.Message(arbitration_id=j, is_extended_id=False,
                             data=ak.special_frame(ak.Special.ENTER_MOTOR_MODE)))
    while bus.recv(0.05) is not None:
        pass
    _poll_motors(bus, a, lambda k, j: ak.pack_mit_command(0.01 * ((k + j) % 50), 0.0, 5.0, 0.5, 0.0),
                 lambda m, _k, t_cycle: m.timestamp < t_cycle)


ROLES = {"sender": role_sender, "receiver": role_receiver, "motors": role_motors,
         "controller": role_controller, "poller": role_poller, "akmotors": role_akmotors,
         "akcontroller": role_akcontroller}


# -- orchestration ----------------------------------------------------------------------------------
def _server(clock, cpu=None, **extra):
    d = tempfile.mkdtemp(prefix="m03bench-")
    ch = "b" + uuid.uuid4().hex[:8]
    cmd = [sys.executable, "-m", "can_emulator.bus_server", "--channel", ch, "--clock", clock,
           "--socket-dir", d]
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    for k, v in extra.items():
        if v is True:
            cmd += [f"--{k.replace('_', '-')}"]          # a flag
        else:
            cmd += [f"--{k.replace('_', '-')}", str(v)]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    sock = os.path.join(d, f"{ch}.sock")
    deadline = time.monotonic() + 60
    while not os.path.exists(sock):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            shutil.rmtree(d, ignore_errors=True)
            raise RuntimeError(f"bench: bus server did not listen on {sock}")
        time.sleep(0.01)
    return proc, ch, d


def _role(role, ch, d, cpu=None, rt=None, busy_poll_us=0, **kw):
    cmd = [sys.executable, HERE, "--role", role, "--channel", ch, "--dir", d]
    if rt:
        cmd += ["--rt", str(rt)]
    if busy_poll_us:
        cmd += ["--busy-poll-us", str(busy_poll_us)]
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    for k, v in kw.items():
        cmd += [f"--{k}", str(v)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE)


def _result(proc, timeout=300):
    out, _ = proc.communicate(timeout=timeout)
    return json.loads(out.decode().strip().splitlines()[-1])


def _run(clock, roles, cpu=None, rt=None, busy_poll_us=0, **server_kw):
    """Start a server and the given roles [(role, cpu, kwargs)], return their JSON results;
    every process is ended whatever happens."""
    if rt:
        server_kw["rt_priority"] = rt
    if busy_poll_us:
        server_kw["busy_poll_us"] = busy_poll_us   # the server polls as the members do
    srv, ch, d = _server(clock, cpu=cpu, **server_kw)
    procs = []
    try:
        for role, rcpu, kw in roles:
            kw = dict(kw)
            role_poll = kw.pop("busy_poll_us", busy_poll_us)   # a role may poll on its own terms
            procs.append(_role(role, ch, d, cpu=rcpu, rt=rt, busy_poll_us=role_poll, **kw))
            if clock == "realtime":
                time.sleep(0.3)   # let it join before the next starts
        return [_result(p) for p in procs]
    finally:
        stop_all(procs, srv, d)


def stop_all(procs, srv, d) -> None:
    """End a benchmark's member processes, then its bus server, and remove its socket folder."""
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()
    srv.terminate()
    srv.wait(10)
    shutil.rmtree(d, ignore_errors=True)


def lockstep_throughput(frames, cpu=None):
    r, t = _run("lockstep", [("receiver", cpu, {"frames": frames}),
                             ("sender", cpu, {"frames": frames})], cpu=cpu, start_members=2)
    return r["frames"] / (r["t_last_recv"] - t["t_first_send"]), r["bus_s"]


def lockstep_request_reply(cycles, cpu=None):
    m, r = _run("lockstep", [("motors", cpu, {"seconds": 1e6}),
                             ("poller", cpu, {"seconds": cycles, "rate": 1})],
                cpu=cpu, start_members=2)
    return r["frames"] / r["wall_s"], r["bus_s"]


def virtual_throughput(frames):
    ch = "bench" + uuid.uuid4().hex[:6]
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    data = bytes(range(8))
    t0 = time.perf_counter()
    for i in range(frames):
        a.send(can.Message(arbitration_id=0x100 + (i & 0xFF), data=data, is_extended_id=False))
        b.recv(1.0)
    dt = time.perf_counter() - t0
    a.shutdown()
    b.shutdown()
    return frames / dt


def virtual_latency(seconds, rate):
    """Receive latency (recv return - send timestamp) of python-can virtual, 6 frames per tick."""
    ch = "bench" + uuid.uuid4().hex[:6]
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    late = []
    stop = threading.Event()

    def rx():
        while not stop.is_set():
            m = b.recv(0.1)
            if m is not None:
                late.append(time.time() - m.timestamp)

    th = threading.Thread(target=rx)
    th.start()
    t_next = time.monotonic() + 0.1
    for _k in range(int(seconds * rate)):
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for j in range(1, 7):
            a.send(can.Message(arbitration_id=j, data=bytes(8), is_extended_id=False))
        t_next += 1.0 / rate
    time.sleep(0.1)
    stop.set()
    th.join()
    a.shutdown()
    b.shutdown()
    return late


def realtime_jitter(seconds, rate, server_cpu, member_cpu, spin_us=200, rt=None, tx_latency=0.0,
                    busy_poll_us=0, motors_cpu="members", controller_busy_poll_us=None,
                    roles=("motors", "controller"), motors_busy_poll_us=None, **server_kw):
    """Lateness of every delivered frame; ``motors_cpu`` (default: ``member_cpu``) places the
    emulated motors apart from the controller, ``controller_busy_poll_us`` gives the
    controller (the driver under test) its own busy-poll window; ``roles`` = ("akmotors",
    "akcontroller") runs real AK80-9 nodes instead of the echoing stand-in."""
    if tx_latency:
        server_kw["tx_latency"] = tx_latency
    motors_cpu = member_cpu if motors_cpu == "members" else motors_cpu
    ctl = {"seconds": seconds, "rate": rate}
    if controller_busy_poll_us is not None:
        ctl["busy_poll_us"] = controller_busy_poll_us
    mot = {"seconds": seconds}
    if motors_busy_poll_us is not None:
        mot["busy_poll_us"] = motors_busy_poll_us
    m, c = _run("realtime", [(roles[0], motors_cpu, mot),
                             (roles[1], member_cpu, ctl)],
                cpu=server_cpu, spin_us=spin_us, rt=rt, busy_poll_us=busy_poll_us, **server_kw)
    return (c["late"] + m["late"], c["missing"], c["refused"] + m["refused"], c["cycles"],
            c.get("stale", 0))


def pct(xs, q):
    xs = sorted(xs)
    if not xs:
        return float("nan")
    return xs[min(len(xs) - 1, max(0, -(-int(q * len(xs)) // 100) - 1))]


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--fmu-dir", default=None, help="accepted for `make bench`; unused")
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--rate", type=float, default=500.0)
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--role", choices=sorted(ROLES), help=argparse.SUPPRESS)
    p.add_argument("--channel", help=argparse.SUPPRESS)
    p.add_argument("--dir", help=argparse.SUPPRESS)
    p.add_argument("--cpu", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--rt", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--busy-poll-us", type=float, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.role:
        global RT_PRIORITY, BUSY_POLL_US
        RT_PRIORITY, BUSY_POLL_US = a.rt, a.busy_poll_us
        ROLES[a.role](a)
        return 0

    results = {}
    ncpu = len(os.sched_getaffinity(0))
    print("== lockstep throughput (sender -> bus server -> receiver, 3 processes)")
    virt = virtual_throughput(a.frames)
    results["virtual_frames_per_s"] = virt
    for label, cpu in (("unpinned", None), ("all on one CPU", ncpu - 1)):
        fps, bus_s = lockstep_throughput(a.frames, cpu=cpu)
        results[f"lockstep_frames_per_s[{label}]"] = fps
        print(f"  can_emulator lockstep, {label:15s}: {fps:9.0f} frames/s "
              f"({fps * bus_s / a.frames:5.1f}x a real 1 Mbit/s bus carrying them; "
              f"{fps / virt:.3f}x python-can virtual)")
    print(f"  python-can virtual (peer, no timing):  {virt:9.0f} frames/s")
    print("== lockstep request/reply: 6 motors polled closed-loop (every frame wakes another "
          "process)")
    rr_cycles = 300
    fps, bus_s = lockstep_request_reply(rr_cycles)
    results["lockstep_request_reply_frames_per_s"] = fps
    print(f"  can_emulator lockstep: {fps:9.0f} frames/s "
          f"({fps * bus_s / (12 * rr_cycles):5.2f}x real time; "
          f"{fps / virt:.3f}x python-can virtual streaming)")

    print(f"== realtime delivery - modelled EOF time, 6 motors at {a.rate:.0f} Hz, {a.seconds} s")
    vl = virtual_latency(a.seconds, a.rate)
    results["virtual_latency_us"] = {"p50": pct(vl, 50) * 1e6, "p99": pct(vl, 99) * 1e6}
    placements = [("unpinned", None, None, None, 0.0, 0, {}),
                  ("unpinned, SCHED_FIFO 10", None, None, 10, 0.0, 0, {}),
                  ("FIFO, tx_latency 200 us", None, None, 10, 200e-6, 0, {}),
                  ("FIFO, busy-poll 300 us", None, None, 10, 0.0, 300, {})]
    if ncpu >= 2:
        placements += [("server cpu0, members cpu1", 0, 1, None, 0.0, 0, {}),
                       ("srv cpu0, members cpu1, FIFO", 0, 1, 10, 0.0, 0, {}),
                       ("srv0 mem1 FIFO busy-poll 300", 0, 1, 10, 0.0, 300, {}),
                       # --keep-awake of a server pinned to cpu0: cpu0 kept from halting
                       ("srv0 mem1 FIFO keep-awake", 0, 1, 10, 0.0, 0, {"keep_awake": True}),
                       ("srv0 mem1 FIFO poll300 keep-awake all", 0, 1, 10, 0.0, 300,
                        {"keep_awake": "all"}),
                       # the recommended realtime set-up (can_emulator/BUS.md)
                       ("RECOMMENDED: srv0 mem1 FIFO poll300 keep-awake", 0, 1, 10, 0.0, 300,
                        {"keep_awake": True}),
                       # the same with m03 motors' AK80-9 nodes (tiny plants) as the motors,
                       # which run without a busy-poll window (BUS.md: they are busy, not
                       # waiting; their spinning shares CPU 1 with the driver's)
                       ("RECOMMENDED, real AK80-9 nodes", 0, 1, 10, 0.0, 300,
                        {"keep_awake": True, "roles": ("akmotors", "akcontroller"),
                         "motors_busy_poll_us": 0})]
    for label, scpu, mcpu, rt, txl, bpoll, extra in placements:
        if rt and os.geteuid() != 0:
            print(f"  {label:30s}: skipped (SCHED_FIFO needs root)")
            continue
        late, missing, refused, cycles, stale = realtime_jitter(
            a.seconds, a.rate, scpu, mcpu, rt=rt, tx_latency=txl, busy_poll_us=bpoll, **extra)
        r = {"p50": pct(late, 50) * 1e6, "p99": pct(late, 99) * 1e6, "max": max(late) * 1e6,
             "min": min(late) * 1e6, "frames": len(late), "late_replies": missing,
             "refused_sends": refused, "cycles": cycles, "stale_replies_skipped": stale}
        results[f"realtime_late_us[{label}]"] = r
        print(f"  {label:30s}: p50 {r['p50']:7.1f} us  p99 {r['p99']:7.1f} us  "
              f"max {r['max']:8.1f} us  ({r['frames']} frames; {missing} replies not back "
              f"within the period, {refused} sends refused)")
        if stale:
            print(f"  {'':30s}  ({stale} replies read only in a later cycle: not counted)")
    print(f"  python-can virtual (peer, recv - send time): p50 "
          f"{results['virtual_latency_us']['p50']:.1f} us  p99 "
          f"{results['virtual_latency_us']['p99']:.1f} us")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
