"""The neural observers, with the input/output layout of the ONNX contract.

- FeedForwardObserver: (u_hat0 [B, nx, S], y [B, W, M]) -> u_hat [B, W, nx, S]
  as an FNO2d over (x, t) with the inputs tiled into channels.
- RecurrentObserver: (u_hat [B, nx, S], y [B, M] (, t [B]) (, coeffs [B, nx, P])) -> u_hat_next
  [B, nx, S] as an FNO1d; time-varying observers (rd-pt) also see t; a coefficient-conditioned
  model (rd-var) sees the plant's functional coefficients lam(x) as further node channels.  Closed-loop models take the boundary
  inputs as further channels of y (y [B, M + P]; the ONNX export splits them into `u`).
- LstmObserver: one LSTM layer over the flattened channel stack, linear head.

Normalisation statistics are buffers of the model: saved with it, applied inside
forward.  For arz a sixth channel y_out / y_v (= the outlet density rho*, which sets the
observer's gains) is derived inside the graph.
"""
from __future__ import annotations

import torch
from torch import nn

from sim import BENCHMARKS
from train.config import ModelConfig
from train.fno import FNO1d, FNO2d


def _tiled(per_channel, nx: int):
    """[C] per-channel statistics -> [nx * C], the layout of a [B, nx, C] tensor flattened."""
    return per_channel.repeat(nx)


class Normalizer(nn.Module):
    """Per-channel affine normalisation of states and measurements (buffers)."""

    def __init__(self, states: int, measurements: int, derived: int, coeffs: int = 0):
        super().__init__()
        if coeffs:  # only then: the state dicts of models without coefficients stay as they were
            self.register_buffer("c_mean", torch.zeros(coeffs))
            self.register_buffer("c_std", torch.ones(coeffs))
        self.register_buffer("u_mean", torch.zeros(states))
        self.register_buffer("u_std", torch.ones(states))
        self.register_buffer("y_mean", torch.zeros(measurements))
        self.register_buffer("y_std", torch.ones(measurements))
        self.register_buffer("d_mean", torch.zeros(derived))
        self.register_buffer("d_std", torch.ones(derived))
        self.register_buffer("t_scale", torch.ones(()))  # the horizon T: time channels are t / T
        self.register_buffer("h", torch.zeros(()))  # the frame interval (set by fit; 0: the time hold is at T)

    def fit(self, u_hat, y, derived, horizon: float, h: float, coeffs=None):
        """u_hat [..., S], y [..., M], derived [..., D], coeffs [..., P] or None (float tensors)."""
        def stats(a):
            a = a.reshape(-1, a.shape[-1]).double()
            return a.mean(0).float(), a.std(0).clamp_min(1e-6).float()
        self.u_mean.copy_(stats(u_hat)[0]), self.u_std.copy_(stats(u_hat)[1])
        self.y_mean.copy_(stats(y)[0]), self.y_std.copy_(stats(y)[1])
        if derived.shape[-1]:
            self.d_mean.copy_(stats(derived)[0]), self.d_std.copy_(stats(derived)[1])
        if coeffs is not None:
            self.c_mean.copy_(stats(coeffs)[0]), self.c_std.copy_(stats(coeffs)[1])
        self.t_scale.fill_(horizon)
        self.h.fill_(h)


class _Observer(nn.Module):
    def __init__(self, benchmark: str, nx: int, states: int, measurements: int, config: ModelConfig,
                 time_varying: bool, inputs: int = 0, coeffs: int = 0):
        """`measurements`: the width of y, the last `inputs` of which are boundary inputs;
        `coeffs`: functional coefficients per node (recurrent models only)."""
        super().__init__()
        if coeffs and not isinstance(self, RecurrentObserver):
            raise ValueError(f"{benchmark}: a coefficient-conditioned model must be recurrent, not {config.kind}")
        self.benchmark, self.nx, self.states, self.measurements = benchmark, nx, states, measurements
        self.inputs, self.coeffs = inputs, coeffs
        self.config = config
        self._derive = BENCHMARKS[benchmark].derived_channels  # a fact of the benchmark, from sim
        self.derived = len(BENCHMARKS[benchmark].derived_channel_names)
        self.uses_time = bool(time_varying and config.time_channel)
        self.norm = Normalizer(states, measurements, self.derived, coeffs)
        self.channels = states + measurements + self.derived + (1 if self.uses_time else 0) + coeffs

    def derive(self, y):
        """Measurement-derived channels (the benchmark's, e.g. arz's outlet density y_out / y_v)."""
        return self._derive(y[..., :self.measurements - self.inputs])

    def _measurement_channels(self, y):
        n = self.norm
        parts = [(y - n.y_mean) / n.y_std]
        if self.derived:
            parts.append((self.derive(y) - n.d_mean) / n.d_std)
        return torch.cat(parts, dim=-1)


class FeedForwardObserver(_Observer):
    def __init__(self, benchmark, nx, states, measurements, config, time_varying=False, inputs=0, coeffs=0):
        super().__init__(benchmark, nx, states, measurements, config, time_varying, inputs, coeffs)
        self.net = FNO2d(self.channels, states, config.modes, config.modes, config.width, config.layers,
                         config.head, config.padding)

    def forward(self, u_hat0, y, t0=None):
        """u_hat0 [B, nx, S], y [B, W, M] (frames 1..W), t0 [B] start time -> [B, W, nx, S].
        Any grid size works (the Fourier weights do not depend on it): the coarse epochs of
        the resolution curriculum train on every other node and frame."""
        b, w, _ = y.shape
        nx = u_hat0.shape[1]
        n = self.norm
        u0 = (u_hat0 - n.u_mean) / n.u_std
        parts = [u0[:, :, None, :].expand(b, nx, w, self.states),
                 self._measurement_channels(y)[:, None, :, :].expand(b, nx, w, -1)]
        if self.uses_time:
            t0 = torch.zeros(b, dtype=y.dtype, device=y.device) if t0 is None else t0
            t0 = torch.minimum(t0, n.t_scale - n.h)  # held as the runtime holds it (the recurrent step's note)
            parts.append((t0 / n.t_scale).reshape(b, 1, 1, 1).expand(b, nx, w, 1))
        out = self.net(torch.cat(parts, dim=-1))  # [B, nx, W, S]
        if self.config.residual:
            out = out + u0[:, :, None, :]
        return (out * n.u_std + n.u_mean).permute(0, 2, 1, 3)


class RecurrentObserver(_Observer):
    def __init__(self, benchmark, nx, states, measurements, config, time_varying=False, inputs=0, coeffs=0):
        super().__init__(benchmark, nx, states, measurements, config, time_varying, inputs, coeffs)
        self.net = FNO1d(self.channels, states, config.modes, config.width, config.layers, config.head)

    def forward(self, u_hat, y, t=None, coeffs=None):
        """u_hat [B, nx, S], y [B, M] (the next frame's measurement), t [B], coeffs [B, nx, P]
        (the plant's coefficients over the step; conditioned models only) -> [B, nx, S]."""
        if self.coeffs and coeffs is None:
            raise ValueError(f"{self.benchmark}: this model is conditioned on {self.coeffs} coefficient(s); none given")
        # per-node arithmetic on [B, nx * S] (flat): onnxruntime's broadcasting binary ops are
        # ~60x slower on a trailing axis of size 1 (a state, a coefficient), the rows here
        b, nx, s = u_hat.shape
        c = None
        if self.coeffs:
            cf = coeffs.reshape(b, nx * self.coeffs)  # explicit sizes: an empty batch (a DDP rank's) has none to infer
            c = ((cf - _tiled(self.norm.c_mean, nx)) / _tiled(self.norm.c_std, nx)).reshape(b, nx, self.coeffs)
        u_std = _tiled(self.norm.u_std, nx)
        if self.config.homogeneous:
            return self._forward_homogeneous(u_hat.reshape(b, nx * s), u_std, y, t, c).reshape(b, nx, s)
        u_mean = _tiled(self.norm.u_mean, nx)
        u = (u_hat.reshape(b, nx * s) - u_mean) / u_std
        return (self._step(u, self._measurement_channels(y), t, c) * u_std + u_mean).reshape(b, nx, s)

    def _forward_homogeneous(self, u_hat, u_std, y, t, c=None):
        """Scale-equivariant step (u_hat, u_std flat [B, nx * S], [nx * S]): inputs scaled by the
        normaliser's spreads only (no shift, which would break the equivariance), divided by
        their RMS r per instance, the network's output times r: G(a u, a y) = a G(u, y) for every
        a > 0, to float precision, from 1e-25 to 1e25 in float32."""
        n = self.norm
        u = u_hat / u_std
        m = torch.cat([y / n.y_std] + ([self.derive(y) / n.d_std] if self.derived else []), dim=-1)
        # the RMS of inputs taken to their largest first: squares of a loop's late signals (1e-20
        # and below, where an exact observer takes a stabilised loop) underflow float32
        big = torch.maximum(u.abs().amax(dim=1), m.abs().amax(dim=1)).clamp_min(1e-20)[:, None]  # [B, 1]
        us, ms = u / big, m / big
        r = big * torch.sqrt(((us * us).mean(dim=1) + (ms * ms).mean(dim=1)) / 2 + 1e-24)[:, None]  # [B, 1]
        # the coefficients are the plant's, not the signal's: they are not scaled by r
        return self._step(u / r, m / r, t, c) * (r * u_std)

    def _step(self, u, m, t, c=None):
        """The network on normalised states u [B, nx * S] (flat), measurement channels m [B, C]
        and normalised coefficients c [B, nx, P] (or None) -> [B, nx * S]."""
        b = u.shape[0]
        parts = [u.reshape(b, self.nx, self.states), m[:, None, :].expand(b, self.nx, -1)] + ([c] if c is not None else [])
        if self.uses_time:
            t = torch.zeros(b, dtype=m.dtype, device=m.device) if t is None else t
            # held at the training horizon's last step, as the runtime holds it (edge_runtime.core.runner):
            # a window of a long loop (a dataset's t_start) trains what the model sees there
            t = torch.minimum(t, self.norm.t_scale - self.norm.h)
            parts.append((t / self.norm.t_scale).reshape(b, 1, 1).expand(b, self.nx, 1))
        out = self.net(torch.cat(parts, dim=-1)).reshape(b, self.nx * self.states)
        return out + u if self.config.residual else out


class LstmObserver(_Observer):
    """The whole state as a vector: input [u_hat_k, y_{k+1} tiled over x, derived] per step."""

    def __init__(self, benchmark, nx, states, measurements, config, time_varying=False, inputs=0, coeffs=0):
        super().__init__(benchmark, nx, states, measurements, config, time_varying, inputs, coeffs)
        self.lstm = nn.LSTM(nx * self.channels, config.hidden, batch_first=True)
        self.head = nn.Linear(config.hidden, nx * states)

    def _inputs(self, u_hat, y, t):
        """u_hat [B, L, nx, S], y [B, L, M], t [B, L] -> [B, L, nx * C]."""
        b, seq = y.shape[:2]
        n = self.norm
        parts = [(u_hat - n.u_mean) / n.u_std, self._measurement_channels(y)[:, :, None, :].expand(b, seq, self.nx, -1)]
        if self.uses_time:
            parts.append((t / n.t_scale)[:, :, None, None].expand(b, seq, self.nx, 1))
        return torch.cat(parts, dim=-1).reshape(b, seq, -1)

    def _out(self, h):
        b, seq = h.shape[:2]
        return self.head(h).reshape(b, seq, self.nx, self.states) * self.norm.u_std + self.norm.u_mean

    def forward(self, u_hat0, y, t0=None, teacher=None):
        """Rollout over a window: u_hat0 [B, nx, S], y [B, W, M] -> [B, W, nx, S].
        With `teacher` [B, W, nx, S] (the true frames 1..W) the inputs are teacher-forced."""
        b, w, _ = y.shape
        t0 = torch.zeros(b, dtype=y.dtype, device=y.device) if t0 is None else t0
        steps = torch.arange(w, dtype=y.dtype, device=y.device)[None]
        times = t0[:, None] + self.norm.h * steps if self.uses_time else None
        if teacher is not None:
            states = torch.cat([u_hat0[:, None], teacher[:, :-1]], dim=1)
            h, _ = self.lstm(self._inputs(states, y, times))
            return self._out(h)
        outs, hc, state = [], None, u_hat0
        for k in range(w):
            tk = times[:, k:k + 1] if times is not None else None
            h, hc = self.lstm(self._inputs(state[:, None], y[:, k:k + 1], tk), hc)
            state = self._out(h)[:, 0]
            outs.append(state)
        return torch.stack(outs, dim=1)


MODELS = {"feedforward": FeedForwardObserver, "recurrent": RecurrentObserver, "lstm": LstmObserver}


def build(benchmark: str, nx: int, states: int, measurements: int, config: ModelConfig, time_varying: bool,
          inputs: int = 0, coeffs: int = 0):
    return MODELS[config.kind](benchmark, nx, states, measurements, config, time_varying, inputs, coeffs)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
