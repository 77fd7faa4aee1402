"""The foreign FMU (pythonfmu, FMI 2.0 and pythonfmu3, FMI 3.0: its own names, degrees, rpm, a
current input) co-simulated through its shipped wiring by `m03 cosim`, with its own controller
process (python-can + the MIT codec only) holding the shaft at 1 rad. Checked against numbers
the wiring did not produce: the FMU's own degree output (converted here with math.radians), the
FMU's own drive torque (its Kt * current) against the pendulum's static torque m g l sin(q)."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys

import pytest

from foreign_fmu import build_foreign_fmus

M, L, G = 0.5, 0.3, 9.81          # shaft_physics.ShaftPendulum's link


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    return build_foreign_fmus(tmp_path_factory.mktemp("foreign_cosim"))


@pytest.mark.parametrize("version", ["fmi2", "fmi3"])
def test_foreign_fmu_holds_its_target_through_the_master(foreign, tmp_path, version):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "m03_plant.cli", "cosim", "--wiring", str(foreign[version]),
                        "--out", str(out), "--duration", "1.5", "--no-progress", "--no-figures"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout, r.stderr)
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["ended_early"]
    rows = list(csv.DictReader(open(out / "signals.csv")))
    first, last = rows[0], rows[-1]
    assert float(first["shaft_angle_deg"]) == pytest.approx(30.0, abs=1e-9)      # the start value
    q = math.radians(float(last["shaft_angle_deg"]))
    assert q == pytest.approx(1.0, abs=2e-3)                                     # held at 1 rad
    assert abs(float(last["shaft_speed_rpm"])) < 0.05
    # at rest the FMU's own torque (Kt * current, computed inside the FMU) carries the link
    assert float(last["drive_torque"]) == pytest.approx(M * G * L * math.sin(q), rel=1e-2)
    # the controller saw the same angle in its MIT replies (one count of 25/65535 rad)
    replies = list(csv.DictReader(open(out / "controller.csv")))
    assert len(replies) > 200
    assert float(replies[-1]["p"]) == pytest.approx(q, abs=1e-3)
