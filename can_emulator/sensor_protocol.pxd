# The compiled build of sensor_protocol.py (can_emulator/compiled.py): the frame packers C
# functions (the sensor nodes call them with C calls), their float arithmetic C doubles and
# integer arithmetic C ints, the C function they round with; a reader's per-frame decoder,
# SensorDecoder, an extension type whose decode is C on the frame's bytes. (The declarations
# are all here: the .py imports nothing but the standard library.)
cimport cython

from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize

cdef extern from "math.h":
    double rint(double x)


# a frame's bytes from their values (0..255 each) without a Python call (compiled only: the .py
# calls these where it runs compiled, its struct packers otherwise)
cdef inline bytes _c_bytes4(int b0, int b1, int b2, int b3):
    cdef bytes out = PyBytes_FromStringAndSize(NULL, 4)
    cdef unsigned char *p = <unsigned char *>PyBytes_AS_STRING(out)
    p[0] = b0; p[1] = b1; p[2] = b2; p[3] = b3
    return out


cdef inline bytes _c_bytes6(int b0, int b1, int b2, int b3, int b4, int b5):
    cdef bytes out = PyBytes_FromStringAndSize(NULL, 6)
    cdef unsigned char *p = <unsigned char *>PyBytes_AS_STRING(out)
    p[0] = b0; p[1] = b1; p[2] = b2; p[3] = b3; p[4] = b4; p[5] = b5
    return out

@cython.locals(ids=dict)
cdef int _id_crc(object can_id) except? -1
cdef double _round(double x) except? -1
cdef int _i16(double x, double scale) except? -1

@cython.locals(ia=int, ib=int, b0=int, b1=int, b2=int, b3=int, cnt=int, c=int, t=tuple)
cdef bytes _pack_pair(object can_id, double a, double b, double scale_a, double scale_b,
                      object counter)

@cython.locals(pi=double, two_pi=double, count=double, wrapped=double, counts=int,
               half_turn=int, turn=int, lo=int, hi=int, cnt=int, c=int, t=tuple)
cpdef bytes pack_encoder(object can_id, double angle, object counter)
cpdef bytes pack_imu_orientation(double pitch, double pitch_rate, object counter)
cpdef bytes pack_imu_accel(double ax, double az, object counter)


cdef class SensorDecoder:
    cdef readonly object can_id
    cdef readonly int kind, size, crc0
    cdef readonly double scale_a, scale_b

    @cython.locals(n=cython.Py_ssize_t, d=bytearray, t=tuple, ia=int, ib=int, c=int, counter=int)
    cpdef tuple decode(self, object data)
