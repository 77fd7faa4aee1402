"""Test harness for FMUs through fmpy's low-level API (``FMU2Slave`` / ``FMU3Slave``).

``Slave`` hides the FMI 2 / FMI 3 differences behind one small interface that never raises on an
FMI error status: every call returns the status, and every message the FMU logs is kept in
``slave.messages`` as ``(status, category, text)``. ``simulate`` runs an open-loop experiment and
returns the outputs by name; the tests use it to compare importers and FMI versions.
"""
from __future__ import annotations

import ctypes
import shutil
import tempfile
from pathlib import Path

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy.fmi3 import FMU3Slave

OK, WARNING, DISCARD, ERROR, FATAL = range(5)


class Slave:
    """One instantiated FMU (FMI 2 or 3, by its modelDescription), with captured logging."""

    def __init__(self, fmu_path: Path | str, instance_name: str = "plant", logging_on=True):
        self.path = Path(fmu_path)
        self.md = read_model_description(str(self.path))
        self.version = int(self.md.fmiVersion[0])
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.variables = {v.name: v for v in self.md.modelVariables}
        self._dir = extract(str(self.path), unzipdir=tempfile.mkdtemp(prefix="m03_fmu_test_"))
        self.messages: list[tuple[int, str, str]] = []
        ident = self.md.coSimulation.modelIdentifier
        if self.version == 2:
            self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self._dir,
                                 modelIdentifier=ident, instanceName=instance_name)
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = fmi2CallbackLoggerTYPE(self._log2)
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(_calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(_free)
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=logging_on)
        else:
            self.fmu = FMU3Slave(guid=self.md.guid, unzipDirectory=self._dir,
                                 modelIdentifier=ident, instanceName=instance_name)
            self.fmu.instantiate(loggingOn=logging_on, logMessage=self._log3)

    # -- logging --
    def _log2(self, env, instance, status, category, message):
        self.messages.append((status, category.decode(), message.decode().replace("%%", "%")))

    def _log3(self, env, status, category, message):
        self.messages.append((status, category.decode(), message.decode()))

    def errors(self) -> list[str]:
        return [m for s, _, m in self.messages if s >= ERROR]

    def last_error(self) -> str:
        errs = self.errors()
        return errs[-1] if errs else ""

    # -- calls that return the status instead of raising --
    def call(self, method: str, *args):
        try:
            getattr(self.fmu, method)(*args)
            return OK
        except FMICallException as e:
            return e.status

    def setup(self, start_time=0.0, stop_time=None):
        """Enter initialisation mode (FMI 2: setupExperiment + enterInitializationMode)."""
        if self.version == 2:
            st = self.call("setupExperiment", None, start_time, stop_time)
            if st != OK:
                return st
            return self.call("enterInitializationMode")
        return self.call("enterInitializationMode", None, start_time, stop_time)

    def init(self, start_time=0.0, stop_time=None, params: dict | None = None):
        """Set params, initialise, enter Step Mode; assert every call is OK."""
        for k, v in (params or {}).items():
            assert self.set(k, v) == OK, self.last_error()
        assert self.setup(start_time, stop_time) == OK, self.last_error()
        assert self.call("exitInitializationMode") == OK, self.last_error()

    def set(self, name: str | list[str], value) -> int:
        """Sets by name; Boolean variables (the motors' enable) through setBoolean with
        value > 0.5, the others as Real/Float64. Returns the worst status."""
        names = [name] if isinstance(name, str) else list(name)
        values = [value] if isinstance(name, str) else list(value)
        boolean = [i for i, n in enumerate(names) if self.variables[n].type == "Boolean"]
        real = [i for i in range(len(names)) if i not in set(boolean)]
        status = OK
        if boolean:
            status = self.call("setBoolean", [self.vr[names[i]] for i in boolean],
                               [bool(values[i] > 0.5) for i in boolean])
            if status > WARNING:
                return status
        if real or not boolean:
            status = max(status, self.set_vr([self.vr[names[i]] for i in real],
                                             [values[i] for i in real]))
        return status

    def set_vr(self, vrs, values) -> int:
        if self.version == 2:
            return self.call("setReal", vrs, values)
        return self.call("setFloat64", vrs, values)

    def get(self, name: str | list[str]):
        """Gets by name; a Boolean comes back as 1.0 or 0.0."""
        names = [name] if isinstance(name, str) else list(name)
        if any(self.variables[n].type == "Boolean" for n in names):
            vals = []
            for n in names:
                if self.variables[n].type != "Boolean":
                    v = self.get_vr([self.vr[n]])
                    vals.append(None if v is None else v[0])
                    continue
                try:
                    vals.append(float(self.fmu.getBoolean([self.vr[n]])[0]))
                except FMICallException:
                    vals.append(None)
            if None in vals:
                return None
        else:
            vals = self.get_vr([self.vr[n] for n in names])
        if vals is None:
            return None
        return vals[0] if isinstance(name, str) else vals

    def get_vr(self, vrs):
        try:
            if self.version == 2:
                return list(self.fmu.getReal(vrs))
            return list(self.fmu.getFloat64(vrs))
        except FMICallException:
            return None

    def do_step(self, t: float, h: float) -> int:
        if self.version == 2:
            return self.call("doStep", t, h)
        try:
            self.fmu.doStep(t, h)
            return OK
        except FMICallException as e:
            return e.status

    def get_state(self):
        return self.fmu.getFMUState() if self.version == 3 else self.fmu.getFMUstate()

    def set_state(self, state) -> int:
        return self.call("setFMUState" if self.version == 3 else "setFMUstate", state)

    def free_state(self, state):
        (self.fmu.freeFMUState if self.version == 3 else self.fmu.freeFMUstate)(state)

    def serialize(self, state) -> bytes:
        s = self.fmu.serializeFMUState(state) if self.version == 3 else \
            self.fmu.serializeFMUstate(state)
        return bytes(s)

    def deserialize(self, data: bytes):
        return self.fmu.deserializeFMUState(data) if self.version == 3 else \
            self.fmu.deSerializeFMUstate(data)

    def close(self):
        try:
            self.fmu.freeInstance()
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_libc = ctypes.CDLL(None)
_libc.calloc.restype = ctypes.c_void_p
_libc.calloc.argtypes = [ctypes.c_size_t, ctypes.c_size_t]
_libc.free.argtypes = [ctypes.c_void_p]


def _calloc(n, size):
    return _libc.calloc(n, size)


def _free(ptr):
    _libc.free(ptr)


def simulate(fmu_path, inputs: dict, t_end: float, h: float, outputs=None, params=None,
             substep: float | None = None) -> dict[str, np.ndarray]:
    """Open-loop run: ``inputs`` maps an input name to a constant or a function of time (held
    over each step); returns ``{"time": ..., name: ...}`` for the outputs (default: all outputs
    and states) sampled at every communication point, including t = 0."""
    params = dict(params or {})
    if substep is not None:
        params["solver.substep"] = substep
    with Slave(fmu_path, logging_on=False) as s:
        names = outputs or [v.name for v in s.md.modelVariables
                            if v.causality == "output" or v.name.startswith("state.")]
        s.init(params=params)
        n = int(round(t_end / h))
        rec = np.empty((n + 1, len(names)))
        fixed = {k: v for k, v in inputs.items() if not callable(v)}
        timed = {k: v for k, v in inputs.items() if callable(v)}
        if fixed:
            assert s.set(list(fixed), list(fixed.values())) == OK, s.last_error()
        vrs = [s.vr[k] for k in names]
        for k in range(n + 1):
            t = k * h
            if timed:
                assert s.set(list(timed), [f(t) for f in timed.values()]) == OK, s.last_error()
            rec[k] = s.get_vr(vrs)
            if k < n:
                assert s.do_step(t, h) == OK, s.last_error()
    out = {"time": np.arange(n + 1) * h}
    out.update({name: rec[:, i] for i, name in enumerate(names)})
    return out


# ---- the generic test plant's FMUs -----------------------------------------------------------

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def pendulum_fmus(tmp_path_factory) -> dict[int, Path]:
    """FMI 2 and FMI 3 FMUs of the MIT-law pendulum test plant, {2: path, 3: path}, built
    once per session (RK4 step from CasADi's own integrator)."""
    from fmu_test_models import casadi_rk4_step, mit_pendulum
    from m03_plant.fmu_build import build_fmu
    model = mit_pendulum()
    step = casadi_rk4_step(model)
    out = tmp_path_factory.mktemp("pendulum_fmus")
    return {v: build_fmu(model, v, out, step_function=step, scheme="rk4") for v in (2, 3)}
