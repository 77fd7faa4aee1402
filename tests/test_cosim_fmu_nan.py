"""A plant FMU whose output turns NaN mid-run (foreign FMUs, built here with pythonfmu): the run
ends early naming the FMU's variable and the time, without a traceback of the master.

- Setpoint interface: the motor node cannot encode the NaN it would reply, which used to end the
  run as "master failed: ValueError: position must be a finite number, got nan" with the
  master's traceback.
- Torque interface: the master's own MIT law runs on the FMU's q and dq; a NaN there used to be
  written into the FMU as a NaN torque (the run then ended on the NaN-output check). It ends
  before the torque is written, naming the variable, the motor and the time.
Everything recorded until then is in the run folder."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

TORQUE_SLAVE = textwrap.dedent('''
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real

    class NanAfter(Fmi2Slave):
        """Output-shaft angle of a rigid 0.05 kg m2 joint under the MIT torque it gets; NaN
        from t = 0.2 s on."""
        def __init__(self, **kw):
            super().__init__(**kw)
            self.tau = self.q = self.dq = 0.0
            self.register_variable(Real("tau", causality=Fmi2Causality.input))
            for n in ("q", "dq"):
                self.register_variable(Real(n, causality=Fmi2Causality.output))
        def do_step(self, t, dt):
            self.dq += dt * self.tau / 0.05
            self.q += dt * self.dq
            if t >= 0.2:
                self.q = float("nan")
            return True
''')

SETPOINT_SLAVE = textwrap.dedent('''
    from pythonfmu import Fmi2Causality, Fmi2Slave, Real

    class NanAfter(Fmi2Slave):
        """The same joint with the motor's MIT law inside (setpoint interface); NaN angle from
        t = 0.2 s on."""
        def __init__(self, **kw):
            super().__init__(**kw)
            self.p_des = self.v_des = self.kp = self.kd = self.tau_ff = 0.0
            self.tau = self.q = self.dq = 0.0
            for n in ("p_des", "v_des", "kp", "kd", "tau_ff"):
                self.register_variable(Real(n, causality=Fmi2Causality.input))
            for n in ("q", "dq", "tau"):
                self.register_variable(Real(n, causality=Fmi2Causality.output))
        def do_step(self, t, dt):
            self.tau = (self.kp * (self.p_des - self.q) + self.kd * (self.v_des - self.dq)
                        + self.tau_ff)
            self.dq += dt * self.tau / 0.05
            self.q += dt * self.dq
            if t >= 0.2:
                self.q = float("nan")
            return True
''')

WIRING = textwrap.dedent('''
    [fmu]
    path = "NanAfter.fmu"
    step = 0.001
    [controller]
    command = ["{python}", "HOLD", "--channel", "{channel}", "--interface", "{interface}",
               "--duration", "{duration}", "--log", "{log}", "--target", "0.1"]
    [[motor]]
    name = "joint"
    can_id = 1
''')
TORQUE_BINDING = 'interface = "torque"\n[motor.command]\ntau = "tau"\n' \
                 '[motor.state]\nq = "q"\ndq = "dq"\n'
SETPOINT_BINDING = 'interface = "setpoint"\n[motor.command]\n' + "".join(
    f'{n} = "{n}"\n' for n in ("p_des", "v_des", "kp", "kd", "tau_ff")) + \
    '[motor.state]\nq = "q"\ndq = "dq"\ntau = "tau"\n'


def _run(tmp_path: Path, slave: str, binding: str):
    builder = pytest.importorskip("pythonfmu.builder").FmuBuilder
    (tmp_path / "nan_after.py").write_text(slave)
    builder.build_FMU(tmp_path / "nan_after.py", dest=tmp_path)
    hold = ROOT / "tests" / "foreign_fmu" / "hold_angle.py"
    (tmp_path / "w.toml").write_text(WIRING.replace("HOLD", str(hold)) + binding)
    out = tmp_path / "run"
    r = subprocess.run([str(Path(sys.executable).parent / "m03"), "cosim", "--wiring",
                        str(tmp_path / "w.toml"), "--duration", "1", "--out", str(out),
                        "--no-progress", "--no-figures"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ended_early"
    assert 0.2 <= summary["simulated_time_s"] < 0.25
    assert (out / "signals.csv").read_text().count("\n") > 200     # the rows before the NaN
    return r, summary, out


def test_a_nan_output_ends_the_run_naming_it(tmp_path):
    _r, summary, _out = _run(tmp_path, SETPOINT_SLAVE, SETPOINT_BINDING)
    reason = summary["reason"]
    assert reason.startswith("the FMU's output(s) q = nan"), reason
    assert " not finite at t = 0.2" in reason, reason


def test_a_nan_state_under_the_masters_torque_law_ends_before_a_nan_torque_is_written(tmp_path):
    r, summary, out = _run(tmp_path, TORQUE_SLAVE, TORQUE_BINDING)
    reason = summary["reason"]
    assert reason == ("the FMU's output q = nan (its q) at t = 0.201000 s: motor joint's MIT law "
                      "(torque interface) would write a NaN torque into tau; the run ended "
                      "before it"), reason
    assert summary["participants"]["fmu"]["status"] == "failed"
    # every torque the FMU got (the signals record the inputs as the FMU got them) was a number
    sig = np.load(out / "signals.npy")
    columns = json.loads((out / "signals.columns.json").read_text())
    tau = sig[:, columns.index("tau")]
    assert np.isfinite(tau).all() and np.isnan(sig[:, columns.index("q")][-1])
    assert [ln for ln in r.stderr.splitlines() if "NaN torque" in ln] == [
        f"m03 cosim: co-simulation: {reason}"]


def test_a_run_process_ends_by_its_exit_handlers_without_the_c_exit_code(tmp_path):
    """cosim.end_process (how `m03 cosim` and a sweep's run end): Python's exit handlers run and
    the streams are flushed, the exit status is the run's, and C's own exit code does not run —
    a C library's atexit handler (an FMU's binary may register one: pythonfmu's finalizes its
    interpreter there, sometimes aborting a finished run) is not called."""
    import ctypes.util
    marker = tmp_path / "python_atexit"
    script = textwrap.dedent(f"""
        import atexit, ctypes, ctypes.util, sys
        from can_emulator.cosim import end_process
        atexit.register(lambda: open({str(marker)!r}, "w").write("ran"))
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        # a C exit handler that aborts (glibc's atexit is __cxa_atexit(f, arg, dso))
        libc.__cxa_atexit(ctypes.cast(libc.abort, ctypes.c_void_p), None, None)
        print("written", end="")                             # (not yet flushed)
        sys.stderr.write("also")
        end_process(3)
    """)
    libc = ctypes.util.find_library("c")
    if not libc or not hasattr(ctypes.CDLL(libc), "__cxa_atexit"):
        pytest.skip("no C library's __cxa_atexit to register an exit handler with")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert r.returncode == 3, (r.returncode, r.stderr)
    assert r.stdout == "written" and r.stderr == "also"
    assert marker.read_text() == "ran"
    # the same script ended by sys.exit runs the C handler: it aborts (what end_process avoids)
    r = subprocess.run([sys.executable, "-c", script.replace("end_process(3)", "sys.exit(3)")],
                       capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
                       timeout=60)
    assert r.returncode == -6
