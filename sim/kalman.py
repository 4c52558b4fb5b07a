"""The Kalman filter of a linear benchmark (issue 39), on the benchmark's own discretisation and frames.

The plant's unknown nodes x step from frame to frame as x_{k+1} = F x_k + G w_k (F: the
benchmark's propagator composed over a frame's internal steps; G: a held input's effect, the
closed loop's), and a frame measures y_k = c . x_k + d . w_{k-1} + v_k, v ~ N(0, R).  The
filter updates on each delivered frame and only predicts over a lost one:

    x- = F x + G w,   P- = F P F^T + Q
    K = P- c / (c . P- c + R),   x = x- + K (y - c . x- - d . w),   P = (I - K c^T) P-

- `steady` (default): the constant gain of the discrete algebraic Riccati equation
  (`scipy.linalg.solve_discrete_are`), started where the PDE observer starts (the benchmark's
  default initial estimate): a fixed-gain observer like the backstepping one, its gain chosen
  for the noise instead of for a decay rate.
- `prior=(mean, cov)`: the time-varying filter from the family's initial-state statistics
  (`family_prior`), the optimal linear estimator for this plant with a random initial state.

Process noise: the simulated plants are deterministic, so Q is a modelling allowance, stated
and chosen where it is used (Q = q^2 I per frame; `benchmarks/sensors.py` picks q on a
training seed).  rd-pt: its plant is time-invariant (only the backstepping observer's gain
varies with t), so the filter is the same construction.  rd-var: one filter per instance (its
own lam); drift is not modelled here.  arz is nonlinear: no Kalman filter (docs/sensors.md).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from sim.base import ParabolicBenchmark


def frame_matrices(bench: ParabolicBenchmark, frame: int = 1):
    """(F [m, m], G [m, P] or None, c [m], d [P]) of one frame interval from `frame`'s first
    internal step (the plants' steps repeat from frame 1 on)."""
    m = len(bench.measurement_row())
    n0 = frame * bench.steps_per_frame
    f = np.eye(m)
    for j in range(bench.steps_per_frame):
        f = bench.plant_step(f, n0 + j)  # rows: x @ S^T, so F^T accumulates
    g = None
    if bench.input_names:
        p = len(bench.input_names)
        g = np.zeros((p, m))
        for j in range(bench.steps_per_frame):
            g = bench.model_step(g, n0 + j, np.eye(p))
        g = g.T
    return f.T, g, bench.measurement_row(), bench.input_feedthrough() if bench.input_names else np.zeros(0)


def family_prior(bench: ParabolicBenchmark, n: int = 4000, seed: int = 12345, ic: str = "paper"):
    """(mean [m], covariance [m, m]) of the family's initial states on the unknown nodes."""
    x = bench.from_frame(bench.sample_initial_state(np.random.default_rng(seed), n, ic))
    return x.mean(axis=0), np.cov(x, rowvar=False)


class KalmanFilter:
    """B instances of one benchmark's filter (module docstring); `r`: the measurement noise
    variance [M] (M = 1), `q`: the process noise's standard deviation per node and frame."""

    def __init__(self, bench: ParabolicBenchmark, r: float, q: float, prior=None):
        self.bench = bench
        self.f, self.g, self.c, self.d = frame_matrices(bench)
        m = len(self.c)
        self.q = q**2 * np.eye(m)
        self.r = float(r)
        if self.r <= 0:
            raise ValueError("the measurement noise variance must be > 0 (a noiseless sensor needs no filter)")
        self.prior = prior
        if prior is None:  # the steady-state gain (a priori covariance of the DARE)
            p = solve_discrete_are(self.f.T, self.c[:, None], self.q + 1e-12 * np.eye(m), np.array([[self.r]]))
            self.k_steady = p @ self.c / (self.c @ p @ self.c + self.r)
        self.x = self.p = None
        self.frame = 0

    def reset(self, n: int) -> np.ndarray:
        """n instances at frame 0 (before its measurement): the prior's mean, or the benchmark's
        default initial estimate; returns the frames [n, nx, S]."""
        if self.prior is not None:
            self.x = np.repeat(self.prior[0][None], n, axis=0)
            self.p = self.prior[1].copy()
        else:
            self.x = self.bench.from_frame(self.bench.default_initial_estimate(n))
        self.frame = 0
        return self.bench.to_frame(self.x)

    def _update(self, y: np.ndarray, w) -> None:
        have = ~np.isnan(y)
        if not have.any():
            return
        if self.p is not None:  # (Joseph's form: P stays symmetric positive where R is small)
            s = self.c @ self.p @ self.c + self.r
            k = self.p @ self.c / s
            a = np.eye(len(k)) - np.outer(k, self.c)
            self.p = a @ self.p @ a.T + self.r * np.outer(k, k)
        else:
            k = self.k_steady
        pred = self.x @ self.c + (0.0 if w is None else w @ self.d)
        innov = np.where(have, y - pred, 0.0)  # a lost frame: no update
        self.x = self.x + np.outer(innov, k)

    def first(self, y0: np.ndarray) -> np.ndarray:
        """Frame 0's measurement y0 [n] (the steady filter, like the PDE observer, starts from its
        initial estimate and takes it; the prior's filter updates on it)."""
        if self.prior is not None:
            self._update(np.asarray(y0, np.float64), None)
        return self.bench.to_frame(self.x)

    def step(self, y: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
        """The next frame: y [n] its measurements (NaN: lost), w [n, P] the input held over the
        interval before it; returns the estimates [n, nx, S]."""
        w = None if w is None else np.asarray(w, np.float64).reshape(len(self.x), -1)
        self.x = self.x @ self.f.T + (0.0 if w is None else w @ self.g.T)
        if self.p is not None:
            self.p = self.f @ self.p @ self.f.T + self.q
        self._update(np.asarray(y, np.float64).reshape(-1), w)
        self.frame += 1
        return self.bench.to_frame(self.x) if w is None else self.bench.frame_with_input(self.x, w)

    def run(self, y: np.ndarray, inputs: np.ndarray | None = None) -> np.ndarray:
        """y [n, K+1] (one channel; NaN: lost) -> estimates [n, K+1, nx, S]; `inputs` [n, K+1, P]
        held over [t_{k-1}, t_k)."""
        n, k1 = y.shape
        out = np.empty((n, k1, self.bench.nx, len(self.bench.state_names)))
        self.reset(n)
        out[:, 0] = self.first(y[:, 0])
        for k in range(1, k1):
            out[:, k] = self.step(y[:, k], None if inputs is None else inputs[:, k])
        return out
