"""The frame codec: round trip for any frame, and every malformed form refused with its reason."""
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_runtime.wire.protocol import HEADER_SIZE, FrameError, decode_frame, encode_frame

values = st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), max_size=300)


@given(seq=st.integers(0, 2**64 - 1), t=st.floats(allow_nan=False), vals=values)
def test_round_trip(seq, t, vals):
    frame = decode_frame(encode_frame(seq, t, vals))
    assert frame.seq == seq and frame.t == t
    np.testing.assert_array_equal(frame.values, np.asarray(vals, dtype=np.float32))


@settings(max_examples=200)
@given(data=st.binary(max_size=200))
def test_random_bytes_never_crash(data):
    try:
        decode_frame(data)
    except FrameError as e:
        assert e.reason in {"short", "long", "magic", "version", "checksum"}


@given(vals=st.lists(st.floats(width=32, allow_nan=False), min_size=1, max_size=50), cut=st.integers(1, 20))
def test_truncated_and_padded(vals, cut):
    good = encode_frame(1, 0.5, vals)
    with pytest.raises(FrameError) as e:
        decode_frame(good[:-cut])
    assert e.value.reason == "short"
    with pytest.raises(FrameError) as e:
        decode_frame(good + b"\0" * cut)
    assert e.value.reason == "long"


@given(pos=st.integers(0, HEADER_SIZE + 4 * 3 - 1), flip=st.integers(1, 255))
def test_any_flipped_byte_is_caught(pos, flip):
    bad = bytearray(encode_frame(7, 1.0, [1.0, 2.0, 3.0]))
    bad[pos] ^= flip
    with pytest.raises(FrameError):
        decode_frame(bytes(bad))


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def test_magic_and_version_reasons():
    good = encode_frame(1, 0.0, [1.0])
    with pytest.raises(FrameError) as e:
        decode_frame(_with_crc(b"XXXX" + good[4:-4]))
    assert e.value.reason == "magic"
    with pytest.raises(FrameError) as e:
        decode_frame(_with_crc(good[:4] + b"\x02" + good[5:-4]))
    assert e.value.reason == "version"


def test_encode_refuses_what_cannot_be_sent():
    with pytest.raises(ValueError):
        encode_frame(-1, 0.0, [1.0])
    with pytest.raises(ValueError):
        encode_frame(0, 0.0, np.zeros(70000))
