"""Theta-method propagators for linear output-injection systems

    x' = A x + b(t) (y(t) - c . x)        (b = None: the plant, x' = A x)

One step from t_n to t_{n+1} = t_n + dt solves

    (I - theta dt (A - b_{n+1} c^T)) x_{n+1} = (I + (1 - theta) dt (A - b_n c^T)) x_n
                                              + dt [theta b_{n+1} y_{n+1} + (1 - theta) b_n y_n]

theta = 1 is implicit Euler, theta = 1/2 Crank-Nicolson.  The tridiagonal part
I - theta dt A is LU-factorised once and the rank-one gain term is handled by
Sherman-Morrison: forming the inverse of the full matrix directly loses ~1e-10 of
relative accuracy when the gain is large (the prescribed-time gain reaches ~1e7),
which is exactly the error floor the prescribed-time checks look at.  Each distinct
step is turned once into a dense propagator x_{n+1} = S x_n + g0 y_n + g1 y_{n+1}: with
at most ~100 unknowns, one GEMM over all B instances per step is cheaper than a solve
per instance, and the batched solver and the streaming observer share it.

Inputs (the closed loop): with an input matrix E [n, P] and a measurement feedthrough
d [P] (y = c . x + d . w), the plant is x' = A x + E w and the observer
x' = A x + E w + b (y - c . x - d . w); w is held over each step (zero-order hold), which
adds dt [theta (E - b_{n+1} d) + (1 - theta) (E - b_n d)] w to the right-hand side.  No E:
the propagators of the open loop, unchanged.

The cache key of a step is the benchmark's to give (`step_key`): a time-varying gain that
stops changing (rd-pt freezes it at `freeze * T`) maps every later step to one key, so a
streaming observer that runs past its horizon, for hours, keeps a bounded cache.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.linalg import lu_factor, lu_solve

Operator = Callable[[float], np.ndarray | None]
StepKey = Callable[[int], int]


class LinearPropagator:
    def __init__(self, a: np.ndarray, c: np.ndarray, gain: Operator | None, dt: float,
                 time_varying: bool, step_key: StepKey | None = None, inputs: np.ndarray | None = None,
                 feedthrough: np.ndarray | None = None):
        """`step_key(n)`: the step whose matrices step n shares (equal gains at n and n + 1);
        None: every step of a time-varying gain is its own.  `inputs` E [n, P], `feedthrough`
        d [P] (default 0): the held inputs w of `step` (module docstring)."""
        self.a, self.c, self.gain, self.dt = a, c, gain, dt
        self.inputs = None if inputs is None else np.asarray(inputs, float).reshape(len(a), -1)
        self.feedthrough = (np.zeros(0 if inputs is None else self.inputs.shape[1]) if feedthrough is None
                            else np.asarray(feedthrough, float).reshape(-1))
        self.time_varying = time_varying
        self.step_key = step_key or (lambda n: n)
        self._lu: dict = {}
        self._cache: dict = {}

    def _solve0(self, theta: float, rhs: np.ndarray) -> np.ndarray:
        if theta not in self._lu:
            self._lu[theta] = lu_factor(np.eye(len(self.a)) - theta * self.dt * self.a)
        return lu_solve(self._lu[theta], rhs)

    def _matrices(self, n: int, theta: float):
        if self.time_varying and self.gain is not None:
            n = self.step_key(n)
            key = (theta, n)
        else:
            key = (theta,)
        if key in self._cache:
            return self._cache[key]
        dt, c = self.dt, self.c
        eye = np.eye(len(self.a))
        e, d = self.inputs, self.feedthrough
        if self.gain is None:
            s = self._solve0(theta, eye + (1 - theta) * dt * self.a)
            g0 = g1 = None
            gw = None if e is None else self._solve0(theta, dt * e)
        else:
            b_now, b_next = self.gain(n * dt), self.gain((n + 1) * dt)
            rhs = eye + (1 - theta) * dt * (self.a - np.outer(b_now, c))
            w = self._solve0(theta, theta * dt * b_next)  # M0^-1 u,  u = theta dt b_{n+1}
            denom = 1.0 + c @ w

            def solve(r):  # (M0 + u c^T)^-1 r by Sherman-Morrison
                z = self._solve0(theta, r)
                return z - np.outer(w, c @ z) / denom if z.ndim == 2 else z - w * (c @ z) / denom

            s = solve(rhs)
            g1 = w / denom
            g0 = solve((1 - theta) * dt * b_now)
            gw = None if e is None else solve(dt * (e - np.outer(theta * b_next + (1 - theta) * b_now, d)))
        # stored transposed and contiguous for the row-major batch product x @ S^T
        self._cache[key] = (np.ascontiguousarray(s.T), g0, g1, None if gw is None else np.ascontiguousarray(gw.T))
        return self._cache[key]

    def step(self, x: np.ndarray, n: int, theta: float,
             y_now: np.ndarray | None = None, y_next: np.ndarray | None = None,
             w: np.ndarray | None = None) -> np.ndarray:
        """x [B, n] from step n to n + 1; y_now, y_next [B] the measurements; w [B, P] the
        inputs held over the step (only with `inputs`)."""
        s_t, g0, g1, gw_t = self._matrices(n, theta)
        out = x @ s_t
        if g1 is not None:
            out += np.outer(y_next, g1)
            if theta != 1.0:
                out += np.outer(y_now, g0)
        if w is not None:
            out += np.asarray(w, float).reshape(len(x), -1) @ gw_t
        return out
