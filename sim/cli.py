"""`observer-sim`: generate benchmark datasets, inspect datasets and recordings, and label
recordings with the PDE observer."""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from sim import BENCHMARKS, CflError, __version__
from sim.dataset import DatasetError, file_hash, load, save
from sim.generate import IC_FAMILIES, generate
from sim.sensors import SensorSpec

PROG = "observer-sim"
LOOP_OBSERVERS = "edge_observer.loop_observers"  # who turns --model into a loop's neural observer


def _parse_overrides(name: str, items: list[str], flag: str = "--param") -> dict:
    """--param (or `flag`) KEY=VALUE pairs, typed by the benchmark's parameter dataclass."""
    fields = {f.name: f.type for f in dataclasses.fields(BENCHMARKS[name].params_class)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"{flag} wants KEY=VALUE, got {item!r}")
        if key not in fields:
            raise ValueError(f"{name} has no parameter {key!r} (known: {', '.join(fields)})")
        kind = {"int": int, "float": float}.get(str(fields[key]), str)
        try:
            out[key] = kind(value)
        except ValueError:
            raise ValueError(f"parameter {key} wants a {kind.__name__}, got {value!r}") from None
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__)
    ap.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="simulate plant + PDE observer and write a dataset")
    g.add_argument("benchmark", choices=list(BENCHMARKS))
    g.add_argument("--n", type=int, required=True, help="number of instances")
    g.add_argument("--seed", type=int, required=True, help="seed of the instances (the same seed, the same bytes)")
    g.add_argument("--out", required=True, help="output .npz file")
    g.add_argument("--ic", choices=IC_FAMILIES, default="paper", help="initial-state family (default: paper)")
    g.add_argument("--variant", default="design", help="observer variant: design (default) or paper")
    g.add_argument("--random-initial-estimate", action="store_true",
                   help="start the observer at a random state instead of the default")
    g.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="override a benchmark parameter (repeatable), e.g. series_terms=12")
    g.add_argument("--workers", type=int, default=None, help="processes (default: up to 2 for large runs)")
    g.add_argument("--control", choices=("pde", "neural", "open"), default=None,
                   help="closed-loop data with the input channel: under the PDE-observer state feedback plus a "
                   "probing input (pde), under a neural observer's feedback (neural, --model: the states its own "
                   "loop visits, labelled by the PDE observer), or the probing input alone (open); rd-exp and rd-pt; arz-var: "
                   "roads with the outlet ramp meter's law on the PDE observer's or a neural estimate (pde, neural)")
    g.add_argument("--model", default=None, help="--control neural: a closed-loop model's name or path, as run takes")
    g.add_argument("--teacher", action="append", default=[], metavar="KEY=VALUE",
                   help="--control neural: label each window from the neural estimate at its start with the PDE "
                   "observer of these parameters (repeatable; DAgger's corrective labels), e.g. rd-pt freeze=0.5")
    g.add_argument("--excitation", type=float, default=None,
                   help="--control: the probing input's size relative to the feedback's initial |U| "
                   "(default 0.3 for pde, 1 for open)")
    g.add_argument("--sensor", default=None, metavar="SPEC",
                   help="measure through a real sensor: snr_db=30[,bits=12][,range=LO:HI][,drop=0.01][,jitter=S]"
                   "[,seed=N] (sim/sensors.py): y as delivered, u the true state, u_hat the PDE observer on that y")
    i = sub.add_parser("info", help="print a dataset's or a recording's metadata and contents")
    i.add_argument("file")
    cl = sub.add_parser("closed-loop", help="observer-based boundary control of a benchmark, simulated")
    cl.add_argument("benchmark", choices=[*(n for n, b in BENCHMARKS.items() if b.input_names), "arz"],
                    help="arz: outlet ramp metering (sim/arz_ramp.py); its neural feedback takes an arz-var model")
    cl.add_argument("--feedback", required=True, choices=("state", "pde", "neural", "open"),
                    help="what the state feedback acts on: the true state, the PDE observer's estimate, a neural "
                    "observer's (--model), nothing")
    cl.add_argument("--model", default=None, help="--feedback neural: a closed-loop model's name or path, as run takes")
    cl.add_argument("--delay", type=int, default=0, help="frames between an estimate and its actuation (default 0)")
    cl.add_argument("--u-max", type=float, default=None, help="actuator saturation |U| <= U_MAX (default: none)")
    cl.add_argument("--disturbance", choices=("none", "source", "mismatch"), default="none",
                    help="unmodelled: an in-domain source, or lam +-20 %% in the plant (default none)")
    cl.add_argument("--horizon", type=float, default=None, help="seconds (default: the benchmark's closed-loop horizon)")
    cl.add_argument("--n", type=int, required=True, help="instances")
    cl.add_argument("--seed", type=int, required=True, help="seed of the initial states")
    cl.add_argument("--ic", choices=IC_FAMILIES, default="paper", help="initial-state family (default: paper)")
    cl.add_argument("--out", required=True, help="RESULT.json")
    mg = sub.add_parser("merge", help="one dataset of several files' instances (a fine-tune's field + synthetic mix)")
    mg.add_argument("files", nargs="+", metavar="FILE[:N]", help="a dataset, or its first N instances")
    mg.add_argument("--out", required=True, help="output .npz dataset")
    lb = sub.add_parser("label", help="a dataset from a recording: the PDE observer over its measurements")
    lb.add_argument("recording", help="an edge-observer record file (.mcap; its rotated parts are read too)")
    lb.add_argument("--out", required=True, help="output .npz dataset")
    lb.add_argument("--benchmark", default=None, help="default: the recorded model's benchmark")
    lb.add_argument("--variant", default=None, help="default: the recorded model's variant, else design")
    lb.add_argument("--frames", type=int, default=None, help="frames per instance after frame 0 (default: the "
                    "benchmark's horizon, or what the shortest segment holds)")
    lb.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="a benchmark parameter")
    return ap


def _loop_observer(benchmark: str, feedback: str | None, model: str | None, flag: str):
    """The neural observer of a loop (`flag` neural needs --model, and only it takes one), from
    the package registered under the entry-point group LOOP_OBSERVERS (edge_runtime's
    `loop_observers.load`: the runtime's own runner, so the loop runs the file as the daemon
    does).  sim imports nothing above it; the sim library takes any observer object."""
    if (feedback == "neural") != (model is not None):
        raise ValueError(f"--model goes with {flag} neural, and {flag} neural needs --model")
    if model is None:
        return None
    from importlib.metadata import entry_points

    loaders = list(entry_points(group=LOOP_OBSERVERS))
    if not loaders:
        raise ValueError(f"{flag} neural: no installed package runs models in loops (entry-point group "
                         f"{LOOP_OBSERVERS}; edge-observer's runtime registers one: pip install the project)")
    return loaders[0].load()(model, benchmark)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "generate":
            overrides = _parse_overrides(args.benchmark, args.param)
            sensor = None if args.sensor is None else SensorSpec.parse(args.sensor)
            if sensor is not None and args.control is not None and args.benchmark == "arz-var":
                raise ValueError("--sensor: not with arz-var --control (the metered roads' sensors are not modelled)")
            start = time.perf_counter()
            if args.control is not None and args.benchmark == "arz-var":  # metered roads (sim/arz_ramp.py)
                from sim.arz_ramp import metered_dataset

                if overrides or args.random_initial_estimate or args.excitation is not None or args.teacher:
                    raise ValueError("arz-var --control takes neither --param, --random-initial-estimate, --excitation "
                                     "nor --teacher")
                neural = _loop_observer(args.benchmark, args.control, args.model, "--control")
                ds = metered_dataset(args.n, args.seed, args.control, neural=neural, ic=args.ic)
            elif args.control is not None:
                from sim.generate import generate_closed_loop

                if overrides or args.random_initial_estimate:
                    raise ValueError("--control takes neither --param nor --random-initial-estimate")
                if args.excitation is not None and not args.excitation >= 0:
                    raise ValueError(f"--excitation must be >= 0, got {args.excitation:g}")
                neural = _loop_observer(args.benchmark, args.control, args.model, "--control")
                teacher = _parse_overrides(args.benchmark, args.teacher, "--teacher") if args.teacher else None
                ds = generate_closed_loop(args.benchmark, args.n, args.seed, args.control, ic=args.ic,
                                          variant=args.variant, excitation=args.excitation, neural=neural,
                                          teacher=teacher, sensor=sensor)
            elif args.excitation is not None or args.model is not None or args.teacher:
                raise ValueError("--excitation, --model and --teacher go with --control")
            else:
                ds = generate(args.benchmark, args.n, args.seed, ic=args.ic, variant=args.variant,
                              random_initial_estimate=args.random_initial_estimate, overrides=overrides,
                              workers=args.workers, sensor=sensor)
            _save(ds, args.out)
            print(f"wrote {args.out}: {ds.n} x {args.benchmark} instances, {len(ds.t)} frames, "
                  f"{time.perf_counter() - start:.2f} s")
        elif args.command == "label":
            _label(args)
        elif args.command == "merge":
            _merge(args)
        elif args.command == "closed-loop":
            _closed_loop(args)
        else:
            from sim import recording

            if recording.is_recording(args.file):
                print(recording.info_text(args.file))
            else:
                print(info_text(load(args.file)))
    except (DatasetError, CflError, ValueError, FloatingPointError, OSError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    return 0


def _save(ds, out) -> None:
    try:
        save(ds, out)
    except OSError as e:
        raise ValueError(f"cannot write {out}: {e.strerror or e}") from None


def _closed_loop(args) -> None:
    import json

    from sim import make_benchmark
    from sim.closed_loop import simulate_loop

    rng = np.random.default_rng(args.seed)
    if args.benchmark == "arz":  # ramp metering: arz's own roads with the metered outlet
        from sim.arz_ramp import RampMeteredArz, simulate_ramp_loop

        bench = RampMeteredArz(**BENCHMARKS["arz"].sample_instance_params(rng, max(args.n, 1)))
    else:
        bench = make_benchmark(args.benchmark, "design")
    horizon = bench.closed_loop_horizon if args.horizon is None else args.horizon
    frames = int(round(horizon / bench.h))
    if args.n < 1 or frames < 1:
        raise ValueError(f"--n must be >= 1 and --horizon at least one frame ({bench.h:g} s)")
    if args.delay < 0 or (args.u_max is not None and not args.u_max > 0):
        raise ValueError("--delay must be >= 0 and --u-max > 0")
    if args.benchmark == "arz":
        neural = _loop_observer("arz", args.feedback, args.model, "--feedback")
        u0 = bench.sample_initial_state(rng, args.n, args.ic)
        start = time.perf_counter()
        result = simulate_ramp_loop(bench, u0, args.feedback, frames, delay=args.delay, u_max=args.u_max,
                                    disturbance=args.disturbance, neural=neural)
    else:
        neural = _loop_observer(args.benchmark, args.feedback, args.model, "--feedback")
        u0 = bench.sample_initial_state(rng, args.n, args.ic)
        start = time.perf_counter()
        result = simulate_loop(bench, u0, args.feedback, frames, delay=args.delay, u_max=args.u_max,
                               disturbance=args.disturbance, neural=neural)
    rows = result.summary()
    keys = ("norm_ratio", "decay_rate", "effort")
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out = {"benchmark": args.benchmark, "feedback": args.feedback, "model": args.model, "delay": args.delay,
           "u_max": args.u_max,
           "disturbance": args.disturbance, "horizon_s": frames * bench.h, "frames": frames, "seed": args.seed,
           "ic": args.ic, "control_damping": bench.control_damping, "instances": rows, "mean": mean,
           "diverged": sum(r["diverged_at_s"] is not None for r in rows)}
    try:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    except OSError as e:
        raise ValueError(f"cannot write {args.out}: {e.strerror or e}") from None
    print(f"wrote {args.out}: {args.n} x {args.benchmark} closed loops ({args.feedback} feedback, {frames} frames), "
          f"norm ratio {mean['norm_ratio']:.3g}, decay rate {mean['decay_rate']:.3g} /s, "
          f"{out['diverged']} diverged, {time.perf_counter() - start:.2f} s")


def _merge(args) -> None:
    from sim.dataset import concatenate

    parts = []
    for item in args.files:
        head, _, tail = item.rpartition(":")
        path, count = (head, tail) if head and tail.isdigit() else (item, "")
        ds = load(path)
        if count:
            n = int(count)
            if not 1 <= n <= ds.n:
                raise ValueError(f"{item}: N must be in 1..{ds.n} (the file's instances)")
            ds = ds.head(n)
        parts.append((item, ds))
    ds = concatenate(parts)
    _save(ds, args.out)
    print(f"wrote {args.out}: {ds.n} x {ds.benchmark} instances from {len(parts)} files, sha256 {file_hash(args.out)}")


def _label(args) -> None:
    import json

    from sim import recording

    rec = recording.read(args.recording)
    model = json.loads(rec.meta["model"]) if rec.meta.get("model") else {}
    bench = args.benchmark or model.get("benchmark")
    if bench is None:
        raise ValueError("the recording names no model (no daemon answered when it started): give --benchmark")
    if bench not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {bench!r} (choose from {', '.join(BENCHMARKS)})")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    ds = recording.label(rec, bench, args.variant or model.get("variant", "design"), args.frames,
                         _parse_overrides(bench, args.param))
    ds.meta["recording"] = str(args.recording)
    _save(ds, args.out)
    skipped = ds.meta.get("skipped") or {}
    damaged = ds.meta.get("damaged_parts") or []
    print(f"wrote {args.out}: {ds.n} x {bench} instances of {len(ds.t)} frames from "
          f"{ds.meta['n_segments']} segments, sha256 {file_hash(args.out)}"
          + (f"; left out: {', '.join(f'{k} {v}' for k, v in sorted(skipped.items()))}" if skipped else "")
          + (f"; {len(damaged)} damaged part(s) read to their last whole chunk "
             f"({sum(d['messages_recovered'] for d in damaged)} messages recovered)" if damaged else ""))


def info_text(ds) -> str:
    m = ds.meta
    lines = [f"format      {m['format']}", f"benchmark   {m['benchmark']} (variant {m['variant']})",
             f"instances   {ds.n}", f"frames      {len(ds.t)} (h = {ds.h:g}, T = {ds.t[-1]:g})",
             f"nodes       {len(ds.x)} on [{ds.x[0]:g}, {ds.x[-1]:g}]",
             f"states      {', '.join(m['state_names'])}   measurements {', '.join(m['measurement_names'])}",
             f"seed        {m.get('seed')}   ic {m.get('ic')}   random initial estimate {m.get('random_initial_estimate')}",
             f"solver      {m.get('solver', {}).get('scheme')} (internal dt {m.get('solver', {}).get('internal_dt')})"]
    if ds.inputs is not None:
        lines.append(f"inputs      {', '.join(m['input_names'])}   closed loop {m.get('closed_loop', {}).get('feedback')}")
    if m.get("sensor"):
        sen = m["sensor"]
        lines.append(f"sensor      {sen['spec']}   lost frames {sen.get('lost_frames', 0)}"
                     + (f"   sigma {', '.join(f'{v:.3g}' for v in sen['sigma'])}" if "sigma" in sen else ""))
    for key in ("u", "u_hat", "y") + (("inputs",) if ds.inputs is not None else ()):
        arr = getattr(ds, key)
        finite = arr[np.isfinite(arr)]
        span = f"range [{finite.min():.4g}, {finite.max():.4g}]" if finite.size else "no values (not recorded)"
        lines.append(f"{key:<11} {arr.dtype} {list(arr.shape)}  {span}")
    for key, v in ds.params.items():
        lines.append(f"param_{key:<5} [{len(v)}]  range [{np.min(v):.4g}, {np.max(v):.4g}]")
    lines.append(f"params      {m.get('params')}")
    return "\n".join(lines)


def main_entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    main_entry()
