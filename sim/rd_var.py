"""rd-var: the rd-exp plant, boundary conditions and measurement with a per-instance reaction
coefficient lam(x) (issue 22); its observer's gains come from the numerical kernel solver.

    u_t = eps u_xx + lam(x) u,  u(0) = 0,  u_x(1) = 0,  y = u(1)
    u_hat_t = eps u_hat_xx + lam u_hat + p1(x) (y - u_hat(1)),  u_hat_x(1) = p10 (y - u_hat(1))

with (p1, p10) = `sim.kernels.observer_gains(lam on the grid)`: the error system decays like
the target w_t = eps w_xx (rate eps pi^2 / 4) for every lam.  The grid, time scheme and initial
conditions are rd-exp's (`sim.rd_exp`).

The family (`RdVarParams`, every range a `--param`): a share `sech2_fraction` of the instances
is rd-exp's lam = 2 eps alpha^2 sech^2(alpha x - beta) with alpha ~ U(alpha_low, alpha_high),
beta ~ U(beta_low, beta_high); the rest are cosine series

    lam(x) = m (1 + sum_{k=1..K} a_k cos(k pi x)),  m ~ U(mean_low, mean_high),
    a_k = amp z_k / (k H_K),  z_k ~ U(-1, 1),  H_K = sum 1/k

so that lam >= (1 - amp) m > 0 and int_0^1 lam = m.  With the defaults (mean in [8, 20],
amp 0.5) lam >= 4 > eps pi^2 / 4: every instance is open-loop unstable.

Drift (`drift` > 0): lam(x, t) moves slowly, one value per frame (or every `drift_every`
frames), held over the frame's interval: the series' mean and coefficients (the sech^2 instances' alpha and beta) take a
random walk whose relative step per frame is N(0, drift^2 h) (drift: relative change per
sqrt(second)), reflected into the family's ranges.  The plant and the exact-gain observer
both follow it; the observer's gains are re-solved every frame.

Data: `instance_coeffs()` is the array `coeffs` of a dataset, [N, nx, 1] (with drift
[N, K+1, nx, 1]), named by `coeff_names`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.kernels import ObserverGains, observer_gains
from sim.linear import LinearPropagator
from sim.rd_exp import RdExp, RdExpParams, lam as sech2_lam


@dataclass(frozen=True)
class RdVarParams:
    eps: float = 1.0
    T: float = 0.125
    nx: int = 101
    n_frames: int = 100
    steps_per_frame: int = 4
    damping_steps: int = 1
    mean_low: float = 8.0  # the cosine family's mean of lam
    mean_high: float = 20.0
    modes: int = 4  # cosine terms K
    amp: float = 0.5  # sum |a_k| <= amp < 1: lam stays positive
    sech2_fraction: float = 0.25  # share of instances from rd-exp's sech^2 family
    alpha_low: float = 3.0
    alpha_high: float = 5.0
    beta_low: float = 1.5
    beta_high: float = 2.5
    drift: float = 0.0  # relative random-walk rate per sqrt(second); 0: constant lam
    drift_every: int = 1  # frames between the values a drifting lam takes (a plant whose parameters are re-sent every M frames)
    refine: int = 2  # the kernel solver's grid is dx / refine (1e-5 relative on p1 at nx = 101)


def _cosine_lam(x, m, a):
    """m [n] (1 + a [n, K] . cos(k pi x)) on x [nx] -> [n, nx]."""
    k = np.arange(1, a.shape[-1] + 1)
    return m[:, None] * (1 + a @ np.cos(np.pi * np.outer(k, x)))


def _reflect(v, low, high):
    """Values reflected into [low, high] (a random walk that stays in the family)."""
    span = high - low
    r = np.mod(v - low, 2 * span)
    return low + np.where(r > span, 2 * span - r, r)


def sample_family(p: RdVarParams, rng: np.random.Generator, n: int, x: np.ndarray) -> np.ndarray:
    """lam [n, nx] (drift 0) or [n, K+1, nx] on the grid x, drawn from the family."""
    if p.mean_low <= 0 or p.mean_high < p.mean_low or not 0 <= p.amp < 1 or p.modes < 1:
        raise ValueError(f"rd-var: the family needs 0 < mean_low <= mean_high, 0 <= amp < 1, modes >= 1 "
                         f"(got mean {p.mean_low}..{p.mean_high}, amp {p.amp}, modes {p.modes})")
    if not 0 <= p.sech2_fraction <= 1 or p.drift < 0 or p.drift_every < 1:
        raise ValueError(f"rd-var: sech2_fraction must be in [0, 1], drift >= 0 and drift_every >= 1 "
                         f"(got {p.sech2_fraction}, {p.drift}, {p.drift_every})")
    sech2 = rng.uniform(size=n) < p.sech2_fraction
    alpha = rng.uniform(p.alpha_low, p.alpha_high, n)
    beta = rng.uniform(p.beta_low, p.beta_high, n)
    m = rng.uniform(p.mean_low, p.mean_high, n)
    harmonic = np.sum(1.0 / np.arange(1, p.modes + 1))
    z = rng.uniform(-1, 1, (n, p.modes))
    steps = p.n_frames if p.drift > 0 else 0
    step = p.drift * np.sqrt(p.T / p.n_frames)
    out = np.empty((n, steps + 1, len(x)))
    for k in range(steps + 1):
        if k:  # one random-walk step of every parameter, relative to its own range
            alpha = _reflect(alpha + step * (p.alpha_high - p.alpha_low) * rng.standard_normal(n), p.alpha_low, p.alpha_high)
            beta = _reflect(beta + step * (p.beta_high - p.beta_low) * rng.standard_normal(n), p.beta_low, p.beta_high)
            m = _reflect(m * (1 + step * rng.standard_normal(n)), p.mean_low, p.mean_high)
            z = _reflect(z + 2 * step * rng.standard_normal(z.shape), -1.0, 1.0)
        cos = _cosine_lam(x, m, p.amp * z / (np.arange(1, p.modes + 1) * harmonic))
        bell = sech2_lam(RdExpParams(eps=p.eps, alpha=alpha[:, None], beta=beta[:, None]), x[None])
        out[:, k] = np.where(sech2[:, None], bell, cos)
    if steps and p.drift_every > 1:  # held between updates: frame k takes the value of frame k - k % M
        out = out[:, np.arange(steps + 1) - np.arange(steps + 1) % p.drift_every]
    return out if steps else out[:, 0]


class RdVar(RdExp):
    name = "rd-var"
    input_names = ()  # not actuated (the closed loop is rd-exp's and rd-pt's)
    coeff_names = ("lam",)
    kernel_gains = True
    params_class = RdVarParams
    scheme = RdExp.scheme + "; per-instance gains from sim.kernels"
    chunks_in_processes = True  # the kernel solves are per instance: one core per process

    drift_path = "sim.rd_var:lam_drift_path"  # `replay --drift`

    def __init__(self, variant: str = "design", lam=None, gains=None, **overrides):
        """`lam`: values on the grid, [nx] or [B, nx] (constant) or [B, K+1, nx] (one per frame,
        held over the frame's interval); None: rd-exp's sech^2 lam (alpha 4, beta 2).
        `gains`: (p1 [B, nx], p10 [B]) to run the observer with instead of the kernel solver's
        (the neural-gains backend; constant lam only)."""
        params = RdVarParams(**overrides)
        self._setup(variant, ("design",), params, unknown=slice(1, params.nx))
        if lam is None:
            lam = sech2_lam(RdExpParams(eps=params.eps), self.x)
        lam = np.asarray(lam, dtype=np.float64)
        lam = lam[None] if lam.ndim == 1 else lam
        lam = lam[:, None] if lam.ndim == 2 else lam
        if lam.ndim != 3 or lam.shape[-1] != params.nx or lam.shape[1] not in (1, params.n_frames + 1):
            raise ValueError(f"rd-var: lam must be [nx], [B, nx] or [B, K+1, nx] with nx = {params.nx}, "
                             f"K = {params.n_frames}; got {lam.shape}")
        if not np.all(np.isfinite(lam)):
            raise ValueError("rd-var: lam is not finite")
        self.lam = lam  # [B, 1 or K+1, nx]
        self._given = None
        if gains is not None:
            p1, p10 = (np.asarray(a, np.float64) for a in gains)
            p1, p10 = p1.reshape(-1, params.nx), p10.reshape(-1)
            if lam.shape[1] != 1 or len(p1) != len(lam) or len(p10) != len(lam) or not (
                    np.all(np.isfinite(p1)) and np.all(np.isfinite(p10))):
                raise ValueError(f"rd-var: gains must be finite (p1 [B, nx], p10 [B]) for the {len(lam)} instance(s) "
                                 "of a constant lam")
            self._given = [ObserverGains(a, float(b), 0) for a, b in zip(p1, p10)]
        self._theta = lambda n: 1.0 if n < self.p.damping_steps else 0.5
        self._segments: dict = {}  # "plant" / "observer" -> (frame, matrices of that frame's lam), built lazily
        self._frame = None  # the last whole-frame matrices used (a constant lam's only ones)
        self._members = None  # a stack's member benchmarks (`stacked`), each stepped with its own matrices

    def params_dict(self) -> dict:
        return asdict(self.p)

    def instance_coeffs(self) -> np.ndarray:
        """`coeffs` of a dataset: [B, nx, 1], or [B, K+1, nx, 1] when lam drifts."""
        return (self.lam[:, 0] if self.lam.shape[1] == 1 else self.lam)[..., None]

    @classmethod
    def sample_instance_params(cls, rng, n, **overrides):
        p = RdVarParams(**overrides)
        return {"lam": sample_family(p, rng, n, np.linspace(0, 1, p.nx))}

    # --- one lam per frame: the stepping matrices of its segment ----------------------
    def gains(self, frame: int = 0) -> list:
        """The observer's gains (`sim.kernels.ObserverGains`) of every instance at a frame."""
        if self._given is not None:
            return self._given
        lam = self.lam[:, min(frame, self.lam.shape[1] - 1)]
        return [observer_gains(row, self.x, eps=self.p.eps, refine=self.p.refine) for row in lam]

    def _matrices(self, n: int, which: str):
        """The stepping matrices of step n for "plant" (S [B, n, n]) or "observer" (S, g0, g1),
        built at the first step of each lam's frame segment (one segment for a constant lam),
        for the theta that step uses only (a plant whose lam changes mid-stream never needs the
        start-up step's)."""
        theta = self._theta(n)
        frame = 0 if self.lam.shape[1] == 1 else min(n // self.steps_per_frame, self.lam.shape[1] - 1)
        segment = self._segments.get(which)
        if segment is not None and segment[0] != frame and np.array_equal(self.lam[:, frame], self.lam[:, segment[0]]):
            frame = segment[0]  # lam held since that frame: the same matrices
        if segment is None or segment[0] != frame:
            c = self.measurement_row()
            rows = self.lam[:, frame]
            if which == "plant":
                props = [LinearPropagator(self._operator(row), c, None, self.dt, False) for row in rows]
            else:
                props = [LinearPropagator(self._operator(row), c, lambda t, b=self._gain(g): b, self.dt, False)
                         for row, g in zip(rows, self.gains(frame))]
            segment = self._segments[which] = (frame, props, {})
        _, props, mats = segment
        if theta not in mats:
            m = [q._matrices(0, theta) for q in props]
            mats[theta] = tuple(np.stack([x[j] for x in m]) if m[0][j] is not None else None for j in range(3))
        return mats[theta]

    def _operator(self, lam_row: np.ndarray) -> np.ndarray:
        xs = self.x[1:]
        m = len(xs)
        c = self.p.eps / self.dx**2
        a = np.diag(-2 * c + lam_row[1:]) + np.diag(np.full(m - 1, c), 1) + np.diag(np.full(m - 1, c), -1)
        a[-1, -2] = 2 * c  # ghost node u_{N+1} = u_{N-1} + 2 dx u_x(1)
        return a

    def _gain(self, g) -> np.ndarray:
        b = g.p1[1:].copy()
        b[-1] += 2 * self.p.eps * g.p10 / self.dx
        return b

    def plant_operator(self, i: int = 0) -> np.ndarray:
        return self._operator(self.lam[i, 0])

    def observer_gain(self, t: float = 0.0, i: int = 0) -> np.ndarray:
        frame = min(int(round(t / self.h)), self.lam.shape[1] - 1)
        if self._given is not None:
            return self._gain(self._given[i])
        return self._gain(observer_gains(self.lam[i, frame], self.x, eps=self.p.eps, refine=self.p.refine))

    def error_operator(self, t: float = 0.0, i: int = 0) -> np.ndarray:
        return self.plant_operator(i) - np.outer(self.observer_gain(t, i), self.measurement_row())

    def plant_step(self, state, n):
        s_plant = self._matrices(n, "plant")[0]
        return np.matmul(state[:, None, :], s_plant)[:, 0]

    def _whole_frame(self, n: int) -> bool:
        """Step n starts a frame past the damped start: the frame's steps compose into one."""
        return n % self.steps_per_frame == 0 and self._theta(n) == 0.5  # (theta stays 0.5 from there)

    def _frame_matrices(self, n: int):
        """(F, a, b) [B, n, n], [B, n], [B, n] of the frame from step n (`_whole_frame`):
        x_{n+m} = x_n F + y_prev a + y_next b, the frame's m steps composed, y interpolated
        linearly within the frame.  A fleet steps a frame with one product a plant instead of m
        (each plant's matrices are its own: memory traffic is the cost)."""
        if self._frame is not None and self.lam.shape[1] == 1:  # a constant lam: one segment
            return self._frame
        s, g0, g1 = self._matrices(n, "observer")  # builds (or finds) the frame's lam segment
        mats = self._segments["observer"][2]
        if "frame" not in mats:
            m = self.steps_per_frame
            f, a, b = s, np.zeros_like(g1), np.zeros_like(g1)
            for j in range(m):  # x_{j+1} = x_j S + y_a g0 + y_b g1, y_a, y_b at j / m, (j + 1) / m
                f = f if j == 0 else f @ s
                a = np.matmul(a[:, None], s)[:, 0] + (1 - j / m) * g0 + (1 - (j + 1) / m) * g1
                b = np.matmul(b[:, None], s)[:, 0] + (j / m) * g0 + ((j + 1) / m) * g1
            mats["frame"] = (f, a, b)
        self._frame = mats["frame"]
        return self._frame

    def observer_frame(self, state, n, y_prev, y_next):
        if not self._whole_frame(n):
            return None  # the damped start steps alone
        if self._members is not None:
            def row(mem, j):
                f, a, b = mem._frame_matrices(n)
                return state[j] @ f[0] + y_prev[j, 0] * a[0] + y_next[j, 0] * b[0]
            return self._each_member(state, row)
        f, a, b = self._frame_matrices(n)
        return np.matmul(state[:, None, :], f)[:, 0] + y_prev[:, :1] * a + y_next[:, :1] * b

    def observer_step(self, state, n, y_now, y_next, w=None):
        damped = self._theta(n) != 1.0
        if self._members is not None:
            def row(mem, j):
                s_obs, g0, g1 = mem._matrices(n, "observer")
                out = state[j] @ s_obs[0] + y_next[j, 0] * g1[0]
                return out + y_now[j, 0] * g0[0] if damped else out
            return self._each_member(state, row)
        s_obs, g0, g1 = self._matrices(n, "observer")
        out = np.matmul(state[:, None, :], s_obs)[:, 0] + y_next[:, :1] * g1
        if damped:
            out += y_now[:, :1] * g0
        return out

    def _each_member(self, state, row):
        """A stack's (a fleet batch's) step, member by member with each one's own matrices: a
        stacked array of them would copy every plant's (n x n), 80 KB, whenever a batch's members
        change, which the daemon's latency-capped batches do from round to round; a product a
        member costs less than that copy."""
        out = np.empty_like(state)
        for j, mem in enumerate(self._members):
            out[j] = row(mem, j)
        return out

    def reaction(self) -> np.ndarray:
        return self.lam[0, 0]

    def prepare(self, n: int = 0) -> None:
        """Build the observer's matrices for internal step n now (that step would): the runtime
        times the propagator build apart from the gains."""
        self._matrices(n, "observer")
        if self._whole_frame(n):
            self._frame_matrices(n)

    # --- many plants as one batch (a fleet's streaming observers) ---------------------------
    # Plants with a constant lam stack: one stream over the batch, whose step runs each member
    # with its own matrices (`_each_member`; none are copied).  The stack is kept while the
    # members and their benchmarks stay the same (a coefficient update gives a plant a new
    # benchmark: the next round stacks anew).
    _stacks: dict = {}  # (member ids) -> (members, stacked benchmark); the latest few only
    STACKS_KEPT = 2

    def stack_key(self):
        if self.lam.shape[1] != 1:
            return id(self)  # a drifting lam steps alone
        if not hasattr(self, "_stack_key"):  # on every plant's path at every frame: computed once
            self._stack_key = ("rd-var", self.variant, tuple(sorted(asdict(self.p).items())))
        return self._stack_key

    @classmethod
    def stacked(cls, benches):
        key = tuple(id(b) for b in benches)
        hit = cls._stacks.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], benches)):
            return hit[1]
        first = benches[0]
        out = cls(first.variant, lam=np.concatenate([b.lam for b in benches]), **asdict(first.p))
        out._given = [g for b in benches for g in b.gains()]  # the members' own gains: nothing re-solved
        out._members = list(benches)
        if len(cls._stacks) >= cls.STACKS_KEPT:
            cls._stacks.pop(next(iter(cls._stacks)))
        cls._stacks[key] = (list(benches), out)
        return out


def drift_from(lam0: np.ndarray, rng: np.random.Generator, rate: float, frames: int, h: float,
               every: int = 1) -> np.ndarray:
    """A drift path [frames + 1, nx] that starts at a given lam0 [nx] (any profile, not only the
    family's): lam0 (1 + w(x, t)), w a smooth random field (four cosine modes of the grid) whose
    coefficients take a random walk of relative step N(0, rate^2 h) per frame (held over `every`
    frames), so that the relative change per sqrt(second) is `rate`, as the family's drift."""
    x = np.linspace(0, 1, len(lam0))
    basis = np.cos(np.pi * np.outer(np.arange(4), x)) / 2  # [4, nx]: a change of at most ~2 sum |c|
    steps = rate * np.sqrt(h) * rng.standard_normal((frames, 4))
    coeffs = np.concatenate([np.zeros((1, 4)), np.cumsum(steps, axis=0)])
    coeffs = coeffs[np.arange(frames + 1) - np.arange(frames + 1) % every]
    return np.asarray(lam0, np.float64)[None] * np.clip(1 + coeffs @ basis, 0.5, 1.5)


def lam_drift_path(coeffs0: np.ndarray, rng: np.random.Generator, rate: float, frames: int, h: float,
                   every: int = 1) -> np.ndarray:
    """RdVar's `drift_path`: [frames + 1, nx, 1] from lam0 = coeffs0 [nx, 1] (`drift_from`)."""
    return drift_from(np.asarray(coeffs0)[:, 0], rng, rate, frames, h, every)[:, :, None]


def gain_samples(n: int, seed: int, **overrides) -> dict[str, np.ndarray]:
    """The operator-learning data of the neural gains (issue 22): n lam drawn from the family
    (drift ignored: one lam each) and their exact gains, {"lam" [n, nx], "p1" [n, nx],
    "p10" [n]}; seeded, so the same call gives the same arrays."""
    p = RdVarParams(**{**overrides, "drift": 0.0})
    x = np.linspace(0, 1, p.nx)
    lam = sample_family(p, np.random.default_rng(seed), n, x)
    gains = [observer_gains(row, x, eps=p.eps, refine=p.refine) for row in lam]
    return {"lam": lam, "p1": np.stack([g.p1 for g in gains]), "p10": np.array([g.p10 for g in gains])}
