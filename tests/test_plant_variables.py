"""The plants' variables as an FMU exposes them: every state carries its SI unit and says what it
is (the FMU's ``state.*`` variables copy them)."""
from __future__ import annotations

import pytest

from m03_plant.codegen import fmu_variables
from m03_plant.effects import EffectSpec
from m03_plant.models import MODELS, build

# effects that add states, so that effect states are covered too
STATEFUL = {"m03": [EffectSpec("time_delay", "knee_l"), EffectSpec("cable_hysteresis", "ankle_r")],
            "joint_bench": [EffectSpec("time_delay", "knee"), EffectSpec("cable_hysteresis", "knee")]}


@pytest.fixture(scope="module", params=MODELS)
def plant(request):
    return build(request.param, effects=STATEFUL.get(request.param, ()))


def test_every_state_has_its_si_unit_and_a_description(plant):
    floating = "base.x" in plant.coordinates
    expected = {}
    for c in plant.coordinates:
        lin = floating and c in ("base.x", "base.z")
        expected[f"q.{c}"] = "m" if lin else "rad"
        expected[f"dq.{c}"] = "m/s" if lin else "rad/s"
    effect_states = [v for v in plant.states if v.name.startswith("z.")]
    if plant.name in STATEFUL:
        assert effect_states, "the stateful effects added no states"
    for v in plant.states:
        assert v.description and v.description != v.name, v.name
        if v.name in expected:
            assert v.unit == expected[v.name], (v.name, v.unit)
        else:
            assert v.name.startswith(("z.", "d.")) and v.unit, (v.name, v.unit)
    # the MIT motors' firmware t_ff filters: one discrete state per MIT motor, in N*m, last
    mit = [m for m, (kind, _) in plant.motors.items() if kind == "mit"]
    assert plant.discrete == tuple(f"d.{m}.tau_ff_filtered" for m in mit)
    assert all(plant.states[plant.index("states", n)].unit == "N*m" for n in plant.discrete)
    fmu_states = [v for v in fmu_variables(plant) if v.storage == "state"]
    assert len(fmu_states) == plant.nx
    assert all(f.unit == s.unit and f.unit for f, s in zip(fmu_states, plant.states))


def _ak80_protocol_ranges(shared_dir) -> dict[str, tuple[float, float]]:
    """The AK80-9 MIT command ranges as the motor documentation states them (independent of the
    parameter files): 'AK80-9 ranges: p ±12.5 rad, v ±50 rad/s, t ±18 N·m, kp 0…500, kd 0…5.'"""
    import re
    text = (shared_dir / "docs" / "ak_series_can.md").read_text(encoding="utf-8")
    line = next(ln for ln in text.splitlines() if "AK80-9 ranges:" in ln)
    num = r"([0-9.]+)"
    sym = {k: float(re.search(rf"\b{k} ±{num}", line).group(1)) for k in ("p", "v", "t")}
    gain = {k: float(re.search(rf"\b{k} 0…{num}", line).group(1)) for k in ("kp", "kd")}
    return {"p_des": (-sym["p"], sym["p"]), "v_des": (-sym["v"], sym["v"]),
            "tau_ff": (-sym["t"], sym["t"]), "kp": (0.0, gain["kp"]), "kd": (0.0, gain["kd"]),
            "enable": (0.0, 1.0)}


@pytest.mark.parametrize("name", ["m03", "joint_bench"])
def test_mit_inputs_carry_the_protocol_ranges(name):
    """Every MIT input has the AK80-9 protocol's range (hip motors: the same protocol, tau_ff up
    to their own 83 N*m peak of Table 1); the descriptions say where the range comes from and
    that enable is on above 0.5 and an FMI Boolean in the FMU."""
    from conftest import need_shared, shared_dir
    ranges = _ak80_protocol_ranges(need_shared(shared_dir(), "shared folder (docs/ak_series_can.md)"))
    plant = build(name)
    motors = [m for m, (kind, _) in plant.motors.items() if kind == "mit"]
    assert len(motors) == (6 if name == "m03" else 1)
    for m in motors:
        for k, (lo, hi) in ranges.items():
            v = plant.inputs[plant.index("inputs", f"{m}.{k}")]
            if m.startswith("hip") and k == "tau_ff":
                lo, hi = -83.0, 83.0                      # Table 1: 'Hip pitch: 83 N*m'
            assert (v.min, v.max) == (lo, hi), (v.name, v.min, v.max)
            assert lo <= v.start <= hi
            if k == "enable":
                # (the model takes a number; the FMU exposes it as an FMI Boolean)
                assert "> 0.5" in v.description and "FMI Boolean" in v.description, v.description
            else:
                assert "MIT protocol" in v.description, v.description
