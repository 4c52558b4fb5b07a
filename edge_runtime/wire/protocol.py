"""The frame codec as the runtime names it.  Its one implementation is `sim.frames` (the
byte layout is documented there); this module re-exports it under the names the daemon,
replay, the tests and outside consumers have always imported."""
from sim.frames import (ENCODING, HEADER_SIZE, MAGIC, MAX_VALUES, VERSION, Frame, FrameError,
                        decode_frame, encode_frame, frame_seq, frame_values_unchecked, measurement_problem)

# zenoh keeps the order of samples on one key, not across keys (the daemon's y and coeffs
# subscribers may run on different threads): a sender's first coefficients get this head start
# over frame 1 (replay, the plant node), which the daemon would otherwise refuse as `no_coeffs`;
# a later update may take effect one frame late when it races its frame
COEFF_HEAD_START_S = 0.2

__all__ = ["COEFF_HEAD_START_S", "ENCODING", "HEADER_SIZE", "MAGIC", "MAX_VALUES", "VERSION", "Frame", "FrameError", "decode_frame", "encode_frame",
           "frame_seq", "frame_values_unchecked", "measurement_problem"]
