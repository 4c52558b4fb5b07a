"""The numpy error metrics, one home, named for what they average (the torch training loss
is `train.data.rel_l2_per_field`, the same formula as `rel_l2_paper` before its mean).

- `rel_l2_paper`: the paper's metric: per instance and state field, ||pred - ref|| / ||ref||
  over frames and nodes, then the mean over instances and fields (arz: mean of rho and v).
- `rel_l2_whole_state`: per instance over frames 1..K and every field at once, then the mean.
- `rel_l2_global`: one number for two whole arrays.
"""
from __future__ import annotations

import numpy as np


def rel_l2_paper(pred: np.ndarray, target: np.ndarray) -> float:
    """pred, target [B, K, nx, S]."""
    axes = tuple(range(1, pred.ndim - 1))
    num = np.sqrt(((pred - target) ** 2).sum(axes))
    den = np.sqrt((target**2).sum(axes)).clip(1e-12)
    return float((num / den).mean())


def rel_l2_whole_state(a: np.ndarray, b: np.ndarray) -> float:
    """a, b [B, K+1, ...]: frames 1..K of each instance as one vector, then the mean."""
    n = a.shape[0]
    num = np.linalg.norm((a - b)[:, 1:].reshape(n, -1), axis=1)
    return float(np.mean(num / np.linalg.norm(b[:, 1:].reshape(n, -1), axis=1)))


def rel_l2_global(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))
