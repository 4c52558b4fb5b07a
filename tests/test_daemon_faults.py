"""Issue 34, items 2, 6, 10, 11, 13: the daemon's own failures.  A worker that raises is
counted, logged and kept alive, and a dead or stuck one is reported; a sink that raises does
not stop the others; a canary whose plants left decides nothing; a scrape builds plant
statuses outside the lock and a slow or excess HTTP request is dropped; fallback episodes
never share or overwrite a file; evicted plants' recorder buffers go; numeric flags are
bounded.  On 0.4 each of these failed (the worker thread died on the first exception; the
canary raised TypeError; statuses were built under `Daemon.lock`; ...)."""
import socket
import threading
import time

import numpy as np
import pytest
from helpers import wait_for

from edge_runtime.operations import prometheus
from edge_runtime.cli import main
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.operations.fallback_recorder import FallbackRecorder
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import free_port
from edge_runtime.lifecycle.gate import Canary, _Judged
from edge_runtime.core.model import read_model
from edge_runtime.core.channel import PlantChannel
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from edge_runtime.core.slot import ModelSlot


@pytest.fixture(scope="module")
def info():
    return read_model("rd-exp-recurrent")


def _feed(d, plant, start, n):
    for k in range(start, start + n):
        d.put(d.daemon.keys.key(plant, "y"), encode_frame(k, k * 1.25e-3, [0.3 + 0.01 * k]))
    d.drain()


class Raising(SinkBase):
    def __init__(self):
        self.calls = 0

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.calls += 1
        raise OSError("the disk is gone")


class Counting(SinkBase):
    def __init__(self):
        self.n = 0

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.n += 1


def test_a_failing_sink_is_counted_and_the_next_sinks_still_get_every_estimate(info):
    bad, after = Raising(), Counting()
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"), [bad, after])
    _feed(d, "p", 1, 20)
    s = d.status()
    assert s["plants"]["p"]["published"] == 20 and after.n == 20 and bad.calls == 20
    assert s["sink_errors"] == {"Raising": 20} and s["health"] == "ok"


class FakeNotifier:
    def __init__(self):
        self.pings = 0

    def watchdog(self):
        self.pings += 1

    def ready(self):
        pass

    def stopping(self):
        pass

    def close(self):
        pass


def test_a_worker_that_keeps_failing_is_degraded_stops_the_watchdog_and_recovers(info, monkeypatch):
    notifier = FakeNotifier()
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"), notifier=notifier)
    real = d.daemon.worker.work_once
    broken = threading.Event()
    broken.set()

    def work_once():
        if broken.is_set():
            raise RuntimeError("a defect")
        return real()

    monkeypatch.setattr(d.daemon.worker, "work_once", work_once)
    monkeypatch.setattr("edge_runtime.operations.supervision.WORKER_FAILING_S", 0.2)
    d.start_worker()
    try:
        assert wait_for(lambda: d.status()["health"] == "degraded", 10)
        s = d.status()
        assert s["worker"]["alive"] and s["worker"]["errors"] > 1 and "failed" in s["worker"]["reason"]
        pings = notifier.pings
        time.sleep(0.3)
        assert notifier.pings == pings  # no watchdog pings while failing: systemd restarts a daemon stuck like this
        broken.clear()
        assert wait_for(lambda: d.status()["health"] == "ok", 10)
        for k in range(1, 6):  # the worker serves them (no drain on this thread: one thread steps observers)
            d.put(d.daemon.keys.key("p", "y"), encode_frame(k, k * 1.25e-3, [0.3 + 0.01 * k]))
        assert wait_for(lambda: d.status()["plants"].get("p", {}).get("published") == 5)
        assert wait_for(lambda: notifier.pings > pings, 5)
    finally:
        d.daemon.stop()


def test_a_dead_or_stuck_worker_is_reported(info):
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    d.daemon.worker.thread = dead
    assert d.status()["health"] == "degraded" and "died" in d.status()["worker"]["reason"]
    d.daemon.worker.thread = threading.current_thread()
    d.daemon.health.round_at = time.monotonic() - 60
    assert "one round" in d.status()["worker"]["reason"]


def test_a_canary_whose_judged_plants_left_decides_nothing(info):
    slot = ModelSlot.build(info)
    canary = Canary(slot, slot, frames=1, margin=0.1, plants=4, source="test")
    ch = PlantChannel("p", slot.observer(), info.frame_width, 8, None, None, None, None)
    canary.plants[ch] = _Judged(slot.observer(), slot.observer(), slot.observer())
    canary.judged = 10  # judged frames counted, their divergences gone with an evicted plant
    assert canary.decision() is None


def test_plant_statuses_are_built_outside_the_lock(info, monkeypatch):
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    _feed(d, "p", 1, 3)
    held = []
    real = PlantChannel.status

    def status(self):
        held.append(d.daemon.lock._is_owned())
        return real(self)

    monkeypatch.setattr(PlantChannel, "status", status)
    d.status()
    assert held == [False]


def test_scrapes_share_a_recent_status(info):
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    builds = []
    real = d.daemon.status
    d.daemon.status = lambda: builds.append(1) or real()
    collector = prometheus.DaemonCollector(d.daemon, max_age_s=60)
    for _ in range(5):
        list(collector.collect())
    assert len(builds) == 1


def test_slow_and_excess_metrics_requests_are_dropped(info, monkeypatch):
    monkeypatch.setattr(prometheus._Handler, "timeout", 3.0)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t"))
    server = prometheus.MetricsServer(d.daemon, f"127.0.0.1:{free_port()}")
    try:
        slow = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(prometheus.MAX_CONNECTIONS)]
        for s in slow:
            s.sendall(b"GET /metr")  # never finished
        assert wait_for(lambda: server.server.slots._value == 0, 2)
        extra = socket.create_connection(("127.0.0.1", server.port))
        extra.sendall(b"GET /metrics HTTP/1.0\r\n\r\n")
        extra.settimeout(5)
        assert extra.recv(100) == b""  # closed at once: every request thread is taken
        for s in slow:  # each slow request is dropped after the server's timeout (3 s), not held
            s.settimeout(8)
            s.recv(100)  # raises socket.timeout if the server still holds it
            s.close()
        assert server.server.refused >= 1
        import urllib.request

        assert wait_for(lambda: b"edge_observer_uptime_seconds" in urllib.request.urlopen(
            f"http://127.0.0.1:{server.port}/metrics", timeout=5).read(), 10)
    finally:
        server.close()


def test_metrics_beyond_loopback_are_warned_about():
    assert prometheus.beyond_loopback("0.0.0.0") and prometheus.beyond_loopback("192.168.1.4")
    assert not prometheus.beyond_loopback("127.0.0.1") and not prometheus.beyond_loopback("localhost")
    assert not prometheus.beyond_loopback("::1")


def _episode(rec, plant, seq):
    rec.measurement(plant, seq, seq * 1e-3, np.array([0.1], np.float32))
    rec.monitor(plant, seq, seq * 1e-3, 5.0, 1, None, None)
    rec.close()


def test_fallback_files_are_unique_per_plant_and_never_overwritten(tmp_path):
    keys = KeySpace("edge-observer")
    rec = FallbackRecorder(tmp_path, keys)
    _episode(rec, "a:b", 7)
    _episode(rec, "a;b", 7)
    again = FallbackRecorder(tmp_path, keys)  # a restart meets the same plant and seq
    _episode(again, "a:b", 7)
    files = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert len(files) == 3, files
    from sim.recording import read

    for p in tmp_path.glob("*.mcap"):
        assert len(read(p).messages) == 2


def test_a_removed_folder_ends_the_episode_and_the_daemon_serves_on(tmp_path):
    keys = KeySpace("edge-observer")
    folder = tmp_path / "eps"
    folder.mkdir()
    rec = FallbackRecorder(folder, keys)
    folder.rmdir()
    rec.measurement("p", 1, 0.0, np.array([0.1], np.float32))
    rec.monitor("p", 1, 0.0, 5.0, 1, None, None)  # opening the episode fails
    assert rec.counters["write_errors"] == 1 and not rec.open


def test_an_evicted_plants_recorder_buffer_is_dropped(info, tmp_path):
    rec = FallbackRecorder(tmp_path, KeySpace("edge-observer"))
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", max_plants=2, stale_after=0.01), [rec])
    for i in range(50):  # 50 churned ids through 2 slots
        _feed(d, f"p{i}", 1, 2)
        time.sleep(0.012)
        d.daemon.tick()
    d.drain()
    _feed(d, "last", 1, 1)
    assert len(rec.recent) <= 3, len(rec.recent)


@pytest.mark.parametrize("flag,value", [("--queue", "1e30"), ("--queue", "1000000"), ("--frame-interval", "1e305"),
                                        ("--model-poll", "1e10"), ("--max-plants", "10000000"),
                                        ("--canary-margin", "1e9"), ("--u-max", "1e30")])
def test_numeric_flags_are_bounded(flag, value, capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--model", "rd-exp-recurrent", flag, value, "--print-config"])
    assert e.value.code == 2 and flag in capsys.readouterr().err


@pytest.mark.parametrize("text,words", [("a = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
                                        ('model = "rd-exp-recurrent"\nqueue = ' + "9" * 5000 + "\n", "big.toml")])
def test_a_pathological_config_file_is_one_line_and_exit_2(tmp_path, text, words):
    import subprocess

    from edge_runtime.commands.launch import CLI

    path = tmp_path / "big.toml"
    path.write_text(text)
    r = subprocess.run([*CLI, "run", "--config", str(path), "--print-config"], capture_output=True, text=True, timeout=60)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and words in lines[0] and str(path) in lines[0], r.stderr[-300:]
