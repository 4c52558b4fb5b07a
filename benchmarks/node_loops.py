"""Per-node pure-Python solvers in the style of the paper's conventional baseline.

Only for `benchmarks/solvers.py`: the same plants and observers written as loops over
nodes and time steps (rd-exp: the authors' explicit Euler with dt = dx^2/4; rd-pt:
implicit Euler by a Thomas sweep plus Sherman-Morrison for the gain; arz: the same
Richtmyer Lax-Wendroff as `sim.arz`).  One instance at a time; returns u_hat frames.
"""
from __future__ import annotations

import math

import numpy as np

from sim.rd_exp import lam as rd_lam, p1, p10
from sim.rd_pt import gain as pt_gain


def rd_exp(bench, u0, u_hat0):
    p, nx, dx = bench.p, bench.nx, bench.dx
    dt = dx * dx / 4
    per_frame = int(round(bench.h / dt))
    la, g = list(rd_lam(p, bench.x)), list(p1(p, bench.x))
    k10 = p10(p) if bench.variant == "design" else 0.0
    c = p.eps / (dx * dx)
    u, uh = list(u0), list(u_hat0)
    frames = [list(uh)]
    for _ in range(bench.n_frames):
        for _ in range(per_frame):
            err = u[-1] - uh[-1]
            un, uhn = [0.0] * nx, [0.0] * nx
            for i in range(1, nx):
                right_u = u[i + 1] if i < nx - 1 else u[i - 1]  # ghost node: u_x(1) = 0
                right_h = uh[i + 1] if i < nx - 1 else uh[i - 1] + 2 * dx * k10 * err
                un[i] = u[i] + dt * (c * (right_u - 2 * u[i] + u[i - 1]) + la[i] * u[i])
                uhn[i] = uh[i] + dt * (c * (right_h - 2 * uh[i] + uh[i - 1]) + la[i] * uh[i] + g[i] * err)
            u, uh = un, uhn
        frames.append(list(uh))
    return np.array(frames)


def _thomas(sub, diag, sup, rhs):
    n = len(diag)
    cp, dp = [0.0] * n, [0.0] * n
    cp[0], dp[0] = sup / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        m = diag[i] - sub * cp[i - 1]
        cp[i] = sup / m
        dp[i] = (rhs[i] - sub * dp[i - 1]) / m
    x = [0.0] * n
    x[-1] = dp[-1]
    for i in range(n - 2, -1, -1):
        x[i] = dp[i] - cp[i] * x[i + 1]
    return x


def rd_pt(bench, u0, u_hat0):
    p, dx, dt = bench.p, bench.dx, bench.dt
    m = bench.nx - 2
    c = p.eps / (dx * dx)
    diag = [1 + dt * (2 * c - p.lam)] * m
    sign = -1.0 if bench.variant == "design" else 1.0
    u, uh = list(u0[1:-1]), list(u_hat0[1:-1])
    frames = [list(u_hat0)]

    def meas(v):
        return (-4 * v[-1] + v[-2]) / (2 * dx)

    for n in range(bench.n_frames):
        u = _thomas(-dt * c, diag, -dt * c, u)
        y = meas(u)
        b = [dt * gi for gi in pt_gain(p, bench.x[1:-1], (n + 1) * dt, sign)]
        # (M0 + b c^T) uh_new = uh + b y  by Sherman-Morrison
        z = _thomas(-dt * c, diag, -dt * c, [uh[i] + b[i] * y for i in range(m)])
        w = _thomas(-dt * c, diag, -dt * c, b)
        alpha = meas(z) / (1 + meas(w))
        uh = [z[i] - alpha * w[i] for i in range(m)]
        frames.append([0.0] + uh + [0.0])
    return np.array(frames)


def arz(bench, u0, u_hat0):
    p, dx, dt = bench.p, bench.dx, bench.p.dt
    nx, tau, vm, rm = bench.nx, p.tau, p.v_m, p.rho_m
    rs, vs = float(bench.rho_star[0, 0]), float(bench.v_star[0, 0])
    qs, ps = rs * vs, vm * rs / rm
    V = lambda r: vm - vm * (r / rm) ** p.gamma  # noqa: E731
    prof = lambda x: p.gain_scale * math.exp((p.L - x) / (tau * vs)) / tau  # noqa: E731
    xs = list(bench.x)

    def step(rho, yc, e_l, q_in, v_out):
        f1 = [yc[i] + rho[i] * V(rho[i]) for i in range(nx)]
        f2 = [yc[i] * (yc[i] / rho[i] + V(rho[i])) for i in range(nx)]
        rh, yh = [0.0] * (nx - 1), [0.0] * (nx - 1)
        for i in range(nx - 1):
            rh[i] = 0.5 * (rho[i] + rho[i + 1]) - dt / (2 * dx) * (f1[i + 1] - f1[i])
            avg = 0.5 * (yc[i] + yc[i + 1])
            yh[i] = avg - dt / (2 * dx) * (f2[i + 1] - f2[i]) - dt / (2 * tau) * avg
            if e_l is not None:
                s = prof(0.5 * (xs[i] + xs[i + 1])) * e_l
                rh[i] += 0.5 * dt * s / vs
                yh[i] += 0.5 * dt * (p.gamma * ps * s / vs - s)
        g1 = [yh[i] + rh[i] * V(rh[i]) for i in range(nx - 1)]
        g2 = [yh[i] * (yh[i] / rh[i] + V(rh[i])) for i in range(nx - 1)]
        rn, yn = list(rho), list(yc)
        for i in range(1, nx - 1):
            rn[i] = rho[i] - dt / dx * (g1[i] - g1[i - 1])
            yn[i] = yc[i] - dt / dx * (g2[i] - g2[i - 1]) - dt / (2 * tau) * (yh[i] + yh[i - 1])
            if e_l is not None:
                s = prof(xs[i]) * e_l
                rn[i] += dt * s / vs
                yn[i] += dt * (p.gamma * ps * s / vs - s)
        v1, v2 = yn[1] / rn[1] + V(rn[1]), yn[2] / rn[2] + V(rn[2])
        v0 = 2 * v1 - v2
        rn[0] = q_in / v0
        yn[0] = rn[0] * (v0 - V(rn[0]))
        z = 2 * yn[-2] / rn[-2] - yn[-3] / rn[-3]
        rn[-1] = rs if v_out is None else rm * ((z - v_out + vm) / vm) ** (1 / p.gamma)
        yn[-1] = rn[-1] * z
        return rn, yn

    def measure(rho, yc):
        v0, vl = yc[0] / rho[0] + V(rho[0]), yc[-1] / rho[-1] + V(rho[-1])
        return rho[0] * v0, vl, rho[-1] * vl

    rho, yc = [float(r) for r in u0[:, 0]], [float(r * (v - V(r))) for r, v in u0]
    rh, yh = [float(r) for r in u_hat0[:, 0]], [float(r * (v - V(r))) for r, v in u_hat0]
    y = measure(rho, yc)
    frames = [np.array(u_hat0)]
    for _ in range(bench.n_frames):
        for _ in range(bench.steps_per_frame):
            rho, yc = step(rho, yc, None, qs, None)
            e_l = y[2] - rh[-1] * y[1]
            y_next = measure(rho, yc)
            rh, yh = step(rh, yh, e_l, y_next[0], y_next[1])
            y = y_next
        frames.append(np.stack([rh, [yh[i] / rh[i] + V(rh[i]) for i in range(nx)]], axis=-1))
    return np.array(frames)
