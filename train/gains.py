"""Neural gains (issue 22; Bhan, Shi & Krstic, IEEE TAC 2023): an operator network from the
reaction coefficient lam(x) to the backstepping observer's gains, in place of a kernel solve
per plant.

    GainOperator: coeffs [B, nx, 1] (lam on the grid) -> p1 [B, nx], p10 [B]

- p10 = -P(1, 1) = (1 / 2 eps) int_0^1 lam is the kernel's diagonal condition (sim.kernels):
  exact, a trapezoid sum inside the graph, nothing to learn.
- p1(x) = x S(lam) N(lam)(x): an FNO1d N on lam normalised, zero-padded on the right (lam and
  p1 are not periodic); the factor x holds p1(0) = 0 (P(0, y) = 0) exactly; S = exp(a + b
  mean(lam)) is a normaliser fitted once on the training set (max |p1| grows ~exp(0.4 mean lam)
  over the family: 8 to 430), so that the network's output is O(1) for every lam.

Training: relative L2 of p1 per instance, Adam + cosine, checkpointed every epoch and resumed
(`fit_gains(..., resume=True)`); the data are `sim.rd_var.gain_samples`, stored in the run
directory (`gains-data.npz`) so that a resumed run trains on the same arrays.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sim.kernels import trapezoid_weights
from train.fno import FNO1d
from train.run import RunDir, RunError

KIND = "gains"
# the shipped recipe: measured against 16 modes, width 32, 4 layers, head 64, padding 24 (p1 3.2e-4
# mean, 220 us per plant) this one is 1.5x faster per call (150 us) at 5.0e-4 (docs/parameter-varying.md)
DEFAULTS = {"modes": 12, "width": 24, "layers": 3, "head": 32, "padding": 12}


class GainOperator(nn.Module):
    """lam [B, nx, 1] -> (p1 [B, nx], p10 [B]) on the uniform grid of [0, 1] with nx nodes.

    Parameters
    ----------
    nx : int
        Grid nodes (odd or even).
    eps : float
        The plant's diffusivity (p10 = int lam / (2 eps)).
    modes, width, layers, head : int
        The FNO1d's sizes.
    padding : int
        Zero nodes appended to lam before the Fourier layers (cropped from the output).
    """

    def __init__(self, nx: int, eps: float = 1.0, modes: int = 12, width: int = 24, layers: int = 3,
                 head: int = 32, padding: int = 12):
        super().__init__()
        self.nx, self.eps, self.padding = nx, eps, padding
        self.sizes = {"modes": modes, "width": width, "layers": layers, "head": head, "padding": padding}
        self.fno = FNO1d(1, 1, modes, width, layers, head)
        x = np.linspace(0, 1, nx)
        self.register_buffer("x", torch.tensor(x, dtype=torch.float32))
        self.register_buffer("w", torch.tensor(trapezoid_weights(x), dtype=torch.float32))
        self.register_buffer("lam_mean", torch.zeros(()))
        self.register_buffer("lam_std", torch.ones(()))
        self.register_buffer("scale_a", torch.zeros(()))  # log S = a + b mean(lam)
        self.register_buffer("scale_b", torch.zeros(()))

    def fit_normalizer(self, lam: np.ndarray, p1: np.ndarray) -> None:
        mean = lam @ trapezoid_weights(np.linspace(0, 1, self.nx))
        b, a = np.polyfit(mean, np.log(np.abs(p1).max(axis=1)), 1)
        self.lam_mean.fill_(float(lam.mean())), self.lam_std.fill_(float(lam.std()))
        self.scale_a.fill_(float(a)), self.scale_b.fill_(float(b))

    def forward(self, coeffs):
        lam = coeffs[..., 0]
        mean = lam @ self.w  # int_0^1 lam [B]
        # normalised on [B, nx] (onnxruntime broadcasts slowly over the trailing axis of size 1)
        z = ((lam - self.lam_mean) / self.lam_std)[..., None]
        z = F.pad(z, (0, 0, 0, self.padding))
        out = self.fno(z)[:, :self.nx, 0]
        p1 = self.x * torch.exp(self.scale_a + self.scale_b * mean)[:, None] * out
        return p1, mean / (2 * self.eps)


def relative_error(pred: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    """Per instance ||pred - exact|| / ||exact|| over the grid [B]."""
    return (pred - exact).norm(dim=-1) / exact.norm(dim=-1).clamp_min(1e-12)


def _data(run: RunDir, n_train: int, n_test: int, seed: int) -> dict:
    path = run.file("gains_data")
    if not path.exists():
        from sim.rd_var import gain_samples

        train, test = gain_samples(n_train, seed), gain_samples(n_test, seed + 1)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, **{f"train_{k}": v for k, v in train.items()}, **{f"test_{k}": v for k, v in test.items()})
        tmp.replace(path)
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def build(config: dict) -> GainOperator:
    return GainOperator(config["nx"], config["eps"], **config["sizes"])


def fit_gains(out_dir, n_train: int = 4000, n_test: int = 400, seed: int = 0, epochs: int = 300, batch: int = 32,
              lr: float = 2e-3, max_minutes: float | None = None, resume: bool = False, threads: int = 1,
              **sizes) -> dict:
    """Train a GainOperator on the rd-var family; returns the summary (also summary.json)."""
    torch.set_num_threads(threads)
    run = RunDir(out_dir)
    run.path.mkdir(parents=True, exist_ok=True)
    if resume and not run.has("checkpoint"):
        raise RunError(f"{out_dir}: nothing to resume (no checkpoint.pt)")
    if not resume and run.has("config"):
        raise RunError(f"{out_dir}: already a run directory (--resume continues it)")
    data = _data(run, n_train, n_test, seed)
    config = run.read("config") if resume else {
        "benchmark": "rd-var", "kind": KIND, "nx": int(data["train_lam"].shape[1]), "eps": 1.0,
        "sizes": {**DEFAULTS, **sizes}, "n_train": n_train, "n_test": n_test, "seed": seed,
        "train": {"epochs": epochs, "batch": batch, "lr": lr, "max_minutes": max_minutes}}
    torch.manual_seed(seed)
    model = build(config)
    model.fit_normalizer(data["train_lam"], data["train_p1"])
    lam = torch.tensor(data["train_lam"], dtype=torch.float32)[..., None]
    p1 = torch.tensor(data["train_p1"], dtype=torch.float32)
    tcfg = config["train"]
    opt = torch.optim.Adam(model.parameters(), lr=tcfg["lr"])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=tcfg["epochs"])
    gen = torch.Generator().manual_seed(seed)
    start, elapsed = 0, 0.0
    if resume:
        state = run.load_tensors("checkpoint")
        model.load_state_dict(state["model"]), opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"]), gen.set_state(state["generator"])
        start, elapsed = state["epoch"] + 1, state["elapsed"]
    else:
        run.write("config", config)
    status, epoch = "done", start - 1
    for epoch in range(start, tcfg["epochs"]):
        t0 = time.perf_counter()
        perm = torch.randperm(len(lam), generator=gen)
        losses = []
        for b in range(0, len(lam), tcfg["batch"]):
            idx = perm[b:b + tcfg["batch"]]
            loss = relative_error(model(lam[idx])[0], p1[idx]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        sched.step()
        elapsed += time.perf_counter() - t0
        line = {"epoch": epoch, "train_loss": float(np.mean(losses)), "test_rel_l2": test_error(model, data)["p1_mean"],
                "lr": opt.param_groups[0]["lr"], "elapsed_s": round(elapsed, 2)}
        run.append_metrics(line)
        run.save_tensors("checkpoint", {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                        "scheduler": sched.state_dict(), "generator": gen.get_state(),
                                        "epoch": epoch, "elapsed": elapsed})
        if tcfg["max_minutes"] is not None and elapsed > 60 * tcfg["max_minutes"]:
            status = "time budget reached"
            break
    run.save_tensors("model", {"model": model.state_dict()})
    summary = {"status": status, "epochs": epoch + 1, "train_seconds": elapsed, **test_error(model, data)}
    run.write("summary", summary)
    return summary


@torch.no_grad()
def test_error(model: GainOperator, data: dict) -> dict:
    """On the run's held-out lam: p1's relative L2 (mean, 95th percentile, max) and p10's."""
    model.eval()
    p1, p10 = model(torch.tensor(data["test_lam"], dtype=torch.float32)[..., None])
    model.train()
    e = relative_error(p1.double(), torch.tensor(data["test_p1"])).numpy()
    e10 = np.abs(p10.double().numpy() - data["test_p10"]) / data["test_p10"]
    return {"p1_mean": float(e.mean()), "p1_p95": float(np.percentile(e, 95)), "p1_max": float(e.max()),
            "p10_max": float(e10.max())}


def load_gains_run(run_dir) -> tuple[GainOperator, dict]:
    run = RunDir(run_dir)
    config = run.read("config")
    if config.get("kind") != KIND:
        raise RunError(f"{run_dir}: not a neural-gains run")
    model = build(config)
    model.load_state_dict(run.weights()["model"])
    return model.eval(), config


def is_gains_run(run_dir) -> bool:
    path = Path(run_dir) / "config.json"
    return path.exists() and RunDir(run_dir).read("config").get("kind") == KIND
