"""The runtime's evaluation metric (model-zoo tests, benchmarks); whole trajectories are run
by `edge_runtime.runner.OnnxRunner.rollout`."""
from __future__ import annotations

import numpy as np



def rel_l2(pred: np.ndarray, target: np.ndarray) -> float:
    """The paper's metric: per instance and state field, then the mean (arz: mean of rho and v)."""
    axes = tuple(range(1, pred.ndim - 1))
    num = np.sqrt(((pred - target) ** 2).sum(axes))
    den = np.sqrt((target**2).sum(axes)).clip(1e-12)
    return float((num / den).mean())
