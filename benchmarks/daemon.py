"""Daemon benchmark: end-to-end latency on one host, the inference part of it, plants served
in real time, peak memory and start-up time.

    python benchmarks/daemon.py [--model rd-exp-recurrent] [--seconds 2]
    python benchmarks/daemon.py --fleet [--model arz-recurrent] [--plants 1000,2000,5000] [--seconds 30]

End to end = a client publishes a measurement frame and receives the estimate frame
(same process, same clock).  Real time: P plants publishing at the model's native rate
(1/h) for --seconds; a plant count passes while p99 end-to-end stays below h.
Fleet mode (`benchmarks/fleet_daemon.py`): both backends, plants spread over the interval,
served when every estimate comes back with p99 < h/2.
"""
from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from edge_runtime.wire.keys import KeySpace
from edge_runtime.commands.launch import daemon
from edge_runtime.core.model import read_model
from edge_runtime.core.observers import make_observer
from edge_runtime.wire.protocol import decode_frame, encode_frame



def vm_hwm_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        return next(int(x.split()[1]) for x in f if x.startswith("VmHWM:")) / 1024


# run-time assurance variants, each measured beside the plain daemon in the same run:
# the shadow in monitor-only mode, and in fallback (a threshold every frame exceeds)
VARIANTS = {"": [], "+shadow": ["--shadow"], "+fallback": ["--shadow", "--fallback-threshold", "1e-9",
                                                          "--monitor-warmup", "0"]}


class Bench:
    def __init__(self, model, extra=(), max_plants=256, open_one=None, cwd=None):
        """`open_one(endpoint)`: how the load generator opens its client (default: plain);
        `cwd`: run the daemon of the checkout there (`python -m` takes its code from there)."""
        self.info = read_model(model)
        self.t_start = time.perf_counter()
        self.proc = daemon(model, "--max-plants", str(max_plants), "--log-every", "3600", *extra, daemon_id="bench",
                           cwd=cwd, open_one=open_one)
        self.endpoint = self.proc.endpoint
        self.session = self.proc.transport.session  # raw zenoh: the load generator measures the wire itself
        self.arrivals = {}
        self.lat = []
        self.lock = threading.Lock()
        self.keys = KeySpace()
        self.sub = self.session.declare_subscriber(self.keys.subscription(None, "estimate"), self._on)
        self.y = np.ones(self.info.measurements, np.float32)

    def _on(self, sample):
        now = time.perf_counter()
        plant, _ = self.keys.plant_of(str(sample.key_expr), "estimate")
        seq = decode_frame(sample.payload.to_bytes()).seq
        with self.lock:
            sent = self.arrivals.pop((plant, seq), None)
            if sent is not None:
                self.lat.append(now - sent)

    def first_estimate_s(self, y=None, coeffs=None):
        """Seconds from the daemon's start to its first estimate (a parameter-varying model's
        plant gets `coeffs` first)."""
        y = self.y if y is None else y
        pub = self.session.declare_publisher(self.keys.key("warm", "y"))
        seq = 0
        while True:
            seq += 1
            if coeffs is not None:  # every time: the daemon may not have subscribed yet
                self.session.put(self.keys.key("warm", "coeffs"), encode_frame(seq, seq * self.info.h, coeffs))
            with self.lock:
                self.arrivals[("warm", seq)] = time.perf_counter()
                n = len(self.lat)
            pub.put(encode_frame(seq, seq * self.info.h, y))
            time.sleep(0.005)
            if n:
                return self.t_start, time.perf_counter() - self.t_start

    def run_plants(self, plants, seconds, frames_per_window):
        pubs = [self.session.declare_publisher(self.keys.key(f"p{i}-{plants}", "y")) for i in range(plants)]
        time.sleep(0.3)
        with self.lock:
            self.lat = []
        h = self.info.h
        steps = int(seconds / h)
        start = time.perf_counter()
        for k in range(1, steps + 1):
            due = start + (k - 1) * h
            if (delay := due - time.perf_counter()) > 0:  # sleep, not spin: the daemon needs the cores
                time.sleep(delay)
            for i, pub in enumerate(pubs):
                with self.lock:
                    # feed-forward estimates of a window all answer its last measurement
                    if k % frames_per_window == 0 or frames_per_window == 1:
                        for j in range(k - frames_per_window + 1, k + 1):
                            self.arrivals[(f"p{i}-{plants}", j)] = time.perf_counter()
                pub.put(encode_frame(k, k * h, self.y))
        time.sleep(0.5)
        with self.lock:
            lat = np.array(self.lat)
        expected = steps * plants
        return lat, expected

    def status(self) -> dict:
        """The daemon's status reply ({} when none came)."""
        for reply in self.session.get(self.keys.status("bench"), timeout=5.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return {}

    def daemon_latency_us(self, plant):
        """The daemon's own arrival-to-publication latency for one plant (its status reply)."""
        lat = self.status().get("plants", {}).get(plant, {}).get("latency_us")
        return (lat["p50"], lat["p99"]) if lat else (float("nan"), float("nan"))

    def stop(self):
        self.proc.stop()  # (its transport holds the session)


def inference_us(model):
    info = read_model(model)
    obs = make_observer(info)
    y = np.ones(info.measurements, np.float32)
    for _ in range(20):
        obs.push(y)
    n = 300 if info.kind == "recurrent" else 3 * info.window
    t = time.perf_counter()
    for _ in range(n):
        obs.push(y)
    per_frame = (time.perf_counter() - t) / n
    return per_frame * 1e6


def fleet(models, counts, seconds, max_batch, backends=("onnx", "classical")):
    from fleet_daemon import measurements, run_fleet, stage_costs

    for model in models:
        info = read_model(model)
        ys, coeffs = measurements(info)
        print(f"\n{model}: h = {info.h * 1e3:g} ms, plants spread over the interval, {seconds:g} s each, "
              f"one inference thread, --max-batch {max_batch}\n")
        print("| backend | plants | estimates back | e2e p50 (ms) | e2e p99 (ms) | p99 < h/2 | daemon CPU (s/s) | "
              "daemon peak RSS (MB) | sending took (s) | load generator CPU (s/s) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        served, cpu_at = {}, {}
        for backend in backends:
            for plants in counts:
                bench = Bench(model, ["--backend", backend, "--max-batch", str(max_batch)], max_plants=plants + 1)
                bench.first_estimate_s(ys[0, 1], None if coeffs is None else coeffs[0])
                bench.sub.undeclare()  # the fleet client receives the estimates
                r = run_fleet(bench, plants, seconds, ys, coeffs)
                ok = r["received"] == r["expected"] and r["p99_ms"] < info.h * 1e3 / 2
                rss = vm_hwm_mb(bench.proc.pid)
                bench.stop()
                cpu_at[backend, plants] = r["cpu_s_per_s"]
                if ok:
                    served[backend] = max(served.get(backend, 0), plants)
                print(f"| {backend} | {plants} | {r['received']}/{r['expected']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | "
                      f"{'yes' if ok else 'no'} | {r['cpu_s_per_s']:.2f} | {rss:.0f} | {r['send_s']:.1f} | {r['generator_cpu_s_per_s']:.2f} |", flush=True)
        a, b = served.get("onnx", 0), served.get("classical", 0)
        print(f"largest count served in real time: onnx {a}, classical {b}" +
              (f" (onnx / classical = {a / b:.2f})" if b else ""))
        both = [p for p in counts if ("onnx", p) in cpu_at and ("classical", p) in cpu_at]
        print("daemon CPU onnx / classical at the same count: " +
              ", ".join(f"{p}: {cpu_at['onnx', p] / cpu_at['classical', p]:.2f}" for p in both))
        print("where a frame's time goes in the daemon (in process, no zenoh; us per plant-frame):")
        for backend in backends:
            costs = stage_costs(info, backend, max(counts), ys, coeffs=coeffs)
            print(f"  {backend}: " + ", ".join(f"{k} {v:.1f}" for k, v in costs.items()))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", action="append", default=None)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--plants", default="1,2,4,8,12,16")
    ap.add_argument("--shadow", action="store_true", help="also run each model with --shadow, monitor only and in fallback")
    ap.add_argument("--fleet", action="store_true", help="fleet mode: both backends, many plants (see the module text)")
    ap.add_argument("--max-batch", type=int, default=256, help="fleet mode: the daemon's --max-batch")
    ap.add_argument("--backends", default="onnx,classical", help="fleet mode: backends to run")
    args = ap.parse_args()
    if args.fleet:
        fleet(args.model or ["arz-recurrent"], [int(p) for p in args.plants.split(",")], args.seconds, args.max_batch,
              args.backends.split(","))
        return
    models = args.model or ["rd-exp-recurrent", "rd-exp-feedforward"]
    print("| model | h (ms) | plants | e2e p50 (us) | e2e p99 (us) | in daemon p50 / p99 (us) | inference per frame (us) | "
          "p99 < h | estimates received | daemon peak RSS (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    extra = []
    runs = [(m, v) for m in models for v in (VARIANTS if args.shadow else [""])]
    for model, variant in runs:
        bench = Bench(model, VARIANTS[variant])
        t0, first = bench.first_estimate_s()
        info = bench.info
        w = 1 if info.kind == "recurrent" else info.window
        infer = inference_us(model)
        for plants in [int(p) for p in args.plants.split(",")]:
            lat, expected = bench.run_plants(plants, args.seconds, w)
            p50, p99 = (np.percentile(lat, 50) * 1e6, np.percentile(lat, 99) * 1e6) if lat.size else (float("nan"),) * 2
            ok = p99 < info.h * 1e6
            d50, d99 = bench.daemon_latency_us(f"p0-{plants}")
            print(f"| {info.path.stem}{variant} | {info.h * 1e3:g} | {plants} | {p50:.0f} | {p99:.0f} | {d50:.0f} / {d99:.0f} | {infer:.0f} | "
                  f"{'yes' if ok else 'no'} | {lat.size}/{expected} | {vm_hwm_mb(bench.proc.pid):.0f} |")
        extra.append(f"{info.path.stem}{variant}: first estimate {first:.2f} s after the daemon was started")
        bench.stop()
    print()
    print("\n".join(extra))


if __name__ == "__main__":
    main()
