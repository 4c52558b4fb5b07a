"""`edge-observer replay`: publish one dataset instance as a sensor would."""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import numpy as np

from edge_runtime.wire.keys import KeySpace
from edge_runtime.wire.protocol import ENCODING as FRAME_ENCODING, COEFF_HEAD_START_S, encode_frame
from sim import BENCHMARKS, make_benchmark
from sim.base import hook
from sim.simulate import simulate

MIN_RATE, MAX_RATE = 1e-3, 1e6  # frames per second: one frame per 1000 s at the slowest
F32_MAX = float(np.finfo(np.float32).max)


class Faults(NamedTuple):
    """Fault injection for run-time assurance studies."""

    scale: float = 1.0  # measurements and truth times this (an operating point outside the training range)
    bias: float = 0.0  # added to the measurements
    stuck_after: int | None = None  # from frame K on, the sensor repeats frame K's measurement

    def measurement(self, y_of, k: int) -> np.ndarray:
        """The measurement the faulty sensor reports at frame k; `y_of(k)` is the true one."""
        k_src = min(k, self.stuck_after) if self.stuck_after else k
        return self.scale * np.asarray(y_of(k_src), dtype=np.float64) + self.bias


def check_replay(dataset, instance: int, rate: float | None, noise: float, drop: float, faults: "Faults",
                 truth: bool = False) -> None:
    """ValueError (one line, naming the flag) for a replay that makes no sense: an instance
    not in the file, a rate that would never finish, a stuck sensor past the end, or faults
    whose values a float32 frame cannot hold (they would go out as Inf)."""
    if not 0 <= instance < dataset.n:
        raise ValueError(f"--instance {instance} is out of range: the file holds {dataset.n} instances")
    if not 0 <= drop < 1 or not 0 <= noise < math.inf:
        raise ValueError("--drop must be in [0, 1) and --noise a finite number >= 0")
    if rate is not None and not MIN_RATE <= rate <= MAX_RATE:
        raise ValueError(f"--rate {rate:g} must be in [{MIN_RATE:g}, {MAX_RATE:g}] frames per second")
    frames = len(dataset.t) - 1
    if faults.stuck_after is not None and not 1 <= faults.stuck_after <= frames:
        raise ValueError(f"--stuck-after {faults.stuck_after} is past the instance's {frames} frames")
    with np.errstate(all="ignore"):  # the check itself must not warn: it reports
        y_all = faults.scale * dataset.y[instance, 1:].astype(np.float64) + faults.bias
        peak = float(np.max(np.abs(y_all))) + 6.0 * noise
        truth_peak = abs(faults.scale) * float(np.max(np.abs(dataset.u[instance]))) if truth else 0.0
    if not (peak <= F32_MAX and truth_peak <= F32_MAX):
        raise ValueError(f"--scale {faults.scale:g} / --bias {faults.bias:g} / --noise {noise:g} make values of "
                         f"{max(peak, truth_peak):.3g}, beyond what a float32 frame holds ({F32_MAX:.3g})")


def drifted(dataset, instance: int, rate: float, seed: int = 0, every: int = 1):
    """The instance again with its coefficients drifting from their own values at `rate`
    (relative change per sqrt(second), the benchmark's `drift_path`: rd-var's lam), plant and
    exact-gain observer re-simulated from the same initial states: a dataset of one instance
    whose `coeffs` are [1, K+1, nx, P]."""


    if getattr(dataset, "coeffs", None) is None:
        raise ValueError(f"--drift: {dataset.benchmark} data have no coefficients to drift")
    cls = BENCHMARKS.get(dataset.benchmark)
    if getattr(cls, "drift_path", None) is None:  # arz-var: a road's constants, no drift model
        have = ", ".join(n for n, b in BENCHMARKS.items() if b.drift_path is not None)
        raise ValueError(f"--drift: {dataset.benchmark}'s coefficients have no drift model (those of {have} have)")
    if not 0 < rate < 100:
        raise ValueError(f"--drift {rate:g} must be in (0, 100) (relative change per sqrt(second))")
    c0 = dataset.coeffs[instance] if dataset.coeffs.ndim == 3 else dataset.coeffs[instance, 0]
    path = hook(cls.drift_path)(c0, np.random.default_rng(seed), rate, len(dataset.t) - 1, dataset.h, every)  # [K+1, nx, P]
    bench = make_benchmark(dataset.benchmark, dataset.meta["variant"],
                           **{n: path[None, :, :, i] for i, n in enumerate(cls.coeff_names)})
    traj = simulate(bench, dataset.u[instance:instance + 1, 0].astype(np.float64),
                    dataset.u_hat[instance:instance + 1, 0].astype(np.float64))
    return dataclasses.replace(dataset, u=traj.u.astype(np.float32), u_hat=traj.u_hat.astype(np.float32),
                               y=traj.y.astype(np.float32), coeffs=path[None],
                               params={}, meta=dict(dataset.meta, n=1, drift=rate))


def replay(transport, dataset, instance: int, plant: str, prefix: str = "edge-observer", rate: float | None = None,
           truth: bool = False, noise: float = 0.0, drop: float = 0.0, seed: int = 0, wait: float = 10.0,
           start_seq: int = 1, faults: Faults = Faults(), coeffs_every: int | None = None) -> dict:
    """Frames 1..K of one instance: y on <prefix>/<plant>/y (seq = start_seq + k - 1, t = k h),
    optionally the true state on <prefix>/<plant>/truth, at `rate` Hz (default 1/h), with
    `faults` applied (the truth is scaled too: it is the plant at that operating point).

    A dataset with coefficients (rd-var) also sends them on <prefix>/<plant>/coeffs, before the
    frame whose step they govern: the coefficients of frame k - 1 before y_k (the plant held
    them over that interval).  Constant ones go once, before frame 1; drifting ones
    ([N, K+1, nx, P]) before every frame, or every `coeffs_every` frames (a slower parameter
    feed: the observer keeps the last ones in between)."""
    check_replay(dataset, instance, rate, noise, drop, faults, truth)
    rng = np.random.default_rng(seed)
    rate = rate or 1.0 / dataset.h
    keys = KeySpace(prefix)
    key_y, key_truth = keys.key(plant, "y"), keys.key(plant, "truth")
    if not transport.wait_matched(key_y, wait):
        raise ConnectionError(f"no daemon subscribed to {key_y} within {wait:g} s")
    if truth:
        transport.wait_matched(key_truth, 1.0)
    coeffs = getattr(dataset, "coeffs", None)
    if coeffs is not None:
        coeffs = coeffs[instance] if coeffs.ndim == 4 else coeffs[instance][None]  # [K+1 or 1, nx, P]
        key_coeffs = keys.key(plant, "coeffs")
        transport.wait_matched(key_coeffs, 1.0)
    every = coeffs_every or 1
    sent = dropped = coeff_frames = 0
    start = time.perf_counter()
    for k in range(1, len(dataset.t)):
        due = start + (k - 1) / rate
        while (delay := due - time.perf_counter()) > 0:
            time.sleep(min(delay, 0.002) if delay > 0.002 else 0)
        seq, t = start_seq + k - 1, float(dataset.t[k])
        if coeffs is not None and (k == 1 or (len(coeffs) > 1 and (k - 1) % every == 0)):
            transport.put(key_coeffs, encode_frame(seq, float(dataset.t[k - 1]), coeffs[min(k - 1, len(coeffs) - 1)]),
                          FRAME_ENCODING)
            coeff_frames += 1
            if k == 1:
                time.sleep(COEFF_HEAD_START_S)
                start += COEFF_HEAD_START_S
        if truth:
            transport.put(key_truth, encode_frame(seq, t, faults.scale * dataset.u[instance, k]), FRAME_ENCODING)
        if drop and rng.random() < drop:
            dropped += 1
            continue
        y = faults.measurement(lambda j: dataset.y[instance, j], k)
        if noise:
            y = y + noise * rng.standard_normal(y.shape)
        transport.put(key_y, encode_frame(seq, t, y), FRAME_ENCODING)
        sent += 1
    return {"sent": sent, "dropped": dropped, "seconds": time.perf_counter() - start,
            **({"coeff_frames": coeff_frames} if coeffs is not None else {})}
