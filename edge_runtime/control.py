"""The closed loop at the edge (issue 21): the state feedback as a sink of the daemon, and a
closed-loop model as the observer of `sim.closed_loop`.

`ControlSink` (`edge-observer run --control`): after each published estimate, U = gain . u_hat
(the model's `control_gain` metadata: the discretised backstepping kernel row, so nothing
from sim is needed), saturated at `--u-max`, put on `<prefix>/<plant>/u` with the estimate's
seq and t.  A road model's (arz-var) U is the road's outlet-speed target v~_L, by the ramp
meter's law of the road's own constants (`RoadLaw`; the meter turns it into a flow locally).  It follows the publisher in the sink list, so with `--shadow` it acts on the
published estimate: the PDE observer's while the neural one is out of range.  A non-finite U
is never sent (counted).  Each U sent is handed to the sinks after it (`command`): Rerun draws
the commanded U even where a plant's frame carries no input (a metered road's).  Worker thread
only, like every sink.
(The observers sim's loops step, `LoopObserver` and `RoadObserver`, are in
edge_runtime.loop_observers.)
"""
from __future__ import annotations

import collections
import math

import numpy as np

from edge_runtime.keys import KeySpace
from edge_runtime.model import ModelInfo
from edge_runtime.protocol import encode_frame
from edge_runtime.sinks import SinkBase
from sim.arz_var import ArzVar


ROAD_COEFFS = list(ArzVar.coeff_names)  # a road-conditioned model's (arz-var): the ramp meter's law
ROAD_LAWS_KEPT = 10_000  # plants whose law rows the sink keeps (least recently used go first)


def is_road_model(info: ModelInfo) -> bool:
    return info.kind == "recurrent" and info.coeff_names == ROAD_COEFFS


def control_problem(info: ModelInfo) -> str | None:
    """Why `--control` cannot run with this model, or None."""
    if is_road_model(info):
        return None
    if not info.input_names or info.control_gain is None:
        return (f"{info.path.name} is not a closed-loop model (no inputs / control_gain in its metadata): "
                "the closed loop needs one, e.g. rd-exp-recurrent-control, or a road model (arz-var-recurrent)")
    return None


class RoadLaw:
    """The ramp meter's minimum-time law (`sim.arz_ramp.MinimumTimeLaw`) for each road, from
    the road's own constants: v~_L = k_rho . (rho - rho*) + k_v . (v - v*).  A road's row is
    built when its constants are first seen or change (about 6 ms of numpy: once per road, not
    per frame)."""

    def __init__(self):
        self.rows: collections.OrderedDict = collections.OrderedDict()  # plant -> (constants bytes, law)
        self.built = 0

    def target(self, plant: str, coeffs: np.ndarray, estimate: np.ndarray) -> float:
        from sim.arz_ramp import MinimumTimeLaw, RampMeteredArz

        key = np.asarray(coeffs, np.float64).tobytes()
        kept = self.rows.get(plant)
        if kept is None or kept[0] != key:
            c = np.asarray(coeffs, np.float64).reshape(-1, len(ROAD_COEFFS))[0]
            road = RampMeteredArz(**{n: c[i:i + 1] for i, n in enumerate(ROAD_COEFFS)})
            kept = self.rows[plant] = (key, MinimumTimeLaw(road))
            self.built += 1
            while len(self.rows) > ROAD_LAWS_KEPT:
                self.rows.popitem(last=False)
        self.rows.move_to_end(plant)
        law = kept[1]
        return float(law.outlet_speed(np.asarray(estimate, np.float64).reshape(1, law.bench.nx, 2))[0])


class ControlSink(SinkBase):
    status_key = "control"  # the daemon's status shows `status()` under this key

    def __init__(self, transport, keys: KeySpace, info: ModelInfo, u_max: float | None = None, coeffs_of=None,
                 max_age_s: float | None = None):
        """`coeffs_of(plant)`: the plant's coefficients in force ([nx, P], the daemon's
        `coeffs_of`), which a road model's law needs (its U is the road's outlet-speed target).
        `max_age_s`: no U from an estimate whose measurement arrived longer ago than this
        (`u_stale`: a loop that fell behind must not act on the past; None: no limit)."""
        self.max_age_s = max_age_s
        problem = control_problem(info)
        if problem:
            raise ValueError(problem)
        self.transport, self.keys, self.u_max = transport, keys, u_max
        self.road_law = RoadLaw() if is_road_model(info) else None
        self.coeffs_of = coeffs_of  # else the daemon's, given at `attached`
        self.gain = None if self.road_law is not None else np.asarray(info.control_gain, np.float64)
        self.counters = collections.Counter()

    def attached(self, daemon) -> None:
        if self.coeffs_of is None:
            self.coeffs_of = daemon.coeffs_of

    def _u(self, plant, estimate) -> float:
        if self.road_law is not None:
            coeffs = None if self.coeffs_of is None else self.coeffs_of(plant)
            if coeffs is None:  # not reachable through a daemon: an estimate needs them
                return float("nan")
            return self.road_law.target(plant, coeffs, estimate)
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
        self.transport.put(self.keys.key(plant, "u"), encode_frame(seq, t, [u]))
        self.counters["published"] += 1
        return [u]  # the daemon tells the sinks after this one (Sink.command)

    def status(self) -> dict:
        return {"u_max": self.u_max, "max_age_s": self.max_age_s,
                **{k: self.counters[k] for k in ("published", "saturated", "non_finite", "u_stale")},
                **({"laws_built": self.road_law.built} if self.road_law is not None else {})}
