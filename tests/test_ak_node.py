"""The emulated AK80-9's firmware behaviour, each against the documented behaviour of
docs/ak_series_can.md (quoted in the test's docstring), in virtual time (tests/ak_harness.py)."""
from __future__ import annotations

import math

import pytest
from ak_harness import Harness

from can_emulator import ak_protocol as ak
from can_emulator.ak_node import (AkNodeConfig, FirmwareState, ThermalModel, TrapezoidProfile,
                                  can_timeout_seconds)
from can_emulator.tiny_plant import TinyPlant

R = ak.mit_ranges("AK80-9")


def test_reply_per_frame_on_master_id_with_motor_id_in_byte0():
    """'one per accepted frame, 8 bytes: [driver ID, p, v, torque, temperature, error]';
    'BK replies on ID 0 (CAN master) with data[0] = motor ID'."""
    h = Harness(motor_id=5)
    out = h.enter()
    assert len(out) == 1
    msg = out[0]
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc, msg.data[0]) == (0, False, 8, 5)
    rep = ak.unpack_mit_reply(msg.data)
    assert (rep.temperature, rep.error) == (25, 0)
    assert h.node.state == FirmwareState.MOTOR
    for _ in range(3):
        assert len(h.command()) == 1
    assert h.node.stats.replies == 4


def test_rest_mode_replies_but_does_not_move():
    """BK answers every frame to its ID; commands only act in motor mode."""
    h = Harness()
    out = h.command(p=1.0, kp=50, kd=1)
    assert len(out) == 1 and h.node.stats.ignored_in_rest == 1
    h.advance(0.5)
    assert h.plant.q == 0.0 and not h.plant.enabled
    quiet = Harness(reply_in_rest=False)
    assert quiet.command(p=1.0, kp=50) == []


def test_impedance_command_moves_the_motor_and_reply_reports_it():
    """The motor settles where the MIT law balances: kp (p - q) + kd v + t_ff = 0 with the
    *decoded* setpoints; the 12-bit zero of v and t_ff is not exactly zero (2048 of 4095), so the
    rest point sits (kd v + t_ff) / kp = 0.83 mrad past p_des, as on a real motor."""
    h = Harness(watchdog_timeout=None)
    h.enter()
    h.command(p=1.0, kp=20, kd=1.0)
    h.advance(2.0)
    c = ak.unpack_mit_command(ak.pack_mit_command(1.0, 0, 20, 1.0, 0))
    q_rest = c.p_des + (c.kd * c.v_des + c.t_ff) / c.kp
    assert h.plant.q == pytest.approx(q_rest, abs=1e-6)
    rep = ak.unpack_mit_reply(h.command(p=1.0, kp=20, kd=1.0)[0].data)
    assert rep.position == pytest.approx(q_rest, abs=R.p_quantum)


def test_reply_carries_state_from_before_the_command():
    """'BK packs the reply in the receive interrupt before applying the new command'. (The
    firmware's t_ff filter needs ~2 ms to reach 5 N m; an ideal plant without it shows the
    'after' reply's new torque at zero latency.)"""
    h = Harness(watchdog_timeout=None)
    h.enter()
    rep = ak.unpack_mit_reply(h.command(t=5.0)[0].data)
    assert rep.torque == pytest.approx(0.0, abs=R.t_quantum)        # the old (zero) torque
    h.advance(0.002)
    rep = ak.unpack_mit_reply(h.command(t=5.0)[0].data)
    assert rep.torque == pytest.approx(5.0, abs=2 * R.t_quantum)    # (two encodings truncate)
    after = Harness(plant=TinyPlant(tff_filter_cycle=None), watchdog_timeout=None,
                    reply_state="after")
    after.enter()
    rep = ak.unpack_mit_reply(after.command(t=5.0)[0].data)
    assert rep.torque == pytest.approx(5.0, abs=R.t_quantum)
    before = Harness(plant=TinyPlant(tff_filter_cycle=None), watchdog_timeout=None)
    before.enter()
    rep = ak.unpack_mit_reply(before.command(t=5.0)[0].data)
    assert rep.torque == pytest.approx(0.0, abs=R.t_quantum)


def test_processing_latency_delays_the_reply():
    h = Harness(watchdog_timeout=None, processing_latency=300e-6, reply_state="after")
    h.enter()
    h.advance(0.01)
    n = len(h.sent)
    assert h.command(t=10.0) == []                                   # queued, not sent yet
    h.advance(0.0105)
    (msg,) = h.sent[n:]
    assert msg.timestamp == pytest.approx(0.01 + 300e-6)
    # 'after': the reply shows 300 us of acceleration under 10 N m on 5e-3 kg m^2, through the
    # firmware's t_ff filter: 12 cycles of 25 us, each f <- 0.9 f + 0.1 t_ff
    v_expected = sum(10.0 * (1 - 0.9 ** k) for k in range(1, 13)) * 25e-6 / h.plant.inertia
    assert ak.unpack_mit_reply(msg.data).velocity == pytest.approx(v_expected, abs=R.v_quantum)


def test_watchdog_goes_limp_stays_in_motor_mode_and_resumes():
    """BK: after CAN_TIMEOUT cycles without a command (1000 = 25 ms) setpoints and gains go to
    zero; the motor stays in motor mode and resumes on the next command."""
    h = Harness()
    h.enter()
    h.advance(0.001)
    h.command(p=0.5, kp=40, kd=1)
    t_cmd = h.t
    h.advance(t_cmd + 0.0249)
    assert h.plant.kp == pytest.approx(40, abs=0.2) and h.node.stats.watchdog_trips == 0
    h.advance(t_cmd + 0.0251)
    assert (h.plant.kp, h.plant.kd, h.plant.p_des, h.plant.tau_ff) == (0, 0, 0, 0)
    assert h.plant.enabled and h.node.state == FirmwareState.MOTOR
    assert h.node.stats.watchdog_trips == 1
    h.command(p=0.5, kp=40, kd=1)
    assert h.plant.kp == pytest.approx(40, abs=0.2)
    off = Harness(watchdog_timeout=None)
    off.enter()
    off.command(p=0.5, kp=40, kd=1)
    off.advance(5.0)
    assert off.node.stats.watchdog_trips == 0 and off.plant.kp > 0


def test_watchdog_is_reset_by_commands_only():
    """BK's receive handler resets the CAN timeout in the branch that unpacks an ordinary command;
    the special frames (FC/FD/FE) and malformed frames do not feed it."""
    h = Harness()
    h.enter()
    h.command(p=0.5, kp=40, kd=1)
    t_cmd = h.t
    h.advance(t_cmd + 0.020)
    h.enter()                                                   # FC while in motor mode
    h.frame(b"\x80\x00\x80\x00\x00\x00\x08")                       # DLC 7
    h.advance(t_cmd + 0.0251)
    assert h.node.stats.watchdog_trips == 1 and h.plant.kp == 0
    h.command(p=0.5, kp=40, kd=1)                               # a command resumes
    assert h.plant.kp == pytest.approx(40, abs=0.2)


def test_command_in_rest_mode_is_kept_and_acts_on_enter():
    """BK unpacks commands in every state; in rest mode they do not act. With
    remember_last_command, FC then applies the kept command at once (DFKI's 'kick')."""
    h = Harness(watchdog_timeout=None)
    h.command(p=1.0, kp=30)
    h.advance(0.1)
    assert not h.plant.enabled and h.plant.q == 0.0
    h.enter()
    assert h.plant.enabled and h.plant.kp == pytest.approx(30, abs=0.2)
    assert h.plant.p_des == pytest.approx(1.0, abs=1e-3)


def test_watchdog_timeout_from_cycles():
    assert can_timeout_seconds(1000) == 0.025 and can_timeout_seconds(0) is None   # BK default, off
    h = Harness(watchdog_timeout=can_timeout_seconds(200))   # CAN_TIMEOUT = 200 cycles at 40 kHz
    h.enter()
    h.command(kp=10)
    h.advance(0.0049)
    assert h.node.stats.watchdog_trips == 0
    h.advance(0.0051)
    assert h.node.stats.watchdog_trips == 1


def test_zeroing_pause_silence_and_new_zero():
    """'Zeroing (FE) stops communication for about 0.5-1.5 s on real motors'."""
    h = Harness(watchdog_timeout=None, zero_pause=0.8)
    h.plant.q = 2.0                                      # the rotor sits at 2 rad
    h.enter()
    assert h.frame(ak.SET_ZERO) == []
    assert h.node.state == FirmwareState.ZEROING
    h.advance(0.4)
    assert h.command(p=1, kp=10) == [] and h.enter() == []
    assert h.node.stats.dropped_while_zeroing == 2
    h.advance(0.799)
    n = len(h.sent)
    h.advance(0.801)
    (msg,) = h.sent[n:]
    assert msg.timestamp == pytest.approx(0.8)
    assert abs(ak.unpack_mit_reply(msg.data).position) <= R.p_quantum
    assert h.node.state == FirmwareState.MOTOR
    # commands now count from the new zero: p = 0.5 drives the rotor to 2.5 rad physically
    h.command(p=0.5, kp=20, kd=1)
    h.advance(3.0)
    assert h.plant.q == pytest.approx(2.5, abs=1e-3)
    assert ak.unpack_mit_reply(h.command(p=0.5, kp=20, kd=1)[0].data).position == \
        pytest.approx(0.5, abs=2 * R.p_quantum)


@pytest.mark.parametrize("q, expected", [(13.0, 13.0 - 25.0), (-13.0, -13.0 + 25.0), (30.0, 5.0)])
def test_position_wraps_at_the_range_limits(q, expected):
    """'Returned position/velocity wrap at +-max (TCC unwraps by counting crossings).'"""
    h = Harness()
    h.plant.q = q
    rep = ak.unpack_mit_reply(h.enter()[0].data)
    # the firmware keeps the low 16 bits of int((q - min) * 65535 / 25): the period is 25 * 65536/65535
    assert rep.position == pytest.approx(expected, abs=3 * R.p_quantum)


def test_velocity_wraps_and_tcc_unwraps_a_spinning_motor():
    """Spin the motor through several turns past 12.5 rad; TCC's own unwrapping (crossing
    counting in TMotorManager_mit_can.update) recovers the multi-turn angle from our replies."""
    mit_can = pytest.importorskip("TMotorCANControl.mit_can")
    h = Harness(watchdog_timeout=None)
    h.plant.dq = 51.0
    rep = ak.unpack_mit_reply(h.enter()[0].data)
    assert rep.velocity == pytest.approx(51.0 - 100.0, abs=3 * R.v_quantum)
    h.plant.dq = 8.0
    h.plant.damping = 0.0

    class Tcc(mit_can.TMotorManager_mit_can):          # only to skip its CAN_Manager singleton
        def __init__(self):
            self.type, self.ID = "AK80-9", 1
            self._motor_state = mit_can.motor_state(0, 0, 0, 0, 0, 0)
            self._motor_state_async = mit_can.motor_state(0, 0, 0, 0, 0, 0)
            self._command = mit_can.MIT_command(0, 0, 0, 0, 0)
            self._times_past_position_limit = self._times_past_velocity_limit = 0
            self._angle_threshold = mit_can.MIT_Params["AK80-9"]["P_max"] - 2.0
            self._velocity_threshold = mit_can.MIT_Params["AK80-9"]["V_max"] - 2.0
            self._current_threshold = self.TMotor_current_to_qaxis_current(18.0) - 3.0
            self._old_pos, self._old_curr, self._old_vel = None, 0.0, 0.0
            self._entered, self.max_temp, self.csv_file_name = True, 50, None
            self._last_command_time = self._last_update_time = 0.0

        def _send_command(self):
            pass

    tcc = Tcc()
    import time as _time
    for _ in range(400):                                   # 4 s at 100 Hz: 32 rad, past +-12.5 twice
        h.advance(h.t + 0.01)
        rep = ak.unpack_mit_reply(h.command()[0].data)
        st = mit_can.MIT_motor_state(rep.position, rep.velocity, rep.torque, rep.temperature, rep.error)
        tcc._motor_state_async.set_state(st.position, st.velocity, st.current, st.temperature, 0, 0)
        tcc._last_command_time = tcc._last_update_time = _time.time()
        tcc.update()
        assert abs(rep.position) <= 12.5 + R.p_quantum
    assert h.plant.q > 30
    # TCC adds 2 * 12.5 per crossing; the firmware's wrap period is 25 * 65536/65535, so each of
    # the two crossings leaves 25/65535 rad behind: that, and one count of truncation, is all.
    assert abs(tcc.position - (h.plant.q - 2 * 25 / 65535)) <= R.p_quantum


def test_temperature_encodings_and_legacy_reply():
    """'newer manual says degC = byte - 40; TCC reads the raw byte'; 'Older firmware sends 6 bytes'."""
    raw = Harness()
    assert raw.enter()[0].data[6] == 25
    off = Harness(temperature_encoding="offset40")
    assert off.enter()[0].data[6] == 65
    legacy = Harness(reply_length=6)
    msg = legacy.enter()[0]
    assert msg.dlc == 6 and len(msg.data) == 6 and msg.data[0] == 1


def _heated(over_temperature_c=50.0, clear_below_c=40.0, **kw):
    thermal = ThermalModel(thermal_capacitance_j_per_k=2.0, over_temperature_c=over_temperature_c,
                           clear_below_c=clear_below_c)
    # a load that balances the commanded torque keeps the rotor still while current flows
    return Harness(plant=TinyPlant(load_torque=-10.0), thermal=thermal, watchdog_timeout=None, **kw)


def test_thermal_model_over_temperature_fault_at_predicted_time():
    """Error byte 1 = over-temperature (TCC's table). The node's first-order model against its
    closed form: T(t) = T_inf - (T_inf - T_amb) exp(-t / (R_th C)), P = 1.5 R i^2."""
    h = _heated()
    th = h.node.config.thermal
    h.enter()
    h.command(t=10.0)
    i = 10.0 / h.node.config.torque_per_amp
    t_inf = th.ambient_c + 1.5 * th.resistance_ohm * i * i * th.thermal_resistance_k_per_w
    tau = th.thermal_resistance_k_per_w * th.thermal_capacitance_j_per_k
    t_fault = -tau * math.log(1 - (50.0 - 25.0) / (t_inf - 25.0))
    h.advance(t_fault - 0.02)
    assert h.node.error == ak.MitError.NONE
    temp_expected = t_inf - (t_inf - 25.0) * math.exp(-h.t / tau)
    assert h.node.temperature == pytest.approx(temp_expected, abs=0.3)
    h.advance(t_fault + 0.02)
    assert h.node.error == ak.MitError.OVER_TEMPERATURE and h.node.state == FirmwareState.FAULT
    rep = ak.unpack_mit_reply(h.command(t=10.0)[0].data)
    assert rep.error == 1 and rep.temperature >= 50
    assert not h.plant.enabled and h.plant.tau == 0.0           # limp, command ignored
    assert h.node.stats.ignored_in_fault == 1
    # FD clears only once cooled below clear_below_c: 50 -> 40 degC takes tau ln(25/15) s
    h.frame(ak.EXIT_MOTOR_MODE)
    assert h.node.state == FirmwareState.FAULT
    h.advance(h.t + tau * math.log(25 / 15) + 0.1)
    rep = ak.unpack_mit_reply(h.frame(ak.EXIT_MOTOR_MODE)[0].data)
    assert h.node.state == FirmwareState.REST and rep.error == 0


def test_a_nodes_temperature_is_its_thermal_models_steps_exactly():
    """The node steps the stock ThermalModel with its constants (compiled: in C) and any other
    model by that model's own step: either way its temperature is the model's steps, bit for
    bit, at the node's update times and currents."""
    class Slower(ThermalModel):
        def step(self, temperature, current_a, dt):
            return super().step(temperature, current_a, dt / 2)

    for thermal in (ThermalModel(thermal_capacitance_j_per_k=2.0, over_temperature_c=1e9),
                    Slower(thermal_capacitance_j_per_k=2.0, over_temperature_c=1e9)):
        h = Harness(plant=TinyPlant(load_torque=-10.0), thermal=thermal, watchdog_timeout=None)
        h.enter()
        h.command(t=7.3)
        node, temps, expected = h.node, [], []
        for k in range(1, 120):      # (advances shorter than the update period: one at most)
            t0, temp0 = node._thermal_time, node.temperature
            h.advance(k * 0.0073)
            if node._thermal_time != t0:       # an update ran: one step from its last one
                i = node._plant_state()[2] / node.config.torque_per_amp
                expected.append(thermal.step(temp0, i, node._thermal_time - t0))
                temps.append(node.temperature)
        assert len(temps) > 40 and temps == expected and temps[-1] > 27.0


def test_over_current_fault_and_clear():
    """Error byte 2 = over-current (TCC's table)."""
    h = _heated(over_temperature_c=500.0, overcurrent_a=5.0)
    h.enter()
    h.command(t=4.0)                      # 4 / 1.035 = 3.9 A: fine
    h.advance(0.1)
    assert h.node.error == 0
    h.command(t=10.0)                     # 9.7 A > 5 A
    h.advance(0.2)
    assert h.node.error == ak.MitError.OVER_CURRENT
    assert ak.unpack_mit_reply(h.enter()[0].data).error == 2
    h.frame(ak.EXIT_MOTOR_MODE)
    assert h.node.state == FirmwareState.REST and h.node.error == 0
    assert ak.unpack_mit_reply(h.enter()[0].data).error == 0


def test_malformed_and_foreign_frames_are_counted_and_ignored():
    h = Harness(watchdog_timeout=None)
    h.enter()
    assert h.frame(b"\x80\x00\x80\x00\x00\x00\x08") == []                      # DLC 7
    assert h.frame(b"", is_remote_frame=True, dlc=8) == []                      # remote frame
    assert h.frame(ak.pack_mit_command(1, 0, 10, 0, 0), arbitration_id=9) == []  # other motor
    assert h.frame(b"\x00" * 4, arbitration_id=0x101, extended=True) == []      # servo frame
    assert h.frame(b"\x00" * 8, arbitration_id=0, is_error_frame=True) == []
    s = h.node.stats
    assert (s.malformed, s.wrong_mode) == (2, 1)
    assert len(h.command(p=0.1, kp=5)) == 1                                     # still serving


def test_remember_last_command_on_enter():
    """DFKI: 'the motor remembers the last command', re-applied on enter (the 'initial kick')."""
    h = Harness(watchdog_timeout=None)
    h.enter()
    h.command(p=1.0, kp=30)
    h.frame(ak.EXIT_MOTOR_MODE)
    assert not h.plant.enabled
    h.enter()
    assert h.plant.kp == pytest.approx(30, abs=0.2)
    fresh = Harness(watchdog_timeout=None, remember_last_command=False)
    fresh.enter()
    fresh.command(p=1.0, kp=30)
    fresh.frame(ak.EXIT_MOTOR_MODE)
    fresh.enter()
    assert fresh.plant.kp == 0


def test_firmware_ranges_change_the_decoding():
    h = Harness(watchdog_timeout=None, ranges="AK80-9-DFKI-V1.1")
    h.enter()
    h.frame(ak.pack_mit_command(0, 20.0, 0, 2.0, 0, "AK80-9-DFKI-V1.1"))
    assert h.plant.v_des == pytest.approx(20.0, abs=0.02)
    h.plant.dq = 23.0                                 # past the V1.1 limit of 22.5 -> wraps
    rep = ak.unpack_mit_reply(h.frame(ak.pack_mit_command(0, 0, 0, 0, 0, "AK80-9-DFKI-V1.1"))[0].data,
                              "AK80-9-DFKI-V1.1")
    assert rep.velocity == pytest.approx(23.0 - 45.0, abs=0.05)


def test_config_errors_are_named():
    with pytest.raises(ValueError, match="reply_length"):
        AkNodeConfig(reply_length=7)
    with pytest.raises(ValueError, match="unknown MIT range set"):
        AkNodeConfig(ranges="AK99")
    with pytest.raises(ValueError, match="reply_id"):
        AkNodeConfig(motor_id=0)
    # the thermal model's constants: finite numbers, the thermal resistance and capacitance
    # positive (else the update divides by zero mid-run, or fails on a text value there)
    for kw, why in ((dict(thermal_capacitance_j_per_k=0.0), "capacitance_j_per_k must be > 0"),
                    (dict(thermal_resistance_k_per_w=-1.5), "resistance_k_per_w must be > 0"),
                    (dict(ambient_c="25"), "ambient_c = '25' is not a finite number"),
                    (dict(over_temperature_c=float("nan")), "over_temperature_c = nan"),
                    (dict(resistance_ohm=-0.1), "resistance_ohm must be >= 0")):
        with pytest.raises(ValueError, match=why):
            AkNodeConfig(thermal=ThermalModel(**kw))


# --- servo mode ---------------------------------------------------------------------------------

def servo(**kw):
    kw.setdefault("servo_watchdog_timeout", None)
    return Harness(mode="servo", **kw)


def statuses(h, since=0):
    return [ak.unpack_servo_status(m.arbitration_id, m.data) for m in h.sent[since:] if m.is_extended_id]


def test_servo_status_frames_at_configured_rate():
    """Status frame on extended ID 0x2900 | id (MAN), at a configurable rate."""
    h = servo(motor_id=3, servo_status_period=0.01)
    h.advance(1.0)
    msgs = [m for m in h.sent if m.is_extended_id]
    assert all(m.arbitration_id == 0x2903 and m.dlc == 8 for m in msgs)
    assert len(msgs) == 100
    gaps = {round(b.timestamp - a.timestamp, 9) for a, b in zip(msgs, msgs[1:])}
    assert gaps == {0.01}
    assert statuses(h)[0].temperature == 25


def test_servo_ignores_mit_frames():
    """'A motor in servo mode ignores MIT frames and vice versa.'"""
    h = servo()
    assert h.enter() == [] and h.command(p=1, kp=10) == []
    assert h.node.stats.wrong_mode == 2


def test_servo_current_mode_accelerates_by_kt_gr():
    h = servo(servo_status_period=0.01)
    h.plant.damping = 0.0
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT, 1, 2.0)
    h.frame(data, arbitration_id=arb, extended=True)
    h.advance(0.1)
    tau = 2.0 * 0.115 * 9
    # the firmware's t_ff filter (0.9/0.1 per 25 us) costs a step 9 cycles of impulse
    assert h.plant.dq == pytest.approx(tau / h.plant.inertia * (0.1 - 9 * 25e-6), rel=1e-6)
    st = statuses(h)[-1]
    assert st.current_a == pytest.approx(2.0, abs=0.01)
    assert st.speed_erpm == pytest.approx(ak.erpm_from_output_speed(h.plant.dq), abs=60)


def test_servo_duty_mode_no_load_speed():
    """Duty d on an ideal bridge: no-load speed d V / (Kt GR) (back-EMF balances the supply)."""
    h = servo()
    h.plant.damping = 0.0
    arb, data = ak.pack_servo_command(ak.ServoMode.DUTY, 1, 0.05)
    h.frame(data, arbitration_id=arb, extended=True)
    h.advance(1.0)
    assert h.plant.dq == pytest.approx(0.05 * 48.0 / (0.115 * 9), rel=1e-3)


def test_servo_speed_mode():
    h = servo()
    h.plant.damping = 0.0
    erpm = ak.erpm_from_output_speed(3.0)
    arb, data = ak.pack_servo_command(ak.ServoMode.RPM, 1, erpm)
    h.frame(data, arbitration_id=arb, extended=True)
    h.advance(1.0)
    assert h.plant.dq == pytest.approx(3.0, rel=2e-3)


def test_servo_position_speed_profile_timing():
    """Position+speed: trapezoid at the commanded speed and acceleration; it arrives after
    v/a + d/v (the rest-to-rest trapezoid's duration)."""
    h = servo(servo_position_kp=200.0, servo_position_kd=3.0, servo_status_period=0.005)
    v_erpm, a_erpm = 6000.0, 20000.0
    v, a = ak.output_speed_from_erpm(v_erpm), ak.output_speed_from_erpm(a_erpm)
    arb, data = ak.pack_servo_command(ak.ServoMode.POSITION_SPEED, 1, 90.0, v_erpm, a_erpm)
    h.frame(data, arbitration_id=arb, extended=True)
    dist = math.radians(90.0)
    t_arrive = v / a + dist / v
    h.advance(t_arrive * 0.5)
    assert h.plant.v_des == pytest.approx(v, rel=1e-6)           # cruising at the speed limit
    h.advance(t_arrive + 0.5)
    assert h.plant.q == pytest.approx(dist, abs=2e-3)
    st = statuses(h)[-1]
    assert st.position_deg == pytest.approx(90.0, abs=0.15)
    prof = TrapezoidProfile(0.0, dist, v, a, 0.0)
    assert prof.t_end == pytest.approx(t_arrive)


def test_servo_position_mode_uses_default_profile_and_set_origin():
    h = servo()
    arb, data = ak.pack_servo_command(ak.ServoMode.POSITION, 1, -30.0)
    h.frame(data, arbitration_id=arb, extended=True)
    v = ak.output_speed_from_erpm(12000.0)
    a = ak.output_speed_from_erpm(40000.0)
    dist = math.radians(30)
    assert dist < v * v / a                                # too short to cruise: a triangle
    assert h.node._profile.t_end == pytest.approx(2 * math.sqrt(dist / a))
    h.advance(2.0)
    assert h.plant.q == pytest.approx(math.radians(-30.0), abs=3e-3)
    arb, data = ak.pack_servo_command(ak.ServoMode.SET_ORIGIN, 1, 0)
    h.frame(data, arbitration_id=arb, extended=True)
    n = len(h.sent)
    h.advance(2.1)
    assert abs(statuses(h, n)[-1].position_deg) <= 0.15


def test_servo_malformed_frames_counted():
    h = servo()
    h.frame(b"\x00\x01", arbitration_id=0x101, extended=True)          # current needs 4 bytes
    h.frame(b"\x00" * 4, arbitration_id=0x1101, extended=True)         # unknown packet: foreign
    assert h.node.stats.malformed == 1


def test_injected_fault_is_reported_and_cleared_by_exit():
    h = Harness(watchdog_timeout=None)
    h.enter()
    h.command(p=0.2, kp=20)
    h.node.inject_fault(ak.MitError.ENCODER)
    rep = ak.unpack_mit_reply(h.command(p=0.2, kp=20)[0].data)
    assert rep.error == 5 and not h.plant.enabled
    h.frame(ak.EXIT_MOTOR_MODE)
    assert ak.unpack_mit_reply(h.enter()[0].data).error == 0


def test_servo_commands_clamp_to_the_manual_limits():
    h = servo()
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT, 1, 500.0)
    h.frame(data, arbitration_id=arb, extended=True)
    assert h.plant.tau_ff == pytest.approx(60.0 * 0.115 * 9)
    h.plant.advance_to(0.001)          # through the t_ff filter (before the over-current check)
    assert h.plant.tau == pytest.approx(18.0)                  # and the motor's torque limit
    arb, data = ak.pack_servo_command(ak.ServoMode.RPM, 1, -2_000_000)
    h.frame(data, arbitration_id=arb, extended=True)
    assert h.plant.v_des == pytest.approx(ak.output_speed_from_erpm(-100000.0))


def test_servo_fault_is_reported_and_cleared_by_the_next_command():
    """Servo status carries the error byte (MAN); with no FD frame in servo mode, the next
    command clears a fault once its cause is gone (over-temperature only after cooling)."""
    h = servo(servo_status_period=0.01)
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT, 1, 2.0)
    h.frame(data, arbitration_id=arb, extended=True)
    h.node.inject_fault(ak.MitError.ENCODER)
    h.advance(0.02)
    assert statuses(h)[-1].error == 5 and not h.plant.enabled
    h.frame(data, arbitration_id=arb, extended=True)
    n = len(h.sent)
    h.advance(0.04)
    assert statuses(h, n)[-1].error == 0 and h.plant.enabled and h.plant.tau_ff > 0
    h.node.temperature = 90.0                              # hot: over-temperature at the next check
    h.advance(0.06)
    assert h.node.error == ak.MitError.OVER_TEMPERATURE
    h.frame(data, arbitration_id=arb, extended=True)       # still hot: ignored
    assert h.node.error == ak.MitError.OVER_TEMPERATURE and h.node.stats.ignored_in_fault == 1
    h.node.temperature = 60.0                              # cooled below clear_below_c (70)
    h.frame(data, arbitration_id=arb, extended=True)
    assert h.node.error == 0 and h.node.state == FirmwareState.MOTOR


def test_servo_watchdog_releases_the_motor_after_its_timeout():
    h = servo(servo_watchdog_timeout=0.5)
    arb, data = ak.pack_servo_command(ak.ServoMode.CURRENT, 1, 2.0)
    h.frame(data, arbitration_id=arb, extended=True)
    h.advance(0.499)
    assert h.plant.tau_ff > 0
    h.advance(0.501)
    assert h.plant.tau_ff == 0 and h.node.stats.watchdog_trips == 1


@pytest.mark.parametrize("mode", ["mit", "servo"])
def test_random_frames_never_crash_the_node(mode):
    """5000 random frames (IDs near ours, any DLC, remote, extended): no exception, and the
    documented accounting holds: in MIT mode exactly one reply per accepted frame (the FE reply
    comes after its pause); in servo mode every frame to us is applied or counted as dropped."""
    import random
    rng = random.Random(1)
    h = Harness(mode=mode, motor_id=3, zero_pause=0.1)
    for k in range(5000):
        ext = rng.random() < 0.5
        arb = (rng.randrange(0, 8) << 8 | rng.choice([3, 3, 4])) if ext else rng.choice([0, 2, 3, 3, 4])
        n = rng.randrange(0, 9)
        data = bytes(rng.randrange(256) for _ in range(n))
        if rng.random() < 0.05:
            data = ak.ENTER_MOTOR_MODE if rng.random() < 0.5 else ak.SET_ZERO
        h.frame(data, arbitration_id=arb, extended=ext, is_remote_frame=rng.random() < 0.02,
                dlc=len(data))
        h.advance(h.t + rng.choice([0.0, 1e-4, 1e-3, 0.03]))
    h.advance(h.t + 1.0)                      # let a last zeroing finish
    s = h.node.stats
    assert s.received > 500 and s.malformed > 0
    if mode == "mit":
        replies = sum(1 for m in h.sent if not m.is_extended_id)
        assert s.dropped_while_zeroing > 0 and s.commands > 0
        assert replies == s.replies == s.received - s.malformed - s.dropped_while_zeroing
    else:
        assert s.received == s.commands + s.malformed + s.ignored_in_fault
        assert s.wrong_mode > 0


def test_handle_frame_equals_handle_of_the_same_message():
    """The master's path (AkNode.handle_frame: struct can_frame ID with its flags, data bytes)
    against handle(can.Message) on a twin node: the same frames out, the same counters and state
    for a random mix of commands, special frames, remote frames, wrong lengths, servo-mode and
    foreign extended frames, other IDs and error frames."""
    import random

    import can

    from can_emulator.can_frame import CAN_EFF_FLAG, CAN_ERR_FLAG, CAN_RTR_FLAG
    rng = random.Random(5)
    a, b = Harness(motor_id=3), Harness(motor_id=3)
    for k in range(600):
        kind = rng.randrange(9)
        ident, ext, rtr, err = 3, False, False, False
        data = ak.pack_mit_command(rng.uniform(-1, 1), 0.0, rng.uniform(0, 50), 1.0, 0.0, R)
        if kind == 1:
            data = rng.choice([ak.ENTER_MOTOR_MODE] * 4 + [ak.EXIT_MOTOR_MODE, ak.SET_ZERO])
        elif kind == 2:
            rtr, data = True, b""
        elif kind == 3:
            data = data[:rng.randrange(8)]
        elif kind == 4:
            ident, ext = (rng.choice([0, 1, 2, 3, 4, 5, 6]) << 8) | 3, True     # servo packets
        elif kind == 5:
            ident, ext = rng.randrange(1 << 29), True
        elif kind == 6:
            ident = rng.choice([1, 2, 4, 0x7FF])
        elif kind == 7:
            err = True
        a.t = b.t = k * 1e-3
        n = len(b.sent)
        a.node.handle(can.Message(arbitration_id=ident, data=data, is_extended_id=ext,
                                  is_remote_frame=rtr, is_error_frame=err,
                                  dlc=8 if rtr else len(data)), a.t)
        can_id = (ident | (CAN_EFF_FLAG if ext else 0) | (CAN_RTR_FLAG if rtr else 0)
                  | (CAN_ERR_FLAG if err else 0))
        b.node.handle_frame(can_id, bytes(8) if rtr else data, b.t)
        assert [(m.arbitration_id, bytes(m.data)) for m in a.sent[n:]] == \
            [(m.arbitration_id, bytes(m.data)) for m in b.sent[n:]], k
        assert a.node.stats.as_dict() == b.node.stats.as_dict(), k
        assert (a.node.state, a.node.error) == (b.node.state, b.node.error), k
        a.advance(a.t + 5e-4)
        b.advance(b.t + 5e-4)
    st = a.node.stats.as_dict()
    assert min(st["commands"], st["wrong_mode"], st["malformed"]) > 10, st


def test_a_refused_send_frame_counts_as_a_send_error():
    """The master's send_frame returns False for a frame the bus refused (full queue,
    bus-off): the node counts it in send_errors, as a send that raised can.CanError."""
    refused = []
    h = Harness(motor_id=2)
    h.node.attach(h._capture, lambda arb, data, ext: refused.append((arb, data)) and False)
    h.enter()
    h.command(p=0.5, kp=10)
    assert len(refused) == 2 and h.sent == []
    assert h.node.stats.send_errors == 2
