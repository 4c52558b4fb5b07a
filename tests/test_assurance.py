"""Run-time assurance through the daemon's own path (in process, deterministic), with the
shipped rd-exp models; the same over zenoh on loopback is at the end."""
import time

import numpy as np
import pytest

from edge_runtime.core.assurance import FLAG_CLASSICAL, AssuranceConfig, divergence
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import Classical
from edge_runtime.wire.protocol import encode_frame
from sim.generate import generate

D = 0.015  # near the study's 1.5 x clean maximum after the warm-up for rd-exp-recurrent (0.0186, docs/assurance.md)


@pytest.fixture(scope="module")
def rec():
    return read_model("rd-exp-recurrent")


@pytest.fixture(scope="module")
def data():
    return generate("rd-exp", 4, seed=21, progress=False)


def serve(info, ys, threshold=D, gate=None, **config):
    config = {"stale_after": 60.0, **config}  # (the default, 10 h = 12.5 ms, passes while the test looks)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="t", shadow=True, assurance=AssuranceConfig(threshold, gate=gate),
                                           **config))
    plants = [f"p{i}" for i in range(len(ys))]
    out = d.stream(np.asarray(ys, np.float32), info.h, plants)
    return [out[p] for p in plants], d.daemon.status()["plants"], d


def pde(info, y):
    obs = Classical(info)
    return np.stack([obs.push(v)[0] for v in np.asarray(y, np.float32)])


def test_divergence_is_relative_per_field_and_floored():
    a = np.ones((10, 2))
    b = a.copy()
    b[:, 1] *= 2  # field 0 equal, field 1 off by 50% of the reference
    assert divergence(b, a) == pytest.approx(0.5) and divergence(a, b) == pytest.approx(0.25)
    assert divergence(np.full((10, 1), 1e-3), np.zeros((10, 1)), floor=1e-2) == pytest.approx(0.1)


def test_a_clean_stream_never_alarms_and_the_monitor_is_published(rec, data):
    res, st, _ = serve(rec, data.y[:, 1:])
    for r, s in zip(res, st.values()):
        assert not np.any(r["flags"]) and s["monitor"]["alarms"] == 0 and s["health"] == "ok"
        assert r["monitor"].shape == (100, 2) and np.all(r["monitor"][:, 1] == 0)
        assert s["monitor"]["divergence_max"] == pytest.approx(float(r["monitor"][:, 0].max()))
        assert r["monitor"][20:, 0].max() < D


def test_a_scaled_stream_falls_back_once_and_publishes_the_pde_estimates(rec, data):
    ys = 10 * data.y[:, 1:]
    res, st, _ = serve(rec, ys)
    for i, (r, s) in enumerate(zip(res, st.values())):
        flagged = np.nonzero(r["flags"] & FLAG_CLASSICAL)[0]
        assert s["monitor"]["alarms"] == 1 and s["monitor"]["returns"] == 0 and s["health"] == "fallback"
        assert flagged.size and np.array_equal(flagged, np.arange(flagged[0], 100))  # one switch, no oscillation
        d = r["monitor"][:, 0]
        assert np.all(d[20:flagged[0]] > D) and flagged[0] - 20 <= 4  # armed after the warm-up, K = 3 frames
        want = pde(rec, ys[i]).reshape(100, -1)
        np.testing.assert_array_equal(r["estimates"][flagged], want[flagged])  # the PDE observer's, exactly
        assert np.all(r["monitor"][flagged, 1] == 1) and np.all(r["monitor"][: flagged[0] - 1, 1] == 0)


def test_the_fallback_returns_once_the_fault_is_over(rec, data):
    ys = data.y[:, 1:].copy()
    ys[:, 25:45] = ys[:, 24:25]  # the sensor sticks for 20 frames, then recovers
    res, st, _ = serve(rec, ys)
    returned = 0
    for r, s in zip(res, st.values()):
        flagged = np.nonzero(r["flags"] & FLAG_CLASSICAL)[0]
        assert s["monitor"]["alarms"] <= 1
        if s["monitor"]["alarms"]:
            assert np.array_equal(flagged, np.arange(flagged[0], flagged[-1] + 1))  # one fallback episode
            if s["monitor"]["returns"]:
                returned += 1
                assert flagged[-1] < 99 and s["health"] == "ok"
                # the probation window that ended it stayed under D/2 throughout
                assert np.all(r["monitor"][flagged[-1] - 18:flagged[-1] + 1, 0] < D / 2)
    assert returned >= 2


def test_monitor_only_never_switches(rec, data):
    res, st, _ = serve(rec, 10 * data.y[:, 1:], threshold=None)
    assert all(not np.any(r["flags"]) for r in res) and all(s["monitor"]["alarms"] == 0 for s in st.values())
    assert all(r["monitor"][20:, 0].min() > D for r in res)  # the divergence is seen all the same


def test_feed_forward_compares_released_frames_and_falls_back(data):
    ff = read_model("rd-exp-feedforward")
    ys = 10 * np.concatenate([data.y[:2, 1:], data.y[2:, 1:41]], axis=1)  # 140 frames: windows release at 100, 120, 140
    d = InProcessDaemon(ff, DaemonConfig(daemon_id="t", shadow=True, hop=20,
                                         assurance=AssuranceConfig(D, warmup=0)))
    res = d.stream(ys.astype(np.float32), ff.h, ["a", "b"])
    st = d.daemon.status()["plants"]
    for i, p in enumerate(["a", "b"]):
        r = res[p]
        assert len(r["estimates"]) == 60 and r["monitor"].shape == (60, 2)  # 3 hops of 20 frames
        assert [f for f in r["seq"]] == list(range(1, 61))
        flagged = np.nonzero(r["flags"] & FLAG_CLASSICAL)[0]
        assert st[p]["monitor"]["alarms"] == 1 and flagged.size > 0
        # a window's frames are judged before they go out: the switch applies within the first hop
        assert flagged[0] <= 5 and np.array_equal(flagged, np.arange(flagged[0], 60))
        np.testing.assert_array_equal(r["estimates"][flagged], pde(ff, ys[i]).reshape(140, -1)[flagged])


def test_a_silent_plant_is_stale_and_keeps_its_monitor(rec, data):
    d = InProcessDaemon(rec, DaemonConfig(daemon_id="t", shadow=True, assurance=AssuranceConfig(D), stale_after=0.2))
    ys = 10 * data.y[0, 1:]
    for k in range(40):
        d.put("edge-observer/a/y", encode_frame(k + 1, (k + 1) * rec.h, ys[k]))
    d.drain()
    s = d.daemon.status()["plants"]["a"]
    assert s["health"] == "fallback" and s["stale"] == 0
    time.sleep(0.3)
    d.drain()  # time passes on the worker (its tick), not in a status read
    s = d.daemon.status()["plants"]["a"]
    assert s["health"] == "stale" and s["stale"] == 1 and s["monitor"]["alarms"] == 1
    d.put("edge-observer/a/y", encode_frame(41, 41 * rec.h, ys[40]))
    d.drain()
    s = d.daemon.status()["plants"]["a"]
    assert s["health"] == "fallback" and s["stale"] == 1 and s["monitor"]["fallback_frames"] > 0


def test_a_reset_restarts_the_shadow_with_the_observer(rec, data):
    d = InProcessDaemon(rec, DaemonConfig(daemon_id="t", shadow=True))
    state = np.full((rec.nx, 1), 0.5, np.float32)
    y = data.y[0, 1:]
    d.put("edge-observer/a/reset", encode_frame(0, 0.0, state))
    for k in range(5):
        d.put("edge-observer/a/y", encode_frame(k + 1, (k + 1) * rec.h, y[k]))
    d.drain()
    obs = Classical(rec)
    obs.reset(state)
    want = np.stack([obs.push(v)[0] for v in y[:5].astype(np.float32)])
    ch = d.daemon.channels["a"]
    np.testing.assert_array_equal(ch.shadow.pde.state, want[-1])


def test_a_stale_episode_is_counted_once_whether_or_not_anyone_reads_the_status(rec, data):
    # defect: health() counted a stale episode in the status read, so the count depended on
    # how often a consumer polled (never polled: never counted)
    ys = data.y[0, 1:]
    counts = []
    for polls in (0, 50):
        d = InProcessDaemon(rec, DaemonConfig(daemon_id="t", stale_after=0.05))
        for episode in range(3):
            d.put("edge-observer/a/y", encode_frame(episode + 1, (episode + 1) * rec.h, ys[episode]))
            d.drain()
            end = time.monotonic() + 0.12
            while time.monotonic() < end:
                for _ in range(polls):
                    d.daemon.status()
                time.sleep(0.01)
            d.drain()
        before = d.daemon.status()["plants"]["a"]
        again = [d.daemon.status()["plants"]["a"]["stale"] for _ in range(5)]
        assert again == [before["stale"]] * 5 and before["health"] == "stale"
        counts.append(before["stale"])
    assert counts == [3, 3]


def test_a_failing_certified_observer_is_degraded_and_fallback_never_sends_neural(data):
    # defect: under fallback, when the PDE observer itself failed (arz: y x0.9, then x3), health
    # said `fallback`, the monitor said source 1 with d = NaN, and neural estimates went out
    # with flags 0; at every switch the monitor's source and the estimate's flag disagreed
    from edge_runtime.core.model import read_model
    from sim.generate import generate

    arz = read_model("arz-recurrent")
    y = generate("arz", 1, seed=3, progress=False).y[0, 1:].astype(np.float32).copy()
    y[30:] *= 0.9
    y[60:] *= 3.0
    d = InProcessDaemon(arz, DaemonConfig(daemon_id="t", shadow=True, assurance=AssuranceConfig(0.01, 2, 10, 5)))
    out = d.stream(y[None], arz.h, ["a"])["a"]
    s = d.daemon.status()["plants"]["a"]
    est = {int(seq): int(flag) for seq, flag in zip(out["seq"], out["flags"])}
    mon = {f.seq: int(f.values[1]) for f in d.frames("a", "monitor")}
    assert est and set(mon) == set(est)  # a monitor frame for every estimate, and for nothing else
    assert all(mon[q] == est[q] for q in est)  # source = the estimate's own flag, at every frame
    assert s["monitor"]["alarms"] >= 1 and s["monitor"]["shadow_failed"] > 0
    assert s["health"] == "degraded" and s["degraded_reason"]
    withheld = s["withheld_degraded"]
    lost = s["non_finite_estimate"] + s["out_of_range_estimate"]  # the neural estimate itself withheld
    assert withheld > 0 and len(est) == s["published"] and s["published"] + withheld + lost == len(y)


def test_the_innovation_gate_carries_a_glitch_on_the_model_and_takes_a_lasting_change(rec, data):
    """--innovation-gate 2: a clean stream is never gated; a 3-frame 10x glitch is not taken
    (3 gated per plant) and the estimate after it is the clean run's to 3e-2 where, ungated, the
    neural observer stays 0.3 off; a permanent 10x change is held 20 frames (--gate-hold),
    then taken (gate_released) and not gated again before the gate re-arms."""
    clean, st, _ = serve(rec, data.y[:, 1:], threshold=None, gate=2.0)
    assert all(s["monitor"]["gated"] == 0 and s["monitor"]["gate"] == 2.0 for s in st.values())
    glitch = data.y[:, 1:].copy()
    glitch[:, 40:43] *= 10
    gated, st, _ = serve(rec, glitch, threshold=None, gate=2.0)
    bare, _, _ = serve(rec, glitch, threshold=None)
    assert all(s["monitor"]["gated"] == 3 and s["monitor"]["gate_released"] == 0 for s in st.values())

    def off(res):  # the neural estimate's distance from the clean run's, 20 frames after the glitch
        return max(np.linalg.norm(r["estimates"][62] - c["estimates"][62]) / np.linalg.norm(c["estimates"][62])
                   for r, c in zip(res, clean))
    assert off(gated) < 3e-2 and off(bare) > 0.3, (off(gated), off(bare))  # measured 0.012 and 0.65
    lasting = data.y[:, 1:].copy()
    lasting[:, 40:] *= 10
    _, st, _ = serve(rec, lasting, threshold=None, gate=2.0)
    assert all(s["monitor"]["gated"] == 20 and s["monitor"]["gate_released"] == 1 for s in st.values()), \
        [s["monitor"] for s in st.values()]
    with pytest.raises(ValueError, match="needs --shadow"):
        DaemonConfig(daemon_id="t", assurance=AssuranceConfig(gate=2.0)).check_model(rec)
