"""Cluster benchmark on loopback: a router, daemons started with --cluster, N plants.

    python benchmarks/cluster.py [--model arz-recurrent] [--plants 300] [--period 0.1]

1. Failover: 3 daemons; every plant sends a frame every --period s (real arz streams);
   one daemon is SIGKILLed.  Prints, over the orphaned plants: failover time (the kill to
   the new owner's first estimate: p50, max), estimates missed, duplicates, and the error
   of the first estimate after the takeover against the uninterrupted observer, beside the
   error a cold restart (the model's initial estimate) would have at that frame.
2. Throughput with 1, 2 and 3 daemons: every plant sends --burst frames back to back;
   estimates per second until all are back.
Figures from one run; this machine has 2 cores for all the processes.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from edge_runtime.testing.localnet import LocalNet, owners
from edge_runtime.core.errors import rel_l2_global as rel_error
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import decode_frame, encode_frame
from sim.generate import generate


def send(net, plants, ys, start, frames, period):
    t0 = time.perf_counter()
    for k in range(start, start + frames):
        for i, p in enumerate(plants):
            net.put(p, "y", encode_frame(k, k * 2.0, ys[i % len(ys), k % (ys.shape[1] - 1) + 1]))
        if (delay := t0 + (k - start + 1) * period - time.perf_counter()) > 0:
            time.sleep(delay)
    return start + frames


def reference(info, y_stream, upto):
    obs = make_observer(info)
    return [obs.push(y_stream[j % (len(y_stream) - 1) + 1])[0] for j in range(1, upto + 1)]


def failover(args, info, ys):
    net = LocalNet(args.model, ["--cluster-warmup", "0.5", "--max-plants", str(args.plants + 10)])
    try:
        members = ["dA", "dB", "dC"]
        for d in members:
            net.start(d)
        net.wait_members(members)
        plants = [f"seg{i}" for i in range(args.plants)]
        k = send(net, plants, ys, 1, 20, args.period)
        own = owners({d: net.status(d) for d in members})
        victims = [p for p, ds in own.items() if ds == ["dB"]]
        exclusive = sorted(own) == sorted(plants) and all(len(ds) == 1 for ds in own.values())
        steady_dups = net.duplicates()
        net.kill("dB")
        t_kill, k_kill = time.perf_counter(), k
        k = send(net, plants, ys, k, 30, args.period)
        time.sleep(1.0)
        first, seqs = {}, {}
        for p, seq, t, payload in net.estimates():
            seqs.setdefault(p, []).append(seq)
            if p in victims and t >= t_kill and p not in first:
                first[p] = (t - t_kill, decode_frame(payload))
        missed = sum(len(set(range(1, k)) - set(seqs.get(p, []))) for p in victims)
        times = np.array([dt for dt, _ in first.values()])
        warm, cold = [], []
        for p in victims[:20]:
            i = plants.index(p)
            f = first[p][1]
            ref = reference(info, ys[i % len(ys)], f.seq)
            warm.append(rel_error(f.values.reshape(ref[-1].shape), ref[-1]))
            cold_obs = make_observer(info)
            cold.append(rel_error(cold_obs.push(ys[i % len(ys)][f.seq % (ys.shape[1] - 1) + 1])[0], ref[-1]))
        after = net.duplicates(t_kill + 2.0)
        print(f"failover, {args.plants} plants, a frame every {args.period:g} s, 3 daemons, SIGKILL of one "
              f"({len(victims)} orphaned plants):")
        print()  # a Markdown table needs a blank line before it
        print("| exclusive before | duplicates before | failover p50 (ms) | failover max (ms) | taken over | "
              "estimates missed | duplicates (all) | duplicates 2 s after | takeover error warm (median) | "
              "cold restart error (median) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        print(f"| {exclusive} | {steady_dups} | {np.median(times) * 1e3:.0f} | {times.max() * 1e3:.0f} | "
              f"{len(first)}/{len(victims)} | {missed} | {net.duplicates()} | {after} | {np.median(warm):.2e} | "
              f"{np.median(cold):.2e} |")
        print(f"\n(frames sent {k_kill - 1} before the kill, {k - k_kill} after)")
    finally:
        net.close()


def throughput(args, ys):
    print(f"\nthroughput, {args.plants} plants x {args.burst} frames sent back to back:\n")
    print("| daemons | estimates back | seconds | estimates/s |")
    print("|---|---|---|---|")
    for n in (1, 2, 3):
        net = LocalNet(args.model, ["--cluster-warmup", "0.3", "--max-plants", str(args.plants + 10),
                                    "--queue", str(args.burst + 5)])
        try:
            members = [f"d{j}" for j in range(n)]
            for d in members:
                net.start(d)
            net.wait_members(members)
            plants = [f"tp{i}" for i in range(args.plants)]
            send(net, plants, ys, 1, 1, 0.0)  # channels exist before timing
            time.sleep(1.0)
            t0 = time.perf_counter()
            send(net, plants, ys, 2, args.burst, 0.0)
            want = args.plants * args.burst
            while time.perf_counter() - t0 < 60 and len(net.estimates(t0)) < want:
                time.sleep(0.02)
            got = net.estimates(t0)
            dt = (max(t for _, _, t, _ in got) - t0) if got else float("nan")
            print(f"| {n} | {len(got)}/{want} | {dt:.2f} | {len(got) / dt:,.0f} |", flush=True)
        finally:
            net.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="arz-recurrent")
    ap.add_argument("--plants", type=int, default=300)
    ap.add_argument("--period", type=float, default=0.1)
    ap.add_argument("--burst", type=int, default=20)
    args = ap.parse_args()
    info = read_model(args.model)
    ys = generate(info.benchmark, 8, seed=9, variant=info.meta["variant"], progress=False).y.astype(np.float32)
    failover(args, info, ys)
    throughput(args, ys)


if __name__ == "__main__":
    main()
