"""An out-of-tree benchmark, as another package would ship it: the heat equation with a
boundary-injection observer.  Nothing in sim/, train/, export/ or edge_runtime/ knows it.

    u_t = u_xx,  u(0) = 0,  u_x(1) = 0,  y = u(1)
    u_hat_t = u_hat_xx + b (y - u_hat(1)),  b = L at the last node (output injection)

The error obeys the same heat equation plus a damping injection, so it decays (test).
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
        params = HeatParams(**overrides)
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
