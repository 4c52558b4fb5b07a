"""arz outlet ramp metering (issue 21, `sim/arz_ramp.py`): 20 fresh roads of the arz-var family
(rho*, v*, tau each their own; seed 2101), the paper's 10 % waves, 300 s (150 frames of 2 s).

    python benchmarks/ramp_metering.py [--n 20] [--seed 2101]

Rows: the open road (U = 0: outflow held at q*), the minimum-time law on the true state, on
the PDE observer's estimate and on the neural observer's (`--model`, an arz-var model; anchored
at the road's equilibrium, `edge_runtime.control.loop_observers.RoadObserver`, and not); the PDE loop with 1 to 40 frames of delay, the neural one with 5 and 20; tau 20 % off the design
in the plant; the meter saturated at 5 % of q* (the smallest road's).  Per row, over the roads: the deviation's norm
ratio at 300 s (mean, worst), its decay rate after the slowest road's rest time t_f (mean), the
effort int U^2 dt (mean), diverged roads.  Then the loop over Zenoh (`--zenoh`, default on): the
daemon (`run --control`, onnx with and without `--anchor`, and classical) and `edge-observer plant --benchmark arz` as
processes on loopback, the road of seed `--seed`, at the native rate (a frame every 2 s: 300 s
each) and 25x faster.  Writes results/ramp-metering.md and .json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sim.arz_ramp import RampMeteredArz, simulate_ramp_loop
from sim.arz_var import ArzVar

RESULTS = Path("results")
FRAMES = 150
DELAYS = (1, 2, 5, 10, 20, 40)


def row(result) -> dict:
    s = result.summary()
    ratio = np.array([r["norm_ratio"] for r in s])
    return {"norm_ratio_mean": float(np.nanmean(ratio)), "norm_ratio_max": float(np.nanmax(ratio)),
            "decay_rate_mean": float(np.mean([r["decay_rate"] for r in s])),
            "effort_mean": float(np.mean([r["effort"] for r in s])),
            "diverged": int(sum(r["diverged_at_s"] is not None for r in s))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2101)
    ap.add_argument("--model", default="arz-var-recurrent", help="the neural rows' road-conditioned model")
    ap.add_argument("--no-zenoh", dest="zenoh", action="store_false", help="skip the loop over Zenoh (10 minutes)")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    roads = RampMeteredArz(**ArzVar.sample_instance_params(rng, args.n))
    u0 = roads.sample_initial_state(rng, args.n, "paper")
    q_min = float(roads.q_star.min())
    from edge_runtime.control.loop_observers import RoadObserver
    from edge_runtime.core.model import read_model

    model = read_model(args.model)
    cases = [("open", "open", {}), ("state feedback", "state", {}), ("PDE-observer feedback", "pde", {}),
             (f"neural feedback ({model.path.name}, anchored)", "neural", {"neural": RoadObserver(model)}),
             (f"neural feedback ({model.path.name}, not anchored)", "neural",
              {"neural": RoadObserver(model, anchored=False)})]
    cases += [(f"PDE-observer feedback, delay {d} frames ({2 * d} s)", "pde", {"delay": d}) for d in DELAYS]
    cases += [(f"neural feedback (anchored), delay {d} frames ({2 * d} s)", "neural",
               {"delay": d, "neural": RoadObserver(model)}) for d in (5, 20)]
    cases += [("state feedback, tau +-20 % in the plant", "state", {"disturbance": "mismatch"}),
              ("PDE-observer feedback, tau +-20 % in the plant", "pde", {"disturbance": "mismatch"}),
              ("PDE-observer feedback, U saturated at 5 % of q*", "pde", {"u_max": 0.05 * q_min})]
    out = {"n": args.n, "seed": args.seed, "frames": FRAMES, "horizon_s": FRAMES * roads.h,
           "rest_time_s": [float(roads.rest_time().min()), float(roads.rest_time().max())], "rows": {}}
    for label, feedback, kw in cases:
        t0 = time.perf_counter()
        out["rows"][label] = r = row(simulate_ramp_loop(roads, u0, feedback, FRAMES, **kw))
        print(f"{label}: {json.dumps(r)} ({time.perf_counter() - t0:.1f} s)", flush=True)
    if args.zenoh:
        from closed_loop import zenoh_loop  # the one runner of daemon + plant node

        from sim.arz_ramp import metered_road

        node = metered_road(args.seed)
        opened = simulate_ramp_loop(node.bench, node.frame(None), "open", FRAMES).norms[0]
        out["zenoh_open_norm_ratio"] = float(opened[-1] / opened[0])  # the same road, U = 0, in process
        out["zenoh"] = {}
        for backend, anchor, speed in (("onnx", True, 1), ("classical", False, 1), ("onnx", True, 25),
                                       ("onnx", False, 25), ("classical", False, 25)):
            who = f"neural ({model.path.name}{', --anchor' if anchor else ', not anchored'})" if backend == "onnx" \
                else "PDE observer"
            label = f"{who}, {'native rate' if speed == 1 else f'{speed}x real time'}"
            t0 = time.perf_counter()
            out["zenoh"][label] = z = zenoh_loop("arz", model, args.seed, backend, rate=speed / roads.h,
                                                 daemon_args=("--anchor",) if anchor else ())[0]
            print(f"zenoh {label}: {json.dumps(z)} ({time.perf_counter() - t0:.1f} s)", flush=True)
    (RESULTS / "ramp-metering.json").write_text(json.dumps(out, indent=1))
    lines = [f"{args.n} fresh arz-var roads (seed {args.seed}), the paper's 10 % waves, {out['horizon_s']:g} s; the "
             f"linearised loop's rest time t_f {out['rest_time_s'][0]:.0f}-{out['rest_time_s'][1]:.0f} s.", "",
             "| loop | norm ratio at 300 s (mean / worst) | decay rate after t_f (1/s) | effort int U^2 dt | diverged |",
             "|---|---|---|---|---|"]
    for label, r in out["rows"].items():
        lines.append(f"| {label} | {r['norm_ratio_mean']:.2e} / {r['norm_ratio_max']:.2e} | {r['decay_rate_mean']:.4f} | "
                     f"{r['effort_mean']:.3g} | {r['diverged']}/{args.n} |")
    if "zenoh" in out:
        lines += ["", f"Over Zenoh (daemon `run --model {model.path.name} --control` + `edge-observer plant --benchmark "
                  f"arz --seed {args.seed}`, loopback; the same road open: "
                  f"{out['zenoh_open_norm_ratio']:.2e}):", "",
                  "| observer, rate | frames | seconds | norm ratio at 300 s | inputs applied | loop latency p50 / p99 (ms) |",
                  "|---|---|---|---|---|---|"]
        for label, z in out["zenoh"].items():
            lat = z["latency_s"] or {}
            lines.append(f"| {label} | {z['frames']} | {z['seconds']:.0f} | {z['norm_ratio']:.2e} | {z['u_applied']} | "
                         f"{lat.get('p50', float('nan')) * 1e3:.2f} / {lat.get('p99', float('nan')) * 1e3:.2f} |")
    (RESULTS / "ramp-metering.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
