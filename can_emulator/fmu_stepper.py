"""The co-simulation master's FMU step: the event on the bus's clock that advances the FMU by one
master step, records the signals row and latches the command vector.

:class:`FmuStepper` is made by :class:`~can_emulator.cosim.CoSimulation` (which keeps the
set-up, the end of the run and the rare paths: a torque-interface motor's MIT law, inputs
through units, the realtime clock's lateness, the signals file). Each step (:meth:`FmuStepper.step`,
at ``t_ns``):

- per sub-step (``substeps``, more than one only for the torque law): the ``law`` and a
  :meth:`~FmuStepper.latch` when there is one, then the FMU's doStep and every output read into
  ``y`` (:meth:`~can_emulator.fmu_port.FmuPort.step_read`'s calls);
- the step counted (``k``), a signals row every ``record_every`` steps (:meth:`~FmuStepper.record`:
  the time into the row buffer, the row buffer into the chunk, ``flush`` when the chunk is full);
- the command vector latched when a motor's command changed it (``commands.changed``; the FMU
  keeps an input's value until it is set again);
- the next step scheduled ``h_ns`` later, or, after the last one or once ``done``, ``last_step``.

Compiled (fmu_stepper.pxd, can_emulator/compiled.py) the per-step path is C: the native
library's ``m03_fmu_step_read`` / ``m03_fmu_set_inputs`` (native/m03_frame.c, on the structure
FmuPort's ``_Native`` made) called directly instead of through ctypes, the row copied with
``memcpy``, the next step scheduled with a C call of the bus model's ``call_at``. Interpreted, or
for a vector the native path cannot take, it makes the same calls through the FmuPort.
"""
from __future__ import annotations

import cython

from .ak_node import PlantInputs
from .bus_model import BusModel


class FmuStepper:
    """The per-step state (``k`` steps made, ``row`` rows in the chunk, ``done``) from the start;
    :meth:`attach` gives it the FMU, the bus and the vectors before the first step."""

    def __init__(self, n_steps: int, h: float, h_ns: int, record_every: int):
        self.n_steps = n_steps
        self.h = h
        self.h_ns = h_ns
        self.record_every = record_every
        self.k = 0
        self.row = 0
        self.done = False
        self._due = self.step         # (the bus event's callable, made once)

    def attach(self, port, model: BusModel, commands: PlantInputs, rowbuf, y, chunk, *,
               fmu_inputs, row_inputs=None, law=None, substeps: int = 1, step_late=None,
               flush, last_step) -> None:
        """``port`` the FmuPort; ``rowbuf`` the signals row (float64: time, outputs, inputs),
        ``y`` the outputs' view into it, ``chunk`` the rows (float64, C order, rowbuf's width);
        ``fmu_inputs()`` the command vector in the FMU's units, ``row_inputs()`` (None: the row
        holds them already) writes them into the row; ``law()`` (None: none) the torque law
        before each of the ``substeps``; ``step_late`` a Series of the lateness (None: lockstep);
        ``flush()`` writes the chunk's rows; ``last_step(t_ns)`` after the last step."""
        if (rowbuf.dtype != "float64" or chunk.dtype != rowbuf.dtype or rowbuf.ndim != 1
                or chunk.shape[1:] != rowbuf.shape or not chunk.flags.c_contiguous
                or not rowbuf.flags.c_contiguous or not chunk.flags.writeable
                or not chunk.flags.aligned or not rowbuf.flags.aligned):
            raise ValueError(f"FmuStepper: the row buffer must be a contiguous float64 vector "
                             f"and the chunk writable C-ordered rows of it (got {rowbuf.dtype} "
                             f"{rowbuf.shape} and {chunk.dtype} {chunk.shape}, writable "
                             f"{chunk.flags.writeable})")
        self.port = port
        self.model = model
        self.commands = commands
        self.rowbuf = rowbuf
        self.y = y
        self.chunk = chunk
        self.fmu_inputs = fmu_inputs
        self.row_inputs = row_inputs
        self.law = law
        self.substeps = substeps
        self.step_late = step_late
        self.flush = flush
        self.last_step = last_step
        self._chunk_rows = len(chunk)
        nat = port._native
        y_addr = nat.address(y, port.n_out, 1)
        self._native_step = y_addr is not None
        # (the inputs in the FMU's units are the command vector itself only with identity units)
        u = fmu_inputs() if row_inputs is None else None
        u_addr = nat.address(u, port.n_in, 0) if u is not None and nat.inputs_ok else None
        self._native_inputs = u_addr is not None
        if cython.compiled:
            self._fmu = cython.cast(cython.pointer(m03_fmu),  # noqa: F821 (fmu_stepper.pxd)
                                    cython.cast(cython.size_t, nat.ref))
            self._y = cython.cast(cython.p_double, cython.cast(cython.size_t, y_addr or 0))
            self._u = cython.cast(cython.p_double, cython.cast(cython.size_t, u_addr or 0))
            self._row = cython.cast(cython.p_double, cython.cast(cython.size_t,
                                                                   rowbuf.ctypes.data))
            self._rows = cython.cast(cython.p_double, cython.cast(cython.size_t,
                                                                    chunk.ctypes.data))
            self._row_len = rowbuf.shape[0]

    @cython.locals(h=cython.double, i=cython.int)
    def step(self, t_ns):
        """The bus's call event of step ``k + 1`` at ``t_ns`` (see the module)."""
        if self.step_late is not None:
            self.step_late.add(max(0, self.model.now() - t_ns))
        h = self.h / self.substeps
        for i in range(self.substeps):
            if self.law is not None:
                self.law()
                self.latch()
            self._step_read(h)
        self.k += 1
        if self.k % self.record_every == 0:
            self.record(t_ns)
        if self.law is None and self.commands.changed:
            # (a vector no command changed since the last latch is not written again: ~4
            # steps in 5 at a 200 Hz controller)
            self.latch()
        if self.k < self.n_steps and not self.done:
            self.model.call_at(t_ns + self.h_ns, self._due)
        else:
            self.last_step(t_ns)

    @cython.locals(t=cython.double, status=cython.int)
    def _step_read(self, h):
        """The FMU's doStep of ``h`` s, then its outputs into ``y``: FmuPort.step_read."""
        port = self.port
        if cython.compiled and self._native_step:
            t = port.time
            status = m03_fmu_step_read(self._fmu, t, h, self._y,  # noqa: F821 (fmu_stepper.pxd)
                                       cython.address(self._failed))
            if status:
                port.raise_step_error(status, h, self._failed)
            port.time = t + h
        else:
            port.step_read(h, self.y)

    @cython.locals(status=cython.int)
    def latch(self):
        """The command vector into the FMU's inputs (FmuPort.set_inputs), ``changed`` cleared."""
        if cython.compiled and self._native_inputs:
            status = m03_fmu_set_inputs(self._fmu, self._u,  # noqa: F821 (fmu_stepper.pxd)
                                        cython.address(self._failed))
            if status:
                self.port.raise_set_inputs_error(status, self._failed)
        else:
            self.port.set_inputs(self.fmu_inputs())
        self.commands.changed = False

    def record(self, t_ns):
        """A signals row at ``t_ns``: the time, the outputs, the inputs as the FMU gets them."""
        if not 0 <= self.row < self._chunk_rows:   # (compiled, a row past it would be written)
            raise RuntimeError(f"FmuStepper.record: row {self.row} is outside the chunk's "
                               f"{self._chunk_rows} rows (its last flush did not empty it)")
        if self.row_inputs is not None:
            self.row_inputs()
        if cython.compiled:
            self._row[0] = t_ns * 1e-9
            memcpy(self._rows + self.row * self._row_len, self._row,  # noqa: F821 (.pxd)
                   self._row_len * cython.sizeof(cython.double))
        else:
            self.rowbuf[0] = t_ns * 1e-9
            self.chunk[self.row] = self.rowbuf
        self.row += 1
        if self.row == self._chunk_rows:
            self.flush()
