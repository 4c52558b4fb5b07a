"""The actuated benchmarks as Gymnasium environments (the ecosystem's standard interface;
PDEControlGym is the anchor), for controller design and reinforcement learning on the same
plants the observers are trained on.  Optional: `pip install edge-observer[gym]`.

    env = BoundaryControlEnv("rd-exp")        # or "rd-pt"; gymnasium.make("edge_observer/rd-exp")
    env = RampMeteringEnv()                    # arz's outlet ramp meter; "edge_observer/arz-ramp"
    y, info = env.reset(seed=0)
    y, reward, terminated, truncated, info = env.step(np.array([U]))

- observation: the boundary measurements y [M] (what an output-feedback controller has);
  `info["state"]` is the plant frame, `info["state_norm"]` its L2 norm;
- action: U [P], held over one frame (zero-order hold), clipped to +-`u_max`; with
  `normalize_actions` the action space is [-1, 1] and U = action x u_max (what PPO's Gaussian
  policy expects);
- reward: -(||u||^2 + `effort_weight` U^2) h, the LQ cost of the frame; with `relative_reward`
  -(min(||u||^2 / ||u_0||^2, REWARD_CAP) + `effort_weight` (U / u_max)^2) h: of order h per frame
  whatever the initial state, bounded on a diverging episode (the absolute cost reached 1e24 and
  PPO's value loss overflowed);
- terminated when the state norm has grown `sim.closed_loop.DIVERGED`-fold or the plant's state
  stops being finite (the episode ends on the last finite observation: an observation is never
  NaN or Inf); truncated at `horizon` seconds (default the benchmark's closed-loop horizon).
The plant is `sim.closed_loop.ActuatedPlant` (with its disturbances), so the environment and
the closed-loop simulation are one plant.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim import make_benchmark
from sim.closed_loop import DIVERGED, ActuatedPlant

REWARD_CAP = 1e4  # relative_reward: the state term's bound (a plant 100x its initial norm)
NON_FINITE_PENALTY = -1e6  # the reward of the step that ends an episode on a non-finite state


class BoundaryControlEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, benchmark: str = "rd-exp", u_max: float = 1e4, horizon: float | None = None,
                 disturbance: str = "none", ic: str = "paper", effort_weight: float = 1e-3,
                 normalize_actions: bool = False, relative_reward: bool = False):
        """
        Parameters
        ----------
        benchmark : "rd-exp" or "rd-pt" (an actuated benchmark)
        u_max : the actuator's bound |U| <= u_max (the action space)
        horizon : seconds per episode (default the benchmark's closed-loop horizon)
        disturbance : "none", "source" or "mismatch" (`sim.closed_loop`)
        ic : the initial-state family of the benchmark
        effort_weight : weight of U^2 against ||u||^2 in the reward
        normalize_actions : actions in [-1, 1], U = action x u_max
        relative_reward : the cost relative to the initial state's norm and the actuator's bound
        """
        self.bench = make_benchmark(benchmark, "design")
        self.u_max, self.normalize_actions, self.relative_reward = u_max, normalize_actions, relative_reward
        if not self.bench.input_names:
            raise ValueError(f"{benchmark} has no actuated input")
        self.disturbance, self.ic, self.effort_weight = disturbance, ic, effort_weight
        self.frames = int(round((horizon or self.bench.closed_loop_horizon) / self.bench.h))
        p, m = len(self.bench.input_names), len(self.bench.measurement_names)
        bound = 1.0 if normalize_actions else u_max
        self.action_space = spaces.Box(-bound, bound, (p,), np.float32)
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
        self.norm0, self.last = info["state_norm"], (y, info)
        return y, info

    def step(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(1, -1), self.action_space.low, self.action_space.high)
        u = a * self.u_max if self.normalize_actions else a
        self.held = u
        with np.errstate(over="ignore", invalid="ignore"):
            self.plant.step(u)
            y, info = self._observe()
        self.k += 1
        if not (np.all(np.isfinite(y)) and np.isfinite(info["state_norm"])):  # the last finite observation ends it
            y, info = self.last
            return y, NON_FINITE_PENALTY, True, False, {**info, "non_finite": True}
        self.last = (y, info)
        if self.relative_reward:
            state = min(info["state_norm"] ** 2 / max(self.norm0, 1e-300) ** 2, REWARD_CAP)
            reward = -(state + self.effort_weight * float(np.sum((u / self.u_max) ** 2))) * self.bench.h
        else:
            reward = -(info["state_norm"] ** 2 + self.effort_weight * float(np.sum(u**2))) * self.bench.h
        terminated = info["state_norm"] > DIVERGED * self.norm0
        truncated = self.k >= self.frames
        return y, float(reward) if np.isfinite(reward) else NON_FINITE_PENALTY, bool(terminated), bool(truncated), info


class RampMeteringEnv(gym.Env):
    """arz's road with its outlet ramp meter (`sim.arz_ramp`), one road of the arz-var family per
    episode (its own rho*, v*, tau, in `info["road"]`).

    - observation: y = (y_q, y_v, y_out) [3] (the outlet flow is the metered one);
    - action: the outlet-speed target v~_L [1] (m/s from v*), held over a frame (2 s); the meter
      turns it into a flow at every solver step from its outlet measurement, as in the loops
      (`sim.arz_ramp.meter_frame`).  The minimum-time law's action is
      `MinimumTimeLaw(env.road).outlet_speed(info["state"][None])`;
    - reward: -(||deviation||^2 + effort_weight int U^2 dt / q*^2) h, the deviation relative to
      (rho*, v*) (`deviation_norms`);
    - terminated when the plant leaves the scheme's range (CFL, density); truncated at `horizon`."""

    metadata = {"render_modes": []}

    def __init__(self, target_max: float = 5.0, u_max: float | None = None, horizon: float = 300.0,
                 ic: str = "paper", effort_weight: float = 1e-3):
        """
        Parameters
        ----------
        target_max : the action's bound |v~_L| <= target_max (m/s)
        u_max : the meter's flow bound |U| <= u_max (veh/s; default none)
        horizon : seconds per episode
        ic : the initial-state family
        effort_weight : weight of the metered flow (relative to q*) against the deviation
        """
        from sim.arz_ramp import RampMeteredArz

        self.u_max, self.ic, self.effort_weight = u_max, ic, effort_weight
        self.frames = int(round(horizon / RampMeteredArz().h))
        self.action_space = spaces.Box(-target_max, target_max, (1,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.road = None

    def _observe(self):
        from sim.arz_ramp import deviation_norms

        frame = self.road.to_frame(self.x)
        norm = float(deviation_norms(self.road, frame)[0])
        return self.y.astype(np.float32)[0], {"state": frame[0], "state_norm": norm, "t": self.k * self.road.h,
                                              "road": dict(self.constants)}

    def reset(self, *, seed=None, options=None):
        from sim.arz_ramp import RampMeteredArz
        from sim.arz_var import ArzVar

        super().reset(seed=seed)
        self.constants = {k: float(v[0]) for k, v in ArzVar.sample_instance_params(self.np_random, 1).items()}
        self.road = RampMeteredArz(**{k: [v] for k, v in self.constants.items()})
        self.x = self.road.from_frame(self.road.sample_initial_state(self.np_random, 1, self.ic))
        self.y, self.n, self.k = self.road.measure(self.x), 0, 0
        self.last = self._observe()
        return self.last

    def step(self, action):
        from sim.arz_ramp import meter_frame

        target = np.clip(np.asarray(action, np.float64).reshape(1), self.action_space.low, self.action_space.high)
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # (a blow-up ends the episode below)
                self.x, self.n, self.y, _, flows = meter_frame(self.road, self.road, self.x, self.n, self.y, target,
                                                               self.u_max)
            self.road.check_state(self.x, self.n, "plant")
        except (ValueError, FloatingPointError, ArithmeticError):
            self.k += 1
            return self.last[0], NON_FINITE_PENALTY, True, False, {**self.last[1], "left_range": True}
        self.k += 1
        y, info = self._observe()
        if not (np.all(np.isfinite(y)) and np.isfinite(info["state_norm"])):  # the last finite observation ends it
            return self.last[0], NON_FINITE_PENALTY, True, False, {**self.last[1], "non_finite": True}
        self.last = (y, info)
        q = float(self.road.q_star[0, 0])
        effort = float(np.mean((flows / q) ** 2))
        reward = -(info["state_norm"] ** 2 + self.effort_weight * effort) * self.road.h
        info["flow_rms"] = float(np.sqrt(np.mean(flows**2)))
        return y, float(reward), False, self.k >= self.frames, info


def register() -> None:
    """`gymnasium.make("edge_observer/rd-exp")`, `"edge_observer/rd-pt"` and `"edge_observer/arz-ramp"`."""
    for name in ("rd-exp", "rd-pt"):
        if f"edge_observer/{name}" not in gym.registry:
            gym.register(f"edge_observer/{name}", entry_point=BoundaryControlEnv, kwargs={"benchmark": name})
    if "edge_observer/arz-ramp" not in gym.registry:
        gym.register("edge_observer/arz-ramp", entry_point=RampMeteringEnv)
register()  # on import: gym.make("edge_observer/rd-exp") after `import sim.gym_env`, or gym.make("sim.gym_env:edge_observer/rd-exp")
