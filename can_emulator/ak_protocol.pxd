# The compiled build of ak_protocol.py (can_emulator/compiled.py): the rest of the codec is
# compiled as written (the .py stays standard library only, no `import cython`); MitCodec, the
# emulated motor's per-frame arithmetic, is an extension type with its range constants C doubles,
# its methods C methods with typed locals, so that a compiled node calls them with C calls.
# The client side's per-frame codecs, MitPacker (commands) and MitReplyDecoder (replies), are
# extension types the same way: a controller calls their methods from Python, the bodies run C.
cimport cython

from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize

cdef extern from "math.h":
    double rint(double x)

cdef long long _P_N, _V_N, _KP_N, _KD_N, _T_N


# an 8-byte reply from its bytes' values (0..255 each) without a Python call (compiled only: the
# .py calls it where it runs compiled, its struct packer otherwise)
cdef inline bytes _c_bytes8(int b0, int b1, int b2, int b3, int b4, int b5, int b6, int b7):
    cdef bytes out = PyBytes_FromStringAndSize(NULL, 8)
    cdef unsigned char *q = <unsigned char *>PyBytes_AS_STRING(out)
    q[0] = b0; q[1] = b1; q[2] = b2; q[3] = b3; q[4] = b4; q[5] = b5; q[6] = b6; q[7] = b7
    return out


# int(y) & mask of a double in C where that is exact: (long long)y truncates toward zero as
# int() does for |y| < 2^63, and & on the two's complement is Python's & there; a larger
# magnitude (a value far outside the field's range) goes through Python's exact integers
cdef inline long long _c_wrap(double y, long long mask) except? -1:
    if -9.2e18 < y < 9.2e18:
        return (<long long>y) & mask
    return int(y) & mask


cdef class MitCodec:
    cdef public object ranges
    cdef object _encoding, _offset
    cdef public double p_min, p_span, v_min, v_span, kp_min, kp_span, kd_min, kd_span
    cdef public double t_min, t_span

    @cython.locals(d=bytes)
    cpdef tuple command_fields(self, object data)

    @cython.locals(x_p=cython.double, x_v=cython.double, x_t=cython.double,
                   x_temp=cython.double, r=cython.double,
                   p=cython.longlong, v=cython.longlong, t=cython.longlong, w=cython.longlong)
    cpdef bytes reply(self, object motor_id, object position, object velocity, object torque,
                      object temperature=*, object error=*, object length=*,
                      object temperature_encoding=*)


@cython.locals(y=cython.double, c=cython.longlong)
cdef long long _tcc_count(double x, double lo, double hi, double ratio, long long top) except? -1


cdef class MitPacker:
    cdef readonly object ranges
    cdef double p_lo, p_hi, p_ratio, v_lo, v_hi, v_ratio, kp_lo, kp_hi, kp_ratio
    cdef double kd_lo, kd_hi, kd_ratio, t_lo, t_hi, t_ratio
    cdef long long p_top, v_top, kp_top, kd_top, t_top

    @cython.locals(x_p=cython.double, x_v=cython.double, x_kp=cython.double,
                   x_kd=cython.double, x_t=cython.double, p=cython.longlong, v=cython.longlong,
                   k=cython.longlong, d=cython.longlong, t=cython.longlong)
    cpdef bytes pack(self, object p_des, object v_des, object kp, object kd, object t_ff)


cdef class MitReplyDecoder:
    cdef readonly object temperature_encoding
    cdef object offset
    cdef double p0, ps, pd, v0, vs, vd, t0, ts, td

    @cython.locals(n=cython.Py_ssize_t, d=bytearray, vt=cython.int)
    cpdef tuple decode(self, object data)
