"""The streaming observer shares the batched solver's step and reproduces it."""
import numpy as np
import pytest

from edge_runtime.core.errors import rel_l2_whole_state
from sim import make_benchmark
from sim.simulate import StreamingObserver, simulate


def _stream(bench, u_hat0, y, y0):
    obs = StreamingObserver(bench, u_hat0, y0)
    return np.stack([u_hat0] + [obs.step(y[:, k]) for k in range(1, y.shape[1])], axis=1)


@pytest.mark.parametrize("name, overrides", [("rd-pt", {}), ("rd-exp", {"steps_per_frame": 1})])
def test_one_step_per_frame_is_exact(name, overrides):
    bench = make_benchmark(name, **overrides)
    rng = np.random.default_rng(0)
    u0 = bench.sample_initial_state(rng, 3, "paper")
    u_hat0 = bench.sample_initial_estimate(rng, 3)
    traj = simulate(bench, u0, u_hat0)
    np.testing.assert_allclose(_stream(bench, u_hat0, traj.y, traj.y[:, 0]), traj.u_hat, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name, tolerance", [("rd-exp", 2e-3), ("arz", 2e-2)])
def test_substeps_interpolate_measurements(name, tolerance):
    """With several internal steps per frame the streaming form only sees frame-rate
    measurements (interpolated linearly): close to the batched observer, not equal."""
    bench = make_benchmark(name)
    u0 = bench.sample_initial_state(np.random.default_rng(1), 3, "paper")
    u_hat0 = bench.default_initial_estimate(3)
    traj = simulate(bench, u0, u_hat0)
    streamed = _stream(bench, u_hat0, traj.y, traj.y[:, 0])
    for s in range(streamed.shape[-1]):
        err = rel_l2_whole_state(streamed[..., s], traj.u_hat[..., s])
        assert 0 < err < tolerance


def test_frame_index_and_batch_of_one():
    bench = make_benchmark("rd-pt")
    obs = StreamingObserver(bench, np.zeros((1, bench.nx, 1)))
    out = obs.step(np.array([[0.5]]))
    assert out.shape == (1, bench.nx, 1) and obs.frame_index == 1
    assert np.all(np.isfinite(out)) and np.abs(out).max() > 0


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt", "arz"])
def test_the_model_alone_carries_a_true_state_with_its_input(name):
    """`StreamingObserver.predict` (the innovation gate's frame: no output injection) started
    on the true state follows the plant frame by frame, with the held input of an actuated
    plant (rd-pt's Dirichlet input enters its flux 75x) or without one, and predicts the
    measurement the plant's sensors read."""
    from sim.closed_loop import ActuatedPlant

    bench = make_benchmark(name)
    u0 = bench.sample_initial_state(np.random.default_rng(4), 2, "paper")
    if name == "arz":  # not actuated: the plant model is arz's own step
        x = bench.from_frame(u0)
        stream = StreamingObserver(bench, u0)
        for k in range(5):
            for j in range(bench.steps_per_frame):
                x = bench.plant_step(x, k * bench.steps_per_frame + j)
            frame, y = stream.predict()
            np.testing.assert_allclose(frame, bench.to_frame(x), rtol=1e-12)
            np.testing.assert_allclose(y, bench.measure(x), rtol=1e-12)
        return
    plant = ActuatedPlant(bench, u0)
    stream = StreamingObserver(bench, u0)
    held = np.array([[0.3], [-0.2]])
    for k in range(5):
        plant.step(held)
        frame, y = stream.predict(held)
        np.testing.assert_allclose(frame[:, :, 0], plant.frame(held), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(y[:, 0], plant.measure(held), rtol=1e-10, atol=1e-12)
        held = -1.3 * held
