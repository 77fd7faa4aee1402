"""FMI 2.0 Co-Simulation slave (PyPI pythonfmu) around shaft_physics.ShaftPendulum.

pythonfmu writes no units, so the wiring (``shaft_pendulum_fmi2.toml``) says them: degrees, rpm,
a current with its torque constant.
"""
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Boolean, Integer, Real

from shaft_physics import ShaftPendulum

_PARAMETERS = {  # name -> variability
    "link_mass": Fmi2Variability.fixed, "link_length": Fmi2Variability.fixed,
    "rotor_inertia": Fmi2Variability.fixed, "torque_constant": Fmi2Variability.fixed,
    "initial_angle_deg": Fmi2Variability.fixed, "gravity": Fmi2Variability.fixed,
    "viscous_damping": Fmi2Variability.tunable, "brake_damping": Fmi2Variability.tunable,
}


def _attr(model, name):
    return lambda: getattr(model, name)


def _set(model, name):
    return lambda v: setattr(model, name, v)


class ShaftPendulumFmi2(Fmi2Slave):
    author = "m03-cosim tests"
    description = "Current-driven motor swinging a pendulum; degrees and rpm (a foreign FMU)"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        m = self.model = ShaftPendulum()
        for name, variability in _PARAMETERS.items():
            self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                        variability=variability, getter=_attr(m, name),
                                        setter=_set(m, name)))
        self.register_variable(Real("drive_current", causality=Fmi2Causality.input,
                                    getter=_attr(m, "drive_current"), setter=_set(m, "drive_current")))
        self.register_variable(Boolean("brake_engaged", causality=Fmi2Causality.input,
                                       variability=Fmi2Variability.discrete,
                                       getter=_attr(m, "brake_engaged"), setter=_set(m, "brake_engaged")))
        for name in ("shaft_angle_deg", "shaft_speed_rpm", "drive_torque"):
            self.register_variable(Real(name, causality=Fmi2Causality.output, getter=_attr(m, name)))
        self.register_variable(Integer("step_count", causality=Fmi2Causality.output,
                                       variability=Fmi2Variability.discrete,
                                       getter=_attr(m, "steps")))

    def exit_initialization_mode(self):
        self.model.reset()

    def do_step(self, current_time, step_size):
        self.model.step(step_size)
        return True
