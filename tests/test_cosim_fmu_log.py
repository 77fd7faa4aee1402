"""The FMU's own log messages in a run (``[fmu] log``, ``m03 cosim --fmu-log``): the FMU's debug
logging switched on for the categories asked (every one, or those named), every message it logs
in the run folder's ``fmu.log`` as it comes (a line each: FMU time, status, category, text), a
master SIGKILLed mid-run leaving what was logged, ``--recover`` keeping it.

The messages are our M03 FMU's (fmu_src/instance.c: "initialised at ..." in ``logEvents`` when
initialisation ends) and those of foreign FMUs built here with pythonfmu (FMI 2.0) and
pythonfmu3 (FMI 3.0) that say something in a category of their own at every step.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from can_emulator.cosim import CoSimulation, RunOptions
from can_emulator.wiring import WIRINGS_DIR, load_wiring
from process_helpers import sigkill_when

M03 = str(Path(sys.executable).parent / "m03")
HEADER = "time\tstatus\tcategory\tmessage\n"      # fmu.log's first line (COSIM.md)

# a foreign FMU that logs at every step: in its own category logTalk (declared beside
# pythonfmu's standard ones), and a Warning (pythonfmu files it under logStatusWarning)
TALKER = {
    "fmi2": textwrap.dedent('''
        from pythonfmu import Fmi2Causality, Fmi2Slave, Real
        from pythonfmu.enums import Fmi2Status

        class TalkerFmi2(Fmi2Slave):
            log_categories = {**Fmi2Slave.log_categories, "logTalk": "what it says each step"}
            def __init__(self, **kw):
                super().__init__(**kw)
                self.x = 0.0
                self.register_variable(Real("x", causality=Fmi2Causality.output))
            def do_step(self, t, dt):
                self.x += dt
                self.log(f"step from {t:.3f}\\tx = {self.x:.3f}", Fmi2Status.ok, "logTalk")
                self.log(f"x is {self.x:.3f}", Fmi2Status.warning)
                return True
        '''),
    "fmi3": textwrap.dedent('''
        from pythonfmu3 import Fmi3Causality, Fmi3Slave, Fmi3Variability, Float64
        from pythonfmu3.enums import Fmi3Status

        class TalkerFmi3(Fmi3Slave):
            log_categories = {**Fmi3Slave.log_categories, "logTalk": "what it says each step"}
            def __init__(self, **kw):
                super().__init__(**kw)
                self.time = 0.0
                self.x = 0.0
                self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                               variability=Fmi3Variability.continuous))
                self.register_variable(Float64("x", causality=Fmi3Causality.output))
            def do_step(self, t, dt):
                self.x += dt
                self.log(f"step from {t:.3f}\\tx = {self.x:.3f}", Fmi3Status.ok, "logTalk")
                self.log(f"x is {self.x:.3f}", Fmi3Status.warning)
                return True
        '''),
}
# its wiring: one encoder node reading x (a bus member, so lockstep time runs); no controller
TALKER_WIRING = '[fmu]\npath = "{fmu}"\nstep = 0.001\n{log}\n' \
                '[[encoder]]\njoint = "knee_l"\nvar = "x"\n'


def _talker_wiring(folder: Path, name: str, log: str) -> Path:
    """A wiring of the talker in ``folder`` with ``log`` in its [fmu] table."""
    wiring = folder / name
    wiring.write_text(TALKER_WIRING.format(fmu=next(folder.glob("*.fmu")).name, log=log))
    return wiring


@pytest.fixture(scope="module")
def talkers(tmp_path_factory):
    """{"fmi2": folder, "fmi3": folder}, holding TalkerFmi2.fmu and TalkerFmi3.fmu. (Two module
    and class names: the FMUs import their module into this process's interpreter.)"""
    out = {}
    for version, source in TALKER.items():
        builder = pytest.importorskip(
            "pythonfmu.builder" if version == "fmi2" else "pythonfmu3.builder").FmuBuilder
        folder = tmp_path_factory.mktemp(f"talker_{version}")
        script = folder / f"talker_{version}.py"
        script.write_text(source)
        builder.build_FMU(script, dest=folder)
        assert (folder / f"Talker{version.capitalize()}.fmu").is_file()
        out[version] = folder
    return out


def _log_lines(out: Path) -> list[list[str]]:
    """fmu.log's messages as [time, status, category, message]; its header checked."""
    text = (out / "fmu.log").read_text(encoding="utf-8")
    assert text.startswith(HEADER), text[:200]
    return [line.split("\t") for line in text[len(HEADER):].splitlines()]


def _run(wiring: Path, out: Path, duration: float, fmu: Path | None = None) -> dict:
    bound = load_wiring(wiring).bind(fmu_path=fmu) if fmu else load_wiring(wiring).bind()
    s = CoSimulation(bound, fmu or bound.fmu_path,
                     RunOptions(out=out, duration=duration, progress=False, figures=False)).run()
    assert s["status"] == "ok", s["reason"]
    return s


@pytest.mark.parametrize("version", [2, 3])
def test_our_fmu_logs_its_initialisation_in_fmu_log_when_logevents_is_on(fmu_files, tmp_path,
                                                                           version):
    fmu = fmu_files[f"m03_fmi{version}"]
    src = (WIRINGS_DIR / "m03.toml").read_text()
    lines = {}
    for log in ('log = ["logEvents"]', "log = false"):
        text = src.replace("\n[bus]\n", f"{log}\n\n[bus]\n", 1)      # (the end of [fmu])
        assert text != src
        wiring = tmp_path / "m03.toml"
        wiring.write_text(text)
        out = tmp_path / log.split()[-1].strip('[]"')
        s = _run(wiring, out, 0.01, fmu)
        assert s["files"]["fmu_log"] == "fmu.log"
        lines[log] = _log_lines(out)
        if log == "log = false":
            assert s["participants"]["fmu"]["log_categories"] is None
    init = [ln for ln in lines['log = ["logEvents"]'] if ln[3].startswith("initialised at")]
    assert len(init) == 1, lines
    t, status, category, message = init[0]
    assert (t, status, category) == ("0.000000000", "OK", "logEvents")
    assert re.fullmatch(r"initialised at t = 0 \(\d+ states, sub-step [\d.e-]+ s\)", message)
    assert not any(ln[3].startswith("initialised at") for ln in lines["log = false"])


@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_a_foreign_fmus_category_is_in_fmu_log_when_enabled_and_absent_when_not(talkers,
                                                                                 tmp_path, version):
    folder = talkers[version]
    got = {}
    for log in ('["logTalk"]', '["logStatusWarning"]', "true"):
        wiring = _talker_wiring(folder, "talker.toml", f"log = {log}")
        out = tmp_path / f"run_{len(got)}"
        s = _run(wiring, out, 0.005)
        got[log] = _log_lines(out)
        asked = s["participants"]["fmu"]["log_categories"]
        assert asked == ("all" if log == "true" else json.loads(log))
    talk = [[f"0.00{k}000000", "OK", "logTalk", f"step from 0.00{k}\\tx = 0.00{k + 1}"]
            for k in range(5)]                  # (its tab written as \t: one line a message)
    warn = [[f"0.00{k}000000", "Warning", "logStatusWarning", f"x is 0.00{k + 1}"]
            for k in range(5)]
    assert got['["logTalk"]'] == talk
    assert got['["logStatusWarning"]'] == warn
    assert sorted(got["true"]) == sorted(talk + warn)


def test_fmu_log_on_the_command_line_and_its_errors(talkers, tmp_path):
    folder = talkers["fmi2"]
    wiring = _talker_wiring(folder, "quiet.toml", "")     # no log key: off
    cmd = [M03, "cosim", "--wiring", str(wiring), "--duration", "0.003", "--no-progress",
           "--no-figures", "--out"]
    r = subprocess.run([*cmd, str(tmp_path / "off")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert _log_lines(tmp_path / "off") == []         # (pythonfmu logs nothing with logging off)
    r = subprocess.run([*cmd, str(tmp_path / "on"), "--fmu-log", "logTalk"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert [ln[2] for ln in _log_lines(tmp_path / "on")] == ["logTalk"] * 3
    r = subprocess.run([*cmd, str(tmp_path / "all"), "--fmu-log"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(ln[2] for ln in _log_lines(tmp_path / "all")) == \
        ["logStatusWarning"] * 3 + ["logTalk"] * 3
    # an unknown category: one line naming it and the declared ones, exit 2, nothing started
    r = subprocess.run([*cmd, str(tmp_path / "bad"), "--fmu-log", "logTalk,logTolk"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr == ("m03 cosim: --fmu-log logTalk,logTolk: TalkerFmi2.fmu declares no log "
                        "category 'logTolk'; did you mean 'logTalk' or 'logAll'? (it declares: "
                        "logStatusWarning, logStatusDiscard, logStatusError, logStatusFatal, "
                        "logAll, logTalk)\n"), r.stderr
    assert not (tmp_path / "bad").exists()
    # the same in the wiring: its file and key named
    bad = _talker_wiring(folder, "bad.toml", 'log = ["logTolk"]')
    r = subprocess.run([*cmd[:2], "--wiring", str(bad), *cmd[4:], str(tmp_path / "bad")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.startswith(f"m03 cosim: {bad}: fmu.log: TalkerFmi2.fmu declares no log "
                               f"category 'logTolk'"), r.stderr
    assert r.stderr.count("\n") == 1 and not (tmp_path / "bad").exists()


def test_a_sigkilled_master_leaves_fmu_log_and_recover_keeps_it(talkers, tmp_path):
    folder = talkers["fmi2"]
    wiring = _talker_wiring(folder, "talk.toml", 'log = ["logTalk"]')
    out = tmp_path / "killed"
    proc = subprocess.Popen([M03, "cosim", "--wiring", str(wiring), "--duration", "600",
                             "--no-progress", "--no-figures", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sigkill_when(proc, lambda: (out / "fmu.log").exists() and (out / "fmu.log").stat().st_size
                 > 2000, "the run logged nothing", tries=1800)   # (3 min at a heavy load)
    assert not (out / "summary.json").exists()
    text = (out / "fmu.log").read_text(encoding="utf-8")
    lines = _log_lines(out)
    # every message logged until the kill, in order, each whole (written a line at a time)
    assert len(lines) > 20 and text.endswith("\n")
    assert [ln[0] for ln in lines] == [f"{k * 1e-3:.9f}" for k in range(len(lines))]
    r = subprocess.run([M03, "cosim", "--recover", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recovered"] and summary["files"]["fmu_log"] == "fmu.log"
    assert (out / "fmu.log").read_text(encoding="utf-8") == text


def test_a_folder_a_master_left_with_only_its_fmu_log_is_a_run_folder(tmp_path):
    """A master killed while the FMU initialised leaves fmu.log alone: the next run with that
    --out replaces it; an fmu.log that is not the master's (another header) is not replaced."""
    from can_emulator.cosim import CosimError, _prepare_run_folder
    from can_emulator.fmu_port import LOG_FILE_HEADER
    ours, theirs = tmp_path / "killed", tmp_path / "theirs"
    for folder, header in ((ours, LOG_FILE_HEADER), (theirs, "my own notes\n")):
        folder.mkdir()
        (folder / "fmu.log").write_text(header + "0.000000000\tOK\tlogEvents\tinitialising\n")
    _prepare_run_folder(ours)
    assert ours.is_dir() and not any(ours.iterdir())
    with pytest.raises(CosimError, match="a non-empty folder that is not a run folder"):
        _prepare_run_folder(theirs)
    assert (theirs / "fmu.log").read_text().startswith("my own notes")


def test_fmi2_variable_references_in_a_message_are_written_as_names(talkers):
    """FMI 2.0 (2.1.5): #<type><value reference># names a variable, ## is one #; a reference
    to no variable stays as it is. (FMI 3 has no such convention: its text is kept.)"""
    from fmpy import read_model_description
    from can_emulator.fmu_port import FmuPort
    fmu = next(talkers["fmi2"].glob("*.fmu"))
    x = next(v for v in read_model_description(str(fmu)).modelVariables if v.name == "x")
    port = FmuPort(fmu, [], [("x", x.valueReference, "Real")], step=1e-3, stop_time=1.0)
    try:
        vr = x.valueReference
        assert port._fmi2_variable_names(f"x = #r{vr}# (## 2), #i{vr}#, #r{vr + 99}#") == \
            f"x = x (# 2), #i{vr}#, #r{vr + 99}#"
    finally:
        port.close()


def test_fmi2_messages_reach_their_own_port_and_outlive_it(talkers, fmu_files):
    """fmpy's FMI 2 logger proxy keeps one target per process: two ports alive get each their
    own messages; a port gone leaves nothing dangling — a plain fmpy FMU2Slave instantiated
    afterwards still has its message printed by fmpy (it crashed the process: the proxy pointed
    at the freed callback of a closed port)."""
    from can_emulator.fmu_port import FmuPort
    fmu = next(talkers["fmi2"].glob("*.fmu"))
    a, b = (FmuPort(fmu, [], [], step=1e-3, stop_time=1.0, instance_name=n,
                    log_categories=["logTalk"]) for n in ("a", "b"))
    try:
        a.step_read(1e-3, np.zeros(0))
        a.step_read(1e-3, np.zeros(0))
        b.step_read(1e-3, np.zeros(0))
        talk = lambda port: [text for text in port.log.first if text.startswith("step from")]
        assert len(talk(a)) == 2 and len(talk(b)) == 1
    finally:
        a.close()
        b.close()
    script = textwrap.dedent('''
        import gc, sys
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        from can_emulator.fmu_port import FmuPort
        FmuPort(sys.argv[1], [], [], step=1e-3, stop_time=1.0).close()
        gc.collect()
        junk = [bytearray(64) for _ in range(200000)]     # (reuse the freed memory)
        md = read_model_description(sys.argv[1])
        s = FMU2Slave(guid="{00000000-0000-0000-0000-000000000000}",
                      unzipDirectory=extract(sys.argv[1]),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plain")
        try:
            s.instantiate()
        except Exception as exc:
            print("refused:", exc)
        ''')
    r = subprocess.run([sys.executable, "-c", script, str(fmu_files["joint_bench_fmi2"])],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr[-1500:])
    assert "refused: Failed to instantiate" in r.stdout
    assert "guid" in r.stdout.lower(), r.stdout      # the FMU's own message, printed by fmpy
