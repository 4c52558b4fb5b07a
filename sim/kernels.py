"""Backstepping kernels for a general reaction coefficient lam(x): the one kernel solver of
the project (the parameter-varying plants and the closed loop both build on it): the
observer's gains (`observer_gains`) and the state feedback's (`control_gains`) are one
Goursat problem (`_goursat`) with different coefficients.

Observer kernel (Smyshlyaev & Krstic 2005; spec section 1 for the sech^2 case).  For the
plant u_t = eps u_xx + lam(x) u, u(0) = 0, u_x(1) = 0, y = u(1), the map
e(x) = w(x) - int_x^1 P(x, y) w(y) dy takes the error system onto the target
w_t = eps w_xx, w(0) = 0, w_x(1) = 0 when, on 0 <= x <= y <= 1,

    P_xx - P_yy = -(lam(x) / eps) P,   P(x, x) = -(1 / (2 eps)) int_0^x lam,   P(0, y) = 0,

and the observer's gains are p1(x) = -eps P_y(x, 1), p10 = -P(1, 1) (the injection into
u_hat_t and into the boundary condition u_hat_x(1) = p10 (y - u_hat(1))).  Derivation: put
e into the error equation, integrate by parts twice; the integral terms give the PDE, the
w(x) terms the diagonal, the w(1) terms p1, e(0) = 0 the condition at x = 0.

Method.  In xi = x + y, eta = y - x the PDE is G_{xi eta} = a(xi, eta) G with
a = lam((xi - eta)/2) / (4 eps), and with g(xi) = G(xi, 0) = P on the diagonal at x = xi/2:

    G(xi, eta) = g(xi) - g(eta) + int_eta^xi int_0^eta a(s, tau) G(s, tau) dtau ds

(check: eta = 0 gives g(xi); xi = eta, the line x = 0, gives 0).  Successive approximations
of this Volterra form converge factorially; each sweep is two cumulative trapezoid sums on
a (xi, eta) grid of spacing dx / refine, so the solver is second order in dx / refine.  The
gains need P_y at y = 1, taken from the integral form itself, not by differencing:
G_xi = g'(xi) + int_0^eta aG(xi, tau) dtau and
G_eta = -g'(eta) - int_0^eta aG(eta, tau) dtau + int_eta^xi aG(s, eta) ds, P_y = G_xi + G_eta.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class ObserverGains:
    """The observer's output-injection gains on the plant's grid x."""

    p1: np.ndarray  # [nx]: into u_hat_t
    p10: float  # into the boundary condition u_hat_x(1) = p10 (y - u_hat(1))
    iterations: int  # successive approximations until the update fell below tol


def _cumtrapz(f: np.ndarray, d: float, axis: int) -> np.ndarray:
    """Cumulative trapezoid integral from index 0 along `axis` (0 at index 0)."""
    f = np.moveaxis(f, axis, 0)
    out = np.zeros_like(f)
    out[1:] = np.cumsum(0.5 * d * (f[1:] + f[:-1]), axis=0)
    return np.moveaxis(out, 0, axis)


def trapezoid_weights(x: np.ndarray) -> np.ndarray:
    """Weights w with sum w f = the trapezoid rule's int_0^1 f on the uniform grid x."""
    w = np.full(len(x), float(x[1] - x[0]))
    w[0] = w[-1] = w[0] / 2
    return w


def _lam_on(lam, xs: np.ndarray, x: np.ndarray) -> np.ndarray:
    """lam at xs: a callable is evaluated, values on the grid x are interpolated (linear)."""
    return np.asarray(lam(xs), float) if callable(lam) else np.interp(xs, x, np.asarray(lam, float))


def _check_grid(x, refine, who: str) -> np.ndarray:
    x = np.asarray(x, float)
    nx = len(x)
    if nx < 3 or abs(x[0]) > 1e-12 or abs(x[-1] - 1) > 1e-12 or not np.allclose(np.diff(x), 1 / (nx - 1)):
        raise ValueError(f"{who}: x must be a uniform grid on [0, 1] with at least 3 nodes")
    if not (refine >= 1 and int(refine) == refine):
        raise ValueError(f"{who}: refine must be a whole number >= 1, got {refine!r}")
    return x


@dataclass(frozen=True)
class _Edge:
    """A kernel on the edge xi + eta = 2 of its domain, at the plant's nodes: `value` (G) and
    `slope` (G_xi + G_eta, the derivative across that edge), its corner value G(2, 0)."""

    value: np.ndarray
    slope: np.ndarray
    corner: float
    iterations: int


def _goursat(coef, x: np.ndarray, refine: int, tol: float, max_iter: int) -> _Edge:
    """G_{xi eta} = (coef(s) / 4) G on eta <= xi <= 2 - eta, s = (xi - eta) / 2, with
    G(xi, 0) = -(1/2) int_0^{xi/2} coef and G(xi, xi) = 0 (module docstring), on the edge
    xi = 1 + x_i, eta = 1 - x_i.  coef: a callable of s on [0, 1]."""
    nx = len(x)
    m = (nx - 1) * int(refine)  # solver intervals on [0, 1]
    d = 1.0 / m
    xi = np.arange(2 * m + 1) * d  # [0, 2]
    eta = np.arange(m + 1) * d  # [0, 1]
    XI, ETA = np.meshgrid(xi, eta, indexing="ij")
    inside = (ETA <= XI + 1e-12) & (XI + ETA <= 2 + 1e-12)
    a = np.where(inside, coef(np.clip((XI - ETA) / 2, 0, 1)) / 4, 0.0)
    g = -_cumtrapz(coef(xi / 2), d / 2, 0) / 2  # g(xi) = -(1/2) int_0^{xi/2} coef
    g0 = np.where(inside, g[:, None] - g[:len(eta)][None, :], 0.0)
    G, it = g0.copy(), 0
    for it in range(1, max_iter + 1):
        C = _cumtrapz(a * G, d, 1)  # C(s, eta) = int_0^eta aG(s, tau) dtau
        S = _cumtrapz(C, d, 0)  # int_0^xi C(s, eta) ds
        diag = S[np.arange(m + 1), np.arange(m + 1)]  # int_0^eta C(s, eta) ds at s = eta
        new = np.where(inside, g0 + S - diag[None, :], 0.0)
        change = np.abs(new - G).max()
        G = new
        if change <= tol * max(np.abs(G).max(), 1e-300):
            break
    else:
        raise RuntimeError(f"kernel: no convergence in {max_iter} iterations (coefficient too large?)")
    F = a * G
    C = _cumtrapz(F, d, 1)
    Fs = _cumtrapz(F, d, 0)  # int_0^xi aG(s, eta) ds
    i = np.arange(nx) * int(refine)
    ai, bi = m + i, m - i

    def g_prime(v):  # d/dxi of g
        return -coef(v / 2) / 4

    g_xi = g_prime(xi[ai]) + C[ai, bi]
    g_eta = -g_prime(eta[bi]) - C[bi, bi] + (Fs[ai, bi] - Fs[bi, bi])
    return _Edge(G[ai, bi], g_xi + g_eta, float(G[2 * m, 0]), it)


def observer_gains(lam: Callable | np.ndarray, x: np.ndarray, eps: float = 1.0, refine: int = 2,
                   tol: float = 1e-13, max_iter: int = 200) -> ObserverGains:
    """The gains (p1 on the grid x, p10) of the backstepping observer for lam(x).

    Parameters
    ----------
    lam : callable x -> lam(x), or its values on `x`
        The reaction coefficient.  A callable is evaluated where the solver needs it; values
        are interpolated linearly between the nodes (second order for a smooth lam).
    x : array [nx]
        The plant's grid on [0, 1], uniform, x[0] = 0, x[-1] = 1 (odd or even nx).
    eps : float
        The diffusivity.
    refine : int
        The solver's grid is dx / refine; the error falls as (dx / refine)^2 (measured on the
        sech^2 family at nx = 101: 4e-5 relative on p1 at refine 1, 1e-5 at 2, in 20 / 60 ms).
    """
    x = _check_grid(x, refine, "observer_gains")
    edge = _goursat(lambda s: _lam_on(lam, s, x) / eps, x, refine, tol, max_iter)
    # P(x, y) = G with xi = x + y, eta = y - x: the edge is y = 1, its slope P_y(x, 1)
    return ObserverGains(p1=-eps * edge.slope, p10=-edge.corner, iterations=edge.iterations)


@dataclass(frozen=True)
class ControlGains:
    """The backstepping state feedback of u_t = eps u_xx + lam(x) u, u(0) = 0, onto the target
    w_t = eps w_xx - c w: on the plant's grid y,

    - Dirichlet actuation u(1) = U: U = int_0^1 k(1, y) u(y) dy (`k1`);
    - Neumann actuation u_x(1) = U: U = k(1, 1) u(1) + int_0^1 k_x(1, y) u(y) dy (`k11`, `kx1`).
    """

    k1: np.ndarray  # [nx] k(1, y)
    kx1: np.ndarray  # [nx] k_x(1, y)
    k11: float  # k(1, 1) = -(1/2eps) int_0^1 (lam + c)
    iterations: int


def control_gains(lam: Callable | np.ndarray, x: np.ndarray, eps: float = 1.0, c: float = 0.0, refine: int = 2,
                  tol: float = 1e-13, max_iter: int = 200) -> ControlGains:
    """The control kernel: with w = u - int_0^x k(x, y) u(y) dy, on 0 <= y <= x <= 1,

        k_xx - k_yy = ((lam(y) + c) / eps) k,   k(x, 0) = 0,   k(x, x) = -(1/(2 eps)) int_0^x (lam + c),

    (Smyshlyaev & Krstic 2004); in xi = x + y, eta = x - y it is the observer's Goursat problem
    with the coefficient (lam + c) / eps at y = (xi - eta) / 2.  For constant lam the kernel is
    explicit: k(x, y) = -a y I1(sqrt(a (x^2 - y^2))) / sqrt(a (x^2 - y^2)), a = (lam + c) / eps.
    Parameters as `observer_gains`; `c` >= 0 is the target's extra damping."""
    x = _check_grid(x, refine, "control_gains")
    edge = _goursat(lambda s: (_lam_on(lam, s, x) + c) / eps, x, refine, tol, max_iter)
    # the edge is x = 1 (xi = 1 + y, eta = 1 - y), its slope k_x(1, y)
    return ControlGains(k1=edge.value, kx1=edge.slope, k11=edge.corner, iterations=edge.iterations)
