"""Your own consumer of a daemon's estimates, decoded from the documented frame layout alone
(docs/daemon.md, "The frame protocol"): struct and zlib, no edge-observer import.

    python examples/own_consumer.py -e tcp/127.0.0.1:7447 [--plant tank] [--count 50]

Prints each estimate's plant, seq, time and its first values, and exits after --count.
"""
import argparse
import json
import struct
import threading
import zlib

import zenoh

HEADER = struct.Struct("<4sBBHQd")  # magic, version, flags, n, seq, t (24 bytes)


def decode(data: bytes):
    """(seq, t, flags, values) of a frame; ValueError for a malformed one."""
    if len(data) < HEADER.size + 4:
        raise ValueError("short frame")
    magic, version, flags, n, seq, t = HEADER.unpack_from(data)
    if magic != b"EOBF" or version != 1 or len(data) != HEADER.size + 4 * n + 4:
        raise ValueError("not a version-1 frame")
    (crc,) = struct.unpack_from("<I", data, len(data) - 4)
    if crc != zlib.crc32(data[:-4]):
        raise ValueError("checksum mismatch")
    return seq, t, flags, struct.unpack_from(f"<{n}f", data, HEADER.size)


ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("-e", "--connect", required=True, help="the daemon's (or a router's) endpoint")
ap.add_argument("--plant", default="*", help="one plant's estimates (default: every plant's)")
ap.add_argument("--count", type=int, default=50, help="estimates to print before exiting")
args = ap.parse_args()

conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
conf.insert_json5("scouting/multicast/enabled", "false")
done, seen, lock = threading.Event(), [0], threading.Lock()


def on_estimate(sample):  # (zenoh's threads: the count under a lock, nothing printed past it)
    seq, t, flags, values = decode(sample.payload.to_bytes())
    source = "PDE observer (fallback)" if flags & 1 else "neural observer"
    with lock:
        if seen[0] >= args.count:
            return
        seen[0] += 1
        print(f"{sample.key_expr} seq {seq} t {t:.6f} s: {len(values)} values, first {values[0]:.6g} ({source})",
              flush=True)
        if seen[0] == args.count:
            done.set()


with zenoh.open(conf) as session:
    sub = session.declare_subscriber(f"edge-observer/{args.plant}/estimate", on_estimate)
    done.wait()
print(f"{seen[0]} estimates")
