"""Cluster faults on loopback (a router and `--cluster` daemons as processes, each stopped by
its PID): the status of every member, the mode a user gets, a duplicate id, a hung member."""
import json
import signal
import subprocess
import time

import numpy as np
import pytest
from helpers import send_frames

from edge_runtime.cli import main
from edge_runtime.testing.localnet import LocalNet, owners

pytest.importorskip("zenoh")




@pytest.fixture(scope="module")
def ys():
    from sim.generate import generate

    return generate("rd-exp", 4, seed=21, progress=False).y.astype(np.float32)


def test_a_wildcard_status_query_answers_for_every_member_and_a_duplicate_id_is_refused(ys):
    # defects: every daemon replied on the query's key, so zenoh's default consolidation kept
    # one arbitrary member; a daemon started under a running member's id served its plants twice
    net = LocalNet("rd-exp-recurrent", ["--cluster-warmup", "0.2"])
    try:
        for d in ("dA", "dB"):
            net.start(d)
        net.wait_members(["dA", "dB"])
        send_frames(net, [f"p{i}" for i in range(8)], ys, 1, 3, period=0.05)
        statuses = net.statuses()
        assert sorted(s["daemon"] for s in statuses) == ["dA", "dB"]
        assert sum(s["cluster"]["owned"] for s in statuses) == 8
        first = net.daemons["dB"]
        dup = net.start("dB", stderr=subprocess.PIPE)
        net.daemons["dB"] = first  # the first dB runs on; the refused one exits by itself
        assert dup.wait(30) == 2
        err = dup.stderr_text().strip().splitlines()
        assert len(err) == 1 and "already in use" in err[0] and "dB" in err[0], err
    finally:
        net.close()


def test_cluster_refuses_peer_mode_with_one_line(capsys):
    # defect: members in zenoh's default (peer) mode behind a router never saw one another
    assert main(["run", "--model", "rd-exp-recurrent", "--cluster", "-m", "peer", "-e", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "-m client" in err[0]


def test_a_hung_member_rejoins_and_takes_its_plants_back_warm(tmp_path, ys):
    # defect: a member stopped past the lease believed it was alone on SIGCONT, kept its stale
    # channels and restarted its plants at a gap
    conf = tmp_path / "lease.json5"
    conf.write_text(json.dumps({"scouting": {"multicast": {"enabled": False}}, "listen": {"endpoints": []},
                                "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}}}}))
    net = LocalNet("rd-exp-recurrent", ["--cluster-warmup", "0.3", "-c", str(conf)])
    plants = [f"p{i}" for i in range(12)]
    members = ["dA", "dB", "dC"]
    try:
        for d in members:
            net.start(d)
        net.wait_members(members)
        k = send_frames(net, plants, ys, 1, 8, period=0.1)
        victims = sorted(p for p, ds in owners({d: net.status(d) for d in members}).items() if ds == ["dB"])
        assert victims
        net.daemons["dB"].send_signal(signal.SIGSTOP)
        k = send_frames(net, plants, ys, k, 30, period=0.1)  # 3 s: past the 1 s lease, the others take dB's plants over
        statuses = net.wait_members(["dA", "dC"], timeout=5)
        assert sorted(owners(statuses)) == sorted(plants)
        net.daemons["dB"].send_signal(signal.SIGCONT)
        k = send_frames(net, plants, ys, k, 25, period=0.1)
        statuses = net.wait_members(members, timeout=10)
        b = statuses["dB"]
        assert b["cluster"]["hangs"] == 1 and b["cluster"]["dropped_after_hang"] == len(victims)
        own = owners(statuses)
        assert sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())
        assert sorted(p for p, ds in own.items() if ds == ["dB"]) == victims
        for p in victims:  # taken back warm, from fresh records: no gap, no restart
            s = b["plants"][p]
            assert s["takeovers_warm"] == 1 and s["takeovers_cold"] == 0 and s["gaps"] == 0, s
        t_settled = time.perf_counter()
        send_frames(net, plants, ys, k, 10, period=0.1)
        assert net.duplicates(t_settled) == 0
    finally:
        if "dB" in net.daemons:
            net.daemons["dB"].send_signal(signal.SIGCONT)
        net.close()
