"""Unmodified SocketCAN programs on the emulated bus through the LD_PRELOAD library
(can_emulator/socketcan_shim): can-utils from Debian, a plain C MIT client, python-can's own
``socketcan`` interface and TMotorCANControl with its hard-coded ``can0`` — on a machine without
``AF_CAN``.

Every check is on the bus's modelled times and on counts, never on wall-clock durations: each
frame a program receives is matched against an independent member of the same bus (a python-can
``can_emulator`` observer, whose timestamps are the server's modelled end-of-frame times) and
against the server's statistics. The one timing property asserted is an ordering the library
guarantees: no frame reaches a program before its modelled end of frame.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from can_emulator import shim

ROOT = Path(__file__).resolve().parents[1]
CLIENT_SRC = ROOT / "tests" / "socketcan_shim_client.c"
ZERO_CMD = "8000800000000800"   # MIT command p = v = kp = kd = torque = 0
CAN_UTILS_MISSING = ("can-utils not installed (`apt-get install can-utils`; `make can-utils` "
                     "installs it when run as root)")


def need(*tools):
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)}: {CAN_UTILS_MISSING}")


@pytest.fixture(scope="session")
def shim_lib() -> Path:
    try:
        return shim.library_path()
    except shim.ShimBuildError as exc:
        pytest.skip(f"the preload library cannot be built here: {exc}")


@pytest.fixture(scope="session")
def client_bin(tmp_path_factory, shim_lib) -> str:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler for the test client")
    out = tmp_path_factory.mktemp("shimclient") / "client"
    subprocess.run([cc, "-O2", "-Wall", "-o", str(out), str(CLIENT_SRC)], check=True)
    return str(out)


class Observer(threading.Thread):
    """An independent member of the bus (python-can, can_emulator interface): records every
    frame with the server's modelled end-of-frame timestamp."""

    def __init__(self, bus: can.BusABC):
        super().__init__(daemon=True)
        self.bus = bus
        self.frames: list[can.Message] = []
        self._halt = threading.Event()

    def run(self):
        while not self._halt.is_set():
            try:
                m = self.bus.recv(0.05)
            except can.CanOperationError:   # the server was stopped (a test kills it)
                return
            if m is not None:
                self.frames.append(m)

    def stop(self):
        self._halt.set()
        self.join(10)

    def wait_for(self, pred, what: str, timeout: float = 60.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = [m for m in list(self.frames) if pred(m)]
            if got:
                return got
            time.sleep(0.01)
        raise AssertionError(f"the observer saw no {what} within {timeout} s")

    def count(self, pred) -> int:
        return sum(1 for m in list(self.frames) if pred(m))


class Rig:
    """A realtime bus server (a process of its own), optionally `m03 motors`, an observer, and
    the environment that runs programs on it through the preload library as ``can0``."""

    def __init__(self, lib: Path, motors: str | None = None, clock: str = "realtime",
                 observer: bool = True):
        self.dir = tempfile.mkdtemp(prefix="m03shim-")
        os.chmod(self.dir, 0o700)
        self.channel = "s" + uuid.uuid4().hex[:8]
        self.lib = lib
        self.procs: list[subprocess.Popen] = []
        env = {**os.environ, "M03_CAN_DIR": self.dir}
        self.server = self._spawn([sys.executable, "-m", "can_emulator.bus_server", "--channel",
                                   self.channel, "--clock", clock, "--socket-dir", self.dir], env)
        sock = Path(self.dir) / f"{self.channel}.sock"
        self._until(sock.exists, "the bus server's socket")
        self.ctl = can.Bus(interface="can_emulator", channel=self.channel, socket_dir=self.dir,
                           autostart=False, control_only=True)
        self.base_members = 0
        if motors:
            self._spawn([sys.executable, "-c", "import sys; from can_emulator.node_runner import "
                         "motors_main; sys.exit(motors_main(sys.argv[1:]))", "--channel",
                         self.channel, "--ids", motors, "--clock", clock], env)
            self.wait_members(1)
            self.base_members = 1
        self.obs = None
        if observer:
            self.obs = Observer(can.Bus(interface="can_emulator", channel=self.channel,
                                        socket_dir=self.dir, autostart=False, name="observer"))
            self.obs.start()
            self.base_members += 1
            self.wait_members(self.base_members)

    def _spawn(self, cmd, env, **kw) -> subprocess.Popen:
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, **kw)
        self.procs.append(p)
        return p

    @staticmethod
    def _until(pred, what, timeout=60.0):
        end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.02)

    def members(self) -> list[dict]:
        return self.ctl.members()

    def wait_members(self, n: int):
        self._until(lambda: len(self.members()) >= n, f"{n} bus members")

    def env(self, timestamps: str = "bus", **extra) -> dict:
        env = {**os.environ, **shim.environment({"can0": self.channel}, timestamps=timestamps,
                                                socket_dir=self.dir)}
        env.update({k: str(v) for k, v in extra.items()})
        return env

    def start(self, cmd, timestamps="bus", **extra) -> subprocess.Popen:
        """A program under the library, its output captured."""
        p = subprocess.Popen(cmd, env=self.env(timestamps, **extra), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        return p

    def watch(self, cmd, timestamps="bus", **extra) -> "Watched":
        """A tool under the library whose stdout is read as it prints (line-buffered through
        coreutils' stdbuf, which adds its own preload library after ours)."""
        if shutil.which("stdbuf"):
            cmd = ["stdbuf", "-oL", *cmd]
        w = Watched(self.start(cmd, timestamps, **extra))
        return w


    def run(self, cmd, timestamps="bus", timeout=120, **extra) -> subprocess.CompletedProcess:
        return subprocess.run(cmd, env=self.env(timestamps, **extra), capture_output=True,
                              text=True, timeout=timeout)

    def stats(self) -> dict:
        return self.ctl.bus_stats()

    def close(self):
        if self.obs is not None:
            self.obs.stop()
            self.obs.bus.shutdown()
        try:
            self.ctl.shutdown()
        except Exception:  # noqa: BLE001 - the server may be gone (tests kill it)
            pass
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(20)
        shutil.rmtree(self.dir, ignore_errors=True)


class Watched:
    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, pred, what: str, timeout: float = 60.0):
        end = time.monotonic() + timeout
        while not pred(list(self.lines)):
            if self.proc.poll() is not None and not self._t.is_alive() and not pred(list(self.lines)):
                raise AssertionError(f"{what}: the program ended ({self.proc.returncode}): "
                                     f"{self.proc.stderr.read()}")
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting for {what}; output so far: {self.lines}")
            time.sleep(0.01)

    def stop(self) -> str:
        """Ctrl-C; the whole output."""
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(60)
        self._t.join(60)
        return "\n".join(self.lines)


@pytest.fixture(scope="module")
def motors_rig(shim_lib):
    rig = Rig(shim_lib, motors="1,2,3,4,5,6")
    yield rig
    rig.close()


@pytest.fixture
def rig(shim_lib):
    rig = Rig(shim_lib)
    yield rig
    rig.close()


_CANDUMP = re.compile(r"^\s*\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-F]+)\s+\[(\d)\]\s*((?:[0-9A-F]{2}\s*)*)(?:\s+ERRORFRAME.*)?$")


def candump_lines(text: str) -> list[tuple[float, str, int, bytes]]:
    out = []
    for line in text.splitlines():
        m = _CANDUMP.match(line)
        if m:
            out.append((float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[5].replace(" ", ""))))
    return out


def is_reply(motor: int):
    return lambda m: m.arbitration_id == 0 and not m.is_extended_id and m.data[:1] == bytes([motor])


# -- can-utils ---------------------------------------------------------------------------------------
def test_the_librarys_copy_of_the_wire_protocol_is_bus_protocols():
    """The library is a C client of the bus server: its message types, header size, flags and
    largest datagram are copies of can_emulator.bus_protocol's (C cannot import them); each one
    equals the Python definition (a datagram larger than the library's buffer would be cut)."""
    from can_emulator import bus_protocol as bp
    src = shim.SOURCE.read_text()
    enum = re.search(r"enum \{ (HELLO = 1,.*?)\};", src, re.S).group(1)
    types = {k: int(v) for k, v in re.findall(r"(\w+) = (\d+)", enum)}
    assert types and types == {k: getattr(bp, k) for k in types}
    defines = dict(re.findall(r"^#define (FRAME_OWN|REPLY_MORE|HDR|MAX_DGRAM) (.+?)(?:\s+/\*.*)?$",
                              src, re.M))
    size = re.fullmatch(r"\((\d+) \+ (\d+) \* (\d+)\)", defines["MAX_DGRAM"])
    assert size, defines["MAX_DGRAM"]                         # (written as header + frames * entry)
    assert int(size[1]) + int(size[2]) * int(size[3]) == bp.MAX_DATAGRAM
    assert int(defines["HDR"]) == bp.HEADER_SIZE
    assert int(defines["FRAME_OWN"], 16) == bp.FRAME_OWN
    assert int(defines["REPLY_MORE"], 16) == bp.REPLY_MORE


def test_candump_cansend_motor_replies_with_modelled_timestamps(motors_rig):
    """`candump -t a can0` shows `cansend`'s zero command to motor 1 and 2 and their replies, with
    the bus's modelled end-of-frame times (bus time base: exactly the observer's; wall base: the
    same instants, shifted by one constant); `candump can0,001:7FF,7FE:7FF` shows only those IDs.
    A last frame on ID 0x7FE (no motor's) marks the end: each candump has printed everything
    once it printed that one."""
    need("candump", "cansend")
    rig = motors_rig
    n0 = len(rig.obs.frames)
    dumps = {"bus": rig.watch(["candump", "-t", "a", "can0"], timestamps="bus"),
             "wall": rig.watch(["candump", "-t", "a", "can0"], timestamps="wall"),
             "filtered": rig.watch(["candump", "-t", "a", "can0,001:7FF,7FE:7FF"], timestamps="bus")}
    rig.wait_members(rig.base_members + 3)
    for motor in (1, 2):
        r = rig.run(["cansend", "can0", f"00{motor}#{ZERO_CMD}"])
        assert r.returncode == 0, r.stderr
        rig.obs.wait_for(is_reply(motor), f"reply of motor {motor}")
    assert rig.run(["cansend", "can0", "7FE#E0"]).returncode == 0
    for name, w in dumps.items():
        w.wait_for(lambda lines: any(" 7FE " in x for x in lines), f"candump ({name}) end mark")
    out = {k: w.stop() for k, w in dumps.items()}
    rig.obs.wait_for(lambda m: m.arbitration_id == 0x7FE, "the end mark")
    expect = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in rig.obs.frames[n0:]]
    assert [(i, d) for _t, i, d in expect] == [(1, bytes.fromhex(ZERO_CMD)), (0, expect[1][2]),
                                               (2, bytes.fromhex(ZERO_CMD)), (0, expect[3][2]),
                                               (0x7FE, b"\xe0")]
    assert expect[1][2][0] == 1 and expect[3][2][0] == 2        # replies name their motor

    bus = candump_lines(out["bus"])
    assert [(i, d) for _t, _c, i, d in bus] == [(i, d) for _t, i, d in expect]
    assert all(c == "can0" for _t, c, _i, _d in bus)
    for (t, _c, _i, _d), (t_obs, _i2, _d2) in zip(bus, expect):
        assert abs(t - t_obs) < 1.5e-6, (t, t_obs)               # candump prints microseconds

    wall = candump_lines(out["wall"])
    assert [(i, d) for _t, _c, i, d in wall] == [(i, d) for _t, i, d in expect]
    offsets = [tw - tb for (tw, *_), (tb, *_) in zip(wall, bus)]
    assert max(offsets) - min(offsets) < 3e-6                   # the same instants
    assert offsets[0] > 1e9                                     # on the wall clock's epoch

    filtered = candump_lines(out["filtered"])
    assert [(i, d) for _t, _c, i, d in filtered] == [(1, bytes.fromhex(ZERO_CMD)), (0x7FE, b"\xe0")]
    assert abs(filtered[0][0] - expect[0][0]) < 1.5e-6


def test_cangen_rate_against_canbusload_and_bus_statistics(rig):
    """`cangen -g 1 -n 400` (a frame per ms); `canbusload -e can0@1000000` counts the same frames
    and the same stuffed bit total the bus server reports for that ID."""
    need("cangen", "canbusload")
    load = rig.watch(["canbusload", "-e", "can0@1000000"])
    rig.wait_members(rig.base_members + 1)
    n = 400
    r = rig.run(["cangen", "can0", "-g", "1", "-I", "123", "-L", "8", "-D", "i", "-n", str(n)])
    assert r.returncode == 0, r.stderr
    Rig._until(lambda: rig.obs.count(lambda m: m.arbitration_id == 0x123) >= n, "cangen's frames")
    row_re = re.compile(r"can0@1000000\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)%")

    def rows_of(lines):
        return [tuple(int(x) for x in m.groups()) for m in map(row_re.search, lines) if m]
    # canbusload reports once a second; wait (counts, not durations) until its reports hold
    # every frame
    load.wait_for(lambda lines: sum(f for f, *_ in rows_of(lines)) >= n, "canbusload's reports")
    out = load.stop()
    rows = rows_of(out.splitlines())
    assert rows, out
    stats = rig.stats()["per_id"]["0x123"]
    assert stats["count"] == n
    assert sum(f for f, *_ in rows) == n
    assert sum(b for _f, b, *_ in rows) == stats["bits"]        # exact stuffing: same frame lengths
    for frames, bits, _payload, pct in rows:
        assert pct == bits * 100 // 1_000_000                   # canbusload's own load figure
    gaps = [b.timestamp - a.timestamp for a, b in zip(rig.obs.frames, rig.obs.frames[1:])]
    assert min(gaps) > 100e-6                                   # 1 ms apart, not back to back


def test_candump_error_frames_only_with_an_error_mask(rig):
    """Corrupted transmissions (seeded fault, retried until one succeeds) give one error frame
    (CAN_ERR_PROT | CAN_ERR_BUSERROR) each to `candump can0,#FFFFFFFF`, as many as the bus counts;
    plain `candump` (no CAN_RAW_ERR_FILTER, the kernel's default) sees only the data frame."""
    need("candump", "cansend")
    rig.ctl.set_faults(corrupt=0.5, seed=3)
    with_err = rig.watch(["candump", "can0,#FFFFFFFF"])
    plain = rig.watch(["candump", "can0"])
    rig.wait_members(rig.base_members + 2)
    assert rig.run(["cansend", "can0", "042#0102"]).returncode == 0
    rig.obs.wait_for(lambda m: m.arbitration_id == 0x42 and not m.is_error_frame, "the frame")
    for w in (with_err, plain):
        w.wait_for(lambda lines: any(" 042 " in x for x in lines), "candump printing the frame")
    a, b = with_err.stop(), plain.stop()
    ids_a = [x[2] for x in candump_lines(a.replace("  can0", "(0.0) can0"))]
    ids_b = [x[2] for x in candump_lines(b.replace("  can0", "(0.0) can0"))]
    errors = rig.stats()["error_frames"]
    assert errors >= 1 and ids_a == [0x20000088] * errors + [0x042], a
    assert ids_b == [0x042], b


# -- a C client: six AK80-9 at 500 Hz -----------------------------------------------------------------
def test_c_mit_client_six_motors_500hz(motors_rig, client_bin):
    """The C client commands six emulated AK80-9s at 500 Hz for 0.5 s: every reply comes back,
    each with SO_TIMESTAMPNS equal to the bus's modelled end of frame of that very reply (the
    observer's), none released to the program before that instant. The reply times (receipt −
    modelled end of frame) are printed, not asserted (tests/bench/bench_socketcan_shim.py
    measures them)."""
    rig = motors_rig
    n0 = len(rig.obs.frames)
    cycles = 250
    r = rig.run([client_bin, "mit", "can0", str(cycles), "2000", "6"], timeout=300)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    counts = {x.split()[0]: int(x.split()[1]) for x in lines if x.split()[:1] in (["sent"], ["replies"])}
    replies = [tuple(int(x) for x in line.split()[1:]) for line in lines if line.startswith("reply ")]
    assert counts["sent"] == 6 * cycles
    assert counts["replies"] == 6 * cycles == len(replies)
    assert sorted(m for _k, m, _t, _r in replies) == sorted(list(range(1, 7)) * cycles)
    # the observer (a thread here, released at each end of frame as the client is) may not have
    # taken the last replies yet when the client has exited: it is given until every reply the
    # client got is among its frames, or 30 s (a count of its replies would not do: the client's
    # warm-up round adds six on the same ID)
    end = time.monotonic() + 30
    while True:
        modelled = {(m.data[0], round(m.timestamp * 1e9)) for m in rig.obs.frames[n0:]
                    if m.arbitration_id == 0}
        missing = [(motor, ts) for _k, motor, ts, _r in replies
                   if not any((motor, ts + d) in modelled for d in (0, -1, 1, -2, 2))]
        if not missing or time.monotonic() > end:
            break
        time.sleep(0.01)
    assert not missing, missing[:5]
    epoch = rig.obs.bus.clock.epoch_ns
    lateness = sorted(recv - (epoch + ts) for _k, _m, ts, recv in replies)
    assert lateness[0] >= 0                      # never before its modelled end of frame
    p = lambda q: lateness[min(len(lateness) - 1, int(q * len(lateness)))] / 1000  # noqa: E731
    print(f"\nreply receipt - modelled EOF (us): p50 {p(0.5):.0f} p99 {p(0.99):.0f} "
          f"max {lateness[-1] / 1000:.0f}; load {open('/proc/loadavg').read().split()[0]}")


# -- python-can's own socketcan interface, and TMotorCANControl ---------------------------------------
PY_SOCKETCAN = r"""
import can, json, sys
bus = can.Bus(interface="socketcan", channel="can0", receive_own_messages=True,
              can_filters=[{"can_id": 0x000, "can_mask": 0x7FF}, {"can_id": 0x003, "can_mask": 0x7FF}])
bus.send(can.Message(arbitration_id=3, data=bytes.fromhex(sys.argv[1]), is_extended_id=False))
got = []
while len(got) < 2:
    m = bus.recv(10.0)
    if m is None:
        break
    got.append({"id": m.arbitration_id, "data": m.data.hex(), "t": m.timestamp,
                "rx": m.is_rx, "channel": m.channel})
print(json.dumps({"got": got, "info": bus.channel_info}))
bus.shutdown()
"""


def test_python_can_socketcan_interface(motors_rig):
    """python-can's own `socketcan` interface (no project code in the child): its own frame comes
    back as is_rx=False (CAN_RAW_RECV_OWN_MSGS, MSG_DONTROUTE), motor 3's reply as is_rx=True,
    both with the observer's modelled timestamps, channel can0, filters applied."""
    rig = motors_rig
    n0 = len(rig.obs.frames)
    r = rig.run([sys.executable, "-c", PY_SOCKETCAN, ZERO_CMD])
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)["got"]
    assert [(g["id"], g["rx"], g["channel"]) for g in got] == [(3, False, "can0"), (0, True, "can0")]
    assert got[1]["data"][:2] == "03"
    reply = [m for m in rig.obs.frames[n0:] if is_reply(3)(m)][0]
    cmd = [m for m in rig.obs.frames[n0:] if m.arbitration_id == 3][0]
    assert got[0]["t"] == pytest.approx(cmd.timestamp, abs=1e-6)
    assert got[1]["t"] == pytest.approx(reply.timestamp, abs=1e-6)


TCC_SCRIPT = r"""
import json, time, warnings
from TMotorCANControl.mit_can import TMotorManager_mit_can
warnings.simplefilter("ignore", RuntimeWarning)
with TMotorManager_mit_can(motor_type="AK80-9", motor_ID=1) as dev:
    dev.update()
    dev.set_impedance_gains_real_unit(K=20.0, B=0.5)
    dev.position = 0.6
    for _ in range(250):
        time.sleep(0.004)
        dev.update()
    print(json.dumps({"position": dev.position, "temperature": dev.temperature, "error": dev.error}))
"""


def test_tmotorcancontrol_unmodified_on_can0(motors_rig, tmp_path):
    """TMotorCANControl 1.2.6 as shipped: `can.interface.Bus(channel='can0', bustype='socketcan')`
    and `os.system('sudo /sbin/ip link ...')` — nothing monkeypatched; `sudo`/`ip` are stubs on
    PATH that record their arguments. It drives emulated motor 1 to its 0.6 rad setpoint."""
    pytest.importorskip("TMotorCANControl.mit_can")
    rig = motors_rig
    stub_dir = tmp_path / "bin"
    stub_dir.mkdir()
    calls = tmp_path / "calls.log"
    for name in ("sudo", "ip"):
        stub = stub_dir / name
        stub.write_text(f"#!/bin/sh\necho \"{name} $*\" >> {calls}\nexit 0\n")
        stub.chmod(0o755)
    n0 = len(rig.obs.frames)
    r = rig.run([sys.executable, "-c", TCC_SCRIPT], PATH=f"{stub_dir}:{os.environ['PATH']}",
                timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads([x for x in r.stdout.splitlines() if x.startswith("{")][-1])
    assert res["position"] == pytest.approx(0.6, abs=0.02)
    assert res["temperature"] == 25 and res["error"] == 0
    assert "sudo /sbin/ip link set can0 up" in calls.read_text()
    frames = rig.obs.frames[n0:]
    assert sum(1 for m in frames if m.arbitration_id == 1) > 250       # TCC's commands
    assert sum(1 for m in frames if is_reply(1)(m)) > 250               # motor 1's replies


# -- bad use ----------------------------------------------------------------------------------------
def test_wrong_interface_name_is_enodev(rig, client_bin):
    need("cansend", "candump")
    r = rig.run(["cansend", "can9", "001#00"])
    assert r.returncode != 0 and "No such device" in r.stderr
    r = rig.run(["candump", "can9"], timeout=60)
    assert r.returncode != 0 and "No such device" in r.stderr
    r = rig.run([sys.executable, "-c", "import can; can.Bus(interface='socketcan', channel='can9')"])
    assert r.returncode != 0 and "No such device" in r.stderr


def test_api_edges(rig, client_bin):
    """Interface names and indices agree (if_nametoindex, SIOCGIFINDEX, SIOCGIFNAME,
    if_indextoname, getsockname); bad names/indices ENODEV; CAN FD refused; frames the bus cannot
    carry EINVAL; an unbound socket ENXIO; no timestamp before a frame ENOENT."""
    r = rig.run([client_bin, "api", "can0"])
    assert r.returncode == 0, r.stderr
    res = {line.split()[0]: line.split()[1:] for line in r.stdout.splitlines()}
    assert res["if_nametoindex_bad"] == ["0", "ENODEV"]
    assert res["indextoname_roundtrip"] == ["1"]
    assert res["siocgifname"] == ["0", "OK"] and res["siocgifname_name"] == ["can0"]
    assert res["siocgifindex_matches"] == ["1"] and res["siocgifindex_bad"] == ["-1", "ENODEV"]
    assert res["so_domain_is_af_can"] == ["1"]
    assert res["write_unbound"] == ["-1", "ENXIO"]
    assert res["bind_bad_ifindex"] == ["-1", "ENODEV"]
    assert res["fd_frames_on"] == ["-1", "EOPNOTSUPP"] and res["fd_frames_off"] == ["0", "OK"]
    assert res["filter_roundtrip"] == ["1"]
    assert res["bind"] == ["0", "OK"]
    assert res["siocgstamp_none"] == ["-1", "ENOENT"]
    for k in ("write_wrong_size", "write_error_frame", "write_len9", "write_sff_id_too_big"):
        assert res[k] == ["-1", "EINVAL"], k
    assert res["getsockname_ifindex_matches"] == ["1"]
    assert res["close"] == ["0", "OK"]
    assert "classical CAN only" in r.stderr


def test_epoll_and_siocgstamp(rig, client_bin):
    """A program waiting in epoll_wait wakes for a frame; SIOCGSTAMPNS after the read gives that
    frame's modelled end of frame (bus time base: the observer's timestamp)."""
    need("cansend")
    waiter = rig.start([client_bin, "epoll", "can0"])
    assert waiter.stdout.readline().strip() == "ready"
    rig.wait_members(rig.base_members + 1)
    assert rig.run(["cansend", "can0", "123#01"]).returncode == 0
    out, err = waiter.communicate(timeout=60)
    assert waiter.returncode == 0, out + err
    _e, _f, ident, size, _s, rc, ns = out.split()
    assert (ident, size, rc) == ("123", "16", "0")
    frame = rig.obs.wait_for(lambda m: m.arbitration_id == 0x123, "the frame")[0]
    assert abs(int(ns) - round(frame.timestamp * 1e9)) <= 2


def test_vectored_and_batched_calls_with_own_messages(rig, client_bin):
    """writev/readv and sendmmsg/recvmmsg reach the bus as write/recvmsg do; with
    CAN_RAW_RECV_OWN_MSGS the socket reads its own frames back, flagged MSG_CONFIRM; a dup of the
    socket stays on the bus after the original is closed; the other members see all three."""
    r = rig.run([client_bin, "vec", "can0"])
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.splitlines() == ["readv 111 16 ABCD", "sendmmsg 2", "recvmmsg 112 own",
                                     "recvmmsg 113 own"]
    Rig._until(lambda: [m.arbitration_id for m in rig.obs.frames] == [0x111, 0x112, 0x113],
               "the three frames on the bus")


def test_bus_off_error_frame_and_enobufs_then_restart(rig, client_bin):
    """The fault set holds the program's controller bus-off: it reads a CAN_ERR_BUSOFF error frame
    and its next write fails with ENOBUFS (a stopped controller's queue); the fault removed, it
    reads CAN_ERR_RESTARTED and writes again."""
    prog = rig.start([client_bin, "busoff", "can0"])
    assert prog.stdout.readline().strip() == "ready"
    rig.wait_members(rig.base_members + 1)
    me = [m for m in rig.members() if m["name"] != "observer"][0]
    rig.ctl.set_faults(bus_off=[f"#{me['id']}"])
    assert prog.stdout.readline().split() == ["error", "20000040"]       # CAN_ERR_BUSOFF
    assert prog.stdout.readline().split() == ["write", "ENOBUFS"]
    rig.ctl.set_faults()
    out, err = prog.communicate(timeout=60)
    assert out.split() == ["error", "20000100", "write", "OK"], out + err   # CAN_ERR_RESTARTED
    rig.obs.wait_for(lambda m: m.arbitration_id == 0x0B1, "the write after the restart")
    assert rig.obs.count(lambda m: m.arbitration_id == 0x0B0) == 0


def test_dying_server_gives_enetdown_not_a_hang(rig, client_bin):
    """The bus server is killed: a program blocked in read() gets ENETDOWN, its next write
    ENETDOWN, poll() reports POLLHUP; candump ends with 'Network is down'; a new program cannot
    bind (ENETDOWN, naming how to start a server)."""
    need("candump", "cansend")
    blocked = rig.start([client_bin, "block", "can0"])
    assert blocked.stdout.readline().strip() == "ready"
    dump = rig.start(["candump", "can0"])
    rig.wait_members(rig.base_members + 2)
    rig.server.kill()
    rig.server.wait(30)
    out, err = blocked.communicate(timeout=60)
    assert "read -1 ENETDOWN" in out and "write -1 ENETDOWN" in out and "POLLHUP" in out, out + err
    _out, err = dump.communicate(timeout=60)
    assert dump.returncode != 0 and "Network is down" in err, err
    r = rig.run(["cansend", "can0", "001#00"])
    assert r.returncode != 0 and "Network is down" in r.stderr
    assert "m03 can-bus --channel" in r.stderr


def test_close_mid_frame_sends_the_queue_kill_drops_it(rig, client_bin):
    """close() right after queueing 8 frames (the first still on the wire): all 8 go out, in
    order, as from a closed SocketCAN socket, none counted lost. SIGKILL right after queueing 10:
    the member is gone; each accepted frame either reached the bus or is counted member_gone."""
    r = rig.run([client_bin, "burst", "can0", "8", "close"])
    assert r.returncode == 0 and r.stdout.split() == ["accepted", "8", "enobufs", "0"], r.stdout
    Rig._until(lambda: rig.obs.count(lambda m: m.arbitration_id == 0x321) == 8, "8 frames")
    assert [m.data[0] for m in rig.obs.frames if m.arbitration_id == 0x321] == list(range(8))
    assert rig.stats()["dropped"].get("member_gone", 0) == 0

    r = rig.run([client_bin, "burst", "can0", "10", "kill"])
    assert r.returncode == -signal.SIGKILL
    assert r.stdout.split() == ["accepted", "10", "enobufs", "0"], r.stdout
    Rig._until(lambda: [m["name"] for m in rig.stats()["members"]] == ["observer"],
               "the killed member to be gone")
    time.sleep(0.1)   # anything it still had on the wire ends within ~0.2 ms
    got = [m.data[0] for m in rig.obs.frames if m.arbitration_id == 0x321][8:]
    gone = rig.stats()["dropped"].get("member_gone", 0)
    assert got == list(range(len(got))) and len(got) + gone == 10, (got, gone)


def test_full_transmit_queue_gives_enobufs(rig, client_bin):
    """200 frames written back to back into a 4-frame transmit queue: ENOBUFS for the ones that
    do not fit, as SocketCAN; exactly the accepted ones reach the bus."""
    r = rig.run([client_bin, "burst", "can0", "200", "close"], M03_CAN_TX_QUEUE_LEN=4)
    assert r.returncode == 0, r.stderr
    _a, accepted, _e, enobufs = r.stdout.split()
    accepted, enobufs = int(accepted), int(enobufs)
    assert accepted + enobufs == 200 and accepted >= 4 and enobufs > 0
    Rig._until(lambda: rig.obs.count(lambda m: m.arbitration_id == 0x321) == accepted,
               f"{accepted} frames")
    assert rig.stats()["dropped"].get("queue_full", 0) == 0     # refused here, never at the server


def test_lockstep_bus_is_refused_clearly(shim_lib):
    need("cansend")
    rig = Rig(shim_lib, clock="lockstep", observer=False)
    try:
        r = rig.run(["cansend", "can0", "001#00"])
        assert r.returncode != 0 and "Operation not supported" in r.stderr
        assert "lockstep clock" in r.stderr and "--clock realtime" in r.stderr
    finally:
        rig.close()


def test_bad_configuration_is_named(rig):
    need("cansend")
    r = rig.run(["cansend", "can0", "001#00"], M03_CAN_MAP="can0")
    assert r.returncode != 0 and "is not ifname=channel" in r.stderr
    r = rig.run(["cansend", "can0", "001#00"], M03_CAN_MAP="can0=bad/name")
    assert r.returncode != 0 and "bad channel name" in r.stderr
    r = rig.run(["cansend", "can0", "001#00"], M03_CAN_TIMESTAMPS="tai")
    assert r.returncode != 0 and "M03_CAN_TIMESTAMPS" in r.stderr


def test_a_transmit_queue_length_the_server_would_refuse_is_the_librarys_error(rig, client_bin):
    """M03_CAN_TX_QUEUE_LEN=0 is refused at socket(), naming it (it meant "the server's
    default", while the server and the python-can interface refuse an explicit 0), as is one
    past the server's largest; unset, the server's default applies."""
    from can_emulator.bus_protocol import MAX_TX_QUEUE_LEN
    for bad in ("0", str(MAX_TX_QUEUE_LEN + 1), "-3", "ten"):
        r = rig.run([client_bin, "burst", "can0", "1", "close"], M03_CAN_TX_QUEUE_LEN=bad)
        assert r.returncode != 0, (bad, r.stdout)
        assert f"M03_CAN_TX_QUEUE_LEN={bad}: an integer 1..{MAX_TX_QUEUE_LEN}" in r.stderr, \
            (bad, r.stderr)
    for good in ("1", str(MAX_TX_QUEUE_LEN), ""):
        r = rig.run([client_bin, "burst", "can0", "1", "close"], M03_CAN_TX_QUEUE_LEN=good)
        assert r.returncode == 0, (good, r.stderr)


def test_the_helper_refuses_what_the_library_refuses(capsys):
    """shim.environment and `m03 socketcan-env` check the numbers as the library does (0 was
    passed on as "the server's default"; 2.5 became 2)."""
    from can_emulator.bus_protocol import MAX_TX_QUEUE_LEN
    for kw, why in (({"tx_queue_len": 0}, "tx_queue_len 0: 1 .. "),
                    ({"tx_queue_len": MAX_TX_QUEUE_LEN + 1}, "tx_queue_len"),
                    ({"tx_queue_len": 2.5}, "tx_queue_len 2.5: a whole number"),
                    ({"busy_poll_us": -1}, "busy_poll_us -1"),
                    ({"spin_us": 10 ** 6}, "spin_us")):
        with pytest.raises(ValueError, match=why):
            shim.environment({"can0": "m03"}, **kw)
    assert shim.environment({"can0": "m03"}, tx_queue_len=4)["M03_CAN_TX_QUEUE_LEN"] == "4"
    assert "M03_CAN_TX_QUEUE_LEN" not in shim.environment({"can0": "m03"})
    assert shim.main(["--tx-queue-len", "0"]) == 2
    assert "tx_queue_len 0" in capsys.readouterr().err


def test_socketcan_env_command(rig, tmp_path):
    """`m03 socketcan-env` prints the variables and runs a program in them; a config file maps
    names too; a bad map is refused with the reason."""
    need("cansend")
    out = subprocess.run([sys.executable, "-m", "can_emulator.shim", "--map",
                          f"can0={rig.channel}"], capture_output=True, text=True, check=True).stdout
    assert f"export M03_CAN_MAP=can0={rig.channel}" in out and "LD_PRELOAD=" in out
    env = {**os.environ, "M03_CAN_DIR": rig.dir}
    r = subprocess.run([sys.executable, "-m", "can_emulator.shim", "--map", f"vcan7={rig.channel}",
                        "--", "cansend", "vcan7", "07A#AA"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rig.obs.wait_for(lambda m: m.arbitration_id == 0x7A, "the frame sent as vcan7")
    cfg = tmp_path / "map.conf"
    cfg.write_text(f"# interfaces\nbench0 = {rig.channel}\n")
    r = subprocess.run(["cansend", "bench0", "07B#BB"], capture_output=True, text=True,
                       env={**rig.env(), "M03_CAN_MAP_FILE": str(cfg)})
    assert r.returncode == 0, r.stderr
    rig.obs.wait_for(lambda m: m.arbitration_id == 0x7B, "the frame sent as bench0")
    r = subprocess.run([sys.executable, "-m", "can_emulator.shim", "--map", "can0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not ifname=channel" in r.stderr


def test_shim_helper_validates_maps():
    assert shim.parse_map("can0=m03, can1 = b2") == {"can0": "m03", "can1": "b2"}
    for bad, why in (("can0", "not ifname=channel"), ("can0=a,can0=b", "mapped twice"),
                     ("ca n0=m03", "bad interface name"), ("can0=a/b", "bad channel name"),
                     ("", "empty")):
        with pytest.raises(ValueError, match=why):
            shim.parse_map(bad)
    with pytest.raises(ValueError, match="'wall' or 'bus'"):
        shim.environment({"can0": "m03"}, timestamps="tai")
    env = shim.environment({"can0": "m03"}, base={"LD_PRELOAD": "/x/other.so"}, busy_poll_us=300)
    assert env["LD_PRELOAD"].endswith(" /x/other.so") and env["M03_CAN_BUSY_POLL_US"] == "300"
