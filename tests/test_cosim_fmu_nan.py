"""A plant FMU whose output turns NaN mid-run (a foreign FMU, built here with pythonfmu): the run
ends early naming the FMU's variable and the time, without a traceback of the master — the
motor node cannot encode the NaN it would reply, which used to end the run as "master failed:
ValueError: position must be a finite number, got nan" with the master's traceback. Everything
recorded until then is in the run folder."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SLAVE = textwrap.dedent('''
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
    interface = "torque"
    [motor.command]
    tau = "tau"
    [motor.state]
    q = "q"
    dq = "dq"
''')


def test_a_nan_output_ends_the_run_naming_it(tmp_path):
    builder = pytest.importorskip("pythonfmu.builder").FmuBuilder
    (tmp_path / "nan_after.py").write_text(SLAVE)
    builder.build_FMU(tmp_path / "nan_after.py", dest=tmp_path)
    hold = ROOT / "tests" / "foreign_fmu" / "hold_angle.py"
    (tmp_path / "w.toml").write_text(WIRING.replace("HOLD", str(hold)))
    out = tmp_path / "run"
    r = subprocess.run([str(Path(sys.executable).parent / "m03"), "cosim", "--wiring",
                        str(tmp_path / "w.toml"), "--duration", "1", "--out", str(out),
                        "--no-progress", "--no-figures"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ended_early"
    reason = summary["reason"]
    assert reason.startswith("the FMU's output(s) q = nan"), reason   # (dq follows: the law's
    assert " not finite at t = 0.2" in reason, reason                 # torque on q is NaN)
    assert "Traceback" not in r.stderr, r.stderr
    assert 0.2 <= summary["simulated_time_s"] < 0.25
    assert (out / "signals.csv").read_text().count("\n") > 200     # the rows before the NaN
