"""Issue 34, items 4 and 13: one credential per sensor (a sensor puts only its own plants'
keys), the shipped template is the generator's output, consumers may query `@status/**`, and
a plant whose seqs two sources fight over is reported `contested`.  On 0.4 the shared
`sensor` user could put `y` for every plant, a consumer's `@status/**` query was refused, and
a forger's frames ahead of the real ones made the real frames `out_of_order` with health `ok`."""
import json
import subprocess
import time

import numpy as np
import pytest
from helpers import wait_for
from test_access_control import CONFIGS, _password, client

from edge_runtime.cli import main
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import daemon, loopback_endpoint
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame

zenoh = pytest.importorskip("zenoh")


def test_the_shipped_template_is_the_generators_output(capsys):
    first = (CONFIGS / "daemon-acl.json5").read_text().splitlines()[2]
    args = first.split("edge-observer acl ", 1)[1].split()
    assert main(["acl", *args]) == 0
    assert capsys.readouterr().out == (CONFIGS / "daemon-acl.json5").read_text()


@pytest.mark.parametrize("bad", ["sensor", "=a", "sensor=", "sen sor=a", "sensor=a/b", "sensor=*"])
def test_a_bad_sensor_entry_is_one_line_and_exit_2(bad, capsys):
    assert main(["acl", "--sensor", bad]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_sensor_puts_only_its_own_plants_and_consumers_query_status_wildcards(tmp_path):
    (tmp_path / "credentials.txt").write_text(
        f"sensor:{_password('sensor.json5')}\nsensor-b:{_password('sensor-b.json5')}\n"
        f"consumer:{_password('consumer.json5')}\n")
    endpoint = loopback_endpoint()
    proc = daemon("rd-exp-recurrent", "-c", str(CONFIGS / "daemon-acl.json5"), daemon_id="acl", endpoint=endpoint,
                  wait=False, cwd=tmp_path, stderr=subprocess.PIPE)  # reached below with a user's credentials
    sessions = []
    try:
        consumer = proc.client(endpoint, open_one=lambda ep: client("consumer.json5", ep))
        sensor_a, sensor_b = client("sensor.json5", endpoint), client("sensor-b.json5", endpoint)
        sessions += [consumer, sensor_a, sensor_b]
        time.sleep(0.5)
        for k in range(1, 4):
            sensor_a.put("edge-observer/a/y", encode_frame(k, k * 1.25e-3, [0.1 * k]))  # its own plant
            sensor_b.put("edge-observer/b/y", encode_frame(k, k * 1.25e-3, [0.1 * k]))  # its own plant
            sensor_b.put("edge-observer/a/y", encode_frame(100 + k, 1.0, [50.0]))  # another's: refused by zenoh
            sensor_b.put("edge-observer/a/reset", b"")  # refused
            sensor_a.put("edge-observer/c/y", encode_frame(k, k * 1.25e-3, [0.1]))  # a plant it has no right to
            time.sleep(0.02)

        def status():
            replies = [r for r in consumer.get("edge-observer/@status/**", timeout=3.0) if r.ok is not None]
            return json.loads(replies[0].ok.payload.to_bytes()) if replies else None

        assert wait_for(lambda: (s := status()) and s["plants"].get("a", {}).get("published") == 3
                        and s["plants"].get("b", {}).get("published") == 3)
        time.sleep(0.3)
        s = status()
        assert set(s["plants"]) == {"a", "b"}, s["plants"].keys()
        a = s["plants"]["a"]
        assert a["received"] == 3 and a["resets_requested"] == 0 and a["rejected_total"] == 0
    finally:
        for sess in sessions:
            sess.close()
        assert proc.stop() == 0


def test_two_sources_fighting_over_a_plants_seqs_make_it_contested(caplog):
    info = read_model("rd-exp-recurrent")
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    key = d.daemon.keys.key("p", "y")
    rng = np.random.default_rng(0)
    for k in range(1, 41):  # an honest sensor
        d.put(key, encode_frame(k, k * info.h, [0.3 + 0.01 * k]))
    d.drain()
    time.sleep(0.55)  # one judging window (plant.CONTEST_WINDOW_S)
    d.daemon.tick()
    assert d.status()["plants"]["p"]["health"] == "ok"
    forged = 1000
    for k in range(41, 61):  # a forger ahead of the real seqs, at 10x the rate
        for _ in range(10):
            forged += 1
            d.put(key, encode_frame(forged, forged * info.h, [float(rng.uniform(0, 1))]))
        d.put(key, encode_frame(k, k * info.h, [0.3 + 0.01 * k]))
        d.drain()
    time.sleep(0.55)
    d.daemon.tick()
    p = d.status()["plants"]["p"]
    assert p["health"] == "contested" and p["contested"] == 1 and p["out_of_order"] == 20
    assert any("two sources fight" in r.message for r in caplog.records)
    for k in range(forged + 1, forged + 21):  # one source again
        d.put(key, encode_frame(k, k * info.h, [0.3]))
    d.drain()
    time.sleep(0.55)
    d.daemon.tick()
    assert d.status()["plants"]["p"]["health"] == "ok"
