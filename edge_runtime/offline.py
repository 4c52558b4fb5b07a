"""Running an ONNX observer over whole trajectories, batched, with onnxruntime only:
the runtime's own evaluation (used by the model-zoo tests and benchmarks)."""
from __future__ import annotations

import numpy as np

from edge_runtime.model import ModelInfo


def predict_horizon(info: ModelInfo, session, u_hat0: np.ndarray, y: np.ndarray) -> np.ndarray:
    """u_hat0 [B, nx, S], y [B, K+1, M] -> estimates of frames 1..K [B, K, nx, S]
    (feed-forward: consecutive windows, each from the previous window's last estimate)."""
    b, k1 = y.shape[:2]
    u_hat0, y = u_hat0.astype(np.float32), y.astype(np.float32)
    outs = []
    if info.kind == "recurrent":
        state = u_hat0
        for k in range(1, k1):
            feed = {"u_hat": state, "y": y[:, k]}
            if info.time_varying:
                feed["t"] = np.full(b, (k - 1) * info.h, np.float32)
            state = session.run(None, feed)[0]
            outs.append(state)
        return np.stack(outs, axis=1)
    w, start = info.window, u_hat0
    for s in range(0, k1 - 1, w):
        if s + w > k1 - 1:
            break
        feed = {"u_hat0": start, "y": y[:, s + 1:s + 1 + w]}
        if info.time_varying:
            feed["t"] = np.full(b, s * info.h, np.float32)
        out = session.run(None, feed)[0]
        outs.append(out)
        start = out[:, -1]
    return np.concatenate(outs, axis=1)


def rel_l2(pred: np.ndarray, target: np.ndarray) -> float:
    """The paper's metric: per instance and state field, then the mean (arz: mean of rho and v)."""
    axes = tuple(range(1, pred.ndim - 1))
    num = np.sqrt(((pred - target) ** 2).sum(axes))
    den = np.sqrt((target**2).sum(axes)).clip(1e-12)
    return float((num / den).mean())
