# Declarations for the compiled build of bus_model.py (can_emulator/compiled.py): the exact frame
# length, native/m03_frame.c, called directly instead of through ctypes.
cdef extern from "native/m03_frame.c":
    int m03_can_frame_bits(const unsigned char *frame)
