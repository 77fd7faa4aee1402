"""m03 sweep: the spec (checked before anything runs), and a sweep of short joint-bench runs on a
LocalCluster with two workers — one made to fail, a re-run that skips the complete ones, a
changed parameter that re-runs only its run, the same run on two workers byte-identical."""
from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from can_emulator import sweep as sw
from can_emulator.sweep import SpecError, load_spec

DURATION = 0.3


def _spec(tmp_path: Path, body: str, name="sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


@pytest.fixture(scope="module")
def jb_fmu(fmu_files) -> Path:
    if "joint_bench_fmi3" not in fmu_files:
        pytest.fail("joint_bench_fmi3.fmu not built (make fmu)")
    return fmu_files["joint_bench_fmi3"]


def _base(fmu: Path, extra: str = "") -> str:
    return (f'[base]\nwiring = "joint_bench"\nfmu = "{fmu}"\nduration = {DURATION}\n'
            f'figures = false\nargs = {{ move-time = 0.2 }}\n{extra}\n')


# ----------------------------------------------------------------------------------------------
# the spec (no cluster)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("body, key, problem", [
    ('[grid]\nstart.cable_dampin = [1.0]', "grid.start.cable_dampin[0]",
     "unknown FMU variable 'cable_dampin'; did you mean 'cable_damping'"),
    ('[grid]\nbogus = [1]', "grid.bogus", "unknown parameter 'bogus'"),
    ('[grid]\n"start.cable_damping" = []', "grid.start.cable_damping", "non-empty list"),
    ('[grid]\nfaults.loss = [0.0, 2.0]', "grid.faults.loss[1]", "a probability in [0, 1]"),
    ('[grid]\nseed = [-1]', "grid.seed[0]", "integer >= 0"),
    ('[[run]]\nname = "a b"', "run[0].name", "letters, digits"),
    ('[[run]]\nname = "x"\n[[run]]\nname = "x"', "run[1].name", "given twice (also by run[0].name)"),
    ('[[run]]\nnam = "x"', "run[0].nam", "unknown key; did you mean 'name'"),
    ('[run]\nname = "x"', "run", "write [[run]]"),
    ('[[run]]\nname = "x"\nclock = "fast"', "run[0].clock", "lockstep, realtime"),
    ('[[run]]\nname = "x"\nstart = { "knee.q" = 0.1 }', 'run[0].start.knee.q', "knee.q"),
    ('[[figure]]\nfile = "f.png"\nx = "start.nope"\ny = "frames"', "figure[0].x",
     "not a parameter of the runs"),
    ('[grid]\nseed = [0, 1]\n[[figure]]\nfile = "f.png"\nx = "seed"\ny = "tracking.kne.rms_rad"',
     "figure[0].y", "did you mean 'tracking.knee.rms_rad'"),
    ('[sweep]\nworkrs = 2', "sweep.workrs", "did you mean 'workers'"),
    ('[sweep]\nmetric = "real_time_factr"', "sweep.metric", "did you mean 'real_time_factor'"),
])
def test_spec_errors_name_the_key(tmp_path, jb_fmu, body, key, problem):
    p = _spec(tmp_path, _base(jb_fmu) + body)
    with pytest.raises(SpecError) as e:
        load_spec(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: {key}: "), msg
    assert problem in msg, msg


def test_spec_missing_files(tmp_path, jb_fmu):
    p = _spec(tmp_path, '[base]\nwiring = "nowhere.toml"\n')
    with pytest.raises(SpecError, match=r"base.wiring: .*/nowhere.toml: wiring file not found "
                                        r"\(shipped wirings, by name: .*joint_bench"):
        load_spec(p)
    p = _spec(tmp_path, '[base]\nwiring = "joint_bench"\nfmu = "missing.fmu"\n')
    with pytest.raises(SpecError, match=r"base.fmu: FMU file not found: .*missing.fmu"):
        load_spec(p)
    with pytest.raises(SpecError, match="sweep spec not found"):
        load_spec(tmp_path / "none.toml")
    p = _spec(tmp_path, '[base\nwiring = "x"\n')
    with pytest.raises(SpecError, match="not valid TOML"):
        load_spec(p)


def test_cli_bad_spec_exit_2_runs_nothing(tmp_path, jb_fmu, capsys):
    p = _spec(tmp_path, _base(jb_fmu) + '[grid]\nstart.cable_dampin = [1.0]')
    out = tmp_path / "out"
    assert sw.main([str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "grid.start.cable_dampin[0]" in err[0]
    assert not out.exists()


def test_expansion_names_and_commands(tmp_path, jb_fmu):
    p = _spec(tmp_path, _base(jb_fmu, 'start = { cable_pretension = 250.0 }') + """
        [[run]]
        name = "lo"
        args.target = "0.2"
        [[run]]
        name = "hi"
        args = { target = ["knee_l=0.4"], verbose = true, quiet = false }
        [grid]
        "start.cable_damping" = [50, 100.5]
        seed = [3]
        """)
    s = load_spec(p)
    assert [r.name for r in s.runs] == ["lo_cable_damping-50_seed-3", "lo_cable_damping-100.5_seed-3",
                                        "hi_cable_damping-50_seed-3", "hi_cable_damping-100.5_seed-3"]
    assert s.swept == ["args.target", "start.cable_damping", "seed", "args.verbose", "args.quiet"]
    r = s.runs[3]
    assert r.params == {"args.target": ["knee_l=0.4"], "args.verbose": True, "args.quiet": False,
                        "start.cable_damping": 100.5, "seed": 3}
    assert r.start == {"cable_pretension": 250.0, "cable_damping": 100.5}
    # the wiring's command, then the base's arguments, then the run's (false left out)
    assert r.command[-5:] == ["--move-time", "0.2", "--target", "knee_l=0.4", "--verbose"]
    assert "--quiet" not in r.command
    args = r.cosim_args(Path("w.toml"), Path("o"))
    assert args[args.index("--seed") + 1] == "3"
    assert args[args.index("--duration") + 1] == repr(DURATION)
    # the derived wiring is a wiring m03 cosim reads, with the run's start values
    from can_emulator.wiring import load_wiring
    wf = tmp_path / "w.toml"
    wf.write_text(r.wiring_text)
    w = load_wiring(wf)
    assert w.start["cable_damping"] == (100.5, None)
    assert w.controller["command"] == r.command
    # grid alone: names are the slugs; no runs, no grid: "base"
    s = load_spec(_spec(tmp_path, _base(jb_fmu) + '[grid.faults]\nloss = [0.0, 0.01]\n', "g.toml"))
    assert [r.name for r in s.runs] == ["loss-0", "loss-0.01"]
    assert s.runs[1].faults["loss"] == 0.01
    assert [r.name for r in load_spec(_spec(tmp_path, _base(jb_fmu), "b.toml")).runs] == ["base"]


def test_hash_changes_only_for_the_changed_run(tmp_path, jb_fmu):
    body = _base(jb_fmu) + '[[run]]\nname = "a"\nstart.cable_damping = DAMP\n[[run]]\nname = "b"\n'
    a = load_spec(_spec(tmp_path, body.replace("DAMP", "50.0"), "a.toml"))
    b = load_spec(_spec(tmp_path, body.replace("DAMP", "60.0"), "b.toml"))
    assert a.run("a").spec_hash != b.run("a").spec_hash
    assert a.run("b").spec_hash == b.run("b").spec_hash
    c = load_spec(_spec(tmp_path, body.replace("DAMP", "50.0").replace(
        f"duration = {DURATION}", "duration = 0.4"), "c.toml"))
    assert c.run("b").spec_hash != a.run("b").spec_hash


def test_worker_without_the_files_records_the_run_failed(tmp_path, jb_fmu):
    s = load_spec(_spec(tmp_path, _base(jb_fmu)))
    task = sw.make_task(s, s.runs[0], tmp_path / "out")
    task["needs"].append(str(tmp_path / "not-on-this-worker.fmu"))
    m = sw.execute_run(task)
    assert m["status"] == "failed" and "not-on-this-worker.fmu not found" in m["error"]
    assert sw.read_marker(tmp_path / "out" / "runs" / "base")["error"] == m["error"]


# ----------------------------------------------------------------------------------------------
# a sweep on a LocalCluster with two workers
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster
    import dask
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


SWEEP_RUNS = """
[[run]]
name = "hold"
args.target = "0.3"
[[run]]
name = "hold_again"          # the same run under another name: byte-identical results
args.target = "0.3"
[[run]]
name = "soft"
args.target = "0.3"
start.cable_damping = {damping}
[[run]]
name = "broken"              # the controller refuses its config: the run ends early
args.config = "no_such_config"
[[figure]]
file = "knee_rms.png"
x = "start.cable_damping"
y = "tracking.knee.rms_rad"
"""


def _rows(out: Path) -> dict:
    with open(out / "summary.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def _mtimes(out: Path, names) -> dict:
    return {n: ((out / "runs" / n / sw.MARKER).stat().st_mtime_ns,
                (out / "runs" / n / "can.log").stat().st_mtime_ns) for n in names}


def test_sweep_on_local_cluster(tmp_path, jb_fmu, client):
    out = tmp_path / "sweep"
    spec = _spec(tmp_path, _base(jb_fmu) + SWEEP_RUNS.format(damping=20.0))
    s = load_spec(spec)
    res = sw.run_sweep(s, out, client=client, progress=False, log=lambda _s: None)
    assert sorted(res.ran) == ["broken", "hold", "hold_again", "soft"] and res.skipped == []
    rows = _rows(out)
    assert list(rows) == ["hold", "hold_again", "soft", "broken"]
    for n in ("hold", "hold_again", "soft"):
        r = rows[n]
        assert r["status"] == "ok", r
        assert float(r["simulated_time_s"]) == pytest.approx(DURATION)
        assert float(r["tracking.knee.rms_rad"]) > 0 and float(r["real_time_factor"]) > 0
        assert r["error"] == ""
        assert (out / "runs" / n / "summary.json").is_file()
    # the failed run: its error in the table, in its run folder, and in summary.md
    b = rows["broken"]
    assert b["status"] == "ended_early"
    assert "controller exited with code" in b["error"]
    assert "no_such_config" in (out / "runs" / "broken" / "controller.out").read_text()
    assert sw.read_marker(out / "runs" / "broken")["error"] == b["error"]
    md = (out / "summary.md").read_text()
    assert "| broken |" in md and "## Runs not ok" in md and b["error"].split(";")[0] in md
    assert rows["soft"]["start.cable_damping"] == "20"
    assert set(res.failed) == {"broken"}
    # determinism: the same run twice, run concurrently on two workers, byte-identical
    ha, hb, so = (out / "runs" / n for n in ("hold", "hold_again", "soft"))
    workers = {rows["hold"]["worker"], rows["hold_again"]["worker"]}
    assert (ha / "can.log").read_bytes() == (hb / "can.log").read_bytes(), workers
    assert np.array_equal(np.load(ha / "signals.npy"), np.load(hb / "signals.npy"))
    # ... and the comparison can fail: the softer cable moves differently
    assert not np.array_equal(np.load(ha / "signals.npy"), np.load(so / "signals.npy"))
    # the run folder repeats the run: its wiring and command are recorded
    m = sw.read_marker(ha)
    assert m["cosim_command"][:2] == ["m03", "cosim"] and (ha / "sweep_wiring.toml").is_file()
    assert [p.name for p in (out / "figures").glob("*.png")] == ["knee_rms.png"]

    # the same spec again: the complete runs are skipped (their folders untouched), the failed
    # one runs again
    before = _mtimes(out, ["hold", "hold_again", "soft"])
    res2 = sw.run_sweep(load_spec(spec), out, client=client, progress=False, log=lambda _s: None)
    assert res2.ran == ["broken"] and sorted(res2.skipped) == ["hold", "hold_again", "soft"]
    assert _mtimes(out, ["hold", "hold_again", "soft"]) == before
    assert _rows(out)["hold"]["status"] == "ok" and _rows(out)["broken"]["status"] == "ended_early"

    # a changed parameter re-runs only that run (and the failed one)
    spec.write_text(_base(jb_fmu) + SWEEP_RUNS.format(damping=40.0))
    before = _mtimes(out, ["hold", "hold_again"])
    soft_before = json.loads((so / "summary.json").read_text())["tracking"]
    res3 = sw.run_sweep(load_spec(spec), out, client=client, progress=False, log=lambda _s: None)
    assert sorted(res3.ran) == ["broken", "soft"]
    assert _mtimes(out, ["hold", "hold_again"]) == before
    rows = _rows(out)
    assert rows["soft"]["status"] == "ok" and rows["soft"]["start.cable_damping"] == "40"
    assert json.loads((so / "summary.json").read_text())["tracking"] != soft_before
    assert sw.read_marker(so)["spec_hash"] == load_spec(spec).run("soft").spec_hash


def test_cli_on_an_existing_scheduler(tmp_path, jb_fmu, client, capsys):
    """`m03 sweep --scheduler ADDRESS`: the runs go to that cluster (here the module's
    LocalCluster, reached by its address like any remote one)."""
    spec = _spec(tmp_path, _base(jb_fmu) + '[grid]\nseed = [5]\n')
    out = tmp_path / "out"
    addr = client.scheduler.address
    assert sw.main([str(spec), "--out", str(out), "--scheduler", addr, "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert f"1 run(s) on {addr}" in cap.err and "1/1 runs ok" in cap.out
    m = sw.read_marker(out / "runs" / "seed-5")
    assert m["status"] == "ok" and m["worker"] in client.scheduler_info()["workers"]
    assert "--seed" in m["cosim_command"] and "5" in m["cosim_command"]
    # again: nothing to run, the same table
    assert sw.main([str(spec), "--out", str(out), "--scheduler", addr, "--no-progress"]) == 0
    assert "(0 run now, 1 already complete)" in capsys.readouterr().out


def test_run_timeout_stops_the_run(tmp_path, jb_fmu):
    """A run over [sweep] run_timeout is stopped (SIGINT: m03 cosim writes what it has) and
    recorded failed (run in this process, as a worker runs it)."""
    spec = _spec(tmp_path, '[sweep]\nrun_timeout = 0.5\n' + _base(jb_fmu).replace(
        f"duration = {DURATION}", "duration = 30"))
    s = load_spec(spec)
    m = sw.execute_run(sw.make_task(s, s.runs[0], tmp_path / "out"))
    assert m["status"] == "failed" and m["error"].startswith("stopped after run_timeout = 0.5 wall s")
    assert sw.read_marker(tmp_path / "out" / "runs" / "base")["error"] == m["error"]


def test_cli_list(tmp_path, jb_fmu, capsys):
    spec = _spec(tmp_path, _base(jb_fmu) + '[grid]\nseed = [0, 1]\n')
    assert sw.main([str(spec), "--out", str(tmp_path / "o"), "--list"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split("\t")[:2] for ln in lines] == [["seed-0", "to run"], ["seed-1", "to run"]]


@pytest.mark.slow
def test_a_worker_dying_is_recorded_and_the_others_complete(tmp_path, jb_fmu, client):
    """A run whose controller kills its Dask worker (the co-simulation's parent): Dask gives up
    on it after its second worker died too (allowed-failures 1); the run is recorded failed
    with the error, the other run completes."""
    killer = ('["{python}", "-c", "import os, psutil; '
              'psutil.Process(os.getppid()).parent().kill()"]')
    spec = _spec(tmp_path, _base(jb_fmu) + f"""
        [[run]]
        name = "killer"
        command = {killer}
        [[run]]
        name = "fine"
        args.target = "0.3"
        """)
    out = tmp_path / "sweep"
    res = sw.run_sweep(load_spec(spec), out, client=client, progress=False, log=lambda _s: None)
    rows = _rows(out)
    assert rows["fine"]["status"] == "ok", rows["fine"]
    assert rows["killer"]["status"] == "failed"
    assert "KilledWorker" in rows["killer"]["error"]
    assert sw.read_marker(out / "runs" / "killer")["error"] == rows["killer"]["error"]
    assert res.failed == ["killer"]
    # (the nannies restart the killed workers; tasks sent meanwhile wait for them)


@pytest.mark.slow
def test_recorded_command_repeats_the_run_outside_dask(tmp_path, jb_fmu, client):
    """The command in a run's sweep_run.json, run by hand (`m03 cosim`, no Dask, another
    folder), gives the same CAN log and signals byte for byte."""
    import shutil
    import subprocess
    import sys
    spec = _spec(tmp_path, _base(jb_fmu, 'start = { cable_damping = 70.0 }') +
                 '[grid]\nseed = [2]\nfaults.loss = [0.05]\n')
    out = tmp_path / "sweep"
    res = sw.run_sweep(load_spec(spec), out, client=client, progress=False, log=lambda _s: None)
    assert not res.failed
    name = res.rows[0]["name"]
    cmd = sw.read_marker(out / "runs" / name)["cosim_command"]
    again = tmp_path / "again"
    cmd[cmd.index("--out") + 1] = str(again)
    m03 = Path(sys.executable).with_name("m03")
    exe = [str(m03)] if m03.is_file() else [shutil.which("m03")]
    r = subprocess.run([*exe, *cmd[1:]], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = out / "runs" / name, again
    assert (a / "can.log").read_bytes() == (b / "can.log").read_bytes()
    assert np.array_equal(np.load(a / "signals.npy"), np.load(b / "signals.npy"))
    assert json.loads((a / "bus_stats.json").read_text())["lost"] > 0   # the seeded fault acted


def test_a_foreign_folder_in_the_way_is_not_touched(tmp_path, jb_fmu):
    s = load_spec(_spec(tmp_path, _base(jb_fmu)))
    out = tmp_path / "out"
    mine = out / "runs" / "base" / "my_notes.txt"
    mine.parent.mkdir(parents=True)
    mine.write_text("keep me")
    m = sw.execute_run(sw.make_task(s, s.runs[0], out))
    assert m["status"] == "failed" and "not a run folder" in m["error"]
    assert mine.read_text() == "keep me" and sw.read_marker(mine.parent) is None
    row = sw.summary_row(s.runs[0], out, m)
    assert row["status"] == "failed" and row["error"] == m["error"]


def test_out_must_be_a_sweep_folder(tmp_path, jb_fmu, capsys):
    spec = _spec(tmp_path, _base(jb_fmu))
    other = tmp_path / "other"
    other.mkdir()
    (other / "summary.csv").write_text("not mine")
    assert sw.main([str(spec), "--out", str(other)]) == 2
    assert "not a sweep folder" in capsys.readouterr().err
    assert (other / "summary.csv").read_text() == "not mine"
    (tmp_path / "afile").write_text("")
    assert sw.main([str(spec), "--out", str(tmp_path / "afile")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


@pytest.mark.skipif(sw._PRCTL is None, reason="PR_SET_PDEATHSIG is Linux only")
def test_a_run_process_gets_sigint_when_its_worker_dies(tmp_path):
    """The run's process is started like a worker starts m03 cosim (the same preexec, the same
    SIGINT handler line); SIGKILL on its parent makes it see KeyboardInterrupt."""
    import signal
    import subprocess
    import sys
    import time
    flag, ready = tmp_path / "got_sigint", tmp_path / "ready"
    child = (f"{sw._COSIM_MAIN.split('from can_emulator')[0]}import time\n"
             f"open({str(ready)!r}, 'w').write('1')\n"
             f"try:\n    time.sleep(60)\nexcept KeyboardInterrupt:\n"
             f"    open({str(flag)!r}, 'w').write('1')\n")
    parent = (f"import subprocess, sys, time\nfrom can_emulator import sweep\n"
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}], "
              f"preexec_fn=sweep._die_with_parent)\nprint(p.pid, flush=True)\ntime.sleep(60)\n")
    par = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True)
    pid = int(par.stdout.readline())
    deadline = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < deadline:   # its handler is set
        time.sleep(0.05)
    par.send_signal(signal.SIGKILL)
    par.wait()
    deadline = time.monotonic() + 30
    while not flag.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = subprocess.run(["kill", "-0", str(pid)], capture_output=True).returncode == 0
    if alive:
        subprocess.run(["kill", str(pid)])
    assert flag.exists(), "the orphaned run process did not get SIGINT"


def test_default_figures_one_per_parameter_that_varies(tmp_path, jb_fmu):
    s = load_spec(_spec(tmp_path, _base(jb_fmu) + '[grid]\nseed = [0, 1]\nargs.target = ["0.3"]\n'))
    rows = [{"name": r.name, **r.params, "status": "ok", sw.DEFAULT_METRIC: 0.1 * (i + 1)}
            for i, r in enumerate(s.runs)]
    rows.append({"name": "x", "seed": 9, "args.target": "0.3", "status": "failed"})
    figs = sw.default_figures(s, rows)
    assert [(f.x, f.y, f.file) for f in figs] == [
        ("seed", sw.DEFAULT_METRIC, f"{sw.DEFAULT_METRIC}_vs_seed.png")]
    assert sw.write_sweep_figures(s, rows, tmp_path) == [f"figures/{figs[0].file}"]
    assert (tmp_path / "figures" / figs[0].file).stat().st_size > 1000


def test_table_shows_the_value_each_run_has(tmp_path, jb_fmu):
    """A parameter a run does not set shows the value it has all the same (the base's, the
    wiring's), not a blank."""
    s = load_spec(_spec(tmp_path, _base(jb_fmu, 'start = { cable_damping = 80.0 }') +
                        '[[run]]\nname = "a"\n[[run]]\nname = "b"\nstart.cable_damping = 20.0\n'
                        'args.move-time = 0.5\nseed = 4\n'))
    rows = {r.name: sw.summary_row(r, tmp_path / "nothing", None, s.swept) for r in s.runs}
    assert s.swept == ["start.cable_damping", "args.move-time", "seed"]
    assert rows["a"]["start.cable_damping"] == 80.0 and rows["b"]["start.cable_damping"] == 20.0
    assert rows["a"]["args.move-time"] == 0.2 and rows["b"]["args.move-time"] == 0.5
    assert rows["a"]["seed"] == 0 and rows["b"]["seed"] == 4      # a: the wiring's bus seed
    assert rows["a"]["status"] == "not run"
