"""python-can's own tools on our bus (logger records, player replays, viewer shows), the
auto-started server's lifetime, and the `m03 can-bus` command."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can
import pytest

from can_bus_helpers import env_with_socket_dir, msg

FRAMES = [msg(0x001, bytes.fromhex("8000800000000800")), msg(0x123, b"\xde\xad\xbe\xef"),
          msg(0x1ABCDE, b"", extended=True), msg(0x7FF, bytes(range(8))),
          can.Message(arbitration_id=0x55, is_extended_id=False, is_remote_frame=True, dlc=4)]


@pytest.fixture
def sockdir(monkeypatch):
    d = tempfile.mkdtemp(prefix="m03tools-")
    monkeypatch.setenv("M03_CAN_DIR", d)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def channel() -> str:
    return "c" + uuid.uuid4().hex[:8]


def wait_for(pred, timeout=15.0, what="condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def same(a: can.Message, b: can.Message) -> bool:
    """Equal frames; a remote frame's DLC is not compared: python-can's candump writer stores
    remote frames as ``ID#R`` without their DLC."""
    def key(m):
        return (m.arbitration_id, m.is_extended_id, m.is_remote_frame,
                None if m.is_remote_frame else m.dlc, bytes(m.data))
    return key(a) == key(b)


def _sigint_default():
    """In the child: SIGINT back to its default, so Python turns it into KeyboardInterrupt even
    when the test runs as a background job (which starts with SIGINT ignored, inherited)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_can_logger_records_from_our_bus(sockdir, tmp_path):
    ch = channel()
    out = tmp_path / "x.log"
    # lockstep, so that the server can tell when the logger has taken every frame: it then
    # waits in recv() with nothing left for it (member info "waiting")
    bus = can.Bus(interface="can_emulator", channel=ch, clock="lockstep")
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "can_emulator", "-c", ch,
                               "-f", str(out)], env=env_with_socket_dir(sockdir),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              preexec_fn=_sigint_default)
    try:
        bus.wait_for_members(2, timeout=60)
        for m in FRAMES:
            bus.send(m)
        bus.clock.sleep(0.01)  # virtual time: every frame goes out and reaches the logger

        def logger_took_all():
            info = [m for m in bus.members() if m["pid"] == logger.pid]
            return bool(info) and info[0]["rx_frames"] == len(FRAMES) and info[0]["waiting"]
        wait_for(logger_took_all, timeout=60, what="the logger to take every frame")
        logger.send_signal(signal.SIGINT)
        assert logger.wait(30) == 0, logger.stdout.read().decode()
    finally:
        bus.shutdown()
        if logger.poll() is None:
            logger.kill()
            logger.wait()
    recorded = list(can.LogReader(str(out)))
    assert len(recorded) == len(FRAMES)
    assert all(same(a, b) for a, b in zip(recorded, FRAMES))
    # timestamps are bus times, increasing
    assert [m.timestamp for m in recorded] == sorted(m.timestamp for m in recorded)


def test_can_player_replays_onto_our_bus(sockdir, tmp_path):
    ch = channel()
    src = tmp_path / "in.log"
    with can.Logger(str(src)) as writer:
        for i, m in enumerate(FRAMES):
            m.timestamp = 100.0 + 0.01 * i
            m.channel = "vcan0"
            writer(m)
    rx = can.Bus(interface="can_emulator", channel=ch)
    try:
        player = subprocess.run([sys.executable, "-m", "can.player", "-i", "can_emulator", "-c", ch,
                                 str(src)], env=env_with_socket_dir(sockdir), capture_output=True,
                                timeout=60)
        assert player.returncode == 0, player.stderr.decode()
        got = []
        while (m := rx.recv(0.5)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
    assert len(got) == len(FRAMES)
    assert all(same(a, b) for a, b in zip(got, FRAMES))
    gaps = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert all(g > 0 for g in gaps)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed")
def test_can_viewer_shows_our_traffic(sockdir):
    ch = channel()
    session = f"m03view{uuid.uuid4().hex[:6]}"
    cmd = f"M03_CAN_DIR={sockdir} {sys.executable} -m can.viewer -i can_emulator -c {ch}"
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "160", "-y", "40", cmd],
                   check=True)
    bus = can.Bus(interface="can_emulator", channel=ch)
    try:
        bus.wait_for_members(2)
        bus.send(msg(0x123, b"\xde\xad\xbe\xef"))

        def shown():
            pane = subprocess.run(["tmux", "capture-pane", "-p", "-t", session],
                                  capture_output=True, text=True).stdout
            return "0x123" in pane and "DE AD BE EF" in pane.upper()
        wait_for(shown, what="can.viewer to show the frame")
    finally:
        bus.shutdown()
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)


def test_autostarted_server_exits_after_last_member(sockdir):
    ch = channel()
    bus = can.Bus(interface="can_emulator", channel=ch, idle_exit=0.5)
    sock = Path(sockdir) / f"{ch}.sock"
    assert sock.exists() and (sock.stat().st_mode & 0o777) == 0o600
    assert (Path(sockdir).stat().st_mode & 0o777) == 0o700
    assert {"interface": "can_emulator", "channel": ch} in \
        can.detect_available_configs(interfaces=["can_emulator"])
    bus.shutdown()
    wait_for(lambda: not sock.exists(), timeout=10, what="the idle server to exit")


def test_discovery_lists_live_servers_only(sockdir):
    """A killed server leaves its socket file; channel discovery must not offer it."""
    import socket as _socket
    stale = Path(sockdir) / "stale.sock"
    s = _socket.socket(_socket.AF_UNIX, _socket.SOCK_SEQPACKET)
    s.bind(str(stale))
    s.close()                      # the file stays, nobody listens: what a SIGKILL leaves
    ch = channel()
    bus = can.Bus(interface="can_emulator", channel=ch, idle_exit=0.5)
    try:
        found = can.detect_available_configs(interfaces=["can_emulator"])
        assert stale.exists()
        assert {"interface": "can_emulator", "channel": ch} in found
        assert {"interface": "can_emulator", "channel": "stale"} not in found
    finally:
        bus.shutdown()


def test_no_server_and_no_autostart_is_a_clear_error(sockdir):
    with pytest.raises(can.CanInitializationError, match="m03 can-bus"):
        can.Bus(interface="can_emulator", channel=channel(), autostart=False)


def test_m03_can_bus_command(sockdir, tmp_path):
    ch = channel()
    stats = tmp_path / "stats.json"
    m03 = Path(sys.executable).with_name("m03")
    server = subprocess.Popen([str(m03), "can-bus", "--channel", ch, "--clock", "lockstep",
                               "--bitrate", "500000", "--stats-json", str(stats)],
                              env=env_with_socket_dir(sockdir))
    sock = Path(sockdir) / f"{ch}.sock"
    try:
        wait_for(sock.exists, what="m03 can-bus to listen")
        bus = can.Bus(interface="can_emulator", channel=ch, autostart=False)
        assert bus.server_config["clock"] == "lockstep" and bus.bitrate == 500_000
        with pytest.raises(can.CanInitializationError, match="realtime|lockstep"):
            can.Bus(interface="can_emulator", channel=ch, clock="realtime", autostart=False)
        with pytest.raises(can.CanInitializationError, match="1000000"):
            can.Bus(interface="can_emulator", channel=ch, bitrate=1_000_000, autostart=False)
        bus.send(msg(0x1, b"\x00"))
        bus.clock.sleep(0.001)
        bus.shutdown()
        # a second server on the same channel is refused, naming the channel
        dup = subprocess.run([str(m03), "can-bus", "--channel", ch], capture_output=True,
                             text=True, env=env_with_socket_dir(sockdir), timeout=30)
        assert dup.returncode == 2 and "already runs" in dup.stderr
    finally:
        server.send_signal(signal.SIGTERM)
        assert server.wait(20) == 0
    assert not sock.exists()
    s = json.loads(stats.read_text())
    assert s["frames"] == 1 and s["bitrate"] == 500_000 and s["clock"] == "lockstep"


def test_m03_can_bus_rejects_bad_arguments(sockdir):
    m03 = Path(sys.executable).with_name("m03")
    r = subprocess.run([str(m03), "can-bus", "--channel", "bad/name"], capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "channel" in r.stderr
    r = subprocess.run([str(m03), "can-bus", "--channel", "x", "--faults", '{"loss": 7}'],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "probability" in r.stderr
    assert os.listdir(sockdir) == [] or all(not p.endswith(".sock") for p in os.listdir(sockdir))


def test_socket_directory_of_another_user_or_writable_by_others_is_refused(tmp_path, monkeypatch):
    """A pre-created socket directory that others may write to (or that another user owns) could
    hold a planted socket: members and servers refuse it, naming it."""
    from can_emulator import bus_protocol as bp
    d = tmp_path / "shared"
    d.mkdir(mode=0o700)
    d.chmod(0o777)
    monkeypatch.setenv("M03_CAN_DIR", str(d))
    with pytest.raises(PermissionError, match="writable by other users"):
        bp.socket_dir()
    with pytest.raises(can.CanInitializationError, match=str(d)):
        can.Bus(interface="can_emulator", channel=channel(), autostart=False)
    d.chmod(0o700)
    assert bp.socket_dir() == d
    monkeypatch.setattr(os, "getuid", lambda: 12345)         # as if another user owned it
    with pytest.raises(PermissionError, match="belongs to uid"):
        bp.socket_dir()
