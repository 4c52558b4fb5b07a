"""Issue 36, inline stepping: a measurement that finds the worker idle, no other plant waiting and
its plant at its pace is stepped on the thread it arrived on (no hand-off); a burst goes to the
bounded queue (overload still drops the oldest); a busy baton is never waited for; a failing
inline round is counted, never raised into the transport; `--no-inline` turns it off."""
import threading
import time

from edge_runtime.cli import build_parser
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from edge_runtime.core.sinks import SinkBase
from edge_runtime.testing.inprocess import InProcessDaemon

INFO = read_model("rd-exp-recurrent")


class Threads(SinkBase):
    """Which thread published each estimate."""

    def __init__(self):
        self.names = []

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        self.names.append((seq, threading.current_thread().name))


def daemon(queue_limit=64, sinks=(), frame_interval=None):
    return InProcessDaemon(INFO, DaemonConfig(daemon_id="t", stale_after=60.0, queue_limit=queue_limit,
                                              frame_interval=frame_interval), list(sinks), inline=True)


def put(d, k, plant="p"):
    d.put(d.daemon.keys.key(plant, "y"), encode_frame(k, k * INFO.h, [0.3]))


def test_a_paced_frame_is_stepped_on_the_thread_it_arrived_on():
    seen = Threads()
    d = daemon(sinks=[seen])
    for k in range(1, 6):
        put(d, k)
        # published before the put returned: no worker thread runs here at all
        assert [f.seq for f in d.frames("p")] == list(range(1, k + 1))
        time.sleep(INFO.h)  # the plant's own pace
    assert {name for _, name in seen.names} == {threading.current_thread().name}
    assert d.status()["plants"]["p"]["queued"] == 0


def test_a_burst_goes_to_the_queue_and_overload_still_drops_the_oldest():
    # plants that send every 10 s: a burst of 20 puts is far faster than their pace whatever the
    # load on the machine (at 1/h, a put delayed by 0.6 ms under CI's load was paced again)
    d = daemon(queue_limit=4, frame_interval=10.0)
    for k in range(1, 21):  # back to back: only the first finds the plant at its pace
        put(d, k)
    assert [f.seq for f in d.frames("p")] == [1]
    s = d.status()["plants"]["p"]
    assert s["queued"] == 4 and s["dropped_overload"] == 15
    d.drain()
    seqs = [f.seq for f in d.frames("p")]
    assert seqs == sorted(seqs) and seqs[0] == 1 and seqs[-1] == 20 and len(seqs) == 5


def test_a_frame_that_finds_the_baton_held_only_queues_and_wakes_the_worker():
    d = daemon()
    d.daemon.wake.clear()
    with d.daemon.baton:  # the worker is in a round
        put(d, 1)
        assert d.frames("p") == [] and d.daemon.wake.is_set()
    d.drain()
    assert [f.seq for f in d.frames("p")] == [1]


def test_a_failing_inline_round_is_counted_and_never_reaches_the_transport(monkeypatch):
    d = daemon()

    def broken():
        raise RuntimeError("a defect")

    monkeypatch.setattr(d.daemon.worker, "work_once", broken)
    put(d, 1)  # must not raise into the sensor's put
    assert d.daemon.health.errors == 1 and not d.daemon.baton.locked()
    monkeypatch.undo()
    d.drain()
    assert [f.seq for f in d.frames("p")] == [1]


def test_inline_is_the_default_and_no_inline_turns_it_off():
    parse = build_parser().parse_args
    assert DaemonConfig.from_args(parse(["run", "--model", "rd-exp-recurrent"])).inline is True
    assert DaemonConfig.from_args(parse(["run", "--model", "rd-exp-recurrent", "--no-inline"])).inline is False
    assert DaemonConfig().inline is True
