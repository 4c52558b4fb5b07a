"""arz: the checks with known answers of the benchmark spec (section 3; docs/training.md, "The benchmarks")."""
import numpy as np
import pytest

from sim.arz import Arz, CflError
from sim.simulate import simulate


def _relative_error(bench, traj):
    """|| ((rho - hat rho) / rho*, (v - hat v) / v*) || over x, relative to its initial value."""
    d_rho = (traj.u[..., 0] - traj.u_hat[..., 0]) / bench.rho_star.T[:, :, None]
    d_v = (traj.u[..., 1] - traj.u_hat[..., 1]) / bench.v_star.T[:, :, None]
    e = np.sqrt((d_rho**2 + d_v**2).sum(-1))
    return e / e[:, :1]


def _run(rho_star=(0.12, 0.115, 0.11), seed=1, **kw):
    bench = Arz(rho_star=np.array(rho_star), h=1.0, **kw)  # frames every second
    u0 = bench.sample_initial_state(np.random.default_rng(seed), len(rho_star), "paper")
    traj = simulate(bench, u0, bench.default_initial_estimate(len(rho_star)))
    return bench, traj, _relative_error(bench, traj)


def test_equilibrium_is_preserved():
    rho_star = np.array([0.11, 0.1137, 0.12])
    bench = Arz(rho_star=rho_star)
    eq = bench.default_initial_estimate(3)
    traj = simulate(bench, eq, eq)
    assert np.abs(traj.u / eq[:, None] - 1).max() < 1e-12
    assert np.abs(traj.u_hat / eq[:, None] - 1).max() < 1e-12
    state = bench.from_frame(traj.u_hat[:, -1])
    assert np.abs(bench.output_error(state, traj.y[:, -1])).max() < 1e-13
    np.testing.assert_allclose(bench.v_star[0], 40 * (1 - rho_star / 0.16), rtol=1e-14)


def test_discrete_mass_balance():
    """sum(rho) dx over the interior changes by exactly dt times the half-step boundary flux difference."""
    bench = Arz(rho_star=np.array([0.12, 0.11]))
    rho, yc = bench.from_frame(bench.sample_initial_state(np.random.default_rng(0), 2, "paper"))
    for n in range(50):
        rho_in, yc_in, flux_half = bench.interior_step(rho, yc)
        change = (rho_in.sum(0) - rho[1:-1].sum(0)) * bench.dx
        np.testing.assert_allclose(change, -bench.dt * (flux_half[-1] - flux_half[0]), rtol=1e-9, atol=1e-13)
        rho, yc = bench._assemble(rho_in, yc_in, bench.q_star[0], None)


def test_nonlinear_convergence_with_injection():
    bench, traj, e = _run()
    t = np.round(bench.times).astype(int)
    at = {s: e[:, np.searchsorted(t, s)] for s in (75, 100, 150, 240)}
    assert at[75].max() < 0.07
    assert at[100].max() < 0.05
    assert at[150].max() < 5e-3
    assert at[240].max() < 5e-5
    assert 0.3 < traj.cfl_max < 0.9  # reported, and below the limit


def test_injection_matters():
    _, _, with_gain = _run()
    _, _, without = _run(gain_scale=0.0)
    _, _, flipped = _run(gain_scale=-1.0)
    assert np.all(without[:, -1] > 10 * with_gain[:, -1])
    assert np.all(flipped[:, -1] > 0.02)  # the flipped sign does not converge
    assert np.all(flipped[:, -1] > 1000 * with_gain[:, -1])


def test_linear_limit_finite_time_and_refinement():
    """Linear error system: it collapses just after t_F = 75 s, the residual shrinks under
    refinement (numerical diffusion smears the front), and it is far below the open loop.
    Measured here: 1.1-1.4e-2 at 80 s on dx = 5, 5.5-7.5e-3 on dx = 2.5 (the spec quotes ~3e-3)."""
    def residual(t, **kw):
        bench, _, e = _run(rho_star=(0.12,), ic_amplitude=1e-5, **kw)
        return e[0, np.searchsorted(np.round(bench.times), t)]

    coarse, fine = residual(80), residual(80, nx=201, dt=0.05)
    assert coarse < 2e-2
    assert fine < 0.6 * coarse
    assert residual(80, gain_scale=0.0) > 1.5 * coarse
    assert residual(100, gain_scale=0.0) > 10 * residual(100)


def test_cfl_refused_at_equilibrium():
    with pytest.raises(CflError, match="CFL number 1.000"):
        Arz(dt=0.25)


def test_cfl_refused_on_running_state():
    """The authors' dt = 0.2 s passes at equilibrium (0.8) but not along the trajectory."""
    bench = Arz(rho_star=np.array([0.12]), dt=0.2)
    u0 = bench.sample_initial_state(np.random.default_rng(0), 1, "paper")
    with pytest.raises(CflError, match="exceeds 0.9 at t ="):
        simulate(bench, u0, bench.default_initial_estimate(1))


def test_frame_round_trip():
    bench = Arz(rho_star=np.array([0.12, 0.11]))
    frame = bench.sample_initial_state(np.random.default_rng(2), 2, "smooth")
    np.testing.assert_allclose(bench.to_frame(bench.from_frame(frame)), frame, rtol=1e-14)
    # smooth fields meet the boundary data: q(0) = q* to second order, rho(L) = rho*
    np.testing.assert_allclose(frame[:, -1, 0], bench.rho_star[0], rtol=1e-12)
