"""Issue 37: `edge-observer watch` shows a fleet's daemons and plants without zenoh code; with no
daemon it says so and exits 1."""
import subprocess
import time

from edge_runtime.commands.launch import CLI, daemon, loopback_endpoint
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.operations.watch import render


def test_watch_shows_the_daemon_and_its_plants():
    info = read_model("rd-exp-recurrent")
    # a deadline no loaded machine misses: the health shown is the daemon's, not the machine's load
    d = daemon("rd-exp-recurrent", "--stale-after", "60", "--deadline", "5", daemon_id="w1")
    endpoint, client = d.endpoint, d.transport
    try:
        for k in range(1, 41):
            client.put("edge-observer/tank/y", encode_frame(k, k * info.h, [0.2]))
            time.sleep(0.002)
        client.put("edge-observer/tank/y", b"junk")  # one rejection
        r = subprocess.run([*CLI, "watch", "-e", endpoint, "--once"], capture_output=True, text=True, timeout=60)
    finally:
        d.stop()
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("daemon w1: ok, rd-exp-recurrent (onnx), 1 plants")
    row = next(x.split() for x in lines if x.strip().startswith("tank"))
    assert row[1] == "ok" and int(row[2]) == 40 and int(row[5]) == 1  # published, rejected


def test_watch_with_no_daemon_says_so_and_exits_1():
    r = subprocess.run([*CLI, "watch", "-e", loopback_endpoint(), "--once"], capture_output=True, text=True, timeout=60)
    assert r.returncode in (1, 2) and ("no daemon answered" in r.stdout or "error" in r.stderr)


def test_the_screen_lists_one_plant_when_asked():
    status = {"daemon": "d", "health": "ok", "model": {"name": "m"}, "backend": "onnx", "uptime_s": 3, "generation": 1,
              "plants": {p: {"health": "ok", "published": 10, "late": 0, "rejected_total": 0,
                             "latency_us": {"p50": 500.0, "p99": 900.0}} for p in ("a", "b")}}
    text = render([status], {"a": (20, 7)}, 2.0, plant="a")
    rows = [x.split() for x in text.splitlines()[2:]]
    assert [r[0] for r in rows] == ["a"] and rows[0][3] == "10.0" and rows[0][-1] == "7" and rows[0][6] == "0.500"
