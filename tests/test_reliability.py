"""The reliability figures' own machinery (tests/reliability/): the memory slope and its
uncertainty against two independent least-squares implementations, and a shorter (slow)
version of the long squat co-simulation with its memory sampled on the bus clock.

The full figures (`make reliability`: one simulated hour, then the fault campaign) are in
can_emulator/COSIM.md, "Measured figures"; the fault campaign itself is checked in
test_cosim_faults.py."""
from __future__ import annotations

import json
import random
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "reliability"))
import long_run  # noqa: E402


def test_slope_and_its_standard_error_agree_with_numpy_and_scipy():
    rng = random.Random(3)
    t = [30.0 * i for i in range(40)]
    y = [50_000 + 0.7 * x + rng.gauss(0, 40) for x in t]
    f = long_run.fit_slope(t, y)
    b, a = np.polyfit(t, y, 1)
    ref = stats.linregress(t, y)
    assert f["slope"] == pytest.approx(b, rel=1e-9) == pytest.approx(ref.slope, rel=1e-9)
    assert f["intercept"] == pytest.approx(a, rel=1e-9)
    assert f["stderr"] == pytest.approx(ref.stderr, rel=1e-9)
    assert abs(f["slope"] - 0.7) < 4 * f["stderr"]        # the true slope, within its error
    with pytest.raises(ValueError, match="at least 2"):
        long_run.fit_slope([1.0], [2.0])
    with pytest.raises(ValueError, match="same time"):
        long_run.fit_slope([1.0, 1.0], [2.0, 3.0])


def test_memory_figures_leave_out_the_warm_up_and_report_per_hour():
    # 1 KiB per simulated second after a jump during the warm-up
    samples = [{"t": float(s), "wall_s": s / 2, "master_rss_kib": (9000 if s < 100 else 20000) + s,
                "controller_rss_kib": 3000} for s in range(0, 400, 10)]
    m = long_run.memory_figures(samples, warmup=100)
    assert m["master"]["fit_from_s"] == 100 and m["master"]["samples"] == 30
    assert m["master"]["slope_kib_per_h"] == pytest.approx(3600.0)
    assert m["master"]["slope_stderr_kib_per_h"] == pytest.approx(0.0, abs=1e-6)
    assert m["master"]["growth_over_fit_kib"] == pytest.approx(290.0)
    assert m["controller"]["slope_kib_per_h"] == pytest.approx(0.0, abs=1e-9)
    assert long_run.memory_figures(samples[:3], warmup=100)["master"]["samples"] == 0


def test_analyse_reads_a_run_cut_short(tmp_path, capsys):
    lines = [json.dumps({"t": 10.0 * i, "wall_s": 1.0 * i, "master_rss_kib": 1000 + i,
                         "controller_rss_kib": 500}) for i in range(8)]
    (tmp_path / "memory.jsonl").write_text("\n".join(lines) + '\n{"t": 80.0, "wall')  # cut
    assert long_run.main(["--analyse", str(tmp_path), "--warmup", "20"]) == 0
    out = capsys.readouterr().out
    assert "8 samples to 70 s simulated" in out and "master: RSS" in out


@pytest.fixture(scope="module")
def short_run(fmu_files, tmp_path_factory):
    out = tmp_path_factory.mktemp("reliability") / "run"
    return long_run.run(150.0, 10.0, 60.0, out, fmu_files["m03_fmi3"])


@pytest.mark.slow
def test_short_long_run_master_memory_is_flat(short_run):
    """150 simulated s of repeated squats (27 cycles of 5.5 s): the run ends normally and the
    master's resident memory after the first minute grows by less than 3 MiB per simulated
    minute. (The bounded buffers still filling then — the command->reply latency reservoir and
    the per-ID ones — account for about 1 MiB/min; an unbounded per-frame record, as the bus
    figure's frame timeline was, adds 5 MiB/min.)"""
    s, m = short_run["summary"], short_run["memory"]
    assert s["status"] == "ok", s["reason"]
    assert s["simulated_time_s"] == pytest.approx(150.0)
    assert m["master"]["samples"] >= 9
    assert m["master"]["slope_kib_per_h"] / 60 < 3 * 1024


@pytest.mark.slow
def test_short_long_run_controller_memory_is_flat(short_run):
    """The controller's per-tick timings are running statistics (m03_ctrl.runner.TimingStats),
    not lists: its resident memory grows by less than 0.5 MiB per simulated minute (per-tick
    lists grew it by ~2.3 MiB per minute at 200 Hz)."""
    m = short_run["memory"]
    assert m["controller"]["slope_kib_per_h"] / 60 < 0.5 * 1024


def test_the_repeated_squat_is_the_squat_again_and_again():
    """m03_ctrl --task squat --repeat (the long run's controller): the reference after k cycles
    is the first cycle's, continuous across the cycle boundary (each cycle starts and ends at
    rest in the ready pose); without --repeat the plan ends and holds its last pose."""
    from m03_ctrl.config import load_config
    from m03_ctrl.control import squat_task
    cfg = load_config("m03")
    kinds = {m.joint: m.kind for m in cfg.motors}
    ready = {j: 0.1 * i for i, j in enumerate(kinds)}
    once, rep = squat_task(cfg.squat, kinds), squat_task(cfg.squat, kinds, repeat=True)
    assert once.duration == pytest.approx(5.5) and rep.duration is None
    once.start(2.0, ready)
    rep.start(2.0, ready)
    T = once.plan.duration
    for t in (2.0, 3.1, 4.75, 6.0, 7.4):
        for k in (1, 7, 650):                      # 650 cycles: an hour
            a, b = once.reference(t), rep.reference(t + k * T)
            for j in kinds:
                assert b[j] == pytest.approx(a[j], abs=1e-9)
    for j in kinds:                                # at the boundary: the ready pose, at rest
        end, start = rep.reference(2.0 + T - 1e-9)[j], rep.reference(2.0 + T + 1e-9)[j]
        assert end[0] == pytest.approx(ready[j], abs=1e-9) == start[0]
        assert abs(end[1]) < 1e-6 and abs(start[1]) < 1e-6
    # without repeat, after the plan: its last pose held
    assert once.reference(2.0 + 3 * T)[next(iter(kinds))][0] == pytest.approx(0.0)


def test_repeat_is_for_the_squat_only():
    import subprocess
    r = subprocess.run([sys.executable, "-m", "m03_ctrl", "--task", "hold", "--repeat"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--repeat applies to --task squat only" in r.stderr


def test_long_run_recording_is_decimated_and_the_bus_figure_bounded(fmu_files, tmp_path,
                                                                     monkeypatch):
    """--record-every N keeps one signals row every N master steps (the same values as a full
    recording at those steps); the bus figure reads only the first FIGURE_FRAMES frames of the
    log; the chunked writers give the same signals and the whole CAN log."""
    import can
    from can_emulator import cosim
    from can_emulator.cosim import CoSimulation, CosimError, RunOptions, load_signals
    from can_emulator.wiring import load_wiring
    fmu = fmu_files["m03_fmi3"]
    bound = load_wiring(ROOT / "can_emulator" / "wirings" / "m03.toml").bind(fmu_path=fmu)
    monkeypatch.setattr(cosim, "_CHUNK_ROWS", 7)          # several chunks per file
    runs = {}
    for n in (1, 10):
        out = tmp_path / f"every{n}"
        sim = CoSimulation(bound, fmu, RunOptions(out=out, duration=0.3, progress=False,
                                                  figures=False, record_every=n))
        s = sim.run()
        assert s["status"] == "ok", s["reason"]
        runs[n] = (load_signals(out), s, sim, out)
    full, dec = runs[1][0], runs[10][0]
    assert len(full["time"]) == 301 and len(dec["time"]) == 31
    assert np.allclose(dec["time"], np.arange(31) * 0.01)
    for name in ("base.z", "knee_l.q", "hip_l.kp"):
        assert np.array_equal(dec[name], full[name][::10])
    # the CSV carries the same numbers as the .npy (10 significant digits)
    csv_rows = np.loadtxt(runs[10][3] / "signals.csv", delimiter=",", skiprows=1)
    assert np.allclose(csv_rows, np.load(runs[10][3] / "signals.npy"), rtol=1e-9, atol=1e-12)
    s, sim, out = runs[1][1], runs[1][2], runs[1][3]
    from can_emulator.cosim_figures import read_frame_times
    assert s["frames"] > 500
    assert len(read_frame_times(out / "can.log", 1_000_000, {}, limit=500)[1]) == 500
    assert len(list(can.LogReader(str(out / "can.log")))) == s["frames"]
    with pytest.raises(CosimError, match="record_every"):
        CoSimulation(bound, fmu, RunOptions(out=tmp_path / "bad", duration=0.3, record_every=0))
