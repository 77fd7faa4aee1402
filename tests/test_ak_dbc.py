"""m03.dbc against real traffic: frames recorded (candump .log, python-can's Logger) from the
emulated motors and sensors on a python-can virtual bus, decoded by cantools with the committed
DBC and by the codec; every signal must agree."""
from __future__ import annotations

import math
import random
import subprocess
import sys
import time
import uuid

import can
import cantools
import pytest

from can_emulator import ak_protocol as ak
from can_emulator import sensor_nodes as sn
from can_emulator.ak_node import AkNode, AkNodeConfig
from can_emulator.dbc import DBC_PATH, build_database
from can_emulator.node_runner import NodeRunner
from can_emulator.tiny_plant import TinyPlant


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH))


def test_committed_dbc_is_current(db):
    fresh = cantools.database.load_string(build_database().as_dbc_string())

    def layout(d):
        return sorted((m.name, m.frame_id, m.is_extended_frame, m.length,
                       tuple((s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset,
                              dict(s.choices or {}))
                             for s in m.signals)) for m in d.messages)
    assert layout(db) == layout(fresh), "m03.dbc is stale: run python -m can_emulator.dbc"


def _record_traffic(path):
    ch = f"dbc-{uuid.uuid4().hex[:8]}"
    node_bus, client, rec = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    logger = can.Logger(str(path))
    replies = []                 # 8-byte MIT replies seen by the recorder: wait for all of them

    def count(m):
        if not m.is_extended_id and m.arbitration_id == 0 and m.dlc == 8:
            replies.append(1)
    notifier = can.Notifier(rec, [logger, count])
    mit_nodes = [AkNode(AkNodeConfig(motor_id=i, watchdog_timeout=None), TinyPlant()) for i in range(1, 5)]
    legacy = AkNode(AkNodeConfig(motor_id=5, reply_length=6, watchdog_timeout=None), TinyPlant())
    servo = AkNode(AkNodeConfig(motor_id=6, mode="servo", servo_status_period=0.01), TinyPlant())
    sensors = [sn.JointEncoderNode(j, lambda t, k=k: 2.5 * math.sin(3 * t + k), period=0.01)
               for k, j in enumerate(sn.ENCODER_IDS)]
    sensors.append(sn.ImuNode(lambda t: (0.2 * math.sin(t), -1.5, 3.0 * math.cos(t), -9.81), period=0.01))
    runner = NodeRunner(node_bus, mit_nodes + [legacy, servo] + sensors).start()
    rng = random.Random(5)
    try:
        for i in (1, 2, 3, 4, 5):
            client.send(can.Message(arbitration_id=i, data=ak.ENTER_MOTOR_MODE, is_extended_id=False))
        for _ in range(25):
            for i in (1, 2, 3, 4, 5):
                data = ak.pack_mit_command(rng.uniform(-3, 3), rng.uniform(-5, 5), rng.uniform(0, 50),
                                           rng.uniform(0, 2), rng.uniform(-2, 2))
                client.send(can.Message(arbitration_id=i, data=data, is_extended_id=False))
            time.sleep(0.004)
        M = ak.ServoMode
        for mode, args in [(M.DUTY, (0.02,)), (M.CURRENT, (-1.5,)), (M.CURRENT_BRAKE, (2.0,)),
                           (M.RPM, (-2500,)), (M.POSITION, (45.5,)), (M.SET_ORIGIN, (0,)),
                           (M.POSITION_SPEED, (-20.0, 8000, 30000))]:
            arb, data = ak.pack_servo_command(mode, 6, *args)
            client.send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))
            time.sleep(0.03)
        # every MIT node answers its enter and its 25 commands (4 x 26): wait for them rather
        # than for a fixed time, so a loaded machine records the same traffic
        deadline = time.monotonic() + 20.0
        while len(replies) < 4 * 26 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        runner.stop()
        time.sleep(0.05)
        notifier.stop()
        logger.stop()
        for b in (node_bus, client, rec):
            b.shutdown()


@pytest.fixture(scope="module")
def traffic_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("traffic") / "traffic.log"
    _record_traffic(path)
    return path


def test_cantools_command_line_decodes_the_candump_log(traffic_log):
    """The tool-chain a user would use: candump log | python -m cantools decode m03.dbc.
    (cantools' CLI does not mark 8-digit candump IDs as extended, so servo frames show as unknown
    there; the API test below covers them.)"""
    res = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                         input=traffic_log.read_text(), capture_output=True, text=True, check=True)
    lines = res.stdout.splitlines()
    frames = list(can.LogReader(str(traffic_log)))
    # (its CLI also rejects the 6-byte legacy replies as "wrong data size": 8-byte ones counted)
    n_replies = sum(1 for m in frames if not m.is_extended_id and m.arbitration_id == 0 and m.dlc == 8)
    assert sum(":: MIT_REPLY(" in ln for ln in lines) == n_replies > 100
    assert any(":: MIT_CMD_3(p_des:" in ln for ln in lines)
    assert any(":: ENCODER_KNEE_L(angle:" in ln for ln in lines)


def test_dbc_decodes_recorded_traffic_like_the_codec(db, traffic_log):
    frames = list(can.LogReader(str(traffic_log)))
    seen = set()
    for msg in frames:
        data = bytes(msg.data)
        if msg.is_extended_id:
            dec = db.decode_message(msg.arbitration_id, data, force_extended_id=True,
                                    decode_choices=False)
            mode, node = ak.split_servo_id(msg.arbitration_id)
            if mode == ak.SERVO_STATUS:
                st = ak.unpack_servo_status(msg.arbitration_id, data)
                ours = {"position": st.position_deg, "speed": st.speed_erpm, "current": st.current_a,
                        "temperature": st.temperature, "error": st.error}
            else:
                cmd = ak.unpack_servo_command(msg.arbitration_id, data)
                key = {ak.ServoMode.DUTY: "duty", ak.ServoMode.CURRENT: "current",
                       ak.ServoMode.CURRENT_BRAKE: "brake_current", ak.ServoMode.RPM: "speed",
                       ak.ServoMode.POSITION: "position", ak.ServoMode.SET_ORIGIN: "origin_mode",
                       ak.ServoMode.POSITION_SPEED: "position"}[cmd.mode]
                ours = {key: cmd.value}
                if cmd.mode == ak.ServoMode.POSITION_SPEED:
                    ours.update(speed=cmd.speed_erpm, acceleration=cmd.accel_erpm_s)
        elif msg.arbitration_id == ak.MASTER_ID:
            dec = db.decode_message(0, data, allow_truncated=True, decode_choices=False)
            rep = ak.unpack_mit_reply(data)
            ours = {"motor_id": rep.motor_id, "position": rep.position, "velocity": rep.velocity,
                    "torque": rep.torque}
            if len(data) == 8:
                ours.update(temperature=rep.temperature, error=rep.error)
            else:
                seen.add("legacy reply")
        elif msg.arbitration_id in sn.ENCODER_IDS.values() or msg.arbitration_id in (
                sn.IMU_ORIENTATION_ID, sn.IMU_ACCEL_ID):
            dec = db.decode_message(msg.arbitration_id, data)
            reading = sn.unpack_sensor(msg.arbitration_id, data)
            assert reading.crc_ok
            ours = dict(reading.values, counter=reading.counter)
        else:
            if ak.parse_special(data) is not None:
                seen.add("special")
                continue
            dec = db.decode_message(msg.arbitration_id, data)
            c = ak.unpack_mit_command(data)
            ours = {"p_des": c.p_des, "v_des": c.v_des, "kp": c.kp, "kd": c.kd, "t_ff": c.t_ff}
        seen.add(db.get_message_by_frame_id(msg.arbitration_id, force_extended_id=msg.is_extended_id).name)
        for name, value in ours.items():
            assert dec[name] == pytest.approx(value, rel=1e-9, abs=1e-9), (msg, name)
    expected = ({f"MIT_CMD_{i}" for i in range(1, 6)} | {"MIT_REPLY", "SERVO_STATUS_6", "special",
                "legacy reply", "IMU_ORIENTATION", "IMU_ACCEL"}
                | {f"SERVO_{m.name}_6" for m in ak.ServoMode}
                | {f"ENCODER_{j.upper()}" for j in sn.ENCODER_IDS})
    assert expected <= seen, expected - seen
    assert len(frames) > 300
