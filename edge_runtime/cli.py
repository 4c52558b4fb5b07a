"""`edge-observer`: the runtime's command line (numpy + onnxruntime; never torch).

Imports inside the commands: each command loads only what it runs, so `--help`, `plant`,
`watch` and `replay` start without onnxruntime, zenoh's session, rerun or the daemon."""
from __future__ import annotations

import edge_runtime.one_blas_thread  # noqa: F401 - before numpy loads

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

from edge_runtime.core import logs

from edge_runtime.serve import run_config
from edge_runtime.serve.daemon_config import ASSURANCE_FRAMES_MAX, DAY_S, LIMITS, RATIO_MAX
from edge_runtime.wire.keys import check_id, check_prefix
from edge_runtime.core.logs import FORMATS
from edge_runtime.core.model import ModelError, read_model, shipped_models
from edge_runtime.operations.prometheus import PLANT_LIMIT, MetricsServer, parse_address
from edge_runtime.wire.zenoh_transport import ConfigError, build_config, config_value, lease_seconds, open_transport
from sim import BENCHMARKS, DEFAULT_BENCHMARK, __version__
from sim.dataset import DatasetError

PROG = "edge-observer"


def info_text(m) -> str:
    lines = [f"model        {m.path}", f"benchmark    {m.benchmark} (variant {m.meta['variant']})",
             f"kind         {m.kind}" + (f", window {m.window} frames" if m.window else ""),
             f"grid         {m.nx} nodes on [{m.x[0]:g}, {m.x[-1]:g}], h = {m.h:g}",
             f"states       {', '.join(m.state_names)}   measurements {', '.join(m.measurement_names)}",
             f"time input   {'yes' if m.time_varying else 'no'}",
             f"test rel. L2 {m.test_rel_l2:.3e} (profile {m.meta.get('profile', '?')})",
             "inputs       " + ", ".join(f"{k} {v}" for k, v in m.inputs.items()),
             *([f"closed loop  boundary inputs {', '.join(m.input_names)} after the measurements in each frame; "
                f"control gain on {m.nx} nodes (damping {m.meta.get('control_damping', '?')})"] if m.input_names else []),
             *([f"coefficients {', '.join(f'{n} in [{lo:.4g}, {hi:.4g}]' for n, (lo, hi) in m.coeff_range.items())} "
                f"per plant on <prefix>/<plant>/coeffs (the training range)"] if m.coeff_names else []),
             "outputs      " + ", ".join(f"{k} {v}" for k, v in m.outputs.items()),
             f"versions     {m.meta['versions']}",
             f"train data   sha256 {m.meta.get('train_data_sha256', '')[:16]}..., seed {m.meta.get('train_data_seed')}"]
    if m.sensor is not None:  # a noise-trained model (issue 39)
        lines.append(f"sensor       {m.sensor['spec']}, learned the {m.sensor.get('label', 'pde')} "
                     f"(test rel. L2 against it, on noisy data)")
    return "\n".join(lines)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2) and no guessing of abbreviated flags: a
    mistyped flag is refused, never taken for another one or ignored."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message):
        print(f"{self.prog}: error: {message}".splitlines()[0], file=sys.stderr)
        sys.exit(2)


def _number(kind, low=None, high=None, low_open=False, high_open=False):
    """An argparse type: a finite int/float within [low, high] (open where asked)."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {'whole ' if kind is int else ''}number") from None
        bad = not math.isfinite(v) or (low is not None and (v <= low if low_open else v < low)) or \
            (high is not None and (v >= high if high_open else v > high))
        if bad:
            lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
            hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number {' and '.join(x for x in (lo, hi) if x)}")
        return v
    parse.__name__ = kind.__name__
    return parse


def _limited(name: str, zero: bool = False):
    """The flag type of DaemonConfig field `name`, from its one range (daemon.LIMITS)."""
    low, high, kind = LIMITS[name]
    return _number(kind, low, high, low_open=kind is float and not zero)


POSITIVE_INT = _number(int, 1)
NONNEG_INT = _number(int, 0)
POSITIVE = _number(float, 0, low_open=True)


def _id(what):
    def parse(text: str):
        try:
            return check_id(text, what)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    return parse


def _prefix(text: str):
    try:
        return check_prefix(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    """Every subcommand and flag (the `run` subparser also defines the --config file's keys)."""
    ap = _Parser(prog=PROG, description=__doc__)
    ap.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    i = sub.add_parser("info", help="a model's metadata and I/O")
    i.add_argument("model", help="shipped name (<benchmark>-<kind>) or path to an .onnx file")
    i.add_argument("--json", action="store_true", help="the raw metadata as JSON")
    sub.add_parser("models", help="list the shipped models with their test errors")
    ap.run_parser = _run_parser(sub)  # the one definition of the run flags and the config file's keys
    _sensor_parsers(sub)
    _tool_parsers(sub)
    return ap


def _run_parser(sub) -> argparse.ArgumentParser:
    """`run`: every flag of the daemon (the --config file's keys are these)."""
    r = sub.add_parser("run", help="the daemon: measurements in over zenoh, estimates out")
    r.add_argument("--config", default=None, metavar="FILE.toml", help="the flags as a TOML file: one key per flag, "
                   "dashes as underscores (edge_runtime/configs/daemon.example.toml); flags given here override it")
    r.add_argument("--print-config", action="store_true", help="print the effective configuration (defaults < "
                   "--config file < flags) as TOML, check it, and exit")
    r.add_argument("--model", default=None, help="shipped name (<benchmark>-<kind>) or .onnx path (required, "
                   "here or in the config file, unless --model-dir gives it)")
    r.add_argument("--plant", action="append", default=[], type=_id("--plant"),
                   help="serve only these plants (repeatable)")
    r.add_argument("--backend", choices=("onnx", "classical", "neural-gains"), default="onnx",
                   help="onnx: the neural observer; classical: the PDE observer (a parameter-varying plant's kernel "
                   "re-solved at every coefficient update); neural-gains: the PDE observer with gains from --gains")
    r.add_argument("--gains", default=None, metavar="MODEL", help="--backend neural-gains: the gains model, shipped "
                   "name or .onnx path (default <benchmark>-gains)")
    r.add_argument("--anchor", action="store_true", help="onnx, a model conditioned on its plant's coefficients "
                   "(arz-var): anchor each step at the plant's equilibrium, so that it is a fixed point (a closed loop)")
    r.add_argument("--hop", type=_limited("hop"), default=None, help="feed-forward: frames a window advances (default W)")
    r.add_argument("--threads", type=_limited("threads"), default=1, help="onnxruntime intra-op threads")
    r.add_argument("--no-inline", dest="inline", action="store_false", default=True,
                   help="step every frame on the worker thread (default: a frame that finds the worker idle and "
                   "no other plant waiting is stepped on zenoh's receive thread at once, without a thread hand-off)")
    r.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="also record the estimates to a Rerun file")
    r.add_argument("--rerun-connect", default=None, metavar="URL", help="e.g. rerun+http://127.0.0.1:9876/proxy")
    r.add_argument("--max-plants", type=_limited("max_plants"), default=64,
                   help="plants served at once; a new plant beyond it takes a stale one's place or is refused "
                   "(counted, listed as unserved; default 64)")
    r.add_argument("--queue", type=_limited("queue_limit"), default=64, help="frames that may wait per plant")
    r.add_argument("--max-batch", type=_limited("max_batch"), default=256, help="plants per batched observer step (default 256)")
    r.add_argument("--frame-interval", type=_limited("frame_interval"), default=None, metavar="S",
                   help="seconds between a plant's frames on the wire (default: the model's h); plants that send less "
                   "often (a slower plant on a field bus) let the worker batch more of them per call")
    r.add_argument("--id", default=None, type=_id("--id"), help="daemon id (default host-pid-random)")
    r.add_argument("--log-every", type=_limited("log_every"), default=5.0, help="seconds between counter log lines")
    r.add_argument("--log-format", choices=FORMATS, default="text", help="text (default) or json: one JSON object "
                   "a line with time, level, event, plant and counters, for journald or a log shipper")
    r.add_argument("--metrics", default=None, metavar="HOST:PORT", help="serve Prometheus metrics on "
                   "http://HOST:PORT/metrics (PORT alone: 127.0.0.1; default: off)")
    r.add_argument("--metrics-plants", type=_number(int, 1, 1_000_000), default=PLANT_LIMIT, metavar="N",
                   help=f"per-plant metric series while at most N plants are served, daemon-wide sums only "
                   f"above (default {PLANT_LIMIT})")
    _run_group_flags(r)
    _zenoh_flags(r)
    return r


def _run_group_flags(r) -> None:
    """`run`'s flag groups: model lifecycle, cluster, run-time assurance, closed loop, eviction."""
    rl = r.add_argument_group("model lifecycle")
    rl.add_argument("--model-dir", default=None, metavar="DIR", help="serve the newest valid model in DIR (of "
                    "--model's benchmark and kind, when given) and swap to a newer one through the gate and the "
                    "canary; also takes <prefix>/@admin/<id>/model puts naming a file in DIR")
    rl.add_argument("--state-dir", default=os.environ.get("STATE_DIRECTORY", "").split(":")[0] or None, metavar="DIR",
                    help="where the daemon keeps what must survive a restart (the models refused by the gate or "
                    "rolled back: refused-models.json; default systemd's $STATE_DIRECTORY, else none)")
    rl.add_argument("--model-poll", type=_number(float, 0, DAY_S, low_open=True), default=5.0, metavar="S",
                    help="seconds between two looks at --model-dir (default 5)")
    rl.add_argument("--canary-frames", type=_limited("canary_frames"), default=200, metavar="N",
                    help="frames per sampled plant the candidate runs beside the serving model (default 200)")
    rl.add_argument("--canary-margin", type=_limited("canary_margin", zero=True), default=0.1, metavar="F",
                    help="promote when the candidate's divergence from the PDE observer is at most the serving "
                    "model's x (1 + F) (default 0.1)")
    rl.add_argument("--canary-plants", type=_limited("canary_plants"), default=64, metavar="N",
                    help="plants the canary samples (the first served; default 64)")
    rc = r.add_argument_group("cluster")
    rc.add_argument("--cluster", action="store_true", help="share the prefix's plants with the other --cluster "
                    "daemons on the zenoh network (liveliness membership, rendezvous hashing, warm takeover)")
    rc.add_argument("--cluster-warmup", type=_limited("cluster_warmup", zero=True), default=None, metavar="S",
                    help="seconds a joining member only watches (standby records) before it serves (default 1.5 frame "
                    "intervals)")
    ra = r.add_argument_group("run-time assurance")
    ra.add_argument("--shadow", action="store_true", help="run the PDE observer beside the neural one, publish "
                    "<prefix>/<plant>/monitor frames [divergence, source]")
    ra.add_argument("--fallback-threshold", type=_number(float, 0, RATIO_MAX, low_open=True), default=None, metavar="D",
                    help="publish the PDE estimate when the divergence exceeds D (default: monitor only)")
    ra.add_argument("--fallback-frames", type=_number(int, 1, ASSURANCE_FRAMES_MAX), default=3, metavar="K",
                    help="consecutive frames over D before the switch (default 3)")
    ra.add_argument("--fallback-dwell", type=_number(int, 1, ASSURANCE_FRAMES_MAX), default=20, metavar="N",
                    help="probation window: in fallback the neural observer is re-synced every N frames; a "
                    "window that stays under D/2 switches back (default 20)")
    ra.add_argument("--monitor-warmup", type=_number(int, 0, ASSURANCE_FRAMES_MAX), default=20, metavar="N",
                    help="frames after a (re)start without alarms (default 20)")
    ra.add_argument("--innovation-gate", type=_number(float, 0, RATIO_MAX, low_open=True), default=None, metavar="G",
                    help="do not take a measurement G times (relative) off what the PDE observer predicts: both "
                    "observers carry the frame on the model (a sensor glitch; needs --shadow; default off)")
    ra.add_argument("--gate-hold", type=_number(int, 1, ASSURANCE_FRAMES_MAX), default=20, metavar="N",
                    help="at most N frames in a row are gated, the next is taken (default 20)")
    ra.add_argument("--record-fallbacks", default=None, metavar="DIR",
                    help="write the frames around each fallback episode to DIR/<plant>-<id hash>-<seq>.mcap (training material "
                    "for observer-sim label; needs --fallback-threshold)")
    ct = r.add_argument_group("closed loop")
    ct.add_argument("--control", action="store_true",
                    help="after each published estimate put U = gain . estimate on <prefix>/<plant>/u (a closed-loop "
                    "model: its control_gain); with --shadow the certified estimate while the neural one is out of range")
    ct.add_argument("--u-max", type=_number(float, 0, 1e12, low_open=True), default=None, metavar="U",
                    help="with --control: saturate |U| at U (default: none)")
    ra.add_argument("--stale-after", type=_limited("stale_after"), default=None, metavar="S",
                    help="seconds without an accepted frame before a plant is stale (default 10 frame intervals, "
                    "at least 2 s)")
    ta = r.add_argument_group("timing assurance")
    ta.add_argument("--deadline", type=_limited("deadline"), default=None, metavar="S",
                    help="seconds from a measurement's arrival within which its estimate is due; later ones are "
                    "counted late (default: the frame interval)")
    ta.add_argument("--late-threshold", type=_limited("late_threshold", zero=True), default=0.1, metavar="F",
                    help="a plant's health is late while more than this share of its estimates over a second came "
                    "late; a WARNING at the start of each episode (default 0.1)")
    ta.add_argument("--control-max-age", type=_number(float, 0, 1e6, low_open=True), default=None, metavar="N",
                    help="with --control: no U from an estimate whose measurement arrived more than N frame intervals "
                    "ago (counted u_stale; default: off, every estimate's U is sent; the plant node refuses a U "
                    "older than its own --u-max-age)")
    r.add_argument("--evict-after", type=_limited("evict_after"), default=None, metavar="S",
                   help="drop a plant that has been stale for S more seconds (default: a stale plant is dropped "
                   "only when a new plant needs its slot under --max-plants)")


def _sensor_parsers(sub) -> None:
    """What a plant's side runs: `replay`, `record`, `plant`."""
    p = sub.add_parser("replay", help="publish one dataset instance as a sensor would")
    p.add_argument("file")
    p.add_argument("--instance", type=NONNEG_INT, required=True, help="which instance of the dataset to play (0-based)")
    p.add_argument("--plant", required=True, type=_id("--plant"), help="the plant id to publish as (<prefix>/<id>/y)")
    p.add_argument("--rate", type=POSITIVE, default=None, help="frames per second (default 1/h, real time)")
    p.add_argument("--truth", action="store_true", help="also publish the true state")
    p.add_argument("--noise", type=_number(float, 0), default=0.0, help="Gaussian noise sigma on the measurements")
    p.add_argument("--drop", type=_number(float, 0, 1, high_open=True), default=0.0,
                   help="probability of dropping a measurement frame, in [0, 1)")
    p.add_argument("--seed", type=_number(int, 0, 2**63), default=0, help="seed of --noise, --drop and --drift (default 0)")
    p.add_argument("--scale", type=_number(float), default=1.0, help="fault: measurements and truth times S")
    p.add_argument("--bias", type=_number(float), default=0.0, help="fault: added to the measurements")
    p.add_argument("--stuck-after", type=POSITIVE_INT, default=None, metavar="K",
                   help="fault: the sensor repeats frame K's measurement from then on")
    p.add_argument("--wait", type=POSITIVE, default=10.0, help="seconds to wait for a daemon")
    p.add_argument("--coeffs-every", type=POSITIVE_INT, default=None, metavar="M",
                   help="a dataset with drifting coefficients: send them every M frames (default every frame); "
                   "constant ones go once, before frame 1")
    p.add_argument("--drift", type=POSITIVE, default=None, metavar="RATE",
                   help="a parameter-varying dataset: its coefficients drift from the instance's own at RATE (relative "
                   "change per sqrt(second)); plant and measurements are re-simulated (sim), coefficients sent as "
                   "--coeffs-every says")
    _zenoh_flags(p, default_mode="client")
    rec = sub.add_parser("record", help="a plain consumer writing measurements, estimates, monitor frames, resets "
                         "and true states to an MCAP recording (observer-sim info / label read it)")
    rec.add_argument("--out", required=True, metavar="FILE.mcap", help="the recording to write (MCAP)")
    rec.add_argument("--plants", nargs="+", default=[], type=_id("--plants"), metavar="ID",
                     help="record only these plants (default: every plant under the prefix)")
    rec.add_argument("--max-mb", type=POSITIVE, default=None, metavar="MB",
                     help="rotate to a new part (FILE.0001.mcap, ...) past this size (default: one file)")
    rec.add_argument("--seconds", type=POSITIVE, default=None, help="stop after S seconds (default: SIGINT/SIGTERM)")
    rec.add_argument("--queue", type=POSITIVE_INT, default=100_000, help="frames that may wait for the writer")
    _zenoh_flags(rec, default_mode="client")
    pl = sub.add_parser("plant", help="a real-time plant simulator: publishes y and truth, applies the U it is sent")
    pl.add_argument("--benchmark", required=True, choices=sorted(n for n, b in BENCHMARKS.items() if b.closes_loop()),
                    help="a benchmark whose plant closes a loop (`Benchmark.actuated_plant`; arz: a ramp-metered road "
                    "of arz-var's family, its U the outlet-speed target)")
    pl.add_argument("--plant", required=True, type=_id("--plant"), help="the plant id to publish as (<prefix>/<id>/y)")
    src = pl.add_mutually_exclusive_group()
    src.add_argument("--seed", type=_number(int, 0, 2**63), default=None,
                     help="initial state drawn from the benchmark's family (default seed 0)")
    src.add_argument("--data", default=None, help="a dataset: the initial state of --instance")
    pl.add_argument("--instance", type=NONNEG_INT, default=0, help="with --data: the instance whose state starts the "
                    "plant (0-based, default 0)")
    pl.add_argument("--rate", type=POSITIVE, default=None, help="frames per second (default 1/h, real time)")
    pl.add_argument("--horizon", type=POSITIVE, default=None, help="seconds of plant time (default the benchmark's "
                    "closed-loop horizon)")
    pl.add_argument("--disturbance", choices=("none", "source", "mismatch"), default="none",
                    help="unmodelled: an in-domain source, or lam +20 %% in the plant")
    pl.add_argument("--out", default=None, metavar="TRAJ.json", help="the closed-loop trajectory's summary")
    pl.add_argument("--wait", type=POSITIVE, default=10.0, help="seconds to wait for a daemon")
    pl.add_argument("--u-max-age", type=_number(float, 0, 3600, low_open=True), default=None, metavar="S",
                    help="refuse a U that answers a measurement sent more than S seconds ago (counted u_stale; "
                    "default 10 frame intervals, at least 50 ms): a daemon stopped and resumed must not act late")
    pl.add_argument("--hold-timeout", type=_number(float, 0, 3600, low_open=True), default=None, metavar="S",
                    help="the actuator watchdog: after S seconds without a fresh U apply the safe input (0) until U "
                    "comes back (default 20 frame intervals, at least 0.1 s)")
    pl.add_argument("--actuate", choices=("frame", "substep"), default="frame",
                    help="frame (default): a fresh U is taken at a frame's start and held over the whole frame (a "
                    "sampled controller's hold: each frame's input is the one its measurement was made under); "
                    "substep: at any internal step, as soon as it arrives")
    _zenoh_flags(pl, default_mode="client")


def _tool_parsers(sub) -> None:
    """`router`, `acl`, `watch`, `demo`."""
    wa = sub.add_parser("watch", help="the daemons of a prefix and their plants in the terminal: health, estimates "
                        "per second, late, rejected, latency (edge_runtime/operations/watch.py)")
    wa.add_argument("--plant", default=None, type=_id("--plant"), help="one plant only (default: every plant)")
    wa.add_argument("--every", type=_number(float, 0.1, 3600), default=1.0, metavar="S",
                    help="seconds between screens (default 1)")
    wa.add_argument("--once", action="store_true", help="one screen, then exit (1 when no daemon answered)")
    _zenoh_flags(wa, default_mode="client")
    ro = sub.add_parser("router", help="a zenoh router where sensors, consumers and daemons meet (loopback default)")
    ro.add_argument("-c", "--zenoh-config", default=None, help="zenoh JSON5 config file, applied as given")
    ro.add_argument("-l", "--listen", action="append", default=[], help="endpoint (default tcp/127.0.0.1:7447)")
    ro.add_argument("-e", "--connect", action="append", default=[], help="another router to connect to")
    ac = sub.add_parser("acl", help="print a daemon access-control config with one credential per sensor "
                        "(edge_runtime/wire/acl.py)")
    ac.add_argument("--sensor", action="append", default=[], required=True, metavar="USER=PLANT[,PLANT...]",
                    help="a sensor user and the plants whose keys it may put (repeatable)")
    ac.add_argument("--prefix", default="edge-observer", type=_prefix, help="key prefix (default edge-observer)")
    ac.add_argument("-l", "--listen", default="tcp/127.0.0.1:7447", help="the daemon's endpoint in the file")
    ac.add_argument("--out", default=None, metavar="FILE.json5", help="write here (default: standard output)")
    dm = sub.add_parser("demo", help="daemon + replay + recording + figure on loopback, in one process")
    dm.add_argument("--benchmark", choices=sorted(BENCHMARKS), default=DEFAULT_BENCHMARK,
                    help=f"the simulated plant (default {DEFAULT_BENCHMARK})")
    dm.add_argument("--kind", choices=("recurrent", "feedforward"), default="recurrent",
                    help="the shipped model <benchmark>-<kind> (default recurrent)")
    dm.add_argument("--model", default=None, help="a model path or name instead of <benchmark>-<kind>")
    dm.add_argument("--backend", choices=("onnx", "classical"), default="onnx",
                    help="the neural observer, or the PDE observer it was trained on (default onnx)")
    dm.add_argument("--hop", type=POSITIVE_INT, default=None, help="feed-forward: frames a window advances (default W)")
    dm.add_argument("--rate", type=POSITIVE, default=None, help="replay rate in Hz (default real time)")
    dm.add_argument("--seed", type=_number(int, 0, 2**63), default=7, help="seed of the simulated instance")
    dm.add_argument("--out", default=".", help="folder for demo.rrd and demo.png")
    dm.add_argument("--shadow", action="store_true", help="run the PDE observer as the shadow (run-time assurance)")
    dm.add_argument("--fallback-threshold", type=POSITIVE, default=None, metavar="D", help="with --shadow")
    dm.add_argument("--scale", type=_number(float), default=1.0, help="fault: measurements times S")
    dm.add_argument("--control", action="store_true",
                    help="the closed loop: a plant node and the daemon with --control (model <benchmark>-recurrent-control); "
                    "writes control-demo.png and control-demo.rrd")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    r = ap.run_parser
    tokens = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(tokens)
    try:
        if args.command == "run":
            return _run(run_config.merge(r, args, tokens[1:]), r)
        if args.command == "replay":
            return _replay(args)
        if args.command == "record":
            return _record(args)
        if args.command == "plant":
            return _plant(args)
        if args.command == "acl":
            from edge_runtime.wire import acl

            sensors = {}
            for text in args.sensor:
                user, plants = acl.parse_sensor(text)
                if user in sensors:
                    raise ValueError(f"--sensor {user}: given twice (list its plants once: {user}=P1,P2)")
                sensors[user] = plants
            text = acl.render(args.prefix, sensors, args.listen,
                              " ".join(f"--sensor {t}" for t in args.sensor) +
                              ("" if args.prefix == "edge-observer" else f" --prefix {args.prefix}"))
            if args.out is None:
                print(text, end="")
            else:
                Path(args.out).write_text(text)
            return 0
        if args.command == "watch":
            from edge_runtime.operations.watch import watch

            if not args.connect and not args.zenoh_config:
                raise ValueError("watch: -e ENDPOINT (the daemon's or a router's, e.g. tcp/127.0.0.1:7447)")
            transport = _transport(args)
            try:
                return watch(transport, args.prefix, args.plant, args.every, args.once)
            finally:
                transport.close()
        if args.command == "router":
            from edge_runtime.wire.router import run_router

            logs.setup("text")
            return run_router(args.zenoh_config, args.listen, args.connect)
        if args.command == "demo":
            return _demo(args)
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
    except (ModelError, ConfigError, DatasetError, ValueError, ConnectionError, OSError) as e:
        print(f"{PROG}: error: {e}".splitlines()[0], file=sys.stderr)
        return 2
    return 0


def _zenoh_flags(p, default_mode=None):
    p.add_argument("--prefix", default="edge-observer", type=_prefix, help="key prefix (default edge-observer)")
    p.add_argument("-c", "--zenoh-config", default=None, help="zenoh JSON5 config file, applied as given")
    p.add_argument("-l", "--listen", action="append", default=[], help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("-e", "--connect", action="append", default=[], help="endpoint to connect to")
    p.add_argument("-m", "--mode", choices=("peer", "client", "router"), default=default_mode,
                   help=f"zenoh session mode (default {default_mode})")


def _transport(args):
    return open_transport(build_config(args.zenoh_config, args.listen, args.connect, args.mode))


def _run(args, parser) -> int:
    from edge_runtime.serve.daemon import Daemon, DaemonConfig, run_until_signal
    from edge_runtime.wire.keys import KeySpace
    from edge_runtime.lifecycle.gate import ModelDir
    from edge_runtime.operations.supervision import Notifier

    info, models_dir, refused = _serving_model(args)
    _check_run_flags(args, info)
    if args.cluster:
        # members meet through a router: in peer mode (zenoh's default) a member connected to
        # a router never sees the others, owns every plant and every estimate goes out N times
        if args.mode not in (None, "client"):
            raise ValueError(f"--cluster members are clients of a zenoh router (-m client, the default with "
                             f"--cluster): not -m {args.mode}")
        args.mode = "client"
    conf = build_config(args.zenoh_config, args.listen, args.connect, args.mode)
    config = DaemonConfig.from_args(args, lease_seconds(conf))
    config.check_model(info)
    if args.print_config:  # checked as far as it goes without opening a socket
        print(run_config.to_toml(parser, args), end="")
        return 0
    notifier = Notifier.from_environment()
    logs.setup(args.log_format)
    transport = open_transport(conf)
    sinks = []
    try:
        sinks = _run_sinks(args, transport, KeySpace(config.prefix), info)
        daemon = Daemon(transport, info, config, sinks, notifier=notifier)
        if models_dir is not None:
            daemon.swaps.attach(ModelDir(daemon, models_dir, args.model_poll, args.threads, refused))
        metrics = MetricsServer(daemon, args.metrics, args.metrics_plants) if args.metrics else None
    except ValueError:
        for sink in sinks[1:]:
            sink.close()
        transport.close()
        raise
    def started():
        logging.getLogger("edge-observer").info(
            "zenoh: %s mode, listening on %s, connecting to %s%s", config_value(conf, "mode", "peer"),
            config_value(conf, "listen/endpoints", []) or "nothing",
            config_value(conf, "connect/endpoints", []) or "nothing",
            f"; metrics on http://{metrics.host}:{metrics.port}/metrics" if metrics is not None else "",
            extra=logs.fields("endpoints"))

    try:
        return run_until_signal(daemon, started)
    finally:
        if metrics is not None:
            metrics.close()



def _serving_model(args):
    """(ModelInfo, --model-dir folder or None, RefusedModels or None): --model, or with
    --model-dir the newest file there that passes the gate (a file refused once, or rolled back,
    never serves after a restart)."""
    from edge_runtime.lifecycle.gate import ModelDir, RefusedModels, start_model

    info = read_model(args.model) if args.model is not None else None
    models_dir = refused = None
    if args.state_dir is not None and not Path(args.state_dir).is_dir():
        raise ValueError(f"--state-dir {args.state_dir}: not a folder")
    if args.model_dir is not None:
        models_dir = ModelDir.check_folder(args.model_dir)
        if args.backend != "onnx":
            raise ValueError(f"--model-dir swaps neural models: not with --backend {args.backend}")
        refused = RefusedModels(args.state_dir)
        chosen = start_model(models_dir, info, refused, args.threads)
        if chosen is None:
            raise ValueError(f"--model-dir {args.model_dir}: no model there passes the gate (and no --model)")
        info = chosen
        args.model = str(info.path)
    if info is None:
        raise ValueError("--model is required (a flag, or the key model in the --config file)")
    return info, models_dir, refused


def _check_run_flags(args, info) -> None:
    """The run flags that name files, addresses or each other (DaemonConfig checks the rest)."""
    if args.metrics is not None:
        parse_address(args.metrics)
    if args.record_fallbacks is not None and args.fallback_threshold is None:
        raise ValueError("--record-fallbacks records fallback episodes: it needs --shadow --fallback-threshold")
    if args.record_fallbacks is not None and not Path(args.record_fallbacks).is_dir():
        raise ValueError(f"--record-fallbacks {args.record_fallbacks}: not a folder")
    if args.u_max is not None and not args.control:
        raise ValueError("--u-max saturates the control input: it needs --control")
    if args.control:
        from edge_runtime.control.sink import control_problem

        problem = control_problem(info)
        if problem:
            raise ValueError(f"--control: {problem}")
    if args.rerun_save and not Path(args.rerun_save).resolve().parent.is_dir():
        raise ValueError(f"--rerun-save {args.rerun_save}: the folder {Path(args.rerun_save).parent} does not exist")


def _run_sinks(args, transport, keys, info) -> list:
    """The estimate publisher first (the estimate goes out on zenoh before visualisation sees
    it), then --control's U (the sinks after it are told each U), --record-fallbacks, Rerun."""
    from edge_runtime.core.sinks import EstimatePublisher

    sinks = [EstimatePublisher(transport, keys)]
    if args.control:  # after the publisher: U follows the estimate that went out
        from edge_runtime.control.sink import ControlSink

        interval = args.frame_interval or info.h
        max_age = None if args.control_max_age is None else args.control_max_age * interval
        sinks.append(ControlSink(transport, keys, info, args.u_max, max_age_s=max_age))
    if args.record_fallbacks is not None:
        from edge_runtime.operations.fallback_recorder import FallbackRecorder

        sinks.append(FallbackRecorder(args.record_fallbacks, keys, info.identity()))
    if args.rerun_save or args.rerun_connect:
        from edge_runtime.operations.rerun_sink import RerunSink

        try:
            sinks.append(RerunSink(info, args.rerun_save, args.rerun_connect, control=args.control))
        except Exception as e:  # noqa: BLE001 - rerun raises its own types for a bad sink
            for sink in sinks[1:]:
                sink.close()
            raise ValueError(f"cannot open the Rerun sink ({str(e).splitlines()[0][:160]})") from None
    return sinks


def _replay(args) -> int:
    from edge_runtime.commands.replay import Faults, check_replay, replay
    from sim.dataset import load

    ds = load(args.file)
    faults = Faults(args.scale, args.bias, args.stuck_after)
    check_replay(ds, args.instance, args.rate, args.noise, args.drop, faults, args.truth)  # before any socket
    if args.drift is not None:
        from edge_runtime.commands.replay import drifted

        ds = drifted(ds, args.instance, args.drift, args.seed, args.coeffs_every or 1)
        args.instance = 0
    transport = _transport(args)
    try:
        out = replay(transport, ds, args.instance, args.plant, args.prefix, args.rate, args.truth, args.noise,
                     args.drop, args.seed, args.wait, faults=faults, coeffs_every=args.coeffs_every)
    finally:
        transport.close()
    extra = f", {out['coeff_frames']} coefficient frames" if "coeff_frames" in out else ""
    print(f"replayed instance {args.instance} of {args.file} as plant {args.plant}: {out['sent']} frames sent, "
          f"{out['dropped']} dropped{extra}, {out['seconds']:.2f} s")
    return 0


def _demo(args) -> int:
    from edge_runtime.commands.demo import demo, summary_text

    if args.fallback_threshold is not None and not args.shadow:
        raise ValueError("--fallback-threshold needs --shadow")
    if args.control:
        from edge_runtime.commands import control_demo

        actuated = sorted(n for n, b in BENCHMARKS.items() if b.input_names)  # sim.closed_loop's plants
        if args.benchmark not in actuated or args.scale != 1.0 or args.hop or args.backend != "onnx":
            raise ValueError(f"demo --control: {' or '.join(actuated)}, a closed-loop model, no --scale/--hop/--backend")
        print(control_demo.summary_text(control_demo.control_demo(
            args.model or f"{args.benchmark}-recurrent-control", args.seed, args.out, args.rate, args.shadow,
            args.fallback_threshold)))
        return 0
    print(summary_text(demo(args.model or f"{args.benchmark}-{args.kind}", args.seed, args.out, args.backend,
                            args.hop, args.rate, args.shadow, args.fallback_threshold, args.scale)))
    return 0


def _plant(args) -> int:
    from edge_runtime.control.plant_node import PlantNode

    ds = None
    if args.data is not None:
        from sim.dataset import load

        ds = load(args.data)
        if args.instance >= ds.n:
            raise ValueError(f"--instance {args.instance} is out of range: the file holds {ds.n} instances")
    try:  # the benchmark's own plant in a loop (`Benchmark.actuated_plant`)
        actuated = BENCHMARKS[args.benchmark].actuated_plant(args.seed, ds, args.instance, args.disturbance)
    except ValueError as e:  # data of another benchmark, a disturbance it does not model
        raise ValueError(f"--benchmark {args.benchmark}{f' --data {args.data}' if ds is not None else ''}: {e}") from None
    bench = actuated.bench
    horizon = args.horizon or bench.closed_loop_horizon
    frames = max(1, int(round(horizon / bench.h)))
    rate = args.rate or 1.0 / bench.h
    if args.out is not None and not Path(args.out).resolve().parent.is_dir():
        raise ValueError(f"--out {args.out}: the folder {Path(args.out).parent} does not exist")
    transport = _transport(args)
    try:
        u_max_age = args.u_max_age if args.u_max_age is not None else max(10.0 / rate, 0.05)
        hold = args.hold_timeout if args.hold_timeout is not None else max(20.0 / rate, 0.1)
        node = PlantNode(transport, actuated, args.plant, args.prefix, u_max_age, hold, args.actuate)
        print(f"plant {args.plant}: {bench.name} at {rate:g} frames/s ({1e3 / rate:.3g} ms a frame) for {frames} frames; "
              f"a U older than {u_max_age * 1e3:.3g} ms is refused, {hold * 1e3:.3g} ms without one holds the safe input; "
              f"a fresh U is applied {'from the next frame' if args.actuate == 'frame' else 'at the next internal step'}",
              flush=True)
        if not transport.wait_matched(node.keys.key(args.plant, "y"), args.wait):
            raise ConnectionError(f"no daemon subscribed to {node.keys.key(args.plant, 'y')} within {args.wait:g} s")
        traj = node.run(frames, rate)
        node.close()
    finally:
        transport.close()
    if args.out is not None:
        Path(args.out).write_text(json.dumps(traj, indent=1))
    lat = traj["latency_s"]
    print(f"plant {args.plant}: {traj['frames']} frames in {traj['seconds']:.1f} s, norm ratio {traj['norm_ratio']:.3g}, "
          f"{traj['u_applied']} inputs applied, {traj['u_refused']} refused, {traj['u_stale']} too old, "
          f"{traj['hold_episodes']} safe holds ({traj['frames_held_safe']} frames); "
          f"{'the loop kept up' if traj['kept_up'] else 'the loop did NOT keep up'}"
          + (f", loop latency p50 {lat['p50'] * 1e3:.2f} ms p99 {lat['p99'] * 1e3:.2f} ms" if lat else ""))
    return 0


def _record(args) -> int:
    import signal
    import threading

    from edge_runtime.operations.record import Recorder

    if not Path(args.out).resolve().parent.is_dir():
        raise ValueError(f"--out {args.out}: the folder {Path(args.out).parent} does not exist")
    transport = _transport(args)
    try:
        rec = Recorder(transport, args.out, args.prefix, args.plants,
                       None if args.max_mb is None else int(args.max_mb * 1e6), args.queue)
        done = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: done.set())
        rec.start()
        start = time.monotonic()
        while not done.wait(0.1):
            if args.seconds is not None and time.monotonic() - start >= args.seconds:
                break
        files = rec.stop()
    finally:
        transport.close()
    c = rec.counters
    print(f"recorded {c['written']} frames ({c['received']} received, {c['dropped_queue_full']} dropped at a full "
          f"queue, {c['after_stop']} after the file closed) to {', '.join(str(f) for f in files)}")
    return 0


def main_entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    main_entry()
