# The compiled build of sensor_protocol.py (can_emulator/compiled.py): the frame packers C
# functions (the sensor nodes call them with C calls), their float arithmetic C doubles,
# the C function they round with.
cdef extern from "math.h":
    double rint(double x)

cpdef bytes pack_encoder(object can_id, double angle, object counter)
cpdef bytes pack_imu_orientation(double pitch, double pitch_rate, object counter)
cpdef bytes pack_imu_accel(double ax, double az, object counter)
