"""The actuated benchmarks as Gymnasium environments (the ecosystem's standard interface;
PDEControlGym is the anchor), for controller design and reinforcement learning on the same
plants the observers are trained on.  Optional: `pip install edge-observer[gym]`.

    env = BoundaryControlEnv("rd-exp")        # or "rd-pt"; gymnasium.make("edge_observer/rd-exp")
    y, info = env.reset(seed=0)
    y, reward, terminated, truncated, info = env.step(np.array([U]))

- observation: the boundary measurements y [M] (what an output-feedback controller has);
  `info["state"]` is the plant frame, `info["state_norm"]` its L2 norm;
- action: U [P], held over one frame (zero-order hold), clipped to +-`u_max`;
- reward: -(||u||^2 + `effort_weight` U^2) h, the LQ cost of the frame;
- terminated when the state norm has grown `sim.closed_loop.DIVERGED`-fold; truncated at
  `horizon` seconds (default the benchmark's closed-loop horizon).
The plant is `sim.closed_loop.ActuatedPlant` (with its disturbances), so the environment and
the closed-loop simulation are one plant.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import make_benchmark
from sim.closed_loop import DIVERGED, ActuatedPlant


class BoundaryControlEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, benchmark: str = "rd-exp", u_max: float = 1e4, horizon: float | None = None,
                 disturbance: str = "none", ic: str = "paper", effort_weight: float = 1e-3):
        """
        Parameters
        ----------
        benchmark : "rd-exp" or "rd-pt" (an actuated benchmark)
        u_max : the actuator's bound |U| <= u_max (the action space)
        horizon : seconds per episode (default the benchmark's closed-loop horizon)
        disturbance : "none", "source" or "mismatch" (`sim.closed_loop`)
        ic : the initial-state family of the benchmark
        effort_weight : weight of U^2 against ||u||^2 in the reward
        """
        self.bench = make_benchmark(benchmark, "design")
        if not self.bench.input_names:
            raise ValueError(f"{benchmark} has no actuated input")
        self.disturbance, self.ic, self.effort_weight = disturbance, ic, effort_weight
        self.frames = int(round((horizon or self.bench.closed_loop_horizon) / self.bench.h))
        p, m = len(self.bench.input_names), len(self.bench.measurement_names)
        self.action_space = spaces.Box(-u_max, u_max, (p,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (m,), np.float32)
        self.plant = None

    def _observe(self):
        y = self.plant.measure(self.held).astype(np.float32)
        norm = float(self.plant.norm(self.held)[0])
        return y, {"state": self.plant.frame(self.held)[0], "state_norm": norm, "t": self.k * self.bench.h}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        u0 = self.bench.sample_initial_state(self.np_random, 1, self.ic)
        self.plant = ActuatedPlant(self.bench, u0, self.disturbance)
        self.held = np.zeros((1, self.action_space.shape[0]))
        self.k = 0
        y, info = self._observe()
        self.norm0 = info["state_norm"]
        return y, info

    def step(self, action):
        u = np.clip(np.asarray(action, np.float64).reshape(1, -1), self.action_space.low, self.action_space.high)
        self.held = u
        self.plant.step(u)
        self.k += 1
        y, info = self._observe()
        reward = -(info["state_norm"] ** 2 + self.effort_weight * float(np.sum(u**2))) * self.bench.h
        terminated = not np.isfinite(info["state_norm"]) or info["state_norm"] > DIVERGED * self.norm0
        truncated = self.k >= self.frames
        return y, float(reward) if np.isfinite(reward) else -np.inf, bool(terminated), bool(truncated), info


def register() -> None:
    """`gymnasium.make("edge_observer/rd-exp")` and `"edge_observer/rd-pt"`."""
    for name in ("rd-exp", "rd-pt"):
        if f"edge_observer/{name}" not in gym.registry:
            gym.register(f"edge_observer/{name}", entry_point=BoundaryControlEnv, kwargs={"benchmark": name})
