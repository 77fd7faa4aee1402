"""What the master keeps of an FMU's log messages (FmuPort.log, summary.json's
``participants.fmu.log``): bounded however long the run, every message counted by its kind, the
first and the last few kept as they were, and an FMU error still quoting the FMU's latest
message; every one of them in the run folder's ``fmu.log``.

The messages are the M03 FMU glue's own (fmu_src/instance.c): with its warning category on, an
input outside its range is clamped with a Warning naming the value, once per write.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import pytest

from can_emulator.cosim import CoSimulation, RunOptions, _summary_text
from can_emulator.fmu_port import FmuError, FmuLog, FmuPort
from can_emulator.wiring import WIRINGS_DIR, load_wiring

ROOT = Path(__file__).resolve().parents[1]


def _port(fmu):
    bound = load_wiring(WIRINGS_DIR / "joint_bench.toml").bind(fmu_path=fmu)
    inputs = [(vb.name, vb.vr, vb.type) for mb in bound.motors for vb in mb.command.values()]
    outputs = list(bound.record_vars)
    port = FmuPort(fmu, inputs, outputs, step=1e-3, stop_time=100.0,
                   log_categories=["logStatusWarning"])
    kp = next(i for i, (name, _vr, _t) in enumerate(inputs) if name == "knee.kp")
    return port, np.zeros(len(inputs)), np.zeros(len(outputs)), kp


@pytest.mark.parametrize("version", [2, 3])
def test_an_fmu_that_warns_every_step_is_counted_and_its_first_and_last_messages_kept(
        fmu_files, version):
    port, u, y, kp = _port(fmu_files[f"joint_bench_fmi{version}"])
    setter = "fmi3SetFloat64" if version == 3 else "fmi2SetReal"
    steps = 5000
    try:
        for k in range(steps):
            u[kp] = 501 + k               # above the range [0, 500]: a Warning at every write
            port.set_inputs(u)
            port.step_read(1e-3, y)
        log = port.log
        assert len(log) == steps
        s = log.summary()
        assert s["messages"] == steps and s["not_kept"] == steps - FmuLog.FIRST - FmuLog.LAST
        want = [f"{setter}: knee.kp = {501 + k} is outside its range [0, 500]; clamped to 500"
                for k in range(steps)]
        assert s["first"] == want[:FmuLog.FIRST]
        assert s["last"] == want[-FmuLog.LAST:]
        assert s["kinds"] == [{"status": "Warning", "category": "logStatusWarning", "count": steps,
                               "message": f"{setter}: knee.kp = # is outside its range [#, #]; "
                                          f"clamped to #"}]
        # an error after all that quotes the FMU's own latest message
        u[0] = float("nan")
        with pytest.raises(FmuError, match=r"returned Error; the FMU logged: \S+: knee.p_des = "
                                           r"nan is not finite; value not applied$"):
            port.set_inputs(u)
        assert log.summary()["kinds"][1]["status"] == "Error"
    finally:
        port.close()


def test_the_kinds_counted_one_by_one_and_a_kept_message_are_bounded():
    log = FmuLog()
    n = 3 * FmuLog.KINDS
    for k in range(n):               # a name with a digit in it is part of the kind, not a number
        log.add(1, "logStatusWarning", f"variable v{k} is odd at t = {k * 1e-3}")
    log.add(3, "logStatusError", "x" * (FmuLog.MAX_CHARS + 5))
    s = log.summary()
    assert s["messages"] == n + 1
    assert len(s["kinds"]) == FmuLog.KINDS + 1
    assert s["kinds"][-1] == {"status": None, "category": None, "message": "other kinds",
                              "count": n + 1 - FmuLog.KINDS}
    assert {"status": "Warning", "category": "logStatusWarning", "count": 1,
            "message": "variable v7 is odd at t = #"} in s["kinds"]
    assert sum(k["count"] for k in s["kinds"]) == n + 1
    assert log.last == "x" * FmuLog.MAX_CHARS + f"… ({FmuLog.MAX_CHARS + 5} characters)"
    empty = FmuLog()
    assert empty.last is None and empty.tail() == "" and empty.summary()["kinds"] == []


def _kp_offset_run(fmu, tmp_path, monkeypatch, log: str):
    """A 1 s joint-bench run (its m03_ctrl hold) whose wiring puts the motor's kp 600 above what
    the controller sends (the FMU clamps it to 500 and warns at each of the 200 Hz latches; the
    wiring's range check, which refuses such a binding, is switched off to get there), with
    ``log`` in its [fmu] table: (summary, run folder)."""
    from can_emulator import wiring as wiring_module
    monkeypatch.setattr(wiring_module._Binder, "check_ranges", lambda *_a: None)
    src = (WIRINGS_DIR / "joint_bench.toml").read_text()
    text = src.replace('kp = "knee.kp"', 'kp = { var = "knee.kp", offset = 600 }', 1)
    text = text.replace("\n[bus]\n", f"\n{log}\n[bus]\n", 1)
    assert text.count("offset = 600") == 1 and text.count(log) == 1
    wiring = tmp_path / "kp_offset.toml"
    wiring.write_text(text)
    bound = load_wiring(wiring).bind(fmu_path=fmu)
    out = tmp_path / log.split()[-1].strip('[]"')
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", "--config", "joint_bench", "--task", "hold",
           "--duration", "1", "--log", str(out / "controller.csv")]
    s = CoSimulation(bound, fmu, RunOptions(out=out, duration=1.0, controller=cmd,
                                            progress=False, figures=False)).run()
    assert s["status"] == "ok", s["reason"]
    return s, out


def test_the_run_summary_counts_what_the_fmu_logged_and_says_what_was_not_kept(
        fmu_files, tmp_path, monkeypatch, fmu_input_writes):
    """The FMU warning at every write with its warnings on (``[fmu] log``): summary.json holds
    the count, the first and last messages and the count by kind, the printed summary says how
    many were not kept, and fmu.log has every one of them."""
    writes = fmu_input_writes
    s, out = _kp_offset_run(fmu_files["joint_bench_fmi3"], tmp_path, monkeypatch,
                            'log = ["logStatusWarning"]')
    assert s["status"] == "ok", s["reason"]
    log = s["participants"]["fmu"]["log"]
    clamped = [k for k in log["kinds"] if k["message"] ==
               "fmi3SetFloat64: knee.kp = # is outside its range [#, #]; clamped to #"]
    assert len(clamped) == 1 and clamped[0]["status"] == "Warning"
    assert clamped[0]["count"] == len(writes) > 150     # (kp + 600 at every write)
    assert log["messages"] == sum(k["count"] for k in log["kinds"])
    assert len(log["first"]) == FmuLog.FIRST and len(log["last"]) == FmuLog.LAST
    assert log["not_kept"] == log["messages"] - FmuLog.FIRST - FmuLog.LAST > 100
    assert all("knee.kp = " in m for m in log["first"] + log["last"])
    line = [ln for ln in _summary_text(s, out).splitlines() if ln.startswith("  FMU:")]
    assert line == [f"  FMU: logged {log['messages']} message(s), most often "
                    f"({clamped[0]['count']}) Warning 'fmi3SetFloat64: knee.kp = # is outside "
                    f"its range [#, #]; clamped to #'; {log['not_kept']} not kept (counted by "
                    f"kind in summary.json)"], line
    # fmu.log: every warning, at the FMU time of the write, with its value
    lines = (out / "fmu.log").read_text().splitlines()
    assert lines[0] == "time\tstatus\tcategory\tmessage"
    want = [f"{t:.9f}\tWarning\tlogStatusWarning\tfmi3SetFloat64: knee.kp = " for t in writes]
    assert [ln[:len(w)] for ln, w in zip(lines[1:], want)] == want
    assert len(lines) == 1 + len(writes)
    assert all(re.fullmatch(r"[^\t]+ = \d+(\.\d+)? is outside its range \[0, 500\]; clamped to "
                            r"500", ln.split("\t")[3]) for ln in lines[1:])


def test_the_fmus_debug_logging_changes_no_recorded_byte(fmu_files, tmp_path, monkeypatch):
    """The same chatty run with the FMU's logging on and off: byte-identical CAN log, signals
    and controller log (lockstep); only fmu.log differs."""
    fmu = fmu_files["joint_bench_fmi3"]
    _s, on = _kp_offset_run(fmu, tmp_path, monkeypatch, "log = true")
    _s, off = _kp_offset_run(fmu, tmp_path, monkeypatch, "log = false")
    for name in ("can.log", "signals.npy", "signals.csv", "controller.csv"):
        assert (on / name).read_bytes() == (off / name).read_bytes(), name
    assert (on / "fmu.log").read_text().count("\n") > 150
    assert (off / "fmu.log").read_text() == "time\tstatus\tcategory\tmessage\n"


def test_a_failed_call_of_an_fmu_that_logged_nothing_says_how_to_see_why(tmp_path):
    # a pythonfmu FMU whose doStep raises: it logs the exception only with its debug logging on,
    # so the run ended "doStep ... returned Fatal" and nothing else; it now says how to switch
    # the logging on, and with it on the reason quotes the FMU's message
    builder = pytest.importorskip("pythonfmu.builder").FmuBuilder
    (tmp_path / "fails.py").write_text(
        "from pythonfmu import Fmi2Causality, Fmi2Slave, Real\n"
        "class Fails(Fmi2Slave):\n"
        "    def __init__(self, **kw):\n"
        "        super().__init__(**kw)\n"
        "        self.u = self.y = 0.0\n"
        "        self.register_variable(Real('u', causality=Fmi2Causality.input))\n"
        "        self.register_variable(Real('y', causality=Fmi2Causality.output))\n"
        "    def do_step(self, t, dt):\n"
        "        if t >= 0.005:\n"
        "            raise RuntimeError('solver diverged')\n"
        "        return True\n")
    fmu = Path(builder.build_FMU(tmp_path / "fails.py", dest=tmp_path))
    reasons = {}
    for categories in (None, []):
        port = FmuPort(fmu, [("u", 0, "Real")], [("y", 1, "Real")], step=1e-3,
                       log_categories=categories)
        with pytest.raises(FmuError) as ei:
            for _ in range(10):
                port.step(1e-3)
        reasons[categories is None] = str(ei.value)
    assert reasons[True] == ("Fails.fmu: doStep of 0.001 s at t = 0.005000 s returned Fatal; the "
                             "FMU logged nothing (its debug logging was off: the wiring's [fmu] "
                             "log = true, or m03 cosim --fmu-log, switches it on)"), reasons
    assert "the FMU logged:" in reasons[False] and "solver diverged" in reasons[False], reasons
