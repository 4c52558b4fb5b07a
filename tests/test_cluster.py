"""`edge-observer run --cluster`: rendezvous ownership over liveliness membership, warm
takeover; a router and three daemons on loopback, each stopped by its PID."""
import time

import numpy as np
import pytest
from helpers import send_frames

from edge_runtime.serve.cluster import Membership, StandbyRecord
from edge_runtime.testing.localnet import LocalNet, owners
from edge_runtime.core.errors import rel_l2_global as rel_error
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import decode_frame, encode_frame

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
    rec = StandbyRecord(min_frames=4)
    for k in range(1, 4):
        rec.frame(encode_frame(k, k * 0.1, [k]), float(k))
    assert rec.published(encode_frame(2, 0.2, [0.0] * 3))
    rec.frame(encode_frame(4, 0.4, [4]), 4.0)
    estimate, index, frames, overflowed = rec.take()
    assert decode_frame(estimate).seq == 2 and index == 2 and not overflowed
    assert [decode_frame(p).seq for p, _ in frames] == [3, 4]


def test_a_standby_takes_only_plausible_estimates_of_frames_it_saw():
    # defect: one forged put on <prefix>/<plant>/estimate poisoned a warm takeover (seq 1e12:
    # every real frame then out_of_order; values 777: estimates grew to 9e7, unflagged)
    info = read_model("arz-recurrent")
    from edge_runtime.core.observers import value_bounds

    bounds = value_bounds(info)
    rec = StandbyRecord(8, plausible=lambda v: bounds.state_ok(v.reshape(info.nx, info.states)))
    state = info.initial_estimate()
    for k in range(1, 4):
        rec.frame(encode_frame(k, 2.0 * k, [1.4, 12.9, 1.4]), float(k))
    assert not rec.published(encode_frame(10**12, 2.0, state))  # a seq it never saw
    assert not rec.published(encode_frame(3, 6.0, np.full_like(state, 777.0)))  # no density is 777
    assert not rec.published(encode_frame(3, 6.0, np.full_like(state, np.nan)))
    assert rec.take()[0] is None and dict(rec.refused) == {"unseen_seq": 1, "implausible": 2}
    assert rec.published(encode_frame(3, 6.0, state))  # the owner's real estimate is taken
    assert decode_frame(rec.take()[0]).seq == 3


def test_a_standby_buffer_that_overflowed_makes_a_cold_takeover():
    # defect: the standby kept --queue frames against 100 missed and still counted the takeover warm
    rec = StandbyRecord(min_frames=4, cover_s=0.5)
    for k in range(1, 3):
        rec.frame(encode_frame(k, 0.1 * k, [0.1]), 0.1 * k)
    rec.published(encode_frame(2, 0.2, np.zeros(3)))
    for k in range(3, 9):  # 10 frames/s: 0.5 s cover 5 frames; the owner is silent
        rec.frame(encode_frame(k, 0.1 * k, [0.1]), 0.1 * k)
    _, _, frames, overflowed = rec.take()
    assert overflowed and len(frames) == rec.capacity() == 5
    rec.published(encode_frame(8, 0.8, np.zeros(3)))  # a newer estimate covers the loss again
    assert not rec.take()[3]
    info = read_model("rd-exp-recurrent")
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.core.channel import WarmStart

    d = InProcessDaemon(info)
    payloads = [(encode_frame(k, k * info.h, [0.2]), 0.0) for k in range(10, 13)]
    d.daemon.table.take_over("a", WarmStart(np.ones(info.nx, np.float32), 9, 9 * info.h, 9, payloads, overflowed=True))
    d.drain()
    s = d.daemon.status()["plants"]["a"]
    assert s["takeovers_cold"] == 1 and s["takeovers_warm"] == 0 and s["gaps"] == 1 and s["published"] == 3
    assert s["received"] == s["accepted"] == 3 and s["queued"] == 0


def test_a_takeover_is_applied_by_the_worker_before_any_newer_frame():
    # defect: the takeover reset the observer on the liveliness thread while the worker could be
    # stepping it, and a frame arriving in between started the plant cold
    info = read_model("rd-exp-recurrent")
    from edge_runtime.testing.inprocess import InProcessDaemon
    from edge_runtime.core.channel import WarmStart

    ys = [np.array([0.1 + 0.01 * k], np.float32) for k in range(20)]
    ref = make_observer(info)
    states = [ref.push(y)[0] for y in ys]
    d = InProcessDaemon(info)
    replay = [(encode_frame(k + 1, (k + 1) * info.h, ys[k]), 0.0) for k in (10, 11)]
    d.daemon.table.take_over("a", WarmStart(states[9], 10, 10 * info.h, 10, replay))
    d.put("edge-observer/a/y", encode_frame(13, 13 * info.h, ys[12]))  # newer, queued behind the takeover
    ch = d.daemon.channels["a"]
    assert ch.observer.frame == 0  # nothing applied off the worker
    d.drain()
    out = d.frames("a")
    assert [f.seq for f in out] == [11, 12, 13]
    assert rel_error(out[-1].values.reshape(states[12].shape), states[12]) < 1e-5
    s = d.daemon.status()["plants"]["a"]
    assert s["takeovers_warm"] == 1 and s["gaps"] == 0 and s["resets"] == 0


def test_unseen_plant_ids_do_not_grow_a_member_s_memory():
    # defect: `admit` created a standby record for any id before the limit applied, and the
    # ranking cached every id it had seen
    from edge_runtime.serve.cluster import ClusterSeat

    seat = ClusterSeat("dA", frames=4, max_records=16)
    for m in ("dB", "dC"):
        seat.membership.update(m, True)
    seat.membership.cache_limit = 256
    for i in range(5000):
        plant = f"unseen-{i}"
        if seat.route(plant) == "keep":
            rec = seat.record(plant)
            if rec is not None:
                rec.frame(encode_frame(1, 0.1, [0.1]), 0.0)
    st = seat.status(0)
    assert st["standby"] == 16 and st["standby_refused"] > 2000 and st["rank_cache"] <= 256


@pytest.fixture
def net():
    n = LocalNet("rd-exp-recurrent", ["--cluster-warmup", "0.3", "--max-plants", "1000"])
    yield n
    n.close()




def test_cluster_ownership_failover_rejoin_and_no_duplicates(net):
    from sim.generate import generate

    info = read_model("rd-exp-recurrent")
    ys = generate("rd-exp", 4, seed=21, progress=False).y.astype(np.float32)
    plants = [f"p{i}" for i in range(24)]
    for d in MEMBERS:
        net.start(d)
    net.wait_members(MEMBERS)
    k = send_frames(net, plants, ys, 1, 15)
    own = owners({d: net.status(d) for d in MEMBERS})
    assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())  # exclusive
    t_steady = time.perf_counter()
    k = send_frames(net, plants, ys, k, 10)
    assert net.duplicates(t_steady) == 0
    victims = [p for p, ds in own.items() if ds == ["dB"]]
    assert victims

    net.kill("dB")  # SIGKILL: no goodbye
    t_kill = time.perf_counter()
    k_kill = k
    k = send_frames(net, plants, ys, k, 30)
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
    k = send_frames(net, plants, ys, k, 10)
    assert net.duplicates(t_settled) == 0

    net.start("dB")  # rejoin: ownership moves back, still exclusive, no duplicates once settled
    net.wait_members(MEMBERS)
    k = send_frames(net, plants, ys, k, 10)
    own = owners({d: net.status(d) for d in MEMBERS})
    assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())
    assert sorted(p for p, ds in own.items() if ds == ["dB"]) == sorted(victims)  # the same id, the same plants
    t_back = time.perf_counter()
    send_frames(net, plants, ys, k, 10)
    assert net.duplicates(t_back) == 0
    counts = [net.status(d) for d in MEMBERS]
    assert sum(s["cluster"]["owned"] for s in counts) == len(plants)
