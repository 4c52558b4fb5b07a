"""The shipped access-control example, on loopback: an unauthorised put on an estimate key
never reaches a consumer, while the allowed flows still work."""
import json
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_for

from edge_runtime.core.errors import rel_l2_global
from edge_runtime.commands.launch import Process, daemon, loopback_endpoint
from edge_runtime.wire.protocol import decode_frame, encode_frame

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
    endpoint = loopback_endpoint()
    proc = daemon("rd-exp-recurrent", "-c", str(CONFIGS / "daemon-acl.json5"), daemon_id="acl", endpoint=endpoint,
                  wait=False, cwd=tmp_path, stderr=subprocess.PIPE)  # reached below with a user's credentials
    sessions = []
    try:
        consumer = proc.client(endpoint, open_one=lambda ep: client("consumer.json5", ep))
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
        assert proc.stop() == 0


def test_the_cluster_router_keeps_forged_estimates_and_tokens_from_the_members(tmp_path):
    # defect: a standby took the latest estimate from anyone who put on <prefix>/<plant>/estimate;
    # behind the shipped cluster router only daemons put estimates and hold @cluster tokens
    from edge_runtime.testing.localnet import owners
    from edge_runtime.core.model import read_model
    from edge_runtime.core.observers import make_observer
    from sim.generate import generate

    (tmp_path / "credentials.txt").write_text(
        f"daemon:{_password('cluster-daemon.json5')}\nsensor:{_password('sensor.json5')}\n"
        f"consumer:{_password('consumer.json5')}\n")
    endpoint = loopback_endpoint()
    procs = {"router": Process("router", "-c", str(CONFIGS / "cluster-router-acl.json5"), "-l", endpoint, cwd=tmp_path)}
    sessions = []

    def status(member):
        for r in consumer.get(f"edge-observer/@status/{member}", timeout=2.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        return None

    try:
        consumer = procs["router"].client(endpoint, open_one=lambda ep: client("consumer.json5", ep))
        sensor = client("sensor.json5", endpoint)
        sessions += [consumer, sensor]
        for d in ("dA", "dB"):
            procs[d] = daemon("rd-exp-recurrent", "--cluster", "--cluster-warmup", "0.2", "-c",
                              str(CONFIGS / "cluster-daemon.json5"), "--log-every", "3600", daemon_id=d,
                              endpoint=endpoint, connect=True, wait=False, cwd=tmp_path)
        assert wait_for(lambda: all((s := status(d)) and s["cluster"]["serving"] and s["cluster"]["members"] == ["dA", "dB"]
                                    for d in ("dA", "dB")), timeout=30)
        token = sensor.liveliness().declare_token("edge-observer/@cluster/evil")  # refused by the router
        info = read_model("rd-exp-recurrent")
        ys = generate("rd-exp", 2, seed=21, progress=False).y.astype(np.float32)
        plants = [f"p{i}" for i in range(6)]
        for k in range(1, 11):
            for i, p in enumerate(plants):
                sensor.put(f"edge-observer/{p}/y", encode_frame(k, k * info.h, ys[i % 2, k]))
            time.sleep(0.05)
        own = owners({d: status(d) for d in ("dA", "dB")})
        victims = [p for p, ds in own.items() if ds == ["dB"]]
        assert victims
        time.sleep(0.3)
        for p in victims:  # plausible values at a seq the standby saw: only access control stops these
            sensor.put(f"edge-observer/{p}/estimate", encode_frame(10, 10 * info.h, np.full(info.nx, 0.5)))
        time.sleep(0.3)
        procs.pop("dB").send_signal(signal.SIGTERM)
        assert wait_for(lambda: (s := status("dA")) and s["cluster"]["members"] == ["dA"], timeout=15)
        got = {}
        sub = consumer.declare_subscriber("edge-observer/*/estimate",
                                          lambda s: got.setdefault(str(s.key_expr).split("/")[1],
                                                                   decode_frame(s.payload.to_bytes())))
        time.sleep(0.3)
        for i, p in enumerate(plants):
            sensor.put(f"edge-observer/{p}/y", encode_frame(11, 11 * info.h, ys[i % 2, 11]))
        assert wait_for(lambda: all(p in got for p in victims), timeout=10)
        for p in victims:  # warm from dB's real estimate: the uninterrupted observer, not the forgery
            i = plants.index(p)
            ref = make_observer(info)
            want = [ref.push(ys[i % 2, k])[0] for k in range(1, 12)][-1]
            f = got[p]
            assert f.seq == 11
            err = rel_l2_global(f.values.reshape(want.shape), want)
            assert err < 1e-3, err
        s = status("dA")
        assert s["cluster"]["members"] == ["dA"] and s["plants"][victims[0]]["takeovers_warm"] == 1
        sub.undeclare()
        token.undeclare()
    finally:
        for s in sessions:
            s.close()
        for p in procs.values():
            p.stop()
