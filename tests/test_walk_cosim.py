"""Walking co-simulations: the M03 FMU behind the emulated motors and sensors, the controller
``python -m m03_ctrl --task walk`` in its own process, only CAN; judged from the run folder by
m03_ctrl.walk_report (the FMU's contacts, base and COM)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from can_emulator.cosim import CoSimulation, RunOptions
from can_emulator.wiring import load_wiring
from m03_ctrl.walk_report import walking_claims
from m03_ctrl.walking import load_walk_config, planned_duration

WIRING = Path(__file__).resolve().parents[1] / "can_emulator" / "wirings" / "m03.toml"


def _walk(fmu, out, steps, *extra):
    duration = planned_duration(load_walk_config(), steps)
    bound = load_wiring(WIRING).bind(fmu_path=fmu)
    cmd = [sys.executable, "-m", "m03_ctrl", "--interface", "can_emulator", "--channel",
           bound.bus.get("channel") or "m03", "--task", "walk", "--steps", str(steps),
           "--duration", f"{duration:g}", "--log", str(out / "controller.csv"), *extra]
    s = CoSimulation(bound, fmu, RunOptions(out=out, duration=duration, controller=cmd,
                                            progress=False)).run()
    assert s["status"] == "ok", s["reason"]
    assert s["participants"]["controller"]["returncode"] == 0
    return walking_claims(out)


def test_a_few_steps_in_the_cosimulation(fmu_files, tmp_path):
    c = _walk(fmu_files["m03_fmi3"], tmp_path / "walk3", 3, "--velocity", "0.15")
    assert c["steps_controller"] == 3
    assert c["touchdowns_fmu"] == {"l": 2, "r": 1}        # left, right, left
    assert not c["fell"] and c["fall_contact_max_N"] == 0.0
    assert 0.47 < c["base_z_min_m"] and c["pitch_max_abs_rad"] < 0.1
    assert 0.15 < c["distance_m"] < 0.35                  # three steps of about v T = 7.5 cm
    assert c["virtual_leg_error_bound_m"] < 0.02
    assert c["controller_compute_us"]["n"] > 500
    for f in c["figures"]:
        assert (tmp_path / "walk3" / f).stat().st_size > 10_000


@pytest.mark.slow
def test_twenty_steps_forward_at_0_15_m_s_without_falling(fmu_files, tmp_path):
    c = _walk(fmu_files["m03_fmi3"], tmp_path / "fwd", 20, "--velocity", "0.15")
    assert c["steps_fmu"] >= 20 and c["steps_controller"] == 20
    assert not c["fell"] and c["fall_contact_max_N"] == 0.0
    assert c["pitch_max_abs_rad"] < 0.1 and c["base_z_min_m"] > 0.47
    v = c["step_end"]["v_mean_step"][3:]
    assert all(abs(x - 0.15) < 0.02 for x in v), v


@pytest.mark.slow
def test_back_and_forth_walking(fmu_files, tmp_path):
    c = _walk(fmu_files["m03_fmi3"], tmp_path / "bf", 20, "--velocity", "0.15",
              "--back-and-forth")
    assert c["steps_fmu"] >= 20 and not c["fell"]
    assert abs(c["distance_m"]) < 0.3
    assert c["virtual_leg_error_bound_m"] < 0.02
