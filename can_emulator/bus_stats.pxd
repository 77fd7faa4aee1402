# Declarations for the compiled build of bus_stats.py (can_emulator/compiled.py): its classes as
# extension types with C counters, and frame_done a C method the compiled bus model calls per
# frame (bus_model.py cimports BusStats).

cimport cpython.array as carray
from cpython.bytearray cimport PyByteArray_AS_STRING, PyByteArray_Resize
from cpython.bytes cimport PyBytes_AS_STRING
from libc.string cimport memcpy


cdef Py_ssize_t _RECORD_SIZE


cdef class Series:
    cdef public long long n, total, lo, hi
    cdef carray.array _sample   # (private: grown in place compiled, so never exported)
    cdef public object _rng
    cdef public Py_ssize_t cap
    cdef public double _w
    cdef public long long _next
    cpdef add(self, long long v)
    cdef _skip(self)


cdef class IdStats:
    cdef public long long count, bits, busy_ns, lost
    cdef public Series latency


cdef class BusStats:
    cdef public long long bitrate, busy_ns, frames, lost, corrupted, error_frames
    cdef public long long retransmissions, deliveries
    cdef public dict per_id, _slots
    cdef public object dropped
    cdef public Series send_lead
    cpdef frame_done(self, long long can_id, bint extended, long long ident, long long bits,
                     long long dur_ns, long long latency_ns)


cdef class FrameRecord:
    cdef public bytearray records
    cdef public Series latency
    cdef public dict roles, last_command_eof
    cdef public Py_ssize_t full
    cdef public object on_full
    cpdef frame_done(self, long long can_id, bytes data, bytes packed, long long eof)
