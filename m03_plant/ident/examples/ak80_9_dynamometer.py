"""Worked example of a user plant for ``m03 ident``: an AK80-9 on a dynamometer.

The rig: the motor is driven by its q-axis current ``motor.i_cmd`` (A); its output shaft turns a
flywheel and an eddy-current brake through a torque sensor. Measured: the shaft angle (the
motor's encoder), the current, and the sensor's torque ``sensor.tau``. The nominal model::

    (J_rotor·GR² + J_load)·q̈ = τ_m − b_load·q̇,   τ_m = Kt·GR·i   (delivered through the actuator hook)
    τ_s = J_load·q̈ + b_load·q̇                      (what the sensor transmits to the load)

It is written only with the public model-building API: ``PlantBuilder`` (``link``,
``start_dynamics``, ``input``, ``actuator`` — the drive goes through the ``actuator`` effect hook,
so torque-constant saturation or a delay at ``motor`` and friction at ``shaft`` are candidates of
the loop — and ``output``) and ``m03_plant.params.load_params``. Use it as a model file::

    m03 ident --plant m03_plant/ident/examples/ak80_9_dynamometer.py --data LOG.csv \\
              --columns m03_plant/ident/examples/ak80_9_dynamometer_map.toml

``build(params=None, effects=())``: ``params`` a parameter file path (default: the
``ak80_9_dynamometer.toml`` beside this file) or a dict of overrides of it; ``effects`` a list of
``m03_plant.effects.EffectSpec``. ``CANDIDATES`` restricts the loop to the effects such a drive can
have (the library's actuator and generalised-force effects at ``motor`` and ``shaft``).
"""
from __future__ import annotations

from pathlib import Path

from m03_plant.builder import PlantBuilder
from m03_plant.effects import EffectSpec
from m03_plant.params import ParamFile, load_params

PARAMS = Path(__file__).with_suffix(".toml")

CANDIDATES = [("torque_constant_saturation", "motor"), ("time_delay", "motor"),
              ("coulomb_friction", "shaft"), ("viscous_friction", "shaft"),
              ("load_dependent_friction", "shaft"), ("torque_offset", "shaft"),
              ("stribeck_friction", "shaft"), ("position_ripple", "shaft")]


def build(params=None, effects=()):
    pf = load_params(PARAMS if params is None or isinstance(params, dict) else params)
    if isinstance(params, dict):
        pf = pf.with_overrides(params)
    declared = tuple(EffectSpec(n, w, p) for n, w, p in pf.effects)
    b = PlantBuilder("ak80_9_dynamometer", pf.description, pf, declared + tuple(effects))
    P = b.p
    # the shaft with everything on it; the rotor enters as armature J_rotor*GR^2 (before the sensor)
    b.link("shaft", None, "shaft", (0, 0), 0.0, (0, 0), P("load_inertia"),
           armature=P("rotor_inertia") * P("gear_ratio") ** 2)
    b.start_dynamics()
    i = b.input("motor.i_cmd", "A", "q-axis current command")
    tau_m = b.actuator("motor", "shaft", P("torque_constant") * P("gear_ratio") * i)
    dq, ddq = b.dqc("shaft"), b.ddqc("shaft")
    b.add_force("shaft", -P("load_damping") * dq)
    b.output("shaft.q", b.qc("shaft"), "rad", "output shaft angle (motor encoder)")
    b.output("shaft.dq", dq, "rad/s", "output shaft speed")
    b.output("sensor.tau", P("load_inertia") * ddq + P("load_damping") * dq, "N*m",
             "torque sensor: the torque transmitted to the flywheel and brake")
    b.output("motor.tau", tau_m, "N*m", "torque the motor delivers")
    return b.build()
