"""`export-onnx RUN_DIR --out FILE.onnx [--verify DATASET.npz] [--opset N]`: export an evaluated
run to the ONNX contract and check torch-vs-onnxruntime parity (exit 1 when it fails).  A
neural-gains run (`observer-train gains`) exports to the gains contract, checked on its own
held-out lam."""
from __future__ import annotations

import argparse
import sys

from sim import __version__

PROG = "export-onnx"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__)
    ap.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    ap.add_argument("run_dir", help="an evaluated run folder (observer-train fit --out, then evaluate)")
    ap.add_argument("--out", required=True, help="the .onnx file to write")
    ap.add_argument("--verify", default=None, help="dataset whose instances drive the parity check")
    ap.add_argument("--opset", type=int, default=None, help="ONNX opset, 18 and up (default 20)")
    args = ap.parse_args(argv)
    from edge_runtime.core.model import ModelError
    from export.onnx_export import DEFAULT_OPSET, PARITY_TOLERANCE, export, format_rows
    from sim.dataset import DatasetError
    from train.run import RunError

    try:
        from pathlib import Path

        if not Path(args.run_dir).is_dir():
            raise ValueError(f"{args.run_dir}: no such run folder (observer-train fit --out writes one)")
        from train.gains import is_gains_run

        if is_gains_run(args.run_dir):
            from export.gains import export_gains

            path, rows = export_gains(args.run_dir, args.out, args.opset or DEFAULT_OPSET)
        else:
            path, rows = export(args.run_dir, args.out, args.verify, args.opset or DEFAULT_OPSET)
    except (RunError, DatasetError, ModelError, ValueError, OSError) as e:
        print(f"{PROG}: error: {e}".splitlines()[0], file=sys.stderr)
        return 2
    print(format_rows(rows))
    worst = max(r["rel_l2"] for r in rows)
    if worst > PARITY_TOLERANCE:
        print(f"{PROG}: parity check failed: rel. L2 {worst:.2e} > {PARITY_TOLERANCE:g} ({path} written for inspection)",
              file=sys.stderr)
        return 1
    print(f"wrote {path}: parity rel. L2 {worst:.2e} <= {PARITY_TOLERANCE:g}")
    return 0


def main_entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    main_entry()
