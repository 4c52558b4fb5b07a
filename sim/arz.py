"""arz: Aw-Rascle-Zhang traffic plant with the backstepping density/velocity observer
(Yu, Gan, Bayen, Krstic); spec section 3.

Conservative variables (rho, yc) with yc = rho (v - V(rho)):
    rho_t + (yc + rho V)_x = S_rho,   yc_t + (yc (yc / rho + V))_x = -yc / tau + S_yc
Two-step (Richtmyer) Lax-Wendroff at interior nodes, boundaries through the outgoing
characteristic, per-instance equilibrium (rho*, v* = V(rho*)).  The observer's
injection S is driven by the output error e_L = y_out - hat rho(L) y_v at t_n.
The CFL number max |lambda| dt / dx is checked on the running state of plant and
observer; past `cfl_max` the solver stops with a clear message.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.base import Benchmark
from sim.fields import sine_series


class CflError(ValueError):
    """The configuration is unstable for the explicit scheme."""


@dataclass(frozen=True)
class ArzParams:
    L: float = 500.0
    v_m: float = 40.0
    rho_m: float = 0.16
    tau: float = 60.0
    gamma: float = 1.0
    T: float = 240.0
    nx: int = 101
    dt: float = 0.1
    h: float = 2.0
    rho_star_low: float = 0.11
    rho_star_high: float = 0.12
    ic_amplitude: float = 0.1
    cfl_max: float = 0.9
    gain_scale: float = 1.0  # 1: the design; 0: no injection; -1: flipped (experiments)


class Arz(Benchmark):
    name = "arz"
    variant = "design"
    scheme = "two-step Lax-Wendroff (Richtmyer), characteristic boundaries"
    state_names = ("rho", "v")
    measurement_names = ("y_q", "y_v", "y_out")
    params_class = ArzParams
    derived_channel_names = ("rho_out",)

    @staticmethod
    def derived_channels(y):
        """The outlet density y_out / y_v = rho*, which sets the observer's gains."""
        return y[..., 2:3] / y[..., 1:2]
    chunks_in_processes = True  # elementwise numpy, one core per process

    # arz's loop (`edge-observer plant --benchmark arz`) is a ramp-metered road of arz-var's
    # family (sim/arz_ramp.py), observed by arz-var's road-conditioned models
    @classmethod
    def closes_loop(cls) -> bool:
        return cls is Arz  # arz-var and its metered road are that loop's parts, not loops of their own

    @classmethod
    def loop_model_benchmark(cls) -> str:
        return "arz-var"

    loop_plant = "sim.arz_ramp:metered_road_of"

    def __init__(self, variant: str = "design", rho_star=0.12, **overrides):
        if variant != "design":
            raise ValueError(f"arz: unknown variant {variant!r} (only 'design')")
        self.p = p = self.params_class(**overrides)
        self._overrides = overrides
        self.x = np.linspace(0.0, p.L, p.nx)
        self.dx = self.x[1] - self.x[0]
        self.h = p.h
        self.steps_per_frame = int(round(p.h / p.dt))
        self.n_frames = int(round(p.T / p.h))
        if abs(self.steps_per_frame * p.dt - p.h) > 1e-9 * p.h or abs(self.n_frames * p.h - p.T) > 1e-9 * p.T:
            raise ValueError(f"arz: h = {p.h} must be a multiple of dt = {p.dt} and divide T = {p.T}")
        # per-instance constants as rows [1, B]: solver arrays are [nx, B] (x-major), so
        # that every slice along x is a contiguous block and numpy's loops run over B
        self.rho_star = np.atleast_1d(np.asarray(rho_star, dtype=np.float64))[None, :]
        # the road's constants: floats here, rows [1, B] where they differ per instance (arz-var)
        self.rho_m, self.tau = self._road_constants(p)
        self.v_star = self.V(self.rho_star)
        self.q_star = self.rho_star * self.v_star
        self.p_star = self.pressure(self.rho_star)
        # the injection of e_L into (rho, yc) at the half-step (nodes i+1/2, scaled dt/2)
        # and the full step (interior nodes, scaled dt): S_yc = gamma p* S_rho + rho* S_v
        x_half = 0.5 * (self.x[1:] + self.x[:-1])
        self._injection = {}
        for key, xs, scale in (("half", x_half, 0.5 * p.dt), ("full", self.x[1:-1], p.dt)):
            profile = p.gain_scale * scale * np.exp((p.L - xs[:, None]) / (self.tau * self.v_star)) / self.tau
            s_rho = profile / self.v_star
            s_v = -profile / self.rho_star
            self._injection[key] = (s_rho, p.gamma * self.p_star * s_rho + self.rho_star * s_v)
        lam1, lam2 = self.characteristic_speeds(self.rho_star, self.v_star)
        cfl = np.maximum(np.abs(lam1), np.abs(lam2)).max() * p.dt / self.dx
        if cfl > p.cfl_max:
            raise CflError(f"arz: CFL number {cfl:.3f} at equilibrium exceeds {p.cfl_max} "
                           f"(dt = {p.dt}, dx = {self.dx}); reduce dt")

    def _road_constants(self, p):
        """(rho_m, tau): the jam density and the relaxation time, one for every instance."""
        return p.rho_m, p.tau

    @staticmethod
    def _against(c, a):
        """A road constant against an array: a row [1, B] meets an array over instances [B]
        as [B] (a boundary node's values); a float or a row against [nx, B] as it is."""
        return c[0] if np.ndim(c) == 2 and np.ndim(a) == 1 else c

    @property
    def dt(self) -> float:
        return self.p.dt

    def params_dict(self) -> dict:
        return asdict(self.p)

    def instance_params(self):
        return {"rho_star": self.rho_star[0], "v_star": self.v_star[0]}

    @classmethod
    def sample_instance_params(cls, rng, n, **overrides):
        p = ArzParams(**overrides)
        return {"rho_star": rng.uniform(p.rho_star_low, p.rho_star_high, n)}

    # --- model functions ----------------------------------------------------------
    def pressure(self, rho):
        r = rho / self._against(self.rho_m, rho)
        return self.p.v_m * (r if self.p.gamma == 1 else r**self.p.gamma)

    def V(self, rho):
        return self.p.v_m - self.pressure(rho)

    def inverse_pressure(self, pres):
        r = pres / self.p.v_m
        return self._against(self.rho_m, pres) * (r if self.p.gamma == 1 else r ** (1 / self.p.gamma))

    def characteristic_speeds(self, rho, v):
        return v, v - self.p.gamma * self.pressure(rho)

    def flux(self, rho, yc):
        vel = self.V(rho)
        return yc + rho * vel, yc * (yc / rho + vel)

    # --- frames -------------------------------------------------------------------
    def from_frame(self, frame):
        rho, v = (np.array(frame[..., i].T, dtype=np.float64, order="C") for i in (0, 1))
        return rho, rho * (v - self.V(rho))

    def to_frame(self, state):
        rho, yc = state
        return np.stack([rho.T, (yc / rho + self.V(rho)).T], axis=-1)

    # --- stepping -----------------------------------------------------------------
    def interior_step(self, rho, yc, e_l=None):
        """Richtmyer Lax-Wendroff at the interior nodes; returns (rho, yc) there and the
        half-step density flux (for the discrete mass balance).  Arrays are [nx, B]."""
        dt, dx, tau = self.p.dt, self.dx, self.tau
        c = dt / dx
        f1, f2 = self.flux(rho, yc)
        rho_h = 0.5 * (rho[1:] + rho[:-1])
        rho_h -= (0.5 * c) * (f1[1:] - f1[:-1])
        yc_h = (0.5 - dt / (4 * tau)) * (yc[1:] + yc[:-1])
        yc_h -= (0.5 * c) * (f2[1:] - f2[:-1])
        if e_l is not None:
            s_rho, s_yc = self._injection["half"]
            rho_h += s_rho * e_l
            yc_h += s_yc * e_l
        g1, g2 = self.flux(rho_h, yc_h)
        rho_new = rho[1:-1] - c * (g1[1:] - g1[:-1])
        yc_new = yc[1:-1] - c * (g2[1:] - g2[:-1])
        yc_new -= (dt / (2 * tau)) * (yc_h[1:] + yc_h[:-1])
        if e_l is not None:
            s_rho, s_yc = self._injection["full"]
            rho_new += s_rho * e_l
            yc_new += s_yc * e_l
        return rho_new, yc_new, g1

    def _assemble(self, rho_in, yc_in, q_in, v_out):
        """Full arrays from interior values and the boundary data; v_out None = plant outlet."""
        m, b = rho_in.shape
        rho = np.empty((m + 2, b))
        yc = np.empty((m + 2, b))
        rho[1:-1], yc[1:-1] = rho_in, yc_in
        v1 = yc_in[0] / rho_in[0] + self.V(rho_in[0])
        v2 = yc_in[1] / rho_in[1] + self.V(rho_in[1])
        v0 = 2 * v1 - v2  # lambda2 < 0 leaves at x = 0: extrapolate its invariant v
        rho[0] = q_in / v0
        yc[0] = rho[0] * (v0 - self.V(rho[0]))
        z_n = 2 * yc_in[-1] / rho_in[-1] - yc_in[-2] / rho_in[-2]  # lambda1 leaves at x = L
        if v_out is None:
            rho[-1] = self.plant_outlet_density(z_n)
        else:  # observer: hat v(L) = y_v, density from the extrapolated invariant
            rho[-1] = self.inverse_pressure(z_n - v_out + self.p.v_m)
        yc[-1] = rho[-1] * z_n
        return rho, yc

    def plant_outlet_density(self, z_n):
        """The plant's density at x = L given the outgoing invariant z_n = yc / rho there [B]:
        held at rho* (a metered outlet sets its flow instead: `sim.arz_ramp`)."""
        return self.rho_star[0]

    def plant_step(self, state, n):
        rho_in, yc_in, _ = self.interior_step(*state)
        return self._assemble(rho_in, yc_in, self.q_star[0], None)

    instance_axis = 1  # solver arrays are [nx, B]

    def stack_key(self):
        """Instances that differ only in rho* step together: the gains are rows over B."""
        return ("arz", self.variant, tuple(sorted(self._overrides.items())))

    @classmethod
    def stacked(cls, benches):
        first = benches[0]
        return cls(first.variant, rho_star=np.concatenate([b.rho_star[0] for b in benches]), **first._overrides)

    def state_bounds(self):
        """Densities in [0, 2 rho_m] and speeds in [-v_m, 2 v_m]: twice the physical range (a
        density above rho_m or a speed above v_m is already a jam or a violation of the model,
        so an estimate past these is no estimate)."""
        return np.array([0.0, -self.p.v_m]), np.array([2 * self.p.rho_m, 2 * self.p.v_m])

    def observer_for(self, y):
        """The observer's gains depend on rho*, which the plant holds at its outlet: rho* =
        y_out / y_v of the stream's first frame (the neural models derive the same channel)."""
        y = np.atleast_2d(np.asarray(y, dtype=np.float64))
        return Arz(self.variant, rho_star=y[:, 2] / y[:, 1], **self._overrides)

    def measure(self, state):
        rho, yc = state
        v0 = yc[0] / rho[0] + self.V(rho[0])
        v_l = yc[-1] / rho[-1] + self.V(rho[-1])
        return np.stack([rho[0] * v0, v_l, rho[-1] * v_l], axis=1)

    def output_error(self, state, y):
        """e_L = y_out - hat rho(L) y_v, as a row [1, B]."""
        return (y[:, 2] - state[0][-1] * y[:, 1])[None, :]

    def observer_step(self, state, n, y_now, y_next):
        rho_in, yc_in, _ = self.interior_step(*state, e_l=self.output_error(state, y_now))
        return self._assemble(rho_in, yc_in, y_next[:, 0], y_next[:, 1])

    def check_state(self, state, n, which):
        rho, yc = state
        v = yc / rho + self.V(rho)
        lam1, lam2 = self.characteristic_speeds(rho, v)
        speed = max(-lam1.min(), lam1.max(), -lam2.min(), lam2.max())
        cfl = speed * self.p.dt / self.dx
        if not (cfl <= self.p.cfl_max and rho.min() > 0):  # written so that NaN fails too
            if not np.isfinite(cfl) or not rho.min() > 0:
                super().check_state(state, n, which)
                raise FloatingPointError(f"arz: {which} density is not positive at t = {n * self.p.dt:.1f} s")
            bad = int(np.argmax(np.maximum(np.abs(lam1), np.abs(lam2)).max(axis=0)))
            raise CflError(f"arz: {which} CFL number {cfl:.3f} exceeds {self.p.cfl_max} at t = {n * self.p.dt:.1f} s "
                           f"(instance {bad}, dt = {self.p.dt}, dx = {self.dx}); the run is unstable, reduce dt")
        return float(cfl)

    # --- initial conditions -------------------------------------------------------
    def sample_initial_state(self, rng, n, ic):
        rho_s, v_s = self.rho_star.T, self.v_star.T  # [B, 1] against frames [B, nx]
        a = self.p.ic_amplitude
        if ic == "paper":
            shift = rng.uniform(0, 1, (n, 1))
            wave = np.sin(3 * np.pi * (self.x[None] / self.p.L - shift))
        elif ic == "smooth":
            k = np.arange(1, 5)  # vanishes at both ends: q(0) = q* and rho(L) = rho* to first order
            wave = sine_series(rng, n, self.x, k * np.pi / self.p.L, 0.5 / k)
        else:
            raise ValueError(f"arz: unknown initial-condition family {ic!r}")
        return np.stack([rho_s * (1 + a * wave), v_s * (1 - a * wave)], axis=-1)

    def default_initial_estimate(self, n):
        ones = np.ones((n, self.nx))
        return np.stack([self.rho_star.T * ones, self.v_star.T * ones], axis=-1)

    def sample_initial_estimate(self, rng, n):
        k = np.arange(1, 5)
        wave = sine_series(rng, n, self.x, k * np.pi / self.p.L, 0.5 / k)
        a = self.p.ic_amplitude
        return np.stack([self.rho_star.T * (1 + a * wave), self.v_star.T * (1 + a * wave)], axis=-1)
