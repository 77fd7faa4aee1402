# The compiled build of bus_server.py (can_emulator/compiled.py): the C layout of its socket
# member and the per-frame transport hook, a C method of the compiled bus model's class.
from cpython.bytearray cimport PyByteArray_AS_STRING, PyByteArray_Resize
from cpython.bytes cimport PyBytes_AS_STRING
from libc.string cimport memcpy, memset

from can_emulator.bus_model cimport BusModel, Member

cdef Py_ssize_t _SPEC_SIZE, _BACKLOG_LIMIT


cdef class SocketMember(Member):
    cdef public object sock, backlog, deferred
    cdef public bytearray held
    cdef public int fd, version
    cdef public long long backlog_frames, member_rx_overflow
    cdef public bint reset_seen, send_failed


cdef class BusServer(BusModel):
    cpdef _hand_frame(self, object m, bytes packed, long long t, int flags)
    cdef _hold(self, SocketMember m, long long t, int flags, bytes packed)
