"""Closed-loop models as the observers of sim's own loops (issue 35: out of the control sink's
module), and the hook through which `observer-sim generate --control neural --model M` gets
one without sim importing the runtime.

`LoopObserver`: a closed-loop ONNX model stepped by `sim.closed_loop.simulate_loop` (its
`neural` feedback): `reset(n)`, `step(y [B, M], w [B, P]) -> [B, nx, S]`.  `RoadObserver`: a
road-conditioned model (arz-var) as the observer of the ramp-metered loop (`sim.arz_ramp`):
`start(u_hat0 [1, nx, S], coeffs [1, nx, P])`, `step(y [1, M]) -> [1, nx, S]`.  `load(model,
benchmark)`: the one for a loop of `benchmark`, registered under the entry-point group
`edge_observer.loop_observers` (pyproject.toml), which sim's command looks up: sim stays below
the runtime, and the loop runs the file as the daemon does (the runtime's own runner).
"""
from __future__ import annotations

import numpy as np

import sim
from edge_runtime.control.sink import coefficient_law_of, control_problem
from edge_runtime.core.model import ModelInfo, read_model
from edge_runtime.core.observers import RecurrentOnnx
from edge_runtime.core.runner import OnnxRunner


def load(model: str, benchmark: str):
    """The neural observer of a `benchmark` loop from the model file or shipped name `model`
    (ValueError, one line, when the model is not one for it)."""
    info = read_model(model)
    want = sim.BENCHMARKS[benchmark].loop_model_benchmark() if benchmark in sim.BENCHMARKS else benchmark
    if info.benchmark != want:
        article = "an" if want[:1] in "aeiou" else "a"
        raise ValueError(f"--model {model}: a {info.benchmark} model; the {benchmark} loop takes {article} {want} model")
    # a model whose U is a law of its plant's coefficients steps as the daemon's own observer
    return RoadObserver(info) if coefficient_law_of(info) is not None else LoopObserver(info)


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
    the metered flow reaches it through the measurement (y_out), so it takes no input channel.
    It is the daemon's own observer (`observers.RecurrentOnnx`), one road.

    `anchored` (default; the daemon's `--anchor`): each step is anchored at the road's
    equilibrium, u_{k+1} = G(u_k, y, c) + u* - G(u*, y*, c), so that the equilibrium is a fixed
    point, as it is of the PDE observer.  A loop drives the road to its equilibrium, where the
    model's small bias there (about 1e-3 of the field) would be all the feedback sees; anchored,
    the loop ends 5-150x lower (docs/closed-loop.md)."""

    def __init__(self, info: ModelInfo, threads: int = 1, anchored: bool = True):
        if coefficient_law_of(info) is None:
            raise ValueError(f"{info.path.name}: the ramp-metered loop needs a recurrent model conditioned on the "
                             "road's rho_star, v_star, tau (arz-var)")
        self.info, self.name = info, info.path.name
        self.observer = RecurrentOnnx(info, OnnxRunner(info, threads=threads), anchored)

    def start(self, u_hat0: np.ndarray, coeffs: np.ndarray) -> None:
        """u_hat0 [1, nx, 2]: the road's equilibrium (where its loop starts its estimate); coeffs
        [1, nx, 3] (rho*, v*, tau along x)."""
        self.observer.reset(np.asarray(u_hat0, np.float32)[0])
        self.observer.set_coeffs(np.asarray(coeffs)[0])

    def step(self, y: np.ndarray) -> np.ndarray:
        return self.observer.push(np.asarray(y, np.float32)[0])[0][None].astype(np.float64)
