"""Issue 34 items 4 and 13 at the plant node: a U that is absurdly large, or that answers a
measurement sent too long ago (a daemon stopped by SIGSTOP and resumed), is not applied, and
a loop that grows past sim's divergence rule says so.  On 0.4 a forged U=3e38 was applied, a
2 s old U was applied, and `diverged` was null on a run whose norm reached 8e54."""
import time

import numpy as np

from edge_runtime.plant_node import PlantNode
from edge_runtime.protocol import encode_frame
from edge_runtime.testing.memory_bus import MemoryBus
from sim import make_benchmark
from sim.closed_loop import ActuatedPlant


def _node(**kw):
    bus = MemoryBus()
    b = make_benchmark("rd-exp", "design")
    node = PlantNode(bus.session(), ActuatedPlant(b, b.sample_initial_state(np.random.default_rng(0), 1, "paper")), "p",
                     **kw)
    return bus, b, node


def test_absurd_and_stale_inputs_are_not_applied():
    bus, b, node = _node(u_max_age=0.05)
    sensor, key = bus.session(), "edge-observer/p/u"
    now = time.perf_counter()
    node.sent.update({1: now - 2.0, 2: now, 3: now})
    sensor.put(key, encode_frame(1, b.h, [1.0]))  # answers a measurement of 2 s ago
    sensor.put(key, encode_frame(2, 2 * b.h, [3e38]))  # finite, beyond any actuator
    assert node.latest is None and node.counters["u_stale"] == 1 and node.counters["u_out_of_range"] == 1
    sensor.put(key, encode_frame(3, 3 * b.h, [2.0]))
    assert node.latest[0] == 3 and node._held()[0, 0] == 2.0


def test_a_diverging_loop_is_reported_by_sims_rule():
    bus, b, node = _node()
    node.latest = (0, np.array([[1e5]]))  # a large input held, no daemon: the loop runs away
    node.sent[0] = time.perf_counter()
    traj = node.run(frames=4000, rate=1e6)  # open loop: x3,000 in 0.5 s, 1e12-fold by about 2 s
    assert traj["diverged"] is not None and "fold" in traj["diverged"], traj["diverged"]
    assert traj["frames"] < 4000
