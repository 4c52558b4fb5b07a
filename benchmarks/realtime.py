"""Real time at the native rate (issue 36): every row measured in one run, beside its floors.

    python benchmarks/realtime.py [--seconds 4] [--parts floors,daemon,fleet,stages,loops,coldstep]
                                  [--seeds 5] [--out results/realtime.md]

Rows, each a process on loopback driven by this process (the load generator, a zenoh client):
- floors: the zenoh echo floor (an echo peer, a separate Python process of the same binding,
  re-publishes each frame from its subscriber callback: what a Python daemon that did nothing
  would cost), on zenoh's default transport and on its low-latency unicast transport (both
  ends configured alike, `edge_runtime/configs/lowlatency.json5`); the ONNX step alone (this
  process, batch 1 / 8 / 64).
- daemon: `edge-observer run` end to end (generator put -> estimate back) for 1, 8 and 64
  rd-exp plants at 800 Hz, plants' phases spread over the interval; the daemon's own
  arrival-to-publication latency (its status); its CPU per estimate (/proc).
- fleet: 1,000 and 5,000 arz plants at their native 0.5 Hz.
- stages: the daemon's path per plant-frame, each stage timed alone in this process.
- loops: the closed loops over zenoh at the native rate with `edge-observer plant` (rd-exp
  800 Hz on --seeds seeds, rd-pt 167 Hz, the arz ramp), beside the in-process neural loop.
- coldstep: one step's cost against the time since the last, the core spinning or asleep in
  between (why the step as the daemon meets it costs more than back to back).
Ratios are against the floors of the same run; say what else ran on the machine.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from daemon import Bench
from fleet_daemon import cpu_s, measurements, run_fleet

from edge_runtime.commands.launch import Process, loopback_endpoint
from edge_runtime.core.model import read_model
from edge_runtime.core.runner import OnnxRunner

CONFIGS = Path(__file__).parent.parent / "edge_runtime" / "configs"
LOWLATENCY, CLIENT_LOWLATENCY = CONFIGS / "lowlatency.json5", CONFIGS / "sensor-lowlatency.json5"
ECHO_ARGV = [sys.executable, __file__, "--echo-peer"]
BEFORE_NAME = "--before"  # set from the flag: what the before rows ran


def echo_peer(endpoint: str, lowlatency: bool) -> None:
    """A zenoh peer listening on `endpoint` that re-publishes every `<prefix>/<plant>/y` as
    `<prefix>/<plant>/estimate` from its callback, until SIGTERM."""
    import zenoh

    from edge_runtime.wire.zenoh_transport import build_config

    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with zenoh.open(build_config(str(LOWLATENCY) if lowlatency else None, [endpoint])) as session:
        put = session.put

        def echo(sample):
            key = str(sample.key_expr)
            put(key[:-1] + "estimate", sample.payload.to_bytes())

        sub = session.declare_subscriber("edge-observer/*/y", echo)
        done.wait()
        sub.undeclare()


class Echo:
    """The echo peer as a `Bench`-like target of `run_fleet` (info, session, proc)."""

    def __init__(self, info, lowlatency: bool):
        self.info, self.endpoint = info, loopback_endpoint()
        self.proc = Process(self.endpoint, *(["--lowlatency"] if lowlatency else []), argv=ECHO_ARGV)
        self.session = self.proc.client(self.endpoint, open_one=lambda ep: client(ep, lowlatency)).session

    def stop(self):
        self.session.close()
        self.proc.stop()


def client(endpoint: str, lowlatency: bool):
    import zenoh

    from edge_runtime.wire.zenoh_transport import ZenohTransport, build_config

    return ZenohTransport(zenoh.open(build_config(str(CLIENT_LOWLATENCY) if lowlatency else None, [], [endpoint], "client")))


class Daemon(Bench):
    """`Bench` (benchmarks/daemon.py) on either transport."""

    def __init__(self, model, extra=(), max_plants=256, lowlatency=False, cwd=None):
        self.lowlatency = lowlatency
        super().__init__(model, [*(["-c", str(LOWLATENCY)] if lowlatency else []), *extra], max_plants,
                         open_one=lambda ep: client(ep, lowlatency), cwd=cwd)


def fleet_row(target, plants: int, seconds: float, ys, label: str) -> dict:
    cpu0 = cpu_s(target.proc.pid)
    r = run_fleet(target, plants, seconds, ys)
    cpu = cpu_s(target.proc.pid) - cpu0
    r.update(label=label, cpu_us_per_estimate=cpu / max(r["received"], 1) * 1e6)
    return r


def own_latency(target, plants: int) -> tuple[float, float]:
    """The daemon's own arrival-to-publication p50 (median over plants) and p99 (max), us."""
    lat = [p["latency_us"] for name, p in target.status().get("plants", {}).items()
           if name.endswith(f"-{plants}") and p.get("latency_us")]
    if not lat:
        return float("nan"), float("nan")
    return float(np.median([x["p50"] for x in lat])), float(max(x["p99"] for x in lat))


def onnx_step_us(info, batch: int, n: int = 3000, pace: float = 0.0, busy: bool = False) -> tuple[float, float]:
    """p50, p99 of one step, back to back or `pace` s apart: a sleep between (the core idles),
    or with `busy` this thread spinning (the core never idles)."""
    runner = OnnxRunner(info)
    state = np.repeat(info.initial_estimate()[None], batch, 0)
    y = np.zeros((batch, info.frame_width), np.float32)
    times = []
    for i in range(n + 200):
        end = time.perf_counter() + pace
        if busy:
            while time.perf_counter() < end:
                pass
        elif pace:
            time.sleep(pace)
        t = time.perf_counter()
        runner.step(state, y, 0.0)
        if i >= 200:
            times.append(time.perf_counter() - t)
    return float(np.percentile(times, 50) * 1e6), float(np.percentile(times, 99) * 1e6)


def row(r: dict, floor: dict | None = None, own=None) -> str:
    vs = f"{r['p50_ms'] / floor['p50_ms']:.2f} / {r['p99_ms'] / floor['p99_ms']:.2f}" if floor else "-"
    own_s = f"{own[0]:.0f} / {own[1]:.0f}" if own else "-"
    return (f"| {r['label']} | {r['plants']} | {r['received']}/{r['expected']} | {r['p50_ms'] * 1e3:.0f} | "
            f"{r['p99_ms'] * 1e3:.0f} | {vs} | {own_s} | {r['cpu_us_per_estimate']:.0f} | "
            f"{r['generator_cpu_s_per_s']:.2f} |")


HEADER = ("| path | plants | estimates back | e2e p50 (us) | e2e p99 (us) | p50 / p99 vs echo floor | "
          "daemon's own p50 / p99 (us) | CPU per estimate (us) | generator CPU (s/s) |\n"
          "|---|---|---|---|---|---|---|---|---|")


def floors_and_daemon(seconds: float, counts, out: list, parts: set, transports=("default", "low-latency"),
                      before: str | None = None) -> dict:
    """The echo floor, then the daemon (and, with `before`, the daemon of the checkout there,
    in the same run), for each transport and plant count."""
    info = read_model("rd-exp-recurrent")
    ys, _ = measurements(info)
    found = {}
    out += ["## rd-exp at 800 Hz: the daemon beside the echo floor", "", HEADER]
    for tag in transports:
        lowlatency = tag == "low-latency"
        echo = Echo(info, lowlatency)
        for plants in counts:
            r = found["echo", tag, plants] = fleet_row(echo, plants, seconds, ys, f"echo floor ({tag} transport)")
            out.append(row(r))
            print(out[-1], flush=True)
        echo.stop()
        if "daemon" not in parts:
            continue
        runs = [("daemon", None, "rd-exp-recurrent"), ("before", before, "rd-exp-recurrent"),
                ("fast", None, "rd-exp-recurrent-fast")]
        for who, cwd, model in runs:
            if who == "before" and before is None:
                continue
            d = Daemon(model, max_plants=max(counts) + 2, lowlatency=lowlatency, cwd=cwd)
            d.first_estimate_s(ys[0, 1])
            d.sub.undeclare()
            label = {"daemon": f"daemon ({tag} transport)", "fast": f"daemon, the -fast model ({tag} transport)",
                     "before": f"daemon before ({tag} transport, {BEFORE_NAME})"}[who]
            for plants in counts:
                r = found[who, tag, plants] = fleet_row(d, plants, seconds, ys, label)
                out.append(row(r, found["echo", tag, plants], own_latency(d, plants)))
                print(out[-1], flush=True)
            d.stop()
    for model in ("rd-exp-recurrent", "rd-exp-recurrent-fast"):
        steps = {b: onnx_step_us(read_model(model), b) for b in (1, 8, 64)}
        paced = onnx_step_us(read_model(model), 1, 1500, pace=info.h)
        found["step" if model == "rd-exp-recurrent" else "step fast"] = steps
        found["paced step" if model == "rd-exp-recurrent" else "paced step fast"] = paced
        out += ["", f"ONNX step alone ({model}, this process, one thread, back to back): " +
                ", ".join(f"batch {b} p50 {s[0]:.0f} us, p99 {s[1]:.0f} us" for b, s in steps.items()) +
                f"; batch 1 paced at 1/h (the step as a daemon meets it, after a frame interval's idle): p50 "
                f"{paced[0]:.0f} us, p99 {paced[1]:.0f} us"]
    out.append("")
    return found


def cold_step(out: list) -> None:
    """What one step costs as a function of the time since the last: whether the core idles
    (sleep) or keeps running Python (spin) in between."""
    gaps = (0.0, 1e-4, 3e-4, 1.25e-3, 5e-3)
    out += ["## The step after a gap (batch 1, one thread; p50 / p99 in us)", "",
            "| model | between steps | " + " | ".join(f"{g * 1e3:g} ms" for g in gaps) + " |",
            "|---|---|" + "---|" * len(gaps)]
    for model in ("rd-exp-recurrent", "rd-exp-recurrent-fast"):
        info = read_model(model)
        for busy in (True, False):
            cells = [onnx_step_us(info, 1, 1500, g, busy) for g in gaps]
            out.append(f"| {model} | {'spin (core busy)' if busy else 'sleep (core idle)'} | " +
                       " | ".join(f"{a:.0f} / {b:.0f}" for a, b in cells) + " |")
            print(out[-1], flush=True)
    out.append("")


def goals(found: dict, out: list) -> None:
    step = found["step"][1][0] / 1e3
    paced = found["paced step"][0] / 1e3
    lines = ["## Goals (this run)", ""]
    for tag in ("default", "low-latency"):
        e1, d1 = found.get(("echo", tag, 1)), found.get(("daemon", tag, 1))
        e8, d8 = found.get(("echo", tag, 8)), found.get(("daemon", tag, 8))
        if d1:
            lines.append(f"- {tag}, 1 plant: p50 {d1['p50_ms'] * 1e3:.0f} us against echo p50 + 2 steps = "
                         f"{(e1['p50_ms'] + 2 * step) * 1e3:.0f} us: {'met' if d1['p50_ms'] <= e1['p50_ms'] + 2 * step else 'NOT met'}; "
                         f"p99 {d1['p99_ms'] * 1e3:.0f} us against echo p99 + 0.5 ms = {(e1['p99_ms'] + 0.5) * 1e3:.0f} us: "
                         f"{'met' if d1['p99_ms'] <= e1['p99_ms'] + 0.5 else 'NOT met'}; against echo p50 + 2 paced "
                         f"steps (the step as the daemon meets it) = {(e1['p50_ms'] + 2 * paced) * 1e3:.0f} us: "
                         f"{'met' if d1['p50_ms'] <= e1['p50_ms'] + 2 * paced else 'NOT met'}")
        for who in ("before", "fast"):
            x = found.get((who, tag, 8))
            if x and d8:
                lines.append(f"- {tag}, 8 plants, CPU per estimate: this tree {d8['cpu_us_per_estimate']:.0f} us, "
                             f"{'before' if who == 'before' else 'the -fast model'} {x['cpu_us_per_estimate']:.0f} us "
                             f"({x['received']}/{x['expected']} back, p99 {x['p99_ms'] * 1e3:.0f} us)")
        if d8:
            every = d8["received"] == d8["expected"]
            lines.append(f"- {tag}, 8 plants: {d8['received']}/{d8['expected']} back ({'met' if every else 'NOT met'}); "
                         f"p99 {d8['p99_ms'] * 1e3:.0f} us against 2 x echo p99 = {2 * e8['p99_ms'] * 1e3:.0f} us: "
                         f"{'met' if d8['p99_ms'] <= 2 * e8['p99_ms'] else 'NOT met'}")
    out += lines + [""]


def arz_fleet(seconds: float, counts, out: list) -> None:
    info = read_model("arz-recurrent")
    ys, _ = measurements(info)
    out += ["## arz at its native rate (0.5 Hz): fleets", "", HEADER]
    for plants in counts:
        d = Daemon("arz-recurrent", ["--max-batch", "256"], max_plants=plants + 2)
        d.first_estimate_s(ys[0, 1])
        d.sub.undeclare()
        r = fleet_row(d, plants, seconds, ys, "daemon (default transport)")
        out.append(row(r, None, own_latency(d, plants)))
        print(out[-1], flush=True)
        d.stop()
    out.append("")


def stages(out: list) -> None:
    """Each stage of the daemon's path for one rd-exp plant, timed alone (median of many calls)."""
    from edge_runtime.serve.daemon import Daemon as RuntimeDaemon, DaemonConfig
    from edge_runtime.wire.protocol import decode_frame, encode_frame

    info = read_model("rd-exp-recurrent")
    ys, _ = measurements(info)

    class Null:
        def put(self, key, payload, encoding=None):
            pass

        def close(self):
            pass

    d = RuntimeDaemon(Null(), info, DaemonConfig(inline=False))  # each stage timed on its own
    key, n = d.keys.key("p", "y"), 4000
    frames = [encode_frame(k + 1, (k + 1) * info.h, ys[0, 1 + k % (ys.shape[1] - 1)]) for k in range(n)]
    timers: dict[str, list] = {k: [] for k in ("decode", "intake (decode + validate cheap + queue)", "queue hand-off",
                                               "worker round (validate, step, release, encode, put)", "step")}
    for payload in frames[:200]:
        d._on_frame("y", key, payload)
        d.work_once()
    ch = d.table.get("p")
    for payload in frames[200:]:
        t = time.perf_counter()
        decode_frame(payload)
        timers["decode"].append(time.perf_counter() - t)
        t = time.perf_counter()
        d._on_frame("y", key, payload)
        timers["intake (decode + validate cheap + queue)"].append(time.perf_counter() - t)
        s0 = d.step_seconds
        t = time.perf_counter()
        d.work_once()
        timers["worker round (validate, step, release, encode, put)"].append(time.perf_counter() - t)
        timers["step"].append(d.step_seconds - s0)
    ev, woke = threading.Event(), []

    def waiter():
        for _ in range(500):
            ev.wait()
            woke.append(time.perf_counter())
            ev.clear()

    th = threading.Thread(target=waiter)
    th.start()
    for _ in range(500):
        time.sleep(0.001)
        t = time.perf_counter()
        ev.set()
        while len(woke) < len(timers["queue hand-off"]) + 1:
            time.sleep(0)
        timers["queue hand-off"].append(woke[-1] - t)
    th.join()
    out += ["## Where one frame's time goes (rd-exp, one plant, in process, no zenoh)", "",
            "| stage | p50 (us) | p99 (us) |", "|---|---|---|"]
    out += [f"| {k} | {np.percentile(v, 50) * 1e6:.1f} | {np.percentile(v, 99) * 1e6:.1f} |" for k, v in timers.items()]
    out.append(f"\n(channel counters after the run: accepted {ch.counters['accepted']}, published "
               f"{ch.counters['published']})\n")


def loops(seeds: int, out: list) -> None:
    """Each loop over zenoh beside the same plants' in-process neural loop (sim's loop with the
    same model and initial states: the plant node's for each --seed)."""
    from closed_loop import loop, model_name, zenoh_loop
    from sim import make_benchmark

    out += ["## Closed loops over zenoh at the native rate (`edge-observer plant` + `run --control`)", "",
            "| loop | seed | rate (Hz) | final norm ratio | in process (same state) | inputs applied / frames | "
            "held (safe input) | plant-seen latency p50 / p99 (ms) | kept up | diverged |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for bench_name, n in (("rd-exp", seeds), ("rd-pt", 1), ("arz", 1)):
        # the arz ramp: its road-conditioned model anchored, seed 2101 (benchmarks/ramp_metering.py),
        # at 25x its 0.5 Hz (the native 300 s row is in results/ramp-metering.md)
        info = read_model("arz-var-recurrent" if bench_name == "arz" else model_name(bench_name))
        ref = [float("nan")] * n
        if bench_name != "arz":
            bench = make_benchmark(bench_name, "design")
            u0 = np.concatenate([bench.sample_initial_state(np.random.default_rng(s), 1, "paper") for s in range(1, n + 1)])
            ref = [r["norm_ratio"] for r in loop(bench, u0.reshape(n, bench.nx, 1), "neural", info).summary()]
        for seed in range(1, n + 1):
            r, _ = zenoh_loop(bench_name, info, seed) if bench_name != "arz" else \
                zenoh_loop("arz", info, 2101, rate=25 / info.h, daemon_args=("--anchor",))
            lat = r.get("latency_s") or {}
            out.append(f"| {bench_name} | {seed} | {r['rate_hz']:.0f} | {r['norm_ratio']:.3g} | {ref[seed - 1]:.3g} | "
                       f"{r['u_applied']}/{r['frames']} | {r.get('frames_held_safe')} | "
                       f"{lat.get('p50', float('nan')) * 1e3:.2f} / {lat.get('p99', float('nan')) * 1e3:.2f} | "
                       f"{r.get('kept_up')} | {r.get('diverged') or 'no'} |")
            print(out[-1], flush=True)
    out.append("")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds of load per rd-exp row")
    ap.add_argument("--parts", default="floors,daemon,fleet,stages,loops,coldstep")
    ap.add_argument("--plants", default="1,8,64", help="rd-exp plant counts")
    ap.add_argument("--arz-plants", default="1000,5000")
    ap.add_argument("--transports", default="default,low-latency", help="zenoh transports of the rd-exp rows")
    ap.add_argument("--before", default=None, metavar="DIR",
                    help="also run the daemon rows from the checkout in DIR (e.g. a git worktree of the last release)")
    ap.add_argument("--seeds", type=int, default=5, help="rd-exp closed-loop seeds")
    ap.add_argument("--out", default=None, help="write the tables here (markdown)")
    ap.add_argument("--echo-peer", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--lowlatency", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.echo_peer:
        echo_peer(args.echo_peer, args.lowlatency)
        return
    parts = set(args.parts.split(","))
    out = [f"# Real time at the native rate ({time.strftime('%Y-%m-%d')}, `benchmarks/realtime.py --seconds "
           f"{args.seconds:g}`)", ""]
    if parts & {"floors", "daemon"}:
        global BEFORE_NAME
        if args.before:
            import subprocess

            BEFORE_NAME = subprocess.run(["git", "-C", args.before, "log", "-1", "--format=%h"], capture_output=True,
                                         text=True).stdout.strip() or args.before
        found = floors_and_daemon(args.seconds, [int(p) for p in args.plants.split(",")], out, parts,
                                  args.transports.split(","), args.before)
        goals(found, out)
    if "fleet" in parts:
        arz_fleet(8.0, [int(p) for p in args.arz_plants.split(",")], out)
    if "stages" in parts:
        stages(out)
    if "coldstep" in parts:
        cold_step(out)
    if "loops" in parts:
        loops(args.seeds, out)
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
