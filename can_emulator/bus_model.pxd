# The compiled build of bus_model.py (can_emulator/compiled.py): the C layout of its classes on
# the per-frame path (the .py declares its hot methods' local types), and the C it calls directly.
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize
from libc.stdint cimport uint32_t

from can_emulator.bus_stats cimport BusStats, FrameRecord


cdef extern from "native/m03_frame.c":
    int m03_can_frame_bits(const unsigned char *frame)
    int m03_pack_can_frame(void *out, uint32_t can_id, const unsigned char *data, int len)
    int m03_canonical_frame(const unsigned char *frame, void *out, uint32_t *can_id, int *len)


cdef class FrameInfo:
    cdef public object _frame
    cdef public long long can_id
    cdef public int dlc
    cdef public bytes data
    cdef public bytes packed
    cdef public int bits
    cdef public long long arb
    cdef public long long eof_ns
    cdef public long long dur_ns
    cdef public bint extended
    cdef public long long ident
    cdef _init(self, long long can_id, int length, bytes data, int bits, long long bitrate,
               bytes packed)

cdef class Pending:
    cdef public FrameInfo info
    cdef public object owner
    cdef public long long queued_ns
    cdef public long long sof
    cdef public long long eof
    cdef public list receivers
    cdef public long long seq
    cdef _init(self, FrameInfo info, object owner, long long queued_ns)

cdef class Event:
    cdef public long long t, seq
    cdef public object kind, data
    cdef _init(self, long long t, long long seq, object kind, object data)

cdef class Member:
    cdef public int id
    cdef public object name
    cdef public object pid
    cdef public bint joined
    cdef public bint connected
    cdef public bint control_only
    cdef public bint leaving
    cdef public bint recv_own
    cdef public object acceptance
    cdef public dict routes
    cdef public object queue
    cdef public int tx_queue_len
    cdef public int on_wire
    cdef public long long tx_done
    cdef public long long tx_frames
    cdef public long long rx_frames
    cdef public long long rx_overflow
    cdef public long long rx_bus_off
    cdef public long long dropped
    cdef public long long frames_sent
    cdef public object waiting
    cdef public long long last_delivery_ns
    cdef public object state
    cdef public int tec
    cdef public int rec
    cdef public object spec
    cdef public object spec_plan
    cdef public double restart_ms
    cdef public object recovery
    cdef public long long restart_gen
    cdef public bint never_waited_warned
    cdef public bint local   # an in-process member
    cdef public bint in_queued   # listed in its model's _queued
    cdef dict __dict__           # (transport subclasses and tests add attributes)
    cdef object __weakref__      # (weak references to it work, as interpreted)

cdef class FrameReceiver:
    cpdef receive(self, long long t_ns, bytes packed, int flags)

cdef class LocalMember(Member):
    cdef public FrameReceiver receiver
    cdef public object on_frame
    cdef public object on_notice
    cdef public object rejected

cdef class BusModel:
    cdef public object config
    cdef public bint lockstep
    cdef public long long bitrate
    cdef public BusStats stats
    cdef public object rng
    cdef public object faults
    cdef public bint _frame_faults, _corrupt
    cdef public object babbler
    cdef public long long epoch_ns
    cdef public long long tx_latency_ns
    cdef public long long decide_ahead_ns
    cdef public long long vnow
    cdef public long long busy_until
    cdef public dict by_id
    cdef public dict remote
    cdef public int _n_local
    cdef public list _queued
    cdef public bint _rec_nonzero
    cdef public bint _maybe_recovering
    cdef public int next_member_id
    cdef public int joined_ever
    cdef public list events
    cdef public Pending ending
    cdef public list ending_after
    cdef public long long event_seq
    cdef public list _woken_pass
    cdef public dict _frame_cache
    cdef public list frame_hooks
    cdef public list leave_hooks
    cdef public list join_hooks
    cdef dict __dict__           # (transport subclasses and tests add attributes)
    cdef object __weakref__      # (weak references to it work, as interpreted)
    cpdef _hand_frame(self, object m, bytes packed, long long t, int flags)
    # the per-frame path's calls between the model's own methods: C calls (a Python subclass's
    # or an instance's override is still called, as Cython's cpdef dispatch looks it up)
    cpdef bint local_send_frame(self, LocalMember m, object ident, object data,
                                object extended=*) except? -1
    cpdef _enqueue(self, Member m, FrameInfo info, long long t_ns)
    cpdef _on_send(self, Member m, object payload, object t_ns)
    cpdef bint _arbitrate(self, long long now) except? -1
    cpdef _earliest_ready(self)
    cpdef _transmit(self, Pending p, long long sof)
    cpdef _end_of_frame(self, Pending p)
    cpdef _complete(self, Pending p, long long sof, long long eof)
    cpdef _schedule_delivery(self, Member m, object packed, object t, object flags)
    cpdef _deliver(self, Member m, object packed, object t, object flags)
    cpdef _push_event(self, object t, object kind, object data)
    cdef bint _due(self, long long now) except -1
    cdef object _take_due(self, long long now)
    cdef Pending _pop_ending(self)
    cdef _run_item(self, object item)
    cdef object _next_scheduled(self)
    # what an in-process participant (the compiled sensor group, a motor's host) asks
    cpdef long long now(self) except? -1
    cpdef call_at(self, object t_ns, object fn)

cdef class LocalPort:
    cdef public BusModel model
    cdef public LocalMember member
    cpdef bint send_frame(self, object ident, object data, object extended=*) except? -1
