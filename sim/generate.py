"""Dataset generation: seeded initial conditions, chunked batched solves, optional workers."""
from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache

import numpy as np

from sim import BENCHMARKS, __version__, make_benchmark
from sim.dataset import FORMAT, Dataset
from sim.sensors import LiveSensor, SensorSpec, deliver
from sim.simulate import observe, simulate

IC_FAMILIES = ("paper", "smooth")


@lru_cache(maxsize=8)
def _shared_benchmark(name, variant, overrides):
    """Benchmarks without per-instance parameters are built once per process, so their
    precomputed propagators serve every chunk."""
    return make_benchmark(name, variant, **dict(overrides))


def _solve_chunk(name, variant, overrides, instance_params, u0, u_hat0):
    if instance_params:
        bench = make_benchmark(name, variant, **overrides, **instance_params)
    else:
        bench = _shared_benchmark(name, variant, tuple(sorted(overrides.items())))
    traj = simulate(bench, u0, u_hat0)
    return traj.u.astype(np.float32), traj.u_hat.astype(np.float32), traj.y.astype(np.float32), traj.cfl_max


def _meta(bench, name: str, variant: str, seed: int, ic: str, n: int, random_initial_estimate: bool,
          cfl_max: float | None) -> dict:
    """A generated dataset's metadata (the one spelling of its keys)."""
    return {
        "format": FORMAT, "benchmark": name, "variant": variant, "params": bench.params_dict(),
        "h": bench.h, "state_names": list(bench.state_names), "measurement_names": list(bench.measurement_names),
        "seed": seed, "ic": ic, "random_initial_estimate": random_initial_estimate, "n": n,
        "solver": {"scheme": bench.scheme, "internal_dt": bench.dt, "steps_per_frame": bench.steps_per_frame,
                   "cfl_max_observed": cfl_max},
        "package_version": __version__,
    }


def generate(name: str, n: int, seed: int, ic: str = "paper", variant: str = "design",
             random_initial_estimate: bool = False, overrides: dict | None = None,
             workers: int | None = None, chunk: int = 128, progress: bool | None = None,
             sensor: SensorSpec | None = None) -> Dataset:
    """Simulate n instances.  Everything random is drawn up front from one
    `numpy.random.Generator(seed)`, so chunking and workers do not change the result.
    `sensor`: `y` as that sensor delivers it and `u_hat` the PDE observer run on that y
    (sim.sensors; `u` stays the true state), the spec in the metadata."""
    if n < 1:
        raise ValueError(f"--n must be at least 1, got {n}")
    if ic not in IC_FAMILIES:
        raise ValueError(f"unknown initial-condition family {ic!r} (choose from {', '.join(IC_FAMILIES)})")
    overrides = dict(overrides or {})
    if name not in BENCHMARKS:
        make_benchmark(name)  # raises the one-line error
    rng = np.random.default_rng(seed)
    inst = BENCHMARKS[name].sample_instance_params(rng, n, **overrides)
    bench = make_benchmark(name, variant, **overrides, **inst)
    u0 = bench.sample_initial_state(rng, n, ic)
    u_hat0 = bench.sample_initial_estimate(rng, n) if random_initial_estimate else bench.default_initial_estimate(n)

    starts = list(range(0, n, chunk))
    jobs = [(name, variant, overrides, {k: v[s:s + chunk] for k, v in inst.items()},
             u0[s:s + chunk], u_hat0[s:s + chunk]) for s in starts]
    if workers is None:  # the parabolic solvers are BLAS products that use every core already
        parallel = BENCHMARKS[name].chunks_in_processes
        workers = min(2, os.cpu_count() or 1) if parallel and n >= 2 * chunk else 1
    if "fork" not in multiprocessing.get_all_start_methods():
        workers = 1
    from tqdm import tqdm  # progress bar on stderr, silent when not a terminal

    bar = tqdm(total=n, unit="inst", desc=f"{name}", disable=None if progress is None else not progress)
    results = []
    if workers > 1:
        # fork: the children only run numpy code, and spawn would need a __main__ guard
        # in every caller's script
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            for s, res in zip(starts, pool.map(_solve_chunk, *zip(*jobs))):
                results.append(res)
                bar.update(len(res[0]))
    else:
        for job in jobs:
            results.append(_solve_chunk(*job))
            bar.update(len(results[-1][0]))
    bar.close()
    u, u_hat, y = (np.concatenate([r[i] for r in results]) for i in range(3))
    cfls = [r[3] for r in results if r[3] is not None]
    meta = _meta(bench, name, variant, seed, ic, n, random_initial_estimate, max(cfls) if cfls else None)
    coeffs = bench.instance_coeffs()
    if coeffs is not None:
        meta["coeff_names"] = list(bench.coeff_names)
    if sensor is not None:
        y, u_hat, meta["sensor"] = _sensed(sensor, name, variant, overrides, inst, bench, y, u_hat0, seed)
    json.dumps(meta)  # fail here, not at save time, on anything not serialisable
    return Dataset(bench.x.astype(np.float64), bench.times.astype(np.float64), u, u_hat, y, meta,
                   bench.instance_params() if inst else {}, None, coeffs)


def _sensed(spec: SensorSpec, name, variant, overrides, inst, bench, y, u_hat0, seed):
    """(y as delivered, the PDE observer on it, the metadata's `sensor`): each instance's
    observer is its own benchmark's where instances carry their own parameters (rd-var's lam)."""
    got = deliver(spec, y, bench.h, seed)
    if inst:
        u_hat = np.concatenate([observe(make_benchmark(name, variant, **overrides,
                                                                 **{k: v[i:i + 1] for k, v in inst.items()}),
                                                  got.y[i:i + 1], u_hat0[i:i + 1]) for i in range(len(y))])
    else:
        u_hat = observe(bench, got.y, u_hat0)
    return got.y.astype(np.float32), u_hat.astype(np.float32), {"spec": spec.describe(), **got.resolved}


# a loop's sensor states its noise and ADC range against the benchmark's open-loop family, not
# the loop's own signal (a stabilised loop's y decays below the noise floor): these instances
FAMILY_REFERENCE = {"n": 40, "seed": 41}


@lru_cache(maxsize=8)
def family_reference(name: str) -> tuple[float, float, float]:
    """(rms, lo, hi) of the benchmark's open-loop measurements (FAMILY_REFERENCE's instances,
    frames 1..): what a loop's `LiveSensor` resolves SNR and ADC range against."""
    fam = generate(name, FAMILY_REFERENCE["n"], seed=FAMILY_REFERENCE["seed"], progress=False).y[:, 1:, 0]
    fam = fam.astype(np.float64)
    return float(np.sqrt(np.mean(fam**2))), float(fam.min()), float(fam.max())


def live_sensor(spec: SensorSpec, name: str, seed: int) -> LiveSensor:
    """The loop sensor of `spec` for benchmark `name`, against its family's reference."""
    return LiveSensor(spec, *family_reference(name), seed=seed)


# closed-loop datasets (issue 21): how far the initial states are scaled down (log-uniform over
# this many decades: a stabilised loop decays through them) and the probing input's size
# relative to the state feedback's initial |U|
CLOSED_LOOP_DECADES = 2.5
# (`neural`: none by default, the loop's own states; a probe of fixed size would outgrow a loop
# that decays over its long horizon)
CLOSED_LOOP_EXCITATION = {"pde": 0.3, "neural": 0.0, "open": 1.0}


def _teacher_labels(teacher, start: np.ndarray, y: np.ndarray, held: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """[n, window, nx]: the `teacher` benchmark's observer from `start` [n, nx] at each window's
    first frame (its time: offset frames into the loop) over the window's measurements y
    [n, window, M] and held inputs [n, window]."""
    from sim.simulate import StreamingObserver

    out = np.empty((len(start), y.shape[1], teacher.nx))
    for i in range(len(start)):  # each window at its own time: one stream apiece
        stream = StreamingObserver(teacher, start[i][None, :, None], y0=y[i, 0][None])
        stream.n = int(offset[i]) * teacher.steps_per_frame
        out[i, 0] = start[i]
        for k in range(1, y.shape[1]):
            out[i, k] = stream.step(y[i, k][None], held[i, k][None, None])[0, :, 0]
    return out


def excitation_signal(rng, n: int, t: np.ndarray, horizon: float, scale: np.ndarray) -> np.ndarray:
    """Smooth random inputs [n, len(t)]: four sines per instance, 0.5 to 8 cycles per horizon,
    random phases, N(0, 1/4) amplitudes, times `scale` [n]."""
    f = rng.uniform(0.5, 8.0, (n, 4)) / horizon
    phase = rng.uniform(0, 2 * np.pi, (n, 4))
    amp = 0.5 * rng.standard_normal((n, 4))
    return scale[:, None] * np.einsum("nj,njt->nt", amp, np.sin(2 * np.pi * f[:, :, None] * t[None, None] + phase[:, :, None]))


def generate_closed_loop(name: str, n: int, seed: int, feedback: str = "pde", ic: str = "paper",
                         variant: str = "design", excitation: float | None = None, neural=None,
                         teacher: dict | None = None, sensor: SensorSpec | None = None) -> Dataset:
    """Training data with the input channel: n instances of the benchmark's horizon under the
    PDE-observer state feedback plus a probing input (`feedback` "pde"), under the feedback of
    the `neural` observer (`neural`: the states a neural loop visits where its own errors have
    taken it, DAgger's on-policy data: each instance is a window of the benchmark's horizon at a
    random offset into a loop of the closed-loop horizon, its start time in `t_start` where the
    observer is time-varying), or under the probing input alone
    (`open`: inputs the observer did not cause), initial states scaled by
    10^U(-CLOSED_LOOP_DECADES, 0); labels: the PDE observer given the applied input (at frame
    rate, as the daemon's; a window's first label is where the PDE observer had got to);
    `inputs[:, k]`: the input held over [t_{k-1}, t_k).

    `teacher` (with `neural`: parameter overrides, e.g. rd-pt's {"freeze": 0.5}): DAgger's
    corrective labels.  Each window's labels start at the neural estimate of its first frame,
    where the model's own errors took it, and follow the PDE observer of those parameters over
    the window's measurements: how a certified observer returns from there.  (The PDE observer
    itself is exact late in a loop, so its windows never show a return; rd-pt's own gain,
    frozen at 0.7 T, kicks an error 15-fold in one frame, the gain frozen at 0.5 T shrinks it
    to a fifth, without a kick.)

    `sensor`: the loop measures through it (`live_sensor`: noise and ADC range against the
    open-loop family, its own stream from `seed`; no lost frames): `y` as delivered, the feedback
    and the labels the PDE observer on that y, `u` the true state (`observer-train fit --label
    truth`)."""
    from sim.closed_loop import simulate_loop

    if n < 1:
        raise ValueError(f"--n must be at least 1, got {n}")
    if feedback not in CLOSED_LOOP_EXCITATION:
        raise ValueError(f"--control must be one of {', '.join(CLOSED_LOOP_EXCITATION)}, got {feedback!r}")
    if ic not in IC_FAMILIES:
        raise ValueError(f"unknown initial-condition family {ic!r} (choose from {', '.join(IC_FAMILIES)})")
    if teacher and feedback != "neural":
        raise ValueError("--teacher goes with --control neural (it labels a neural loop's windows)")
    bench = make_benchmark(name, variant)
    if not bench.input_names:
        raise ValueError(f"{name} has no actuated input (closed-loop data: {', '.join(b for b, c in BENCHMARKS.items() if c.input_names)})")
    rng = np.random.default_rng(seed)
    u0 = bench.sample_initial_state(rng, n, ic) * 10 ** rng.uniform(-CLOSED_LOOP_DECADES, 0, n)[:, None, None]
    a = CLOSED_LOOP_EXCITATION[feedback] if excitation is None else excitation
    t, window = bench.times, bench.n_frames + 1
    frames = bench.closed_loop_frames if feedback == "neural" else bench.n_frames
    t_loop = np.arange(frames + 1) * bench.h
    scale = a * np.abs(u0[:, :, 0] @ bench.control_row())
    probe = excitation_signal(rng, n, t_loop, t_loop[-1], scale)
    if sensor is not None and sensor.drop:
        raise ValueError("--sensor drop: not with --control (a loop holds a lost frame's last value: its dataset "
                         "could not say which frames were lost)")
    live = None if sensor is None else live_sensor(sensor, name, seed)
    loop = simulate_loop(bench, u0, feedback, frames, excitation=probe, observe=True, neural=neural, sensor=live)
    held = np.zeros((n, frames + 1))  # inputs[:, k]: held over [t_{k-1}, t_k)
    held[:, 1:] = loop.inputs[:, :-1]
    # a window ends before its loop diverged (simulate_loop stops an instance there: its later
    # frames are zeros and NaN); a growing window is kept, on-policy data of a failing loop
    end = np.where(loop.diverged_at < 0, frames + 1, loop.diverged_at)
    if (end < window).any():
        raise ValueError(f"--control neural: the loop diverged within {window} frames on {int((end < window).sum())} "
                         f"of {n} instances (not a stabilising observer: fit it on --control pde data first)")
    offset = rng.integers(0, end + 1 - window)
    pick = (offset[:, None] + np.arange(window))[:, :, None]

    def cut(a):  # [n, frames + 1, ...] -> each instance's window [n, window, ...]
        return np.take_along_axis(a, pick.reshape(n, window, *([1] * (a.ndim - 2))), axis=1)
    if teacher:
        labels = _teacher_labels(make_benchmark(name, variant, **teacher), cut(loop.estimates)[:, 0], cut(loop.y),
                                 cut(held), offset)
        labelled_by = (f"the PDE observer with {', '.join(f'{k}={v:g}' for k, v in teacher.items())}, from the neural "
                       "estimate at each window's first frame, given the applied input")
    else:
        labels, labelled_by = cut(loop.pde_estimates), "PDE observer at frame rate, given the applied input"
    meta = {
        **_meta(bench, name, variant, seed, ic, n, False, None),
        "input_names": list(bench.input_names), "source": "closed-loop",
        "closed_loop": {"feedback": feedback, "excitation": a, "amplitude_decades": CLOSED_LOOP_DECADES,
                        "control_damping": bench.control_damping,
                        "labels": labelled_by, "loop_frames": frames,
                        # which neural loop the data is from (an observer object may not say)
                        **({"model": getattr(neural, "name", None)} if feedback == "neural" else {})},
    }
    if live is not None:
        meta["sensor"] = {"spec": sensor.describe(), "sigma": [live.sigma],
                          "reference": f"open-loop family ({FAMILY_REFERENCE['n']} instances, seed "
                                       f"{FAMILY_REFERENCE['seed']})"}
    return Dataset(bench.x.astype(np.float64), t.astype(np.float64), cut(loop.u)[..., None].astype(np.float32),
                   labels[..., None].astype(np.float32), cut(loop.y).astype(np.float32), meta, {},
                   cut(held)[..., None].astype(np.float32), None,
                   # a time-varying observer's window keeps its time: the dataset's t_start
                   (offset * bench.h).astype(np.float64) if feedback == "neural" and bench.time_varying else None)

