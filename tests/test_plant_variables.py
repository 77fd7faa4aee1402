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
            assert v.name.startswith("z.") and v.unit, (v.name, v.unit)
    fmu_states = [v for v in fmu_variables(plant) if v.storage == "state"]
    assert len(fmu_states) == plant.nx
    assert all(f.unit == s.unit and f.unit for f, s in zip(fmu_states, plant.states))
