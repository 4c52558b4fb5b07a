"""The frame codec as the runtime names it.  Its one implementation is `sim.frames` (the
byte layout is documented there); this module re-exports it under the names the daemon,
replay, the tests and outside consumers have always imported."""
from sim.frames import (HEADER_SIZE, MAGIC, MAX_VALUES, VERSION, Frame, FrameError,
                        decode_frame, encode_frame, frame_seq, frame_values_unchecked, measurement_problem)

__all__ = ["HEADER_SIZE", "MAGIC", "MAX_VALUES", "VERSION", "Frame", "FrameError", "decode_frame", "encode_frame",
           "frame_seq", "frame_values_unchecked", "measurement_problem"]
