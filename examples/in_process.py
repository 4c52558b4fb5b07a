"""The observer in your own Python loop: no daemon, no network (docs/own-loop.md).

    python examples/in_process.py [--model rd-exp-recurrent] [--seed 5]

Simulates one plant and its PDE observer with `sim`, feeds the plant's boundary measurements to
the neural observer frame by frame, and prints its error against the PDE observer and the truth.
"""
import argparse

import numpy as np

from edge_runtime import open_observer
from sim.generate import generate

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--model", default="rd-exp-recurrent", help="a shipped name or an .onnx path")
ap.add_argument("--seed", type=int, default=5, help="seed of the simulated plant")
args = ap.parse_args()

obs = open_observer(args.model)
info = obs.info
run = generate(info.benchmark, 1, seed=args.seed, variant=info.meta["variant"], progress=False)
y, truth, pde = run.y[0], run.u[0], run.u_hat[0]  # [K+1, M], [K+1, nx, S], [K+1, nx, S]
obs.reset(pde[0].astype(np.float32))  # start where the PDE observer starts
estimates = [e for k in range(1, y.shape[0]) for e in obs.push(y[k])]
est = np.stack(estimates)
k = len(est)
err_pde = np.linalg.norm(est - pde[1:k + 1]) / np.linalg.norm(pde[1:k + 1])
err_truth = np.linalg.norm(est - truth[1:k + 1]) / np.linalg.norm(truth[1:k + 1])
print(f"{info.path.stem}: {k} estimates of {info.nx} x {info.states} ({', '.join(info.state_names)}); "
      f"rel. L2 against the PDE observer {err_pde:.3e}, against the true state {err_truth:.3e}")
