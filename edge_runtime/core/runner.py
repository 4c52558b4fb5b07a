"""The ONNX observer contract's one runner, batched over plants (the models' batch axis).

It feeds the contract that `edge_runtime.core.model.contract_io` defines (`u_hat`, `u_hat0`, `y`,
`t`; nothing else spells those names at run time): the runtime observers, the zoo's
checks, the benchmarks and the export's parity check all go through it, so the parity check
exercises the runtime's real path.  A runner owns its onnxruntime session and its thread
settings (`edge_runtime.core.model.make_session`); `ModelInfo` holds none.

    step(u_hat [B, nx, S], y [B, M], t [B] | None, coeffs [B, nx, P] | None)
                                                         -> u_hat_next [B, nx, S]   (recurrent;
                                                            a closed-loop model: y [B, M + P];
                                                            a conditioned one: coeffs)
    window(u_hat0 [B, nx, S], y [B, W, M], t0 [B] | None)  -> u_hat [B, W, nx, S]     (feed-forward)
    rollout(u_hat0 [B, nx, S], y [B, K, M], coeffs [B, K, nx, P] | None)
                                                         -> [B, K', nx, S]          (frames 1..K)

Time: a time-varying model (rd-pt) sees the time of its INPUT estimate since the plant's
start: t = k h for the step from frame k to k + 1, t0 = the window's start frame x h, held at
the training horizon's last step (horizon_frames - 1) h from there on.
"""
from __future__ import annotations

import numpy as np

from edge_runtime.core.model import ModelInfo, contract_io, make_session


def session_threads(session) -> int | None:
    """The intra-op thread count a session was made with (None: unknown, e.g. a stand-in)."""
    try:
        return int(session.get_session_options().intra_op_num_threads)
    except Exception:  # noqa: BLE001
        return None


class OnnxRunner:
    def __init__(self, info: ModelInfo, session=None, threads: int = 1):
        """`session`: an onnxruntime session (or a stand-in with `run`) to run as given; by
        default the runner opens its own with `threads` intra-op threads."""
        self.info = info
        self.session = session or make_session(info, threads)
        try:
            self.t_max = np.float32((info.horizon_frames - 1) * info.h)
        except Exception:  # noqa: BLE001 - a model without horizon_frames: no clamp
            self.t_max = np.float32(np.inf)
        self.names = list(contract_io(info.kind, time_varying=info.time_varying, n_inputs=len(info.input_names),
                                      n_coeffs=len(info.coeff_names))[0])  # state, y[, t][, u][, coeffs]

    def feed(self, state: np.ndarray, y: np.ndarray, t=None, coeffs=None) -> dict:
        """The input dict of one call; `t` (None: 0) only for time-varying models.  `y` holds a
        frame's values: a closed-loop model's inputs follow its measurements, fed as `u`.
        `coeffs` [B, nx, P]: a conditioned model's plant coefficients (required there)."""
        state = np.asarray(state, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        m = self.info.measurements
        feed = dict(zip(self.names, (state, np.ascontiguousarray(y[..., :m]) if self.info.input_names else y)))
        if self.info.time_varying:
            b = state.shape[0]
            # past its training horizon a time-varying model is held at the horizon's last step:
            # it never saw later times (rd-pt's gain is frozen from 0.7 T on, so this is exact there)
            feed["t"] = np.zeros(b, np.float32) if t is None else \
                np.ascontiguousarray(np.broadcast_to(np.minimum(np.asarray(t, np.float32), self.t_max), (b,)))
        if self.info.input_names:
            feed["u"] = np.ascontiguousarray(y[..., m:])
        if self.info.coeff_names:
            if coeffs is None:
                raise ValueError(f"{self.info.path.name} is conditioned on {', '.join(self.info.coeff_names)}: "
                                 "no coefficients given")
            feed["coeffs"] = np.ascontiguousarray(np.broadcast_to(np.asarray(coeffs, np.float32), state.shape[:2] + (
                len(self.info.coeff_names),)))
        return feed

    def step(self, u_hat, y, t=None, coeffs=None) -> np.ndarray:
        return self.session.run(None, self.feed(u_hat, y, t, coeffs))[0]

    def window(self, u_hat0, y, t0=None) -> np.ndarray:
        return self.session.run(None, self.feed(u_hat0, y, t0))[0]

    def rollout(self, u_hat0, y, coeffs=None) -> np.ndarray:
        """Estimates of frames 1..K from u_hat0 and the measurements of frames 1..K (and a
        conditioned model's coefficients at those frames); feed-forward: consecutive whole
        windows, each from the previous window's last estimate."""
        h, k_total = self.info.h, y.shape[1]
        if self.info.kind == "recurrent":
            state, outs = np.asarray(u_hat0, np.float32), []
            for k in range(k_total):
                state = self.step(state, y[:, k], k * h, None if coeffs is None else coeffs[:, k])
                outs.append(state)
            return np.stack(outs, axis=1)
        w, start, outs = self.info.window, np.asarray(u_hat0, np.float32), []
        for s in range(0, k_total - w + 1, w):
            out = self.window(start, y[:, s:s + w], s * h)
            outs.append(out)
            start = out[:, -1]
        return np.concatenate(outs, axis=1)
