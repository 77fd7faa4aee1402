"""`m03 plant` subcommands: info, mjcf, stiffness; bad input gives rc 2 and a message."""
from __future__ import annotations

import mujoco
import pytest

from m03_plant.plant_cli import main


def test_info_lists_io_parameters_and_effects(capsys):
    assert main(["info", "double_pendulum", "--effect", "coulomb_friction@joint1:fc=0.1"]) == 0
    out = capsys.readouterr().out
    for s in ("joint1.tau_cmd", "joint2.q", "link1_mass", "joint1.coulomb_friction.fc", "= 0.1",
              "generalized_force: joint1, joint2"):
        assert s in out


def test_mjcf_writes_a_loadable_model(tmp_path, capsys):
    out = tmp_path / "m03.xml"
    assert main(["mjcf", "m03", "--out", str(out), "--set", "payload_mass=3"]) == 0
    mm = mujoco.MjModel.from_xml_path(str(out))
    assert mm.body_subtreemass[mm.body("torso").id] == 18.6


def test_stiffness_reports_fastest_modes(capsys):
    assert main(["stiffness", "joint_bench"]) == 0
    out = capsys.readouterr().out
    assert "rk4" in out and "stable for h <" in out


def test_bad_input_rc2(capsys):
    assert main(["info", "m03", "--set", "payload_mas=3"]) == 2
    assert "unknown parameter 'payload_mas'" in capsys.readouterr().err
    assert main(["info", "m03", "--set", "payload_mass=heavy"]) == 2
    assert main(["info", "m03", "--effect", "nope@knee_l"]) == 2
    assert "unknown effect 'nope'" in capsys.readouterr().err


def test_largest_stable_step_matches_the_textbook_intervals():
    import numpy as np
    from m03_plant.plant_cli import largest_stable_step
    lam = [-1000.0 + 0j]
    assert largest_stable_step(lam, "euler") == pytest.approx(2.0e-3, rel=1e-9)
    assert largest_stable_step(lam, "rk4") == pytest.approx(2.785293563e-3, rel=1e-6)
    assert largest_stable_step([complex(-1e-3, 1000.0)], "rk4") == pytest.approx(2 * np.sqrt(2) / 1000, rel=1e-3)
