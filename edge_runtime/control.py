"""The closed loop at the edge (issue 21): the state feedback as a sink of the daemon, and a
closed-loop model as the observer of `sim.closed_loop`.

`ControlSink` (`edge-observer run --control`): after each published estimate, U = gain . u_hat
(the model's `control_gain` metadata: the discretised backstepping kernel row, so nothing
from sim is needed), saturated at `--u-max`, put on `<prefix>/<plant>/u` with the estimate's
seq and t.  It follows the publisher in the sink list, so with `--shadow` it acts on the
published estimate: the PDE observer's while the neural one is out of range.  A non-finite U
is never sent (counted).  Worker thread only, like every sink.

`LoopObserver`: a closed-loop ONNX model stepped by `sim.closed_loop.simulate_loop` (its
`neural` feedback): `reset(n)`, `step(y [B, M], w [B, P]) -> [B, nx, S]`.  `RoadObserver`: a
road-conditioned model (arz-var) as the observer of the ramp-metered loop (`sim.arz_ramp`):
`start(u_hat0 [1, nx, S], coeffs [1, nx, P])`, `step(y [1, M]) -> [1, nx, S]`.
"""
from __future__ import annotations

import collections
import math

import numpy as np

from edge_runtime.keys import KeySpace
from edge_runtime.model import ModelInfo
from edge_runtime.protocol import encode_frame
from edge_runtime.runner import OnnxRunner
from edge_runtime.sinks import SinkBase


def control_problem(info: ModelInfo) -> str | None:
    """Why `--control` cannot run with this model, or None."""
    if not info.input_names or info.control_gain is None:
        return (f"{info.path.name} is not a closed-loop model (no inputs / control_gain in its metadata): "
                "the closed loop needs one, e.g. rd-exp-recurrent-control")
    return None


class ControlSink(SinkBase):
    status_key = "control"  # the daemon's status shows `status()` under this key

    def __init__(self, transport, keys: KeySpace, info: ModelInfo, u_max: float | None = None):
        problem = control_problem(info)
        if problem:
            raise ValueError(problem)
        self.transport, self.keys, self.u_max = transport, keys, u_max
        self.gain = np.asarray(info.control_gain, np.float64)
        self.counters = collections.Counter()

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        u = float(self.gain @ np.asarray(estimate, np.float64).reshape(len(self.gain), -1)[:, 0])
        if not math.isfinite(u):
            self.counters["non_finite"] += 1
            return
        if self.u_max is not None and abs(u) > self.u_max:
            self.counters["saturated"] += 1
            u = math.copysign(self.u_max, u)
        self.transport.put(self.keys.key(plant, "u"), encode_frame(seq, t, [u]))
        self.counters["published"] += 1

    def status(self) -> dict:
        return {"u_max": self.u_max, **{k: self.counters[k] for k in ("published", "saturated", "non_finite")}}


class LoopObserver:
    """A closed-loop model as `simulate_loop`'s neural observer (one batched runner)."""

    def __init__(self, info: ModelInfo, threads: int = 1):
        problem = control_problem(info)
        if problem:
            raise ValueError(problem)
        self.info, self.runner = info, OnnxRunner(info, threads=threads)
        self.state, self.frame = None, 0
        self.name = info.path.name

    def reset(self, n: int) -> None:
        self.state = np.repeat(self.info.initial_estimate()[None], n, axis=0)
        self.frame = 0

    def step(self, y: np.ndarray, w: np.ndarray) -> np.ndarray:
        values = np.concatenate([np.asarray(y, np.float32), np.asarray(w, np.float32)], axis=-1)
        self.state = self.runner.step(self.state, values, self.frame * self.info.h)
        self.frame += 1
        return self.state.astype(np.float64)


class RoadObserver:
    """A model conditioned on a road's constants (arz-var) as `sim.arz_ramp`'s neural observer:
    the metered flow reaches it through the measurement (y_out), so it takes no input channel."""

    def __init__(self, info: ModelInfo, threads: int = 1):
        if info.kind != "recurrent" or info.coeff_names != ["rho_star", "v_star", "tau"]:
            raise ValueError(f"{info.path.name}: the ramp-metered loop needs a recurrent model conditioned on the "
                             "road's rho_star, v_star, tau (arz-var)")
        self.info, self.runner, self.name = info, OnnxRunner(info, threads=threads), info.path.name
        self.state = self.coeffs = None
        self.frame = 0

    def start(self, u_hat0: np.ndarray, coeffs: np.ndarray) -> None:
        self.state = np.asarray(u_hat0, np.float32).copy()
        self.coeffs, self.frame = np.asarray(coeffs, np.float32), 0

    def step(self, y: np.ndarray) -> np.ndarray:
        self.state = self.runner.step(self.state, np.asarray(y, np.float32), self.frame * self.info.h, self.coeffs)
        self.frame += 1
        return self.state.astype(np.float64)
