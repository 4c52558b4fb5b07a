"""Real sensors (issue 39): each observer's error against the TRUE state, through noisy, quantised
and lossy sensors, beside the Kalman filter of the same discretisation.

    python benchmarks/sensors.py [--benchmarks rd-exp,rd-pt,arz] [--n 40] [--out results/sensors.md]

Fresh instances (seed 31; the sensor's own stream seed 32), one sensor condition a row
(`sim.sensors`: noise at an SNR against the family's RMS signal, an ADC, lost frames).  The
observers, all on the same delivered frames:
- PDE: the backstepping observer (`sim.sensors.observe`; a lost frame: its model alone);
- KF: the steady-state Kalman filter (`sim.kalman`, DARE gain, started where the PDE observer
  starts); its process noise q is chosen per benchmark and condition on a training seed (21)
  from a grid, and stated;
- KF prior: the time-varying filter from the family's initial-state mean and covariance (what
  the optimal linear estimator knows that the PDE observer does not);
- neural: the shipped recurrent model (clean-trained, the PDE observer as its label), and the
  noise-trained one (`<bench>-recurrent-sensor.onnx`, truth as its label) where it ships; a
  lost frame is given the last delivered measurement (hold).
Errors: relative L2 against the truth over x and frames, mean over instances: over the whole
horizon, and over its second half (after the transients: how well each estimates in steady
operation).  Cost: microseconds per estimate of one plant (one frame), measured here.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from edge_runtime.core.errors import rel_l2_whole_state
from edge_runtime.core.model import MODELS_DIR, read_model
from edge_runtime.core.runner import OnnxRunner
from sim import make_benchmark
from sim.generate import family_reference, generate, live_sensor
from sim.kalman import KalmanFilter, family_prior
from sim.sensors import SensorSpec, deliver
from sim.simulate import observe

CONDITIONS = ["snr_db=40", "snr_db=30", "snr_db=20", "bits=12", "bits=10", "drop=0.01", "drop=0.1",
              "snr_db=30,bits=10,drop=0.01"]
Q_GRID = (0.001, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)  # x the prior's RMS node spread; the steady
# gain stops changing past 100 (measured up to 1e5: the same error to 4 digits)


def rel_err(est: np.ndarray, truth: np.ndarray, k0: int = 1) -> float:
    """The runtime's whole-state metric over frames k0..K (k0 = 1: `rel_l2_whole_state` itself)."""
    return rel_l2_whole_state(est[:, k0 - 1:], truth[:, k0 - 1:])


def kf_r(y_clean: np.ndarray, got) -> float:
    """The filter's measurement noise variance: the sensor's noise, plus the ADC's uniform
    rounding (step^2 / 12); a floor of 1e-6 of the signal's power where the sensor adds neither."""
    r = 0.0
    if "sigma" in got.resolved:
        r += got.resolved["sigma"][0] ** 2
    if "step" in got.resolved:
        r += got.resolved["step"][0] ** 2 / 12
    return max(r, 1e-6 * float(np.mean(y_clean[:, 1:] ** 2)))


def neural(info, y: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """The recurrent model over delivered frames from u0 [N, nx, S] (where the PDE observer
    starts; arz: each road's equilibrium), a lost frame given the last delivered value."""
    y = y.copy()
    for k in range(1, y.shape[1]):
        lost = np.isnan(y[:, k]).any(axis=-1)
        y[lost, k] = y[lost, k - 1]
    runner = OnnxRunner(info)
    u0 = np.asarray(u0, np.float32)
    est = runner.rollout(u0, y[:, 1:].astype(np.float32))
    return np.concatenate([u0[:, None].astype(np.float64), est], axis=1)


def cost_us(fn, reps: int = 200) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps * 1e6


def costs(bench, info, kf_args) -> dict:
    """Microseconds per one-plant estimate (one frame) of each observer."""
    from sim.simulate import StreamingObserver

    y0 = generate(bench.name, 1, seed=33, progress=False).y[:, 1].astype(np.float64)  # a plausible frame
    stream = StreamingObserver(bench.observer_for(y0), bench.default_initial_estimate(1), y0=y0)
    out = {"PDE": cost_us(lambda: stream.step(y0))}
    if kf_args is not None:
        kf = KalmanFilter(bench, *kf_args)
        kf.reset(1)
        out["KF"] = cost_us(lambda: kf.step(np.zeros(1)))
    runner = OnnxRunner(info)
    state = info.initial_estimate()[None]
    out["neural"] = cost_us(lambda: runner.step(state, np.zeros((1, info.measurements), np.float32), 0.0))
    return out


def pde(bench, y: np.ndarray) -> np.ndarray:
    """The PDE observer on delivered frames, instance by instance: NaN where it fails (arz's
    positivity and CFL checks can refuse a noisy stream's state)."""
    out = []
    for i in range(len(y)):
        try:
            out.append(observe(bench, y[i:i + 1]))
        except (FloatingPointError, ValueError):
            out.append(np.full((1, y.shape[1], bench.nx, len(bench.state_names)), np.nan))
    return np.concatenate(out)


def shipped(name: str):
    """The shipped model `name`'s ModelInfo, or None where it is not shipped (yet): no row."""
    path = MODELS_DIR / f"{name}.onnx"
    return read_model(str(path)) if path.is_file() else None


def study(name: str, n: int) -> list[str]:
    """One benchmark's rows: every sensor condition and observer (arz, nonlinear: no Kalman filter)."""
    from sim.base import ParabolicBenchmark

    bench = make_benchmark(name)
    linear = isinstance(bench, ParabolicBenchmark)
    clean = generate(name, n, seed=31, progress=False)
    tune = generate(name, 20, seed=21, progress=False)
    if linear:
        prior = family_prior(bench)
        spread = float(np.sqrt(np.mean(np.diag(prior[1]))))
    models = {"neural (clean-trained)": read_model(f"{name}-recurrent")}
    if shipped(f"{name}-recurrent-sensor") is not None:
        models["neural (noise-trained)"] = shipped(f"{name}-recurrent-sensor")
    truth = clean.u.astype(np.float64)  # [N, K+1, nx, S]: every state field
    rows = []
    for cond in ["clean"] + CONDITIONS:
        spec = None if cond == "clean" else SensorSpec.parse(cond)
        got = deliver(spec, clean.y, bench.h, 32) if spec else None
        y = clean.y.astype(np.float64) if spec is None else got.y
        est = {"PDE": pde(bench, y)}
        if spec is not None and linear:  # the filters need a noise model: none on a clean sensor
            got_t = deliver(spec, tune.y, bench.h, 22)
            r_t, r = kf_r(tune.y, got_t), kf_r(clean.y, got)
            for who, pr in (("KF", None), ("KF prior", prior)):  # q tuned on the training seed, each its own
                q = min(Q_GRID, key=lambda q: rel_err(KalmanFilter(bench, r_t, q * spread, prior=pr).run(
                    got_t.y[..., 0]), tune.u))
                est[f"{who} (q={q:g})"] = KalmanFilter(bench, r, q * spread, prior=pr).run(y[..., 0])
        for label, info in models.items():
            est[label] = neural(info, y, clean.u_hat[:, 0])
        half = truth.shape[1] // 2
        for who, e in est.items():
            failed = int(np.isnan(e).any(axis=(1, 2, 3)).sum())
            ok = ~np.isnan(e).any(axis=(1, 2, 3))
            note = f" ({failed} of {len(e)} failed)" if failed else ""
            rows.append(f"| {name} | {cond} | {who}{note} | {rel_err(e[ok], truth[ok]):.4f} | "
                        f"{rel_err(e[ok], truth[ok], half):.4f} |")
            print(rows[-1], flush=True)
    c = costs(bench, models["neural (clean-trained)"], (1.0, spread) if linear else None)
    rows.append("")
    rows.append(f"Cost per one-plant estimate ({name}, this machine): PDE {c['PDE']:.0f} us, "
                + (f"KF {c['KF']:.0f} us, " if "KF" in c else "") + f"neural (ONNX, batch 1) {c['neural']:.0f} us.")
    return rows


class KalmanInTheLoop:
    """A Kalman filter as `simulate_loop`'s observer (`reset(n)`, `step(y [B, M], w [B, P])`)."""

    def __init__(self, kf: KalmanFilter):
        self.kf = kf

    def reset(self, n: int) -> None:
        self.kf.reset(n)

    def step(self, y, w):
        return self.kf.step(np.asarray(y)[:, 0], w)


LOOP_SNRS = (40, 30, 20)
WARMUP = 20  # the monitor's warm-up frames (benchmarks/monitor.py's)


def shadow_rows(name: str, n: int) -> list[str]:
    """`--shadow` with the noise-trained model through its own sensor: the monitor's divergence
    (neural against the PDE observer fed the same noisy stream) after the warm-up on a
    calibration seed gives D = 1.5 x its maximum (benchmarks/monitor.py's rule); on fresh
    instances at that D, the share of frames published from the PDE observer and the published
    estimate's error against the truth.  (A clean-calibrated D would put a noisy stream in
    fallback: the PDE observer's own noise is most of the divergence.)"""
    from edge_runtime.core.assurance import FLAG_CLASSICAL, AssuranceConfig
    from edge_runtime.serve.daemon import DaemonConfig
    from edge_runtime.testing.inprocess import InProcessDaemon

    info = shipped(f"{name}-recurrent-sensor")
    if info is None:
        return []
    spec = SensorSpec.parse(info.sensor["spec"])

    def stream(seed, threshold):
        ds = generate(name, n, seed=seed, progress=False, sensor=spec)
        d = InProcessDaemon(info, DaemonConfig(daemon_id="s", shadow=True, max_plants=n, queue_limit=4,
                                               assurance=AssuranceConfig(threshold, warmup=WARMUP)))
        plants = [f"p{i}" for i in range(n)]
        return ds, list(d.stream(ds.y[:, 1:].astype(np.float32), info.h, plants).values())
    _, calib = stream(51, None)
    d_max = max(float(np.nanmax(o["monitor"][WARMUP:, 0])) for o in calib)
    ds, fresh = stream(52, 1.5 * d_max)
    est = np.stack([o["estimates"].reshape(-1, info.nx, info.states) for o in fresh])
    fallback = float(np.mean((np.stack([o["flags"] for o in fresh]) & FLAG_CLASSICAL) > 0))
    err = rel_err(np.concatenate([ds.u_hat[:, :1, :, 0], est[..., 0]], axis=1), ds.u[..., 0].astype(np.float64))
    return [f"| {name} | {info.sensor['spec']} | D = 1.5 x {d_max:.3g} = {1.5 * d_max:.3g} | {fallback:.4f} | {err:.4f} |"]


def closed_loops(name: str, n: int) -> list[str]:
    """The closed loop (backstepping state feedback on the estimate) through a noisy sensor:
    the final state norm over the initial one at the loop's horizon, median over instances, for
    the PDE observer, the steady Kalman filter and the shipped closed-loop model (clean-trained);
    the noise floor is the open-loop family's (the loop's own y decays below it)."""
    from edge_runtime.control.loop_observers import LoopObserver
    from sim.closed_loop import simulate_loop

    bench = make_benchmark(name)
    if not bench.input_names:  # (arz's loop is the ramp meter's: results/ramp-metering.md)
        return []
    rms = family_reference(name)[0]
    prior = family_prior(bench)
    spread = float(np.sqrt(np.mean(np.diag(prior[1]))))
    u0 = bench.sample_initial_state(np.random.default_rng(43), n, "paper")
    frames = bench.closed_loop_frames
    rows = []
    for snr in (None, *LOOP_SNRS):
        spec = SensorSpec.parse(f"snr_db={snr}") if snr else None
        sensor = (lambda: None) if spec is None else (lambda: live_sensor(spec, name, 44))
        r = (rms / 10 ** (snr / 20)) ** 2 if snr else 1e-6 * rms**2
        loops = {"PDE": simulate_loop(bench, u0, "pde", frames, sensor=sensor()),
                 "KF (q=1)": simulate_loop(bench, u0, "neural", frames, sensor=sensor(),
                                           neural=KalmanInTheLoop(KalmanFilter(bench, r, spread))),
                 "neural (clean-trained)": simulate_loop(bench, u0, "neural", frames, sensor=sensor(),
                                                         neural=LoopObserver(read_model(f"{name}-recurrent-control")))}
        noise_trained = shipped(f"{name}-recurrent-control-sensor")
        if noise_trained is not None:
            loops[f"neural (noise-trained, {json.loads(noise_trained.meta['sensor'])['spec']})"] = simulate_loop(
                bench, u0, "neural", frames, sensor=sensor(), neural=LoopObserver(noise_trained))
        for who, loop in loops.items():
            ratios = [x["norm_ratio"] for x in loop.summary()]
            diverged = int(sum(x["diverged_at_s"] is not None for x in loop.summary()))
            rows.append(f"| {name} | {'clean' if snr is None else f'snr_db={snr}'} | {who} | "
                        f"{np.median(ratios):.3g} | {max(ratios):.3g} | {diverged}/{len(ratios)} |")
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--benchmarks", default="rd-exp,rd-pt,arz")
    ap.add_argument("--n", type=int, default=40, help="fresh instances per benchmark")
    ap.add_argument("--n-loops", type=int, default=8, help="closed loops per benchmark and sensor")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    out = [f"# Real sensors: error against the true state ({time.strftime('%Y-%m-%d')}, "
           f"`benchmarks/sensors.py --n {args.n}`)", "",
           "| benchmark | sensor | observer | rel. L2 vs truth, horizon | second half |", "|---|---|---|---|---|"]
    for name in args.benchmarks.split(","):
        out += study(name, args.n)
        out += ["", "| benchmark | sensor | observer | rel. L2 vs truth, horizon | second half |", "|---|---|---|---|---|"]
    out = out[:-3]
    out += ["", f"## Closed loops through the sensor (the state feedback on the estimate; {args.n_loops} fresh "
            "initial states, seed 43)", "",
            "| benchmark | sensor | observer | final norm / initial (median) | worst | diverged |", "|---|---|---|---|---|---|"]
    for name in args.benchmarks.split(","):
        out += closed_loops(name, args.n_loops)
    out += ["", "## `--shadow` with the noise-trained model, through its own sensor", "",
            "| benchmark | sensor | threshold (calibration seed 51) | frames from the PDE observer (seed 52) | "
            "published, rel. L2 vs truth |", "|---|---|---|---|---|"]
    for name in args.benchmarks.split(","):
        out += shadow_rows(name, args.n)
    text = "\n".join(out) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
