"""Run-time assurance study: the shipped models under faults, through the daemon's own path
(`edge_runtime.testing.inprocess`: intake, observers, shadow, monitor, fallback), frame by frame.

    python benchmarks/monitor.py [--models rd-exp-recurrent,...] [--n-clean 100] [--n 20]

(a run over some models replaces their entries in --out and keeps the others')

Per model: 1. the clean run (fresh test instances, seed 11) in monitor-only mode gives the
divergence after the warm-up; the threshold is D = 1.5 x its maximum.  2. each scenario
runs twice at that D: monitor only (the neural estimate always out) and with fallback.
Columns: error against the PDE observer fed the same stream (rel. L2, the paper's metric),
without / with fallback; error of the published estimate against the (scaled) truth;
alarm delay = frames from the first armed frame with d > D to the first frame published
from the PDE observer (median over alarmed instances; "-": never over D); instances with
an alarm; switches into fallback (max per instance).
"""
from __future__ import annotations

import argparse

import numpy as np

import per_model_results  # a sibling module (python puts benchmarks/ first on sys.path)
from edge_runtime.core.assurance import FLAG_CLASSICAL, AssuranceConfig
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.core.model import read_model, shipped_models
from edge_runtime.core.errors import rel_l2_paper
from edge_runtime.core.observers import Classical
from edge_runtime.commands.replay import Faults
from sim.generate import generate

WARMUP = 20


def pde_reference(info, ys):
    """The PDE observer on the same (faulty) stream: [P, K, nx, S]; NaN for an instance on
    which it fails (arz's positivity and CFL checks refuse a faulty stream's state)."""
    out = []
    for y in ys:
        obs = Classical(info)
        try:
            out.append(np.stack([obs.push(v)[0] for v in y.astype(np.float32)]))
        except (FloatingPointError, ValueError):
            out.append(np.full((len(y), info.nx, info.states), np.nan, np.float32))
    return np.stack(out)


def run(info, ys, threshold, fallback):
    cfg = AssuranceConfig(threshold if fallback else None, warmup=WARMUP)
    d = InProcessDaemon(info, DaemonConfig(daemon_id="study", shadow=True, assurance=cfg, max_plants=len(ys),
                                           queue_limit=4))
    plants = [f"p{i}" for i in range(len(ys))]
    return list(d.stream(ys.astype(np.float32), info.h, plants).values()), d.daemon.status()


def scenarios(info, n):
    b = info.benchmark
    clean = generate(b, n, seed=12, variant=info.meta["variant"], progress=False)
    y_rms = float(np.sqrt(np.mean(clean.y[:, 1:] ** 2)))
    yield "clean (%d)" % n, clean, Faults(), None
    for rel in (0.01, 0.05):
        yield f"noise {rel:.0%} of y rms", clean, Faults(), rel * y_rms
    yield "bias 10% of y rms", clean, Faults(bias=0.1 * y_rms), None
    for s in (3, 10, 30):
        yield f"scale {s}", clean, Faults(scale=s), None
    yield "stuck after frame 30", clean, Faults(stuck_after=30), None
    yield "ic smooth", generate(b, n, seed=13, ic="smooth", variant=info.meta["variant"], progress=False), Faults(), None
    if b == "arz":
        # below the training range [0.11, 0.12]: above it the plant itself blows up (measured from 0.122)
        yield "rho* in [0.09, 0.095]", generate(b, n, seed=14, overrides={"rho_star_low": 0.09, "rho_star_high": 0.095},
                                                progress=False), Faults(), None


def faulty(ds, faults, noise, seed=0):
    k = np.arange(1, len(ds.t))
    ys = np.stack([np.stack([faults.measurement(lambda j: ds.y[i, j], kk) for kk in k]) for i in range(ds.n)])
    if noise:
        ys = ys + noise * np.random.default_rng(seed).standard_normal(ys.shape)
    return ys, faults.scale * ds.u[:, 1:]


def study(name, n_clean, n):
    info = read_model(name)
    clean = generate(info.benchmark, n_clean, seed=11, variant=info.meta["variant"], progress=False)
    ys, _ = faulty(clean, Faults(), None)
    res, _ = run(info, ys, None, fallback=False)
    d_clean = np.concatenate([r["monitor"][WARMUP:, 0] for r in res])
    threshold = 1.5 * float(np.nanmax(d_clean))
    rows = [{"scenario": f"clean ({n_clean}), threshold from it", "alarmed": 0, "of": n_clean,
             "d_clean_max": float(np.nanmax(d_clean)), "threshold": threshold}]
    res_fb, _ = run(info, ys, threshold, fallback=True)
    rows[0]["alarmed"] = int(sum(np.any(r["flags"] & FLAG_CLASSICAL) for r in res_fb))
    for label, ds, faults, noise in scenarios(info, n):
        ys, truth = faulty(ds, faults, noise)
        ref = pde_reference(info, ys)
        mon, _ = run(info, ys, threshold, fallback=False)
        fb, st = run(info, ys, threshold, fallback=True)
        k = min(len(r["estimates"]) for r in mon + fb)  # feed-forward: whole windows only
        shape = (len(ys), k, info.nx, info.states)
        est_mon = np.stack([r["estimates"][:k] for r in mon]).reshape(shape)
        est_fb = np.stack([r["estimates"][:k] for r in fb]).reshape(shape)
        ok = np.all(np.isfinite(ref[:, :k]), axis=(1, 2, 3))  # instances where the PDE observer ran
        if not ok.any():
            rows.append({"scenario": label, "pde_ok": 0, "of": len(ys)})
            continue
        est_mon, est_fb, ref, truth, mon, fb = est_mon[ok], est_fb[ok], ref[ok], truth[ok], \
            [r for r, g in zip(mon, ok) if g], [r for r, g in zip(fb, ok) if g]
        st["plants"] = {p: v for (p, v), g in zip(st["plants"].items(), ok) if g}
        delays = []
        for r in fb:
            d = r["monitor"][:, 0]
            over = np.nonzero(d[WARMUP:] > threshold)[0]
            pde = np.nonzero(r["flags"] & FLAG_CLASSICAL)[0]
            if over.size and pde.size:
                delays.append(int(pde[0] - (over[0] + WARMUP)))
        alarms = [s["monitor"]["alarms"] for s in st["plants"].values()]
        rows.append({"scenario": label, "err_pde_nn": rel_l2_paper(est_mon, ref[:, :k]), "err_pde_fb": rel_l2_paper(est_fb, ref[:, :k]),
                     "err_truth_fb": rel_l2_paper(est_fb, truth[:, :k]), "err_truth_pde": rel_l2_paper(ref[:, :k], truth[:, :k]),
                     "delay": float(np.median(delays)) if delays else None, "alarmed": int(sum(a > 0 for a in alarms)),
                     "of": int(ok.sum()), "pde_ok": int(ok.sum()), "n": len(ys), "switches_max": int(max(alarms))})
    return {"model": name, "threshold": threshold, "warmup": WARMUP, "rows": rows}


def table(result) -> str:
    lines = [f"### {result['model']} (D = {result['threshold']:.3g}: 1.5 x the clean maximum after {result['warmup']} "
             "frames of warm-up)", "",
             "| scenario | vs PDE, neural only | vs PDE, with fallback | vs truth, with fallback (PDE alone) | "
             "alarm delay (frames) | instances alarmed | switches (max) |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if "pde_ok" in r and r["pde_ok"] == 0:
            lines.append(f"| {r['scenario']} | the PDE observer fails on all {r['of']} instances | | | | | |")
            continue
        if "err_pde_nn" not in r:
            lines.append(f"| {r['scenario']} | d max {r['d_clean_max']:.3g} | | | | {r['alarmed']}/{r['of']} | |")
            continue
        delay = "-" if r["delay"] is None else f"{r['delay']:g}"
        note = "" if r["pde_ok"] == r["n"] else f" (the PDE observer ran on {r['pde_ok']}/{r['n']})"
        lines.append(f"| {r['scenario']}{note} | {r['err_pde_nn']:.2e} | {r['err_pde_fb']:.2e} | {r['err_truth_fb']:.2e} "
                     f"({r['err_truth_pde']:.2e}) | {delay} | {r['alarmed']}/{r['of']} | {r['switches_max']} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(p.stem for p in shipped_models()))
    ap.add_argument("--n-clean", type=int, default=100)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--out", default="results/monitor.json")
    args = ap.parse_args()
    results = []
    for name in args.models.split(","):
        results.append(study(name, args.n_clean, args.n))
        print(table(results[-1]), "\n", flush=True)
    per_model_results.update(args.out, results)


if __name__ == "__main__":
    main()
