import numpy as np


def rel_l2(a: np.ndarray, b: np.ndarray) -> float:
    """The paper's metric: per-instance relative L2 difference over frames 1..K, averaged."""
    n = a.shape[0]
    num = np.linalg.norm((a - b)[:, 1:].reshape(n, -1), axis=1)
    return float(np.mean(num / np.linalg.norm(b[:, 1:].reshape(n, -1), axis=1)))


try:  # small models: one thread avoids oversubscription on the 2-core CI machine
    import torch

    torch.set_num_threads(1)
except ImportError:
    pass
