"""Build the shipped model zoo: export the cpu-profile feed-forward and recurrent run of each
benchmark to edge_runtime/models/<benchmark>-<kind>.onnx and write its README.

    python -m export.zoo [--runs runs] [--data data] [--benchmarks rd-exp,...] [--kinds recurrent,...]

Models not exported in this call keep their files and their README rows.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edge_runtime.model import MODELS_DIR, read_model
from export.onnx_export import PARITY_TOLERANCE, export


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--data", default="data")
    ap.add_argument("--benchmarks", default="rd-exp,rd-pt,arz")
    ap.add_argument("--kinds", default="feedforward,recurrent")
    args = ap.parse_args(argv)
    exported = set()
    for bench in args.benchmarks.split(","):
        for kind in args.kinds.split(","):
            run = Path(args.runs) / f"{bench}-{kind}"
            if not (run / "eval.json").exists():
                print(f"skip {run}: not evaluated", file=sys.stderr)
                continue
            verify = Path(args.data) / f"{bench}-test.npz"
            path, parity = export(run, MODELS_DIR / f"{bench}-{kind}.onnx", verify=verify if verify.exists() else None)
            worst = max(r["rel_l2"] for r in parity)
            if worst > PARITY_TOLERANCE:
                raise SystemExit(f"{path}: parity {worst:.2e} exceeds {PARITY_TOLERANCE}")
            (run / "parity.json").write_text(json.dumps(parity, indent=1))
            exported.add(path)
            print(f"exported {path} ({path.stat().st_size / 1e6:.1f} MB, parity {worst:.1e})")
    readme = MODELS_DIR / "README.md"
    earlier = {line.split("|")[1].strip(): line for line in readme.read_text().splitlines()
               if line.startswith("| ") and ".onnx" in line} if readme.exists() else {}
    lines = ["# Shipped models", "",
             "The cpu-profile observers, exported by `python -m export.zoo` (which runs `export-onnx RUN_DIR --out",
             "edge_runtime/models/<benchmark>-<kind>.onnx --verify data/<benchmark>-test.npz` for each run).",
             "Training data: `observer-sim generate BENCH --n 1000 --seed 1`, test data `--n 100 --seed 2`;",
             "training: `observer-train fit BENCH --model KIND --profile cpu` (the epochs and time budget of each",
             "run are in its metadata and in results/); test error: relative L2 against the PDE observer on the",
             "100 test instances (recurrent: rollout over the whole horizon).", "",
             "| file | params | epochs | test rel. L2 | parity (rel. L2) | size | train data sha256 | commit |",
             "|---|---|---|---|---|---|---|---|"]
    for path in sorted(MODELS_DIR.glob("*.onnx")):  # every shipped model, exported now or before
        if path not in exported and path.name in earlier:
            lines.append(earlier[path.name])  # not exported now: keep the row written at its export
            continue
        run = Path(args.runs) / path.stem
        info = read_model(str(path))
        cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").exists() else {"params": 0}
        parity = json.loads((run / "parity.json").read_text()) if (run / "parity.json").exists() else [{"rel_l2": float("nan")}]
        ev = json.loads((run / "eval.json").read_text()) if (run / "eval.json").exists() else {}
        lines.append(f"| {path.name} | {cfg['params']:,} | {ev.get('epochs')} | {info.test_rel_l2:.3e} | "
                     f"{max(r['rel_l2'] for r in parity):.1e} | {path.stat().st_size / 1e6:.1f} MB | "
                     f"{info.meta['train_data_sha256'][:12]} | {info.meta['source_commit'][:10]} |")
    (MODELS_DIR / "README.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
