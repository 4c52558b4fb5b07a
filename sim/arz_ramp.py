"""Outlet ramp metering of the arz road (issue 21): a minimum-time boundary law for the
linearised ARZ system, and its closed loop on the nonlinear plant.

The plant (`RampMeteredArz`): arz's road (each instance its own rho*, v*, tau, as arz-var's)
whose outlet flow is metered, q(L, t) = q* + U(t), where arz holds rho(L) = rho*.  U = 0 is a
constant outflow q*.  The outlet density follows from the metered flow and the outgoing
characteristic's invariant (the congested root of rho (w - p(rho)) = q).

The law.  Around (rho*, v*), with w = v + p(rho) and p' = dp/drho at rho* (gamma = 1), the
linearised system is diagonal in (w~, v~):

    w~_t + v* w~_x = -w~ / tau,          w~(0, t) = (lambda2 / v*) v~(0, t)   (inflow q* fixed)
    v~_t + lambda2 v~_x = -w~ / tau,     lambda2 = v* - rho* p' < 0           (congested)

and the metered flow sets v~(L) = (v* w~(L) - p' U) / lambda2.  Along the v~-characteristic
that leaves x = L at t, d v~ / ds = -w~ / tau, so the outlet speed

    v~_L(t) = (1 / tau) int_0^{T2} w~(L - |lambda2| s, t + s) ds,     T2 = L / |lambda2|,

makes v~(0, t + T2) = 0; from then on no w~ enters, w~ leaves after T1 = L / v* and v~ after a
further T2: the linearised loop is at rest after t_f = T1 + 2 T2 (about 100 s at arz's design
point).  The w~ on that path is a linear function of the present state (w~ travels right at v*
with decay 1/tau; what enters at x = 0 is the v~ already on the road), so v~_L = k_rho . rho~ +
k_v . v~, a row over the nodes per instance (`MinimumTimeLaw`), computed once by a linear
predictor of the characteristics on the grid.  The network loop sends v~_L once a frame and
holds it; the meter converts it to a flow at its own rate (the solver's step) from its local
outlet measurement, U = rho* v~_L + v* (w~_L - v~_L) / p', w~_L from (y_v, y_out): a local loop
at the detector, the way a ramp meter runs.
"""
from __future__ import annotations

import numpy as np

from sim.arz_var import ArzVar
from sim.kernels import trapezoid_weights


class RampMeteredArz(ArzVar):
    """arz-var's road with the outlet flow metered: q(L, t) = q* + U (`outlet_flow`, [B] veh/s)."""

    closed_loop_horizon = 300.0  # s: three times the design point's rest time t_f

    def __init__(self, variant: str = "design", **kwargs):
        super().__init__(variant, **kwargs)
        self.outlet_flow = np.zeros(self.rho_star.shape[1])

    def plant_outlet_density(self, z_n):
        """The congested root of rho (w - p(rho)) = q* + U, w = z_n + v_m the outgoing invariant."""
        w, a = z_n + self.p.v_m, self.p.v_m / self.rho_m[0]  # p(rho) = a rho (gamma = 1)
        q = self.q_star[0] + self.outlet_flow
        return (w + np.sqrt(np.maximum(w * w - 4 * a * q, 0.0))) / (2 * a)

    def characteristics(self):
        """Per instance [B]: (v*, |lambda2|, p', 1 / tau) of the linearisation."""
        if self.p.gamma != 1:
            raise ValueError("arz ramp metering: the law is derived for gamma = 1")
        p1 = self.p.v_m / self.rho_m[0]
        return self.v_star[0], p1 * self.rho_star[0] - self.v_star[0], p1, 1.0 / self.tau[0]

    def rest_time(self) -> np.ndarray:
        """t_f = L / v* + 2 L / |lambda2| [B]: the linearised closed loop is at rest after it."""
        c1, c2, _, _ = self.characteristics()
        return self.p.L / c1 + 2 * self.p.L / c2


class MinimumTimeLaw:
    """v~_L = k_rho . (rho - rho*) + k_v . (v - v*) per instance (module docstring), and the
    meter's flow for a held v~_L from the outlet measurement.

    bench: the road(s) the law is designed for (its constants: a mismatched plant keeps the
    design's law).  cfl: the predictor's step as a fraction of dx over the faster speed."""

    def __init__(self, bench: RampMeteredArz, cfl: float = 0.25):
        self.bench = bench
        rows = [self._row(i, cfl) for i in range(bench.rho_star.shape[1])]
        self.k_rho = np.stack([r[0] for r in rows])  # [B, nx]
        self.k_v = np.stack([r[1] for r in rows])

    def _row(self, i: int, cfl: float):
        """Road i's row.  The predictor is linear: the state S = [w~; v~] on the grid steps as
        S_{k+1} = A S_k (w~ moves right at v* and decays, what enters at x = 0 is r0 v~(0); v~
        moves left at |lambda2|, forced by -w~ / tau; linear interpolation at the feet of the
        characteristics), and the law is the path integral sum_k q_k c_k . S_k of w~ at the
        points x = L - |lambda2| k dt (trapezoid weights q_k, interpolation rows c_k).  From S_0
        = I the row is sum_k q_k c_k A^k, summed backwards (Horner) with A^T applied to one
        vector a step: O(steps nx^2) instead of carrying every basis state."""
        b = self.bench
        c1, c2, p1, sigma = (a[i] for a in b.characteristics())
        x, dx, length, nx = b.x, b.dx, b.p.L, b.nx
        r0 = -c2 / c1  # w~(0) = (lambda2 / v*) v~(0)
        steps = int(np.ceil(length / c2 / (cfl * dx / max(c1, c2))))
        dt = length / c2 / steps

        def interp(xq):  # [len(xq), nx]: linear interpolation on the grid at the points xq
            j = np.clip(np.searchsorted(x, xq) - 1, 0, nx - 2)
            s = (xq - x[j]) / dx
            m = np.zeros((len(xq), nx))
            m[np.arange(len(xq)), j] += 1 - s
            m[np.arange(len(xq)), j + 1] += s
            return m

        back, ahead = x - c1 * dt, x + c2 * dt
        inside_b, inside_a = back >= 0, ahead <= length
        decay = np.exp(-sigma * dt)
        b_w = interp(np.maximum(back, 0.0)) * inside_b[:, None] * decay  # w~ from w~
        b_v = np.zeros((nx, nx))
        b_v[~inside_b, 0] = r0 * decay  # w~ entering at x = 0 from v~(0)
        f_v = interp(np.minimum(ahead, length)) * inside_a[:, None]  # v~ from v~ (nothing enters at x = L)
        paths = interp(length - c2 * dt * np.arange(steps + 1))  # [steps + 1, nx]
        weights = np.full(steps + 1, dt * sigma)
        weights[[0, steps]] *= 0.5
        lam_w, lam_v = weights[steps] * paths[steps], np.zeros(nx)
        for k in range(steps - 1, -1, -1):  # lam <- q_k c_k + A^T lam
            lam_w, lam_v = weights[k] * paths[k] + b_w.T @ lam_w - sigma * dt * lam_v, b_v.T @ lam_w + f_v.T @ lam_v
        return p1 * lam_w, lam_w + lam_v  # w~ = v~ + p' rho~

    def of_road(self, i: int, road: RampMeteredArz) -> "MinimumTimeLaw":
        """Road i's law alone, for `road` (that road's own one-instance benchmark)."""
        law = MinimumTimeLaw.__new__(MinimumTimeLaw)
        law.bench, law.k_rho, law.k_v = road, self.k_rho[i:i + 1], self.k_v[i:i + 1]
        return law

    def outlet_speed(self, frames: np.ndarray) -> np.ndarray:
        """v~_L [B] of states (or estimates) [B, nx, 2] (rho, v)."""
        b = self.bench
        d_rho, d_v = frames[..., 0] - b.rho_star.T, frames[..., 1] - b.v_star.T
        return np.einsum("bx,bx->b", self.k_rho, d_rho) + np.einsum("bx,bx->b", self.k_v, d_v)

    def flow(self, v_target: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The meter's U [B] for a held v~_L (`meter_flow` on the law's road)."""
        return meter_flow(self.bench, v_target, y)


def meter_flow(road: RampMeteredArz, v_target: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The meter's U [B] that sets the outlet speed v~_L, from its outlet measurement y [B, M]
    (y_v, y_out): U = rho* v~_L + v* (w~_L - v~_L) / p'."""
    c1, _, p1, _ = road.characteristics()
    w_l = (y[:, 1] - road.v_star[0]) + p1 * (y[:, 2] / y[:, 1] - road.rho_star[0])
    return road.rho_star[0] * v_target + c1 * (w_l - v_target) / p1


def deviation_norms(bench: RampMeteredArz, frames: np.ndarray) -> np.ndarray:
    """|| ((rho - rho*) / rho*, (v - v*) / v*) || over x (trapezoid rule) of frames [B, ..., nx, 2]."""
    shape = (-1,) + (1,) * (frames.ndim - 3) + (1,)
    d_rho = (frames[..., 0] - bench.rho_star[0].reshape(shape)) / bench.rho_star[0].reshape(shape)
    d_v = (frames[..., 1] - bench.v_star[0].reshape(shape)) / bench.v_star[0].reshape(shape)
    return np.sqrt((d_rho**2 + d_v**2) @ trapezoid_weights(bench.x))


def meter_frame(plant: RampMeteredArz, road: RampMeteredArz, x, n: int, y_now: np.ndarray, target, u_max=None,
                observer=None):
    """One frame of a metered road (one road): at every solver step the meter's flow for the
    held outlet-speed target v~_L [1] (None: U = 0; `road`: the design the meter converts with)
    from the outlet measurement, saturated at
    |U| <= u_max, then the plant's step, and the observer's (`observer`: (its road, its state),
    or None).  Returns (x, n, y_now, the observer's state or None, the frame's flows [steps])."""
    flows = []
    obs = None if observer is None else observer[1]
    for _ in range(plant.steps_per_frame):
        x, y_next, u = meter_step(plant, road, x, n, y_now, target, u_max)
        flows.append(u[0])
        if observer is not None:
            obs = observer[0].observer_step(obs, n, y_now, y_next)
        y_now, n = y_next, n + 1
    return x, n, y_now, obs, np.array(flows)


def meter_step(plant: RampMeteredArz, road: RampMeteredArz, x, n: int, y_now: np.ndarray, target, u_max=None):
    """One solver step of a metered road: the meter's flow for the held target v~_L [1] (None:
    U = 0) from the outlet measurement y_now, saturated at |U| <= u_max, then the plant's step.
    Returns (x, y after the step, U [1])."""
    u = np.zeros(1) if target is None else meter_flow(road, target, y_now)
    if u_max is not None:
        u = np.clip(u, -u_max, u_max)
    plant.outlet_flow = u
    x = plant.plant_step(x, n)
    return x, plant.measure(x), u


class MeteredRoad:
    """One metered road stepped in real time (`edge-observer plant --benchmark arz`), with the
    interface of `sim.closed_loop.ActuatedPlant`: `substep(held)`, `measure(held)`,
    `frame(held)`, `norm(held)`; `held` [1, 1] is the outlet-speed target v~_L the network
    sent (0 until the first: the meter holds v*, as `simulate_ramp_loop`'s delayed frames do).
    `u_max` saturates the meter's flow.  The meter's local loop runs inside
    `substep` at the solver's step, as in `meter_frame`.  What the node publishes: y alone (the
    metered flow reaches the observer through y_out, so the frame carries no input) and the
    road's constants (`coeffs` [nx, 3], the conditioned model's input: `stated`'s, by default the
    road's own)."""

    inputs = 1  # values in a `u` frame: v~_L
    input_in_frame = False

    def __init__(self, road: RampMeteredArz, u0: np.ndarray, u_max: float | None = None,
                 stated: RampMeteredArz | None = None):
        if road.rho_star.shape[1] != 1:
            raise ValueError("a metered road node runs one road")
        self.bench, self.u_max = road, u_max
        self.x = road.from_frame(np.asarray(u0, np.float64).reshape(1, road.nx, 2))
        self.y = road.measure(self.x)
        self.n = 0
        self.coeffs = (stated or road).instance_coeffs()[0]
        self.safe_input = np.zeros((1, self.inputs))  # v~_L = 0: the meter holds v* (the outflow q*)

    def substep(self, held: np.ndarray) -> None:
        self.x, self.y, _ = meter_step(self.bench, self.bench, self.x, self.n, self.y, held[:, 0], self.u_max)
        self.bench.check_state(self.x, self.n, "plant")
        self.n += 1

    def measure(self, held: np.ndarray) -> np.ndarray:
        return self.y[0]

    def frame(self, held: np.ndarray) -> np.ndarray:
        return self.bench.to_frame(self.x)

    def norm(self, held: np.ndarray) -> np.ndarray:
        return deviation_norms(self.bench, self.frame(held))


def metered_road(seed: int | None = None, dataset=None, instance: int = 0, disturbance: str = "none",
                 u_max: float | None = None) -> MeteredRoad:
    """The plant node's road: drawn from arz-var's family with its initial state (`seed`, as
    `observer-sim closed-loop arz` draws its first road), or an arz-var dataset's `instance`
    (its constants and initial state).  `mismatch`: the road's tau is 1.2 times the constants
    it states (what the observer and the law are given)."""
    if disturbance not in DISTURBANCES:
        raise ValueError(f"disturbance {disturbance!r} is not modelled on a metered road (choose from {', '.join(DISTURBANCES)})")
    if dataset is None:
        rng = np.random.default_rng(seed or 0)
        stated = ArzVar.sample_instance_params(rng, 1)
        road = RampMeteredArz(**stated)
        u0 = road.sample_initial_state(rng, 1, "paper")
    else:
        if dataset.benchmark != "arz-var" or dataset.coeffs is None:
            raise ValueError(f"a metered road takes an arz-var dataset (its roads' constants), not {dataset.benchmark}")
        c = dataset.coeffs[instance] if dataset.coeffs.ndim == 3 else dataset.coeffs[instance, 0]
        stated = {n: c[0, j:j + 1].astype(np.float64) for j, n in enumerate(ArzVar.coeff_names)}
        road = RampMeteredArz(**stated)
        u0 = dataset.u[instance, :1].astype(np.float64)
    if disturbance == "mismatch":  # it states its constants, not what it is
        return MeteredRoad(RampMeteredArz(**dict(stated, tau=stated["tau"] * (1 + MISMATCH))), u0, u_max, stated=road)
    return MeteredRoad(road, u0, u_max)


def metered_road_of(cls, seed=None, dataset=None, instance: int = 0, disturbance: str = "none") -> MeteredRoad:
    """Arz's `loop_plant`: `edge-observer plant --benchmark arz` runs a metered road."""
    return metered_road(seed, dataset, instance, disturbance)


def road_law(coeffs: np.ndarray):
    """ArzVar's `coefficient_law`: the minimum-time law of a road's own constants (coeffs
    [nx, 3], constant along x); law(estimate [nx, 2]) -> the outlet-speed target v~_L."""
    c = np.asarray(coeffs, np.float64).reshape(-1, len(ArzVar.coeff_names))[0]
    law = MinimumTimeLaw(RampMeteredArz(**{n: c[i:i + 1] for i, n in enumerate(ArzVar.coeff_names)}))

    def target(estimate: np.ndarray) -> float:
        return float(law.outlet_speed(np.asarray(estimate, np.float64).reshape(1, law.bench.nx, 2))[0])
    return target


FEEDBACKS = ("state", "pde", "neural", "open")
DISTURBANCES = ("none", "mismatch")
MISMATCH = 0.2  # the plant's tau is (1 + delta) the design's, delta +0.2 on even instances, -0.2 on odd


def simulate_ramp_loop(design: RampMeteredArz, u0: np.ndarray, feedback: str, frames: int, delay: int = 0,
                       u_max: float | None = None, disturbance: str = "none", neural=None):
    """Closed loops of the roads of `design` from the states u0 [B, nx, 2] for `frames` frames
    (`sim.closed_loop.LoopResult`): frame k's state (`state`) or PDE-observer estimate (`pde`,
    the observer given the measurements, which carry the metered flow) gives v~_L, applied from
    frame k + delay, held; the meter's flow U (saturated at |U| <= u_max) follows the outlet
    measurement at every solver step; `open`: U = 0 (the outflow held at q*).  `neural`: an
    observer with `start(u_hat0 [1, nx, 2], coeffs [1, nx, 3])` and `step(y [1, M])` (the
    runtime's `RoadObserver`), one step a frame, started at the road's equilibrium.  `mismatch`: the
    plant's tau is off by +-20 % (module constant), the law and observer keep the design's.
    An instance whose plant leaves the scheme's range (CFL, density) diverges there; the others
    go on (each road is its own loop)."""
    from sim.closed_loop import LoopResult

    if feedback not in FEEDBACKS:
        raise ValueError(f"arz: unknown feedback {feedback!r} (choose from {', '.join(FEEDBACKS)})")
    if (feedback == "neural") != (neural is not None):
        raise ValueError("arz: the neural feedback needs a neural observer (an arz-var model: the roads' constants "
                         "are its input), and only it takes one")
    if disturbance not in DISTURBANCES:
        raise ValueError(f"disturbance {disturbance!r} is not modelled on a metered road (choose from {', '.join(DISTURBANCES)})")
    if delay < 0 or frames < 1 or (u_max is not None and not u_max > 0):
        raise ValueError("delay must be >= 0, frames >= 1 and u_max > 0")
    nb = u0.shape[0]
    law = MinimumTimeLaw(design)
    consts = {k: design.instance_params()[k] for k in ("rho_star", "v_star", "tau")}
    overrides = dict(design._overrides)
    norms, inputs = np.full((nb, frames + 1), np.nan), np.zeros((nb, frames + 1))
    u_frames, est = np.full((nb, frames + 1, design.nx, 2), np.nan), None
    measured = np.full((nb, frames + 1, len(design.measurement_names)), np.nan)
    if feedback in ("pde", "neural"):
        est = np.full_like(u_frames, np.nan)
    diverged = np.full(nb, -1)
    for i in range(nb):
        one = {k: v[i:i + 1] for k, v in consts.items()}
        road = RampMeteredArz(**one, **overrides)  # the design of road i (observer, law)
        tau = one["tau"] * (1 + (MISMATCH if i % 2 == 0 else -MISMATCH)) if disturbance == "mismatch" else one["tau"]
        plant = RampMeteredArz(**dict(one, tau=tau), **overrides)
        mine = law.of_road(i, road)
        x = plant.from_frame(u0[i:i + 1])
        obs = road.from_frame(road.default_initial_estimate(1))
        if neural is not None:  # started as the PDE observer is: at the road's equilibrium
            neural.start(road.default_initial_estimate(1), road.instance_coeffs())
        y_now = plant.measure(x)
        pending = [np.zeros(1) for _ in range(delay)]
        n = 0
        try:
            for k in range(frames + 1):
                u_frames[i, k] = plant.to_frame(x)[0]
                measured[i, k] = y_now[0]
                if est is not None and (neural is None or k == 0):
                    est[i, k] = road.to_frame(obs)[0]
                if k == frames:
                    break
                target = mine.outlet_speed(u_frames[i, k:k + 1] if feedback == "state" else est[i, k:k + 1]) \
                    if feedback != "open" else None
                if target is not None:
                    pending.append(target)
                    target = pending.pop(0)
                x, n, y_now, obs, flows = meter_frame(plant, road, x, n, y_now, target, u_max,
                                                       (road, obs) if est is not None and neural is None else None)
                inputs[i, k] = np.sqrt(np.mean(np.square(flows)))  # the frame's RMS flow (effort: its square times h)
                plant.check_state(x, n, "plant")
                if neural is not None:  # one step a frame, from the frame's measurement (its outlet flow included)
                    est[i, k + 1] = neural.step(y_now)[0]
                    if not np.all(np.isfinite(est[i, k + 1])):
                        raise FloatingPointError("arz: the neural estimate is not finite")
                elif est is not None:
                    road.check_state(obs, n, "observer")
        except (ValueError, FloatingPointError, ArithmeticError):  # CFL, density: this road's loop diverged
            diverged[i] = k
        norms[i] = deviation_norms(road, u_frames[i:i + 1])[0]
        if diverged[i] >= 0:
            norms[i, diverged[i] + 1:] = np.nan
    return LoopResult(np.arange(frames + 1) * design.h, norms, inputs, u_frames, est,
                      float(np.max(design.rest_time())), diverged, y=measured)


def metered_dataset(n: int, seed: int, feedback: str = "pde", neural=None, ic: str = "paper"):
    """An arz-var dataset of metered roads in closed loop (arz-var's horizon, 120 frames): the
    roads drawn from arz-var's family, their loops under the law on the PDE observer's estimate
    (`pde`) or on `neural`'s (the states a neural loop visits), labelled by the PDE observer of
    the same measurements (which carry the metered flow: the observer needs no input channel).
    Roads that diverge are dropped (counted in the metadata)."""
    import json

    from sim.dataset import Dataset
    from sim.generate import _meta

    if feedback not in ("pde", "neural"):
        raise ValueError(f"arz-var --control: {feedback!r} (choose pde or neural: the law on an estimate)")
    rng = np.random.default_rng(seed)
    roads = RampMeteredArz(**ArzVar.sample_instance_params(rng, n))
    u0 = roads.sample_initial_state(rng, n, ic)
    frames = roads.n_frames
    loop = simulate_ramp_loop(roads, u0, feedback, frames, neural=neural)
    if feedback == "neural":  # the labels: the PDE observer of the loop's own measurements
        from sim.simulate import StreamingObserver

        labels = np.empty_like(loop.u)
        for i in np.flatnonzero(loop.diverged_at < 0):
            one = RampMeteredArz(**{k: v[i:i + 1] for k, v in roads.instance_params().items()}, **roads._overrides)
            st = StreamingObserver(one, one.default_initial_estimate(1), y0=loop.y[i, :1])
            labels[i, 0] = one.to_frame(st.state)[0]
            for k in range(1, frames + 1):
                labels[i, k] = st.step(loop.y[i, k:k + 1])[0]
    else:
        labels = loop.estimates
    keep = loop.diverged_at < 0
    meta = _meta(roads, "arz-var", "design", seed, ic, int(keep.sum()), False, None)
    meta["coeff_names"] = list(roads.coeff_names)
    meta["closed_loop"] = {"feedback": feedback, "actuation": "outlet ramp metering (sim/arz_ramp.py)",
                           "diverged": int((~keep).sum()), "model": getattr(neural, "name", None)}
    json.dumps(meta)
    params = {k: v[keep] for k, v in roads.instance_params().items()}
    return Dataset(roads.x.astype(np.float64), roads.times.astype(np.float64), loop.u[keep].astype(np.float32),
                   labels[keep].astype(np.float32), loop.y[keep].astype(np.float32), meta, params, None,
                   roads.instance_coeffs()[keep])
