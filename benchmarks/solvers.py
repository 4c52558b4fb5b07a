"""Solver speed: batched vs single instance vs a per-node Python loop, and a full
1100-instance generation (wall time, peak resident memory of the process tree).

    python benchmarks/solvers.py [--batch 1000] [--loop-instances 2]

Prints one table; every ratio is against numbers measured in the same run.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from edge_runtime.core.errors import rel_l2_global
import node_loops  # the sibling module: python puts this script's folder first on sys.path
from sim import BENCHMARKS, make_benchmark
from sim.simulate import simulate


def _tree_rss_kb(pid: int) -> int:
    """Resident memory of a process and all its descendants, from /proc."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                total += next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, StopIteration, ProcessLookupError):
            pass
    return total


def generate_1100(name: str) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "sim.cli", "generate", name, "--n", "1100", "--seed", "0",
               "--out", os.path.join(tmp, "d.npz")]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        peak = [0]

        def sample():
            while proc.poll() is None:
                peak[0] = max(peak[0], _tree_rss_kb(proc.pid))
                time.sleep(0.02)

        t = threading.Thread(target=sample)
        t.start()
        proc.wait()
        t.join()
        if proc.returncode != 0:
            raise SystemExit(f"generation of {name} failed")
        return time.perf_counter() - start, peak[0] / 1024


def per_instance(bench, u0, u_hat0) -> float:
    """Seconds per instance of a warm solve: the propagators are factorised on the first
    call (the generation column includes that, process start and file writing)."""
    if not bench.instance_params():  # arz has nothing to precompute (and per-instance rho*)
        simulate(bench, u0[:2], u_hat0[:2])
    start = time.perf_counter()
    simulate(bench, u0, u_hat0)
    return (time.perf_counter() - start) / len(u0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--loop-instances", type=int, default=2)
    args = ap.parse_args()
    rows = []
    loops = {"rd-exp": node_loops.rd_exp, "rd-pt": node_loops.rd_pt, "arz": node_loops.arz}
    for name in BENCHMARKS:
        rng = np.random.default_rng(0)
        cls = BENCHMARKS[name]
        inst = cls.sample_instance_params(rng, args.batch)
        bench = make_benchmark(name, **inst)
        u0 = bench.sample_initial_state(rng, args.batch, "paper")
        u_hat0 = bench.default_initial_estimate(args.batch)
        batched = per_instance(bench, u0, u_hat0)
        single_bench = make_benchmark(name, **{k: v[:1] for k, v in inst.items()})
        single = min(per_instance(single_bench, u0[:1], u_hat0[:1]) for _ in range(2))
        k = args.loop_instances
        start = time.perf_counter()
        loop_est = []
        for i in range(k):
            b_i = make_benchmark(name, **{key: v[i:i + 1] for key, v in inst.items()})
            loop_est.append(loops[name](b_i, u0[i, :, 0] if name != "arz" else u0[i], u_hat0[i, :, 0] if name != "arz" else u_hat0[i]))
        loop = (time.perf_counter() - start) / k
        ref = simulate(make_benchmark(name, **{key: v[:k] for key, v in inst.items()}), u0[:k], u_hat0[:k]).u_hat
        ref = ref[..., 0] if name != "arz" else ref
        agree = max(rel_l2_global(np.asarray(e), r) for e, r in zip(loop_est, ref))
        gen_s, gen_mb = generate_1100(name)
        rows.append((name, batched, single, loop, agree, gen_s, gen_mb))

    print(f"solver speed on this machine ({os.cpu_count()} cores), seconds per instance")
    print("| benchmark | batched (B={}) | single | per-node loop | loop / batched | single / batched "
          "| loop vs ours (rel. L2) | generate 1100 (s) | peak RSS (MB) |".format(args.batch))
    print("|---|---|---|---|---|---|---|---|---|")
    for name, batched, single, loop, agree, gen_s, gen_mb in rows:
        print(f"| {name} | {batched:.2e} | {single:.2e} | {loop:.2e} | {loop / batched:,.0f}x | "
              f"{single / batched:,.1f}x | {agree:.1e} | {gen_s:.1f} | {gen_mb:.0f} |")


if __name__ == "__main__":
    main()
