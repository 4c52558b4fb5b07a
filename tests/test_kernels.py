"""The kernel solver (sim/kernels.py) against the answers we know: rd-exp's explicit gains
on the sech^2 family (spec section 1), second-order refinement, and a general lam whose
error system takes the target's eigenvalues."""
import numpy as np
import pytest

from sim.kernels import observer_gains
from sim.rd_exp import RdExpParams, lam, p1, p10


@pytest.mark.parametrize("nx", [101, 100])  # odd and even grids
@pytest.mark.parametrize("alpha, beta", [(4.0, 2.0), (3.0, 1.0), (5.0, 2.5), (2.0, 0.5)])
def test_the_sech2_family_gives_rd_exps_explicit_gains(nx, alpha, beta):
    p = RdExpParams(alpha=alpha, beta=beta, nx=nx)
    x = np.linspace(0, 1, nx)
    gains = observer_gains(lambda s: lam(p, s), x, eps=p.eps)
    exact = p1(p, x)
    assert np.abs(gains.p1 - exact).max() <= 1e-4 * np.abs(exact).max()
    assert abs(gains.p10 - p10(p)) <= 1e-4 * p10(p)
    if (alpha, beta) == (4.0, 2.0):
        assert gains.p10 == pytest.approx(7.712220640606535, rel=1e-4)


def test_refinement_converges_at_second_order_and_grid_values_work_too():
    p = RdExpParams()
    x = np.linspace(0, 1, 101)
    exact = p1(p, x)
    errors = [np.abs(observer_gains(lambda s: lam(p, s), x, refine=r).p1 - exact).max() for r in (1, 2, 4)]
    assert 3.5 < errors[0] / errors[1] < 4.5 and 3.5 < errors[1] / errors[2] < 4.5, errors
    from_values = observer_gains(lam(p, x), x)  # lam given on the grid, interpolated
    assert np.abs(from_values.p1 - exact).max() <= 1e-3 * np.abs(exact).max()


def _error_operator(lam_x, x, gains, eps=1.0):
    """The rd-exp discretisation (unknown nodes 1..N, ghost node for u_x(1)) of
    e_t = eps e_xx + lam e - p1 e(1) with e_x(1) = -p10 e(1)."""
    dx, xs = x[1] - x[0], x[1:]
    m, c = len(xs), eps / dx**2
    a = np.diag(-2 * c + lam_x[1:]) + np.diag(np.full(m - 1, c), 1) + np.diag(np.full(m - 1, c), -1)
    a[-1, -2] = 2 * c
    b = gains.p1[1:].copy()
    b[-1] += 2 * eps * gains.p10 / dx
    row = np.zeros(m)
    row[-1] = 1.0
    return a, a - np.outer(b, row)


def test_a_general_lam_gets_the_target_eigenvalues():
    """lam(x) = 14 + 8 x^2 + 4 sin(3 pi x): not of the sech^2 family, open-loop unstable;
    with the solver's gains the error system's leading eigenvalues are the target's
    -(n + 1/2)^2 pi^2 eps (to the grid's accuracy)."""
    x = np.linspace(0, 1, 101)
    lam_x = 14 + 8 * x**2 + 4 * np.sin(3 * np.pi * x)
    gains = observer_gains(lambda s: 14 + 8 * s**2 + 4 * np.sin(3 * np.pi * s), x)
    open_loop, error = _error_operator(lam_x, x, gains)
    assert np.linalg.eigvals(open_loop).real.max() > 5  # unstable without the observer
    ev = np.sort(np.linalg.eigvals(error).real)[::-1][:3]
    target = -((np.arange(3) + 0.5) ** 2) * np.pi**2
    assert np.allclose(ev, target, rtol=2e-3), (ev, target)


def test_bad_grids_are_refused():
    with pytest.raises(ValueError, match="uniform grid"):
        observer_gains(lambda s: 0 * s, np.array([0.0, 0.3, 1.0, 1.2]))
    with pytest.raises(ValueError, match="refine"):
        observer_gains(lambda s: 0 * s, np.linspace(0, 1, 11), refine=0)


@pytest.mark.parametrize("nx", [51, 50])
@pytest.mark.parametrize("lam, c", [(12.0, 0.0), (12.0, 5.0), (20.0, 1.0)])
def test_the_control_kernel_equals_the_modified_bessel_kernel_for_constant_lam(nx, lam, c):
    """rd-pt's constant lam: k(1, y) = -a y I1(sqrt(a (1 - y^2))) / sqrt(a (1 - y^2)), a = lam + c."""
    from scipy.special import iv

    from sim.kernels import control_gains

    x = np.linspace(0, 1, nx)
    a = lam + c
    z = np.sqrt(a * (1 - x**2))
    exact = np.where(z > 1e-12, -a * x * iv(1, z) / np.where(z > 0, z, 1.0), -a * x / 2)
    gains = control_gains(lambda s: np.full_like(s, lam), x, c=c)
    assert np.abs(gains.k1 - exact).max() <= 1e-4 * np.abs(exact).max()
    assert gains.k11 == pytest.approx(-a / 2, rel=1e-9)
    # the closed loops these kernels make: tests/test_closed_loop.py
