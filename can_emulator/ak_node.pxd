# The compiled build of ak_node.py (can_emulator/compiled.py): the C layout of the node, its
# counters, the array-backed plant and the in-process host, and the MIT command path's methods as
# C methods, so that a frame from the bus model to the reply queued is C calls throughout.
from can_emulator.ak_protocol cimport MitCodec
from can_emulator.bus_model cimport BusModel, FrameReceiver, LocalPort


cdef class PlantInputs:
    cdef public object u
    cdef double[:] _u           # (u's buffer, written in C)
    cdef public bint changed


cdef class ArrayPlant:
    cdef public double p_des, v_des, kp, kd, tau_ff, law_tau
    cdef public bint enabled
    cdef PlantInputs _inputs
    cdef Py_ssize_t _u_p, _u_v, _u_kp, _u_kd, _u_tau, _u_en
    cdef double[:] _y
    cdef Py_ssize_t _q, _dq, _tau
    cdef double _q_gain, _dq_gain, _tau_gain, _q_bias, _dq_bias, _tau_bias
    cpdef set_command(self, double p_des, double v_des, double kp, double kd, double tau_ff,
                      bint enabled)
    cpdef advance_to(self, double t)
    cpdef tuple state(self)


cdef class NodeStats:
    cdef public long long received, commands, replies, status_frames, malformed, wrong_mode
    cdef public long long ignored_in_rest, ignored_in_fault, dropped_while_zeroing
    cdef public long long watchdog_trips, faults, send_errors


cdef class AkNode:
    cdef public object config, plant, ranges, _watchdog, _send, _send_frame
    cdef public MitCodec _codec
    cdef public NodeStats stats
    cdef public object state, error
    cdef public double temperature, zero_offset
    cdef public object _last_mit, _last_command_time
    cdef public bint _limp
    cdef public object _pending, _zero_until, _zero_return_state, _thermal_time
    cdef public object _next_status, _profile, _next_profile, _status_start, _status_count
    cdef ArrayPlant _array_plant
    cdef LocalPort _port
    # the config values of the per-frame path (AkNodeConfig is frozen)
    cdef bint _mit, _reply_before, _reply_in_rest, _remember_last_command
    cdef long long _motor_id, _reply_id
    cdef int _reply_length
    cdef object _temperature_encoding
    cdef double _processing_latency, _thermal_period, _torque_per_amp
    cdef bint _stock_thermal     # (the stock ThermalModel: its constants, stepped in C)
    cdef double _th_ambient, _th_r, _th_rth, _th_cth, _th_over

    cpdef _plant_set(self, double p_des, double v_des, double kp, double kd, double tau_ff,
                     bint enabled)
    cpdef tuple _plant_state(self)
    cpdef _plant_advance(self, double now)
    cpdef _emit_reply(self, object snap)
    cpdef next_deadline(self)
    cpdef poll(self, double now)
    cpdef _service(self, double now)
    cpdef _go_limp(self, bint enabled)
    cpdef handle_frame(self, long long can_id, object data, double now)
    cpdef _handle_mit(self, long long can_id, Py_ssize_t dlc, bytes data, bint fd, double now)
    cpdef _apply_mit(self, tuple cmd)
    cpdef tuple _snapshot(self)
    cpdef _queue_reply(self, double now, object before)
    cpdef bytes _reply_data(self, object snap)
    cpdef double current_a(self) except? -1
    cpdef _update_thermal(self, double now)


cdef class AkNodeHost(FrameReceiver):
    cdef public AkNode node
    cdef public BusModel model
    cdef bint _scheduled
    cdef long long _sched_ns
    cdef object _due
    cpdef reschedule(self)
    cpdef due(self, long long t_ns)
    cpdef start(self, long long t_ns)
