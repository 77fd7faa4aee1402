"""Test-only stand-in for the co-simulation master: the M03 plant FMU (through fmpy) behind the
six emulated AK nodes and the sensor nodes, stepped in the node runner's thread. The master
(issue 8, built elsewhere) replaces it; this is only enough to show the controller process
keeps the real plant standing through the squat. The nodes deliver MIT setpoints; the MIT law
runs inside the FMU (its setpoint inputs), as the design asks."""
from __future__ import annotations

from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

from can_emulator.sensor_nodes import ImuNode, JointEncoderNode

RECORD = ("base.z", "base.pitch", "base.x", "foot_l.heel.fn", "foot_l.toe.fn", "foot_r.heel.fn",
          "foot_r.toe.fn", "knee_l.q_joint", "knee_l.q", "hip_l.q", "ankle_l.q_joint")


class FmuStepper:
    """One FMU shared by all motors: inputs set per motor, stepped at ``dt`` up to the latest
    requested bus time (bus time t maps to FMU time t - t_first)."""

    def __init__(self, fmu_path, dt: float = 1e-3, record=RECORD):
        md = read_model_description(str(fmu_path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        v3 = md.fmiVersion.startswith("3")
        cls = FMU3Slave if v3 else FMU2Slave
        self.s = cls(guid=md.guid, unzipDirectory=extract(str(fmu_path)),
                     modelIdentifier=md.coSimulation.modelIdentifier, instanceName="ctrl_test")
        self.s.instantiate()
        self._get = self.s.getFloat64 if v3 else self.s.getReal
        self._set = self.s.setFloat64 if v3 else self.s.setReal
        if v3:
            self.s.enterInitializationMode(startTime=0.0)
        else:
            self.s.setupExperiment(startTime=0.0)
            self.s.enterInitializationMode()
        self.s.exitInitializationMode()
        self.dt, self.t, self.t_first = dt, 0.0, None
        self._rec_vr = [self.vr[n] for n in record]
        self.trace: list[tuple] = []

    def set_command(self, motor, p, v, kp, kd, tau, enabled):
        names = [f"{motor}.{k}" for k in ("p_des", "v_des", "kp", "kd", "tau_ff")]
        self._set([self.vr[n] for n in names], [p, v, kp, kd, tau])
        self.s.setBoolean([self.vr[f"{motor}.enable"]], [bool(enabled)])   # an FMI Boolean

    def advance_to(self, t_bus: float) -> None:
        if self.t_first is None:
            self.t_first = t_bus
        target = t_bus - self.t_first
        while self.t + self.dt <= target + 1e-12:
            self.s.doStep(currentCommunicationPoint=self.t, communicationStepSize=self.dt)
            self.t += self.dt
            self.trace.append((self.t, *self._get(self._rec_vr)))

    def get(self, names):
        return self._get([self.vr[n] for n in names])

    def close(self):
        self.s.terminate()
        self.s.freeInstance()


class FmuMotorPlant:
    """The MotorPlant protocol of one motor of the shared FMU."""

    def __init__(self, stepper: FmuStepper, motor: str):
        self.st, self.motor = stepper, motor
        self._out = [f"{motor}.q", f"{motor}.dq", f"{motor}.tau"]

    def set_command(self, p_des, v_des, kp, kd, tau_ff, enabled):
        self.st.set_command(self.motor, p_des, v_des, kp, kd, tau_ff, enabled)

    def advance_to(self, t):
        self.st.advance_to(t)

    def state(self):
        return tuple(self.st.get(self._out))


def fmu_sensor_nodes(stepper: FmuStepper, period: float = 0.002):
    def enc(joint):
        def read(t):
            stepper.advance_to(t)
            return stepper.get([f"{joint}.q_joint"])[0]
        return read

    def imu(t):
        stepper.advance_to(t)
        return tuple(stepper.get(["imu.pitch", "imu.pitch_rate", "imu.ax", "imu.az"]))
    nodes = [JointEncoderNode(j, enc(j), period=period)
             for j in ("knee_l", "ankle_l", "knee_r", "ankle_r")]
    return nodes + [ImuNode(imu, period=period)]
