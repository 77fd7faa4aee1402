"""FMI 3.0 Co-Simulation slave (PyPI pythonfmu3) around shaft_physics.ShaftPendulum.

Unlike the FMI 2 slave it declares its units in <UnitDefinitions> (deg and rpm with their SI
factors, A, N.m), so its wiring (``shaft_pendulum_fmi3.toml``) needs no unit strings.
"""
import math

from pythonfmu3 import (Boolean, Fmi3Causality, Fmi3Slave, Fmi3Variability, Float64, Int32, Unit)

from shaft_physics import ShaftPendulum

_PARAMETERS = {  # name -> (variability, unit)
    "link_mass": (Fmi3Variability.fixed, "kg"), "link_length": (Fmi3Variability.fixed, "m"),
    "rotor_inertia": (Fmi3Variability.fixed, "kg.m2"),
    "torque_constant": (Fmi3Variability.fixed, "N.m/A"),
    "initial_angle_deg": (Fmi3Variability.fixed, "deg"), "gravity": (Fmi3Variability.fixed, "m/s2"),
    "viscous_damping": (Fmi3Variability.tunable, "N.m.s/rad"),
    "brake_damping": (Fmi3Variability.tunable, "N.m.s/rad"),
}


def _attr(model, name):
    return lambda: getattr(model, name)


def _set(model, name):
    return lambda v: setattr(model, name, v)


class ShaftPendulumFmi3(Fmi3Slave):
    author = "m03-cosim tests"
    description = "Current-driven motor swinging a pendulum; degrees and rpm (a foreign FMU)"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        m = self.model = ShaftPendulum()
        self.time = 0.0
        self.register_units([
            Unit("kg", kg=1), Unit("m", m=1), Unit("kg.m2", kg=1, m=2),
            Unit("N.m/A", kg=1, m=2, s=-2, A=-1), Unit("m/s2", m=1, s=-2),
            Unit("N.m.s/rad", kg=1, m=2, s=-1, rad=-1), Unit("A", A=1), Unit("N.m", kg=1, m=2, s=-2),
            Unit("deg", rad=1, factor=math.pi / 180.0),
            Unit("rpm", rad=1, s=-1, factor=2.0 * math.pi / 60.0),
        ])
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous))
        for name, (variability, unit) in _PARAMETERS.items():
            self.register_variable(Float64(name, causality=Fmi3Causality.parameter,
                                           variability=variability, unit=unit,
                                           getter=_attr(m, name), setter=_set(m, name)))
        self.register_variable(Float64("drive_current", causality=Fmi3Causality.input, unit="A",
                                       getter=_attr(m, "drive_current"),
                                       setter=_set(m, "drive_current")))
        self.register_variable(Boolean("brake_engaged", causality=Fmi3Causality.input,
                                       variability=Fmi3Variability.discrete,
                                       getter=_attr(m, "brake_engaged"),
                                       setter=_set(m, "brake_engaged")))
        for name, unit in (("shaft_angle_deg", "deg"), ("shaft_speed_rpm", "rpm"),
                           ("drive_torque", "N.m")):
            self.register_variable(Float64(name, causality=Fmi3Causality.output, unit=unit,
                                           getter=_attr(m, name)))
        self.register_variable(Int32("step_count", causality=Fmi3Causality.output,
                                     variability=Fmi3Variability.discrete, getter=_attr(m, "steps")))

    def exit_initialization_mode(self):
        self.model.reset()

    def do_step(self, current_time, step_size):
        self.model.step(step_size)
        self.time = current_time + step_size
        return True
