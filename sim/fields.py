"""Random initial fields shared by the benchmarks: seeded sine series."""
from __future__ import annotations

import numpy as np


def sine_series(rng: np.random.Generator, n: int, x: np.ndarray, wavenumbers: np.ndarray,
                scales: np.ndarray) -> np.ndarray:
    """sum_k c_k sin(wavenumber_k x), c_k ~ N(0, scale_k^2); returns [n, len(x)]."""
    coeffs = rng.standard_normal((n, len(wavenumbers))) * scales
    return coeffs @ np.sin(np.outer(wavenumbers, x))
