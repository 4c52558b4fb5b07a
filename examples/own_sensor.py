"""Your own sensor: measurement frames to a daemon over zenoh, at the model's rate.

    python examples/own_sensor.py -e tcp/127.0.0.1:7447 [--plant tank] [--frames 400] [--model rd-exp-recurrent]

Plays one simulated plant's boundary measurements (in place of your ADC's), frame k with seq k
and t = k h, as `edge-observer replay` does; a real sensor puts its own values the same way.
"""
import argparse
import json
import time

import zenoh

from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from sim.generate import generate

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("-e", "--connect", required=True, help="the daemon's (or a router's) endpoint")
ap.add_argument("--plant", default="tank", help="the plant id to publish as")
ap.add_argument("--frames", type=int, default=400, help="frames to send (the simulated run repeats)")
ap.add_argument("--model", default="rd-exp-recurrent", help="the daemon's model: its benchmark and rate")
args = ap.parse_args()

info = read_model(args.model)
y = generate(info.benchmark, 1, seed=3, variant=info.meta["variant"], progress=False).y[0, 1:]  # [K, M]
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
conf.insert_json5("scouting/multicast/enabled", "false")
with zenoh.open(conf) as session:
    pub = session.declare_publisher(f"edge-observer/{args.plant}/y")  # one publisher, declared once
    while not pub.matching_status.matching:  # a daemon subscribed
        time.sleep(0.05)
    start = time.perf_counter()
    for k in range(1, args.frames + 1):
        pub.put(encode_frame(k, k * info.h, y[(k - 1) % len(y)]))
        time.sleep(max(0.0, start + k * info.h - time.perf_counter()))
print(f"sent {args.frames} frames to edge-observer/{args.plant}/y at {1 / info.h:g} Hz")
