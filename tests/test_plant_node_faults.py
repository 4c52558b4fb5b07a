"""Issue 34 items 4 and 13 at the plant node: a U that is absurdly large, or that answers a
measurement sent too long ago (a daemon stopped by SIGSTOP and resumed), is not applied, and
a loop that grows past sim's divergence rule says so.  On 0.4 a forged U=3e38 was applied, a
2 s old U was applied, and `diverged` was null on a run whose norm reached 8e54."""
import time

import numpy as np

from edge_runtime.control.plant_node import PlantNode
from edge_runtime.wire.protocol import encode_frame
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


def test_the_watchdog_holds_the_safe_input_when_the_daemon_dies():
    """Issue 36: the daemon killed by its PID mid-loop; the plant node applies the safe input
    (0), not the last U, counts the hold and says the loop did not keep up."""
    import json
    import signal
    import subprocess
    import tempfile
    from pathlib import Path


    from edge_runtime.commands import launch
    from edge_runtime.commands.launch import CLI

    daemon = launch.daemon("rd-exp-recurrent-control", "--control", "--stale-after", "60", daemon_id="wd",
                           stderr=subprocess.PIPE)
    endpoint = daemon.endpoint
    out = Path(tempfile.mkdtemp()) / "traj.json"
    try:
        plant = subprocess.Popen([*CLI, "plant", "--benchmark", "rd-exp", "--plant", "p", "--rate", "200",
                                  "--horizon", "0.75", "--hold-timeout", "0.05", "-e", endpoint, "--out", str(out)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(1.5)  # the loop runs (600 frames over 3 s)
        daemon.send_signal(signal.SIGKILL)
        stdout, stderr = plant.communicate(timeout=60)
    finally:
        if daemon.alive():
            daemon.stop()
    assert plant.returncode == 0, stderr[-500:]
    traj = json.loads(out.read_text())
    assert traj["hold_episodes"] >= 1 and traj["frames_held_safe"] > 100 and not traj["kept_up"], traj["hold_episodes"]
    assert traj["inputs"][-1] == 0.0 and any(u != 0.0 for u in traj["inputs"])  # it had been closed, then held 0
    assert "did NOT keep up" in stdout and "at 200 frames/s" in stdout


class _Recorded(ActuatedPlant):
    """The true plant, keeping the input of every internal step (frame by frame)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.applied: list[list[float]] = [[]]

    def substep(self, w):
        self.applied[-1].append(float(np.asarray(w).reshape(-1)[0]))
        super().substep(w)

    def measure(self, w):
        self.applied.append([])
        return super().measure(w)


def _actuated_run(actuate: str) -> list[list[float]]:
    """A daemon stand-in that answers each y with U = seq half a frame later (mid-frame)."""
    import threading

    bus = MemoryBus()
    b = make_benchmark("rd-exp", "design")
    plant = _Recorded(b, b.sample_initial_state(np.random.default_rng(0), 1, "paper"))
    node = PlantNode(bus.session(), plant, "p", u_max_age=None, hold_timeout=None, actuate=actuate)
    daemon, rate = bus.session(), 20.0

    def answer(key, payload):
        seq = int.from_bytes(payload[8:16], "little")
        threading.Timer(0.5 / rate, lambda: daemon.put("edge-observer/p/u", encode_frame(seq, seq * b.h, [float(seq)]))).start()

    daemon.subscribe("edge-observer/p/y", answer)
    node.run(frames=12, rate=rate)
    return [f for f in plant.applied if f]


def test_frame_actuation_holds_one_input_over_each_frame_and_substep_does_not():
    per_frame = _actuated_run("frame")  # per_frame[i]: frame i + 1's internal steps
    assert all(len(set(f)) == 1 for f in per_frame)  # each frame under the one input taken at its start
    # U(k) comes after y(k), mid-frame k + 1 at the earliest: never applied before frame k + 2
    # (a loaded machine may deliver it later, so later is allowed), and the loop did close
    assert all(f[0] <= max(0, i - 1) for i, f in enumerate(per_frame)) and max(f[0] for f in per_frame) >= 3
    mixed = _actuated_run("substep")
    assert any(len(set(f)) > 1 for f in mixed)  # 0.4: the input changed part-way through a frame
