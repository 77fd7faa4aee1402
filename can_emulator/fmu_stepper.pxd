# The compiled build of fmu_stepper.py (can_emulator/compiled.py): the stepper's C layout and its
# per-step methods as C methods; the native library's FMI calls (native/m03_frame.c, the structure
# fmu_port.py's _Native builds) called directly, the bus model's call_at with a C call.
from can_emulator.ak_node cimport PlantInputs
from can_emulator.bus_model cimport BusModel


cdef extern from "native/m03_frame.c":
    ctypedef struct m03_fmu:
        pass
    int m03_fmu_set_inputs(const m03_fmu *f, const double *u, int *failed)
    int m03_fmu_step_read(m03_fmu *f, double t, double h, double *y, int *failed)


cdef extern from "string.h":
    void *memcpy(void *dest, const void *src, size_t n)


cdef class FmuStepper:
    cdef public long long n_steps, h_ns, record_every, k
    cdef public double h
    cdef public Py_ssize_t row
    cdef public bint done
    cdef public object port
    cdef public BusModel model
    cdef public PlantInputs commands
    cdef readonly object rowbuf, y, chunk   # (their addresses are taken by attach)
    cdef public object fmu_inputs, row_inputs, law, step_late, flush, last_step
    cdef public int substeps
    cdef object _due
    cdef Py_ssize_t _chunk_rows, _row_len
    cdef bint _native_step, _native_inputs
    cdef m03_fmu *_fmu
    cdef int _failed
    cdef double *_y
    cdef double *_u
    cdef double *_row
    cdef double *_rows
    cpdef step(self, long long t_ns)
    cpdef _step_read(self, double h)
    cpdef latch(self)
    cpdef record(self, long long t_ns)
