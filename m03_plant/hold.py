"""The hold command: MIT setpoints with which a plant stays at its initial state.

``hold_inputs(model)`` gives, for every MIT motor of a ``PlantModel``, ``p_des`` = the motor's
angle in ``initial_state(p)``, ``v_des`` = 0, the hold gains ``HOLD_GAINS``, ``tau_ff`` = the
torque the drive must supply there (``functions["hold_torque"]`` at the motor's coordinate) and
``enable`` = 1. At the initial state this command is an equilibrium (the law's feedback terms
vanish, the feed-forward carries the load) once the motors' t_ff filters, which start at 0, have
passed the feed-forward (a few hundred microseconds); the gains hold it against disturbances.

The FMUs carry these values as the start values of the motors' inputs (``m03_plant.codegen``),
so an importer's default experiment — start values alone, no input set — stands. They are
computed for the parameter values the FMU is built with (``m03 build-fmu --params`` rebuilds
them); an importer that changes a parameter (e.g. ``payload_mass``) and not the inputs gets the
old feed-forward: the gains still hold the robot, with a steady error of the feed-forward
difference over kp.
"""
from __future__ import annotations

import casadi as ca

from .framework import PlantModel

#: Hold gains on the motor output shaft: hip motors carry the torso directly; the AK80-9 knee
#: and ankle motors act through the 3:1 cables, so they need less stiffness for the same joint
#: stiffness (ratio^2 times more at the joint). Motors of other names get the knee's.
HOLD_GAINS = {"hip": (60.0, 2.0), "knee": (30.0, 1.0), "ankle": (30.0, 1.0)}


def hold_gains(motor: str) -> tuple[float, float]:
    """(kp, kd) of ``HOLD_GAINS`` for a motor name (by its prefix; the knee's otherwise)."""
    return HOLD_GAINS[next((k for k in HOLD_GAINS if motor.startswith(k)), "knee")]


def hold_inputs(model: PlantModel, p=None) -> dict[str, float]:
    """Input name -> hold value for every MIT motor of ``model`` at parameters ``p`` (default:
    the model's own values); {} for a model without MIT motors or without ``hold_torque``."""
    mit = {m: c for m, (kind, c) in model.motors.items() if kind == "mit"}
    if not mit or "hold_torque" not in model.functions:
        return {}
    p = model.parameter_values() if p is None else p
    x0 = ca.DM(model.initial_state(p))
    hold = ca.DM(model.functions["hold_torque"](x0, p)).full().ravel()
    out: dict[str, float] = {}
    for m, coord in mit.items():
        i = model.coordinates.index(coord)
        kp, kd = hold_gains(m)
        out.update({f"{m}.p_des": float(x0[i]), f"{m}.v_des": 0.0, f"{m}.kp": kp,
                    f"{m}.kd": kd, f"{m}.tau_ff": float(hold[i]), f"{m}.enable": 1.0})
    return out
