"""`edge-observer replay`: publish one dataset instance as a sensor would."""
from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from edge_runtime.protocol import encode_frame


def wait_for_match(publisher, timeout: float) -> bool:
    """Block until some subscriber matches the publisher (the daemon is connected)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.01)
    return False


class Faults(NamedTuple):
    """Fault injection for run-time assurance studies."""

    scale: float = 1.0  # measurements and truth times this (an operating point outside the training range)
    bias: float = 0.0  # added to the measurements
    stuck_after: int | None = None  # from frame K on, the sensor repeats frame K's measurement

    def measurement(self, y_of, k: int) -> np.ndarray:
        """The measurement the faulty sensor reports at frame k; `y_of(k)` is the true one."""
        k_src = min(k, self.stuck_after) if self.stuck_after else k
        return self.scale * np.asarray(y_of(k_src), dtype=np.float64) + self.bias


def replay(session, dataset, instance: int, plant: str, prefix: str = "edge-observer", rate: float | None = None,
           truth: bool = False, noise: float = 0.0, drop: float = 0.0, seed: int = 0, wait: float = 10.0,
           start_seq: int = 1, faults: Faults = Faults()) -> dict:
    """Frames 1..K of one instance: y on <prefix>/<plant>/y (seq = start_seq + k - 1, t = k h),
    optionally the true state on <prefix>/<plant>/truth, at `rate` Hz (default 1/h), with
    `faults` applied (the truth is scaled too: it is the plant at that operating point)."""
    if not 0 <= instance < dataset.n:
        raise ValueError(f"--instance {instance} is out of range: the file holds {dataset.n} instances")
    if not 0 <= drop < 1 or noise < 0:
        raise ValueError("--drop must be in [0, 1) and --noise >= 0")
    rng = np.random.default_rng(seed)
    rate = rate or 1.0 / dataset.h
    pub_y = session.declare_publisher(f"{prefix}/{plant}/y")
    pub_truth = session.declare_publisher(f"{prefix}/{plant}/truth") if truth else None
    if not wait_for_match(pub_y, wait):
        raise ConnectionError(f"no daemon subscribed to {prefix}/{plant}/y within {wait:g} s")
    if pub_truth is not None:
        wait_for_match(pub_truth, 1.0)
    sent = dropped = 0
    start = time.perf_counter()
    for k in range(1, len(dataset.t)):
        due = start + (k - 1) / rate
        while (delay := due - time.perf_counter()) > 0:
            time.sleep(min(delay, 0.002) if delay > 0.002 else 0)
        seq, t = start_seq + k - 1, float(dataset.t[k])
        if pub_truth is not None:
            pub_truth.put(encode_frame(seq, t, faults.scale * dataset.u[instance, k]))
        if drop and rng.random() < drop:
            dropped += 1
            continue
        y = faults.measurement(lambda j: dataset.y[instance, j], k)
        if noise:
            y = y + noise * rng.standard_normal(y.shape)
        pub_y.put(encode_frame(seq, t, y))
        sent += 1
    return {"sent": sent, "dropped": dropped, "seconds": time.perf_counter() - start}
