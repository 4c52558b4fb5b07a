"""rd-pt: reaction-diffusion plant with the prescribed-time backstepping observer
(Steeves-Krstic-Vazquez); spec section 2.

    u_t = eps u_xx + lam u,  u(0) = 0,  u(1) = U(t) = 0,  y = u_x(1)
    u_hat_t = eps u_hat_xx + lam u_hat + p(x, t) (y - u_hat_x(1)),  u_hat(0) = 0,  u_hat(1) = U

The gain p(x, t) is the truncated series of the spec (variant "design": the sign of
the authors' code; "paper": the printed sign, whose transient grows by orders of
magnitude).  It blows up as t -> T and is frozen at t = freeze * T.  Time: implicit
Euler with dt = h (as the paper), so one frame step is  u_hat_{k+1} = G(u_hat_k, y_{k+1}).
y = u_x(1) by the second-order one-sided difference (3 u_N - 4 u_{N-1} + u_{N-2}) / (2 dx).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from math import comb, factorial

import numpy as np

from sim.base import ParabolicBenchmark
from sim.fields import sine_series

VARIANTS = ("design", "paper")


@dataclass(frozen=True)
class RdPtParams:
    eps: float = 1.0
    lam: float = 12.0
    T: float = 0.6
    mu: float = 10.0
    series_terms: int = 8
    freeze: float = 0.7  # the gain is held at its value at t = freeze * T
    nx: int = 51
    n_frames: int = 100
    steps_per_frame: int = 1
    gain_scale: float = 1.0


@lru_cache(maxsize=None)
def _series_table(terms: int) -> tuple[tuple[float, ...], ...]:
    """(-1)^n / (n+1)! * 1/j! * sum_k C(j,k) C(n+2+k, n-j): the time-independent part."""
    return tuple(tuple((-1) ** n / factorial(n + 1) / factorial(j)
                       * sum(comb(j, k) * comb(n + 2 + k, n - j) for k in range(j + 1))
                       for j in range(n + 1)) for n in range(terms))


def gain(p: RdPtParams, x: np.ndarray, t: float, sign: float = -1.0) -> np.ndarray:
    """p(x, t) by the closed-form series (sign -1: corrected; +1: as printed)."""
    t = min(t, p.freeze * p.T)
    rem = p.T - t
    z = (1 - x**2) / (4 * p.eps * rem)
    c = -p.mu * p.T**3 / (2 * rem**2)
    total = np.zeros_like(x)
    for n, row in enumerate(_series_table(p.series_terms)):
        total += z**n * sum(coef * c**j for j, coef in enumerate(row))
    return sign * p.mu * p.T**3 * x / (2 * rem**3) * total


def gain_by_recursion(p: RdPtParams, x: np.ndarray, t: float) -> np.ndarray:
    """The same gain from the kernel recursion P = x sum_n a_n(t) (y^2 - x^2)^n at y = 1,
    a_0 = -kappa / (2 eps), a_{n+1} = (kappa a_n - a_n') / (4 eps (n+1)(n+2)),
    kappa = mu T^3 s^3, s = 1 / (T - t).  Each a_n is a polynomial in s (d s^m/dt = m s^{m+1})."""
    t = min(t, p.freeze * p.T)
    s = 1.0 / (p.T - t)
    deg = 3 * p.series_terms + 3
    a = np.zeros(deg)
    a[3] = -p.mu * p.T**3 / (2 * p.eps)
    total = np.zeros_like(x)
    for n in range(p.series_terms):
        total += np.polynomial.polynomial.polyval(s, a) * (1 - x**2) ** n
        kappa_a = np.zeros(deg)
        kappa_a[3:] = p.mu * p.T**3 * a[:-3]
        da = np.zeros(deg)
        da[1:] = np.arange(deg - 1) * a[:-1]
        a = (kappa_a - da) / (4 * p.eps * (n + 1) * (n + 2))
    return p.eps * x * total


class RdPt(ParabolicBenchmark):
    name = "rd-pt"
    scheme = "implicit Euler, y = u_x(1) by 2nd-order one-sided difference"
    time_varying = True
    params_class = RdPtParams
    input_names = ("U",)  # Dirichlet actuation u(1) = U (the observer: u_hat(1) = U)
    # the exponential state feedback's target w_t = eps w_xx - c w: closed-loop rate c + eps pi^2,
    # and the closed loop's default horizon (8 T)
    control_damping = 1.0
    closed_loop_horizon = 4.8

    def __init__(self, variant: str = "design", **overrides):
        params = RdPtParams(**overrides)
        self._setup(variant, VARIANTS, params, unknown=slice(1, params.nx - 1))
        # the first internal step at or past freeze * T: from there on the gain is constant
        t_freeze = params.freeze * params.T
        n = int(np.ceil(t_freeze / self.dt))
        while n * self.dt < t_freeze:
            n += 1
        while n > 0 and (n - 1) * self.dt >= t_freeze:
            n -= 1
        self.frozen_step = n
        self._build_propagators(lambda n: 1.0)

    def params_dict(self) -> dict:
        return asdict(self.p)

    def state_bounds(self):
        """The printed sign's transient grows by orders of magnitude (4e12 measured on its
        datasets): that variant's estimates are legitimately huge."""
        low, high = super().state_bounds()
        return (low * 1e10, high * 1e10) if self.variant == "paper" else (low, high)

    def gain_step_key(self, n: int) -> int:
        """Past `freeze * T` the gain is held (`gain`): every later step is the frozen step,
        which bounds the propagator cache of an observer that streams for hours."""
        return min(n, self.frozen_step)

    def plant_operator(self) -> np.ndarray:
        m = self.p.nx - 2
        c = self.p.eps / self.dx**2
        return (np.diag(np.full(m, -2 * c + self.p.lam)) + np.diag(np.full(m - 1, c), 1)
                + np.diag(np.full(m - 1, c), -1))

    def measurement_row(self) -> np.ndarray:
        row = np.zeros(self.p.nx - 2)
        row[-1] = -4 / (2 * self.dx)  # u_N = U = 0 contributes nothing
        row[-2] = 1 / (2 * self.dx)
        return row

    def observer_gain(self, t: float = 0.0) -> np.ndarray:
        sign = -1.0 if self.variant == "design" else 1.0
        return self.p.gain_scale * gain(self.p, self.x[1:-1], t, sign)

    def sample_initial_state(self, rng, n, ic):
        if ic not in ("paper", "smooth"):
            raise ValueError(f"rd-pt: unknown initial-condition family {ic!r}")
        # the paper shows one example, 5 sin(pi x): "paper" is A sin(pi x), A ~ U(2.5, 7.5),
        # plus small harmonics; "smooth" a sine series of that size.  Coefficients fall as
        # 1/k^2 so that the frames resolve in time at dt = h (implicit Euler, first order).
        k = np.arange(1, 9)
        if ic == "paper":
            u0 = rng.uniform(2.5, 7.5, n)[:, None] * np.sin(np.pi * self.x)[None] + sine_series(
                rng, n, self.x, k[1:] * np.pi, 1.0 / k[1:] ** 2)
        else:
            u0 = sine_series(rng, n, self.x, k * np.pi, 5.0 / k**2)
        return u0[:, :, None]

    def sample_initial_estimate(self, rng, n):
        k = np.arange(1, 9)
        return sine_series(rng, n, self.x, k * np.pi, 5.0 / k**2)[:, :, None]

    def reaction(self) -> np.ndarray:
        return np.full(self.p.nx, self.p.lam)

    def input_matrix(self) -> np.ndarray:
        e = np.zeros((self.p.nx - 2, 1))
        e[-1, 0] = self.p.eps / self.dx**2  # u_N = U in the last interior node's stencil
        return e

    def input_feedthrough(self) -> np.ndarray:
        return np.array([3 / (2 * self.dx)])  # y = (3 U - 4 u_{N-1} + u_{N-2}) / (2 dx)

    def control_row(self, damping: float | None = None) -> np.ndarray:
        """U = int_0^1 k(1, y) u(y) dy with u(1) = U itself in the trapezoid rule:
        U = sum_interior w k u / (1 - w_N k(1, 1)); zero on the boundary nodes."""
        from sim.kernels import control_gains, trapezoid_weights

        g = control_gains(lambda s: np.full_like(s, self.p.lam), self.x, eps=self.p.eps,
                           c=self.control_damping if damping is None else damping)
        w = trapezoid_weights(self.x)
        row = w * g.k1 / (1 - w[-1] * g.k1[-1])
        row[0] = row[-1] = 0.0
        return row

    def frame_with_input(self, state, w):
        frame = self.to_frame(state)
        frame[:, -1, 0] = np.asarray(w)[:, 0]  # u(1) = U
        return frame

