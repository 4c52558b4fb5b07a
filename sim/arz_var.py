"""arz-var: the arz road with its own equilibrium density rho*, equilibrium speed v* and
relaxation time tau per instance (issue 22's heterogeneous traffic fleet).

The equations, scheme, boundaries, measurement and observer are arz's (`sim.arz`).  What
differs per instance:
- rho* ~ U(rho_star_low, rho_star_high) and v* ~ U(v_star_low, v_star_high) independently.  The
  free-flow speed v_m stays the road's speed limit (a parameter); the jam density follows from
  the equilibrium, rho_m = rho* / (1 - v* / v_m), so that V(rho*) = v*.  (A road's lanes and
  vehicle mix set rho_m; the characteristic speeds v* and v* - p(rho*) = v_m (1 - 2 rho* / rho_m)
  then stay inside arz's range, and so does the explicit scheme's CFL number.)
- tau ~ U(tau_low, tau_high).
The observer's gains are closed form in (rho*, v*, tau): no kernel solve, so the instance's
constants only change what `sim.arz` evaluates.

Data: the constants are the dataset's `coeffs` [N, nx, 3] (`coeff_names` rho_star, v_star,
tau), constant along x, and its `param_rho_star`, `param_v_star`, `param_tau`.  A benchmark
built from coefficient fields ([B, nx] each, as the runtime receives them) refuses a field that
is not constant along x.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.arz import Arz, ArzParams


@dataclass(frozen=True)
class ArzVarParams(ArzParams):
    rho_star_low: float = 0.10
    rho_star_high: float = 0.13
    v_star_low: float = 10.0  # m/s: below ~9.8 (tau 40-80) rho* nears rho_m and the 10 % initial waves leave the CFL limit
    v_star_high: float = 13.0
    tau_low: float = 40.0  # s
    tau_high: float = 70.0


def _per_instance(name: str, value, default: float) -> np.ndarray:
    """A constant per instance [B] from a scalar, [B], or a field [B, nx] constant along x."""
    v = np.asarray(default if value is None else value, dtype=np.float64)
    if v.ndim == 2:
        if v.shape[1] and np.any(np.abs(v - v[:, :1]) > 1e-6 * np.abs(v[:, :1])):
            raise ValueError(f"arz-var: {name} is a constant of the road: its field must be constant along x")
        v = v[:, 0]
    v = np.atleast_1d(v)
    if v.ndim != 1 or not np.all(np.isfinite(v)) or not np.all(v > 0):
        raise ValueError(f"arz-var: {name} must be positive and finite, one value per instance (got shape {v.shape})")
    return v


class ArzVar(Arz):
    name = "arz-var"
    params_class = ArzVarParams
    coeff_names = ("rho_star", "v_star", "tau")

    @classmethod
    def loop_model_benchmark(cls) -> str:
        return ArzVar.name  # the metered road (a subclass) is observed by arz-var's models

    coefficient_law = "sim.arz_ramp:road_law"  # the ramp meter's, of each road's own constants

    def __init__(self, variant: str = "design", rho_star=None, v_star=None, tau=None, **overrides):
        """rho_star, v_star, tau: per instance, [B] (or fields [B, nx] constant along x, the
        runtime's coefficient frames); None: arz's (rho* 0.12, v* = arz's V(rho*), tau 60)."""
        p = ArzVarParams(**overrides)
        rho = _per_instance("rho_star", rho_star, 0.12)
        v = _per_instance("v_star", v_star, 0.0) if v_star is not None else p.v_m * (1 - rho / p.rho_m)
        tau = _per_instance("tau", tau, p.tau)
        rho, v, tau = np.broadcast_arrays(rho, v, tau)
        if np.any(v >= p.v_m):
            raise ValueError(f"arz-var: v_star must stay below the free-flow speed v_m = {p.v_m}")
        self._given = (v, tau)
        super().__init__(variant, rho_star=rho, **overrides)

    def _road_constants(self, p):
        v, tau = self._given
        return (self.rho_star / (1 - v[None] / p.v_m)), tau[None].copy()

    def instance_params(self):
        return {"rho_star": self.rho_star[0], "v_star": self.v_star[0], "tau": self.tau[0]}

    def instance_coeffs(self) -> np.ndarray:
        """`coeffs` [B, nx, 3]: (rho*, v*, tau) of every instance at every node."""
        c = np.stack([self.rho_star[0], self.v_star[0], self.tau[0]], axis=-1)  # [B, 3]
        return np.repeat(c[:, None], self.nx, axis=1)

    @classmethod
    def sample_instance_params(cls, rng, n, **overrides):
        p = ArzVarParams(**overrides)
        for name in ("rho_star", "v_star", "tau"):
            lo, hi = getattr(p, f"{name}_low"), getattr(p, f"{name}_high")
            if not 0 < lo <= hi:
                raise ValueError(f"arz-var: the range of {name} needs 0 < {name}_low <= {name}_high (got {lo}..{hi})")
        if p.v_star_high >= p.v_m:
            raise ValueError(f"arz-var: v_star_high must stay below v_m = {p.v_m}")
        return {"rho_star": rng.uniform(p.rho_star_low, p.rho_star_high, n),
                "v_star": rng.uniform(p.v_star_low, p.v_star_high, n),
                "tau": rng.uniform(p.tau_low, p.tau_high, n)}

    def state_bounds(self):
        """arz's bounds at the largest jam density among the instances."""
        return np.array([0.0, -self.p.v_m]), np.array([2 * float(np.max(self.rho_m)), 2 * self.p.v_m])

    def observer_for(self, y):
        """The observer's constants are the plant's stated coefficients, not read from the stream."""
        if np.atleast_2d(y).shape[0] != self.rho_star.shape[1]:
            raise ValueError(f"arz-var: {np.atleast_2d(y).shape[0]} streams for {self.rho_star.shape[1]} instance(s)")
        return self

    def stack_key(self):
        """Instances that differ only in their constants step together (rows over B)."""
        return ("arz-var", self.variant, tuple(sorted(self._overrides.items())))

    @classmethod
    def stacked(cls, benches):
        first = benches[0]
        cat = lambda a: np.concatenate([getattr(b, a)[0] for b in benches])  # noqa: E731
        return cls(first.variant, rho_star=cat("rho_star"), v_star=cat("v_star"), tau=cat("tau"), **first._overrides)
