"""The shipped access-control example, on loopback: an unauthorised put on an estimate key
never reaches a consumer, while the allowed flows still work."""
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_for

from edge_runtime.demo import free_port
from edge_runtime.protocol import decode_frame, encode_frame

zenoh = pytest.importorskip("zenoh")
CONFIGS = Path(__file__).parents[1] / "edge_runtime" / "configs"


def client(config_name, endpoint, password=None):
    conf = zenoh.Config.from_file(str(CONFIGS / config_name))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if password is not None:
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


def _password(name):
    return re.search(r'password: "([^"]+)"', (CONFIGS / name).read_text()).group(1)



def test_only_the_daemon_publishes_estimates(tmp_path):
    # credentials live outside the repository: written here from the example client configs
    (tmp_path / "credentials.txt").write_text(
        f"sensor:{_password('sensor.json5')}\nconsumer:{_password('consumer.json5')}\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "edge_runtime.cli", "run", "--model", "rd-exp-recurrent",
                             "-c", str(CONFIGS / "daemon-acl.json5"), "-l", endpoint, "--id", "acl"],
                            cwd=tmp_path, stderr=subprocess.PIPE, text=True)
    sessions = []
    try:
        deadline = time.time() + 30
        while True:
            try:
                consumer = client("consumer.json5", endpoint)
                break
            except zenoh.ZError:
                assert proc.poll() is None and time.time() < deadline, proc.stderr.read()[-2000:] if proc.poll() else ""
                time.sleep(0.2)
        sensor = client("sensor.json5", endpoint)
        other_consumer = client("consumer.json5", endpoint)  # (a session's own puts reach its own subscribers)
        sessions += [consumer, sensor, other_consumer]
        got = []
        sub = consumer.declare_subscriber("edge-observer/a/estimate", lambda s: got.append(decode_frame(s.payload.to_bytes())))
        time.sleep(0.5)
        forged = encode_frame(999, 9.0, np.full(101, 42.0))
        sensor.put("edge-observer/a/estimate", forged)  # a sensor may not publish estimates
        other_consumer.put("edge-observer/a/estimate", forged)  # nor may a consumer
        with pytest.raises(zenoh.ZError):  # a wrong password does not even connect
            sessions.append(client("sensor.json5", endpoint, password="wrong"))
        for k in range(1, 4):  # the allowed flow: sensor -> daemon -> consumer
            sensor.put("edge-observer/a/y", encode_frame(k, k * 1.25e-3, [0.1 * k]))
            time.sleep(0.01)
        assert wait_for(lambda: len(got) >= 3), got
        time.sleep(0.3)
        assert [f.seq for f in got] == [1, 2, 3] and all(f.seq != 999 for f in got)
        replies = [r for r in consumer.get("edge-observer/@status/acl", timeout=3.0) if r.ok is not None]
        status = json.loads(replies[0].ok.payload.to_bytes())
        assert status["plants"]["a"]["published"] == 3
        sub.undeclare()
    finally:
        for s in sessions:
            s.close()
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(10) == 0
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
