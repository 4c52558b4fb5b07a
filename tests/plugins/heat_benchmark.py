"""An out-of-tree benchmark, as another package would ship it: the heat equation with a
boundary-injection observer.  Nothing in sim/, train/, export/ or edge_runtime/ knows it.

    u_t = u_xx,  u(0) = 0,  u_x(1) = 0,  y = u(1)
    u_hat_t = u_hat_xx + b (y - u_hat(1)),  b = L at the last node (output injection)

The error obeys the same heat equation plus a damping injection, so it decays (test).

`HeatLoop` closes a loop: a reaction term makes the plant unstable (lam = 4 > (pi/2)^2, the
first mode grows as e^{1.5 t}) and its right boundary is actuated, u_x(1) = U, with the output
feedback U = -k u(1) (`control_row`: the Robin condition u_x(1) = -k u(1) moves the first
mode to about -3/s at k = 5).  `edge-observer plant --benchmark toy-heat-loop` runs it against
a daemon's `--control`, through the hooks of `sim.base.Benchmark` it inherits unchanged.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.base import ParabolicBenchmark


@dataclass(frozen=True)
class HeatParams:
    T: float = 0.2
    nx: int = 33
    n_frames: int = 40
    steps_per_frame: int = 2
    gain: float = 200.0


class Heat(ParabolicBenchmark):
    name = "toy-heat"
    scheme = "implicit Euler, ghost node at x=1"
    params_class = HeatParams

    def __init__(self, variant: str = "design", **overrides):
        params = self.params_class(**overrides)
        self._setup(variant, ("design",), params, unknown=slice(1, params.nx))
        self._build_propagators(lambda n: 1.0)

    def params_dict(self) -> dict:
        return asdict(self.p)

    def plant_operator(self) -> np.ndarray:
        m, c = self.p.nx - 1, 1.0 / self.dx**2
        a = np.diag(np.full(m, -2 * c)) + np.diag(np.full(m - 1, c), 1) + np.diag(np.full(m - 1, c), -1)
        a[-1, -2] = 2 * c
        return a

    def measurement_row(self) -> np.ndarray:
        row = np.zeros(self.p.nx - 1)
        row[-1] = 1.0
        return row

    def observer_gain(self, t: float = 0.0) -> np.ndarray:
        b = np.zeros(self.p.nx - 1)
        b[-1] = self.p.gain
        return b

    def sample_initial_state(self, rng, n, ic):
        k = np.arange(1, 5)
        amp = rng.uniform(-1, 1, (n, len(k))) * (5.0 / k)
        return (amp @ np.sin(np.outer((k - 0.5) * np.pi, self.x)))[:, :, None]

    def sample_initial_estimate(self, rng, n):
        return self.sample_initial_state(rng, n, "paper")


@dataclass(frozen=True)
class HeatLoopParams(HeatParams):
    lam: float = 4.0  # the reaction: above (pi/2)^2, unstable without its input
    k: float = 5.0  # the output feedback's gain
    gain: float = 1000.0  # the observer's injection (it must outrun the reaction)


class HeatLoop(Heat):
    name = "toy-heat-loop"
    params_class = HeatLoopParams
    input_names = ("U",)  # Neumann actuation u_x(1) = U
    closed_loop_horizon = 1.0

    def plant_operator(self) -> np.ndarray:
        return super().plant_operator() + self.p.lam * np.eye(self.p.nx - 1)

    def reaction(self) -> np.ndarray:
        return np.full(self.p.nx, self.p.lam)

    def input_matrix(self) -> np.ndarray:
        e = np.zeros((self.p.nx - 1, 1))
        e[-1, 0] = 2.0 / self.dx  # the ghost node u_{N+1} = u_{N-1} + 2 dx U
        return e

    def control_row(self, damping: float | None = None) -> np.ndarray:
        row = np.zeros(self.p.nx)
        row[-1] = -self.p.k  # U = -k u(1)
        return row
