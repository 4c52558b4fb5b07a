"""Running the neural observers over a horizon: feed-forward windows, recurrent rollouts."""
from __future__ import annotations

import torch


def recurrent_rollout(model, u_hat0, y, t0, h, coeffs=None):
    """u_hat0 [B, nx, S], y [B, L, M] (frames s+1..s+L), t0 [B], coeffs [B, L, nx, P] (the
    plant's coefficients at those frames; conditioned models) -> [B, L, nx, S]."""
    state, outs = u_hat0, []
    for k in range(y.shape[1]):
        if coeffs is None:
            state = model(state, y[:, k], t0 + k * h)
        else:
            state = model(state, y[:, k], t0 + k * h, coeffs[:, k])
        outs.append(state)
    return torch.stack(outs, dim=1)


def predict_horizon(model, kind, u_hat0, y, h, coeffs=None, t_start=None):
    """From frame 0: y [B, K+1, M] (coeffs [B, K+1, nx, P] or None; t_start [B]: the instances'
    start times, None: 0) -> estimates [B, L, nx, S] of frames 1..L, L = K (recurrent) or the
    frames the whole windows cover (feed-forward)."""
    b = u_hat0.shape[0]
    t0 = torch.zeros(b) if t_start is None else t_start
    if kind == "recurrent":
        return recurrent_rollout(model, u_hat0, y[:, 1:], t0, h, None if coeffs is None else coeffs[:, 1:])
    window = model.config.window or (y.shape[1] - 1)
    return torch.cat(chain_windows(model, u_hat0, y, h, (y.shape[1] - 1) // window, t0), dim=1)


def chain_windows(model, u_hat0, y, h, windows: int, t0=None) -> list:
    """The torch side's one path for windowed chaining: `windows` consecutive whole windows
    from frame 0 (y [B, K+1, M]), each from the previous window's last estimate; the list of
    per-window estimates [B, W, nx, S]."""
    w = model.config.window or (y.shape[1] - 1)
    t0 = torch.zeros(u_hat0.shape[0]) if t0 is None else t0
    outs, start = [], u_hat0
    for i in range(windows):
        out = model(start, y[:, i * w + 1:(i + 1) * w + 1], t0 + i * w * h)
        outs.append(out)
        start = out[:, -1]
    return outs
