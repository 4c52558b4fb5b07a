"""The one frame codec: measurement, truth and estimate frames on the wire.

It lives in `sim` (numpy only) so that the tools reading recordings (`observer-sim info`,
`observer-sim label`) decode frames without importing the runtime: nothing imports upward.
The runtime imports it as `edge_runtime.wire.protocol` (the same names).

Byte layout (little-endian), 28 + 4 n bytes:

    offset  size  field
    0       4     magic  b"EOBF"
    4       1     version (1)
    5       1     flags: bit 0 = the estimate comes from the classical (PDE) observer;
                  other bits reserved (0)
    6       2     n: number of float32 values (uint16)
    8       8     seq: sequence number (uint64)
    16      8     t: frame time in seconds (float64)
    24      4n    values (float32)
    24+4n   4     CRC-32 of bytes 0 .. 24+4n (zlib.crc32, uint32)

`decode_frame` raises `FrameError` with a short machine-readable `reason`
(short, long, magic, version, count, checksum) on anything malformed; it does not judge
the values (NaN/Inf are the daemon's business).
"""
from __future__ import annotations

import math
import struct
import zlib
from typing import NamedTuple

import numpy as np

MAGIC = b"EOBF"
VERSION = 1
# the zenoh encoding every frame is put with (issue 37): a consumer can tell a frame from other
# bytes on a key before decoding it; the version follows VERSION
ENCODING = f"application/x-edge-observer-frame;version={VERSION}"
# the byte layout above as data, machine-readable (`frame_schema`, docs/frame.schema.json):
# (name, offset, struct type, meaning); `n` counts the float32 values that follow the header
FIELDS = (("magic", 0, "4s", 'b"EOBF"'), ("version", 4, "B", "1"),
          ("flags", 5, "B", "bit 0: the estimate comes from the classical (PDE) observer; other bits 0"),
          ("n", 6, "H", "number of float32 values"), ("seq", 8, "Q", "sequence number"),
          ("t", 16, "d", "frame time in seconds"))
_HEADER = struct.Struct("<" + "".join(t for _, _, t, _ in FIELDS))  # the table is the layout
HEADER_SIZE = _HEADER.size  # 24
MAX_VALUES = 0xFFFF


def frame_schema() -> dict:
    """The layout as a JSON-able schema (docs/frame.schema.json is this, written by
    `python -m sim.frames --schema`): enough to decode a frame with nothing of this package."""
    return {"name": "edge-observer frame", "encoding": ENCODING, "byte_order": "little",
            "header": [{"name": n, "offset": o, "struct": f"<{t}", "size": struct.calcsize(f"<{t}"), "meaning": m}
                       for n, o, t, m in FIELDS],
            "values": {"offset": HEADER_SIZE, "struct": "<f", "count": "n"},
            "checksum": {"struct": "<I", "after": "values", "algorithm": "CRC-32 (zlib.crc32: ISO-HDLC, poly 0x04C11DB7 "
                         "reflected, init and xorout 0xFFFFFFFF)", "covers": "every byte before it"},
            "size": "28 + 4 n bytes"}


class FrameError(ValueError):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class Frame(NamedTuple):
    seq: int
    t: float
    values: np.ndarray  # float32 [n]
    flags: int = 0


def encode_frame(seq: int, t: float, values, flags: int = 0) -> bytes:
    arr = np.ascontiguousarray(np.asarray(values, dtype="<f4").reshape(-1))
    if arr.size > MAX_VALUES:
        raise ValueError(f"a frame holds at most {MAX_VALUES} values, got {arr.size}")
    if not 0 <= int(seq) < 2**64:
        raise ValueError(f"seq must fit in uint64, got {seq}")
    if not 0 <= int(flags) <= 0xFF:
        raise ValueError(f"flags must fit in one byte, got {flags}")
    body = _HEADER.pack(MAGIC, VERSION, int(flags), arr.size, int(seq), float(t)) + arr.tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def frame_seq(data: bytes) -> int:
    """The sequence number of an encoded frame, from its header alone (no checks): for code
    that only routes or counts frames."""
    return int.from_bytes(data[8:16], "little")


def frame_values_unchecked(data: bytes) -> np.ndarray | None:
    """The values of an encoded frame whose length fits its header, without the checksum or
    the magic (None otherwise): for a hot path that will decode the frame fully before it
    relies on it (a cluster standby keeping estimates)."""
    if len(data) < HEADER_SIZE + 4:
        return None
    n = int.from_bytes(data[6:8], "little")
    if len(data) != HEADER_SIZE + 4 * n + 4:
        return None
    return np.frombuffer(data, "<f4", n, HEADER_SIZE)


def decode_frame(data: bytes) -> Frame:
    data = bytes(data)
    if len(data) < HEADER_SIZE + 4:
        raise FrameError("short", f"frame of {len(data)} bytes is shorter than the {HEADER_SIZE + 4}-byte minimum")
    magic, version, flags, n, seq, t = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameError("magic", f"bad magic {magic!r} (expected {MAGIC!r})")
    if version != VERSION:
        raise FrameError("version", f"unsupported frame version {version} (this runtime speaks {VERSION})")
    expected = HEADER_SIZE + 4 * n + 4
    if len(data) < expected:
        raise FrameError("short", f"frame of {len(data)} bytes, its header announces {n} values ({expected} bytes)")
    if len(data) > expected:
        raise FrameError("long", f"frame of {len(data)} bytes, its header announces {n} values ({expected} bytes)")
    (crc,) = struct.unpack_from("<I", data, expected - 4)
    if crc != zlib.crc32(data[: expected - 4]):
        raise FrameError("checksum", "frame checksum mismatch")
    values = np.frombuffer(data, dtype="<f4", count=n, offset=HEADER_SIZE).astype(np.float32)
    return Frame(int(seq), float(t), values, int(flags))


def measurement_problem(frame: Frame, width: int | None = None, bounds=None) -> str | None:
    """Why a decoded measurement frame cannot be used, or None: its one definition, asked by
    the daemon's intake (`PlantChannel.validate`) and by `observer-sim label`.  `count`: not
    `width` values; `reserved_flags`: a flag bit set (a measurement carries none);
    `non_finite`: a NaN or Inf value or time; `out_of_range`: a value outside `bounds`
    ([(low, high)] per value, the benchmark's measurement bounds)."""
    if width is not None and frame.values.size != width:
        return "count"
    if frame.flags:
        return "reserved_flags"
    values = frame.values.tolist()  # a few floats: plain comparisons beat numpy's per-call cost
    if not all(math.isfinite(v) for v in values) or not math.isfinite(frame.t):
        return "non_finite"
    if bounds is not None and not all(lo <= v <= hi for v, (lo, hi) in zip(values, bounds)):
        return "out_of_range"
    return None


if __name__ == "__main__":  # python -m sim.frames --schema > docs/frame.schema.json
    import json
    import sys

    if sys.argv[1:] != ["--schema"]:
        sys.exit("usage: python -m sim.frames --schema")
    print(json.dumps(frame_schema(), indent=1))
