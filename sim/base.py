"""The interface every benchmark module implements, and the shared parabolic stepping.

A benchmark owns its grid, its plant and its observer.  The time loop lives in
`sim.simulate` and is the same for all three: it calls `plant_step`, `measure` and
`observer_step` once per internal step and keeps a frame every `steps_per_frame` steps.

States inside a solver are in the benchmark's own working representation (the unknown
nodes of a parabolic grid, the conservative variables of ARZ); `to_frame`/`from_frame`
convert to the dataset layout [B, nx, S].
"""
from __future__ import annotations

import numpy as np

from sim.linear import LinearPropagator


# No state or measurement of these benchmarks comes near this magnitude (their design-variant
# datasets stay within 1e3: rd-exp's open-loop growth reaches 857); a larger finite value is a
# fault or a forgery, not an operating point.
VALUE_LIMIT = 1e6


def hook(ref: str):
    """The function a benchmark's hook names as "module:function", imported when first asked:
    a hook may live in a module that builds on the benchmark's own (sim.closed_loop on this
    one, sim.arz_ramp on arz), and naming it keeps the import graph free of circles."""
    import importlib  # (the named module is the point: imported on use)

    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


class Benchmark:
    """Base class: subclasses set the attributes below and implement the methods."""

    name: str
    variant: str
    x: np.ndarray  # node positions [nx]
    h: float  # measurement interval (frame spacing)
    n_frames: int  # K: frames 1..K follow the initial frame 0
    steps_per_frame: int  # internal solver steps per measurement interval
    state_names: tuple[str, ...]
    measurement_names: tuple[str, ...]
    scheme: str  # human-readable name of the time discretisation
    chunks_in_processes = False  # generate's default: solve chunks in worker processes
    params_class: type  # the parameter dataclass: `--param KEY=VALUE` names its fields
    time_varying: bool = False  # the observer's gains depend on t: neural models get a time input
    derived_channel_names: tuple[str, ...] = ()  # input channels computed from the measurements
    input_names: tuple[str, ...] = ()  # actuated boundary inputs (the closed loop); () for none
    # functional coefficients per instance (rd-var's lam(x)): a dataset's `coeffs` [N, nx, P]
    # ([N, K+1, nx, P] when they drift), `instance_coeffs()`; () for none
    coeff_names: tuple[str, ...] = ()
    kernel_gains = False  # the observer's gains come from a kernel solve per instance (`gains()`: rd-var)
    control_damping: float = 0.0  # the state feedback's target damping c (w_t = eps w_xx - c w)
    closed_loop_horizon: float = 0.0  # seconds: the closed-loop simulation's default horizon

    @staticmethod
    def derived_channels(y):
        """Channels derived from the measurements y [..., M] -> [..., D] (numpy or torch:
        slicing and arithmetic only); the neural observers append them to their inputs."""
        return y[..., :0]

    @property
    def nx(self) -> int:
        return len(self.x)

    @property
    def dt(self) -> float:
        return self.h / self.steps_per_frame

    @property
    def closed_loop_frames(self) -> int:
        """Frames of the closed-loop simulation's default horizon."""
        return int(round(self.closed_loop_horizon / self.h))

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_frames + 1) * self.h

    def params_dict(self) -> dict:
        raise NotImplementedError

    def instance_params(self) -> dict[str, np.ndarray]:
        """Per-instance parameters stored as `param_<name>` keys (empty for most)."""
        return {}

    def instance_coeffs(self) -> np.ndarray | None:
        """The functional coefficients of the instances, [B, nx, P] or [B, K+1, nx, P]
        (`coeff_names`); None for a benchmark without them."""
        return None

    @classmethod
    def sample_instance_params(cls, rng: np.random.Generator, n: int, **overrides) -> dict[str, np.ndarray]:
        """Draw per-instance parameters (constructor keywords) before the initial states."""
        return {}

    # --- initial conditions -------------------------------------------------------
    def sample_initial_state(self, rng: np.random.Generator, n: int, ic: str) -> np.ndarray:
        raise NotImplementedError

    def sample_initial_estimate(self, rng: np.random.Generator, n: int) -> np.ndarray:
        raise NotImplementedError

    def default_initial_estimate(self, n: int) -> np.ndarray:
        return np.zeros((n, self.nx, len(self.state_names)))

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) per state field [S]: what a plausible state of this benchmark can be.
        The runtime refuses a reset or a takeover state outside them and withholds such an
        estimate.  Default: magnitudes up to VALUE_LIMIT."""
        s = len(self.state_names)
        return np.full(s, -VALUE_LIMIT), np.full(s, VALUE_LIMIT)

    def measurement_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) per measurement [M]; the runtime rejects a frame outside them."""
        m = len(self.measurement_names)
        return np.full(m, -VALUE_LIMIT), np.full(m, VALUE_LIMIT)

    def prepare(self, n: int = 0) -> None:
        """Build what the observer's internal step n needs now (the runtime times a coefficient
        update's build apart from its gains).  Default: nothing is built ahead."""

    def observer_for(self, y: np.ndarray) -> "Benchmark":
        """The benchmark whose observer serves a stream whose first measurements are y [B, M]
        (a streaming observer knows its plant only from the stream).  Default: itself."""
        return self

    # --- many streams as one batch (the streaming observer of a fleet) --------------
    instance_axis = 0  # the axis of a state array that runs over instances

    def stack_key(self):
        """Benchmarks with equal keys can step their instances as one batch (`stacked`).
        Default: only instances of this very object (they share its operators)."""
        return id(self)

    @classmethod
    def stacked(cls, benches: list["Benchmark"]) -> "Benchmark":
        """One benchmark whose instances are those of `benches`, in order (equal stack keys).
        Default: the shared object itself."""
        return benches[0]

    def stack_states(self, states: list):
        """The states of single instances as one batch state."""
        if isinstance(states[0], tuple):
            return tuple(np.concatenate(parts, axis=self.instance_axis) for parts in zip(*states))
        return np.concatenate(states, axis=self.instance_axis)

    def instance_state(self, state, i: int):
        """Instance i of a batch state, as a batch of one."""
        pick = (slice(None),) * self.instance_axis + (slice(i, i + 1),)
        if isinstance(state, tuple):
            return tuple(a[pick] for a in state)
        return state[pick]

    # --- dynamics -----------------------------------------------------------------
    def from_frame(self, frame: np.ndarray):
        raise NotImplementedError

    def to_frame(self, state) -> np.ndarray:
        raise NotImplementedError

    def plant_step(self, state, n: int):
        """Advance the plant from internal step n to n + 1."""
        raise NotImplementedError

    def model_step(self, state, n: int, w=None):
        """The observer's model without its output injection, from internal step n to n + 1
        (with an actuated benchmark's input w [B, P]): how an estimate is carried over a
        measurement that is not to be trusted (the runtime's innovation gate)."""
        return self.plant_step(state, n)

    def measure(self, state) -> np.ndarray:
        """Boundary measurements of a plant state, [B, M]."""
        raise NotImplementedError

    def predicted_measurement(self, state, w=None) -> np.ndarray:
        """What the sensors would read [B, M] from this state (an observer's) with the input w
        [B, P] applied (an actuated benchmark's feedthrough; None: U = 0)."""
        return self.measure(state)

    def observer_step(self, state, n: int, y_now: np.ndarray, y_next: np.ndarray, w=None):
        """Advance the observer from internal step n to n + 1 given y(t_n), y(t_{n+1}) (and an
        actuated benchmark's input w [B, P] held over the step; None: U = 0)."""
        raise NotImplementedError

    def observer_frame(self, state, n: int, y_prev: np.ndarray, y_next: np.ndarray):
        """The observer over the whole frame from internal step n (a frame's first step), y
        interpolated linearly from y_prev to y_next as `StreamingObserver.step` does, where the
        benchmark composes its steps into one; None: step by step."""
        return None

    # --- the hooks of the runtime's loops (issue 35): `edge-observer plant`, `run --control` and
    # `replay --drift` ask the benchmark's class, so that they name no benchmark and a plug-in's
    # loop closes as a built-in's does
    @classmethod
    def closes_loop(cls) -> bool:
        """Whether `edge-observer plant` can run this benchmark's plant in a closed loop
        (`actuated_plant`).  Default: it has actuated boundary inputs."""
        return bool(cls.input_names)

    @classmethod
    def loop_model_benchmark(cls) -> str:
        """The benchmark of the models that observe this benchmark's loop.  Default: its own."""
        return cls.name

    # "module:function" (cls, seed, dataset, instance, disturbance) -> the plant of one loop
    loop_plant = "sim.closed_loop:actuated_plant"

    @classmethod
    def actuated_plant(cls, seed: int | None = None, dataset=None, instance: int = 0, disturbance: str = "none"):
        """The plant of one closed loop for `edge-observer plant` (`loop_plant`'s function): its
        initial state from `dataset`'s `instance` (a dataset of this benchmark) or drawn with
        `seed` (the paper's family); an object with `bench`, `inputs`, `safe_input`, `frame`,
        `measure`, `substep`, `norm`, `coeffs` and `input_in_frame` (`sim.closed_loop.ActuatedPlant`
        is the reference).  ValueError (one line) for data of another benchmark or a disturbance
        not modelled."""
        return hook(cls.loop_plant)(cls, seed, dataset, instance, disturbance)

    @classmethod
    def safe_input(cls) -> np.ndarray:
        """[P] the input a plant holds when its controller is silent (the actuator watchdog) and
        before the first U.  Default: zero, the open loop of the datasets."""
        return np.zeros(len(cls.input_names))

    # Coefficient-conditioned models whose U is a law of the plant's own coefficients (arz-var's
    # ramp meter): "module:function" (coeffs [nx, P]) -> law, law(estimate [nx, S]) -> U (float),
    # or None: a closed-loop model then carries its state feedback in its metadata (control_gain).
    coefficient_law: str | None = None
    # Coefficients with a drift model (rd-var's lam, `replay --drift`): "module:function"
    # (coeffs0 [nx, P], rng, rate, frames, h, every) -> [frames + 1, nx, P], or None: no drift model.
    drift_path: str | None = None

    def check_state(self, state, n: int, which: str) -> float | None:
        """Raise a clear error when a state is no longer valid (non-finite, CFL);
        returns the CFL number where the scheme has one."""
        arrays = state if isinstance(state, tuple) else (state,)
        for a in arrays:
            if not np.all(np.isfinite(a)):
                bad = int(np.argwhere(~np.isfinite(a))[0][0])
                raise FloatingPointError(
                    f"{self.name}: {which} state of instance {bad} is not finite at t = {n * self.dt:.6g}")
        return None


class ParabolicBenchmark(Benchmark):
    """A linear parabolic plant and observer on the unknown nodes of a 1-D grid.

    Subclasses provide the plant operator A, the measurement row c (y = c . u), the
    observer's injection gain b(t) (u_hat' = A u_hat + b (y - c . u_hat)) and which
    nodes are unknowns.  Stepping is the theta
    method with LU-prefactorised propagators shared by plant, observer, the batched
    solver and the streaming form.
    """

    state_names = ("u",)
    measurement_names = ("y",)
    unknown: slice  # which nodes of the frame are solver unknowns

    def _setup(self, variant: str, variants: tuple[str, ...], params, unknown: slice) -> None:
        """The common grid on [0, 1]: nx nodes, n_frames frames over T."""
        if variant not in variants:
            raise ValueError(f"{self.name}: unknown variant {variant!r} (choose from {', '.join(variants)})")
        self.variant, self.p, self.unknown = variant, params, unknown
        self.x = np.linspace(0.0, 1.0, params.nx)
        self.dx = self.x[1] - self.x[0]
        self.h = params.T / params.n_frames
        self.n_frames = params.n_frames
        self.steps_per_frame = params.steps_per_frame

    def _build_propagators(self, theta_schedule) -> None:
        self._theta = theta_schedule
        a, c = self.plant_operator(), self.measurement_row()
        self._plant = LinearPropagator(a, c, None, self.dt, False)
        # an actuated benchmark's observer takes the applied input (w = None: U = 0, the datasets')
        inputs = (self.input_matrix(), self.input_feedthrough()) if self.input_names else (None, None)
        self._observer = LinearPropagator(a, c, self.observer_gain, self.dt, self.time_varying, self.gain_step_key,
                                          *inputs)

    def gain_step_key(self, n: int) -> int:
        """The internal step whose observer matrices step n shares: n itself for a gain that
        changes at every step (subclasses clamp it where the gain stops changing)."""
        return n

    def theta(self, n: int) -> float:
        return self._theta(n)

    def plant_operator(self) -> np.ndarray:
        raise NotImplementedError

    def measurement_row(self) -> np.ndarray:
        raise NotImplementedError

    def observer_gain(self, t: float) -> np.ndarray:
        raise NotImplementedError

    def error_operator(self, t: float = 0.0) -> np.ndarray:
        """A - b(t) c^T: the generator of the estimation error e = u - u_hat."""
        return self.plant_operator() - np.outer(self.observer_gain(t), self.measurement_row())

    def from_frame(self, frame: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(frame[:, self.unknown, 0], dtype=np.float64)

    def to_frame(self, state: np.ndarray) -> np.ndarray:
        frame = np.zeros((state.shape[0], self.nx, 1))
        frame[:, self.unknown, 0] = state
        return frame

    def plant_step(self, state, n):
        return self._plant.step(state, n, self.theta(n))

    def model_step(self, state, n, w=None):
        if w is None:
            return self.plant_step(state, n)
        if getattr(self, "_model", None) is None:  # the plant with its input (built when first needed)
            self._model = LinearPropagator(self.plant_operator(), self.measurement_row(), None, self.dt, False,
                                           inputs=self.input_matrix(), feedthrough=self.input_feedthrough())
        return self._model.step(state, n, self.theta(n), w=np.asarray(w, np.float64))

    def measure(self, state):
        return (state @ self.measurement_row())[:, None]

    def observer_step(self, state, n, y_now, y_next, w=None):
        """`w` [B, P]: the boundary input held over the step (None: U = 0)."""
        return self._observer.step(state, n, self.theta(n), y_now[:, 0], y_next[:, 0], w)

    # --- actuation (the closed loop, sim/closed_loop.py): U = 0 is the open loop of the datasets
    def reaction(self) -> np.ndarray:
        """lam on the grid x [nx]: the coefficient the kernels are designed for."""
        raise NotImplementedError

    def input_matrix(self) -> np.ndarray:
        """E [unknowns, P]: how the boundary inputs enter the discretised plant and observer."""
        raise NotImplementedError

    def input_feedthrough(self) -> np.ndarray:
        """d [P]: y = c . u + d . U (a Dirichlet input seen by a flux measurement)."""
        return np.zeros(len(self.input_names))

    def predicted_measurement(self, state, w=None) -> np.ndarray:
        y = self.measure(state)
        return y if w is None else y + (np.asarray(w, np.float64) @ self.input_feedthrough())[:, None]

    def control_row(self, damping: float | None = None) -> np.ndarray:
        """The backstepping state feedback as a row over a frame's nodes [nx]: U = row . u,
        for the target w_t = eps w_xx - c w, c = damping or `control_damping`
        (`sim.kernels.control_gains`)."""
        raise NotImplementedError

    def frame_with_input(self, state: np.ndarray, w: np.ndarray) -> np.ndarray:
        """A frame of a state whose boundary input is w [B, P] (a Dirichlet input is a node
        value; a Neumann one is not)."""
        return self.to_frame(state)

