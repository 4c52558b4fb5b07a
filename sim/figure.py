"""The paper's Fig. 4 layout: true state, PDE observer, neural observer (x-t maps) and the
errors over time, one row per state field.  numpy + matplotlib only."""
from __future__ import annotations

import numpy as np


def observer_figure(path, x, t, true, pde, neural, names, title: str, monitor=None,
                    neural_label: str = "neural observer") -> None:
    """true, pde, neural: [K+1, nx, S] (neural's frame 0 = the PDE observer's initial state).
    monitor: optional (t [K], values [K, 2] = divergence and source, threshold or None): an
    extra row with the run-time assurance monitor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = len(names) + (monitor is not None)
    fig, axes = plt.subplots(rows, 4, figsize=(13, 3 * rows), squeeze=False)
    for s, name in enumerate(names):
        lo, hi = true[..., s].min(), true[..., s].max()
        for ax, field, label in zip(axes[s][:3], (true, pde, neural), ("true state", "PDE observer", neural_label)):
            im = ax.pcolormesh(x, t, field[..., s], vmin=lo, vmax=hi, shading="auto")
            ax.set_title(f"{label} ({name})")
            ax.set_xlabel("x")
            ax.set_ylabel("t")
        fig.colorbar(im, ax=axes[s][2])
        ax = axes[s][3]
        norm = np.linalg.norm(true[..., s], axis=1).clip(1e-12)
        ax.semilogy(t, np.linalg.norm(pde[..., s] - true[..., s], axis=1) / norm, label="PDE observer - truth")
        ax.semilogy(t, np.linalg.norm(neural[..., s] - true[..., s], axis=1) / norm, label=f"{neural_label} - truth")
        ax.semilogy(t[1:], (np.linalg.norm(neural[..., s] - pde[..., s], axis=1) / norm)[1:], label=f"{neural_label} - PDE observer")
        ax.set_title(f"relative error over time ({name})")
        ax.set_xlabel("t")
        ax.legend(fontsize=7)
    if monitor is not None:
        tm, values, threshold = monitor
        ax = axes[-1][0]
        ax.semilogy(tm, values[:, 0], label="divergence d_k")
        if threshold is not None:
            ax.axhline(threshold, color="k", ls="--", lw=0.8, label="threshold")
        ax.set_title("monitor: ||neural - PDE|| / ||PDE||")
        ax.set_xlabel("t")
        ax.legend(fontsize=7)
        ax = axes[-1][1]
        ax.step(tm, values[:, 1], where="post")
        ax.set_yticks([0, 1], ["neural", "classical"])
        ax.set_title("published estimate from")
        ax.set_xlabel("t")
        for ax in axes[-1][2:]:
            ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
