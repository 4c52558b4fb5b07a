"""The closed loop in sim (sim/closed_loop.py): the benchmarks' actuated discretisations and
state feedback against the answers we know, and the loop's behaviour for each feedback."""
import json
import subprocess
import sys

import numpy as np
import pytest

from sim import make_benchmark
from sim.closed_loop import simulate_loop
from sim.linear import LinearPropagator

# the slowest mode of each target w_t = eps w_xx - c w: rd-exp (Neumann at 1) (pi/2)^2, rd-pt pi^2
SLOWEST_MODE = {"rd-exp": (np.pi / 2) ** 2, "rd-pt": np.pi**2}
OPEN_LOOP = {"rd-exp": 16.14, "rd-pt": 12 - np.pi**2}  # the largest open-loop eigenvalue (issue 21)


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_state_feedback_puts_the_discretised_closed_loop_at_the_target(name):
    """A + E row (the benchmark's own input matrix and control row): leading eigenvalues
    -(c + eps mu_n^2) to 1 %; the open loop is unstable."""
    b = make_benchmark(name, "design")
    a = b.plant_operator()
    closed = a + b.input_matrix() @ b.control_row()[None, b.unknown]
    mu = (np.arange(4) + 0.5) * np.pi if name == "rd-exp" else np.arange(1, 5) * np.pi
    target = -(b.control_damping + mu**2)
    ev = np.sort(np.linalg.eigvals(closed).real)[::-1][:4]
    assert np.linalg.eigvals(a).real.max() == pytest.approx(OPEN_LOOP[name], abs=0.02)
    assert np.allclose(ev, target, rtol=1e-2), (ev, target)


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_each_feedback_in_the_loop(name):
    """State and PDE-observer feedback stabilise unstable instances, the state feedback's L2
    norm decays at the target rate; the PDE observer's error decays at its own target's rate
    whatever U does (it is given the input); open loop grows."""
    b = make_benchmark(name, "design")
    u0 = b.sample_initial_state(np.random.default_rng(3), 3, "paper")
    frames = b.closed_loop_frames
    target = b.control_damping + SLOWEST_MODE[name]
    state = simulate_loop(b, u0, "state", frames).summary()
    assert all(r["norm_ratio"] < 1e-6 and r["decay_rate"] == pytest.approx(target, rel=0.02) for r in state), state
    pde = simulate_loop(b, u0, "pde", frames)
    assert all(r["norm_ratio"] < 0.05 and r["diverged_at_s"] is None for r in pde.summary()), pde.summary()
    if name == "rd-exp":  # the observer's target: e_t = eps e_xx, e_x(1) = 0: rate (pi/2)^2
        err = np.sqrt(((pde.u - pde.estimates) ** 2).sum(axis=2))
        late = pde.t > 0.5
        rate = -np.polyfit(pde.t[late], np.log(err[:, late].T), 1)[0]
        assert np.allclose(rate, SLOWEST_MODE[name], rtol=0.03), rate
        assert np.abs(pde.inputs).max() > 10  # the input is far from zero while the error decays
    opened = simulate_loop(b, u0, "open", frames).summary()
    assert all(r["norm_ratio"] > 1e3 and r["effort"] == 0 for r in opened)


def test_delay_saturation_and_divergence():
    """A delay the loop tolerates, one it does not (diverged, and said when); saturation
    bounds every applied input."""
    b = make_benchmark("rd-pt", "design")
    u0 = b.sample_initial_state(np.random.default_rng(4), 2, "paper")
    frames = 400
    assert all(r["norm_ratio"] < 1e-6 for r in simulate_loop(b, u0, "state", frames, delay=2).summary())
    late = simulate_loop(b, u0, "state", 2 * frames, delay=16)
    rows = late.summary()
    assert all(r["diverged_at_s"] is not None and r["norm_ratio"] > 1e11 for r in rows), rows
    assert np.isnan(late.norms[:, -1]).all()
    sat = simulate_loop(b, u0, "pde", frames, u_max=0.5)
    assert np.nanmax(np.abs(sat.inputs)) <= 0.5 + 1e-12 and np.nanmax(np.abs(sat.inputs)) == pytest.approx(0.5)


def test_disturbances_reach_the_plant_only():
    b = make_benchmark("rd-exp", "design")
    u0 = b.sample_initial_state(np.random.default_rng(5), 2, "paper")
    clean = simulate_loop(b, u0, "state", 200)
    source = simulate_loop(b, u0, "state", 200, disturbance="source")
    mismatch = simulate_loop(b, u0, "state", 200, disturbance="mismatch")
    assert np.array_equal(clean.u[:, 0], source.u[:, 0])
    for other in (source, mismatch):
        assert np.abs(other.u[:, -1] - clean.u[:, -1]).max() > 1e-3 * np.abs(clean.u[:, 0]).max()
    # +20 % on instance 0 grows faster than -20 % on instance 1 would without feedback
    op = simulate_loop(b, u0, "open", 100, disturbance="mismatch").summary()
    plain = simulate_loop(b, u0, "open", 100).summary()
    assert op[0]["norm_ratio"] > plain[0]["norm_ratio"] and op[1]["norm_ratio"] < plain[1]["norm_ratio"]


def test_the_propagator_with_inputs_is_the_exact_zero_order_hold_for_a_tiny_step():
    """x' = A x + E w with w held: the propagator against expm over one step (implicit
    Euler is first order: its gap shrinks with dt)."""
    from scipy.linalg import expm

    rng = np.random.default_rng(0)
    a = -np.diag(rng.uniform(1, 3, 5)) + 0.1 * rng.standard_normal((5, 5))
    e = rng.standard_normal((5, 2))
    x0, w = rng.standard_normal((1, 5)), rng.standard_normal((1, 2))
    aug = np.zeros((7, 7))
    aug[:5, :5], aug[:5, 5:] = a, e
    gaps = []
    for dt in (1e-2, 1e-3):
        exact = (expm(aug * dt) @ np.concatenate([x0[0], w[0]]))[:5]
        prop = LinearPropagator(a, np.zeros(5), None, dt, False, inputs=e)
        gaps.append(np.abs(prop.step(x0, 0, 1.0, w=w)[0] - exact).max())
        cn = np.abs(prop.step(x0, 0, 0.5, w=w)[0] - exact).max()
        assert cn < gaps[-1]  # Crank-Nicolson: second order
    assert 50 < gaps[0] / gaps[1] < 200  # first order: x10 smaller dt, ~x100 smaller one-step gap


def test_closed_loop_cli_writes_the_result_and_refuses_bad_input(tmp_path):
    sim = [sys.executable, "-m", "sim.cli", "closed-loop"]
    out = tmp_path / "r.json"
    r = subprocess.run([*sim, "rd-pt", "--feedback", "pde", "--n", "2", "--seed", "1", "--horizon", "1.2",
                        "--u-max", "20", "--delay", "1", "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert len(res["instances"]) == 2 and set(res["mean"]) == {"norm_ratio", "decay_rate", "effort"}
    assert res["frames"] == 200 and res["mean"]["norm_ratio"] < 1e-3 and res["diverged"] == 0
    for argv, words in ((["rd-var", "--feedback", "pde"], "invalid choice: 'rd-var'"),  # (arz: ramp metering)
                        (["rd-exp", "--feedback", "pde", "--delay", "-1"], "--delay must be >= 0"),
                        (["rd-exp", "--feedback", "pde", "--u-max", "0"], "--u-max > 0"),
                        (["rd-exp", "--feedback", "pde", "--horizon", "0"], "--horizon at least one frame")):
        r = subprocess.run([*sim, *argv, "--n", "1", "--seed", "1", "--out", str(tmp_path / "x.json")],
                           capture_output=True, text=True)
        lines = [line for line in r.stderr.strip().splitlines() if "error" in line]
        assert r.returncode == 2 and len(lines) == 1 and words in lines[0], r.stderr


@pytest.mark.parametrize("name", ["rd-exp", "rd-pt"])
def test_the_gymnasium_environment(name):
    """check_env passes; the state feedback through the environment's own step stabilises
    it, no input lets it grow, the action is clipped to the actuator's bound."""
    from gymnasium.utils.env_checker import check_env

    from sim.gym_env import BoundaryControlEnv, register

    env = BoundaryControlEnv(name, horizon=0.3)
    check_env(env, skip_render_check=True)
    row = env.bench.control_row()
    for feedback, check in ((True, lambda r: r < 0.5), (False, lambda r: r > 1.5)):
        y, info = env.reset(seed=1)
        n0, done = info["state_norm"], False
        while not done:
            u = np.array([info["state"] @ row], np.float32) if feedback else np.zeros(1, np.float32)
            y, reward, terminated, truncated, info = env.step(u)
            assert y.shape == (1,) and reward <= 0
            done = terminated or truncated
        assert check(info["state_norm"] / n0), (feedback, info["state_norm"] / n0)
    env.reset(seed=2)
    env.step(np.array([1e9], np.float32))
    assert env.held[0, 0] == env.action_space.high[0]
    register()
    import gymnasium

    assert isinstance(gymnasium.make(f"edge_observer/{name}").unwrapped, BoundaryControlEnv)


def test_ppo_trains_on_the_environment_with_normalised_actions_and_relative_reward_without_overflow():
    """Issue 37: Stable-Baselines3's PPO on rd-exp overflowed (value loss 1e24).  With the
    environment's `normalize_actions` and `relative_reward` its losses stay finite over a short
    run; the raw scales overflow as before (what the options are for)."""
    sb3 = pytest.importorskip("stable_baselines3")
    from sim.gym_env import BoundaryControlEnv

    def losses(scaled: bool) -> dict:
        env = BoundaryControlEnv("rd-exp", normalize_actions=scaled, relative_reward=scaled)
        model = sb3.PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0, verbose=0, device="cpu")
        with np.errstate(all="ignore"):
            model.learn(total_timesteps=512)
        return {k: float(v) for k, v in model.logger.name_to_value.items() if k.endswith("loss")}
    ok = losses(True)
    assert ok and all(np.isfinite(v) for v in ok.values()) and ok["train/value_loss"] < 1e6, ok
    raw = losses(False)
    assert not raw["train/value_loss"] < 1e12, raw  # (1e18 after 512 steps, inf after 1,024)


def test_the_studys_erred_observer_is_exact_at_zero_and_moves_the_loop_by_its_sign():
    """benchmarks/closed_loop.py's sensitivity instrument: with eps = 0 its estimates are the
    plant's frames (the loop is the state feedback's from frame 1); on rd-pt an estimate 1 %
    short along sin(pi x) slows the loop (a weaker U), 1 % over speeds it."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("closed_loop_study",
                                                  Path(__file__).parents[1] / "benchmarks" / "closed_loop.py")
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    b = make_benchmark("rd-pt", "design")
    u0 = b.sample_initial_state(np.random.default_rng(5), 2, "paper")
    phi = np.sin(np.pi * b.x)
    exact = simulate_loop(b, u0, "neural", 300, neural=study.ErredObserver(b, u0, 0.0, phi))
    np.testing.assert_allclose(exact.estimates[:, 1:], exact.u[:, 1:], rtol=0, atol=1e-12 * np.abs(exact.u).max())
    ends = {eps: simulate_loop(b, u0, "neural", 300, neural=study.ErredObserver(b, u0, eps, phi)).norms[:, -1]
            for eps in (-1e-2, 0.0, 1e-2)}
    assert np.all(ends[-1e-2] > 1.2 * ends[0.0]) and np.all(ends[1e-2] < ends[0.0] / 1.2), ends


def test_the_environments_never_observe_a_non_finite_value_and_scale_for_ppo():
    """Issue 37: arz-ramp returned a NaN observation on 2 of 8 random-policy seeds; rd-exp's actions
    were +-1e4 and its cost reached 1e24 on a diverging episode (PPO's value loss overflowed)."""
    from sim.gym_env import REWARD_CAP, BoundaryControlEnv, RampMeteringEnv

    env = RampMeteringEnv()
    for seed in range(8):
        y, info = env.reset(seed=seed)
        env.action_space.seed(seed)
        done = False
        while not done:
            y, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert np.all(np.isfinite(y)) and np.isfinite(reward)
            done = terminated or truncated
    env = BoundaryControlEnv("rd-exp", normalize_actions=True, relative_reward=True, horizon=0.5)
    assert tuple(env.action_space.low) == (-1.0,) and tuple(env.action_space.high) == (1.0,)
    env.reset(seed=3)
    env.step(np.array([0.5], np.float32))
    assert env.held[0, 0] == 0.5 * env.u_max
    rewards, done = [], False
    while not done:  # the largest input all along: the plant runs away
        y, reward, terminated, truncated, info = env.step(np.array([1.0], np.float32))
        assert np.all(np.isfinite(y))
        rewards.append(reward)
        done = terminated or truncated
    assert min(rewards) >= -(REWARD_CAP + env.effort_weight) * env.bench.h and info["state_norm"] > 10 * env.norm0
