"""`observer-train`: fit the neural observers and evaluate them."""
from __future__ import annotations

import argparse
import sys

from sim import BENCHMARKS, __version__
from sim.dataset import DatasetError
from train.config import KINDS, PROFILES

PROG = "observer-train"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__)
    ap.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="train one observer")
    f.add_argument("benchmark", choices=list(BENCHMARKS))
    f.add_argument("--model", choices=KINDS, required=True, help="the observer kind to train")
    f.add_argument("--profile", choices=PROFILES, default="cpu", help="model size and schedule (train/config.py; default cpu)")
    f.add_argument("--train", required=True, help="training dataset (.npz)")
    f.add_argument("--test", required=True, help="test dataset (.npz)")
    f.add_argument("--out", required=True, help="run directory")
    f.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    f.add_argument("--resume-from", default=None, metavar="RUN_DIR",
                   help="fine-tune: start from a finished run's model (its sizes, weights and normaliser) and "
                   "train it on --train (a shipped model's run: python -m export.recover MODEL.onnx --out RUN_DIR)")
    f.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    f.add_argument("--epochs", type=int, default=None, help="override the profile's epochs")
    f.add_argument("--max-minutes", type=float, default=None, help="override the profile's training-time budget")
    f.add_argument("--lr", type=float, default=None, help="override the profile's learning rate (a fine-tune wants less)")
    f.add_argument("--rollout", type=int, default=None,
                   help="recurrent: the rollout curriculum's first length (a fine-tune: where its source's ended)")
    f.add_argument("--window", type=int, default=None, help="feed-forward: frames per window (default: the horizon)")
    for name, what in (("width", "channels of the Fourier layers"), ("modes", "Fourier modes kept (per axis)"),
                       ("layers", "Fourier layers"), ("head", "width of the projection head")):
        f.add_argument(f"--{name}", type=int, default=None, help=f"override the profile's {what}")
    f.add_argument("--label", choices=("pde", "truth"), default=None,
                   help="what the model learns: pde (the PDE observer's estimates, default) or truth (the true state: "
                   "for noisy-sensor data, observer-sim generate --sensor)")
    f.add_argument("--homogeneous", action="store_true",
                   help="recurrent: a scale-equivariant model (G(a u, a y) = a G(u, y)), for streams over decades of "
                   "amplitude (closed loops)")
    f.add_argument("--coarse-epochs", type=int, default=None,
                   help="feed-forward: train the first N epochs on every other node and frame (resolution curriculum)")
    f.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # tests: simulate a kill
    g = sub.add_parser("gains", help="train rd-var's neural gains: lam(x) -> the observer's gains (p1, p10)")
    g.add_argument("--out", required=True, help="run directory")
    g.add_argument("--n-train", type=int, default=4000, help="lam drawn from the rd-var family (kernel solves)")
    g.add_argument("--n-test", type=int, default=400, help="test kernels (default 400)")
    g.add_argument("--seed", type=int, default=0, help="training lam; the test lam use seed + 1")
    g.add_argument("--epochs", type=int, default=250, help="epochs (default 250)")
    g.add_argument("--batch", type=int, default=32, help="batch size (default 32)")
    g.add_argument("--lr", type=float, default=2e-3, help="learning rate (default 2e-3)")
    g.add_argument("--max-minutes", type=float, default=None, help="stop after this many minutes of training")
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    g.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    for name in ("modes", "width", "layers", "head", "padding"):
        g.add_argument(f"--{name}", type=int, default=None, help=f"the operator's FNO1d {name} (default: train.gains.DEFAULTS)")
    e = sub.add_parser("evaluate", help="evaluate a run on a test set; writes RUN_DIR/eval.json")
    e.add_argument("run_dir")
    e.add_argument("--test", required=True, help="test dataset (.npz)")
    e.add_argument("--figure", default=None, help="PNG path (default RUN_DIR/figure.png)")
    r = sub.add_parser("report", help="results/<benchmark>.json and results/README.md from evaluated runs")
    r.add_argument("runs", nargs="+", help="evaluated run directories")
    r.add_argument("--results", default="results", help="folder of the tables and figures (default results)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from train.run import RunError

    try:
        if args.command == "fit":
            from dataclasses import replace

            from train.config import profile
            from train.fit import fit

            prof = profile(args.profile, args.model, args.benchmark)
            changes = {k: v for k, v in (("epochs", args.epochs), ("max_minutes", args.max_minutes),
                                         ("coarse_epochs", args.coarse_epochs), ("lr", args.lr),
                                         ("rollout", args.rollout), ("label", args.label)) if v is not None}
            if (args.lr is not None and not args.lr > 0) or (args.rollout is not None and args.rollout < 1):
                raise ValueError("--lr must be > 0 and --rollout >= 1")
            if args.coarse_epochs is not None and (args.coarse_epochs < 0 or args.model != "feedforward"):
                raise ValueError("--coarse-epochs must be >= 0 and applies to feed-forward models only")
            prof = replace(prof, train=replace(prof.train, **changes))
            if args.resume_from is not None and args.resume:
                raise ValueError("--resume continues this run; --resume-from starts a new one from another: not both")
            sizes = {k: getattr(args, k) for k in ("window", "width", "modes", "layers", "head")
                     if getattr(args, k) is not None}
            bad = [k for k, v in sizes.items() if v < 1]
            if bad:
                raise ValueError(f"--{bad[0]} must be a positive integer, got {sizes[bad[0]]}")
            if args.homogeneous:
                if args.model != "recurrent":
                    raise ValueError("--homogeneous applies to recurrent models only")
                sizes["homogeneous"] = True
            prof = replace(prof, model=replace(prof.model, **sizes))
            summary = fit(args.benchmark, args.model, args.profile, args.train, args.test, args.out,
                          resume=args.resume, stop_after=args.stop_after, threads=args.threads, prof=prof,
                          init_from=args.resume_from)
            print(f"{args.out}: {summary['status']} after {summary['epochs']} epochs")
        elif args.command == "gains":
            from train.gains import fit_gains

            if min(args.n_train, args.n_test, args.epochs, args.batch) < 1 or not args.lr > 0:
                raise ValueError("--n-train, --n-test, --epochs and --batch must be >= 1 and --lr > 0")
            sizes = {k: getattr(args, k) for k in ("modes", "width", "layers", "head", "padding") if getattr(args, k) is not None}
            if any(v < (0 if k == "padding" else 1) for k, v in sizes.items()):
                raise ValueError("--modes, --width, --layers and --head must be >= 1 and --padding >= 0")
            s = fit_gains(args.out, args.n_train, args.n_test, args.seed, args.epochs, args.batch, args.lr,
                          args.max_minutes, args.resume, args.threads, **sizes)
            print(f"{args.out}: {s['status']} after {s['epochs']} epochs; p1 relative L2 on {args.n_test} fresh lam: "
                  f"mean {s['p1_mean']:.2e}, 95th percentile {s['p1_p95']:.2e}, max {s['p1_max']:.2e}")
        elif args.command == "evaluate":
            from train.evaluate import evaluate, format_table

            print(format_table(evaluate(args.run_dir, args.test, figure=args.figure)))
        else:
            from train.report import report

            print(report(args.runs, args.results))
    except (DatasetError, RunError, ValueError, OSError) as e:
        print(f"{PROG}: error: {e}".splitlines()[0], file=sys.stderr)
        return 2
    return 0


def main_entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    main_entry()
