"""The fixed-rate control loop of ``python -m m03_ctrl``.

Each tick k at t_k = t0 + k * period on the bus clock (an absolute grid: no drift): drain every
frame received (``bus.recv(timeout=0)`` until None) into the motor and sensor states, count the
motors that did not answer the previous period's command, compute, send the N commands, write
the log row, sleep on the clock until t_{k+1}. One wake-up per period, no blocking receive
inside a period (the lockstep co-simulation's speed depends on it).

Safety (documented in m03_ctrl/README.md):
- a motor silent for more than ``missing_limit`` consecutive periods, or a motor fault (error
  byte != 0, with ``on_fault = "safe"``), starts the SAFE action: every motor is held at its
  position at that moment with the config's ``gains.safe`` (v_des = 0, t_ff = 0; kp = 0 makes
  it damping only) for ``safe_time`` seconds, then the controller exits motor mode and ends
  with exit code 4 (missing) or 5 (fault);
- a faulted motor is commanded limp (all zero) from the reply that reports the fault on.
- SIGTERM / SIGINT: the loop ends at the next tick, motor mode is exited, exit code 128 + signal.
"""
from __future__ import annotations

import gc
import json
import math
import operator
import signal
import sys
import threading
import time
import traceback

import can

from can_emulator import ak_protocol as ak

from .control import ControlOutput, JointMap, RobotState
from .log import TickLog
from .mit_client import LIMP, MitClient
from .sensors import SensorReader

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_NO_MOTOR, EXIT_MISSING, EXIT_FAULT = 0, 1, 2, 3, 4, 5
EXIT_CODES = {
    EXIT_OK: "ran to the end (duration or task end), exited motor mode",
    EXIT_ERROR: "bus failure (cannot open, bus gone) or an unexpected error",
    EXIT_USAGE: "bad command line or config file (one-line error on stderr)",
    EXIT_NO_MOTOR: "a motor did not answer entering motor mode (named on stderr)",
    EXIT_MISSING: "a motor stopped answering for more than --missing-limit periods: safe stop",
    EXIT_FAULT: "a motor reported a fault (error byte != 0): safe stop",
    128 + signal.SIGINT: "stopped by SIGINT after exiting motor mode",
    128 + signal.SIGTERM: "stopped by SIGTERM after exiting motor mode",
}


_Q, _DQ, _TAU = (operator.attrgetter(a) for a in ("q", "dq", "tau"))
_LOG_BIN = math.log(1.01)           # TimingStats' bin width (1 %, logarithmic)
_floor, _log = math.floor, math.log


class WallClock:
    """Fallback clock on a bus without ``bus.clock``: monotonic wall time and time.sleep."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class TimingStats:
    """Running statistics of one per-tick wall-clock measure (µs), in bounded memory: exact count,
    mean and max; p50/p99 from a histogram of 1 %-wide logarithmic bins (each percentile is the
    geometric centre of its bin: within 0.5 % of the exact value). A long run (hours of ticks) keeps
    a few thousand counters at most, not a list per tick."""

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, -math.inf    # (max: summary's None while n is 0)
        self.bins: dict[int, int] = {}

    def append(self, x: float) -> None:
        self.n += 1
        self.total += x
        if x > self.max:
            self.max = x
        k = _floor(_log(x if x > 1e-3 else 1e-3) / _LOG_BIN)
        bins = self.bins
        bins[k] = bins.get(k, 0) + 1

    def _quantile(self, q: float) -> float:
        rank, seen = max(1, math.ceil(q * self.n)), 0
        for k in sorted(self.bins):
            seen += self.bins[k]
            if seen >= rank:
                return min(math.exp((k + 0.5) * _LOG_BIN), self.max)
        return self.max

    def summary(self) -> dict:
        """mean, p50, p99, max (µs); an empty measure gives None for each."""
        if not self.n:
            return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}
        return {"n": self.n, "mean": self.total / self.n, "p50": self._quantile(0.5),
                "p99": self._quantile(0.99), "max": self.max}


class _Stop:
    """SIGTERM/SIGINT: the first sets a flag the loop checks each tick; a second one raises
    KeyboardInterrupt at once (for a bus that no longer advances its clock)."""

    def __init__(self):
        self.signum = None
        self._previous = {}

    def install(self):
        if threading.current_thread() is not threading.main_thread():
            return                       # (signals reach the main thread only)

        def handler(signum, frame):
            if self.signum is not None:
                raise KeyboardInterrupt(signal.Signals(signum).name)
            self.signum = signum
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, handler)

    def restore(self):
        for sig, h in self._previous.items():
            signal.signal(sig, h)


class ControllerRun:
    """One run of the controller on an open bus. ``run()`` returns the exit code; ``summary``
    holds the counters afterwards."""

    def __init__(self, bus, cfg, controller_factory, task_name: str, duration: float | None,
                 period: float, missing_limit: int, on_fault: str, log_path, err=sys.stderr):
        self.bus, self.cfg, self.err = bus, cfg, err
        self.clock = getattr(bus, "clock", None)
        self.bus_clock = self.clock is not None
        offset = 0.0                                     # frame stamp = msg.timestamp - offset
        if self.clock is None:
            self.clock = WallClock()
            offset = time.time() - time.monotonic()      # python-can stamps are epoch time
        self.period, self.duration = period, duration
        self.missing_limit, self.on_fault = missing_limit, on_fault
        self.task_name = task_name
        self.jmap = JointMap(cfg.motors)
        self.client = MitClient(bus, cfg.motors, cfg.reply_id, cfg.temperature_encoding,
                                stamp_offset=offset)
        self.sensors = SensorReader(cfg.encoders, cfg.imu_ids, stamp_offset=offset)
        # frames routed by their ID: the motors' replies, each sensor frame (as handing every
        # frame to the client, then to the sensor reader, would)
        self._route = self.sensors.handlers()
        motor, sensor = self.client.handle, self.sensors.handle
        self._route[cfg.reply_id] = (motor if cfg.reply_id not in self._route else
                                     (lambda msg: motor(msg) or sensor(msg)))
        self.controller = controller_factory(self.jmap)
        self.estimate_names = (getattr(self.controller, "estimate_names", None)
                               or [f"{m.joint}.e_k1_est" for m in cfg.motors if m.kind == "knee"])
        self.log = TickLog(log_path, [m.name for m in cfg.motors], self.jmap.joints,
                           list(cfg.encoders), cfg.imu_ids is not None, self.estimate_names)
        self._log_encoders = list(cfg.encoders)
        self._estimate_keys = [n.replace("_est", "") for n in self.estimate_names]
        self.stop = _Stop()
        self.unknown_frames = 0
        self.own_frames = 0
        self.compute_us = TimingStats()
        self.tick_us = TimingStats()
        self.phase_us = {"receive": TimingStats(), "pack_send": TimingStats(), "log": TimingStats()}
        self.overruns = 0
        self.periods = 0
        self.events: list[dict] = []
        self.summary: dict = {}
        self.exit_acks: list[str] = []
        self._safe_announced = False
        self._safe_p = None
        self.loop_cpu_s = 0.0            # process CPU time of the control loop (its own, all of it)

    # --- helpers ---------------------------------------------------------------------------
    def _drain(self) -> None:
        """Hand every frame received so far (``recv(0)`` until None) to its handler by ID."""
        recv, route = self.bus.recv, self._route.get
        while (msg := recv(0)) is not None:
            if not msg.is_rx:                       # our own frame (receive_own_messages)
                self.own_frames += 1
            else:
                h = route(msg.arbitration_id)
                if h is None or not h(msg):
                    self.unknown_frames += 1

    def _state(self) -> RobotState:
        st = self.client.state
        q = list(map(_Q, st))
        dq = list(map(_DQ, st))
        return RobotState(q, dq, list(map(_TAU, st)), self.jmap.to_joint(q),
                          self.jmap.to_joint_rate(dq), dict(self.sensors.encoder),
                          dict(self.sensors.imu))

    def _event(self, t: float, text: str) -> str:
        self.events.append({"t": t, "event": text})
        print(f"m03_ctrl: t={t:.4f} s: {text}", file=self.err, flush=True)
        return text

    def _safe_commands(self) -> list:
        """The safe action: each motor held at its position when the action began with the
        config's ``gains.safe`` (kp = 0: damping only), v_des = t_ff = 0; a faulted one limp."""
        if self._safe_p is None:
            self._safe_p = [s.q if math.isfinite(s.q) else 0.0 for s in self.client.state]
        out = []
        for m, s, p in zip(self.cfg.motors, self.client.state, self._safe_p):
            g = self.cfg.safe[m.kind]
            out.append(LIMP if s.faulted else ak.MitCommand(p, 0.0, g.kp, g.kd, 0.0))
        return out

    # --- the run ---------------------------------------------------------------------------
    def run(self, leave=None) -> int:
        """``leave``: called once the loop is over and the log has its last row, before the
        wait for the log's writer process (``bus.shutdown``: a co-simulation's master then ends
        the run without waiting for the log's last rows' formatting)."""
        self.stop.install()
        code = EXIT_ERROR
        try:
            code = self._run()
        except KeyboardInterrupt:
            self._event(self.clock.now(), "second stop signal: exiting motor mode without waiting")
            self.client.exit_all()
            code = 128 + (self.stop.signum or signal.SIGINT)
            self.reason = "interrupted"
        except Exception as exc:                    # noqa: BLE001 - FD first, then report
            bus_failure = isinstance(exc, can.CanError)
            what = "bus failure" if bus_failure else f"internal error {type(exc).__name__}"
            print(f"m03_ctrl: {what}: {exc}", file=self.err, flush=True)
            if not bus_failure:
                traceback.print_exc(file=self.err)
            code, self.reason = EXIT_ERROR, f"{what}: {exc}"
            try:            # a working bus: FD waits for queue room as on a normal exit
                self.client.exit_all() if bus_failure else self._exit_motor_mode()
            except Exception:                       # noqa: BLE001 - the bus may be gone
                pass
        finally:
            self.stop.restore()
            self.log.end()
            if leave is not None:
                try:
                    leave()
                except Exception:                   # noqa: BLE001 - the caller shuts the bus
                    pass                            # down again (python-can: safe) and sees it
            try:
                self.log.close()                 # (waits for the log's writer process)
            except OSError as exc:
                print(f"m03_ctrl: log: {exc}", file=self.err, flush=True)
                code = EXIT_ERROR if code == EXIT_OK else code
                self.reason = f"log: {exc}"
        self.summary = self._summary(code)
        return code

    def _run(self) -> int:
        cfg, client, clock = self.cfg, self.client, self.clock
        hold = getattr(self.controller, "hold_gains", None)
        silent = client.enter(clock, self._drain, cfg.enter_retries, cfg.enter_retry_interval,
                              hold=hold)
        if silent:
            names = ", ".join(f"{cfg.motors[i].name} (CAN ID {cfg.motors[i].can_id})" for i in silent)
            print(f"m03_ctrl: no reply entering motor mode from {names} after "
                  f"{cfg.enter_retries} tries (each waiting {cfg.enter_retry_interval:g} s for "
                  f"a reply to a limp command and to FC)",
                  file=self.err, flush=True)
            self.reason = f"no reply entering motor mode: {names}"
            self._exit_motor_mode()       # (those that did answer leave motor mode too)
            return EXIT_NO_MOTOR
        t0 = clock.now()
        state = self._state()
        self.ready = dict(state.joint_q)
        self.controller.start(0.0, state)
        mode, code, safe_end = "run", EXIT_OK, None
        self.reason = "duration reached"
        period = self.period
        gc.freeze()     # what start-up made lives to the end: not scanned again by the collector
        cpu0 = time.process_time()
        try:
            code = self._loop(t0, mode, code, safe_end, period)
        finally:
            self.loop_cpu_s = time.process_time() - cpu0
        self._exit_motor_mode()
        return code

    def _loop(self, t0, mode, code, safe_end, period) -> int:
        cfg, client, clock = self.cfg, self.client, self.clock
        # (the per-tick timing statistics' appends, looked up once)
        add_compute, add_tick = self.compute_us.append, self.tick_us.append
        add_receive, add_pack_send, add_log = (self.phase_us[p].append
                                               for p in ("receive", "pack_send", "log"))
        k = 0
        while True:
            tk = t0 + k * period
            w0 = time.perf_counter()
            self._drain()
            now = clock.now()                # the inputs' time (= tk in lockstep)
            missed = client.end_period()
            w1 = time.perf_counter()
            t = tk - t0
            events = []
            if self.stop.signum is not None:
                self.reason = f"stopped by {signal.Signals(self.stop.signum).name}"
                code = 128 + self.stop.signum
                break
            for i in (client.take_new_faults() if client.new_faults else ()):
                s = client.state[i]
                try:
                    name = ak.MitError(s.fault_code).name
                except ValueError:
                    name = "UNKNOWN"
                events.append(self._event(t, f"fault {cfg.motors[i].name} code {s.fault_code} "
                                             f"({name}): motor set limp"))
                if self.on_fault == "safe" and mode == "run":
                    mode, code, safe_end = "safe", EXIT_FAULT, t + cfg.safe_time
                    self.reason = f"fault of {cfg.motors[i].name} (code {s.fault_code})"
            for i in missed:
                s = client.state[i]
                if s.missed_run == self.missing_limit + 1:
                    events.append(self._event(t, f"{cfg.motors[i].name} (CAN ID "
                                                 f"{cfg.motors[i].can_id}) silent for "
                                                 f"{s.missed_run} periods"))
                    if mode == "run":
                        mode, code, safe_end = "safe", EXIT_MISSING, t + cfg.safe_time
                        self.reason = f"{cfg.motors[i].name} stopped answering"
            if mode == "safe" and not self._safe_announced:
                self._safe_announced = True
                events.append(self._event(t, f"safe action: every motor held where it is "
                                             f"(gains.safe) for {cfg.safe_time:g} s, then exit "
                                             f"motor mode"))
            if self.duration is not None and t >= self.duration - 1e-9 and mode == "run":
                break
            if mode == "safe" and t >= safe_end - 1e-9:
                break
            state = self._state()
            if mode == "run":
                out = self.controller.compute(t, state)
                cmds = [LIMP if s.faulted else c for c, s in zip(out.commands, client.state)]
            else:
                out = ControlOutput(self._safe_commands(), {j: math.nan for j in self.jmap.joints},
                                    {j: math.nan for j in self.jmap.joints})
                cmds = out.commands
            w2 = time.perf_counter()
            for i, c in enumerate(cmds):
                client.send_command(i, c)
            w3 = time.perf_counter()
            self._log_row(now, tk, t, mode, ";".join(events), state, cmds, out)
            w4 = time.perf_counter()
            add_compute((w2 - w1) * 1e6)
            add_receive((w1 - w0) * 1e6)
            add_pack_send((w3 - w2) * 1e6)
            add_log((w4 - w3) * 1e6)
            add_tick((w4 - w0) * 1e6)
            self.periods += 1
            k += 1
            delay = t0 + k * period - clock.now()
            if delay > 0:
                clock.sleep(delay)
            elif delay < 0:                  # realtime only: late; skip grid points passed
                self.overruns += 1
                k = max(k, math.floor((clock.now() - t0) / period + 1e-9) + 1)
                clock.sleep(t0 + k * period - clock.now())
        return code

    def _exit_motor_mode(self) -> None:
        before = [s.replies for s in self.client.state]

        def pace():
            self.clock.sleep(0.001)
            self._drain()
        self.client.exit_all(pace)
        if self.cfg.exit_wait > 0:
            self.clock.sleep(self.cfg.exit_wait)
            self._drain()
        self.exit_acks = [m.name for m, s, b in zip(self.cfg.motors, self.client.state, before)
                          if s.replies > b]

    def _log_row(self, now, tk, t, mode, event, state, cmds, out) -> None:
        """One CSV row; ``tk`` the tick's time on the clock, ``now`` when the tick woke (the
        same in lockstep), ``t`` the time since the loop started; ages are ``now`` - stamp."""
        late = now - tk                  # (0.0 in lockstep, which round() leaves as it is)
        row = [tk, t, round(late, 9) if late else late, mode, event]
        put = row.extend
        for s, c in zip(self.client.state, cmds):
            st = s.stamp
            put((s.q, s.dq, s.tau, s.temperature, s.error, None if st is None else now - st,
                 c.p_des, c.v_des, c.kp, c.kd, c.t_ff))
        q_ref, dq_ref, q_motor, nan = out.q_ref.get, out.dq_ref.get, state.joint_q, math.nan
        for j in self.jmap.joints:
            put((q_ref(j, nan), dq_ref(j, nan), q_motor[j]))
        sensors = self.sensors
        if self._log_encoders:
            enc, enc_stamp = sensors.encoder, sensors.encoder_stamp
            for e in self._log_encoders:
                st = enc_stamp[e]
                put((enc[e], None if st is None else now - st))
        if self.cfg.imu_ids is not None:
            imu = sensors.imu
            st = sensors.imu_stamp
            put((imu["pitch"], imu["pitch_rate"], imu["ax"], imu["az"],
                 None if st is None else now - st))
        estimate = out.estimates.get
        put([estimate(k) for k in self._estimate_keys])
        self.log.write(row)

    def _summary(self, code: int) -> dict:
        return {
            "exit_code": code,
            "exit_meaning": EXIT_CODES.get(code, ""),
            "reason": getattr(self, "reason", ""),
            "task": self.task_name,
            "config": self.cfg.path,
            "period_s": self.period,
            "periods": self.periods,
            "clock": "bus" if self.bus_clock else "wall",
            "ready_pose": getattr(self, "ready", None),
            "motors": {m.name: s.as_dict() for m, s in zip(self.cfg.motors, self.client.state)},
            "exit_motor_mode_acknowledged": self.exit_acks,
            "sensors": self.sensors.as_dict(),
            "send_errors": self.client.send_errors,
            "unknown_frames": self.unknown_frames,
            "own_frames": self.own_frames,
            "overruns": self.overruns,
            "events": self.events,
            "compute_us": self.compute_us.summary(),
            "tick_us": self.tick_us.summary(),
            "cpu_us_per_period": (1e6 * self.loop_cpu_s / self.periods if self.periods else None),
            "phase_us": {k: v.summary() for k, v in self.phase_us.items()},
            "log_rows": self.log.rows,
        }


def write_summary(summary: dict, path) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(summary, f, indent=1)
            f.write("\n")
