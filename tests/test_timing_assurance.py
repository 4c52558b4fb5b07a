"""Issue 36, timing assurance: an estimate published after its deadline is counted `late`, a
plant whose late share over a second passes `--late-threshold` is health `late` with one
WARNING, and it returns when the worker keeps up again; a `--control` U from an estimate whose
measurement is older than `--control-max-age` frames is not sent (`u_stale`).  On 0.4 a loop
that could not keep up said nothing."""
import threading
import time

from helpers import wait_for

from edge_runtime.control.sink import ControlSink
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from edge_runtime.testing.inprocess import InProcessDaemon


class Slow(SinkBase):
    """A sink that holds the worker (the public seam a slow recorder or viewer would be)."""

    def __init__(self):
        self.delay = 0.02

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        time.sleep(self.delay)


def test_a_worker_that_falls_behind_makes_the_plant_late_once_and_it_recovers(caplog):
    info = read_model("rd-exp-recurrent")
    slow = Slow()
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", deadline=0.05, stale_after=60.0), [slow])
    d.start_worker()
    stop = threading.Event()

    def sensor():  # 200 Hz: each estimate costs the worker 20 ms, so the queue grows and estimates come late
        k = 0
        while not stop.is_set():
            k += 1
            d.put(d.daemon.keys.key("p", "y"), encode_frame(k, k * info.h, [0.3]))
            time.sleep(0.005)

    t = threading.Thread(target=sensor, daemon=True)
    t.start()
    try:
        assert wait_for(lambda: d.status()["plants"].get("p", {}).get("health") == "late", 10)
        p = d.status()["plants"]["p"]
        assert p["late"] > 0 and d.status()["deadline_s"] == 0.05
        assert sum("does not keep up" in r.message for r in caplog.records) == 1
        slow.delay = 0.0
        assert wait_for(lambda: d.status()["plants"]["p"]["health"] == "ok", 10)
    finally:
        stop.set()
        t.join()
        d.daemon.stop()


def test_a_control_input_from_a_stale_estimate_is_not_sent():
    info = read_model("rd-exp-recurrent-control")
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", backend="classical", stale_after=60.0))
    sink = ControlSink(d.daemon.transport, d.daemon.keys, info, max_age_s=10 * info.h)
    est = info.initial_estimate()
    assert sink.estimate("p", 1, info.h, est, 0.5 * info.h) == [sink._u("p", est)]
    assert sink.estimate("p", 2, 2 * info.h, est, 11 * info.h) is None
    assert sink.status()["u_stale"] == 1 and sink.status()["published"] == 1
