"""The one model of the foreign test FMUs: a current-driven motor swinging a pendulum.

Deliberately unlike the project's FMUs: its own names, degrees and rpm, a current input, the
angle zero hanging straight down. Both FMU slaves (``shaft_pendulum_fmi2.py`` for pythonfmu,
FMI 2.0; ``shaft_pendulum_fmi3.py`` for pythonfmu3, FMI 3.0) step this class; it is plain
Python so a test can integrate it independently too.

    J theta'' = kt i - m g l sin(theta) - b theta'      (theta in rad inside, deg outside)
    J = m l^2 + rotor_inertia;  brake engaged: b += brake_damping
"""
import math

DEG = math.pi / 180.0
RPM = 2.0 * math.pi / 60.0


class ShaftPendulum:
    def __init__(self):
        self.link_mass = 0.5                  # kg, point mass at link_length
        self.link_length = 0.3                # m
        self.rotor_inertia = 0.002            # kg m^2 at the shaft
        self.viscous_damping = 0.02           # N m s/rad
        self.brake_damping = 5.0              # N m s/rad added while brake_engaged
        self.torque_constant = 0.8            # N m per A at the shaft (its own drive)
        self.gravity = 9.81
        self.initial_angle_deg = 0.0
        self.drive_current = 0.0              # A, input
        self.brake_engaged = False            # input
        self.max_substep = 1e-4               # s, internal RK4 step
        self.theta = 0.0                      # rad
        self.omega = 0.0                      # rad/s
        self.steps = 0

    def reset(self):
        self.theta, self.omega, self.steps = self.initial_angle_deg * DEG, 0.0, 0

    @property
    def inertia(self):
        return self.link_mass * self.link_length ** 2 + self.rotor_inertia

    @property
    def drive_torque(self):
        return self.torque_constant * self.drive_current

    def _accel(self, theta, omega):
        b = self.viscous_damping + (self.brake_damping if self.brake_engaged else 0.0)
        return (self.drive_torque - self.link_mass * self.gravity * self.link_length
                * math.sin(theta) - b * omega) / self.inertia

    def step(self, h):
        """Advance h s (fixed-step RK4 with the input held)."""
        n = max(1, math.ceil(h / self.max_substep - 1e-9))
        dt = h / n
        th, om = self.theta, self.omega
        for _ in range(n):
            k1t, k1o = om, self._accel(th, om)
            k2t, k2o = om + 0.5 * dt * k1o, self._accel(th + 0.5 * dt * k1t, om + 0.5 * dt * k1o)
            k3t, k3o = om + 0.5 * dt * k2o, self._accel(th + 0.5 * dt * k2t, om + 0.5 * dt * k2o)
            k4t, k4o = om + dt * k3o, self._accel(th + dt * k3t, om + dt * k3o)
            th += dt / 6.0 * (k1t + 2 * k2t + 2 * k3t + k4t)
            om += dt / 6.0 * (k1o + 2 * k2o + 2 * k3o + k4o)
        self.theta, self.omega = th, om
        self.steps += 1

    # outputs in the FMU's own units
    @property
    def shaft_angle_deg(self):
        return self.theta / DEG

    @property
    def shaft_speed_rpm(self):
        return self.omega / RPM
