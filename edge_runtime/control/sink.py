"""The closed loop at the edge (issue 21): the state feedback as a sink of the daemon.

`ControlSink` (`edge-observer run --control`): after each published estimate, U = gain . u_hat
(the model's `control_gain` metadata: the discretised backstepping kernel row, so nothing
from sim is needed), saturated at `--u-max`, put on `<prefix>/<plant>/u` with the estimate's
seq and t.  A coefficient-conditioned model whose benchmark has a law of the plant's own
coefficients (`Benchmark.coefficient_law`: arz-var's ramp meter, whose U is the road's
outlet-speed target) takes U from that law instead (`CoefficientLaws`).  It follows the publisher in the sink list, so with `--shadow` it acts on the
published estimate: the PDE observer's while the neural one is out of range.  A non-finite U
is never sent (counted).  Each U sent is handed to the sinks after it (`command`): Rerun draws
the commanded U even where a plant's frame carries no input (a metered road's).  Worker thread
only, like every sink.
(The observers sim's loops step, `LoopObserver` and `RoadObserver`, are in
edge_runtime.control.loop_observers.)
"""
from __future__ import annotations

import collections
import math

import numpy as np

import sim
from sim.base import hook
from edge_runtime.wire.keys import KeySpace
from edge_runtime.core.model import ModelInfo
from edge_runtime.wire.protocol import ENCODING as FRAME_ENCODING, encode_frame
from edge_runtime.core.sinks import SinkBase

LAWS_KEPT = 10_000  # plants whose laws the sink keeps (least recently used go first)


def coefficient_law_of(info: ModelInfo):
    """The benchmark's law of a plant's coefficients that gives this model's U
    (`Benchmark.coefficient_law`), or None: a recurrent model conditioned on exactly the
    coefficients of a benchmark that has one (arz-var's road models)."""
    cls = sim.BENCHMARKS.get(info.benchmark)
    law = getattr(cls, "coefficient_law", None)
    if law is None or info.kind != "recurrent" or info.coeff_names != list(cls.coeff_names):
        return None
    return hook(law)


def control_problem(info: ModelInfo) -> str | None:
    """Why `--control` cannot run with this model, or None."""
    if coefficient_law_of(info) is not None:
        return None
    if not info.input_names or info.control_gain is None:
        return (f"{info.path.name} is not a closed-loop model (no inputs / control_gain in its metadata): "
                "the closed loop needs one, e.g. rd-exp-recurrent-control, or a model conditioned on coefficients "
                "whose benchmark has a law of them (arz-var-recurrent)")
    return None


class CoefficientLaws:
    """Each plant's law from its own coefficients (`Benchmark.coefficient_law`): built when the
    plant's coefficients are first seen or change (arz-var's ramp meter: about 6 ms of numpy,
    once per road, not per frame)."""

    def __init__(self, law_of):
        self.law_of = law_of  # coeffs [nx, P] -> law(estimate) -> U
        self.rows: collections.OrderedDict = collections.OrderedDict()  # plant -> (coefficient bytes, law)
        self.built = 0

    def target(self, plant: str, coeffs: np.ndarray, estimate: np.ndarray) -> float:
        key = np.asarray(coeffs, np.float64).tobytes()
        kept = self.rows.get(plant)
        if kept is None or kept[0] != key:
            kept = self.rows[plant] = (key, self.law_of(np.asarray(coeffs, np.float64)))
            self.built += 1
            while len(self.rows) > LAWS_KEPT:
                self.rows.popitem(last=False)
        self.rows.move_to_end(plant)
        return float(kept[1](estimate))


class ControlSink(SinkBase):
    status_key = "control"  # the daemon's status shows `status()` under this key

    def __init__(self, transport, keys: KeySpace, info: ModelInfo, u_max: float | None = None, coeffs_of=None,
                 max_age_s: float | None = None):
        """`coeffs_of(plant)`: the plant's coefficients in force ([nx, P], the daemon's
        `coeffs_of`), which a law of the plant's coefficients needs (`CoefficientLaws`).
        `max_age_s`: no U from an estimate whose measurement arrived longer ago than this
        (`u_stale`: a loop that fell behind must not act on the past; None: no limit)."""
        self.max_age_s = max_age_s
        problem = control_problem(info)
        if problem:
            raise ValueError(problem)
        self.transport, self.keys, self.u_max = transport, keys, u_max
        law_of = coefficient_law_of(info)
        self.laws = None if law_of is None else CoefficientLaws(law_of)
        self.coeffs_of = coeffs_of  # else the daemon's, given at `attached`
        self.gain = None if self.laws is not None else np.asarray(info.control_gain, np.float64)
        self.counters = collections.Counter()

    def attached(self, daemon) -> None:
        if self.coeffs_of is None:
            self.coeffs_of = daemon.coeffs_of

    def _u(self, plant, estimate) -> float:
        if self.laws is not None:
            coeffs = None if self.coeffs_of is None else self.coeffs_of(plant)
            if coeffs is None:  # not reachable through a daemon: an estimate needs them
                return float("nan")
            return self.laws.target(plant, coeffs, estimate)
        return float(self.gain @ np.asarray(estimate, np.float64).reshape(len(self.gain), -1)[:, 0])

    def estimate(self, plant, seq, t, estimate, latency_s, flags=0):
        if self.max_age_s is not None and latency_s > self.max_age_s:
            self.counters["u_stale"] += 1
            return None
        u = self._u(plant, estimate)
        if not math.isfinite(u):
            self.counters["non_finite"] += 1
            return
        if self.u_max is not None and abs(u) > self.u_max:
            self.counters["saturated"] += 1
            u = math.copysign(self.u_max, u)
        self.transport.put(self.keys.key(plant, "u"), encode_frame(seq, t, [u]), FRAME_ENCODING)
        self.counters["published"] += 1
        return [u]  # the daemon tells the sinks after this one (Sink.command)

    def status(self) -> dict:
        return {"u_max": self.u_max, "max_age_s": self.max_age_s,
                **{k: self.counters[k] for k in ("published", "saturated", "non_finite", "u_stale")},
                **({"laws_built": self.laws.built} if self.laws is not None else {})}
