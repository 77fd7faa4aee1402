"""The control loop of m03_ctrl in process, on a scripted bus with a clock the test drives: the
absolute grid under late ticks (realtime), an internal error (FD still sent, log kept, exit 1),
a bus that fails (exit 1)."""
from __future__ import annotations

import copy
import csv
import math
import io

import can
import pytest

from can_emulator import ak_protocol as ak
from m03_ctrl.config import load_config
from m03_ctrl.control import JointPdController, hold_task
from m03_ctrl.runner import EXIT_ERROR, EXIT_OK, ControllerRun


class ScriptedClock:
    def __init__(self):
        self.t = 100.0
        self.extra = {}          # tick time -> extra seconds a tick takes (a late tick)

    def now(self):
        return self.t

    def sleep(self, s):
        if s > 0:
            self.t += s


class MotorBus:
    """Answers every frame to a known motor ID at once with a reply at position q."""

    def __init__(self, ids, clock, q=0.2):
        self.clock, self.ids, self.q = clock, set(ids), q
        self.sent: list[can.Message] = []
        self.rx: list[can.Message] = []
        self.fail_after = None

    def send(self, msg, timeout=None):
        if self.fail_after is not None and len(self.sent) >= self.fail_after:
            raise can.CanOperationError("bus gone")
        self.sent.append(copy.deepcopy(msg))   # (a bus takes the frame's bytes as they are now)
        if msg.arbitration_id in self.ids:
            self.rx.append(can.Message(arbitration_id=0, is_extended_id=False,
                                       timestamp=self.clock.now(),
                                       data=ak.pack_mit_reply(msg.arbitration_id, self.q, 0, 0)))

    def recv(self, timeout=None):
        return self.rx.pop(0) if self.rx else None


def make_run(tmp_path, factory=None, duration=0.1):
    cfg = load_config("single_motor")
    clock = ScriptedClock()
    bus = MotorBus([1], clock)
    bus.clock = clock
    task = hold_task({}, 1.0)
    factory = factory or (lambda jm: JointPdController(jm, task, cfg.gains["hold"]))
    log = tmp_path / "log.csv"
    run = ControllerRun(bus, cfg, factory, "hold", duration, cfg.period, 10, "safe", str(log),
                        err=io.StringIO())
    return run, bus, clock, log


def rows(log):
    with open(log, newline="") as f:
        return list(csv.DictReader(f))


def test_late_ticks_keep_the_absolute_grid(tmp_path):
    run, bus, clock, log = make_run(tmp_path, duration=0.1)
    real_compute = run.controller.compute
    late = {3: 0.012, 7: 0.002}               # tick 3 takes 12 ms, tick 7 takes 2 ms

    def compute(t, state):
        k = round(t / 0.005)
        clock.t += late.get(k, 0.0)
        return real_compute(t, state)
    run.controller.compute = compute
    assert run.run() == EXIT_OK
    t = [round(float(r["t_loop"]) / 0.005) for r in rows(log)]
    # tick 3 ends at 0.027 s: grid points 4 and 5 (0.020, 0.025) are skipped, 6 runs at 0.030
    assert t[:6] == [0, 1, 2, 3, 6, 7] and t[-1] == 19
    assert run.summary["overruns"] == 1          # tick 7 ends at 0.037 < 0.040: on time
    assert all(float(r["late"]) == 0.0 for r in rows(log))


def test_internal_error_sends_fd_keeps_the_log_and_exits_1(tmp_path):
    calls = []

    class Broken(JointPdController):
        def compute(self, t, state):
            calls.append(t)
            if len(calls) > 5:
                raise ZeroDivisionError("bad law")
            return super().compute(t, state)
    cfg = load_config("single_motor")
    run, bus, clock, log = make_run(
        tmp_path, lambda jm: Broken(jm, hold_task({}, 1.0), cfg.gains["hold"]))
    assert run.run() == EXIT_ERROR
    assert bytes(bus.sent[-1].data) == ak.EXIT_MOTOR_MODE
    assert len(rows(log)) == 5 and run.summary["log_rows"] == 5
    assert "internal error ZeroDivisionError: bad law" in run.err.getvalue()
    assert run.summary["reason"] == "internal error ZeroDivisionError: bad law"


def test_bus_failure_exits_1_with_the_log_kept(tmp_path):
    run, bus, clock, log = make_run(tmp_path, duration=1.0)
    bus.fail_after = 12
    real_send = bus.send

    def send(msg, timeout=None):                 # a bus that goes away: every send raises
        if len(bus.sent) >= bus.fail_after:
            raise can.CanError("server gone")
        real_send(msg)
    bus.send = send
    code = run.run()
    assert code == EXIT_ERROR
    assert "bus failure: server gone" in run.err.getvalue()
    assert run.summary["log_rows"] == len(rows(log)) > 0


@pytest.mark.parametrize("period", [0.005, 0.002])
def test_period_option_sets_the_grid(tmp_path, period):
    run, bus, clock, log = make_run(tmp_path, duration=0.05)
    run.period = period
    assert run.run() == EXIT_OK
    t = [float(r["t"]) for r in rows(log)]
    assert len(t) == round(0.05 / period)
    assert all(b - a == pytest.approx(period) for a, b in zip(t, t[1:]))


def test_timing_stats_are_bounded_and_match_exact_percentiles():
    """The per-tick timing statistics keep counters, not samples: 200,000 ticks (11 simulated
    minutes at 200 Hz) leave at most a few hundred bins, and p50/p99 are within 0.5 % of the
    exact order statistics of the same samples; mean, max and n are exact."""
    import math
    import random
    from m03_ctrl.runner import TimingStats
    rng = random.Random(7)
    xs = [rng.lognormvariate(math.log(150.0), 0.6) for _ in range(200_000)]
    st = TimingStats()
    for x in xs:
        st.append(x)
    s, exact = st.summary(), sorted(xs)
    assert s["n"] == len(xs) and s["max"] == exact[-1]
    assert s["mean"] == pytest.approx(sum(xs) / len(xs), rel=1e-12)
    for q, key in ((0.5, "p50"), (0.99, "p99")):
        ref = exact[math.ceil(q * len(xs)) - 1]
        assert s[key] == pytest.approx(ref, rel=0.006), key
    assert len(st.bins) < 1000
    assert TimingStats().summary() == {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}


def test_the_logs_text_cache_gives_exactly_the_plain_format():
    """TickLog.format_row's cached texts equal the plain ``_fmt`` of every value, whatever the
    order values of different types or signs that compare equal come in (0 == 0.0 == -0.0 ==
    False, 25 == 25.0, 1 == True, NaN), and after the cache has started afresh."""
    import random
    from m03_ctrl import log as logmod
    rng = random.Random(7)
    pool = [0.0, -0.0, 0, False, True, 1, 1.0, -1.0, 25, 25.0, 2.5, -2.5, math.nan, float("nan"),
            math.inf, -math.inf, 5e-324, 1e300, 2 ** 70, None, "", "run", "a,b", 'say "x"',
            0.1 + 0.2, 0.30000000000000004, 12.0]
    tl = logmod.TickLog(None, [], [], [], False, [])
    old = logmod._TEXT_CACHE_MAX
    try:
        for n in range(2000):
            row = [rng.choice(pool) if rng.random() < 0.7 else rng.uniform(-1, 1) for _ in range(30)]
            assert tl.format_row(row) == ",".join(logmod._fmt(v) for v in row), row
            if n == 1000:
                logmod._TEXT_CACHE_MAX = 50      # from here the cache starts afresh often
    finally:
        logmod._TEXT_CACHE_MAX = old
