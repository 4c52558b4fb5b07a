"""rd-exp: the checks with known answers of the benchmark spec (section 1; docs/training.md, "The benchmarks")."""
import numpy as np
import pytest

from edge_runtime.core.errors import rel_l2_whole_state
from sim.rd_exp import RdExp, p1, p10
from sim.simulate import simulate


def test_gain_values():
    b = RdExp()
    assert p10(b.p) == pytest.approx(7.712220640606535, abs=1e-12)
    assert p1(b.p, np.array([0.0]))[0] == pytest.approx(0.0, abs=1e-12)
    assert p1(b.p, np.array([1.0]))[0] == pytest.approx(29.73917, abs=1e-4)
    xs = b.x  # the spec's values are on the dx = 0.01 grid
    vals = p1(b.p, xs)
    assert vals.max() == pytest.approx(102.49, abs=0.01)
    assert xs[np.argmax(vals)] == pytest.approx(0.52, abs=0.01)


def test_open_loop_is_unstable():
    ev = np.linalg.eigvals(RdExp().plant_operator())
    assert ev.real.max() == pytest.approx(16.1404279, abs=1e-2)


def test_error_operator_spectrum_with_p10():
    ev = np.linalg.eigvals(RdExp().error_operator())
    lead = np.sort(ev.real)[::-1][:3]
    exact = -((np.arange(3) + 0.5) ** 2) * np.pi**2
    np.testing.assert_allclose(lead, exact, rtol=3e-3)
    assert np.abs(ev.imag).max() < 1e-6


def test_error_operator_spectrum_paper_variant():
    ev = np.linalg.eigvals(RdExp("paper").error_operator())
    lead = ev[np.argsort(-ev.real)][:2]
    assert lead[0].real == pytest.approx(-20.64, abs=0.05)
    assert sorted(np.abs(lead.imag)) == pytest.approx([17.42, 17.42], abs=0.05)


@pytest.mark.parametrize("variant, scale, expected", [("design", 1.0, 0.77), ("paper", 1.0, 0.047),
                                                       ("design", 0.0, 7.3)])
def test_error_ratio_at_T(variant, scale, expected):
    b = RdExp(variant, gain_scale=scale)
    u0 = 150 * np.sin(np.pi * b.x)[None, :, None]
    traj = simulate(b, u0, np.zeros_like(u0))
    e = traj.u - traj.u_hat
    ratio = np.linalg.norm(e[0, -1]) / np.linalg.norm(e[0, 0])
    assert ratio == pytest.approx(expected, rel=0.10)


@pytest.mark.parametrize("ic", ["paper", "smooth"])
def test_frames_agree_with_4x_finer_run(ic):
    """Crank-Nicolson with the implicit-Euler start-up: frames within 1e-3 of a run with a
    4x smaller internal step, and second order (the error drops ~4x again)."""
    rng = np.random.default_rng(3)
    b = RdExp()
    u0 = b.sample_initial_state(rng, 12, ic)
    u_hat0 = b.sample_initial_estimate(rng, 12)
    runs = [simulate(RdExp(steps_per_frame=b.p.steps_per_frame * m), u0, u_hat0) for m in (1, 4, 16)]
    for field in ("u", "u_hat"):
        coarse, fine, finest = (getattr(r, field) for r in runs)
        err_coarse, err_fine = rel_l2_whole_state(coarse, finest), rel_l2_whole_state(fine, finest)
        assert rel_l2_whole_state(coarse, fine) < 1e-3
        assert err_fine < err_coarse / 3


def test_paper_white_noise_pins_left_boundary():
    u0 = RdExp().sample_initial_state(np.random.default_rng(0), 4, "paper")
    assert np.all(u0[:, 0] == 0)
    assert np.allclose(u0[1::2, 1:, 0] / np.sin(np.pi * np.linspace(0, 1, 101)[1:]),
                       u0[1::2, 1:2, 0] / np.sin(np.pi * 0.01))  # odd instances are A sin(pi x)
