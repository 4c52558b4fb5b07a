"""The closed-loop study (issue 21): observer-based boundary control of rd-exp and rd-pt with
the state, the PDE observer, the neural observer (the shipped closed-loop model, through
onnxruntime) and no feedback, on fresh instances.

    python benchmarks/closed_loop.py [--n 20] [--benches rd-exp,rd-pt] [--parts feedback,delay,disturbance,fault,fault_pde,zenoh]

1. the four feedbacks: final state norm ratio, fitted decay rate, effort (`sim.closed_loop`);
2. the largest delay (frames) each feedback tolerates: every instance's norm ratio < 1 at the
   closed-loop horizon;
3. disturbances: the in-domain source and the +-20 % lam mismatch;
4. a 10x sensor fault from frame 50, through the daemon's own path in process
   (`edge_runtime.testing.inprocess`, the control sink, the plant stepped frame by frame with the U
   the daemon put): the bare neural loop against `--shadow --fallback-threshold D`, without
   and with `--innovation-gate G`, for a permanent fault and for bursts of 3 and 10 frames (a
   glitch, after which the sensor reads right again); `fault_pde`: the PDE observer alone
   under the same faults (the fallback);
5. the loop over Zenoh at the benchmark's native rate: `edge-observer run --control` and
   `edge-observer plant` as processes on loopback, measured loop latency and norm ratio, with
   the neural observer and with the PDE observer (`--backend classical`);
6. `sensitivity`: what the final-norm goal asks of an observer.  An exact observer whose
   estimate carries a relative error eps ||u|| phi (phi: a unit mode, sin(pi x) or sin(2 pi x))
   feeds the same law; its final norm over the exact observer's, against eps; and the neural
   loop's own relative estimate error after the first T (its norm and its sin(pi x) part).
Writes results/closed-loop.md and results/closed-loop.json, and the figure
results/closed-loop.png (state norm over time for the four feedbacks, and U).  `--parts`
reruns some parts only, `--benches` some benchmarks (merged into the JSON; the figure is redrawn
by a run of `feedback` for every benchmark).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from edge_runtime.core.assurance import AssuranceConfig
from edge_runtime.control.sink import ControlSink
from edge_runtime.control.loop_observers import LoopObserver
from edge_runtime.serve.daemon import DaemonConfig
from edge_runtime.testing.inprocess import InProcessDaemon
from edge_runtime.commands.launch import CLI, daemon
from edge_runtime.core.model import read_model
from edge_runtime.wire.protocol import encode_frame
from sim import make_benchmark
from sim.closed_loop import ActuatedPlant, l2_norms, simulate_loop
from sim.kernels import trapezoid_weights

SEED = 2101  # fresh instances (the training data used seeds 31-33 and 41-43)
DELAYS = (0, 1, 2, 3, 4, 6, 8, 12, 16, 24)
FAULT_FRAME, FAULT_GAIN = 50, 10.0
FAULTS = {"permanent": None, "3-frame burst": 3, "10-frame burst": 10}  # frames at 10x (None: to the end)
PARTS = ("feedback", "delay", "disturbance", "fault", "fault_pde", "zenoh", "sensitivity")
ERRORS = (-6e-2, -1e-2, -3e-3, -1e-3, 1e-3, 1e-2, 6e-2)  # relative estimate errors of the sensitivity part
THRESHOLD = 0.02  # the fallback threshold of the fault study
GATE = 2.0  # its innovation gate (--innovation-gate)


MODELS = {"dir": None}  # --model-dir: another folder than the shipped models


def model_name(bench: str) -> str:
    name = f"{bench}-recurrent-control"
    return name if MODELS["dir"] is None else str(Path(MODELS["dir"]) / f"{name}.onnx")


def loop(bench, u0, feedback, info, **kw):
    neural = LoopObserver(info) if feedback == "neural" else None
    return simulate_loop(bench, u0, feedback, bench.closed_loop_frames, neural=neural, **kw)


def summary(res) -> dict:
    rows = res.summary()
    ratios = np.array([r["norm_ratio"] for r in rows])
    return {"norm_ratio_median": float(np.median(ratios)), "norm_ratio_max": float(ratios.max()),
            "stable": int(np.sum(ratios < 1)), "diverged": int(sum(r["diverged_at_s"] is not None for r in rows)),
            "decay_rate_median": float(np.median([r["decay_rate"] for r in rows])),
            "effort_median": float(np.median([r["effort"] for r in rows])), "n": len(rows)}


class ErredObserver:
    """An exact observer (a copy of the plant, given the same inputs: the loop is undisturbed)
    whose estimate is the state plus eps ||u|| phi: `simulate_loop`'s neural feedback."""

    def __init__(self, bench, u0, eps: float, phi: np.ndarray):
        self.bench, self.u0, self.eps = bench, u0, eps
        self.phi = phi / l2_norms(bench.x, phi)

    def reset(self, n):
        self.copy = ActuatedPlant(self.bench, self.u0)

    def step(self, y, w):
        self.copy.step(w)
        frame = self.copy.frame(w)
        return (frame + self.eps * self.copy.norm(w)[:, None] * self.phi[None])[:, :, None]


def sensitivity(bench, u0, info) -> dict:
    """Final norm over the exact observer's (median over the instances) for each error and mode;
    the neural loop's relative estimate error after the first T (medians over frames, then
    instances)."""
    def final(eps, phi):
        res = simulate_loop(bench, u0, "neural", bench.closed_loop_frames, neural=ErredObserver(bench, u0, eps, phi))
        return np.array([r["norm_ratio"] for r in res.summary()])

    modes = {"sin(pi x)": np.sin(np.pi * bench.x), "sin(2 pi x)": np.sin(2 * np.pi * bench.x)}
    exact = final(0.0, modes["sin(pi x)"])
    rows = {m: {f"{eps:+.0e}": float(np.median(final(eps, phi) / exact)) for eps in ERRORS} for m, phi in modes.items()}
    res = loop(bench, u0, "neural", info)
    late = res.t >= res.horizon_T
    err = res.estimates[:, late] - res.u[:, late]
    size = l2_norms(bench.x, res.u[:, late])
    first = modes["sin(pi x)"] / l2_norms(bench.x, modes["sin(pi x)"])  # the unit mode
    along = (err * first) @ trapezoid_weights(bench.x)  # the error's sin(pi x) component
    return {"final_over_exact": rows,
            "neural_late_error": float(np.median(np.median(l2_norms(bench.x, err) / size, axis=1))),
            "neural_late_error_first_mode": float(np.median(np.median(along / size, axis=1)))}


def largest_delay(bench, u0, feedback, info) -> int | None:
    best = None
    for d in DELAYS:
        if summary(loop(bench, u0, feedback, info, delay=d))["stable"] < len(u0):
            break
        best = d
    return best


def inprocess_fault_loop(bench, info, u0, shadow: bool, length: int | None = None, backend: str = "onnx",
                         gate: float | None = None) -> dict:
    """The daemon's own path (intake, observers, assurance, control sink) closing the loop on
    in-process plants, a 10x sensor gain from FAULT_FRAME for `length` frames (None: to the
    end); U applied the frame it comes.  `backend` "classical": the PDE observer alone (what the
    shadow falls back to)."""
    frames = bench.closed_loop_frames
    cfg = DaemonConfig(daemon_id="study", backend=backend, shadow=shadow, stale_after=600.0, max_plants=len(u0),
                       assurance=AssuranceConfig(THRESHOLD if shadow else None, gate=gate))
    d = InProcessDaemon(info, cfg)
    d.daemon.sinks.append(ControlSink(d.daemon.transport, d.daemon.keys, info))
    plant = ActuatedPlant(bench, u0)
    held = np.zeros((len(u0), 1))
    norms = [plant.norm(held)]
    names = [f"p{i}" for i in range(len(u0))]
    for k in range(1, frames + 1):
        plant.step(held)
        faulty = k >= FAULT_FRAME and (length is None or k < FAULT_FRAME + length)
        y = plant.measure(held) * (FAULT_GAIN if faulty else 1.0)
        for i, p in enumerate(names):
            d.put(d.daemon.keys.key(p, "y"), encode_frame(k, k * bench.h, [y[i], held[i, 0]]))
        d.drain()
        for i, p in enumerate(names):
            us = d.frames(p, "u")
            if us:
                held[i, 0] = us[-1].values[0]
        d.clear()  # what this frame put is read: a growing recorder would make every frame cost all before it
        norms.append(plant.norm(held))
        if np.all(norms[-1] > 1e12 * norms[0]):
            break
    ratio = norms[-1] / norms[0]
    plants = d.status()["plants"].values()
    fallback = sum(s["monitor"]["fallback_frames"] for s in plants) if shadow else 0
    return {"norm_ratio_median": float(np.median(ratio)), "norm_ratio_max": float(np.max(ratio)),
            "stable": int(np.sum(ratio < 1)), "n": len(u0), "fallback_frames": int(fallback),
            "frames": len(norms) - 1, **({"gated": sum(s["monitor"]["gated"] for s in plants)} if gate else {})}


def zenoh_loop(bench_name: str, info, seed: int, backend: str = "onnx", rate: float | None = None,
               daemon_args: tuple = (), plant_args: tuple = ()) -> dict:
    """Daemon and plant node as processes on loopback, at the benchmark's native rate (or
    `rate` frames per second); `benchmarks/ramp_metering.py` runs arz's through it too."""
    d = daemon(str(info.path), "--control", "--backend", backend, "--stale-after", "60", *daemon_args,
               daemon_id="loop")
    endpoint = d.endpoint
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "traj.json"
            r = subprocess.run([*CLI, "plant", "--benchmark", bench_name, "--plant", "p", "--seed", str(seed),
                                *(["--rate", str(rate)] if rate else []), "-e", endpoint, "--out", str(out),
                                *plant_args],
                               capture_output=True, text=True, timeout=900)
            if r.returncode:
                raise SystemExit(f"plant node failed: {r.stderr[-400:]}")
            traj = json.loads(out.read_text())
    finally:
        d.stop()
    return {k: traj.get(k) for k in ("frames", "rate_hz", "seconds", "norm_ratio", "u_applied", "u_refused",
                                     "latency_s", "diverged", "frames_held_safe", "hold_episodes", "kept_up")}, \
        traj["norms"]


def figure(path: Path, curves: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(curves), figsize=(5 * len(curves), 6), squeeze=False)
    for col, (name, (t, norms, inputs)) in enumerate(curves.items()):
        for fb, n in norms.items():
            axes[0, col].semilogy(t[:len(n)], n, label=fb)
        axes[0, col].set_title(f"{name}: state norm (instance 0)")
        axes[0, col].legend(fontsize=8)
        for fb, u in inputs.items():
            axes[1, col].plot(t[:len(u)], u, label=fb)
        axes[1, col].set_title(f"{name}: U(t)")
        axes[1, col].set_xlabel("t (s)")
        axes[1, col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def study(name: str, n: int, parts: tuple) -> tuple[dict, tuple | None]:
    bench = make_benchmark(name, "design")
    info = read_model(model_name(name))
    u0 = bench.sample_initial_state(np.random.default_rng(SEED), n, "paper")
    out = {"model": info.path.name, "test_rel_l2": info.test_rel_l2}
    curves = None
    if "feedback" in parts:
        out["feedback"], curves_n, curves_u, final = {}, {}, {}, {}
        for fb in ("state", "pde", "neural", "open"):
            res = loop(bench, u0, fb, info)
            out["feedback"][fb] = summary(res)
            final[fb] = np.array([r["norm_ratio"] for r in res.summary()])
            curves_n[fb], curves_u[fb] = res.norms[0][np.isfinite(res.norms[0])], res.inputs[0][np.isfinite(res.inputs[0])]
            print(name, fb, out["feedback"][fb], flush=True)
        pde_final, nn_final = final["pde"], final["neural"]
        out["neural_over_pde_final_norm"] = {"median": float(np.median(nn_final / pde_final)),
                                             "max": float(np.max(nn_final / pde_final))}
        curves = (np.arange(len(curves_n["state"])) * bench.h, curves_n, curves_u)
    if "delay" in parts:
        out["delay"] = {fb: largest_delay(bench, u0, fb, info) for fb in ("state", "pde", "neural")}
        print(name, "delay", out["delay"], flush=True)
    if "disturbance" in parts:
        out["disturbance"] = {f"{fb} {dist}": summary(loop(bench, u0, fb, info, disturbance=dist))
                              for fb in ("state", "pde", "neural") for dist in ("source", "mismatch")}
    if "fault" in parts:
        out["fault"] = {kind: {"bare neural": inprocess_fault_loop(bench, info, u0, False, length),
                               "neural + shadow": inprocess_fault_loop(bench, info, u0, True, length),
                               f"neural + shadow + innovation gate {GATE:g}":
                                   inprocess_fault_loop(bench, info, u0, True, length, gate=GATE)}
                        for kind, length in FAULTS.items()}
        print(name, "fault", out["fault"], flush=True)
    if "fault_pde" in parts:  # the certified fallback alone under the same faults
        out["fault_pde"] = {kind: inprocess_fault_loop(bench, info, u0, False, length, backend="classical")
                            for kind, length in FAULTS.items()}
        print(name, "fault_pde", out["fault_pde"], flush=True)
    if "zenoh" in parts:
        out["zenoh"] = {}
        for label, backend in (("neural", "onnx"), ("pde", "classical")):
            out["zenoh"][label], zn = zenoh_loop(name, info, SEED, backend)
            if curves is not None and label == "neural":
                curves[1]["neural over zenoh"] = np.asarray(zn)
            print(name, "zenoh", label, out["zenoh"][label], flush=True)
    if "sensitivity" in parts:
        out["sensitivity"] = sensitivity(bench, u0, info)
        print(name, "sensitivity", out["sensitivity"], flush=True)
    return out, curves


def table(res: dict) -> str:
    lines = [f"Closed-loop study (`benchmarks/closed_loop.py`): {res['n']} fresh instances per benchmark (seed {SEED}, "
             "the paper's initial states), horizon = the benchmark's closed-loop horizon (rd-exp 3 s, rd-pt 4.8 s).", ""]
    for name, r in res["benches"].items():
        lines += [f"### {name} ({r['model']}, test rel. L2 {r['test_rel_l2']:.2e} on closed-loop data)", "",
                  "| feedback | stable | final norm ratio (median / max) | decay rate (median, 1/s) | effort (median) | "
                  "largest delay tolerated (frames) |", "|---|---|---|---|---|---|"]
        for fb, s in r.get("feedback", {}).items():  # a part not run (yet) has no rows
            d = r.get("delay", {}).get(fb, "-")
            lines.append(f"| {fb} | {s['stable']}/{s['n']} | {s['norm_ratio_median']:.3g} / {s['norm_ratio_max']:.3g} | "
                         f"{s['decay_rate_median']:.3g} | {s['effort_median']:.3g} | {'-' if d is None else d} |")
        q = r.get("neural_over_pde_final_norm", {"median": float("nan"), "max": float("nan")})
        lines += ["", f"Neural over PDE-observer final norm: median {q['median']:.3g}, max {q['max']:.3g}.", "",
                  "| disturbance | stable | final norm ratio (median / max) |", "|---|---|---|"]
        for k, s in r.get("disturbance", {}).items():
            lines.append(f"| {k} | {s['stable']}/{s['n']} | {s['norm_ratio_median']:.3g} / {s['norm_ratio_max']:.3g} |")
        lines += ["", f"10x sensor fault from frame {FAULT_FRAME} (daemon path in process, fallback threshold "
                  f"{THRESHOLD:g}):", "", "| fault | loop | stable | final norm ratio (median / max) | fallback frames | gated frames |",
                  "|---|---|---|---|---|---|"]
        for kind, loops in r.get("fault", {}).items():
            for k, s in loops.items():
                lines.append(f"| {kind} | {k} | {s['stable']}/{s['n']} | {s['norm_ratio_median']:.3g} / "
                             f"{s['norm_ratio_max']:.3g} | {s['fallback_frames']} |"
                             + (f" {s['gated']} |" if "gated" in s else " - |"))
            s = r.get("fault_pde", {}).get(kind)
            if s is not None:
                lines.append(f"| {kind} | PDE observer alone | {s['stable']}/{s['n']} | {s['norm_ratio_median']:.3g} / "
                             f"{s['norm_ratio_max']:.3g} | - | - |")
        if "zenoh" in r:
            lines += ["", "Over Zenoh (daemon `run --control` + `edge-observer plant`, loopback, the instance of seed "
                      f"{SEED}):", "", "| observer | rate | frames | norm ratio | inputs applied | loop latency p50 / p99 "
                      "(ms) |", "|---|---|---|---|---|---|"]
            for label, z in r["zenoh"].items():
                lat = z["latency_s"] or {}
                lines.append(f"| {label} | {z['rate_hz']:.0f} Hz | {z['frames']} in {z['seconds']:.1f} s | "
                             f"{z['norm_ratio']:.3g} | {z['u_applied']} | {lat.get('p50', float('nan')) * 1e3:.2f} / "
                             f"{lat.get('p99', float('nan')) * 1e3:.2f} |")
        if "sensitivity" in r:
            sv = r["sensitivity"]
            lines += ["", "What the final-norm goal asks of an observer: an exact observer whose estimate is off by "
                      "eps ||u|| phi, final norm over the exact observer's (median):", "",
                      "| phi | " + " | ".join(f"eps {e:+.0e}" for e in ERRORS) + " |", "|---|" + "---|" * len(ERRORS)]
            for m, row in sv["final_over_exact"].items():
                lines.append(f"| {m} | " + " | ".join(f"{row[f'{e:+.0e}']:.3g}" for e in ERRORS) + " |")
            lines += ["", f"The neural loop's estimate after the first T: relative error {sv['neural_late_error']:.2e} "
                      f"(its sin(pi x) part {sv['neural_late_error_first_mode']:+.2e})."]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--benches", default="rd-exp,rd-pt")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated, of {', '.join(PARTS)}")
    ap.add_argument("--out", default="results/closed-loop")
    ap.add_argument("--model-dir", default=None, help="the <bench>-recurrent-control.onnx models (default: shipped)")
    args = ap.parse_args()
    parts = tuple(args.parts.split(","))
    if not set(parts) <= set(PARTS):
        raise SystemExit(f"--parts: unknown {sorted(set(parts) - set(PARTS))} (choose from {', '.join(PARTS)})")
    MODELS["dir"] = args.model_dir
    path = Path(args.out + ".json")
    every = set(parts) == set(PARTS)
    res = json.loads(path.read_text()) if path.exists() else {"n": args.n, "benches": {}}
    if res["n"] != args.n:
        if not every:
            raise SystemExit(f"--n {args.n}: {path} holds a study of {res['n']} instances; rerun every part")
        res = {"n": args.n, "benches": {}}
    curves = {}
    for name in args.benches.split(","):  # other benchmarks keep their rows
        out, curves[name] = study(name, args.n, parts)
        res["benches"][name] = out if every else {**res["benches"].get(name, {}), **out}
    path.write_text(json.dumps(res, indent=1))
    Path(args.out + ".md").write_text(table(res))
    if "feedback" in parts and set(curves) == set(res["benches"]):  # a figure of every benchmark
        figure(Path(args.out + ".png"), curves)
    print(table(res))


if __name__ == "__main__":
    sys.exit(main())
