# The compiled build of sensor_nodes.py (can_emulator/compiled.py): the C layout of the readers,
# the nodes and their group, and the C methods of a sensor frame's path (the group's bus event
# -> each node's poll -> its reader -> its LocalPort, the bus model's C method).
from can_emulator.bus_model cimport BusModel, LocalPort
from can_emulator.sensor_protocol cimport pack_encoder, pack_imu_accel, pack_imu_orientation


cdef extern from "math.h":
    double floor(double x)
    double ceil(double x)


cdef class PlantOutput:
    cdef double[:] y             # (the output vector, read in C)
    cdef public Py_ssize_t index
    cdef public double gain, bias
    cdef public bint identity
    cpdef double value(self) except? -1


cdef class ImuOutputs:
    cdef public PlantOutput pitch, rate, ax, az


cdef class _PeriodicNode:
    cdef public double period, phase
    cdef public object _send, _send_frame
    cdef public LocalPort _port
    cdef public bint _started
    cdef public double _start, _next
    cdef public long long _k
    cdef public int counter
    cdef public long long frames_sent, send_errors
    cpdef poll(self, double now)
    cpdef _sample(self, double t)
    cpdef _send_one(self, object arb, object data)


cdef class JointEncoderNode(_PeriodicNode):
    cdef public object joint, can_id
    cdef object _read_angle
    cdef PlantOutput _output
    cpdef _sample(self, double t)


cdef class ImuNode(_PeriodicNode):
    cdef object _read
    cdef ImuOutputs _outputs
    cpdef _sample(self, double t)


cdef class SensorGroup:
    cdef public BusModel model
    cdef public double period, phase
    cdef public list nodes
    cdef public bint plant_running
    cdef public object due
    cpdef poll_at(self, long long t_ns)
