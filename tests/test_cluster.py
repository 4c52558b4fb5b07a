"""`edge-observer run --cluster`: rendezvous ownership over liveliness membership, warm
takeover; a router and three daemons on loopback, each stopped by its PID."""
import time

import numpy as np
import pytest

from edge_runtime.cluster import Membership, StandbyRecord
from edge_runtime.localnet import LocalNet, owners, rel_error
from edge_runtime.model import read_model
from edge_runtime.observers import make_observer
from edge_runtime.protocol import decode_frame, encode_frame

MEMBERS = ["dA", "dB", "dC"]


def test_rendezvous_ownership_is_shared_stable_and_moves_only_what_it_must():
    views = {m: Membership(m) for m in MEMBERS}
    for m, view in views.items():
        for other in MEMBERS:
            view.update(other, True)
    plants = [f"seg-{i}" for i in range(600)]
    roles = {p: views["dA"].roles(p) for p in plants}
    assert all(views[m].roles(p) == roles[p] for m in MEMBERS for p in plants)  # every member agrees
    counts = {m: sum(r[0] == m for r in roles.values()) for m in MEMBERS}
    assert all(150 <= c <= 250 for c in counts.values()), counts
    assert all(owner != standby for owner, standby in roles.values())
    views["dA"].update("dB", False)  # dB dies: only its plants move, each to its standby
    for p, (owner, standby) in roles.items():
        assert views["dA"].roles(p)[0] == (standby if owner == "dB" else owner)


def test_standby_record_keeps_the_frames_after_the_latest_estimate():
    rec = StandbyRecord(frames=4)
    for k in range(1, 4):
        rec.frame(encode_frame(k, k * 0.1, [k]), float(k))
    rec.published(encode_frame(2, 0.2, [0.0] * 3))
    rec.frame(encode_frame(4, 0.4, [4]), 4.0)
    estimate, index, frames = rec.take()
    assert decode_frame(estimate).seq == 2 and index == 2
    assert [decode_frame(p).seq for p, _ in frames] == [3, 4]


@pytest.fixture
def net():
    n = LocalNet("rd-exp-recurrent", ["--cluster-warmup", "0.3", "--max-plants", "1000"])
    yield n
    n.close()


def _send(net, plants, ys, start, frames, h=1.25e-3, period=0.05):
    for k in range(start, start + frames):
        for i, p in enumerate(plants):
            net.put(p, "y", encode_frame(k, k * h, ys[i % len(ys), k]))
        time.sleep(period)
    return start + frames


def test_cluster_ownership_failover_rejoin_and_no_duplicates(net):
    from sim.generate import generate

    info = read_model("rd-exp-recurrent")
    ys = generate("rd-exp", 4, seed=21, progress=False).y.astype(np.float32)
    plants = [f"p{i}" for i in range(24)]
    for d in MEMBERS:
        net.start(d)
    net.wait_members(MEMBERS)
    k = _send(net, plants, ys, 1, 15)
    own = owners({d: net.status(d) for d in MEMBERS})
    assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())  # exclusive
    t_steady = time.perf_counter()
    k = _send(net, plants, ys, k, 10)
    assert net.duplicates(t_steady) == 0
    victims = [p for p, ds in own.items() if ds == ["dB"]]
    assert victims

    net.kill("dB")  # SIGKILL: no goodbye
    t_kill = time.perf_counter()
    k_kill = k
    k = _send(net, plants, ys, k, 30)
    first = {}
    for p, seq, t, payload in net.estimates(t_kill):
        if p in victims and p not in first:
            first[p] = (t - t_kill, decode_frame(payload))
    assert sorted(first) == sorted(victims)
    assert max(dt for dt, _ in first.values()) < 2.0
    statuses = net.wait_members(["dA", "dC"])
    own = owners(statuses)
    assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())
    # warm: the new owner's first estimate follows the uninterrupted observer, not a cold restart
    ref = make_observer(info)
    for i, p in enumerate(plants):
        if p != victims[0]:
            continue
        frame = first[p][1]
        ref_state = [ref.push(ys[i % len(ys), j])[0] for j in range(1, frame.seq + 1)][-1]
        assert frame.seq >= k_kill - 1
        assert rel_error(frame.values.reshape(ref_state.shape), ref_state) < 1e-3
        cold = make_observer(info)
        cold_state = cold.push(ys[i % len(ys), frame.seq])[0]
        assert rel_error(cold_state, ref_state) > 10 * rel_error(frame.values.reshape(ref_state.shape), ref_state)
    t_settled = time.perf_counter()
    k = _send(net, plants, ys, k, 10)
    assert net.duplicates(t_settled) == 0

    net.start("dB")  # rejoin: ownership moves back, still exclusive, no duplicates once settled
    net.wait_members(MEMBERS)
    k = _send(net, plants, ys, k, 10)
    own = owners({d: net.status(d) for d in MEMBERS})
    assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())
    assert sorted(p for p, ds in own.items() if ds == ["dB"]) == sorted(victims)  # the same id, the same plants
    t_back = time.perf_counter()
    _send(net, plants, ys, k, 10)
    assert net.duplicates(t_back) == 0
    counts = [net.status(d) for d in MEMBERS]
    assert sum(s["cluster"]["owned"] for s in counts) == len(plants)
