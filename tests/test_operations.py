"""Operations: the TOML config file, systemd supervision (sd_notify), Prometheus metrics and
JSON logs, each on its own in process, then together on one daemon in its own process."""
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
import tomllib
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_for

from edge_runtime import cli

from edge_runtime.serve import run_config
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.histogram import Histogram, latency_buckets
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import Process, free_port, loopback_endpoint
from edge_runtime.core.model import read_model
from edge_runtime.operations.prometheus import DaemonCollector, parse_address
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from edge_runtime.operations.supervision import Notifier

EXAMPLE = Path(cli.__file__).parent / "configs" / "daemon.example.toml"


def run_parser():
    """The `run` subparser: the one definition of the config keys."""
    return cli.build_parser().run_parser


def main(argv, capsys):
    """cli.main in process: (exit status, stdout, stderr)."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


# --- the config file ----------------------------------------------------------------
def test_the_example_config_names_every_key_and_loads(tmp_path):
    keys = run_config.keys(run_parser())
    text = EXAMPLE.read_text()
    named = set(re.findall(r"^#?\s*([a-z_]+) =", text, re.M))
    assert set(keys) <= named, f"keys missing from {EXAMPLE.name}: {set(keys) - named}"
    assert named <= set(keys), f"{EXAMPLE.name} names keys that are no flags: {named - set(keys)}"
    values = run_config.load(str(EXAMPLE), run_parser())
    assert values["model"] == "rd-exp-recurrent" and isinstance(values["max_plants"], int)


def test_flags_override_the_file_and_print_config_round_trips(tmp_path, capsys):
    conf = tmp_path / "d.toml"
    conf.write_text('model = "rd-exp-recurrent"\nmax_plants = 200\nplant = ["a", "b"]\nshadow = true\n'
                    'log_every = 2\nzenoh_config = "zenoh.json5"\n')
    (tmp_path / "zenoh.json5").write_text("{}")
    rc, out, err = main(["run", "--config", str(conf), "--print-config", "--plant", "c", "--max-plants", "5"], capsys)
    assert rc == 0, err
    got = tomllib.loads(out)
    assert got["max_plants"] == 5 and got["plant"] == ["c"]  # the flags win, a list is replaced
    assert got["shadow"] is True and got["log_every"] == 2.0 and got["queue"] == 64  # file, then defaults
    assert got["zenoh_config"] == str(tmp_path / "zenoh.json5")  # relative to the file's folder
    again = tmp_path / "again.toml"
    again.write_text(out)
    rc, out2, err = main(["run", "--config", str(again), "--print-config"], capsys)
    assert rc == 0 and out2 == out, err


@pytest.mark.parametrize("text, words", [("max_plantz = 3", ["unknown key 'max_plantz'"]),
                                         ("max_plants = 0", ["'max_plants'", ">= 1"]),
                                         ("max_plants = 2.5", ["'max_plants'", "whole number"]),
                                         ("shadow = 'yes'", ["'shadow'", "true or false"]),
                                         ("backend = 'gpu'", ["'backend'", "one of"]),
                                         ("plant = 'a'", ["'plant'", "list"]),
                                         ("plant = ['a#b']", ["'plant'"]),
                                         ("[zenoh]\nmode = 'client'", ["unknown key 'zenoh'", "flat"]),
                                         ("max_plants = ", ["not valid TOML"])])
def test_a_bad_config_file_exits_2_naming_the_key_and_the_file(tmp_path, capsys, text, words):
    conf = tmp_path / "bad.toml"
    conf.write_text(text + "\n")
    rc, out, err = main(["run", "--config", str(conf), "--model", "rd-exp-recurrent", "--print-config"], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and str(conf) in lines[0] and all(w in lines[0] for w in words), err


def test_a_config_without_a_model_and_a_missing_file_exit_2(tmp_path, capsys):
    conf = tmp_path / "d.toml"
    conf.write_text("max_plants = 3\n")
    rc, _, err = main(["run", "--config", str(conf), "--print-config"], capsys)
    assert rc == 2 and "--model is required" in err
    rc, _, err = main(["run", "--config", str(tmp_path / "none.toml")], capsys)
    assert rc == 2 and "no such file" in err and len(err.strip().splitlines()) == 1


# --- supervision --------------------------------------------------------------------
class NotifySocket:
    """A fake systemd: a datagram socket in a temp folder, and what came in."""

    def __init__(self, folder: Path):
        self.path = str(folder / "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.got: list[tuple[float, str]] = []

    def collect(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except socket.timeout:
                pass

    def until(self, message: str, timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(m == message for _, m in self.got):
                return True
            self.collect(0.1)
        return False

    def times(self, message: str) -> list[float]:
        return [t for t, m in self.got if m == message]


class BlockingSink(SinkBase):
    """A sink that holds the worker inside `estimate` while `gate` is clear (what a stuck
    downstream does to the daemon)."""

    def __init__(self):
        self.gate, self.inside = threading.Event(), threading.Event()

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.inside.set()
        self.gate.wait(30)


def test_ready_watchdog_from_the_worker_and_stopping(tmp_path):
    """In process: READY after start, WATCHDOG at half the interval from the worker loop, no
    ping while a sink holds the worker, pings again once it lets go, STOPPING at stop."""
    fake = NotifySocket(tmp_path)
    info = read_model("rd-exp-recurrent")
    sink = BlockingSink()
    notifier = Notifier.from_environment({"NOTIFY_SOCKET": fake.path, "WATCHDOG_USEC": "200000"})
    assert notifier.interval == pytest.approx(0.1)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"), extra_sinks=[sink], notifier=notifier)
    d.daemon.start()
    try:
        assert fake.until("READY=1")
        fake.collect(1.0)
        pings = fake.times("WATCHDOG=1")
        assert len(pings) >= 6 and max(np.diff(pings)) < 0.5, np.diff(pings)  # every ~0.1 s
        d.put(d.daemon.keys.key("a", "y"), encode_frame(1, info.h, np.array([0.3], np.float32)))
        assert sink.inside.wait(10)
        fake.collect(0.2)  # a ping sent just before the worker went in may still be queued
        fake.got.clear()
        fake.collect(1.0)
        assert fake.times("WATCHDOG=1") == []  # the worker is stuck: systemd would restart it
        sink.gate.set()
        fake.collect(0.5)
        assert len(fake.times("WATCHDOG=1")) >= 2
    finally:
        sink.gate.set()
        d.daemon.stop()
    fake.collect(0.2)
    assert "STOPPING=1" in [m for _, m in fake.got]


def test_without_notify_socket_nothing_is_sent_and_a_bad_interval_is_refused():
    n = Notifier.from_environment({})
    assert not n.enabled
    n.ready(), n.watchdog(), n.stopping()
    assert n.sent == []
    assert Notifier.from_environment({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).interval is None
    with pytest.raises(ValueError, match="WATCHDOG_USEC"):
        Notifier.from_environment({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "soon"})


# --- metrics ------------------------------------------------------------------------
def _exposition(collector) -> str:
    from prometheus_client import CollectorRegistry, generate_latest

    reg = CollectorRegistry(auto_describe=False)
    reg.register(collector)
    return generate_latest(reg).decode()


def _value(text: str, name: str, labels: str = "") -> float:
    m = re.search(rf"^{re.escape(name)}{re.escape(labels)} (\S+)$", text, re.M)
    assert m, f"{name}{labels} not in the exposition"
    return float(m.group(1))


def test_per_plant_series_stop_at_the_limit_and_the_sums_never_go_down():
    info = read_model("rd-exp-recurrent")
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", evict_after=1.0))
    ys = np.full((3, 4, 1), 0.3, np.float32)
    d.stream(ys, info.h, ["a", "b", "c"])
    d.put(d.daemon.keys.key("a", "y"), b"junk")
    d.drain()
    few, many = _exposition(DaemonCollector(d.daemon, 3)), _exposition(DaemonCollector(d.daemon, 2))
    assert _value(few, "edge_observer_plant_estimates_published_total", '{plant="b"}') == 4
    assert _value(few, "edge_observer_plant_frames_rejected_total", '{plant="a",reason="short"}') == 1
    assert "edge_observer_plant_" not in many and "plant=\"" not in many  # 3 plants > 2: sums only
    for text in (few, many):
        assert _value(text, "edge_observer_estimates_published_total") == 12
        assert _value(text, "edge_observer_frames_received_total") == 13
        assert _value(text, "edge_observer_frames_rejected_total", '{reason="short"}') == 1
        assert _value(text, "edge_observer_plants", '{health="ok"}') == 3
        assert _value(text, "edge_observer_latency_seconds_count") == 12
        assert _value(text, "edge_observer_batch_size_sum") == 12  # plants stepped, in batches of any size
    d.daemon.tick(time.monotonic() + 3600)  # everyone silent for an hour: evicted
    after = _exposition(DaemonCollector(d.daemon, 3))
    assert _value(after, "edge_observer_plants_evicted_total") == 3
    assert _value(after, "edge_observer_estimates_published_total") == 12  # kept after the plants left
    assert _value(after, "edge_observer_frames_rejected_total", '{reason="short"}') == 1


def test_histogram_buckets_and_the_metrics_address():
    b = latency_buckets(1.25e-3)
    assert 1.25e-3 in b and 6.25e-4 in b and 2.5e-3 in b and b == tuple(sorted(b))
    ratios = [hi / lo for lo, hi in zip(b, b[1:])]
    assert b[0] == 5e-5 and b[-1] == 10.0 and max(ratios) <= 1.5 + 1e-9  # issue 37: no 10 -> 25 ms gap
    h = Histogram((1.0, 2.0))
    for v in (0.5, 1.0, 1.5, 3.0):
        h.observe(v)
    assert h.snapshot()["cumulative"] == [2, 3, 4] and h.snapshot()["sum"] == 6.0
    assert parse_address("9464") == ("127.0.0.1", 9464) and parse_address(":9") == ("127.0.0.1", 9)
    assert parse_address("[::1]:80") == ("::1", 80)
    for bad in ("host.example:80", "127.0.0.1:0", "127.0.0.1:x"):
        with pytest.raises(ValueError, match="--metrics"):
            parse_address(bad)


# --- all of it on one daemon in its own process --------------------------------------
def test_one_daemon_under_a_fake_systemd_with_metrics_and_json_logs(tmp_path):
    """`run --config` with a NOTIFY_SOCKET: READY, WATCHDOG pings; a 20-frame replay; the
    scrape equals the status; SIGTERM: STOPPING, exit 0; every stderr line is JSON."""
    from sim.dataset import save
    from sim.generate import generate

    from edge_runtime.wire.zenoh_transport import open_client

    fake = NotifySocket(tmp_path)
    endpoint, mport = loopback_endpoint(), free_port()
    conf = tmp_path / "daemon.toml"
    conf.write_text(f'model = "rd-exp-recurrent"\nid = "ops"\nlisten = ["{endpoint}"]\nmetrics = "127.0.0.1:{mport}"\n'
                    'log_format = "json"\nlog_every = 0.5\nshadow = true\n')
    data = tmp_path / "one.npz"
    save(generate("rd-exp", 1, seed=5, progress=False), data)
    env = dict(os.environ, NOTIFY_SOCKET=fake.path, WATCHDOG_USEC="1000000")
    # not launch.daemon: the file alone says its id and endpoint (flags would override what it checks)
    proc = Process("run", "--config", str(conf), stderr=subprocess.PIPE, env=env)
    try:
        assert fake.until("READY=1"), "no READY"
        fake.collect(1.2)
        assert len(fake.times("WATCHDOG=1")) >= 2
        r = subprocess.run([sys.executable, "-m", "edge_runtime.cli", "replay", str(data), "--instance", "0",
                            "--plant", "p1", "-e", endpoint, "--rate", "200"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        client = open_client(endpoint)
        try:
            def status():
                got = client.get("edge-observer/@status/ops")
                return json.loads(got[0][1]) if got else None

            # the replay sends the whole instance; wait until the daemon has published all of it
            assert wait_for(lambda: (s := status()) and s["plants"]["p1"]["published"]
                            == s["plants"]["p1"]["accepted"] > 0 and s["plants"]["p1"]["queued"] == 0)
            s = status()
            text = urllib.request.urlopen(f"http://127.0.0.1:{mport}/metrics", timeout=10).read().decode()
        finally:
            client.close()
        p = s["plants"]["p1"]
        assert _value(text, "edge_observer_frames_received_total") == p["received"] > 20
        assert _value(text, "edge_observer_plant_frames_accepted_total", '{plant="p1"}') == p["accepted"]
        assert _value(text, "edge_observer_estimates_published_total") == p["published"]
        assert _value(text, "edge_observer_latency_seconds_count") == p["published"]
        assert _value(text, "edge_observer_plant_health", f'{{health="{p["health"]}",plant="p1"}}') == 1
        assert _value(text, "edge_observer_assurance_alarms_total") == p["monitor"]["alarms"]
        assert _value(text, "edge_observer_plant_divergence", '{plant="p1"}') == pytest.approx(
            p["monitor"]["divergence_last"])
        assert re.search(r'^edge_observer_model_info\{.*model="rd-exp-recurrent".*\} 1\.0$', text, re.M)
        assert _value(text, "process_resident_memory_bytes") > 1e6
    finally:
        rc = proc.stop()
    fake.collect(0.3)
    assert rc == 0 and "STOPPING=1" in [m for _, m in fake.got]
    lines = proc.stderr_text().strip().splitlines()
    events = [json.loads(line) for line in lines]  # every line is one JSON object
    assert {"time", "level", "event", "message"} <= set(events[0])
    counters = [e for e in events if e["event"] == "plant_counters" and e.get("plant") == "p1"]
    assert counters and counters[-1]["counters"]["published"] == p["published"]


def test_what_the_daemon_writes_goes_under_the_units_state_directory(tmp_path, monkeypatch):
    """Issue 37: the example's /var/lib/edge-observer/run.rrd and any relative rerun_save resolved
    into folders ProtectSystem=strict makes read-only: the unit restart-looped (exit 2)."""
    conf = tmp_path / "etc" / "line-a.toml"
    conf.parent.mkdir()
    conf.write_text('model = "rd-exp-recurrent"\nrerun_save = "run.rrd"\nrecord_fallbacks = "fallbacks"\n'
                    'zenoh_config = "zenoh.json5"\n')
    state = tmp_path / "var" / "lib" / "edge-observer" / "line-a"
    monkeypatch.setenv("STATE_DIRECTORY", str(state))
    values = run_config.load(str(conf), run_parser())
    assert values["rerun_save"] == str(state / "run.rrd") and values["record_fallbacks"] == str(state / "fallbacks")
    assert values["zenoh_config"] == str(conf.parent / "zenoh.json5")  # what it reads stays beside the file
    monkeypatch.delenv("STATE_DIRECTORY")
    assert run_config.load(str(conf), run_parser())["rerun_save"] == str(conf.parent / "run.rrd")
    example = EXAMPLE.read_text()
    assert "/var/lib/edge-observer/run.rrd" not in example and '# rerun_save = "run.rrd"' in example
