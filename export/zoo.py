"""Build the shipped model zoo: export the cpu-profile feed-forward and recurrent run of each
benchmark to edge_runtime/models/<benchmark>-<kind>.onnx and write its README.

    python -m export.zoo [--runs runs] [--data data] [--benchmarks rd-exp,...] [--kinds recurrent,...]

Models not exported in this call keep their files; the README is rendered from the metadata
of every shipped file, so their rows stay as they were.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edge_runtime.core.model import MODELS_DIR, read_model
from export.onnx_export import PARITY_TOLERANCE, export
from train.run import RunDir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--data", default="data")
    ap.add_argument("--benchmarks", default="rd-exp,rd-pt,arz")
    ap.add_argument("--kinds", default="feedforward,recurrent")
    ap.add_argument("--fast", action="append", default=[], metavar="BENCH=RUN_DIR",
                    help="export RUN_DIR (a smaller recurrent run of the Pareto study) as <BENCH>-recurrent-fast.onnx")
    ap.add_argument("--control", action="append", default=[], metavar="BENCH=RUN_DIR",
                    help="export RUN_DIR (a closed-loop recurrent run) as <BENCH>-recurrent-control.onnx, verified on "
                    "DATA/<BENCH>-control-test.npz")
    ap.add_argument("--sensor", action="append", default=[], metavar="BENCH=RUN_DIR",
                    help="export RUN_DIR (a noise-trained recurrent run: observer-train fit --label truth on "
                    "observer-sim generate --sensor data) as <BENCH>-recurrent-sensor.onnx, verified on the run's test file")
    ap.add_argument("--control-sensor", action="append", default=[], metavar="BENCH=RUN_DIR",
                    help="export RUN_DIR (a noise-trained closed-loop run: --label truth on observer-sim generate "
                    "--control --sensor data) as <BENCH>-recurrent-control-sensor.onnx, verified on the run's test file")
    args = ap.parse_args(argv)
    jobs = [(bench, RunDir(Path(args.runs) / f"{bench}-{kind}"), f"{bench}-{kind}", f"{bench}-test.npz")
            for bench in args.benchmarks.split(",") for kind in args.kinds.split(",") if kind]  # "": none
    for spec in args.fast:
        bench, _, run_dir = spec.partition("=")
        jobs.append((bench, RunDir(run_dir), f"{bench}-recurrent-fast", f"{bench}-test.npz"))
    for spec in args.control:
        bench, _, run_dir = spec.partition("=")
        jobs.append((bench, RunDir(run_dir), f"{bench}-recurrent-control", f"{bench}-control-test.npz"))
    for flag, suffix in ((args.sensor, "sensor"), (args.control_sensor, "control-sensor")):
        for spec in flag:
            bench, _, run_dir = spec.partition("=")
            jobs.append((bench, RunDir(run_dir), f"{bench}-recurrent-{suffix}", None))
    for bench, run, name, test_file in jobs:
        if not run.has("eval"):
            print(f"skip {run}: not evaluated", file=sys.stderr)
            continue
        verify = Path(args.data) / test_file if test_file else Path(run.read("config")["test"])
        path, parity = export(run.path, MODELS_DIR / f"{name}.onnx", verify=verify if verify.exists() else None)
        worst = max(r["rel_l2"] for r in parity)
        if worst > PARITY_TOLERANCE:
            raise SystemExit(f"{path}: parity {worst:.2e} exceeds {PARITY_TOLERANCE}")
        run.write("parity", parity)
        print(f"exported {path} ({path.stat().st_size / 1e6:.1f} MB, parity {worst:.1e})")
    (MODELS_DIR / "README.md").write_text(render(MODELS_DIR))
    return 0


def render(models_dir: Path) -> str:
    """The zoo's README, from the shipped files' own metadata (its only source)."""
    lines = ["# Shipped models", "",
             "The cpu-profile observers, exported by `python -m export.zoo` (which runs `export-onnx RUN_DIR --out",
             "edge_runtime/models/<benchmark>-<kind>.onnx --verify data/<benchmark>-test.npz` for each run).",
             "Training data: `observer-sim generate BENCH --n 1000 --seed 1`, test data `--n 100 --seed 2`;",
             "training: `observer-train fit BENCH --model KIND --profile cpu` (the epochs and time budget of each",
             "run are in its metadata and in results/); test error: relative L2 against the PDE observer on the",
             "100 test instances (recurrent: rollout over the whole horizon).  This table is rendered from the",
             "files' metadata (`params`, `epochs`, `test_rel_l2`, `parity_rel_l2`, ...).",
             "`<benchmark>-recurrent-fast.onnx`: the smaller recurrent model of the Pareto study chosen by the",
             "rule in docs/speed.md (`python -m export.zoo --fast BENCH=RUN_DIR`).",
             "`<benchmark>-recurrent-control.onnx`: the closed-loop observers (input `u`, the controller's gain in",
             "the metadata; docs/closed-loop.md), trained with `--homogeneous` on `observer-sim generate --control`",
             "data and tested on 100 closed-loop instances (`python -m export.zoo --control BENCH=RUN_DIR`);",
             "rd-exp's is a 12-epoch DAgger fine-tune (`--control neural` data of its first fit's own loop) of",
             "an 18-epoch fit; rd-pt's is a 7-epoch fine-tune (lr 5e-5) of a 12-epoch fine-tune (lr 3e-4) with",
             "corrective labels (`--control neural --teacher freeze=0.5`, whole-window rollouts) of its third DAgger",
             "round, which goes back to a 45-epoch fit trained 2 x 20 epochs more.  The recurrent files were re-exported (same weights, recovered by `export.recover`)",
             "when the graph's per-node arithmetic moved to Gemm rows (commit column: the export's).",
             "`rd-var-recurrent.onnx`: the observer conditioned on each plant's lam(x) (input `coeffs`;",
             "docs/parameter-varying.md), `--homogeneous --width 12 --modes 8 --layers 3 --head 32`, trained on",
             "`observer-sim generate rd-var --n 1500 --seed 51`, tested on `--n 200 --seed 52`.",
             "`arz-var-recurrent.onnx`: the traffic observer conditioned on each road's rho*, v* and tau (input",
             "`coeffs` [B, nx, 3]), `--width 16 --modes 16 --layers 3 --head 64` (arz-recurrent-fast's sizes), 30",
             "epochs on `observer-sim generate arz-var --n 1000 --seed 1`, then 12 more (lr 3e-4) on those and 800",
             "ramp-metered roads in closed loop (`--control pde --seed 61, 62`): open and metered roads alike.",
             "`<benchmark>-recurrent-sensor.onnx`: noise-trained observers (issue 39; docs/sensors.md): the recurrent",
             "cpu model fitted to the TRUE state (`--label truth --rollout 10`) on `observer-sim generate BENCH --sensor",
             "snr_db=30` data (seeds 1, 2); their test error is against the truth, on noisy test data (the sensor",
             "column; metadata key `sensor`).  `python -m export.zoo --control-sensor BENCH=RUN_DIR` exports a",
             "noise-trained closed-loop model as `<benchmark>-recurrent-control-sensor.onnx`; none is shipped yet (the",
             "first fits did not stabilise their loops: docs/sensors.md).", "",
             "| file | params | epochs | test rel. L2 | sensor | parity (rel. L2) | size | train data sha256 | commit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for path in sorted(models_dir.glob("*.onnx")):
        m = read_model(str(path)).meta
        params = f"{int(m['params']):,}" if m.get("params", "").isdigit() else "?"
        parity = f"{float(m['parity_rel_l2']):.1e}" if m.get("parity_rel_l2") else "?"
        sensor = json.loads(m["sensor"]) if m.get("sensor") else None
        against = "clean" if sensor is None else f"{sensor['spec']} (vs {sensor.get('label', 'pde')})"
        lines.append(f"| {path.name} | {params} | {m.get('epochs') or '?'} | {float(m['test_rel_l2']):.3e} | {against} | "
                     f"{parity} | "
                     f"{path.stat().st_size / 1e6:.1f} MB | {m.get('train_data_sha256', '')[:12]} | "
                     f"{m.get('source_commit', '')[:10]} |")
    gains = sorted((models_dir / "gains").glob("*.onnx"))
    if gains:
        from edge_runtime.core.gains import read_gains

        lines += ["", "Gains models (`gains/`, the gains contract: lam(x) -> p1, p10; `observer-train gains`, then",
                  "`export-onnx RUN_DIR --out edge_runtime/models/gains/rd-var-gains.onnx`; test error: p1's relative",
                  "L2 on the run's held-out lam):", "",
                  "| file | params | p1 test rel. L2 (mean / max) | parity (rel. L2) | size |", "|---|---|---|---|---|"]
        for path in gains:
            m = read_gains(str(path)).meta
            err = json.loads(m["test_p1_rel_l2"])
            lines.append(f"| gains/{path.name} | {int(m['params']):,} | {err['p1_mean']:.2e} / {err['p1_max']:.2e} | "
                         f"{float(m['parity_rel_l2']):.1e} | {path.stat().st_size / 1e6:.1f} MB |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
