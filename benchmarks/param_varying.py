"""The parameter-varying study (issue 22): rd-var's gains from the kernel solver against the
neural-gains operator, and the three backends' estimates on fresh plants.

    python benchmarks/param_varying.py [--n 100] [--repeats 30] [--skip-backends]

1. speed, one run: the kernel solve (sim.kernels, refine 2 and 1) per plant (the median over
   20 plants of the family) against the gains model's prediction (onnxruntime, one thread) per
   plant and batched, and the propagator build both need before the first step; medians over
   `--repeats`;
2. accuracy on `--n` fresh lam in the training family and 20 % outside it (the cosine family
   with its mean in [20, 24], above the family's 8-20): p1's relative L2, p10's error, the
   solver's own error (refine 2 against refine 8), and the error system's slowest eigenvalue
   with neural gains against the exact gains' (the observer's decay rate);
3. the three backends (classical = the exact-gain PDE observer, neural-gains, the conditioned
   recurrent model), each through the runtime's observers on the same fresh streams: relative
   L2 against the exact-gain PDE observer over the horizon, in range and out of range.
Writes results/param-varying.md and results/param-varying.json.
"""
from __future__ import annotations

import edge_runtime.one_blas_thread  # noqa: F401 - as `edge-observer run` (before numpy)
import argparse
import json
import time
from pathlib import Path

import numpy as np

from edge_runtime.core.gains import GainsRunner, read_gains
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer, push_many
from edge_runtime.core.runner import OnnxRunner
from sim import make_benchmark
from sim.generate import generate
from sim.kernels import observer_gains
from sim.rd_var import RdVarParams, sample_family

SEED = 2201  # fresh: the shipped models trained on seeds 51 (observer) and 0 (gains)
OUTSIDE = {"mean_low": 20.0, "mean_high": 24.0, "sech2_fraction": 0.0}  # 20 % past the family's top mean
RESULTS = Path("results")


def median_time(fn, repeats: int) -> float:
    fn()  # the first call allocates
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def speed(gains_info, lam: np.ndarray, repeats: int) -> dict:
    x = np.linspace(0, 1, lam.shape[1])
    runner = GainsRunner(gains_info)
    # the solve's cost depends on lam (its iterations): the median over 20 plants of the family
    solve = float(np.median([median_time(lambda row=row: observer_gains(row, x, refine=2), 2) for row in lam[:20]]))
    solve1 = float(np.median([median_time(lambda row=row: observer_gains(row, x, refine=1), 2) for row in lam[:20]]))
    predict1 = median_time(lambda: runner.predict(lam[:1, :, None]), 10 * repeats)
    out = {"kernel_solve_ms": solve * 1e3, "kernel_solve_refine1_ms": solve1 * 1e3, "neural_per_plant_ms": predict1 * 1e3,
           "ratio_per_plant": solve / predict1, "ratio_per_plant_refine1": solve1 / predict1, "batched": {}}
    for b in (100, 1000):
        batch = np.resize(lam, (b, lam.shape[1]))[..., None]
        t = median_time(lambda: runner.predict(batch), max(3, repeats // 10))
        out["batched"][str(b)] = {"neural_ms_per_plant": t * 1e3 / b, "ratio": solve / (t / b)}
    g = observer_gains(lam[0], x)
    out["build_ms"] = median_time(lambda: make_benchmark("rd-var", lam=lam[0], gains=(g.p1, [g.p10])).prepare(),
                                  repeats) * 1e3
    return out


def slowest(bench) -> float:
    return float(np.sort(np.linalg.eigvals(bench.error_operator()).real)[-1])


def accuracy(gains_info, lam: np.ndarray) -> dict:
    x = np.linspace(0, 1, lam.shape[1])
    p1, p10 = GainsRunner(gains_info).predict(lam[..., None])
    exact = [observer_gains(row, x, refine=2) for row in lam]
    e1 = np.array([np.linalg.norm(a - g.p1) / np.linalg.norm(g.p1) for a, g in zip(p1, exact)])
    e10 = np.array([abs(a - g.p10) / g.p10 for a, g in zip(p10, exact)])
    fine = [observer_gains(row, x, refine=8) for row in lam[:10]]
    solver = np.array([np.linalg.norm(g.p1 - f.p1) / np.linalg.norm(f.p1) for g, f in zip(exact, fine)])
    coarse = np.array([np.linalg.norm(observer_gains(row, x, refine=1).p1 - f.p1) / np.linalg.norm(f.p1)
                       for row, f in zip(lam[:10], fine)])
    rates = []
    for row, a, b, g in zip(lam[:20], p1, p10, exact):
        neural = slowest(make_benchmark("rd-var", lam=row, gains=(a, [b])))
        rates.append(neural / slowest(make_benchmark("rd-var", lam=row, gains=(g.p1, [g.p10]))) - 1)
    rates = np.abs(rates)
    return {"p1_rel_l2": {"mean": float(e1.mean()), "p95": float(np.percentile(e1, 95)), "max": float(e1.max())},
            "p10_rel_max": float(e10.max()), "solver_refine2_vs_8_max": float(solver.max()),
            "solver_refine1_vs_8_max": float(coarse.max()),
            "decay_rate_rel_diff": {"mean": float(rates.mean()), "max": float(rates.max()), "n": len(rates)}}


def backends(model, gains, n: int, overrides: dict) -> dict:
    """Each backend through the runtime's observers on n fresh streams (frames 1..K, their
    coefficients first): relative L2 against the exact-gain PDE observer (the dataset's u_hat)."""
    info, ginfo = read_model(model), read_gains(gains)
    ds = generate("rd-var", n, seed=SEED + 7, overrides=overrides, progress=False)
    low, high = info.coeff_range["lam"]
    inside = float(np.mean((ds.coeffs >= low).all(axis=(1, 2)) & (ds.coeffs <= high).all(axis=(1, 2))))
    out = {"n": n, "share_inside_model_range": inside}
    for backend in ("classical", "neural-gains", "onnx"):
        obs = [make_observer(info, backend, runner=OnnxRunner(info) if backend == "onnx" else None,
                             gains_runner=GainsRunner(ginfo) if backend == "neural-gains" else None) for _ in range(n)]
        t0 = time.perf_counter()
        for o, c in zip(obs, ds.coeffs):
            o.set_coeffs(c)
        update = time.perf_counter() - t0
        est = np.zeros((n, ds.u.shape[1] - 1, ds.u.shape[2]))
        for k in range(1, ds.u.shape[1]):
            for i, released in enumerate(push_many(obs, [ds.y[i, k] for i in range(n)])):
                est[i, k - 1] = released[0][:, 0]
        ref = ds.u_hat[:, 1:, :, 0]
        err = np.linalg.norm(est - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))
        out[backend] = {"rel_l2_vs_exact_gain_pde": {"mean": float(err.mean()), "max": float(err.max())},
                        "update_ms_per_plant": update * 1e3 / n}
    return out


def table(r: dict) -> str:
    s, a = r["speed"], r["accuracy"]
    lines = ["### Gains: kernel solve against the neural-gains operator (one run, one thread)", "",
             "| what | time per plant | ratio to the kernel solve |", "|---|---|---|",
             f"| kernel solve (sim.kernels, refine 2: the classical backend's) | {s['kernel_solve_ms']:.1f} ms | 1 |",
             f"| kernel solve, refine 1 (4x coarser error, accuracy below) | {s['kernel_solve_refine1_ms']:.1f} ms | "
             f"{s['kernel_solve_ms'] / s['kernel_solve_refine1_ms']:.1f}x faster |",
             f"| neural gains, one plant per call | {s['neural_per_plant_ms'] * 1e3:.0f} us | {s['ratio_per_plant']:.0f}x "
             f"({s['ratio_per_plant_refine1']:.0f}x against refine 1) |"]
    for b, v in s["batched"].items():
        lines.append(f"| neural gains, {b} plants per call | {v['neural_ms_per_plant'] * 1e3:.1f} us | {v['ratio']:.0f}x |")
    lines += [f"| propagator build for the next step (both need it) | {s['build_ms']:.2f} ms | |", "",
              "| lam | p1 rel. L2 mean / 95th pct / max | p10 max rel. | decay-rate diff. mean / max |",
              "|---|---|---|---|"]
    for name, v in a.items():
        p = v["p1_rel_l2"]
        lines.append(f"| {name} | {p['mean']:.2e} / {p['p95']:.2e} / {p['max']:.2e} | {v['p10_rel_max']:.1e} | "
                     f"{v['decay_rate_rel_diff']['mean']:.2%} / {v['decay_rate_rel_diff']['max']:.2%} |")
    lines += ["", f"Solver accuracy (against refine 8, p1 rel. L2, max over 10 lam): refine 2 "
              f"{a['in range']['solver_refine2_vs_8_max']:.1e}, refine 1 {a['in range']['solver_refine1_vs_8_max']:.1e}.  "
              "Decay rate: the error system's slowest "
              "eigenvalue with the neural gains against the exact gains' (20 lam)."]
    if "backends" in r:
        lines += ["", "### The three backends on fresh plants (relative L2 against the exact-gain PDE observer)", "",
                  "| backend | in range: mean / max | 20 % outside: mean / max | coefficient update per plant |",
                  "|---|---|---|---|"]
        b_in, b_out = r["backends"]["in range"], r["backends"]["outside"]
        for name in ("classical", "neural-gains", "onnx"):
            i, o = b_in[name]["rel_l2_vs_exact_gain_pde"], b_out[name]["rel_l2_vs_exact_gain_pde"]
            lines.append(f"| {name} | {i['mean']:.2e} / {i['max']:.2e} | {o['mean']:.2e} / {o['max']:.2e} | "
                         f"{b_in[name]['update_ms_per_plant']:.2f} ms |")
        lines += ["", f"{b_in['n']} instances each; outside: the cosine family with mean in [20, 24] "
                  f"({b_out['share_inside_model_range']:.0%} of them inside the conditioned model's pointwise "
                  "training range, which the daemon enforces; this study feeds the observers directly).  classical "
                  "streams the dataset's own observer from frame-rate measurements (interpolated inside a frame)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--gains", default="rd-var-gains")
    ap.add_argument("--model", default="rd-var-recurrent")
    ap.add_argument("--skip-backends", action="store_true")
    args = ap.parse_args(argv)
    ginfo = read_gains(args.gains)
    x = np.linspace(0, 1, ginfo.nx)
    inside = sample_family(RdVarParams(), np.random.default_rng(SEED), args.n, x)
    outside = sample_family(RdVarParams(**OUTSIDE), np.random.default_rng(SEED + 1), args.n, x)
    r = {"speed": speed(ginfo, inside, args.repeats),
         "accuracy": {"in range": accuracy(ginfo, inside), "20 % outside": accuracy(ginfo, outside)},
         "gains_model": ginfo.path.name, "seed": SEED}
    if not args.skip_backends:
        r["backends"] = {"in range": backends(args.model, args.gains, args.n, {}),
                         "outside": backends(args.model, args.gains, args.n, OUTSIDE)}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "param-varying.json").write_text(json.dumps(r, indent=1))
    text = table(r)
    (RESULTS / "param-varying.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
