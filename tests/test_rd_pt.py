"""rd-pt: the checks with known answers of the benchmark spec (section 2; docs/training.md, "The benchmarks")."""
import numpy as np
import pytest

from edge_runtime.core.errors import rel_l2_whole_state
from sim.rd_pt import RdPt, RdPtParams, gain, gain_by_recursion
from sim.simulate import simulate


@pytest.mark.parametrize("t", [0.0, 0.1, 0.3, 0.42])
@pytest.mark.parametrize("terms", [1, 3, 8, 12])
def test_series_equals_recursion(t, terms):
    p = RdPtParams(series_terms=terms)
    x = np.linspace(0, 1, 51)
    a, b = gain(p, x, t), gain_by_recursion(p, x, t)
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(a).max())


def test_boundary_value_and_freeze():
    p = RdPtParams()
    for t in (0.0, 0.2, 0.4):
        assert gain(p, np.array([1.0]), t)[0] == pytest.approx(-p.mu * p.T**3 / (2 * (p.T - t) ** 3), rel=1e-12)
    x = np.linspace(0, 1, 51)
    np.testing.assert_array_equal(gain(p, x, 0.5), gain(p, x, 0.7 * p.T))
    np.testing.assert_array_equal(gain(p, x, p.T), gain(p, x, 0.7 * p.T))


def _error_history(bench):
    u0 = 5 * np.sin(np.pi * bench.x)[None, :, None]
    traj = simulate(bench, u0, np.zeros_like(u0))
    return np.linalg.norm((traj.u - traj.u_hat)[0, :, :, 0], axis=1) / np.linalg.norm(u0)


def test_prescribed_time_convergence():
    e = _error_history(RdPt())
    assert e[70] < 1e-6  # t = 0.7 T
    assert e[100] < 1e-10  # t = T


def test_printed_sign_transient_growth():
    e = _error_history(RdPt("paper"))
    assert e.max() > 1e3


def test_open_loop_factor():
    e = _error_history(RdPt(gain_scale=0.0))
    assert e[100] == pytest.approx(np.exp((12 - np.pi**2) * 0.6), rel=0.03)


@pytest.mark.parametrize("ic, tolerance", [("paper", 1e-2), ("smooth", 2e-2)])
def test_implicit_euler_self_convergence(ic, tolerance):
    """First order in time: frames within 1e-2 of a 4x finer run on t <= 0.7 T for the
    default family, and the difference to a 16x finer run shrinks about 4x per refinement.
    The smooth family puts more weight on fast modes, which dt = h resolves to ~1.2e-2."""
    rng = np.random.default_rng(5)
    b = RdPt()
    u0 = b.sample_initial_state(rng, 16, ic)
    u_hat0 = b.sample_initial_estimate(rng, 16)
    runs = [simulate(RdPt(steps_per_frame=m), u0, u_hat0) for m in (1, 4, 16)]
    k = 71  # frames 0..70: t <= 0.7 T
    for field in ("u", "u_hat"):
        coarse, fine, finest = (getattr(r, field)[:, :k] for r in runs)
        assert rel_l2_whole_state(coarse, fine) < tolerance
        ratio = rel_l2_whole_state(coarse, finest) / rel_l2_whole_state(fine, finest)
        assert 3.0 < ratio < 6.0


def test_a_stream_past_the_freeze_keeps_a_bounded_cache_and_the_same_estimates():
    # defect: the propagator cache was keyed by the step index, one entry per step forever
    from sim.linear import LinearPropagator
    from sim.simulate import StreamingObserver

    bench = RdPt()
    stream = StreamingObserver(bench, np.zeros((1, bench.nx, 1)))
    ys = 0.1 * np.sin(0.01 * np.arange(3000))
    frames = [stream.step(np.array([[y]])) for y in ys]
    assert len(bench._observer._cache) == bench.frozen_step + 1 < 100
    assert bench.frozen_step * bench.dt >= bench.p.freeze * bench.p.T > (bench.frozen_step - 1) * bench.dt
    # the clamped key gives the very matrices of an unclamped propagator, past the freeze too
    ref = RdPt()
    ref._observer = LinearPropagator(ref.plant_operator(), ref.measurement_row(), ref.observer_gain, ref.dt, True)
    ref_stream = StreamingObserver(ref, np.zeros((1, ref.nx, 1)))
    for k, y in enumerate(ys[:200]):
        np.testing.assert_array_equal(ref_stream.step(np.array([[y]])), frames[k])
