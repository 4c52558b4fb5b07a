"""The heterogeneous fleet (issue 22): one daemon, 1,000 rd-var plants, each with its own lam,
through the daemon's own path in process (`edge_runtime.testing.inprocess`: intake, validation, the
backend's observers, the estimate publisher; no sockets, so the numbers are the daemon's
compute, which one worker thread must fit into one core).

    python benchmarks/param_fleet.py [--plants 1000] [--frames 30] [--backends onnx,neural-gains,classical]
    python benchmarks/param_fleet.py --benchmark arz-var     # the traffic fleet: onnx and classical

Stated rates: every plant sends one frame per 1/RATE s (rd-var: RATE = 10 Hz, a field bus; the
observer's frame interval is the model's h, the stream is the plant at its own time scale;
arz-var: a road's own rate, one frame per h = 2 s, as loop detectors report), and the table
says what the same fleet's cost allows at up to what rate.

1. constant lam: 1,000 distinct plants (data/rd-var-fleet.npz, seed 2301): the coefficients
   of every plant once, then `--frames` rounds of one frame per plant;
2. drift: lam drifts (random walk, drift = 1 per sqrt(s)) and is re-sent every M = 10 frames
   (data/rd-var-fleet-drift.npz, 200 drifting plants, seed 2302, cycled over the fleet):
   rounds with an update for every plant, and rounds without.
3. arz-var (`--benchmark arz-var`): 1,000 road segments, each with its own rho*, v* and tau
   (data/arz-var-fleet.npz, seed 2311), the constants once, then `--frames` rounds; its
   observer's gains are closed form, so its backends are onnx (arz-var-recurrent) and classical.
   Rows are labelled "arz-var <backend>".
Per backend: CPU seconds per round (steady, and with the fleet's coefficient updates), the CPU
seconds per second at RATE (with the drift's updates every M frames), the largest fleet one
worker serves in real time at RATE (from the measured per-plant costs: linear in the plants,
as the rounds' costs are), the time from a coefficient update to the first estimate that uses
it (one plant alone: its update cost and step; a round where every plant updates: the round),
and the estimates' error against the exact-gain PDE observer (the datasets' u_hat).
Writes results/param-fleet.md and results/param-fleet.json (merged per backend).
"""
from __future__ import annotations

import edge_runtime.one_blas_thread  # noqa: F401 - as `edge-observer run` (before numpy)
import argparse
import json
import time
from pathlib import Path

import numpy as np

from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from sim.dataset import load

RATE = 10.0  # frames per second per plant (rd-var; a fleet spec may state its own)
EVERY = 10  # drift: coefficients re-sent every M frames
RESULTS = Path("results")
# per benchmark: its fleet datasets (path -> how generate makes it), the conditioned model, the backends
FLEETS = {
    "rd-var": {"data": {"constant": "data/rd-var-fleet.npz", "drift": "data/rd-var-fleet-drift.npz"},
               "model": "rd-var-recurrent", "backends": "onnx,neural-gains,classical"},
    "arz-var": {"data": {"constant": "data/arz-var-fleet.npz"}, "model": "arz-var-recurrent",
                "backends": "onnx,classical", "rate": 0.5},
}
GENERATE = {"data/arz-var-fleet.npz": ("arz-var", 1000, 2311)}  # (the rd-var ones: scripts/reproduce.sh)


def fleet_data(path: str):
    p = Path(path)
    if not p.exists() and path in GENERATE:
        from sim.dataset import save
        from sim.generate import generate

        name, n, seed = GENERATE[path]
        save(generate(name, n, seed, progress=False), p)
    return load(p)


def fleet(info, backend: str, gains: str | None, ds, plants: int, frames: int, drift: bool, rate: float = RATE) -> dict:
    cfg = DaemonConfig(daemon_id="fleet", backend=backend, gains=gains if backend == "neural-gains" else None,
                       max_plants=plants + 1, queue_limit=8, max_batch=1024, frame_interval=1 / rate)
    d = InProcessDaemon(info, cfg)
    names = [f"p{i}" for i in range(plants)]
    src = np.arange(plants) % ds.n
    coeffs = ds.coeffs if ds.coeffs.ndim == 4 else ds.coeffs[:, None]
    keys_y = [d.keys.key(p, "y") for p in names]
    keys_c = [d.keys.key(p, "coeffs") for p in names]

    def send_coeffs(frame):
        payloads = [encode_frame(frame + 1, frame * info.h, coeffs[src[i], min(frame, coeffs.shape[1] - 1)])
                    for i in range(plants)]
        c0 = time.process_time()  # the sensors' encoding is not the daemon's time
        for key, payload in zip(keys_c, payloads):
            d.put(key, payload)
        return time.process_time() - c0

    c0, w0 = time.process_time(), time.perf_counter()
    send_coeffs(0)
    d.drain()
    setup = {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}
    rounds = []
    for k in range(1, frames + 1):
        update = drift and k > 1 and (k - 1) % EVERY == 0
        # the coefficients of frame k - 1 govern the step to frame k (as replay sends them)
        spent = send_coeffs(k - 1) if update else 0.0
        payloads = [encode_frame(k, k * info.h, ds.y[src[i], k]) for i in range(plants)]
        c0 = time.process_time()
        for key, payload in zip(keys_y, payloads):
            d.put(key, payload)
        d.drain()
        rounds.append((spent + time.process_time() - c0, update))
        if k % 10 == 0 and k < frames:
            d.clear()  # the recorder keeps only the last rounds' estimates
    st = d.status()
    published = sum(p["published"] for p in st["plants"].values())
    k_last = frames - (frames - 1) % 10  # the first frame after the last clear
    served = [i for i, p in enumerate(names) if len(d.frames(p)) == frames + 1 - k_last]
    ref = ds.u_hat[src[served], k_last:frames + 1]  # [P, frames since the clear, nx, S]
    est = np.stack([np.stack([f.values for f in d.frames(names[i])]) for i in served]).reshape(ref.shape)
    # per state field (arz: rho and v apart, as training measures), then their mean
    err = (np.linalg.norm(est - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))).mean(-1)
    steady = [c for c, u in rounds if not u][1:]  # the first round allocates
    with_update = [c for c, u in rounds if u]
    costs = [p["coeffs"]["last_ms"] for p in st["plants"].values() if p["coeffs"]["last_ms"]]
    update_ms = float(np.median([sum(c.values()) for c in costs])) if costs else 0.0
    step_s = float(np.median(steady))
    update_round = float(np.median(with_update)) if with_update else None
    cpu_per_s = step_s * rate + ((update_round - step_s) * rate / EVERY if update_round is not None else 0.0)
    return {"plants": plants, "rate_hz": rate, "served": len(served), "frames": frames, "published": published, "expected": plants * frames,
            "rejected": sum(p["rejected_total"] for p in st["plants"].values()), "setup": setup,
            "round_cpu_s": step_s, "update_round_cpu_s": update_round, "cpu_s_per_s": cpu_per_s,
            "real_time_plants": int(plants / cpu_per_s) if cpu_per_s > 0 else None,
            "update_cost_ms_per_plant": update_ms, "update_cost_parts_ms": {k: float(np.median([c[k] for c in costs])) for k in costs[0]} if costs else {},
            "update_to_estimate_ms_alone": update_ms + 1e3 * step_s / plants,
            "update_to_estimate_ms_all_at_once": None if update_round is None else update_round * 1e3,
            "rel_l2_vs_exact_gain_pde": {"mean": float(err.mean()), "max": float(err.max()),
                                         "frames": [int(k_last), frames]}}


def table(r: dict) -> str:
    lines = [f"One worker thread, in process; every plant sends a frame at the stated rate; drift: lam re-sent every {EVERY} "
             "frames.  rd-var's rows unlabelled; arz-var's (roads with their own rho*, v*, tau) labelled.", "",
             "| backend | case | plants | rate | CPU s per round (steady / with updates) | CPU s per s | plants in real time "
             "| these plants at up to | update per plant | update -> estimate (alone / all at once) "
             "| error vs exact-gain PDE (mean / max) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, v in sorted(r.items()):
        backend, case = key.split(":")
        upd = "" if v["update_round_cpu_s"] is None else f" / {v['update_round_cpu_s']:.3f}"
        all_at_once = "" if v["update_to_estimate_ms_all_at_once"] is None else \
            f" / {v['update_to_estimate_ms_all_at_once'] / 1e3:.2f} s"
        parts = ", ".join(f"{k.replace('_ms', '')} {x:.2f}" for k, x in v["update_cost_parts_ms"].items())
        rate = v.get("rate_hz", RATE)  # (rows measured before rates were per fleet: RATE)
        lines.append(f"| {backend} | {case} | {v['plants']} | {rate:g} Hz | {v['round_cpu_s']:.3f}{upd} | {v['cpu_s_per_s']:.2f} | "
                     f"{v['real_time_plants']} | {rate / v['cpu_s_per_s']:.2g} Hz | "
                     f"{v['update_cost_ms_per_plant']:.2f} ms ({parts}) | "
                     f"{v['update_to_estimate_ms_alone']:.2f} ms{all_at_once} | "
                     f"{v['rel_l2_vs_exact_gain_pde']['mean']:.2e} / {v['rel_l2_vs_exact_gain_pde']['max']:.2e} |")
    refused = max((v["plants"] - v["served"] for k, v in r.items() if k.endswith(":constant")), default=0)
    lines += ["", "Plants in real time: one worker thread (one core) at the stated rate, from the measured costs "
              "(linear in the plants); \"these plants at up to\": the rate at which this fleet still fits one core.  "
              f"Up to {refused} of a fleet's constant plants have coefficients outside the conditioned model's training "
              "range: refused (`coeffs_out_of_range`) and not served, by every backend (the range is the model's).  The error "
              "of the PDE backends is the streamed observer's against the dataset's (frame-rate measurements, "
              "started at frame 1): their floor, the same for exact and neural gains."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--benchmark", choices=sorted(FLEETS), default="rd-var")
    ap.add_argument("--backends", default=None, help="default: the benchmark's (rd-var onnx,neural-gains,classical; "
                    "arz-var onnx,classical)")
    ap.add_argument("--model", default=None, help="the conditioned model (default <benchmark>-recurrent; another: its "
                    "onnx rows are labelled with its name)")
    ap.add_argument("--gains", default="rd-var-gains")
    ap.add_argument("--cases", default=None, help="default: the benchmark's (rd-var constant,drift; arz-var constant)")
    ap.add_argument("--render", action="store_true", help="only render results/param-fleet.md from the JSON")
    args = ap.parse_args(argv)
    path = RESULTS / "param-fleet.json"
    if args.render:
        text = table(json.loads(path.read_text()))
        (RESULTS / "param-fleet.md").write_text(text)
        print(text)
        return 0
    spec = FLEETS[args.benchmark]
    model = args.model or spec["model"]
    info = read_model(model)
    cases = (args.cases or ",".join(spec["data"])).split(",")
    data = {case: fleet_data(spec["data"][case]) for case in cases}
    results = json.loads(path.read_text()) if path.exists() else {}
    for backend in (args.backends or spec["backends"]).split(","):
        for case in cases:
            r = fleet(info, backend, args.gains, data[case], args.plants, args.frames, case == "drift", spec.get("rate", RATE))
            label = backend if model == spec["model"] or backend != "onnx" else f"{backend} ({model})"
            label = label if args.benchmark == "rd-var" else f"{args.benchmark} {label}"
            results[f"{label}:{case}"] = r
            print(backend, case, json.dumps({k: v for k, v in r.items() if k != "setup"}), flush=True)
            path.write_text(json.dumps(results, indent=1))
    text = table(results)
    (RESULTS / "param-fleet.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
