"""rd-exp: reaction-diffusion plant with the exponentially convergent backstepping
observer (Smyshlyaev-Krstic 2005); spec section 1.

    u_t = eps u_xx + lam(x) u,  u(0) = 0,  u_x(1) = 0,  y = u(1)
    u_hat_t = eps u_hat_xx + lam u_hat + p1(x) (y - u_hat(1)),
    u_hat(0) = 0,  u_hat_x(1) = p10 (y - u_hat(1))   (variant "design"; "paper": 0)

Grid: nodes x_i = i dx; unknowns are nodes 1..N (u(0) = 0), the Neumann condition at
x = 1 enters through a ghost node.  Time: Crank-Nicolson with `damping_steps`
implicit-Euler steps first (Rannacher start-up), because the authors' white-noise
initial states excite grid modes that plain Crank-Nicolson never damps (its
amplification tends to -1 for stiff modes).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.base import ParabolicBenchmark
from sim.fields import sine_series

VARIANTS = ("design", "paper")


@dataclass(frozen=True)
class RdExpParams:
    eps: float = 1.0
    alpha: float = 4.0
    beta: float = 2.0
    T: float = 0.125
    nx: int = 101
    n_frames: int = 100
    steps_per_frame: int = 4  # dt = h/4: frames within 1e-3 of a 4x finer run
    damping_steps: int = 1
    gain_scale: float = 1.0  # 1: the design; 0: open loop; experiments only


def lam(p: RdExpParams, x: np.ndarray) -> np.ndarray:
    return 2 * p.eps * p.alpha**2 / np.cosh(p.alpha * x - p.beta) ** 2


def p1(p: RdExpParams, x: np.ndarray) -> np.ndarray:
    tb = np.tanh(p.beta)
    return (p.eps * p.alpha**2 * tb * (tb - np.tanh(p.beta - p.alpha * x))
            * np.exp((1 - x) * p.alpha * tb))


def p10(p: RdExpParams) -> float:
    return p.alpha * (np.tanh(p.beta) + np.tanh(p.alpha - p.beta))


class RdExp(ParabolicBenchmark):
    name = "rd-exp"
    input_names = ("U",)  # Neumann actuation u_x(1) = U (the observer: u_hat_x(1) = U + p10 (y - u_hat(1)))
    # the state feedback's target w_t = eps w_xx - c w: closed-loop rate c + eps pi^2 / 4 = 7.47
    # (with c = 2 the state feedback does not hold the closed-loop study's +20 % lam mismatch)
    # and the closed loop's default horizon (24 T: the PDE-observer loop settles at the observer's
    # rate, eps pi^2 / 4 = 2.47)
    control_damping = 5.0
    closed_loop_horizon = 3.0
    params_class = RdExpParams
    scheme = "Crank-Nicolson (implicit-Euler start-up), ghost node at x=1"

    def __init__(self, variant: str = "design", **overrides):
        params = RdExpParams(**overrides)
        self._setup(variant, VARIANTS, params, unknown=slice(1, params.nx))
        self._build_propagators(lambda n: 1.0 if n < self.p.damping_steps else 0.5)

    def params_dict(self) -> dict:
        return asdict(self.p)

    def plant_operator(self) -> np.ndarray:
        xs = self.x[1:]
        m = len(xs)
        c = self.p.eps / self.dx**2
        a = np.diag(-2 * c + lam(self.p, xs)) + np.diag(np.full(m - 1, c), 1) + np.diag(np.full(m - 1, c), -1)
        a[-1, -2] = 2 * c  # ghost node u_{N+1} = u_{N-1} + 2 dx u_x(1)
        return a

    def measurement_row(self) -> np.ndarray:
        row = np.zeros(self.p.nx - 1)
        row[-1] = 1.0
        return row

    def observer_gain(self, t: float = 0.0) -> np.ndarray:
        """b with u_hat' = A u_hat + b (y - u_hat(1)): p1 plus the ghost-node flux term."""
        b = p1(self.p, self.x[1:]).copy()
        if self.variant == "design":
            b[-1] += 2 * self.p.eps * p10(self.p) / self.dx
        return self.p.gain_scale * b

    def sample_initial_state(self, rng, n, ic):
        if ic == "paper":
            # the authors alternate white noise N(30, 10^2) with A sin(pi x), A ~ U(100, 200)
            u0 = np.empty((n, self.p.nx))
            noise = 30 + 10 * rng.standard_normal((n, self.p.nx))
            amp = rng.uniform(100, 200, n)
            sine = amp[:, None] * np.sin(np.pi * self.x)[None]
            u0[:] = np.where((np.arange(n) % 2 == 0)[:, None], noise, sine)
            u0[:, 0] = 0.0
        elif ic == "smooth":
            u0 = self._smooth(rng, n, 50.0)
        else:
            raise ValueError(f"rd-exp: unknown initial-condition family {ic!r}")
        return u0[:, :, None]

    def _smooth(self, rng, n, scale):
        k = np.arange(1, 9)
        return sine_series(rng, n, self.x, (k - 0.5) * np.pi, scale / k)

    def sample_initial_estimate(self, rng, n):
        return self._smooth(rng, n, 50.0)[:, :, None]

    def reaction(self) -> np.ndarray:
        return lam(self.p, self.x)

    def input_matrix(self) -> np.ndarray:
        e = np.zeros((self.p.nx - 1, 1))
        e[-1, 0] = 2 * self.p.eps / self.dx  # the ghost node u_{N+1} = u_{N-1} + 2 dx U
        return e

    def control_row(self, damping: float | None = None) -> np.ndarray:
        """U = k(1, 1) u(1) + int_0^1 k_x(1, y) u(y) dy (trapezoid rule on the grid)."""
        from sim.kernels import control_gains, trapezoid_weights

        g = control_gains(lambda s: lam(self.p, s), self.x, eps=self.p.eps,
                           c=self.control_damping if damping is None else damping)
        row = trapezoid_weights(self.x) * g.kx1
        row[-1] += g.k11
        row[0] = 0.0  # u(0) = 0
        return row

