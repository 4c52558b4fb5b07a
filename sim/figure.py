"""The paper's Fig. 4 layout: true state, PDE observer, neural observer (x-t maps) and the
errors over time, one row per state field.  numpy + matplotlib only."""
from __future__ import annotations

import numpy as np


def observer_figure(path, x, t, true, pde, neural, names, title: str) -> None:
    """true, pde, neural: [K+1, nx, S] (neural's frame 0 = the PDE observer's initial state)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(names), 4, figsize=(13, 3 * len(names)), squeeze=False)
    for s, name in enumerate(names):
        lo, hi = true[..., s].min(), true[..., s].max()
        for ax, field, label in zip(axes[s][:3], (true, pde, neural), ("true state", "PDE observer", "neural observer")):
            im = ax.pcolormesh(x, t, field[..., s], vmin=lo, vmax=hi, shading="auto")
            ax.set_title(f"{label} ({name})")
            ax.set_xlabel("x")
            ax.set_ylabel("t")
        fig.colorbar(im, ax=axes[s][2])
        ax = axes[s][3]
        norm = np.linalg.norm(true[..., s], axis=1).clip(1e-12)
        ax.semilogy(t, np.linalg.norm(pde[..., s] - true[..., s], axis=1) / norm, label="PDE observer - truth")
        ax.semilogy(t, np.linalg.norm(neural[..., s] - true[..., s], axis=1) / norm, label="neural - truth")
        ax.semilogy(t[1:], (np.linalg.norm(neural[..., s] - pde[..., s], axis=1) / norm)[1:], label="neural - PDE observer")
        ax.set_title(f"relative error over time ({name})")
        ax.set_xlabel("t")
        ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
