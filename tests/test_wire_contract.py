"""Issue 37, the wire contract and the first hour: the status is replied as application/json with
its schema's version and the package's; the frame checksum is the one docs/protocol's vector
names; a frame of the wrong width is logged once per plant as a WARNING (0.4: rejected frame by
frame at INFO, nothing said)."""
import json
import re
import zlib
from pathlib import Path

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.serve.status import STATUS_VERSION
from edge_runtime.testing.inprocess import InProcessDaemon
from sim import __version__


def test_the_status_over_zenoh_is_json_with_its_versions():
    from edge_runtime.serve.daemon import Daemon
    from edge_runtime.commands.launch import loopback_endpoint
    from edge_runtime.wire.zenoh_transport import build_config, open_client, open_transport

    endpoint = loopback_endpoint()
    d = Daemon(open_transport(build_config(None, [endpoint])), read_model("rd-exp-recurrent"),
               DaemonConfig(daemon_id="wire"))
    d.start()
    try:
        with open_client(endpoint) as client:
            replies = list(client.session.get("edge-observer/@status/wire", timeout=5.0))
        ok = [r.ok for r in replies if r.ok is not None]
        assert len(ok) == 1 and str(ok[0].encoding) == "application/json"
        status = json.loads(ok[0].payload.to_bytes())
        assert status["status_version"] == STATUS_VERSION >= 2 and status["package_version"] == __version__
    finally:
        d.stop()


def test_the_checksum_is_the_documented_crc32_with_its_test_vector():
    doc = (Path(__file__).parents[1] / "docs" / "daemon.md").read_text()
    vector = re.search(r"CRC-32 test vector: `([0-9a-f ]+)` -> `0x([0-9a-f]{8})`", doc)
    assert vector, "docs/daemon.md lacks the CRC-32 test vector"
    body, crc = bytes.fromhex(vector.group(1)), int(vector.group(2), 16)
    assert zlib.crc32(body) == crc
    frame = encode_frame(1, 0.5, [1.0])  # the frame the vector is made of: its body, then its CRC
    assert frame[:-4] == body and int.from_bytes(frame[-4:], "little") == crc


def test_a_frame_of_the_wrong_width_is_a_warning_once_per_plant(caplog):
    info = read_model("rd-exp-recurrent")
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", stale_after=60.0))
    for k in range(1, 6):
        d.put(d.daemon.keys.key("p", "y"), encode_frame(k, k * info.h, [0.1, 0.2, 0.3]))
        d.put(d.daemon.keys.key("q", "y"), encode_frame(k, k * info.h, [0.1, 0.2]))
    d.drain()
    warned = [r for r in caplog.records if r.levelname == "WARNING" and "values, the model wants" in r.message]
    assert sorted(r.plant for r in warned) == ["p", "q"]
    assert d.status()["plants"]["p"]["rejected"]["count"] == 5


def test_run_says_where_it_listens_and_what_a_sensor_puts_where(tmp_path):
    """0.4's `run` printed one line: no endpoints, no key, no frame width."""
    import subprocess

    from edge_runtime.commands.launch import daemon, free_port

    import time

    port = free_port()
    p = daemon("rd-exp-recurrent", "--plant", "tank", "--metrics", f"127.0.0.1:{port}", daemon_id="hello",
               stderr=subprocess.PIPE)  # started: its status answers
    endpoint = p.endpoint
    try:
        time.sleep(0.5)  # (its start lines follow the status's declaration by the warm-up step)
    finally:
        p.stop()
    text = p.stderr_text()
    assert endpoint in text and f"http://127.0.0.1:{port}/metrics" in text
    assert "zenoh: peer mode" in text  # (it said "None mode" where the config leaves the mode to zenoh)
    assert "puts 1 float32 values per frame" in text and "edge-observer/tank/y" in text
    assert "edge-observer/tank/estimate" in text and "edge-observer/@status/hello" in text


def test_frames_carry_their_encoding_and_decode_from_the_schema_file_alone():
    """Issue 37: frames went out as zenoh's bytes, their layout only in prose.  Every frame the
    daemon puts is tagged `application/x-edge-observer-frame;version=1`, and
    docs/frame.schema.json (the codec's own table, `python -m sim.frames --schema`) is enough
    to decode one with struct and zlib alone."""
    import struct
    import time

    import numpy as np

    from edge_runtime.serve.daemon import Daemon
    from edge_runtime.commands.launch import loopback_endpoint
    from edge_runtime.wire.zenoh_transport import build_config, open_client, open_transport
    from sim.frames import ENCODING, frame_schema

    path = Path(__file__).parents[1] / "docs" / "frame.schema.json"
    schema = json.loads(path.read_text())
    assert schema == frame_schema() and schema["encoding"] == ENCODING  # regenerate: python -m sim.frames --schema

    def decode(data: bytes) -> dict:  # nothing but the schema
        out = {f["name"]: struct.unpack_from(f["struct"], data, f["offset"])[0] for f in schema["header"]}
        v = schema["values"]
        n = out[v["count"]]
        out["values"] = list(struct.unpack_from(f"<{n}f", data, v["offset"]))
        end = v["offset"] + 4 * n
        (crc,) = struct.unpack_from(schema["checksum"]["struct"], data, end)
        assert crc == zlib.crc32(data[:end]) and len(data) == end + 4
        return out
    frame = decode(encode_frame(7, 0.25, [1.5, -2.0], flags=1))
    assert (frame["magic"], frame["version"], frame["flags"], frame["seq"], frame["t"], frame["values"]) == \
        (b"EOBF", 1, 1, 7, 0.25, [1.5, -2.0])

    info = read_model("rd-exp-recurrent")
    endpoint = loopback_endpoint()
    d = Daemon(open_transport(build_config(None, [endpoint])), info, DaemonConfig(daemon_id="enc"))
    d.start()
    try:
        with open_client(endpoint) as client:
            got = []
            sub = client.session.declare_subscriber("edge-observer/tank/estimate", got.append)
            for k in range(1, 30):
                client.put("edge-observer/tank/y", encode_frame(k, k * info.h, [0.2]))
                time.sleep(0.01)
                if got:
                    break
            deadline = time.time() + 10
            while not got and time.time() < deadline:
                time.sleep(0.05)
            sub.undeclare()
    finally:
        d.stop()
    assert got and str(got[0].encoding) == ENCODING
    est = decode(got[0].payload.to_bytes())
    assert len(est["values"]) == info.nx and np.all(np.isfinite(est["values"]))
