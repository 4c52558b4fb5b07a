"""`edge-observer`: the runtime's command line (numpy + onnxruntime; never torch)."""
from __future__ import annotations

import argparse
import json
import sys

from edge_runtime.model import ModelError, read_model, shipped_models

PROG = "edge-observer"


def info_text(m) -> str:
    lines = [f"model        {m.path}", f"benchmark    {m.benchmark} (variant {m.meta['variant']})",
             f"kind         {m.kind}" + (f", window {m.window} frames" if m.window else ""),
             f"grid         {m.nx} nodes on [{m.x[0]:g}, {m.x[-1]:g}], h = {m.h:g}",
             f"states       {', '.join(m.state_names)}   measurements {', '.join(m.measurement_names)}",
             f"time input   {'yes' if m.time_varying else 'no'}",
             f"test rel. L2 {m.test_rel_l2:.3e} (profile {m.meta.get('profile', '?')})",
             "inputs       " + ", ".join(f"{k} {v}" for k, v in m.inputs.items()),
             "outputs      " + ", ".join(f"{k} {v}" for k, v in m.outputs.items()),
             f"versions     {m.meta['versions']}",
             f"train data   sha256 {m.meta.get('train_data_sha256', '')[:16]}..., seed {m.meta.get('train_data_seed')}"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    i = sub.add_parser("info", help="a model's metadata and I/O")
    i.add_argument("model", help="shipped name (<benchmark>-<kind>) or path to an .onnx file")
    i.add_argument("--json", action="store_true", help="the raw metadata as JSON")
    sub.add_parser("models", help="list the shipped models with their test errors")
    for name in ("run", "replay", "demo"):
        sub.add_parser(name, help="not yet available", add_help=False)
    args, _ = ap.parse_known_args(argv)
    try:
        if args.command == "info":
            m = read_model(args.model)
            print(json.dumps(m.meta, indent=1) if args.json else info_text(m))
        elif args.command == "models":
            rows = [read_model(str(p)) for p in shipped_models()]
            if not rows:
                print("no models shipped in this build")
            for m in rows:
                print(f"{m.path.stem:<24} {m.kind:<12} test rel. L2 {m.test_rel_l2:.3e}   {m.path.stat().st_size / 1e6:.1f} MB")
        else:
            print(f"{PROG} {args.command}: not yet available in this version of edge-observer", file=sys.stderr)
            return 2
    except ModelError as e:
        print(f"{PROG}: error: {e}".splitlines()[0], file=sys.stderr)
        return 2
    return 0


def main_entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    main_entry()
