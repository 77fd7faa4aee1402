# The compiled build of ak_protocol.py (can_emulator/compiled.py): the rest of the codec is
# compiled as written (the .py stays standard library only, no `import cython`); MitCodec, the
# emulated motor's per-frame arithmetic, is an extension type with its range constants C doubles,
# its methods C methods with typed locals, so that a compiled node calls them with C calls.
cimport cython

cdef long long _P_N, _V_N, _KP_N, _KD_N, _T_N


cdef class MitCodec:
    cdef public object ranges
    cdef public double p_min, p_span, v_min, v_span, kp_min, kp_span, kd_min, kd_span
    cdef public double t_min, t_span

    @cython.locals(d=bytes)
    cpdef tuple command_fields(self, object data)

    @cython.locals(x_p=cython.double, x_v=cython.double, x_t=cython.double,
                   p=cython.longlong, v=cython.longlong, t=cython.longlong)
    cpdef bytes reply(self, object motor_id, object position, object velocity, object torque,
                      object temperature=*, object error=*, object length=*,
                      object temperature_encoding=*)
