"""`edge-observer router` on loopback: sensors, a daemon and consumers, all clients of one
router, meet there; the router exits 0 on SIGTERM."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from edge_runtime.commands import launch
from edge_runtime.commands.launch import Process, loopback_endpoint
from edge_runtime.wire.protocol import decode_frame, encode_frame
from edge_runtime.wire.zenoh_transport import build_config

zenoh = pytest.importorskip("zenoh")
CLI = [sys.executable, "-m", "edge_runtime.cli"]


def _raw_client(endpoint):
    return zenoh.open(build_config(None, [], [endpoint], "client"))


def test_clients_meet_at_the_router():
    endpoint = loopback_endpoint()
    router = Process("router", "-l", endpoint)
    daemon = sensor = consumer = None
    try:
        sensor = router.client(endpoint, open_one=_raw_client)
        # not waited for: the wait below is the check (its status reached through the router)
        daemon = launch.daemon("rd-exp-recurrent", "-m", "client", daemon_id="behind-router", endpoint=endpoint,
                               connect=True, wait=False)
        consumer = router.client(endpoint, open_one=_raw_client)
        got = []
        sub = consumer.declare_subscriber("edge-observer/a/estimate", lambda s: got.append(decode_frame(s.payload.to_bytes())))
        deadline = time.time() + 20
        status = None
        while status is None and time.time() < deadline:  # the daemon's queryable, reached through the router
            for reply in consumer.get("edge-observer/@status/behind-router", timeout=1.0):
                if reply.ok is not None:
                    status = json.loads(reply.ok.payload.to_bytes())
            time.sleep(0.1)
        assert status is not None and daemon.alive()
        for k in range(1, 6):
            sensor.put("edge-observer/a/y", encode_frame(k, k * 1.25e-3, [0.1 * k]))
            time.sleep(0.01)
        deadline = time.time() + 10
        while len(got) < 5 and time.time() < deadline:
            time.sleep(0.05)
        assert [f.seq for f in got] == [1, 2, 3, 4, 5] and all(np.all(np.isfinite(f.values)) for f in got)
        sub.undeclare()
    finally:
        for s in (sensor, consumer):
            if s is not None:
                s.close()
        if daemon is not None:
            assert daemon.stop() == 0
        assert router.stop() == 0


def test_router_refuses_bad_flags():
    r = subprocess.run(CLI + ["router", "--listn", "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--listn" in r.stderr.strip().splitlines()[-1]
